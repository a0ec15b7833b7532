"""A run as the CLI, a notebook or a bench script builds it: the measured defaults between its
configs, and its saved format (the configs as JSON beside every checkpoint, and the copy of its
detector).

`sac_config` (and `demo_fraction`) give the settings a run of a pipeline and reward should use:
the preset, then the defaults measured for that case (docs/RESULTS.md), then whatever is asked
explicitly. They are resolved once, when the run starts, and saved with it, so a default that
changes later never changes what a saved run was. The
rules that are not defaults but requirements (cloning needs demos in their own buffer) are
enforced by `training.Trainer` itself, however it is built.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import jax
import jax.numpy as jnp

from mjx_reach import checkpoint, curl, sac, sharding, training
from mjx_reach.detector.model import Detector
from mjx_reach.detector.saved import load_detector as load_saved_detector
from mjx_reach.detector.saved import save_detector
from mjx_reach.env import EnvConfig
from mjx_reach.pipelines import get_pipeline

CONFIG_VERSION = 4
"""4: a run with demos saves its demo phase (`training.DemoPhase`); 3: the saved state has a
leading seed axis (`TrainConfig.seeds`); 2: the state pipeline observes the tip (its nets take 12
inputs, not 9)."""
ONE_AGENT_VERSIONS = (2,)
"""Saved before the seed axis: one agent's state, read as a run of one seed."""
INIT_DEMO_VERSIONS = (2, 3)
"""Saved when the init recorded the demos: the state has no demo phase, read as one that is
over."""
CURL_BEFORE_JOINT = {"update": "separate", "compute_dtype": "float32"}
"""The `CurlConfig` of runs saved before its `update` and `compute_dtype` fields existed (CURL's
two steps in float32, the defaults then); a field a saved run lacks is otherwise its default."""
PIXEL_BUFFER_SIZE = 100_000  # default replay capacity of the pipelines that store frames
SPARSE_INIT_ALPHA = 0.01  # default initial temperature with a sparse reward
BC_TARGET_ENTROPY = -18.0  # default entropy target with behaviour cloning: -3 per action dimension
GPU_UPDATES_PER_STEP = {"continuous": 64, "sparse": 32}
"""Default gradient updates per env step, by reward, of the pipelines that store no frames
(`state`, `boxes`, `boxes-offset`, `pixel`) with the default preset on a GPU: the recipes of
docs/RESULTS.md (state 99.9% and pixel 98.7% at 3,000 episodes with 64; sparse state with 32).
The CPU preset keeps its 4 (64 would be 16 times the gradient steps of `python train.py`), and
the frame pipelines the preset's 16 or their `Pipeline.gpu_updates_per_step` (`image`: 4)."""
GPU_SPARSE_CLONING_UPDATES_PER_STEP = 16
"""The same with a sparse reward and cloned demos: at 32 the critic overestimates late (mean Q
past 1.0, the most a sparse return can be) and the run falls from 99.8% to 66.7% by 3,000
episodes (state, `--preset gpu`, seed 2, on a CPU; the GPU table's cell fell to 95.3%); at 16,
seeds 0-2 ended at 100.0%, 100.0% and 99.8%, mean Q at most 0.91 (docs/RESULTS.md)."""
SPARSE_DEMO_FRACTION = 0.5  # default demo share of every batch with a sparse reward
DEMO_BC_WEIGHT = 10.0
"""Default behaviour cloning of the demos in their own buffer, for the pipelines that clone them
(`pipelines.Pipeline.clone_demos`: `state` and the detector pipelines)."""
RUN_DETECTOR = "detector"
"""Where a boxes or pixel run keeps the copy of its frozen detector, inside its run directory: the
run is then evaluated with the detector it was trained with, wherever the original goes."""


SACPreset = Literal["default", "gpu", "paper"]
"""SAC presets: `default` is the GPU's on a GPU and the smaller CPU one on a CPU; `gpu` is the
GPU's on any device (a CPU run of it computes what a GPU run of the same flags does, slowly);
`paper` is the paper's table."""


