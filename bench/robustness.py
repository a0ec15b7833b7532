"""Issue 18's robustness table: the greedy policy of every seed of saved runs, scored on the clean
scene and under each randomisation part alone and all together, at the training preset's ranges
and wider.

    python bench/robustness.py runs/curl-clean runs/curl-random --out runs/robustness.jsonl
    python bench/robustness.py clean=runs/a random=runs/b --conditions clean light "all x1.5"
    python bench/robustness.py --report runs/gpu/robustness_*.jsonl   # the table alone
    python bench/robustness.py runs/b --policy sampled --conditions clean all  # a column beside

A run is a `train.py` run directory (or its `checkpoints/` folder), `LABEL=DIR` to name its
column (default: `clean-trained`, or the preset it was trained with, e.g. `default-trained`).
Runs given one label are the seeds of one column (one-seed runs trained side by side, each its
own process, as `bench/gpu_robustness.sh` does): they must have been trained with the same ranges.
The conditions (`conditions()`): `clean`; each part of `randomize.GROUPS` alone at the `default`
preset's ranges (the distractor, which `default` leaves out, at the `distractor` preset's), and
the same at `--wide` (1.5) times them; `all` (the `default` preset) at 1x and `--wide`. Every
condition plays the same episodes (`--seed`: the same initial poses and balls), `--episodes` of
them for every seed of every run.

Every run and condition is scored in this one process. A condition changes only the env's static
config, so each is one compiled program, shared by every run whose env is otherwise the same (the
clean-trained and randomised-trained runs of one command): `--compile-threads` compile them side
by side, ahead of time, from the runs' shapes, while the runs' checkpoints are restored and the
first conditions run. With `--wait`, compiling starts once a run's `config.json` exists (written
by `train.py` after its init) and its checkpoint is read once `<run>/train.exit` holds train.py's
exit status, so the programs compile while the run still trains (`bench/gpu_robustness.sh`).

One JSON line per (run, condition) is appended to `--out` as each finishes (a call cut short
keeps what finished; pairs already there are skipped), plus one per run with its training curve's
episodes to 95% (`metrics.csv`). The Markdown table (conditions x runs, success mean and min-max
over seeds) is printed from those lines; `--report FILE...` prints it from them alone.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import sys
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from mjx_reach import (
    checkpoint,
    compilation,
    evaluation,
    logs,
    randomize,
    runs,
    table1,
    training,
)
from mjx_reach.randomize import RandomizeConfig

EXIT_FILE = "train.exit"
"""With --wait: the file in a run directory that holds train.py's exit status once it ended."""
WIDE = 1.5  # the wider-than-training scale of the table
CLEAN = "clean"
ALL = "all"


@dataclasses.dataclass(frozen=True)
class Condition:
    """Frames to evaluate under: `parts` of `preset` (all of it if empty) times `scale`."""

    part: str
    """`clean`, `all`, or a `randomize.GROUPS` part."""
    preset: str
    parts: tuple[str, ...]
    scale: float = 1.0

    @property
    def name(self) -> str:
        return self.part if self.scale == 1.0 else f"{self.part} x{self.scale:g}"

    @property
    def ranges(self) -> RandomizeConfig:
        return randomize.resolve(self.preset, self.scale, self.parts)


def conditions(wide: float = WIDE) -> tuple[Condition, ...]:
    """The table's rows: clean, then every part alone and all together at 1x, then at `wide`."""
    rows = []
    for scale in (1.0, wide):
        rows += [
            Condition(part, "distractor" if part == "distractor" else "default", (part,), scale)
            for part in randomize.GROUPS
        ]
        rows.append(Condition(ALL, "default", (), scale))
    return (Condition(CLEAN, "off", ()), *rows)


def pick(names: Sequence[str], wide: float = WIDE) -> tuple[Condition, ...]:
    """The conditions named (`clean`, `light`, `all x1.5`, ...), in the table's order."""
    every = conditions(wide)
    unknown = sorted(set(names) - {c.name for c in every})
    if unknown:
        raise ValueError(
            f"unknown conditions {unknown}; the conditions: {', '.join(c.name for c in every)}"
        )
    return tuple(c for c in every if c.name in names)


def within(ranges: RandomizeConfig, trained: RandomizeConfig) -> bool:
    """Whether every range of `ranges` is inside `trained`'s (a condition met in training)."""
    return all(
        getattr(ranges, f.name) <= getattr(trained, f.name)
        for f in dataclasses.fields(RandomizeConfig)
    )


