"""`python -m mjx_reach.table1`: every cell's command is one train.py accepts; a tiny table
(3 cells, 2 seeds, a few episodes) cut short after its first cell resumes, runs only the missing
cells (one of which fails without stopping the other), and writes the whole Markdown table and
its figure.

The run's cells are train.py processes on the CPU test shapes of tests/test_cli.py (2 envs, never
updating SAC): this checks the runner, not learning. The `state` cell builds test_cli's tiny run's
epoch, which the suite's compile cache (conftest) holds once test_cli has run.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import tyro

from mjx_reach import cli, table1

ROOT = Path(__file__).resolve().parents[1]
# test_cli's TINY flags, its replay of 1,000 included, so the `state` cell's epoch is its tiny
# run's. No greedy evaluation: its program would be the `state-sparse` cell's largest compile
# (the table's reading of an evaluation row: test_training_time_sums_every_process_of_a_resumed_run)
TINY = (
    "--steps-per-epoch 50 --batch-size 8 --updates-per-step 1 --checkpoint-every 1 "
    "--eval-episodes 0 --buffer-size 1000"
)


def test_every_cell_is_a_command_train_py_accepts():
    args = table1.Table1Args(seeds=3, detector=Path("det"))
    for cell in table1.CELLS:
        command = table1.cell_command(cell, args, Path("/shared/det"))
        assert command[1] == "train.py"
        parsed = tyro.cli(cli.TrainArgs, args=command[2:])
        row = table1.row_of(cell)
        run = parsed.train  # the TrainConfig flags
        assert run.seeds == 3 and run.episodes == 3000 and run.num_envs == 64
        assert (run.demos == 256) == cell.endswith("+demos")
        if cell.endswith("+demos"):
            assert run.demo_mode == "separate"
        # Every detector cell shares the one detector; the true-box cells need none.
        assert (run.detector == "/shared/det") == row.detector
        assert run.true_boxes == ("-truth" in row.name)
        # The paper's critic is named where the pipeline's default is a critic of the state.
        assert (run.asymmetric_critic is False) == row.name.endswith("-paper-critic")
        # Boxes' one-step returns are named where its default is three.
        one_step = row.name.endswith(("-paper-critic", "-1step")) and "boxes-" in row.name
        assert ("--n-step" in command) == one_step
        # No other recipe flags: each is train.py's default for the cell's pipeline and reward.
        recipe = ("--updates-per-step", "--demo-fraction", "--bc-weight", "--target-entropy")
        assert not set(command) & set(recipe)
    assert table1.CELLS[: 2 * len(table1.PAPER_ROWS)] == tuple(
        f"{name}{suffix}"
        for name in ("state-sparse", "state", "boxes", "pixel", "image", "curl")
        for suffix in ("", "+demos")
    )
    with pytest.raises(ValueError, match="no cell 'nope'"):
        table1.row_of("nope")


def _table(tmp_path: Path, parallel: int) -> list[str]:
    return [
        sys.executable, "-m", "mjx_reach.table1",
        # boxes fails at once (no detector there): the others go on, and the table says so.
        "--cells", "state", "state-sparse", "boxes", "--detector", str(tmp_path / "none"),
        "--seeds", "2", "--episodes", "3", "--num-envs", "2", "--parallel", str(parallel),
        f"--train-flags={TINY}",
        "--out", str(tmp_path / "cells"),
        "--doc", str(tmp_path / "TABLE1.md"),
        "--figure", str(tmp_path / "table1.png"),
    ]  # fmt: skip


def test_cut_short_table_resumes_only_the_missing_cells(tmp_path):
    first_result = tmp_path / "cells" / "state" / table1.RESULT
    # Cut short (as a device call that ends) once the first cell is done.
    table = subprocess.Popen(_table(tmp_path, 1), cwd=ROOT, start_new_session=True)
    deadline = time.monotonic() + 400
    while not first_result.exists() and table.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    assert first_result.exists(), "the first cell never finished"
    os.killpg(table.pid, signal.SIGKILL)
    table.wait()
    kept = first_result.read_bytes()
    assert not (tmp_path / "cells" / "state-sparse" / table1.RESULT).exists()

    # Both missing cells at once: boxes fails while state-sparse runs on.
    done = subprocess.run(_table(tmp_path, 2), cwd=ROOT, capture_output=True, text=True)

    assert done.returncode == 2, done.stderr[-3000:]
    assert "1 cells already finished (state), 2 to run" in done.stdout
    assert "table1: cell boxes failed (exit 2)" in done.stderr
    assert "error: table1: 1 cells failed (boxes)" in done.stderr
    assert (tmp_path / "cells" / "state-sparse" / table1.RESULT).exists()
    assert "table1: state:" not in done.stdout  # not started again
    assert first_result.read_bytes() == kept
    assert math.isfinite(json.loads(kept)["train_wall_clock_s"])
    doc = (tmp_path / "TABLE1.md").read_text()
    rows = [line for line in doc.splitlines() if line.startswith("| ") and "paper 10k" not in line]
    assert len(rows) == len(table1.CELLS)
    assert sum("not run" in row for row in rows) == len(table1.CELLS) - 2
    assert "`python train.py --num-envs 2 --episodes 3 --seeds 2" in doc
    assert "`python train.py --reward sparse --num-envs 2" in doc
    assert (tmp_path / "table1.png").read_bytes()[:4] == b"\x89PNG"


def test_training_time_sums_every_process_of_a_resumed_run():
    # Two processes (the second resumed, its clock from zero again); NaN: evaluation rows.
    wall_clock = np.array([1.0, 2.0, np.nan, 0.5, 3.0, np.nan])
    assert table1.train_seconds(wall_clock) == 5.0


def test_an_unfinished_cell_shows_what_it_reached(tmp_path):
    # Two seeds cut short at 2,400 and 2,500 of 3,000 episodes: the 1k and 2k columns, no 3k.
    run = tmp_path / "cells" / "curl" / table1.RUN
    run.mkdir(parents=True)
    (run.parent / "train.log").write_text("train.py: curl on 1 x gpu (NVIDIA H200)\n")
    (run.parent / "command.txt").write_text("python train.py --pipeline curl --seeds 2\n")
    header = "step,episodes,episodes/seed0,episodes/seed1,episode/success_rate,"
    header += "episode/success_rate/seed0,episode/success_rate/seed1,perf/wall_clock_s"
    rows = ["1,1000,900,1100,0.15,0.1,0.2,10", "2,2050,2100,2000,0.6,0.5,0.7,20"]
    rows.append("3,2450,2400,2500,0.7,0.6,0.8,30")
    (run / "metrics.csv").write_text("\n".join([header, *rows]) + "\n")
    args = table1.Table1Args(
        out=tmp_path / "cells", doc=tmp_path / "TABLE1.md", figure=tmp_path / "t.png"
    )
    table1.write_report(args)
    row = next(line for line in args.doc.read_text().splitlines() if "CURL | no |" in line)
    cells = [c.strip() for c in row.split("|")[1:-1]]
    # 1k: seed 0 first reaches it at 2,100 episodes (50%), seed 1 at 1,100 (20%).
    assert cells[2:5] == ["35.0% (20.0-50.0)", "60.0% (50.0-70.0)", ""]
    assert cells[8] == "unfinished: 70.0% (60.0-80.0) at 2,400-2,500"
    assert cells[10:] == ["30 s so far", "NVIDIA H200"]
    assert (
        "- `curl` (unfinished): `python train.py --pipeline curl --seeds 2`" in args.doc.read_text()
    )


def test_the_figure_puts_every_seed_on_its_own_episodes():
    # Seed 1 succeeds, so its epochs log more episodes; NaN: a greedy evaluation row.
    counts = np.array([[0.0, 0.0], [100.0, 300.0], [200.0, 600.0], [np.nan, np.nan]])
    rates = np.array([[0.0, 0.0], [0.2, 0.6], [0.4, 1.0], [np.nan, np.nan]])
    grid, on_grid = table1.seed_band(counts, rates, points=3)
    np.testing.assert_allclose(grid, [0.0, 100.0, 200.0])  # up to the fewest episodes
    np.testing.assert_allclose(on_grid, [[0.0, 0.0], [0.2, 0.2], [0.4, 0.4]])
