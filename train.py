"""Train a UR3 to reach a ball with SAC, or evaluate a saved run.

    python train.py                                   # state pipeline, small CPU default
    python train.py --num-envs 64 --episodes 3000     # the GPU run of docs/RESULTS.md
    python train.py --reward sparse --demos 64
    python train.py --resume --logdir runs/state-...  # continue a run exactly where it stopped
    python train.py --pipeline curl --demos 64 --num-envs 64 --buffer-size 100000   # from pixels
    python train.py eval --checkpoint runs/state-... --episodes 1000 --video reach.mp4
    python train.py export --checkpoint runs/curl-... --out policy.npz   # NumPy-only policy

The shell: it parses the flags (`mjx_reach.cli`), runs the host loop, which only calls the jitted
epoch (collect + update, one `lax.scan`), logs, saves Orbax checkpoints and draws the progress
bar, and dispatches the subcommands. The run's assembly is `mjx_reach.launch`'s, the bodies of
`eval` and `export` are `mjx_reach.commands`'s; everything else is pure JAX in `mjx_reach/`.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator

import jax
import numpy as np
import tyro
from tqdm import tqdm

from mjx_reach import checkpoint, cli, commands, compilation, launch, logs


def train(args: cli.TrainArgs, given: frozenset[str] = frozenset()) -> None:
    """Train a new run of `args`, or resume one; `given` names the flags the user passed."""
    if args.distributed:  # before anything else touches a JAX backend
        jax.distributed.initialize()
    cli.check_resume(args, given)
    if args.compile_cache:
        compilation.enable_cache()
    mesh, fresh = launch.build(args)  # every flag checked before the disk is touched
    # Traced under the mesh, so the per-env parts that XLA cannot split by itself (the Pallas
    # renderer's custom call) run one shard per device (`sharding.per_env_shard`).
    with jax.set_mesh(mesh):
        run(launch.open_run(args, given, mesh, fresh), args, mesh.size)


class Stopped(Exception):
    """A run stopped by a signal (`stop_on_signals`), its checkpoint saved; `signum` is the
    signal's number."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.signum = signum


