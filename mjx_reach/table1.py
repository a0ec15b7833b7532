"""The paper's Table 1 from one command: every pipeline without and with demonstrations, N seeds.

    python -m mjx_reach.table1                       # the whole grid, 3 seeds, 3,000 episodes
    python -m mjx_reach.table1 --cells curl curl+demos --seeds 2
    python -m mjx_reach.table1 --report-only         # rewrite docs/TABLE1.md from the cells so far

Each cell is one `train.py` run of all its seeds (`--seeds N`, one vmapped program), in
`<out>/<cell>/run`, beside its `command.txt` and `train.log`. A cell is done once its
`<out>/<cell>/result.json` is written; a run cut short (a
device call that ends) resumes from its last checkpoint on the next call, so a call loses at most
the epochs since that checkpoint. The detector cells (`boxes`, `boxes-offset`, `pixel`) share
one detector: the `--detector` given, or one trained once into `<out>/detector`; the
`--true-boxes` cells need none. After every cell the table (`--doc`, default docs/TABLE1.md) and
its figure are rewritten from every finished cell, and from what the unfinished ones have logged
(the milestones they reached, their last figure).

The rows carry no recipe flags: each pipeline's measured recipe is train.py's default
(`runs.sac_config`, `runs.demo_fraction`, `runs.asymmetric_critic`). The paper's 12 cells come
first (its pipelines at those defaults: for `boxes` and `pixel` a critic of the true state, and
for `boxes` 3-step returns, departures from its recipe); the rows after them (`EXTRA_ROWS`) sit
beside the paper's figures of the row each changes: `boxes-paper-critic` and
`pixel-paper-critic` are the paper's recipe exactly, the others depart from it.

Success is counted as the paper does (the share of successes in the last 1,000 training
episodes, sampled policy), read per seed where each seed's episode count first reaches 1/3, 2/3
and all of `--episodes` (the paper's columns are at 10k / 20k / 30k episodes).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shlex
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import tyro

from mjx_reach import logs

ROOT = Path(__file__).resolve().parents[1]
TRAIN_PY = ROOT / "train.py"
RESULT = "result.json"
RUN = "run"  # the train.py run directory inside a cell's
SUCCESS = "episode/success_rate"
TARGET = 0.95  # "episodes to 95%"


@dataclasses.dataclass(frozen=True)
class Row:
    """A row of the table: the pipeline flags of our `train.py` run, and the paper's figures."""

    name: str
    label: str
    flags: tuple[str, ...]
    paper: tuple[float, float, float] | None
    """No imitation, at 10k / 20k / 30k episodes (%); None where the paper has no figure. A row
    that is not the paper's carries the figures of the paper's row it changes."""
    paper_demos: tuple[float, float, float] | None
    """The same with imitation."""
    detector: bool = False