def preset_name(ranges: RandomizeConfig) -> str:
    """The `randomize.PRESETS` name of `ranges`, or `custom`."""
    return next((name for name, p in randomize.PRESETS.items() if p == ranges), "custom")


@dataclasses.dataclass(frozen=True)
class Run:
    label: str
    directory: Path
    trainer: training.Trainer
    """The run's own, with a renderer that runs on this machine."""

    @property
    def checkpoints(self) -> Path:
        return checkpoint.checkpoint_dir(self.directory)

    def under(self, condition: Condition) -> training.Trainer:
        """The run's trainer, its env's frames randomised as `condition` asks, and its training
        seed (which the greedy program does not read: its episodes come from `--seed`) set to
        0, so one-seed runs of one command share each program."""
        env_config = dataclasses.replace(self.trainer.env_config, randomize=condition.ranges)
        config = dataclasses.replace(self.trainer.config, seed=0)
        return dataclasses.replace(self.trainer, config=config, env_config=env_config)


def _key(run: Run) -> str:
    """A run's `path` in its records."""
    return str(run.directory.absolute())


def run_directory(spec: str) -> tuple[str | None, Path]:
    """(label or None, run directory) of a `[LABEL=]DIR` argument."""
    label, _, path = spec.rpartition("=")
    directory = Path(path)
    if directory.name == checkpoint.CHECKPOINT_SUBDIR:
        directory = directory.parent
    return label or None, directory


def load_run(spec: str, wait_s: float | None = None) -> Run:
    """The run of a `[LABEL=]DIR` argument, from its `config.json` (waited for up to `wait_s`
    seconds, while train.py has not exited) or else the config of its latest checkpoint."""
    label, directory = run_directory(spec)
    saved = directory / "config.json"
    if wait_s is not None:
        _wait_for(saved, directory, wait_s, "its config.json")
    if saved.exists():
        config = json.loads(saved.read_text())
    else:
        config = checkpoint.load_config(checkpoint.checkpoint_dir(directory))
    trainer = runs.on_this_backend(runs.trainer_from_json(config, directory))
    trained = trainer.env_config.randomize
    default = "clean-trained" if not trained.enabled else f"{preset_name(trained)}-trained"
    return Run(label or default, directory, trainer)


def _wait_for(path: Path, directory: Path, wait_s: float, what: str) -> None:
    """Until `path` exists; RuntimeError once train.py has exited without it, or after `wait_s`."""
    exit_file = directory / EXIT_FILE
    deadline = time.monotonic() + wait_s
    while not path.exists():
        if exit_file.exists() and path != exit_file:
            raise RuntimeError(
                f"{directory}: train.py exited (status {exit_file.read_text().strip()}) "
                f"without writing {what}"
            )
        if time.monotonic() > deadline:
            raise RuntimeError(f"{directory}: no {what} after {wait_s:.0f} s")
        time.sleep(1.0)


def make_program(trainer: training.Trainer, episodes: int, seed: int, policy: str = "greedy"):
    """`evaluation.greedy_program` on the episodes of key `seed` (as `train.py eval`), or with
    `policy="sampled"` the same episodes with actions sampled from the policy as in training."""
    key = jax.random.key(seed)
    if policy == "greedy":
        return evaluation.greedy_program(trainer, episodes, key)
    return jax.jit(
        lambda agents: evaluation.evaluate_agents(
            trainer, agents, episodes, key, deterministic=False
        )
    )


def compile_program(
    trainer: training.Trainer,
    abstract_agents: Any,
    episodes: int,
    seed: int,
    policy: str = "greedy",
    compiler_options: dict[str, Any] | None = None,
):
    """(compiled program, seconds to trace, lower and compile it) from the agents' shapes."""
    start = time.perf_counter()
    lowered = make_program(trainer, episodes, seed, policy).lower(abstract_agents)
    compiled = lowered.compile(compiler_options=compiler_options)
    return compiled, time.perf_counter() - start


def abstract_agents(trainer: training.Trainer) -> Any:
    """Shapes and dtypes of the run's agents (seed axis first), as its checkpoint holds them."""
    return runs.state_shapes(trainer).agent