@contextlib.contextmanager
def stop_on_signals() -> Iterator[list[int]]:
    """While inside, SIGINT (Ctrl-C) and SIGTERM (`timeout`, a job scheduler) ask the host loop
    to stop once the epoch in flight is done and saved, instead of losing what it trained since
    the last checkpoint; a second signal acts at once. Yields the list the signals go in.
    Signal handlers live in the main thread only: elsewhere nothing is installed."""
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield received
        return

    def ask_to_stop(signum: int, _frame: object) -> None:
        received.append(signum)
        signal.signal(signum, previous[signum])  # the second one stops at once
        print(
            f"\n{signal.Signals(signum).name}: stopping after the epoch in flight, with a "
            "checkpoint (send it again to stop at once)",
            file=sys.stderr,
            flush=True,
        )

    previous = {s: signal.signal(s, ask_to_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield received
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def run(ready: launch.Launch, args: cli.TrainArgs, devices: int) -> None:
    """The host loop of a run ready to train: epochs, logs, checkpoints, progress; then the
    greedy evaluation, the plot and where the time went."""
    for folder in ready.removed:
        print(f"removed {folder}: a save that never finished (the run was killed in it)")
    trainer, logdir, ckpt_dir = ready.trainer, ready.logdir, ready.checkpoints
    cfg = trainer.config
    device = jax.devices()[0]
    agents = f"{cfg.seeds} seeds x " if cfg.seeds > 1 else ""
    print(
        f"mjx_reach: {cfg.pipeline} pipeline, {agents}{cfg.num_envs} envs, {cfg.episodes} "
        f"episodes, on {devices} x {device.platform} ({device.device_kind}); "
        f"run directory {logdir}"
    )
    start = time.perf_counter()
    # Where the time goes: compiling (or loading from the cache), set-up (the rest of the time
    # before the first epoch: restoring or initialising the state, the saver and the logs),
    # recording demos (the first epochs' share of steps that do, `training.DemoPhase`),
    # learning (the rest of the epochs).
    compiled_at_start = compilation.compile_stats()
    demos_s = learning_s = 0.0
    setup_s: float | None = None
    if args.resume:
        state, epoch = ready.restore()
        done = int(state.stats.finished.min())
        if done >= cfg.episodes:
            print(
                f"the run in {logdir} is finished: {done} episodes, its target {cfg.episodes}. "
                f"To train it longer: python train.py --resume --logdir {logdir} --episodes N "
                f"(N > {done})"
            )
            return
        print(f"resumed from epoch {epoch}: {done} episodes done")
    else:
        if cfg.demos:
            print(
                f"recording {cfg.demo_envs} expert demos in the first {trainer.demo_steps:,} "
                "env steps ..."
            )
        state = ready.init()
        epoch = 0
    config_json = ready.config_json()
    (logdir / "config.json").write_text(json.dumps(config_json, indent=2))

    epoch_program = ready.epoch_program()
    finished = int(state.stats.finished.min())  # the run ends when its slowest seed does
    eval_program = None  # the greedy evaluation's, compiled beside training (a future)
    last = False
    with (
        checkpoint.CheckpointSaver(ckpt_dir, max_to_keep=args.keep_checkpoints) as saver,
        logs.MetricsLogger(
            # The run's clock, as logged below: the seeds still training have the most env steps.
            logdir,
            resume_step=int(state.env_steps.max()) * cfg.num_envs if args.resume else None,
        ) as logger,
        tqdm(
            total=cfg.episodes, initial=min(finished, cfg.episodes), unit="ep", dynamic_ncols=True
        ) as bar,
        stop_on_signals() as signals,
    ):
        while finished < cfg.episodes and not signals:
            tick, compiled_before = time.perf_counter(), compilation.compile_stats()
            if setup_s is None:
                setup_s = tick - start - (compiled_before - compiled_at_start).seconds
            state, per_seed = epoch_program(state, ready.target)
            per_seed = {k: np.asarray(v) for k, v in jax.device_get(per_seed).items()}
            compiled = compilation.compile_stats()
            if eval_program is None and args.eval_episodes:  # after the epoch's own compile
                eval_program = ready.compile_evaluation(args.eval_episodes)
            seconds = time.perf_counter() - tick - (compiled - compiled_before).seconds
            epoch += 1
            launch.check_finite(per_seed, epoch, saver)
            metrics = logs.seed_summary(per_seed)
            # Not the seeds' mean: a held seed's env steps stopped (`training.hold_finished`).
            metrics["env_steps"] = float(np.max(per_seed["env_steps"]))
            recording = float(metrics.get("train/recording_demos", 0.0))
            demos_s += seconds * recording
            learning_s += seconds * (1.0 - recording)
            # Throughput of the seeds that trained this epoch, together (the others are held).
            trained = cfg.seeds - int(np.sum(per_seed.get("train/held", 0.0)))
            steps = cfg.steps_per_epoch * cfg.num_envs * trained
            metrics["perf/env_steps_per_s"] = steps / seconds
            metrics["perf/updates_per_s"] = (
                steps
                / cfg.num_envs
                * trainer.sac_config.updates_per_step
                * metrics["train/updating"]
                / seconds
            )
            metrics["perf/wall_clock_s"] = time.perf_counter() - start
            since_start = compiled - compiled_at_start
            metrics["perf/compile_s"] = since_start.seconds
            metrics["perf/compile_trace_s"] = since_start.trace_s
            metrics["perf/compile_lower_s"] = since_start.lower_s
            metrics["perf/compile_cache_hits"] = since_start.cache_hits
            metrics["perf/setup_s"] = setup_s
            metrics["perf/demos_s"] = demos_s
            metrics["perf/learning_s"] = learning_s
            logger.log(int(metrics["env_steps"]), metrics)
            finished = int(per_seed["episodes"].min())  # the slowest seed ends the run
            last = finished >= cfg.episodes
            # One draw per epoch, and the last one only by `close` (update, set_postfix and close
            # each drew the full bar: three lines at 100% where the output is not a terminal).
            bar.n = min(finished, cfg.episodes)
            bar.set_postfix(
                success=logs.seed_spread(per_seed["episode/success_rate"]),
                dist=f"{metrics['episode/final_distance']:.3f}",
                sps=f"{metrics['perf/env_steps_per_s']:,.0f}",
                refresh=not last,
            )
            if last or signals or (args.checkpoint_every and epoch % args.checkpoint_every == 0):
                saver.save(epoch, state, config_json)
        bar.close()  # drawn at 100% before the evaluation runs
        stopped = signals[0] if signals and not last else None

        # The saved policy's own figure: greedy, on episodes no run trained on.
        greedy, eval_s, eval_compile_s = {}, 0.0, 0.0
        if eval_program is not None and stopped is None:
            tick = time.perf_counter()  # with what is left of its compile, if any
            program, eval_compile_s = eval_program.result()  # raises what the compile raised
            greedy = ready.evaluate(state.agent, program)
            eval_s = time.perf_counter() - tick
            logger.log(int(metrics["env_steps"]), logs.seed_summary(greedy))

    if stopped is not None:  # raised once the saver has closed, so the checkpoint is whole
        seeds = " (the slowest seed)" if cfg.seeds > 1 else ""
        raise Stopped(
            f"stopped by {signal.Signals(stopped).name} after epoch {epoch}, {finished} "
            f"episodes{seeds} of {cfg.episodes}: its checkpoint is in {ckpt_dir}; go on with "
            f"python train.py --resume --logdir {logdir}",
            stopped,
        )
    plot = logs.plot_success(
        logdir / "metrics.csv",
        logdir / "success.png",
        y="episode/success_rate",
        title=f"{cfg.pipeline} pipeline, {trainer.env_config.reward} reward"
        + (f", {cfg.seeds} seeds" if cfg.seeds > 1 else ""),
    )
    compiled = compilation.compile_stats() - compiled_at_start
    wall = time.perf_counter() - start
    evaluated = ""
    if greedy:
        evaluated = (
            f"; greedy evaluation on {args.eval_episodes} fresh episodes "
            f"{logs.seed_spread(greedy['eval/success_rate'])}, final distance "
            f"{greedy['eval/final_distance'].mean():.3f} m"
        )
    print(
        f"done: {finished} episodes{' per seed' if cfg.seeds > 1 else ''} in {wall:.0f} s; "
        f"training success (sampled policy, last {min(finished, cfg.success_window)} episodes) "
        f"{logs.seed_spread(per_seed['episode/success_rate'])}, "
        f"final distance {metrics['episode/final_distance']:.3f} m{evaluated}"
    )
    print(
        f"time: compile {compiled.seconds:.0f} s (tracing {compiled.trace_s:.0f} s, lowering "
        f"{compiled.lower_s:.0f} s, XLA {compiled.backend_s:.0f} s; {compiled.cache_hits} "
        f"programs from the compile cache, {compiled.cache_writes} added), set-up "
        f"{setup_s or 0.0:.0f} s, demos {demos_s:.0f} s, learning {learning_s:.0f} s, "
        f"evaluation {eval_s:.0f} s"
        + (f" (its program compiled beside training in {eval_compile_s:.0f} s)" if greedy else "")
    )
    print(f"checkpoints in {ckpt_dir}, metrics in {logdir / 'metrics.csv'}, plot {plot}")


DEBUG_VARIABLE = "MJX_REACH_DEBUG"
"""Set (to anything) to see the traceback of a user error instead of its one line."""


SUBCOMMANDS = """\
Other commands (each with its own --help):
  train.py eval --checkpoint RUN     score a saved run's greedy policy on fresh episodes
  train.py export --checkpoint RUN --out policy.npz   write it for NumPy alone"""
"""The `eval` and `export` subcommands, as `python train.py --help` lists them."""


def main(argv: list[str]) -> int:
    try:
        if argv[:1] == ["eval"]:
            commands.evaluate(tyro.cli(cli.EvalArgs, args=argv[1:], prog="train.py eval"))
        elif argv[:1] == ["export"]:
            commands.export_policy(tyro.cli(cli.ExportArgs, args=argv[1:], prog="train.py export"))
        else:
            description = f"{cli.TrainArgs.__doc__}\n\n{SUBCOMMANDS}"
            args = tyro.cli(cli.TrainArgs, args=argv, prog="train.py", description=description)
            train(args, cli.given_flags(argv))
    except Stopped as e:
        print(str(e), file=sys.stderr)
        return 128 + e.signum  # the shell's status of a command its signal ended
    except (ValueError, FileExistsError, FloatingPointError, checkpoint.CheckpointError) as e:
        if os.environ.get(DEBUG_VARIABLE):
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