# Only what each row is, not how it trains: every recipe (updates per env step, the demos'
# share, cloning) is train.py's default for that pipeline and reward (`runs.sac_config`).
PAPER_ROWS = (
    Row("state-sparse", "ball coordinates, sparse reward", ("--reward", "sparse"),
        (3.5, 5.2, 6.6), None),
    Row("state", "ball coordinates, continuous reward", (), (98.2, 99.9, 99.9), None),
    Row("boxes", "distance between two boxes", ("--pipeline", "boxes"),
        (31.3, 42.7, 55.4), None, detector=True),
    Row("pixel", "only the ball's box coordinates", ("--pipeline", "pixel"),
        (45.2, 78.1, 82.0), (73.1, 82.2, 85.2), detector=True),
    Row("image", "raw image", ("--pipeline", "image"), (6.1, 7.1, 6.4), (70.6, 79.9, 81.3)),
    Row("curl", "raw image + CURL", ("--pipeline", "curl"), (1.4, 0.7, 2.1), (91.2, 97.6, 98.3)),
)  # fmt: skip
EXTRA_ROWS = (
    Row("boxes-paper-critic", "the paper's recipe: box distance, critic reading what the actor "
        "does, one-step returns",
        ("--pipeline", "boxes", "--asymmetric-critic", "False", "--n-step", "1"),
        (31.3, 42.7, 55.4), None, detector=True),
    Row("boxes-1step", "box distance, one-step returns (the paper's) with a critic of the state",
        ("--pipeline", "boxes", "--n-step", "1"), (31.3, 42.7, 55.4), None, detector=True),
    Row("pixel-paper-critic", "the paper's critic: the ball's pixel, critic reading what the "
        "actor does", ("--pipeline", "pixel", "--asymmetric-critic", "False"), (45.2, 78.1, 82.0),
        (73.1, 82.2, 85.2), detector=True),
    Row("boxes-offset", "not the paper's: signed head-to-ball box offset",
        ("--pipeline", "boxes-offset"), (31.3, 42.7, 55.4), None, detector=True),
    Row("boxes-truth", "diagnostic: box distance from the true boxes",
        ("--pipeline", "boxes", "--true-boxes"), (31.3, 42.7, 55.4), None),
    Row("boxes-truth-1step", "diagnostic: box distance from the true boxes, one-step returns",
        ("--pipeline", "boxes", "--true-boxes", "--n-step", "1"), (31.3, 42.7, 55.4), None),
    Row("boxes-truth-paper-critic", "diagnostic: box distance from the true boxes, the paper's "
        "recipe", ("--pipeline", "boxes", "--true-boxes", "--asymmetric-critic", "False",
        "--n-step", "1"), (31.3, 42.7, 55.4), None),
    Row("boxes-offset-truth", "diagnostic: box offset from the true boxes",
        ("--pipeline", "boxes-offset", "--true-boxes"), (31.3, 42.7, 55.4), None),
    Row("pixel-truth", "diagnostic: the ball's pixel from the true boxes",
        ("--pipeline", "pixel", "--true-boxes"), (45.2, 78.1, 82.0), (73.1, 82.2, 85.2)),
    Row("pixel-truth-paper-critic", "diagnostic: the ball's pixel from the true boxes, the "
        "paper's critic", ("--pipeline", "pixel", "--true-boxes", "--asymmetric-critic", "False"),
        (45.2, 78.1, 82.0), (73.1, 82.2, 85.2)),
    Row("image-aug", "not the paper's: raw image, randomly shifted (DrQ)",
        ("--pipeline", "image-aug"), (6.1, 7.1, 6.4), (70.6, 79.9, 81.3)),
)  # fmt: skip
"""Rows beside the paper's, compared with the paper's figures of the row each changes.
`boxes` and `pixel` train with a critic of the true state by default
(`pipelines.Pipeline.asymmetric_critic`), and `boxes` from 3-step returns (`Pipeline.n_step`),
so their paper rows do too; the `-paper-critic` rows are the paper's own critic, which reads
what the actor observes, and for `boxes` its one-step returns (`boxes-paper-critic` and
`pixel-paper-critic` are its recipe exactly); the `-1step` rows are `boxes` with the critic of
the state but the paper's one-step returns. The others depart from it (how: docs/RESULTS.md)."""
ROWS = PAPER_ROWS + EXTRA_ROWS
DEMO_FLAGS = ("--demo-mode", "separate")
"""With demonstrations: their own buffer, a fixed share of every batch (docs/RESULTS.md)."""
CELLS = tuple(f"{row.name}{suffix}" for row in ROWS for suffix in ("", "+demos"))