def default_sac_config() -> sac.SACConfig:
    """The default preset, made smaller on a CPU so `python train.py` learns in minutes there."""
    if jax.default_backend() == "cpu":
        return sac.SACConfig(batch_size=256, updates_per_step=4, min_replay_size=5_000)
    return sac.SACConfig()


def _gpu_recipe(preset: SACPreset) -> bool:
    """Whether the preset is the GPU's (`gpu`, or `default` on a GPU)."""
    return preset == "gpu" or (preset == "default" and jax.default_backend() == "gpu")


def sac_config(
    pipeline: str,
    reward: str,
    preset: SACPreset = "default",
    separate_demos: bool = False,
    **overrides: Any,
) -> sac.SACConfig:
    """The SAC settings of a run of `pipeline` with `reward`.

    The preset (`default_sac_config()`, the GPU's `SACConfig()` or `SACConfig.paper()`), with
    these measured defaults
    unless `overrides` sets the field (None values count as not set):

    - a sparse reward: `init_alpha` 0.01 and no entropy backup (its reward of 1 per success is
      100x smaller than the continuous bonus; at 0.2 the entropy term outweighs it for the whole
      run, and the bonus lost by ending an episode outweighs the reward);
    - `Pipeline.n_step` where it is not 1 (`boxes`: 3-step returns);
    - a pipeline that clones its demos (`Pipeline.clone_demos`: `state` and the detector
      pipelines, whose demos sweep the ball's camera ray) with `separate_demos`: `bc_weight` 10
      (cloning took `pixel` from 51.6% to 98.7% at 3,000 episodes; on a CPU, sparse `state`
      from 45.1% to 99.1%, and on the true boxes `boxes-offset` from 27.1% to 93.3% and
      `boxes` from 5.2% to 15.3%);
    - `bc_weight` > 0: `target_entropy` -18 (cloning holds the entropy under SAC's usual -6, and
      against that target alpha climbs until the run collapses);
    - a pipeline that stores frames: `buffer_size` at most 1e5 (a 64x64 two-camera frame is
      24.6 kB: 2.5 GB), and with the GPU's preset its `Pipeline.gpu_updates_per_step` if set
      (`image`: 4);
    - the GPU's preset (`gpu`, or `default` on a GPU), a pipeline that stores no frames:
      `updates_per_step` of `GPU_UPDATES_PER_STEP`, or `GPU_SPARSE_CLONING_UPDATES_PER_STEP`
      with a sparse reward and cloned demos.

    Args:
        pipeline, reward: as `TrainConfig.pipeline` and `EnvConfig.reward`.
        preset: "default", "gpu" or "paper" (`SACPreset`).
        separate_demos: the run has demos in their own buffer (`TrainConfig.demo_mode`
            "separate"), which cloning needs.
        **overrides: `SACConfig` fields.
    """
    base = {"paper": sac.SACConfig.paper, "gpu": sac.SACConfig}.get(preset, default_sac_config)()
    given = {k: v for k, v in overrides.items() if v is not None}
    pipe = get_pipeline(pipeline)
    frames = "pixels" in pipe.obs_keys
    defaults: dict[str, Any] = {}
    if reward == "sparse":
        defaults.update(init_alpha=SPARSE_INIT_ALPHA, backup_entropy=False)
    if pipe.n_step != 1:
        defaults["n_step"] = pipe.n_step
    if pipe.clone_demos and separate_demos:
        defaults["bc_weight"] = DEMO_BC_WEIGHT
    if given.get("bc_weight", defaults.get("bc_weight")):
        defaults["target_entropy"] = BC_TARGET_ENTROPY
    if frames:
        # The detector pipelines render too, but store 8 to 16 floats a step: the preset's.
        defaults["buffer_size"] = min(base.buffer_size, PIXEL_BUFFER_SIZE)
        if _gpu_recipe(preset) and pipe.gpu_updates_per_step:
            defaults["updates_per_step"] = pipe.gpu_updates_per_step
    elif _gpu_recipe(preset):
        cloning = reward == "sparse" and given.get("bc_weight", defaults.get("bc_weight"))
        defaults["updates_per_step"] = (
            GPU_SPARSE_CLONING_UPDATES_PER_STEP if cloning else GPU_UPDATES_PER_STEP[reward]
        )
    return dataclasses.replace(base, **{**defaults, **given})


