"""Export a run's greedy policy to one `.npz` file that `mjx_reach.policy` runs with NumPy alone.

`python train.py export --checkpoint RUN --out policy.npz` calls `export_run`. The file holds
the actor's weights (its encoder included), and for the detector pipelines the frozen detector,
under plain names, not Flax's, so the reader needs nothing of this project but NumPy:

    encoder/conv{i}/{kernel,bias}    (3, 3, C_in, C_out) VALID convs, ReLU       (pixel encoders)
    encoder/dense{i}/{kernel,bias}   ReLU dense layers after the flattened convs  (pixel encoders)
    encoder/out/{kernel,bias}        dense to the features; encoder/norm/{scale,bias} LayerNorm
    actor/hidden{i}/{kernel,bias}    the actor MLP (ReLU; actor/norm{i}/... before it if used)
    actor/mean/{kernel,bias}         the pre-tanh mean: the greedy action is tanh(mean)
    detector/stem/..., detector/stage{s}_block{b}/{depthwise,pointwise}/...,
    detector/cls{l}/..., detector/loc{l}/...   the SSD-lite (`detector.model.SSDLite`), same names
    detector/priors                  (P, 4) default boxes (cx, cy, w, h) in [0, 1]

and `meta`, one JSON string: the pipeline, the observation layout (keys, shapes, units), every
layer's hyperparameters, the action scaling (velocity limits, the joint ranges the env keeps by
limiting the velocity, the control period), the cameras (pose, fovy, size), the detector
pipelines' episode memory (detect every 5 steps into a 5-deep FIFO, or once at episode start),
and the run's saved config. Only the greedy path is exported: no critic, no log-std head.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import numpy as np

from mjx_reach import logs, networks, runs, sac, training
from mjx_reach.detector.boxes import default_boxes
from mjx_reach.detector.model import Detector
from mjx_reach.detector_obs import DETECT_EVERY, HISTORY, OBS_KEY
from mjx_reach.env import (
    ARM_JOINTS,
    CAMERAS,
    DETECTOR_CAMERA,
    VELOCITY_LIMITS,
    EnvConfig,
    load_model,
)
from mjx_reach.pipelines import Pipeline
from mjx_reach.policy import FORMAT, VERSION  # the reader's: one definition of the format


def check_out(path: Path, overwrite: bool = False) -> None:
    """FileExistsError if `path` exists and `overwrite` is off, or is a folder; ValueError if its
    folder cannot be written (checked before any work)."""
    logs.check_output_file(path, "--out", overwrite)


def export_run(
    out: Path,
    trainer: training.Trainer,
    checkpoint_dir: Path,
    config: dict[str, Any],
    step: int | None = None,
    overwrite: bool = False,
    seed_index: int = 0,
) -> tuple[Path, int]:
    """Restore checkpoint `step` (default the latest) of a run and write one agent's greedy
    policy (`seed_index`: which of a `--seeds N` run's agents).

    Args:
        out: the `.npz` to write (any name: no suffix is added).
        trainer: the run's `training.Trainer`, rebuilt from `config` (its detector loaded).
        checkpoint_dir: the run's `checkpoints/` folder.
        config: the config dict saved with the checkpoint (kept in the file's meta).

    Returns:
        The path written and the checkpoint step it holds.
    """
    check_out(out, overwrite)
    if trainer.config.true_boxes:
        raise ValueError(
            "this run read the true boxes of the simulator's segmentation (--true-boxes), which "
            "a real arm does not have: export a run of a trained detector"
        )
    # Shapes only: every renderer draws the same frames, and the JAX one runs anywhere.
    shapes_of = dataclasses.replace(
        trainer, env_config=dataclasses.replace(trainer.env_config, render_backend="jax")
    )
    seeds = trainer.config.seeds
    if not 0 <= seed_index < seeds:
        raise ValueError(
            f"--seed-index {seed_index} is not an agent of this run: it trained {seeds} seed(s), "
            f"so pass 0 to {seeds - 1}"
        )
    state, step = runs.restore_run(checkpoint_dir, shapes_of, config, step)
    meta, arrays = policy_arrays(
        training.select_seed(state.agent, seed_index),
        trainer.pipeline,
        trainer.env_config,
        trainer.detector,
        config,
    )
    meta["source"] = {
        "checkpoint": str(Path(checkpoint_dir).absolute()),
        "step": step,
        "seed": trainer.config.seed + seed_index,
    }
    return write(out, meta, arrays, overwrite), step


def policy_arrays(
    agent: sac.SACState,
    pipeline: Pipeline,
    env_config: EnvConfig,
    trained_detector: Detector | None = None,
    run_config: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The file's `meta` dict and named float32 arrays of `agent`'s greedy actor.

    Args:
        agent: the SAC state; its `actor` module and `actor_params` are what is exported.
        pipeline: the run's pipeline (observation keys, detector mode).
        env_config: the run's env (frame size, control period).
        trained_detector: the frozen detector of the detector pipelines.
        run_config: the run's saved config dict, kept for the record.
    """
    params = jax.device_get(agent.actor_params)
    encoder_meta, arrays = _encoder(agent.actor.encoder, params.get("encoder", {}))
    actor_meta, actor_arrays = _actor(agent.actor, params)
    arrays.update(actor_arrays)
    meta: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "pipeline": pipeline.name,
        "obs_keys": list(pipeline.obs_keys),
        "observation": _observation(pipeline, env_config),
        "encoder": encoder_meta,
        "actor": actor_meta,
        "action": _action(env_config),
        "run_config": run_config or {},
    }
    if pipeline.render:
        meta["cameras"] = _cameras(env_config.image_size)
    if pipeline.detector_mode is not None:
        if trained_detector is None:
            raise ValueError(f"the {pipeline.name} pipeline's export needs its trained detector")
        meta["detector"], detector_arrays = _detector(pipeline.detector_mode, trained_detector)
        arrays.update(detector_arrays)
    return meta, arrays


def write(
    path: Path, meta: dict[str, Any], arrays: dict[str, np.ndarray], overwrite: bool = False
) -> Path:
    """Write `meta` (as JSON) and `arrays` to `path` as one `.npz`, atomically (a temporary file
    renamed), so an interrupted export never leaves half a policy behind."""
    check_out(path, overwrite)
    buffer = io.BytesIO()  # np.savez on a file object: no ".npz" appended to the name
    np.savez(buffer, meta=np.asarray(json.dumps(meta)), **arrays)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(buffer.getvalue())
    os.replace(tmp, path)
    return path


def _layer(prefix: str, params: dict[str, Any]) -> dict[str, np.ndarray]:
    return {f"{prefix}/{k}": np.asarray(v, np.float32) for k, v in params.items()}


def _layer_norm_epsilon() -> float:
    return float(nn.LayerNorm().epsilon)


def _encoder(encoder: nn.Module | None, params: dict[str, Any]):
    """Meta and arrays of the actor's encoder (`networks.ConcatEncoder` or
    `networks.PixelStateEncoder` of a `networks.ConvEncoder`)."""
    if encoder is None or isinstance(encoder, networks.ConcatEncoder):
        keys = networks.STATE_KEYS if encoder is None else encoder.keys
        return {"type": "concat", "keys": list(keys)}, {}
    conv = getattr(encoder, "pixel_encoder", None)
    if not (
        isinstance(encoder, networks.PixelStateEncoder) and isinstance(conv, networks.ConvEncoder)
    ):
        raise ValueError(f"cannot export the encoder {type(encoder).__name__}")
    p = params[networks.PIXEL_ENCODER]
    arrays: dict[str, np.ndarray] = {}
    for i in range(len(conv.filters)):
        arrays.update(_layer(f"encoder/conv{i}", p[f"Conv_{i}"]))
    for i in range(len(conv.hidden_sizes)):
        arrays.update(_layer(f"encoder/dense{i}", p[f"Dense_{i}"]))
    arrays.update(_layer("encoder/out", p[f"Dense_{len(conv.hidden_sizes)}"]))
    if conv.layer_norm_tanh:
        arrays.update(_layer("encoder/norm", p["LayerNorm_0"]))
    meta = {
        "type": "pixels",
        "pixel_key": encoder.pixel_key,
        "keys": list(encoder.keys),
        "strides": list(conv.strides),
        "hidden": len(conv.hidden_sizes),
        "layer_norm_tanh": conv.layer_norm_tanh,
        "crop_size": conv.crop_size,
        "layer_norm_epsilon": _layer_norm_epsilon(),
    }
    return meta, arrays


def _actor(actor: networks.Actor, params: dict[str, Any]):
    mlp = params["MLP_0"]
    arrays: dict[str, np.ndarray] = {}
    for i in range(len(actor.hidden_sizes)):
        arrays.update(_layer(f"actor/hidden{i}", mlp[f"Dense_{i}"]))
        if actor.use_layer_norm:
            arrays.update(_layer(f"actor/norm{i}", mlp[f"LayerNorm_{i}"]))
    arrays.update(_layer("actor/mean", params["mean"]))
    meta = {
        "hidden": len(actor.hidden_sizes),
        "layer_norm": actor.use_layer_norm,
        "layer_norm_epsilon": _layer_norm_epsilon(),
    }
    return meta, arrays


def _observation(pipeline: Pipeline, env_config: EnvConfig) -> dict[str, Any]:
    """Shape, dtype and meaning of each input `act` takes (the detector entries are made by the
    policy itself from the front frame)."""
    size = env_config.image_size
    inputs = {
        "joints": {"shape": [len(ARM_JOINTS)], "dtype": "float32", "names": list(ARM_JOINTS),
                   "units": "rad"},
        "tip": {"shape": [3], "dtype": "float32", "units": "m, world frame (sim): the point "
                "between the finger ends"},
        "target": {"shape": [3], "dtype": "float32", "units": "m, world frame (sim): the ball "
                   "centre"},
        "pixels": {"shape": [len(CAMERAS), size, size, 3], "dtype": "uint8",
                   "cameras": list(CAMERAS), "units": "RGB, row 0 at the top"},
    }  # fmt: skip
    needed = {*pipeline.obs_keys, *(("pixels",) if pipeline.render else ())}
    return {k: v for k, v in inputs.items() if k in needed}


def _action(env_config: EnvConfig) -> dict[str, Any]:
    """The env's action scaling: [-1, 1] times the velocity limits, then limited so no joint
    leaves its range within one control period (`env.ReachEnv._limit_velocity`)."""
    m = load_model()
    ranges = np.array([m.jnt_range[m.joint(j).id] for j in ARM_JOINTS])
    return {
        "velocity_limits": [float(v) for v in VELOCITY_LIMITS],
        "joint_low": ranges[:, 0].tolist(),
        "joint_high": ranges[:, 1].tolist(),
        "control_dt": float(m.opt.timestep * env_config.n_substeps),
        "episode_length": env_config.episode_length,
    }


def _cameras(image_size: int) -> dict[str, Any]:
    """Each camera as MuJoCo places it: parent body, position and (w, x, y, z) orientation in
    that body's frame, vertical field of view; square `image_size` frames."""
    m = load_model()
    out = {}
    for name in CAMERAS:
        cam = m.camera(name)
        out[name] = {
            "body": m.body(int(cam.bodyid[0])).name or "world",
            "pos": cam.pos.tolist(),
            "quat": cam.quat.tolist(),
            "fovy_deg": float(cam.fovy[0]),
            "width": image_size,
            "height": image_size,
        }
    return out


def _detector(mode: str, trained: Detector) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The SSD-lite's layers (names as `detector.model.SSDLite`'s) and what its pipeline
    remembers."""
    cfg, params = trained.model, jax.device_get(trained.params)
    arrays = _layer("detector/stem", params["stem"])
    # `SSDLite`: the first block of every stage after the first downsamples.
    stages = [[2 if s > 0 and b == 0 else 1 for b in range(n)] for s, n in enumerate(cfg.blocks)]
    blocks = [f"stage{s}_block{b}" for s, n in enumerate(cfg.blocks) for b in range(n)]
    heads = [f"{kind}{level}" for level in range(len(cfg.blocks)) for kind in ("cls", "loc")]
    for name in blocks + heads:
        for part in ("depthwise", "pointwise"):
            arrays.update(_layer(f"detector/{name}/{part}", params[name][part]))
    arrays["detector/priors"] = default_boxes(cfg)
    meta = {
        "mode": mode,
        "obs_key": OBS_KEY[mode],
        "camera": DETECTOR_CAMERA,
        "image_size": cfg.image_size,
        "stem_stride": 2,
        "stage_strides": stages,
        "variances": list(cfg.variances),
        "score_threshold": trained.inference.score_threshold,
        "every": DETECT_EVERY,
        "history": HISTORY,
    }
    return meta, arrays