@dataclasses.dataclass(frozen=True)
class Table1Args:
    """Run the paper's Table 1 (every pipeline x imitation, N seeds) and write it as Markdown."""

    cells: tuple[str, ...] = CELLS
    """Cells to run (default every cell): a row name (the paper's state-sparse, state, boxes, pixel,
    image, curl; then boxes-paper-critic, boxes-1step, pixel-paper-critic, boxes-offset,
    boxes-truth, boxes-truth-1step, boxes-truth-paper-critic, boxes-offset-truth, pixel-truth,
    pixel-truth-paper-critic, image-aug), with `+demos` for its imitation cell."""
    seeds: int = 3
    """Independent agents per cell (vmapped in one program)."""
    episodes: int = 3_000
    """Training episodes per seed; the table reads 1/3, 2/3 and all of them."""
    num_envs: int = 64
    """Envs per seed."""
    demos: int = 256
    """Expert episodes of every `+demos` cell."""
    detector: Path | None = None
    """Trained detector of the boxes and pixel cells; default: train one into <out>/detector."""
    detector_flags: str = "--steps 20000 --batch-size 256 --learning-rate 3e-3"
    """Flags of `python -m mjx_reach.detector train` when it trains the shared detector (default:
    the detector of docs/RESULTS.md, AP@0.5 0.985 head, 0.988 ball); pass as
    --detector-flags='...'."""
    train_flags: str = "--checkpoint-every 5"
    """More train.py flags for every cell, after (so overriding) the row's own; pass as
    --train-flags='...'."""
    out: Path = Path("runs/table1")
    """Where the cells' run directories go."""
    doc: Path = Path("docs/TABLE1.md")
    """The Markdown table to write."""
    figure: Path = Path("docs/table1.png")
    """The figure to write (a panel per row, seeds shaded)."""
    parallel: int = 1
    """Cells run at once, sharing the device (each allocates what it uses, not XLA's default 75%:
    the 3-seed state run peaked at 1.8 GB, the one-seed curl run at 5.1 GB; docs/PERFORMANCE.md)."""
    report_only: bool = False
    """Run nothing: rewrite the table and figure from the cells so far."""


def row_of(cell: str) -> Row:
    name = cell.removesuffix("+demos")
    for row in ROWS:
        if row.name == name:
            return row
    raise ValueError(f"--cells: no cell {cell!r}; the cells are {', '.join(CELLS)}")


def cell_command(cell: str, args: Table1Args, detector: Path | None) -> list[str]:
    """The train.py command line of a fresh `cell` (without --logdir)."""
    row = row_of(cell)
    command = [
        "python", "train.py", *row.flags,
        "--num-envs", str(args.num_envs),
        "--episodes", str(args.episodes),
        "--seeds", str(args.seeds),
    ]  # fmt: skip
    if cell.endswith("+demos"):
        command += ["--demos", str(args.demos), *DEMO_FLAGS]
    if row.detector:
        command += ["--detector", str(detector)]
    return command + shlex.split(args.train_flags)


def run_table(args: Table1Args) -> None:
    """Run every missing cell of `args.cells` (`parallel` at a time), then write the table."""
    cells = list(dict.fromkeys(args.cells))
    for cell in cells:
        row_of(cell)
    if args.seeds < 1 or args.episodes < 3 or args.parallel < 1:
        raise ValueError("--seeds and --parallel must be >= 1 and --episodes >= 3")
    args.out.mkdir(parents=True, exist_ok=True)
    todo = [c for c in cells if not (args.out / c / RESULT).exists()]
    if args.report_only:
        todo = []
    done = [c for c in cells if c not in todo]
    if done and todo:
        print(f"table1: {len(done)} cells already finished ({', '.join(done)}), {len(todo)} to run")
    # The cells that need no detector run while the shared one trains.
    todo.sort(key=lambda c: row_of(c).detector)
    detector, training = args.detector, None
    if detector is None and any(row_of(c).detector for c in todo):
        detector, training = _shared_detector(args)
    running: list[tuple[str, subprocess.Popen, float]] = []
    failed: list[str] = []
    while todo or running:
        if training is not None and training.poll() is not None:
            if training.returncode != 0:
                raise RuntimeError(f"table1: the shared detector's training failed: {detector}.log")
            training = None
        while todo and len(running) < args.parallel:
            if row_of(todo[0]).detector and training is not None:
                break
            cell = todo.pop(0)
            running.append((cell, _start(cell, args, detector), time.perf_counter()))
        time.sleep(0.5)
        for item in list(running):
            cell, process, start = item
            if process.poll() is None:
                continue
            running.remove(item)
            log = args.out / cell / "train.log"
            if process.returncode != 0:  # reported now; the other cells go on
                failed.append(cell)
                print(
                    f"table1: cell {cell} failed (exit {process.returncode}), its log {log} "
                    f"ends:\n{_log_tail(log)}",
                    file=sys.stderr,
                )
                continue
            result = cell_result(
                args.out / cell, args.episodes, time.perf_counter() - start, args.parallel
            )
            (args.out / cell / RESULT).write_text(json.dumps(result, indent=2))
            print(
                f"table1: {cell} done: {_cell_text(result['at'][-1])} at {args.episodes} episodes"
            )
            write_report(args)
    write_report(args)
    if failed:
        raise RuntimeError(
            f"table1: {len(failed)} cells failed ({', '.join(failed)}): their train.log says why; "
            "the table holds the others"
        )