def demo_fraction(reward: str, given: float | None = None) -> float:
    """The demo share of every batch (`TrainConfig.demo_fraction`): `given`, else 0.5 with a
    sparse reward (its recipe: 96.8% at 5,000 episodes on a CPU), else `TrainConfig`'s 0.25."""
    if given is not None:
        return given
    return SPARSE_DEMO_FRACTION if reward == "sparse" else training.TrainConfig.demo_fraction


def asymmetric_critic(pipeline: str, given: bool | None = None) -> bool:
    """Whether the critic reads the true state (`TrainConfig.asymmetric_critic`): `given`, else
    the pipeline's measured default (`Pipeline.asymmetric_critic`: `boxes` and `pixel`)."""
    return get_pipeline(pipeline).asymmetric_critic if given is None else given


def on_this_backend(trainer: training.Trainer) -> training.Trainer:
    """`trainer` as this machine runs it: a run trained with the Pallas (Triton) kernel draws
    with the JAX caster off a GPU, the same frames."""
    if trainer.env_config.render_backend != "pallas" or jax.default_backend() == "gpu":
        return trainer
    env_config = dataclasses.replace(trainer.env_config, render_backend="jax")
    return dataclasses.replace(trainer, env_config=env_config)


def resolve_backend(name: str) -> str:
    """`auto`: the Pallas (Triton) kernel on a GPU, else the JAX caster; both draw the same."""
    if name == "auto":
        return "pallas" if jax.default_backend() == "gpu" else "jax"
    if name == "pallas" and jax.default_backend() != "gpu":
        raise ValueError("--render-backend pallas needs a GPU (it is a Triton kernel); use jax")
    return name


def configs_to_json(trainer: training.Trainer) -> dict[str, Any]:
    """The run's configs as saved beside every checkpoint (and as `config.json`)."""
    return {
        "version": CONFIG_VERSION,
        "train": dataclasses.asdict(trainer.config),
        "env": dataclasses.asdict(trainer.env_config),
        "sac": dataclasses.asdict(trainer.sac_config),
        "curl": dataclasses.asdict(trainer.curl_config),
    }


def trainer_from_json(config: dict[str, Any], run_dir: Path) -> training.Trainer:
    """Rebuild the frozen configs of the run saved in `run_dir` (JSON lists back to tuples), and
    load its detector (a relative `detector` path is inside `run_dir`)."""
    if config.get("version") not in (CONFIG_VERSION, *INIT_DEMO_VERSIONS):
        readable = ", ".join(str(v) for v in (*INIT_DEMO_VERSIONS, CONFIG_VERSION))
        raise checkpoint.CheckpointError(
            f"checkpoint config version {config.get('version')!r} is not one this mjx_reach "
            f"reads ({readable}): it was written by another version of mjx_reach; evaluate it "
            "with that version"
        )
    build = checkpoint.config_from_json
    train_config = build(training.TrainConfig, config["train"])
    return training.Trainer(
        config=train_config,
        env_config=build(EnvConfig, config["env"]),
        sac_config=build(sac.SACConfig, config["sac"]),
        # Runs saved before CURL existed carry no "curl" entry, and runs saved before its joint
        # step and bf16 encoders no such fields: what they used fills them.
        curl_config=build(curl.CurlConfig, {**CURL_BEFORE_JOINT, **config.get("curl", {})}),
        detector=load_detector(train_config, run_dir),
    )


def state_shapes(
    trainer: training.Trainer,
    init_seeds: Callable[[jax.Array], training.TrainState] | None = None,
) -> training.TrainState:
    """The shapes of `trainer`'s training state, the seed axis included (`init_seeds` traced,
    default `trainer.init_seeds`)."""
    init_seeds = trainer.init_seeds if init_seeds is None else init_seeds
    return jax.eval_shape(init_seeds, training.seed_keys(trainer.config))


