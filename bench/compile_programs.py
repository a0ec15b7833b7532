"""Seconds each program of a training run spends being traced, lowered and compiled.

Takes train.py's own flags and builds the run's programs as `train.py` does (`launch.open_run`,
in a scratch run directory): the init, the epoch (which records the demos too) and the end-of-run
greedy evaluation (with `--eval-episodes`), each compiled ahead of time with the persistent
compile cache off, one at a time, so each figure is that program's alone:

    python bench/compile_programs.py --pipeline curl --num-envs 4 --demos 8 --eval-episodes 4

Prints one line per program: trace, lower and compile seconds (wall clock, and the compile's
CPU seconds, steadier than the wall clock on a shared machine), and the lowered module's size
(StableHLO lines), a proxy for how much XLA has to chew on. Run it from the repository root with
the repository on the path (`PYTHONPATH=.`), so it measures this tree.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import jax
import tyro

from mjx_reach import cli, evaluation, launch, training


def _stages(name: str, jitted, *args) -> None:
    """Trace, lower and compile `jitted` on `args` (shapes), printing each stage's seconds."""
    t0 = time.perf_counter()
    traced = jitted.trace(*args)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2, cpu = time.perf_counter(), time.process_time()
    lowered.compile()
    t3, cpu = time.perf_counter(), time.process_time() - cpu
    lines = lowered.as_text().count("\n")
    print(
        f"{name:<8} trace {t1 - t0:6.1f} s  lower {t2 - t1:6.1f} s  compile {t3 - t2:6.1f} s "
        f"(CPU {cpu:6.1f} s)  {lines:,} StableHLO lines",
        flush=True,
    )


def main(argv: list[str]) -> None:
    args = tyro.cli(cli.TrainArgs, args=argv, prog="compile_programs.py")
    print(f"load average {os.getloadavg()[0]:.1f}", flush=True)
    mesh, fresh = launch.build(args)
    with tempfile.TemporaryDirectory() as scratch, jax.set_mesh(mesh):
        args = cli.dataclasses.replace(args, logdir=Path(scratch) / "run")
        start = time.perf_counter()
        ready = launch.open_run(args, frozenset(), mesh, fresh)  # traces the init (eval_shape)
        print(f"open_run {time.perf_counter() - start:6.1f} s (the init's trace)", flush=True)
        keys = training.seed_keys(ready.trainer.config)
        _stages("init", jax.jit(ready.init_seeds, out_shardings=ready.layout), keys)
        _stages("epoch", ready.epoch, ready.shapes, ready.target)
        if args.eval_episodes:
            key = jax.random.key(evaluation.EVAL_SEED)
            greedy = evaluation.greedy_program(ready.trainer, args.eval_episodes, key)
            _stages("greedy", greedy, ready.shapes.agent)


if __name__ == "__main__":
    main(sys.argv[1:])
