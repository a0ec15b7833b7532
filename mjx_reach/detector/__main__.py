"""The detector's shell: `python -m mjx_reach.detector train` and `... eval`.

    python -m mjx_reach.detector train --steps N --batch-size B --out DIR
    python -m mjx_reach.detector eval --detector DIR

`train` trains a detector on simulated frames, saves an Orbax checkpoint in DIR/checkpoints and
reports AP@0.5 per class and the ball-centre error on held-out frames (DIR/eval.json); `eval`
scores a saved one again on the same frames. Every field of `DetectorConfig` is a flag of
`train` (`--width-mult`, `--learning-rate`, ...).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated

import jax
import tyro

from mjx_reach import checkpoint, run_dir
from mjx_reach.detector.config import DetectorConfig
from mjx_reach.detector.fit import init_train_state, make_train_chunk
from mjx_reach.detector.metrics import DIFFICULT_PIXELS, evaluate
from mjx_reach.detector.model import Detector
from mjx_reach.detector.saved import load_detector, save_detector, saved_config

PROG = "python -m mjx_reach.detector"


@dataclasses.dataclass(frozen=True)
class TrainArgs:
    """Train a detector on simulated frames and evaluate it."""

    out: Path
    """Run directory (checkpoints/, eval.json)."""
    steps: int = 2000
    """Training steps."""
    batch_size: int = 64
    """Fresh simulated frames per step."""
    overwrite: bool = False
    """Clear a previous run in --out."""
    seed: int = 0
    """PRNG seed of the init, the training frames and the held-out frames."""
    lr_decay: bool = True
    """Cosine-decay the step size over --steps (sets --decay-steps to --steps when it is 0)."""
    chunk: int = 25
    """Train steps per jitted call."""
    eval_frames: int = 1024
    """Held-out frames of the report."""
    detector: Annotated[DetectorConfig, tyro.conf.OmitArgPrefixes] = DetectorConfig()
    """The detector's model, fit, inference and data settings (every field a flag)."""


@dataclasses.dataclass(frozen=True)
class EvalArgs:
    """Score a saved detector on held-out frames."""

    detector: Path
    """The --out DIR of `train`."""
    frames: int = 1024
    """Held-out frames."""
    seed: int = 0
    """The run's seed: the same held-out frames."""
    save: bool = False
    """Write DIR/eval.json (never replaced)."""


def train(
    cfg: DetectorConfig,
    steps: int,
    batch_size: int,
    out: str | Path,
    overwrite: bool = False,
    seed: int = 0,
    chunk: int = 25,
    eval_frames: int = 512,
    progress: bool = True,
) -> dict[str, float]:
    """Train a detector for `steps` steps, checkpoint it into `out` and evaluate it."""
    from tqdm import tqdm

    out_dir = run_dir.prepare_run_dir(out, overwrite=overwrite)
    k_init, k_train, k_eval = _run_keys(seed)
    state = init_train_state(cfg, k_init)
    chunk = max(1, min(chunk, steps))
    step_chunk = make_train_chunk(cfg, batch_size, chunk)
    done, t0, metrics = 0, time.perf_counter(), {}
    with tqdm(total=steps, disable=not progress, desc="detector") as bar:
        while done < steps:
            n = min(chunk, steps - done)
            fn = step_chunk if n == chunk else make_train_chunk(cfg, batch_size, n)
            state, metrics = fn(state, jax.random.fold_in(k_train, done))
            metrics = {k: float(v) for k, v in metrics.items()}
            done += n
            bar.update(n)
            bar.set_postfix(loss=f"{metrics['train/loss']:.3f}")
    train_s = time.perf_counter() - t0
    # The fit and data settings go along as the run's record (`saved_config` reads them back).
    record = {"fit": dataclasses.asdict(cfg.fit), "data": dataclasses.asdict(cfg.data)}
    trained = Detector(cfg.model, state.params, cfg.inference)
    save_detector(out_dir, trained, steps, steps=steps, batch_size=batch_size, **record)
    result = evaluate(cfg, state.params, k_eval, eval_frames)
    result.update(metrics)
    result["train/seconds"] = train_s
    result["train/frames_per_s"] = steps * batch_size / train_s
    (out_dir / "eval.json").write_text(json.dumps(result, indent=2))
    return result


def _run_keys(seed: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Init, training and held-out keys of a run of `seed` (`eval` reuses the held-out one)."""
    k_init, k_train, k_eval = jax.random.split(jax.random.key(seed), 3)
    return k_init, k_train, k_eval


def evaluate_saved(directory: str | Path, num_frames: int, seed: int = 0) -> dict[str, float]:
    """`evaluate` of the detector saved in `directory` on the held-out frames that `train` with
    `seed` reports on (so a run cut short before its report can still be scored)."""
    trained = load_detector(directory)
    return evaluate(saved_config(directory), trained.params, _run_keys(seed)[2], num_frames)


def _summary(result: dict[str, float]) -> str:
    return (
        f"AP@0.5 head {result['eval/ap50_head']:.3f}, ball {result['eval/ap50_ball']:.3f} "
        f"(without objects under {DIFFICULT_PIXELS} visible pixels: head "
        f"{result['eval/ap50_head_visible']:.3f}, ball {result['eval/ap50_ball_visible']:.3f}); "
        f"median ball-centre error {result['eval/ball_center_err_median_px']:.2f} px "
        f"on {int(result['eval/frames'])} held-out frames"
    )


def main(argv: Sequence[str] | None = None) -> int:
    args = tyro.extras.subcommand_cli_from_dict(
        {"train": TrainArgs, "eval": EvalArgs},
        prog=PROG,
        args=sys.argv[1:] if argv is None else list(argv),
    )
    if isinstance(args, EvalArgs):
        return _eval_command(args)
    cfg = args.detector
    if args.lr_decay and cfg.fit.decay_steps == 0:
        cfg = dataclasses.replace(cfg, fit=dataclasses.replace(cfg.fit, decay_steps=args.steps))
    result = train(
        cfg,
        args.steps,
        args.batch_size,
        args.out,
        overwrite=args.overwrite,
        seed=args.seed,
        chunk=args.chunk,
        eval_frames=args.eval_frames,
    )
    print(json.dumps(result, indent=2))
    print(_summary(result))
    return 0


def _eval_command(args: EvalArgs) -> int:
    report = args.detector / "eval.json"
    if args.frames < 1:
        print(f"error: --frames must be >= 1, got {args.frames}", file=sys.stderr)
        return 2
    if args.save and report.exists():
        print(f"error: {report} exists; move it away to save a new report", file=sys.stderr)
        return 2
    try:
        result = evaluate_saved(args.detector, args.frames, args.seed)
    except checkpoint.CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2))
    print(_summary(result))
    if args.save:
        report.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