def _log_tail(log: Path, lines: int = 15) -> str:
    """A train.log's last lines, without the progress bar's redraws."""
    if not log.exists():
        return ""
    text = [line.rsplit("\r", 1)[-1] for line in log.read_text().splitlines()]
    return "\n".join([line for line in text if "%|" not in line][-lines:])


def _shared_detector(args: Table1Args) -> tuple[Path, subprocess.Popen | None]:
    """The shared detector's path, and its training process where it is not trained yet."""
    path = (args.out / "detector").absolute()
    if (path / "eval.json").exists():  # written once training and its report are done
        return path, None
    print(f"table1: training the shared detector into {path} (log: {path}.log)")
    command = [
        sys.executable, "-m", "mjx_reach.detector", "train", "--out", str(path), "--overwrite",
        *shlex.split(args.detector_flags),
    ]  # fmt: skip
    log = open(f"{path}.log", "w")  # noqa: SIM115 (the child holds it; closed with it)
    return path, subprocess.Popen(
        command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=_child_env()
    )


def _child_env() -> dict[str, str]:
    """A child's environment. XLA takes 75% of a GPU at start-up by default; the children may
    share it (`--parallel`, the detector's training beside the cells) in unequal shares, so each
    allocates what it uses."""
    return {**os.environ, "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}


def _start(cell: str, args: Table1Args, detector: Path | None) -> subprocess.Popen:
    """Start (or resume, from its last checkpoint) the train.py run of `cell`."""
    cell_dir = (args.out / cell).absolute()
    logdir = cell_dir / RUN
    command = cell_command(cell, args, detector)
    resume = (logdir / "checkpoints").is_dir() and any((logdir / "checkpoints").iterdir())
    if resume:
        argv = ["--resume", "--logdir", str(logdir), "--episodes", str(args.episodes)]
        print(f"table1: {cell}: resuming {logdir}")
    else:
        # Nothing saved yet: whatever a cut-short start left there goes.
        argv = [*command[2:], "--logdir", str(logdir), "--overwrite"]
        print(f"table1: {cell}: {' '.join(command)}")
    cell_dir.mkdir(parents=True, exist_ok=True)
    (cell_dir / "command.txt").write_text(" ".join(command) + "\n")
    log = open(cell_dir / "train.log", "a")  # noqa: SIM115 (the child holds it; closed with it)
    return subprocess.Popen(
        [sys.executable, str(TRAIN_PY), *argv], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
        env=_child_env(),
    )  # fmt: skip


def seed_curves(columns: dict[str, np.ndarray], key: str) -> np.ndarray:
    """(rows, seeds) of `key` from a run's metrics: its per-seed columns, or the one column."""
    per_seed = logs.seed_values(columns, key)
    return columns[key][:, None] if per_seed is None else per_seed


def episodes_to_target(counts: np.ndarray, rates: np.ndarray, window: int) -> list[float | None]:
    """Per seed, the episodes of the first epoch at >= `TARGET` success with a full `window`
    of episodes behind it; None where no epoch is. `counts`, `rates`: (epochs, seeds)."""
    reached = (rates >= TARGET) & (counts >= window)
    return [
        float(counts[np.argmax(reached[:, k]), k]) if reached[:, k].any() else None
        for k in range(rates.shape[1])
    ]


def _last_logged(column: np.ndarray) -> float:
    """A metric's last value, past the rows that did not log it (NaN in metrics.csv)."""
    return float(column[np.isfinite(column)][-1])


def train_seconds(wall_clock: np.ndarray) -> float:
    """A run's training time from its `perf/wall_clock_s` column, summed over the processes that
    trained it: each resumed process counts from zero again (and a resume drops the rows past its
    checkpoint, so epochs trained twice count once). NaN rows (the greedy evaluation's) are
    skipped."""
    wall_clock = wall_clock[np.isfinite(wall_clock)]
    ends = np.append(wall_clock[1:] < wall_clock[:-1], True)  # a process's last row
    return float(wall_clock[ends].sum())


def cell_result(cell_dir: Path, episodes: int, wall_s: float, parallel: int) -> dict:
    """Per-seed success at 1/3, 2/3 and all of `episodes`, episodes to 95%, greedy evaluation,
    wall clock and card of a finished cell that ran beside up to `parallel - 1` others."""
    columns = logs.read_metrics(cell_dir / RUN / logs.CSV_NAME)
    counts, rates = seed_curves(columns, "episodes"), seed_curves(columns, SUCCESS)
    at = milestone_rates(counts, rates, episodes)
    # A full window of 1,000 episodes (or the run's own, when shorter) before a rate counts.
    to_target = episodes_to_target(counts, rates, min(1000, episodes))
    greedy = columns.get("eval/success_rate")
    return {
        "command": (cell_dir / "command.txt").read_text().strip(),
        "seeds": rates.shape[1],
        "episodes": episodes,
        "at": at,
        "episodes_to_95": to_target,
        "greedy_eval": None if greedy is None else _last_logged(greedy),
        "wall_clock_s": wall_s,  # the last process's, compiling and evaluating included
        "train_wall_clock_s": train_seconds(columns["perf/wall_clock_s"]),
        "parallel": parallel,
        "card": _card(cell_dir),
    }


def milestone_rates(counts: np.ndarray, rates: np.ndarray, episodes: int) -> list[list | None]:
    """Per seed, the success at its first logged epoch with 1/3, 2/3 and all of `episodes`
    episodes; None for a milestone some seed has not reached (a cell cut short).
    `counts`, `rates`: (epochs, seeds)."""
    at = []
    for milestone in (episodes / 3, 2 * episodes / 3, episodes):
        reached = counts >= milestone - 1e-9
        row = np.argmax(reached, axis=0)
        at.append(rates[row, np.arange(rates.shape[1])].tolist() if reached.any(0).all() else None)
    return at


def partial_result(cell_dir: Path, episodes: int) -> dict | None:
    """What a cell cut short before its end has logged (its milestones so far, its last
    figure) and its command; None if it logged no epoch."""
    path = cell_dir / RUN / logs.CSV_NAME
    if not path.exists():
        return None
    columns = logs.read_metrics(path)
    if "episodes" not in columns or SUCCESS not in columns:
        return None
    counts, rates = seed_curves(columns, "episodes"), seed_curves(columns, SUCCESS)
    logged = np.isfinite(counts).all(axis=1) & np.isfinite(rates).all(axis=1)
    if not logged.any():
        return None
    counts, rates = counts[logged], rates[logged]
    command = cell_dir / "command.txt"
    return {
        "command": command.read_text().strip() if command.exists() else None,
        "at": milestone_rates(counts, rates, episodes),
        "last_episodes": (float(counts[-1].min()), float(counts[-1].max())),
        "last": rates[-1].tolist(),
        "train_wall_clock_s": train_seconds(columns["perf/wall_clock_s"]),
        "card": _card(cell_dir),
    }


def _card(cell_dir: Path) -> str:
    """The device train.log names (`on 1 x gpu (NVIDIA H200)`), the last process's."""
    log = (cell_dir / "train.log").read_text() if (cell_dir / "train.log").exists() else ""
    card = re.findall(r"on \d+ x \w+ \(([^)]*)\)", log)
    return card[-1] if card else "unknown"


def _cell_text(rates: list[float] | None) -> str:
    if rates is None:  # a milestone not reached
        return ""
    values = 100 * np.asarray(rates)
    if values.size == 1:
        return f"{values[0]:.1f}%"
    return f"{values.mean():.1f}% ({values.min():.1f}-{values.max():.1f})"


def _range_text(bounds: tuple[float, float]) -> str:
    low, high = bounds
    return f"{low:,.0f}" if low == high else f"{low:,.0f}-{high:,.0f}"


def _paper_text(figures: tuple[float, float, float] | None) -> list[str]:
    return ["" for _ in range(3)] if figures is None else [f"{f:.1f}%" for f in figures]


def write_report(args: Table1Args) -> None:
    """Write `args.doc` and `args.figure` from every cell under `args.out`: the finished ones,
    and what the unfinished ones (cut short, or still running) have logged."""
    results = {}
    for cell in CELLS:
        path = args.out / cell / RESULT
        if path.exists():
            results[cell] = json.loads(path.read_text())
    e = args.episodes
    marks = [f"{m:,.0f}" for m in (e / 3, 2 * e / 3, e)]
    lines = [
        "# Table 1, reproduced",
        "",
        "Written by `python -m mjx_reach.table1`: success over the last 1,000 training episodes "
        "(the sampled policy, as the paper counts it), mean over seeds (min-max), at our "
        f"{' / '.join(marks)} episodes beside the paper's 10k / 20k / 30k. Greedy: the greedy "
        "policy on fresh episodes at the end (where the run measured it). Episodes to 95%: the "
        "first epoch with a full window of episodes at >= 95%, mean over the seeds that reached "
        "it. Training time: the seconds the cell's train.py processes spent training, their "
        "compiles included and their start-up and final evaluation not, summed over the device "
        "calls it took; in brackets, how many cells shared the device at most (`--parallel`). "
        "An unfinished cell (cut short, or still running) gives the milestones it reached, and "
        "its last figure with its seeds' episodes. "
        "Every row trains with train.py's default recipe for its pipeline, which for `boxes` and "
        "`pixel` gives the critic the true state (the actor reads what the paper's pipeline "
        "observes), a departure from the paper's recipe; the rows marked \"the paper's critic\" "
        "train its own critic (the first two of them are its recipe exactly). The other rows "
        "after the paper's six depart from it (docs/RESULTS.md says how); their paper columns are "
        "those of the paper's row each changes.",
        "",
        f"| row | demos | ours {marks[0]} | {marks[1]} | {marks[2]} | paper 10k | 20k | 30k "
        "| episodes to 95% | greedy | training time | card |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    partials = {
        cell: partial
        for cell in CELLS
        if cell not in results and (partial := partial_result(args.out / cell, e)) is not None
    }
    for cell in CELLS:
        row, demos = row_of(cell), cell.endswith("+demos")
        paper = _paper_text(row.paper_demos if demos else row.paper)
        result, partial = results.get(cell), partials.get(cell)
        if result is None and partial is None:
            ours, extra = ["not run"] * 3, ["", "", "", ""]
        elif result is None:  # cut short or running: the milestones it reached, its last epoch
            ours = [_cell_text(r) for r in partial["at"]]
            last, at = _cell_text(partial["last"]), _range_text(partial["last_episodes"])
            extra = [
                f"unfinished: {last} at {at}",
                "",
                f"{partial['train_wall_clock_s']:.0f} s so far",
                partial["card"],
            ]
        else:
            ours = [_cell_text(r) for r in result["at"]]
            reached = [x for x in result["episodes_to_95"] if x is not None]
            n = len(result["episodes_to_95"])
            to95 = f"{np.mean(reached):,.0f} ({len(reached)}/{n})" if reached else f"no (0/{n})"
            greedy = result["greedy_eval"]
            extra = [
                to95,
                "" if greedy is None else f"{100 * greedy:.1f}%",
                f"{result['train_wall_clock_s']:.0f} s ({result.get('parallel', '?')})",
                result["card"],
            ]
        lines.append(
            f"| {row.label} | {'yes' if demos else 'no'} | "
            + " | ".join([*ours, *paper, *extra])
            + " |"
        )
    lines += [
        "",
        f"The cells' results and curves are in `{args.out}` (rewrite this page from them: "
        f"`python -m mjx_reach.table1 --report-only --out {args.out}`). The commands (each "
        "cell's run directory holds its `command.txt` and `train.log`):",
        "",
    ]
    for cell in CELLS:
        if cell in results:
            lines.append(f"- `{cell}`: `{results[cell]['command']}`")
        elif partials.get(cell, {}).get("command"):
            lines.append(f"- `{cell}` (unfinished): `{partials[cell]['command']}`")
    lines += ["", f"![success over episodes, a panel per row]({args.figure.name})", ""]
    args.doc.parent.mkdir(parents=True, exist_ok=True)
    args.doc.write_text("\n".join(lines))
    _plot(args, results, set(partials))


def seed_band(counts: np.ndarray, rates: np.ndarray, points: int = 200) -> tuple:
    """Every seed's success on one grid of episodes, up to the fewest any seed ran: (grid,
    (points, seeds)). Seeds that succeed end their episodes sooner and log more of them per
    epoch, so their rows do not line up. `counts`, `rates`: (epochs, seeds)."""
    logged = np.isfinite(counts).all(axis=1) & np.isfinite(rates).all(axis=1)
    counts, rates = counts[logged], rates[logged]
    grid = np.linspace(0.0, counts[-1].min(), points)
    on_grid = [np.interp(grid, counts[:, k], rates[:, k]) for k in range(rates.shape[1])]
    return grid, np.stack(on_grid, axis=1)


def _plot(args: Table1Args, results: dict, unfinished: set[str]) -> None:
    """The figure: a panel per row, the finished cells' curves solid and the `unfinished`
    ones (cells with an epoch logged but no result) dashed."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    panels = -(-len(ROWS) // 2)  # per line of the figure's two
    figure = Figure(figsize=(4.0 * panels, 6.5), dpi=110)
    FigureCanvasAgg(figure)
    for i, row in enumerate(ROWS):
        axes = figure.add_subplot(2, panels, i + 1)
        for suffix, colour in (("", "tab:blue"), ("+demos", "tab:orange")):
            cell = row.name + suffix
            path = args.out / cell / RUN / logs.CSV_NAME
            if cell not in results and cell not in unfinished:
                continue
            columns = logs.read_metrics(path)
            x, rates = seed_band(seed_curves(columns, "episodes"), seed_curves(columns, SUCCESS))
            label = "with demos" if suffix else "no demos"
            finished = cell in results
            label += "" if finished else " (unfinished)"
            style = "-" if finished else "--"
            axes.plot(x, rates.mean(axis=1), style, color=colour, label=label)
            axes.fill_between(x, rates.min(axis=1), rates.max(axis=1), color=colour, alpha=0.2)
        axes.set_title(textwrap.fill(row.label, 44), fontsize=9)  # long labels on two lines
        axes.set_ylim(-0.02, 1.02)
        axes.set_xlabel("episodes")
        axes.set_ylabel("success rate")
        axes.grid(True, alpha=0.3)
        if axes.lines:
            axes.legend(fontsize=7)
    figure.tight_layout()
    args.figure.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.figure, format="png")


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(Table1Args, args=argv, prog="python -m mjx_reach.table1")
    try:
        run_table(args)
    except (ValueError, RuntimeError, subprocess.CalledProcessError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"table1: wrote {args.doc} and {args.figure}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
