"""Labelled front-camera frames from the simulator itself.

Random arm poses and ball positions, rendered with the JAX ray caster (`mjx_reach.render`)
inside jit; the labels are the min/max pixel extents of each class's pixels in the per-pixel
geom-id segmentation, so they are exact (the head is the union box of the geoms `head`,
`finger_left` and `finger_right`); an object with fewer than `min_pixels` pixels (hidden or out
of view) is marked invalid, never invented.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from mjx_reach import render
from mjx_reach.detector.boxes import boxes_from_segmentation
from mjx_reach.detector.config import BALL_GEOM, HEAD_GEOMS, MAX_OBJECTS, DetectorConfig
from mjx_reach.env import ARM_JOINTS, DETECTOR_CAMERA, EnvConfig, load_model, posed_data

_DEFAULT_CFG = DetectorConfig()
_DEFAULT_ENV = EnvConfig()


@struct.dataclass
class Batch:
    """Generated frames with their labels (leading axis n).

    images: (n, H, W, 3) uint8 front-camera frames; boxes: (n, 2, 4) float32 corner boxes
    `(x0, y0, x1, y1)` in [0, 1] (slot 0 head, slot 1 ball); labels: (n, 2) int32 (1, 2);
    valid: (n, 2) float32, 1 where the object has >= `min_pixels` pixels; pixels: (n, 2)
    float32 visible pixels of each object; ball_uv: (n, 2) float32 pinhole projection of the
    ball centre in pixels `(u, v)` (pixel (r, c) spans [c, c + 1) x [r, r + 1)).
    """

    images: jax.Array
    boxes: jax.Array
    labels: jax.Array
    valid: jax.Array
    pixels: jax.Array
    ball_uv: jax.Array


@dataclasses.dataclass(frozen=True)
class _Sim:
    """Static simulator handles of the data generator (built once per config)."""

    mj_model: mujoco.MjModel
    mjx_model: mjx.Model
    scene: render.Scene
    qpos_adr: np.ndarray
    mocap: int
    tip_site: int
    cam: int
    head_ids: tuple[int, ...]
    ball_id: int
    focal: float


@functools.lru_cache(maxsize=4)
def _sim(image_size: int) -> _Sim:
    m = load_model()
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, DETECTOR_CAMERA)
    # Concrete arrays even when first called inside a trace: they are cached across traces.
    with jax.ensure_compile_time_eval():
        mjx_model = mjx.put_model(m)
        scene = render.make_scene(m, image_size, image_size, (DETECTOR_CAMERA,))
    return _Sim(
        mj_model=m,
        mjx_model=mjx_model,
        scene=scene,
        qpos_adr=np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS]),
        mocap=int(m.body_mocapid[m.body("target").id]),
        tip_site=m.site("tip").id,
        cam=cam,
        head_ids=tuple(m.geom(g).id for g in HEAD_GEOMS),
        ball_id=m.geom(BALL_GEOM).id,
        focal=(image_size / 2) / math.tan(math.radians(float(m.cam_fovy[cam])) / 2),
    )


def _posed(sim: _Sim, arm_qpos: jax.Array, ball_pos: jax.Array) -> mjx.Data:
    """Batched scenes at arm joint angles (n, 6) with the ball at (n, 3) (`env.posed_data`)."""
    qpos0 = jnp.asarray(sim.mj_model.qpos0, jnp.float32)
    return jax.vmap(
        lambda q, b: posed_data(sim.mjx_model, sim.mocap, qpos0.at[sim.qpos_adr].set(q), b)
    )(arm_qpos, ball_pos)


def render_batch(
    cfg: DetectorConfig, arm_qpos: jax.Array, ball_pos: jax.Array, key: jax.Array | None = None
) -> Batch:
    """Render and label front-camera frames of given arm poses and ball positions.

    Args:
      arm_qpos: (n, 6) joint angles; ball_pos: (n, 3) world ball centres.
      key: for the colour/light jitter (`cfg.data.colour_jitter`); None renders the nominal scene.

    Returns:
      Batch of n frames (jittable; n is the static leading size).
    """
    sim = _sim(cfg.model.image_size)
    n = arm_qpos.shape[0]
    data = _posed(sim, arm_qpos, ball_pos)
    scene = sim.scene
    if key is None or cfg.data.colour_jitter <= 0:
        jitter = jnp.ones((n, 3 + scene.colour.shape[0]), jnp.float32)
    else:
        j = cfg.data.colour_jitter
        jitter = jax.random.uniform(key, (n, 3 + scene.colour.shape[0]), minval=1 - j, maxval=1 + j)

    def draw(jit, d):
        s = scene.replace(
            ambient=scene.ambient * jit[0],
            diffuse=scene.diffuse * jit[1],
            colour=jnp.clip(scene.colour * jit[3:, None] * jit[2], 0.0, 1.0),
        )
        return render.render(s, d)

    frames = jax.vmap(draw)(jitter, data)
    seg = frames.seg[:, 0]  # (n, H, W)
    boxes, valid, pixels = jax.vmap(
        lambda s: boxes_from_segmentation(s, (sim.head_ids, (sim.ball_id,)), cfg.data.min_pixels)
    )(seg)
    # Pinhole projection of the ball centre (MuJoCo camera: looks along -z, y up).
    cam_pos, cam_mat = data.cam_xpos[:, sim.cam], data.cam_xmat[:, sim.cam]  # (n, 3), (n, 3, 3)
    p = jnp.einsum("nki,nk->ni", cam_mat, ball_pos - cam_pos)
    half = cfg.model.image_size / 2
    depth = jnp.maximum(-p[:, 2], 1e-6)
    ball_uv = jnp.stack(
        [half + sim.focal * p[:, 0] / depth, half - sim.focal * p[:, 1] / depth], axis=-1
    )
    labels = jnp.broadcast_to(jnp.asarray([1, 2], jnp.int32), (n, MAX_OBJECTS))
    return Batch(
        images=frames.rgb[:, 0],
        boxes=boxes,
        labels=labels,
        valid=valid,
        pixels=pixels,
        ball_uv=ball_uv,
    )


def sample_scene(
    key: jax.Array, n: int, cfg: DetectorConfig, env_cfg: EnvConfig = _DEFAULT_ENV
) -> tuple[jax.Array, jax.Array]:
    """Random arm poses (n, 6) (home pose + uniform `joint_noise`) and ball positions (n, 3)
    (uniform in the target box grown by `target_margin`, or near the tip for a fraction)."""
    sim = _sim(cfg.model.image_size)
    k_q, k_b, k_near, k_off = jax.random.split(key, 4)
    noise = jnp.asarray(cfg.data.joint_noise, jnp.float32)
    q = jnp.asarray(env_cfg.home_qpos, jnp.float32) + jax.random.uniform(
        k_q, (n, len(ARM_JOINTS)), minval=-noise, maxval=noise
    )
    lo = jnp.asarray(env_cfg.target_low, jnp.float32) - cfg.data.target_margin
    hi = jnp.asarray(env_cfg.target_high, jnp.float32) + cfg.data.target_margin
    ball = jax.random.uniform(k_b, (n, 3), minval=lo, maxval=hi)
    if cfg.data.near_head_fraction > 0:
        tip = _posed(sim, q, ball).site_xpos[:, sim.tip_site]
        off = jax.random.normal(k_off, (n, 3))
        off = off / jnp.linalg.norm(off, axis=-1, keepdims=True)
        off = off * cfg.data.near_head_radius * jax.random.uniform(k_near, (n, 1), minval=0.3)
        near = (
            jax.random.uniform(jax.random.fold_in(k_near, 1), (n, 1)) < cfg.data.near_head_fraction
        )
        ball = jnp.where(near, tip + off, ball)
    return q, ball


def make_dataset_batch(
    key: jax.Array, n: int, cfg: DetectorConfig = _DEFAULT_CFG, env_cfg: EnvConfig = _DEFAULT_ENV
) -> Batch:
    """`n` freshly simulated, rendered and labelled front-camera frames (jittable; `n`, `cfg`
    and `env_cfg` static)."""
    k_scene, k_jit = jax.random.split(key)
    q, ball = sample_scene(k_scene, n, cfg, env_cfg)
    return render_batch(cfg, q, ball, k_jit)
