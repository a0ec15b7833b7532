"""`train.py`'s command line: the flags of its three commands and the configs they give a run.

`TrainArgs` nests `training.TrainConfig` with its prefix omitted, so each of its fields is a flag
of its own name (`--num-envs`, `--demos`, ...) with its own docstring as help: a field added to
`TrainConfig` is a flag with no edit here. The other flags are the SAC settings whose defaults
depend on the pipeline and reward (`runs.sac_config`: None means the measured default), the few
`EnvConfig` fields a run picks, and the host loop's own (run directory, checkpoints, devices).
`build_configs` turns them into a run's frozen configs; `check_resume` says which flags a
resumed run takes (the others are fixed by its saved config).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

import tyro

from mjx_reach import curl, evaluation, randomize, runs, sac, training
from mjx_reach.env import EnvConfig
from mjx_reach.randomize import Part, Preset


@dataclasses.dataclass(frozen=True)
class TrainFlags(training.TrainConfig):
    """`TrainConfig` as the parser fills it: its checks wait for `build_configs`, so that a bad
    value is the CLI's one-line error (checked before anything touches the disk), not a
    traceback out of the parser."""

    demo_fraction: float | None = None
    """Share of every batch from the demo buffer with --demo-mode separate; default 0.25, 0.5
    with --reward sparse (its measured recipe)."""
    asymmetric_critic: bool | None = None
    """True: the critic reads the true state (joint angles, tip and ball positions), the actor
    what the pipeline observes (Pinto et al. 2018's asymmetric actor-critic; training needs the
    simulator's state, the exported policy does not). False: the paper's critic, which reads
    what the actor does. Default True for boxes and pixel (their measured recipe:
    docs/TABLE1.md), else False. With curl it needs --curl.update separate."""

    def __post_init__(self) -> None:
        pass

    def checked(self) -> training.TrainConfig:
        """The `TrainConfig` of these values (ValueError names any bad one)."""
        fields = dataclasses.fields(training.TrainConfig)
        return training.TrainConfig(**{f.name: getattr(self, f.name) for f in fields})


@dataclasses.dataclass(frozen=True)
class TrainArgs:
    """Train SAC on the reach task (defaults: a run that shows learning on a 2-core CPU)."""

    train: tyro.conf.OmitArgPrefixes[TrainFlags] = TrainFlags(episodes=2000)
    """What the run collects, learns and counts (`TrainConfig`); on --resume only --episodes
    applies, and it defaults to the saved run's target."""
    reward: Literal["continuous", "sparse"] = "continuous"
    """continuous: exp(-d) + 100 within the ball radius; sparse: 1 within it, else 0."""
    eval_episodes: int = 256
    """Fresh episodes of the greedy policy (tanh of the mean action, what `train.py eval` and
    `export` run) scored at the end of the run, beside the training success of the sampled
    policy; 0: none."""
    preset: runs.SACPreset = "default"
    """SAC hyperparameters: default (tuned for many envs; smaller on a CPU: batch 256, 4 updates
    per env step, 5,000 transitions before the first), gpu (the GPU's default on any device,
    so a CPU run computes what a GPU run does, slowly) or paper (the paper's table)."""
    batch_size: int | None = None
    """Override the preset's batch size."""
    updates_per_step: int | None = None
    """Gradient updates per env step; default the preset's (4 on a CPU, 16 on a GPU), except on
    a GPU for the pipelines that store no frames (state, boxes, boxes-offset, pixel): 64, or 32
    with --reward sparse, 16 with --reward sparse and cloned demos (their measured recipes,
    docs/RESULTS.md)."""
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
    --demo-mode separate); 0: off. Default off, except 10 with --demo-mode separate for state
    and the detector pipelines (boxes, boxes-offset, pixel; their demos sweep the ball's camera
    ray): their measured recipe, with the entropy target it implies (see --target-entropy)."""
    n_step: int | None = None
    """Rewards summed before the critic target bootstraps (n-step returns, cut at an episode's
    end); default the preset's 1, SAC's one-step target, except 3 for boxes (its measured
    recipe: docs/RESULTS.md)."""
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
    randomize_only: tuple[Part, ...] = ()
    """Only these parts of --randomize (e.g. camera, or ball robot floor); default all."""
    logdir: Path | None = None
    """Run directory (logs, checkpoints, plot); default runs/<pipeline>-<reward>-<time>."""
    checkpoint_every: int = 10
    """Save a checkpoint every this many epochs (and always at the end); 0: only at the end."""
    keep_checkpoints: int = 2
    """Checkpoints kept on disk."""
    resume: bool = False
    """Continue the run in --logdir from its latest checkpoint (its saved config is used;
    --episodes sets a new target)."""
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
        "n_step": args.n_step,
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
    flags = args.train
    sac_config = runs.sac_config(
        flags.pipeline,
        args.reward,
        args.preset,
        separate_demos=flags.demos > 0 and flags.demo_mode == "separate",
        **sizes,
        init_alpha=args.init_alpha,
        target_entropy=args.target_entropy,
        bc_weight=args.bc_weight,
        backup_entropy=args.backup_entropy,
    )
    flags = dataclasses.replace(
        flags,
        demo_fraction=runs.demo_fraction(args.reward, flags.demo_fraction),
        asymmetric_critic=runs.asymmetric_critic(flags.pipeline, flags.asymmetric_critic),
    )
    if flags.detector is not None:  # absolute, so `train.py eval` finds it from anywhere
        flags = dataclasses.replace(flags, detector=str(Path(flags.detector).absolute()))
    env_config = EnvConfig(
        reward=args.reward,
        render_backend=runs.resolve_backend(args.render_backend),
        randomize=randomize.resolve(args.randomize, args.randomize_scale, args.randomize_only),
    )
    return flags.checked(), env_config, sac_config


def eval_env_config(args: EvalArgs, trained: EnvConfig) -> EnvConfig:
    """The env a run of `trained` is evaluated in: its own, with the frames --randomize asks."""
    ranges = randomize.resolve(
        args.randomize, args.randomize_scale, args.randomize_only, trained.randomize
    )
    return dataclasses.replace(trained, randomize=ranges)


RESUME_FLAGS = frozenset(
    ("resume", "logdir", "overwrite", "episodes", "eval_episodes", "devices", "distributed",
     "checkpoint_every", "keep_checkpoints", "compile_cache")
)  # fmt: skip
"""The flags that apply to a resumed run; the others are fixed by its saved config."""


def given_flags(argv: list[str]) -> frozenset[str]:
    """The flags named on the command line, as field names (`--num-envs 4`, `--num-envs=4`,
    `--curl.encoder ...` give `num_envs` and `curl`). The `--no-...` forms of the boolean flags
    are left out: they all apply to a resumed run."""
    names = {f.name for f in dataclasses.fields(TrainArgs)} - {"train"}
    names |= {f.name for f in dataclasses.fields(TrainFlags)}
    flags = (a[2:].split("=")[0].split(".")[0] for a in argv if a.startswith("--"))
    return frozenset(f.replace("-", "_") for f in flags) & names


def check_resume(args: TrainArgs, given: frozenset[str]) -> None:
    """ValueError unless a --resume names its run and only flags that apply to it (`given`:
    the flags on the command line, `given_flags`)."""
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