def training_record(run: Run) -> dict[str, Any] | None:
    """The run's training curve's figures per seed (None without a `metrics.csv`): episodes to
    95% (the first epoch with a full window at >= 95%, as `mjx_reach.table1` counts it) and
    the last epoch's success."""
    path = run.directory / logs.CSV_NAME
    if not path.exists():
        return None
    columns = logs.read_metrics(path)
    counts = table1.seed_curves(columns, "episodes")
    rates = table1.seed_curves(columns, table1.SUCCESS)
    epochs = np.isfinite(counts[:, 0])  # the greedy evaluation's row has no episode count
    counts, rates = counts[epochs], rates[epochs]
    to_target = table1.episodes_to_target(counts, rates, run.trainer.config.success_window)
    return {
        "record": "training",
        "run": run.label,
        "path": _key(run),
        "trained": dataclasses.asdict(run.trainer.env_config.randomize),
        "episodes_to_95": to_target,
        "episodes": counts[-1].tolist(),
        "final_success": rates[-1].tolist(),
        "wall_clock_s": float(columns["perf/wall_clock_s"][epochs][-1]),
    }


def done_pairs(path: Path) -> set[tuple[str, str, str]]:
    """(run directory, condition, policy) already in the JSON lines file `path` (condition
    `training`: the run's training record)."""
    return {(r["path"], r.get("condition", "training"), _policy(r)) for r in read_records([path])}


def _policy(record: dict[str, Any]) -> str:
    """How a record's policy acted: `greedy` (records from before the field) or `sampled`."""
    return record.get("policy", "greedy")


def check_labels(loaded: Sequence[Run]) -> None:
    """ValueError unless the runs that share a label (the seeds of one column) are distinct and
    were trained with the same ranges."""
    by_label: dict[str, list[Run]] = {}
    for run in loaded:
        by_label.setdefault(run.label, []).append(run)
    for label, group in by_label.items():
        if len({run.directory.absolute() for run in group}) < len(group):
            raise ValueError(f"{label}: the same run directory is named twice")
        if len({run.trainer.env_config.randomize for run in group}) > 1:
            raise ValueError(
                f"{label}: its runs were trained with different ranges, so they are not seeds "
                "of one column: name them LABEL=DIR with labels of their own"
            )


def read_records(paths: Iterable[Path]) -> list[dict[str, Any]]:
    records = []
    for path in paths:
        if path.exists():
            lines = path.read_text().splitlines()
            records += [json.loads(line) for line in lines if line.startswith("{")]
    return records


def append(path: Path, record: dict[str, Any]) -> None:
    with path.open("a") as f:
        f.write(json.dumps(record) + "\n")


def evaluate_runs(
    specs: Sequence[str],
    chosen: Sequence[Condition],
    out: Path,
    episodes: int,
    seed: int,
    threads: int = 2,
    wait_s: float | None = None,
    policy: str = "greedy",
) -> None:
    """Score every run of `specs` under every condition of `chosen`, appending to `out` (the
    arguments are `main`'s flags)."""
    recorded = done_pairs(out)
    done = {(path, condition) for path, condition, p in recorded if p == policy}
    curves_done = {path for path, condition, _ in recorded if condition == "training"}
    out.parent.mkdir(parents=True, exist_ok=True)
    device = jax.devices()[0].device_kind
    with concurrent.futures.ThreadPoolExecutor(max_workers=threads) as pool:
        loaded = [load_run(spec, wait_s) for spec in specs]
        check_labels(loaded)
        # One program per distinct env, compiled ahead from the shapes, in the table's order.
        programs: dict[training.Trainer, concurrent.futures.Future] = {}
        shapes = {}
        for condition in chosen:
            for run in loaded:
                trainer = run.under(condition)
                if (_key(run), condition.name) in done or trainer in programs:
                    continue
                if run.directory not in shapes:
                    shapes[run.directory] = abstract_agents(run.trainer)
                programs[trainer] = pool.submit(
                    compile_program, trainer, shapes[run.directory], episodes, seed, policy
                )
        print(f"robustness: compiling {len(programs)} programs ({threads} at a time)", flush=True)
        for run in loaded:
            todo = [c for c in chosen if (_key(run), c.name) not in done]
            if wait_s is not None:
                _wait_for(run.directory / EXIT_FILE, run.directory, wait_s, EXIT_FILE)
                status = (run.directory / EXIT_FILE).read_text().strip()
                if status != "0":
                    raise RuntimeError(f"{run.directory}: train.py exited with status {status}")
            record = training_record(run)
            if record is not None and _key(run) not in curves_done:
                append(out, record)
            if not todo:
                continue
            start = time.perf_counter()
            config = checkpoint.load_config(run.checkpoints)
            state, step = runs.restore_run(run.checkpoints, run.trainer, config)
            agents = state.agent
            del state  # the replay buffers: most of a pixel run's checkpoint
            print(f"robustness: {run.label}: restored epoch {step} in "
                  f"{time.perf_counter() - start:.1f} s", flush=True)  # fmt: skip
            for condition in todo:
                trainer = run.under(condition)
                compiled, compile_s = programs[trainer].result()
                tick = time.perf_counter()
                result = jax.device_get(compiled(agents))
                run_s = time.perf_counter() - tick
                cfg = run.trainer.config
                record = {
                    "record": "eval",
                    # A column of its own: the same run's greedy one stays beside it.
                    "run": run.label if policy == "greedy" else f"{run.label} ({policy})",
                    "policy": policy,
                    "path": _key(run),
                    "trained": dataclasses.asdict(run.trainer.env_config.randomize),
                    "condition": condition.name,
                    "part": condition.part,
                    "scale": condition.scale,
                    "ranges": dataclasses.asdict(trainer.env_config.randomize),
                    "episodes": episodes,
                    "eval_seed": seed,
                    "checkpoint_step": step,
                    "seeds": list(range(cfg.seed, cfg.seed + cfg.seeds)),
                    "success_rate": np.asarray(result["eval/success_rate"]).tolist(),
                    "final_distance": np.asarray(result["eval/final_distance"]).tolist(),
                    "compile_s": round(compile_s, 2),
                    "run_s": round(run_s, 2),
                    "device": device,
                    "render_backend": trainer.env_config.render_backend,
                }
                append(out, record)
                rates = np.asarray(record["success_rate"])
                print(
                    f"robustness: {run.label} | {condition.name}: {_spread(rates)} "
                    f"(compile {compile_s:.1f} s, run {run_s:.1f} s)",
                    flush=True,
                )


