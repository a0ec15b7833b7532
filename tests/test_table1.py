"""`python -m mjx_reach.table1`: every cell's command is one train.py accepts; a tiny table
(3 cells, 2 seeds, a few episodes) cut short after its first cell resumes, runs only the missing
cells (one of which fails without stopping the other), and writes the whole Markdown table and
its figure.

The run's cells are train.py processes on the CPU test shapes of tests/test_cli.py (2 envs, never
updating SAC): this checks the runner, not learning. The `state` cell builds test_cli's tiny run's
programs, which the suite's compile cache (conftest) holds once test_cli has run.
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
# test_cli's TINY flags, its greedy evaluation of 2 episodes and its replay of 1,000 included.
TINY = (
    "--steps-per-epoch 50 --batch-size 8 --updates-per-step 1 --checkpoint-every 1 "
    "--eval-episodes 2 --buffer-size 1000"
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
        assert run.true_boxes == row.name.endswith("-truth")
        # No recipe flags: each is train.py's default for the cell's pipeline and reward.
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
    # The metrics' last row is the greedy evaluation's, which has no wall clock of its own.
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
