"""Train a UR3 to reach a ball with SAC, or evaluate a saved run.

    python train.py                                   # state pipeline, small CPU default
    python train.py --num-envs 64 --episodes 3000     # the GPU run of docs/RESULTS.md
    python train.py --reward sparse --demos 64
    python train.py --resume --logdir runs/state-...  # continue a run exactly where it stopped
    python train.py --pipeline curl --demos 64 --num-envs 64 --buffer-size 100000   # from pixels
    python train.py eval --checkpoint runs/state-... --episodes 1000 --video reach.mp4
    python train.py export --checkpoint runs/curl-... --out policy.npz   # NumPy-only policy

The host loop below only calls the jitted epoch (collect + update, one `lax.scan`), logs, saves
Orbax checkpoints and draws the progress bar; everything else is pure JAX in `mjx_reach/`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Literal

import jax
import numpy as np
import tyro
from tqdm import tqdm

from mjx_reach import (
    checkpoint,
    compilation,
    curl,
    evaluation,
    export,
    logs,
    randomize,
    run_dir,
    runs,
    sac,
    sharding,
    training,
)
from mjx_reach.env import EnvConfig, ReachEnv, VecReachEnv
from mjx_reach.randomize import Part, Preset


@dataclasses.dataclass(frozen=True)
class TrainArgs:
    """Train SAC on the reach task (defaults: a run that shows learning on a 2-core CPU)."""

    pipeline: Literal["state", "image", "image-aug", "curl", "boxes", "boxes-offset", "pixel"] = (
        "state"
    )
    """Observation route: `state` = joint angles + privileged tip and ball positions; `image` =
    joint angles + both cameras through a conv net trained by the critic (paper's 3rd pipeline);
    `curl` = the same with CURL's contrastive loss and random crops (4th pipeline); `boxes` =
    joint angles + 5 head-ball box distances of a detector run every 5 steps (1st); `pixel` =
    joint angles + the ball's pixel (x, y) found at episode start (2nd). Not the paper's:
    `image-aug` = `image` on randomly shifted frames (DrQ), `boxes-offset` = `boxes` with the
    signed head-to-ball offset (dx, dy) for the distance. The detector pipelines need
    --detector (or --true-boxes)."""
    detector: Path | None = None
    """Trained detector of the boxes, boxes-offset and pixel pipelines: the --out DIR of
    `python -m mjx_reach.detector train`."""
    true_boxes: bool = False
    """Detector pipelines: read the true boxes (the front camera's segmentation) instead of a
    detector's, to tell what the detector costs (a diagnostic; no --detector needed)."""
    reward: Literal["continuous", "sparse"] = "continuous"
    """continuous: exp(-d) + 100 within the ball radius; sparse: 1 within it, else 0."""
    num_envs: int = 16
    """Envs stepped together (64 and up on a GPU)."""
    episodes: int | None = None
    """Finished episodes (all envs together) to train for; default 2000 (on --resume: the saved
    run's target)."""
    eval_episodes: int = 256
    """Fresh episodes of the greedy policy (tanh of the mean action, what `train.py eval` and
    `export` run) scored at the end of the run, beside the training success of the sampled
    policy; 0: none."""
    demos: int = 0
    """Expert episodes recorded into the replay buffer before training (the paper's imitation)."""
    demo_mode: Literal["prefill", "separate"] = "prefill"
    """prefill: demos in the replay buffer (paper); separate: own buffer, a fixed share of every
    batch (RLPD)."""
    demo_fraction: float | None = None
    """Share of every batch from the demo buffer with --demo-mode separate; default 0.25, 0.5
    with --reward sparse (its measured recipe)."""
    seed: int = 0
    """PRNG seed: the same seed on the same device gives the same run."""
    seeds: int = 1
    """Independent agents trained at once, in one program: seeds --seed, --seed + 1, ... (each
    the run that seed alone gives). Logs and the final line give their mean and min-max."""
    preset: Literal["default", "paper"] = "default"
    """SAC hyperparameters: default (tuned for many envs) or paper (the paper's table)."""
    batch_size: int | None = None
    """Override the preset's batch size."""
    updates_per_step: int | None = None
    """Gradient updates per env step; default the preset's (4 on a CPU, 16 on a GPU), except on
    a GPU for the pipelines that store no frames (state, boxes, boxes-offset, pixel): 64, or 32
    with --reward sparse (their measured recipes, docs/RESULTS.md)."""
    init_alpha: float | None = None
    """Initial temperature alpha; default the preset's 0.2, except 0.01 for --reward sparse: its
    reward of 1 per success is 100x smaller than the continuous bonus, and at 0.2 the entropy
    term outweighs it for the whole run (measured in docs/RESULTS.md)."""
    target_entropy: float | None = None
    """The temperature's entropy target; default -|A| = -6, except -18 with --bc-weight: cloning
    holds the entropy under -6, and against that target alpha climbs until the run collapses
    (docs/RESULTS.md)."""
    bc_weight: float | None = None
    """Behaviour cloning of the demo share of every batch (TD3+BC's scale-free weight; needs
    --demo-mode separate); 0: off. Default off, except 10 for the pixel pipeline with
    --demo-mode separate (its measured recipe, with the entropy target it implies, see
    --target-entropy)."""
    backup_entropy: bool | None = None
    """Entropy bonus in the critic target; default on, except off for --reward sparse (a sparse
    reward with termination on success cannot outweigh the bonus the agent loses by ending)."""
    buffer_size: int | None = None
    """Override the preset's replay capacity (transitions). Pixel runs store 24.6 kB a frame and
    default to 1e5 (the paper's): 2.5 GB on the device and in every checkpoint. The detector
    pipelines store no frames and keep the preset's 1e6."""
    curl: curl.CurlConfig = curl.CurlConfig()
    """CURL encoder, crop and contrastive step (curl pipeline only)."""
    render_backend: Literal["auto", "jax", "pallas", "warp"] = "auto"
    """Camera renderer of the pixel pipelines: auto = the fused Pallas kernel on a GPU, the JAX
    ray caster elsewhere (same images)."""
    randomize: Preset = "off"
    """Randomise the frames of every episode (pipelines that render): `default` varies the
    colours, light, camera poses and fields of view, brightness, contrast and noise;
    `distractor` adds a second, green ball (ranges: docs/RANDOMIZE.md)."""
    randomize_scale: float = 1.0
    """Every --randomize range times this."""
    steps_per_epoch: int = 100
    """Env steps per jitted epoch (between logs and checkpoints)."""
    logdir: Path | None = None
    """Run directory (logs, checkpoints, plot); default runs/<pipeline>-<reward>-<time>."""
    checkpoint_every: int = 10
    """Save a checkpoint every this many epochs (and always at the end); 0: only at the end."""
    keep_checkpoints: int = 2
    """Checkpoints kept on disk."""
    resume: bool = False
    """Continue the run in --logdir from its latest checkpoint (its saved config is used)."""
    overwrite: bool = False
    """Clear an existing run in --logdir and start over."""
    devices: int | None = None
    """Devices to split the envs and each update's batch over (data parallel, params
    replicated); default all visible. --num-envs and --batch-size must be multiples of it. A
    run resumes on any device count (docs/MULTI_GPU.md)."""
    distributed: bool = False
    """Multi-host run: call `jax.distributed.initialize()` first (coordinator, process count and
    id from the cluster's environment, e.g. SLURM, or JAX_COORDINATOR_ADDRESS,
    JAX_NUM_PROCESSES, JAX_PROCESS_ID); the mesh then spans every host's devices."""
    compile_cache: bool = True
    """Keep compiled programs in JAX's persistent cache, so a second run of the same
    configuration skips compiling: in $MJX_REACH_COMPILE_CACHE, else ~/.cache/mjx_reach/jax
    (safe to delete); MJX_REACH_COMPILE_CACHE=off also turns it off."""


@dataclasses.dataclass(frozen=True)
class EvalArgs:
    """Evaluate the greedy policy of a saved run."""

    checkpoint: Path
    """Run directory (or its checkpoints/ folder)."""
    episodes: int = 1000
    """Evaluation episodes, one per env."""
    step: int | None = None
    """Checkpoint step to load; default the latest."""
    video: Path | None = None
    """Write the front and wrist cameras of one episode to this .mp4 (or .gif)."""
    overwrite: bool = False
    """Replace an existing --video file."""
    seed: int = evaluation.EVAL_SEED
    """PRNG seed of the evaluation episodes (apart from training's; the end of every training
    run evaluates on the episodes of this default)."""
    randomize: Literal["off", "train", "default", "distractor"] = "off"
    """Randomised frames to evaluate under: off = the clean scene; train = the run's own
    training ranges; or a `train.py --randomize` preset (docs/RANDOMIZE.md). The same --seed
    gives the same episodes (poses, balls) under every choice."""
    randomize_scale: float = 1.0
    """Every --randomize range times this (e.g. 1.5: wider than training's)."""
    randomize_only: tuple[Part, ...] = ()
    """Only these parts of --randomize (e.g. light, or ball robot floor); default all."""
    compile_cache: bool = True
    """Keep compiled programs in JAX's persistent cache, so a second run of the same
    configuration skips compiling: in $MJX_REACH_COMPILE_CACHE, else ~/.cache/mjx_reach/jax
    (safe to delete); MJX_REACH_COMPILE_CACHE=off also turns it off."""


@dataclasses.dataclass(frozen=True)
class ExportArgs:
    """Write the greedy policy of a saved run to one .npz that `mjx_reach.policy` runs with
    NumPy alone (docs/REAL_ARM.md)."""

    checkpoint: Path
    """Run directory (or its checkpoints/ folder)."""
    out: Path
    """The policy file to write, e.g. policy.npz."""
    step: int | None = None
    """Checkpoint step to export; default the latest."""
    seed_index: int = 0
    """Which agent of a --seeds N run to export (0 to N - 1)."""
    overwrite: bool = False
    """Replace an existing --out file."""


def build_configs(args: TrainArgs) -> tuple[training.TrainConfig, EnvConfig, sac.SACConfig]:
    """The run's frozen configs from the CLI flags (ValueError names any bad value)."""
    sizes = {
        "batch_size": args.batch_size,
        "updates_per_step": args.updates_per_step,
        "buffer_size": args.buffer_size,
    }
    for name, value in sizes.items():
        if value is not None and value < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    if args.init_alpha is not None and not args.init_alpha > 0:
        raise ValueError(f"--init-alpha must be > 0, got {args.init_alpha}")
    if args.checkpoint_every < 0:
        raise ValueError(f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
    if args.keep_checkpoints < 1:
        raise ValueError(f"--keep-checkpoints must be >= 1, got {args.keep_checkpoints}")
    if args.eval_episodes < 0:
        raise ValueError(f"--eval-episodes must be >= 0, got {args.eval_episodes}")
    sac_config = runs.sac_config(
        args.pipeline,
        args.reward,
        args.preset,
        separate_demos=args.demos > 0 and args.demo_mode == "separate",
        **sizes,
        init_alpha=args.init_alpha,
        target_entropy=args.target_entropy,
        bc_weight=args.bc_weight,
        backup_entropy=args.backup_entropy,
    )
    train_config = training.TrainConfig(
        pipeline=args.pipeline,
        num_envs=args.num_envs,
        episodes=2000 if args.episodes is None else args.episodes,
        steps_per_epoch=args.steps_per_epoch,
        demos=args.demos,
        demo_mode=args.demo_mode,
        demo_fraction=runs.demo_fraction(args.reward, args.demo_fraction),
        seed=args.seed,
        seeds=args.seeds,
        true_boxes=args.true_boxes,
        # Absolute, so `train.py eval` finds it from any working directory.
        detector=None if args.detector is None else str(args.detector.absolute()),
    )
    backend = runs.resolve_backend(args.render_backend)
    env_config = EnvConfig(
        reward=args.reward,
        render_backend=backend,
        randomize=randomize.resolve(args.randomize, args.randomize_scale),
    )
    return train_config, env_config, sac_config


def eval_env_config(args: EvalArgs, trained: EnvConfig) -> EnvConfig:
    """The env a run of `trained` is evaluated in: its own, with the frames --randomize asks."""
    ranges = randomize.resolve(
        args.randomize, args.randomize_scale, args.randomize_only, trained.randomize
    )
    return dataclasses.replace(trained, randomize=ranges)


def default_logdir(args: TrainArgs) -> Path:
    return Path("runs") / f"{args.pipeline}-{args.reward}-{time.strftime('%Y%m%d-%H%M%S')}"


def check_finite(
    metrics: dict[str, np.ndarray], epoch: int, saver: checkpoint.CheckpointSaver
) -> None:
    """Stop on any metric not finite in any seed (`metrics`: (seeds,) arrays)."""
    bad = sorted(k for k, v in metrics.items() if not np.all(np.isfinite(v)))
    if bad:
        seeds = sorted({int(k) for n in bad for k in np.flatnonzero(~np.isfinite(metrics[n]))})
        which = f" (seed index {', '.join(map(str, seeds))})" if len(metrics[bad[0]]) > 1 else ""
        last = saver.latest_step()
        where = f"the last good checkpoint is epoch {last}" if last else "no checkpoint was saved"
        raise FloatingPointError(
            f"training diverged in epoch {epoch}: {', '.join(bad)} not finite{which}; {where}. "
            "Try --preset paper, a smaller --batch-size or another --seed."
        )


RESUME_FLAGS = frozenset(
    ("resume", "logdir", "overwrite", "episodes", "eval_episodes", "devices", "distributed",
     "checkpoint_every", "keep_checkpoints", "compile_cache")
)  # fmt: skip
"""The flags that apply to a resumed run; the others are fixed by its saved config."""


def given_flags(argv: list[str]) -> frozenset[str]:
    """The `TrainArgs` fields named on the command line (`--num-envs 4`, `--num-envs=4`,
    `--curl.encoder ...`). The `--no-...` forms of the boolean flags are left out: they all
    apply to a resumed run."""
    names = {f.name for f in dataclasses.fields(TrainArgs)}
    flags = (a[2:].split("=")[0].split(".")[0] for a in argv if a.startswith("--"))
    return frozenset(f.replace("-", "_") for f in flags) & names


def train(args: TrainArgs, given: frozenset[str] = frozenset()) -> None:
    """Train a new run of `args`, or resume one; `given` names the flags the user passed."""
    if args.distributed:  # before anything else touches a JAX backend
        jax.distributed.initialize()
    if args.resume and args.logdir is None:
        raise ValueError("--resume needs --logdir: the run directory to continue")
    if args.resume and given - RESUME_FLAGS:
        flags = ", ".join(f"--{n.replace('_', '-')}" for n in sorted(given - RESUME_FLAGS))
        raise ValueError(
            f"--resume continues the run in {args.logdir} with the config it was saved with, so "
            f"{flags} would not apply. Fix: drop them (a resumed run takes --episodes, "
            "--eval-episodes, --devices, --checkpoint-every, --keep-checkpoints and "
            "--no-compile-cache), or start a new run in another --logdir."
        )
    if args.compile_cache:
        compilation.enable_cache()
    # Check every flag before touching the disk: a rejected command must neither create a run
    # directory nor, with --overwrite, clear an earlier run's.
    train_config, env_config, sac_config = build_configs(args)
    mesh = sharding.make_mesh(args.devices)
    fresh = None  # a resumed run's trainer and sizes come from its saved config
    if not args.resume:
        sharding.check_divisible(args.num_envs, mesh.size)
        sharding.check_batch_divisible(sac_config.batch_size, mesh.size)
        # The detector is read now too, so a missing one leaves no run directory behind.
        fresh = training.Trainer(
            train_config,
            env_config,
            sac_config,
            curl_config=args.curl,
            detector=runs.load_detector(train_config),
        )
    # Traced under the mesh, so the per-env parts that XLA cannot split by itself (the Pallas
    # renderer's custom call) run one shard per device (`sharding.per_env_shard`).
    with jax.set_mesh(mesh):
        run(args, mesh, fresh)


def run(args: TrainArgs, mesh: jax.sharding.Mesh, fresh: training.Trainer | None) -> None:
    """The run once every flag is checked: `fresh`'s new run, or resume; train, log, save."""
    logdir = args.logdir or default_logdir(args)
    run_dir.prepare_run_dir(logdir, overwrite=args.overwrite, resume=args.resume)
    ckpt_dir = checkpoint.checkpoint_dir(logdir)

    if args.resume:
        for folder in checkpoint.remove_unfinished_saves(ckpt_dir):
            print(f"removed {folder}: a save that never finished (the run was killed in it)")
        saved_config = checkpoint.load_config(ckpt_dir)
        trainer = runs.trainer_from_json(saved_config, logdir)
        if args.episodes is not None:
            trainer = dataclasses.replace(
                trainer, config=dataclasses.replace(trainer.config, episodes=args.episodes)
            )
        sharding.check_batch_divisible(trainer.sac_config.batch_size, mesh.size)
    else:
        trainer = runs.keep_detector_copy(fresh, logdir)
    cfg = trainer.config
    # Envs split over the mesh, params replicated, seeds whole; the epoch keeps that layout.
    shapes = jax.eval_shape(trainer.init_seeds, training.seed_keys(trainer.config))
    layout = sharding.train_state_shardings(shapes, mesh, cfg.num_envs, seed_axis=True)
    # Each gradient step's batch split over the devices too (gradients all-reduced).
    split = sharding.batch_sharding(mesh) if mesh.size > 1 else None
    epoch_fn = jax.jit(
        trainer.make_seeds_epoch(split),
        in_shardings=(layout,),
        out_shardings=(layout, sharding.replicated(mesh)),
        donate_argnums=0,
    )

    device = jax.devices()[0]
    agents = f"{cfg.seeds} seeds x " if cfg.seeds > 1 else ""
    print(
        f"mjx_reach: {cfg.pipeline} pipeline, {agents}{cfg.num_envs} envs, {cfg.episodes} "
        f"episodes, on {mesh.size} x {device.platform} ({device.device_kind}); "
        f"run directory {logdir}"
    )
    start = time.perf_counter()
    # Where the time goes: compiling (or loading from the cache), recording demos (the rest of
    # init), learning (the rest of the epochs).
    compiled_at_start = compilation.compile_stats()
    demos_s = learning_s = 0.0
    if args.resume:
        # Read straight into this run's layout, whatever device count saved it.
        state, epoch = runs.restore_run(ckpt_dir, trainer, saved_config, shardings=layout)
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
            print(f"recording {cfg.demo_envs} expert demos ...")
        state = jax.block_until_ready(
            jax.jit(trainer.init_seeds, out_shardings=layout)(training.seed_keys(cfg))
        )
        demos_s = (
            time.perf_counter() - start - (compilation.compile_stats() - compiled_at_start).seconds
        )
        epoch = 0
    config_json = runs.configs_to_json(trainer)
    (logdir / "config.json").write_text(json.dumps(config_json, indent=2))

    finished = int(state.stats.finished.min())  # the run ends when its slowest seed does
    with (
        checkpoint.CheckpointSaver(ckpt_dir, max_to_keep=args.keep_checkpoints) as saver,
        logs.MetricsLogger(
            logdir, resume_step=int(state.env_steps[0]) * cfg.num_envs if args.resume else None
        ) as logger,
        tqdm(
            total=cfg.episodes, initial=min(finished, cfg.episodes), unit="ep", dynamic_ncols=True
        ) as bar,
    ):
        while finished < cfg.episodes:
            tick, compiled_before = time.perf_counter(), compilation.compile_stats()
            state, per_seed = epoch_fn(state)
            per_seed = {k: np.asarray(v) for k, v in jax.device_get(per_seed).items()}
            compiled = compilation.compile_stats()
            seconds = time.perf_counter() - tick - (compiled - compiled_before).seconds
            learning_s += seconds
            epoch += 1
            check_finite(per_seed, epoch, saver)
            metrics = logs.seed_summary(per_seed)
            # Throughput of all seeds together.
            steps = cfg.steps_per_epoch * cfg.num_envs * cfg.seeds
            metrics["perf/env_steps_per_s"] = steps / seconds
            metrics["perf/updates_per_s"] = (
                steps
                / cfg.num_envs
                * trainer.sac_config.updates_per_step
                * metrics["train/updating"]
                / seconds
            )
            metrics["perf/wall_clock_s"] = time.perf_counter() - start
            metrics["perf/compile_s"] = (compiled - compiled_at_start).seconds
            metrics["perf/compile_cache_hits"] = (compiled - compiled_at_start).cache_hits
            metrics["perf/demos_s"] = demos_s
            metrics["perf/learning_s"] = learning_s
            logger.log(int(metrics["env_steps"]), metrics)
            finished = int(per_seed["episodes"].min())  # the slowest seed ends the run
            last = finished >= cfg.episodes
            # One draw per epoch, and the last one only by `close` (update, set_postfix and close
            # each drew the full bar: three lines at 100% where the output is not a terminal).
            bar.n = min(finished, cfg.episodes)
            bar.set_postfix(
                success=seed_spread(per_seed["episode/success_rate"]),
                dist=f"{metrics['episode/final_distance']:.3f}",
                sps=f"{metrics['perf/env_steps_per_s']:,.0f}",
                refresh=not last,
            )
            if last or (args.checkpoint_every and epoch % args.checkpoint_every == 0):
                saver.save(epoch, state, config_json)
        bar.close()  # drawn at 100% before the evaluation runs

        # The saved policy's own figure: greedy, on episodes no run trained on.
        tick, compiled_before = time.perf_counter(), compilation.compile_stats()
        greedy = {}
        if args.eval_episodes:
            eval_key = jax.random.key(evaluation.EVAL_SEED)
            greedy = greedy_evaluation(trainer, state.agent, args.eval_episodes, eval_key)
            logger.log(int(metrics["env_steps"]), logs.seed_summary(greedy))
        eval_s = (
            time.perf_counter() - tick - (compilation.compile_stats() - compiled_before).seconds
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
            f"{seed_spread(greedy['eval/success_rate'])}, final distance "
            f"{greedy['eval/final_distance'].mean():.3f} m"
        )
    print(
        f"done: {finished} episodes{' per seed' if cfg.seeds > 1 else ''} in {wall:.0f} s; "
        f"training success (sampled policy, last {min(finished, cfg.success_window)} episodes) "
        f"{seed_spread(per_seed['episode/success_rate'])}, "
        f"final distance {metrics['episode/final_distance']:.3f} m{evaluated}"
    )
    print(
        f"time: compile {compiled.seconds:.0f} s ({compiled.cache_hits} programs from the "
        f"compile cache, {compiled.cache_writes} added), demos {demos_s:.0f} s, "
        f"learning {learning_s:.0f} s, evaluation {eval_s:.0f} s"
    )
    print(f"checkpoints in {ckpt_dir}, metrics in {logdir / 'metrics.csv'}, plot {plot}")


def seed_spread(rates: np.ndarray) -> str:
    """`91.0%`, or for several seeds their mean and range: `91.0% (84.2-97.1%, 3 seeds)`."""
    rates = np.asarray(rates).reshape(-1)
    if rates.size == 1:
        return f"{float(rates[0]):.1%}"
    return f"{rates.mean():.1%} ({rates.min():.1%}-{rates.max():.1%}, {rates.size} seeds)"


def greedy_evaluation(
    trainer: training.Trainer, agents: sac.SACState, episodes: int, key: jax.Array
) -> dict[str, np.ndarray]:
    """`evaluation.evaluate_agent` of the greedy policy of every seed's agent (`agents` has the
    seed axis), on the same episodes; compiled with the agents as an argument (not constants
    baked into the program). Host arrays, one value per seed."""

    def one(agent: sac.SACState) -> dict[str, jax.Array]:
        return evaluation.evaluate_agent(trainer, agent, episodes, key)

    run = jax.jit(training.over_seeds(one, trainer.config.seeds, trainer.seeds_batched))
    return {k: np.asarray(v) for k, v in jax.device_get(run(agents)).items()}


def evaluate(args: EvalArgs) -> None:
    # Every argument is checked before a checkpoint is read or an episode run.
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    if args.video is not None:
        logs.check_output_file(args.video, "--video", args.overwrite, logs.VIDEO_SUFFIXES)
    if args.compile_cache:
        compilation.enable_cache()
    ckpt_dir = args.checkpoint
    if (ckpt_dir / checkpoint.CHECKPOINT_SUBDIR).is_dir():
        ckpt_dir = ckpt_dir / checkpoint.CHECKPOINT_SUBDIR
    config = checkpoint.load_config(ckpt_dir, args.step)
    trainer = runs.trainer_from_json(config, ckpt_dir.parent)
    if trainer.env_config.render_backend == "pallas" and jax.default_backend() != "gpu":
        # Trained on a GPU: the JAX caster draws the same frames here.
        env_config = dataclasses.replace(trainer.env_config, render_backend="jax")
        trainer = dataclasses.replace(trainer, env_config=env_config)
    # Checked now, used after the restore (the saved env states hold the run's own draws).
    evaluated = dataclasses.replace(trainer, env_config=eval_env_config(args, trainer.env_config))
    state, step = runs.restore_run(ckpt_dir, trainer, config, args.step)
    trainer = evaluated

    # The key itself for the episodes: the end of a training run scores the same ones, and every
    # seed of the run plays them.
    key = jax.random.key(args.seed)
    result = greedy_evaluation(trainer, state.agent, args.episodes, key)
    seeds = trainer.config.seeds
    for k in range(seeds):
        which = f"seed {trainer.config.seed + k}: " if seeds > 1 else ""
        print(
            f"checkpoint {ckpt_dir} (epoch {step}): {which}greedy success rate "
            f"{result['eval/success_rate'][k]:.1%} over {args.episodes} episodes, mean final "
            f"distance {result['eval/final_distance'][k]:.3f} m"
        )
    if seeds > 1:
        print(
            f"mean of {seeds} seeds: greedy success rate {seed_spread(result['eval/success_rate'])}"
            f", mean final distance {result['eval/final_distance'].mean():.3f} m"
        )
    agent = training.select_seed(state.agent, 0)  # the video's
    if args.video is not None:
        if trainer.pipeline.render:  # the pipeline's own env, detector wrapper included
            video_vec = trainer.make_vec(1, render=True)
        else:
            env_config = dataclasses.replace(trainer.make_env().config, render=True)
            video_vec = VecReachEnv(ReachEnv(env_config), 1)
        policy = sac.make_policy(agent, trainer.pipeline.obs_keys)
        record = evaluation.make_evaluate(video_vec, policy, record_frames=True)
        frames = jax.jit(record)(jax.random.fold_in(key, 1))["pixels"]
        path = logs.write_video(np.asarray(frames[:, 0]), args.video)
        print(f"wrote {path}: front | wrist cameras of one episode")


def export_policy(args: ExportArgs) -> None:
    export.check_out(args.out, args.overwrite)
    ckpt_dir = args.checkpoint
    if (ckpt_dir / checkpoint.CHECKPOINT_SUBDIR).is_dir():
        ckpt_dir = ckpt_dir / checkpoint.CHECKPOINT_SUBDIR
    config = checkpoint.load_config(ckpt_dir, args.step)
    trainer = runs.trainer_from_json(config, ckpt_dir.parent)
    path, step = export.export_run(
        args.out, trainer, ckpt_dir, config, args.step, args.overwrite, args.seed_index
    )
    print(f"wrote {path}: the {trainer.config.pipeline} policy of {ckpt_dir} (epoch {step})")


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
            evaluate(tyro.cli(EvalArgs, args=argv[1:], prog="train.py eval"))
        elif argv[:1] == ["export"]:
            export_policy(tyro.cli(ExportArgs, args=argv[1:], prog="train.py export"))
        else:
            description = f"{TrainArgs.__doc__}\n\n{SUBCOMMANDS}"
            args = tyro.cli(TrainArgs, args=argv, prog="train.py", description=description)
            train(args, given_flags(argv))
    except (ValueError, FileExistsError, FloatingPointError, checkpoint.CheckpointError) as e:
        if os.environ.get(DEBUG_VARIABLE):
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