def _spread(rates: Sequence[float]) -> str:
    """`91.0%`, or several seeds' mean and min-max: `91.0% (84.2-97.1)`."""
    values = 100 * np.asarray(rates, np.float64)
    if values.size == 1:
        return f"{values[0]:.1f}%"
    return f"{values.mean():.1f}% ({values.min():.1f}-{values.max():.1f})"


def _episodes_text(to_target: Sequence[float | None]) -> str:
    """Episodes to 95% over seeds: mean (min-max; seeds that reached it), or `no (0/N seeds)`."""
    reached = [x for x in to_target if x is not None]
    if not reached:
        return f"no (0/{len(to_target)} seeds)"
    return (
        f"{np.mean(reached):,.0f} ({min(reached):,.0f}-{max(reached):,.0f}; "
        f"{len(reached)}/{len(to_target)} seeds)"
    )


def report(records: Sequence[dict[str, Any]]) -> str:
    """The Markdown table of the records: a row per condition, a column per run (mean and
    min-max over its seeds; * where the condition is inside the run's training ranges), the
    training curves' episodes to 95%, and issue 18's targets."""
    evals = _seeds_by_label([r for r in records if r["record"] == "eval"], "success_rate")
    labels = list(dict.fromkeys(r["run"] for r in records))
    trained = {r["run"]: RandomizeConfig(**r["trained"]) for r in records}
    runs_trained = [r for r in records if r["record"] == "training"]
    curves = {r["run"]: r for r in _seeds_by_label(runs_trained, "episodes_to_95")}
    order = {(c.part, c.scale): i for i, c in enumerate(conditions())}
    rows = sorted(
        {(r["part"], r["scale"]) for r in evals}, key=lambda row: (order.get(row, len(order)), row)
    )
    cells = {(r["run"], r["part"], r["scale"]): r for r in evals}
    episodes = sorted({r["episodes"] for r in evals})
    lines = [
        f"Greedy success (a `(sampled)` column: actions sampled as in training) on "
        f"{' / '.join(map(str, episodes))} episodes per seed, the same episodes (initial poses "
        "and balls) in every row; mean over seeds (min-max). * marks a condition inside the "
        "run's own training ranges.",
        "",
        "| condition | scale | " + " | ".join(labels) + " |",
        "|---|---:|" + "---:|" * len(labels),
    ]
    for part, scale in rows:
        row = []
        for label in labels:
            r = cells.get((label, part, scale))
            inside = r is not None and within(RandomizeConfig(**r["ranges"]), trained[label])
            row.append("" if r is None else _spread(r["success_rate"]) + (" *" if inside else ""))
        lines.append(f"| {part} | {scale:g}x | " + " | ".join(row) + " |")
    if curves:
        row = [_episodes_text(curves[x]["episodes_to_95"]) if x in curves else "" for x in labels]
        lines.append("| episodes to 95% (training success) | | " + " | ".join(row) + " |")
    lines += ["", *_targets(labels, evals, trained, curves)]
    devices = sorted({r["device"] for r in evals})
    if devices:
        lines.append(f"Evaluated on {', '.join(devices)}.")
    return "\n".join(lines).rstrip() + "\n"