def state_layout(
    trainer: training.Trainer,
    mesh: jax.sharding.Mesh,
    init_seeds: Callable[[jax.Array], training.TrainState] | None = None,
) -> tuple[Any, Any]:
    """The shapes of `trainer`'s training state (the seed axis included) and their layout over
    `mesh`, as a training run lays them out: a program traced for them (the greedy evaluation at
    the end of a run, `train.py eval`'s) is then the same program, a compile-cache hit.

    `init_seeds`: the `trainer.init_seeds` object to trace, where the caller compiles that same
    object later (jax reuses the trace); default a fresh one.
    """
    shapes = state_shapes(trainer, init_seeds)
    layout = sharding.train_state_shardings(shapes, mesh, trainer.config.num_envs, seed_axis=True)
    return shapes, layout


def restore_run(
    directory: Path,
    trainer: training.Trainer,
    config: dict[str, Any],
    step: int | None = None,
    shardings: Any = None,
    shapes: Any = None,
) -> tuple[training.TrainState, int]:
    """Checkpoint `step` (default the latest) of a run, with its seed axis (`init_seeds`).

    Args:
        directory: the run's `checkpoints/` folder.
        trainer: the run's trainer (`trainer_from_json(config, ...)`).
        config: the config saved with that checkpoint (`checkpoint.load_config`): its version
            says whether the state has the seed axis.
        shardings: the layout to read into (`sharding.train_state_shardings(..., seed_axis=True)`);
            None for the default device.
        shapes: `state_shapes(trainer)` (or `state_layout`'s) where the caller has it (else
            traced here).

    Returns:
        `(state, step)`.

    Raises:
        CheckpointError: as `checkpoint.restore`.
    """
    version = config.get("version")
    if shapes is None:
        shapes = state_shapes(trainer)
    phase = shapes.demo_phase
    saved_shardings = shardings
    if version in INIT_DEMO_VERSIONS:  # saved without a demo phase: none to read
        shapes = shapes.replace(demo_phase=None)
        if shardings is not None:
            saved_shardings = shardings.replace(demo_phase=None)
    if version in ONE_AGENT_VERSIONS:
        abstract = checkpoint.abstract_state(jax.tree.map(lambda x: x[0], shapes))
        state, _, step = checkpoint.restore(directory, abstract, step)
        state = jax.tree.map(lambda x: x[None], state)
    else:
        abstract = checkpoint.abstract_state(shapes)
        if shardings is not None:
            abstract = sharding.with_shardings(abstract, saved_shardings)
        state, _, step = checkpoint.restore(directory, abstract, step)
    if version in INIT_DEMO_VERSIONS and phase is not None:
        state = state.replace(demo_phase=_finished_demo_phase(trainer, phase))
    return (state if shardings is None else jax.device_put(state, shardings)), step


def _finished_demo_phase(trainer: training.Trainer, shapes: Any) -> training.DemoPhase:
    """A demo phase of `shapes` that is over: a run saved when its init recorded the demos."""
    keys = jax.random.split(jax.random.key(0), shapes.keys.shape)  # never read once it is over
    step = jnp.full(shapes.step.shape, trainer.demo_steps, jnp.int32)
    return training.DemoPhase(keys=keys, step=step)


def load_detector(config: training.TrainConfig, base: Path = Path()) -> Detector | None:
    """The frozen detector of the detector pipelines, from `base / config.detector`
    (CheckpointError if unusable); None for the others and for a `true_boxes` run."""
    if get_pipeline(config.pipeline).detector_mode is None or config.true_boxes:
        return None
    return load_saved_detector(base / config.detector)


def keep_detector_copy(trainer: training.Trainer, logdir: Path) -> training.Trainer:
    """Save the trainer's (already loaded) detector into `logdir` and point its config there."""
    if trainer.detector is None:
        return trainer
    det, source = trainer.detector, trainer.config.detector
    save_detector(logdir / RUN_DETECTOR, det, copied_from=source)
    config = dataclasses.replace(trainer.config, detector=RUN_DETECTOR)
    return dataclasses.replace(trainer, config=config)