def _seeds_by_label(records: Sequence[dict[str, Any]], field: str) -> list[dict[str, Any]]:
    """The records of one label (and condition) as one, their per-seed `field` lists joined in
    the records' order: the runs that share a label are the seeds of one column. A run
    directory's record given twice (files that overlap) counts once, its last."""
    latest = {(r["path"], r["run"], r.get("condition", "training")): r for r in records}
    merged: dict[tuple[str, str], dict[str, Any]] = {}
    for r in latest.values():
        key = (r["run"], r.get("condition", "training"))
        if key in merged:
            merged[key] = {**merged[key], field: merged[key][field] + r[field]}
        else:
            merged[key] = r
    return list(merged.values())


def _targets(labels, evals, trained, curves) -> list[str]:
    """Issue 18's targets, one line each for every randomised-trained run: its lowest success
    inside its training ranges (>= 90%), its episodes to 95% over the clean-trained run's
    (<= 1.5x)."""
    clean = next((label for label in labels if not trained[label].enabled), None)
    lines = []
    sampled = {r["run"] for r in evals if _policy(r) != "greedy"}
    for label in [x for x in labels if trained[x].enabled and x not in sampled]:
        inside = [
            r
            for r in evals
            if r["run"] == label and within(RandomizeConfig(**r["ranges"]), trained[label])
        ]
        if inside:
            worst = min(inside, key=lambda r: np.mean(r["success_rate"]))
            rate = float(np.mean(worst["success_rate"]))
            lines.append(
                f"- {label}: lowest mean success inside its training ranges {rate:.1%} "
                f"({worst['condition']}); target >= 90%: {'met' if rate >= 0.9 else 'not met'}."
            )
        if label in curves and clean in curves:
            mine, theirs = curves[label]["episodes_to_95"], curves[clean]["episodes_to_95"]
            if None in mine or None in theirs:
                lines.append(f"- {label}: not every seed of it and {clean} reached 95%.")
                continue
            ratio = np.mean(mine) / np.mean(theirs)
            lines.append(
                f"- {label}: episodes to 95% {np.mean(mine):,.0f} against {clean}'s "
                f"{np.mean(theirs):,.0f}: {ratio:.2f}x; target <= 1.5x: "
                f"{'met' if ratio <= 1.5 else 'not met'} (its training success was counted on "
                "its randomised training scenes, not on the clean one)."
            )
    return [*lines, ""] if lines else []


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="*", help="[LABEL=]DIR: train.py run directories")
    parser.add_argument("--out", type=Path, default=Path("runs/robustness.jsonl"))
    parser.add_argument("--report", type=Path, nargs="+", help="only print the table of these")
    parser.add_argument("--episodes", type=int, default=1000, help="per seed and condition")
    parser.add_argument("--seed", type=int, default=evaluation.EVAL_SEED, help="of the episodes")
    parser.add_argument("--conditions", nargs="+", help="names, e.g. clean light 'all x1.5'")
    parser.add_argument("--wide", type=float, default=WIDE, help="the wider ranges' scale")
    parser.add_argument("--compile-threads", type=int, default=2)
    parser.add_argument(
        "--policy", choices=("greedy", "sampled"), default="greedy",
        help="act with tanh(mean) (the exported policy) or sample as in training: whether a "
        "shortfall is the greedy policy's or the perception's",
    )  # fmt: skip
    parser.add_argument(
        "--wait", type=float, metavar="SECONDS",
        help=f"wait up to this long for each run's config.json and {EXIT_FILE}",
    )  # fmt: skip
    parser.add_argument("--markdown", type=Path, help="also write the table to this file")
    parser.add_argument("--no-compile-cache", action="store_true")
    args = parser.parse_args(argv)
    try:
        if args.report:
            paths = args.report
        else:
            if not args.runs:
                raise ValueError("name the runs to evaluate, or --report FILE... to print a table")
            if args.episodes < 1 or args.compile_threads < 1:
                raise ValueError("--episodes and --compile-threads must be >= 1")
            chosen = pick(args.conditions, args.wide) if args.conditions else conditions(args.wide)
            if not args.no_compile_cache:
                compilation.enable_cache()
            evaluate_runs(
                args.runs, chosen, args.out, args.episodes, args.seed, args.compile_threads,
                args.wait, args.policy,
            )  # fmt: skip
            paths = [args.out]
    except (ValueError, RuntimeError, checkpoint.CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    table = report(read_records(paths))
    print(table)
    if args.markdown:
        args.markdown.write_text(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
