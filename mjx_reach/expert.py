"""A scripted reaching controller: the demonstrations that pre-fill the replay buffer.

The paper seeds SAC's replay buffer with expert episodes (its imitation-learning variant). The
expert here is resolved-rate control by damped least squares (Wampler 1986; Nakamura & Hanafusa
1986) on the tip's translational Jacobian J (3, 6):

    qdot = J^T (J J^T + lambda^2 I)^-1 k (target - tip) + N qdot_wrist,
    N = I - J^+ J,   J^+ = J^T (J J^T + lambda^2 I)^-1,

where the null-space term `qdot_wrist` (DLS on the rotational Jacobian) turns the head towards
pointing down (leaning a little inwards for balls near the base, outwards for far ones), so the arm
stays in a comfortable pose, clear of singularities and of itself, without disturbing the reach to
first order. `qdot` is then scaled down uniformly (its direction kept) until every joint is
within `VELOCITY_LIMITS`, and divided by them to give the env's action in [-1, 1].

With `aim="ray"` the expert aims only where the pixel pipeline can: that pipeline sees the ball's
pixel in the front camera, i.e. the camera ray through the ball, but not its depth along it. The
controller's target is then a point on that ray: first just before it enters the target box, and
once the tip is on the ray (within `ray_capture`), `sweep_step` beyond the tip's own depth along
it, up to where the ray leaves the box. The tip so sweeps the ray through the ball and passes it.
Its action depends on the ray and the joint angles alone (the tip is a function of them), so a
policy that sees the pixel and the joints can copy it, where the straight reach is a function of
the unseen depth.

`expert_action` is one env and pure (jit/vmap-able); `rollout` records a batch of expert episodes
through `VecReachEnv` with one `jax.lax.scan` over the steps.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, Literal

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from mjx_reach.env import (
    ARM_JOINTS,
    DETECTOR_CAMERA,
    VELOCITY_LIMITS,
    ReachEnv,
    State,
    pose,
)
from mjx_reach.vec_env import VecEnv, VecReachEnv


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Gains of the scripted reacher. Frozen, so it can be a static argument."""

    gain: float = 10.0
    """k (1/s): tip velocity per metre of error. k * 0.05 s = 0.5 halves the error each control
    step once no joint saturates: fast, and far from the k * dt >= 1 overshoot boundary."""
    damping: float = 0.03
    """lambda (m) of the positional DLS: bounds joint speeds near singular poses."""
    wrist_gain: float = 4.0
    """Angular velocity (rad/s) per unit sine of the head's angle from its wanted axis."""
    wrist_damping: float = 0.1
    """lambda (dimensionless) of the rotational DLS of the null-space term."""
    lean: float = 3.0
    """Head lean (tangent of its tilt from down) per metre of the target's horizontal distance
    from the base axis beyond `lean_radius`: inwards for near targets, so a low ball by the base
    does not fold wrist 1 into the upper arm; outwards for far ones, so the wrist need not stretch.
    0 keeps the head pointing straight down."""
    lean_radius: float = 0.3
    """Horizontal target distance (m) at which the head points straight down."""
    aim: Literal["ball", "ray"] = "ball"
    """`ball`: straight at the ball (privileged); `ray`: sweep the front camera's ray through the
    ball (what the pixel pipeline's observation determines)."""
    ray_capture: float = 0.02
    """Distance (m) of the tip from the ray within which the `ray` expert sweeps along it."""
    sweep_step: float = 0.03
    """How far (m) beyond the tip's depth along the ray the sweeping target leads it."""
    ray_lead_in: float = 0.04
    """The `ray` expert joins the ray this far (m) before it enters the target box, so the tip is
    on the ray before it can pass a ball close to the box's face."""

    def __post_init__(self) -> None:
        if self.gain <= 0:
            raise ValueError(f"gain must be > 0, got {self.gain}")
        if self.damping <= 0:
            raise ValueError(f"damping must be > 0, got {self.damping}")
        if self.wrist_gain < 0:
            raise ValueError(f"wrist_gain must be >= 0, got {self.wrist_gain}")
        if self.wrist_damping <= 0:
            raise ValueError(f"wrist_damping must be > 0, got {self.wrist_damping}")
        if self.lean_radius < 0:
            raise ValueError(f"lean_radius must be >= 0, got {self.lean_radius}")
        if self.aim not in ("ball", "ray"):
            raise ValueError(f"aim must be 'ball' or 'ray', got {self.aim!r}")
        if self.ray_capture <= 0 or self.sweep_step <= 0 or self.ray_lead_in < 0:
            raise ValueError("ray_capture and sweep_step must be > 0, ray_lead_in >= 0")


@struct.dataclass
class Trajectory:
    """Expert steps, each field with leading axes (num_steps, num_envs).

    Row t holds the observation the action was chosen from and what `VecReachEnv.step` returned
    for it: `obs` of state t (joints, target, pixels when rendering), `action` (6,) in [-1, 1],
    and `reward`, `done`, `truncation`, `reset_step`, `success`, `distance` of state t + 1.
    The next observation of row t is `obs` of row t + 1 (for the last row: the final state's obs,
    see `next_observations`). A row with `reset_step` 1 crosses an episode boundary (state t was
    terminal, state t + 1 is a fresh episode) and is not a transition to learn from.
    """

    obs: dict[str, jax.Array]
    action: jax.Array
    reward: jax.Array
    done: jax.Array
    truncation: jax.Array
    reset_step: jax.Array
    success: jax.Array
    distance: jax.Array


def camera_position(env: ReachEnv, camera: str = DETECTOR_CAMERA) -> np.ndarray:
    """World position (3,) of a camera fixed to the world (the front camera), from MuJoCo."""
    m = env.mj_model
    if m.cam_bodyid[m.camera(camera).id] != 0:
        raise ValueError(f"camera {camera!r} is not fixed to the world")
    data = mujoco.MjData(m)
    mujoco.mj_kinematics(m, data)
    mujoco.mj_camlight(m, data)
    return data.cam_xpos[m.camera(camera).id].copy()


def ray_span(
    camera: jax.Array, ball: jax.Array, low: jax.Array, high: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The unit ray (3,) from `camera` through `ball`, and the distances along it (scalars) at
    which it enters and leaves the box [`low`, `high`] (slab intersection; the ball is inside).
    Leading batch axes broadcast."""
    u = ball - camera
    u = u / jnp.linalg.norm(u, axis=-1, keepdims=True)
    safe = jnp.where(jnp.abs(u) < 1e-9, 1e-9, u)
    t0, t1 = (low - camera) / safe, (high - camera) / safe
    return u, jnp.max(jnp.minimum(t0, t1), axis=-1), jnp.min(jnp.maximum(t0, t1), axis=-1)


def ray_target(
    camera: jax.Array,
    ball: jax.Array,
    tip: jax.Array,
    low: jax.Array,
    high: jax.Array,
    config: ExpertConfig,
) -> jax.Array:
    """The `ray` expert's target (3,), on the ray from `camera` through `ball`: `ray_lead_in`
    before its entry into the box [`low`, `high`] until `tip` is within `ray_capture` of the
    ray, then `sweep_step` beyond the tip's depth along it (at most the ray's exit from the box).
    """
    u, near, far = ray_span(camera, ball, low, high)
    near = near - config.ray_lead_in
    depth = jnp.dot(tip - camera, u)
    off_ray = jnp.linalg.norm(tip - (camera + depth * u))
    s = jnp.where(
        off_ray > config.ray_capture, near, jnp.clip(depth + config.sweep_step, near, far)
    )
    return camera + s * u


def expert_action(env: ReachEnv, state: State, config: ExpertConfig = ExpertConfig()) -> jax.Array:
    """The expert's normalised joint-velocity command for one env.

    Args:
      env: the reach env (its model and tip site are read, nothing is changed).
      state: one env's state (no batch axis; `jax.vmap` for a batch).
      config: controller gains.

    Returns:
      (6,) float32 action in [-1, 1], the env's normalised joint velocities.
    """
    m = env.mj_model
    qvel_adr = np.array([m.jnt_dofadr[m.joint(j).id] for j in ARM_JOINTS])
    tip_id = m.site("tip").id
    head_id = m.site_bodyid[tip_id]
    limits = jnp.asarray(VELOCITY_LIMITS, jnp.float32)

    # `mjx.jac` needs `cdof`/`subtree_com`, which `env.step` does not refresh after its last
    # substep; recomputing from qpos makes the action a function of qpos and the target alone.
    d = mjx.com_pos(env.mjx_model, pose(env.mjx_model, state.data))
    tip = d.site_xpos[tip_id]
    jacp, jacr = mjx.jac(env.mjx_model, d, tip, head_id)  # (nv, 3) each
    jp = jacp[qvel_adr].T  # (3, 6)
    jr = jacr[qvel_adr].T  # (3, 6)

    eye = jnp.eye(3, dtype=jp.dtype)
    jp_pinv = jp.T @ jnp.linalg.inv(jp @ jp.T + config.damping**2 * eye)  # (6, 3)
    target = state.info["target_pos"]
    if config.aim == "ray":
        cfg = env.config
        low, high = jnp.asarray(cfg.target_low), jnp.asarray(cfg.target_high)
        target = ray_target(jnp.asarray(camera_position(env)), target, tip, low, high, config)
    qdot = jp_pinv @ (config.gain * (target - tip))

    # Head axis (z of the head body) towards `want`, down leaning along the horizontal radial
    # direction of the target: rotate about z x want.
    z = d.xmat[head_id][:, 2]
    radius = jnp.linalg.norm(target[:2])
    radial = target[:2] / jnp.maximum(radius, 1e-6)
    lean = config.lean * (radius - config.lean_radius)
    want = jnp.concatenate([lean * radial, -jnp.ones(1, z.dtype)])
    want = want / jnp.linalg.norm(want)
    omega = config.wrist_gain * jnp.cross(z, want)
    jr_pinv = jr.T @ jnp.linalg.inv(jr @ jr.T + config.wrist_damping**2 * eye)  # (6, 3)
    null = jnp.eye(6, dtype=jp.dtype) - jp_pinv @ jp
    qdot = qdot + null @ (jr_pinv @ omega)

    # One common factor keeps the direction (and so the straight-line tip motion).
    action = qdot / limits
    action = action / jnp.maximum(1.0, jnp.max(jnp.abs(action)))
    return jnp.where(jnp.isfinite(action), action, 0.0).astype(jnp.float32)


def rollout(
    env: ReachEnv,
    key: jax.Array,
    num_envs: int,
    num_steps: int,
    noise_scale: float | jax.Array = 0.0,
    config: ExpertConfig = ExpertConfig(),
    vec: VecEnv | None = None,
) -> tuple[State, Trajectory]:
    """Record `num_steps` expert steps of `num_envs` envs (pure; `make_rollout` jits it).

    Envs reset themselves on the step after an episode ends (`VecReachEnv`), so with
    `num_steps = episode_length` every env finishes at least its first episode.

    Args:
      env: the reach env; rendering (and so `obs["pixels"]`) follows its config.
      key: one PRNG key; split into the reset key and one exploration key per step.
      num_envs: batch size.
      num_steps: control steps to record.
      noise_scale: std of Gaussian noise added to the normalised action before clipping to
        [-1, 1] (0: the deterministic expert). May be traced, so one compiled rollout serves
        every noise level.
      config: controller gains.
      vec: the batched env to record in (`num_envs` of them); default `VecReachEnv(env,
        num_envs)`. A wrapper that adds observations (`detector_obs.DetectorObsEnv`) goes here.

    Returns:
      The state after the last step (its `obs` is the next observation of the last row) and the
      `Trajectory` with leading axes (num_steps, num_envs).
    """
    vec = VecReachEnv(env, num_envs) if vec is None else vec
    if vec.num_envs != num_envs:
        raise ValueError(f"vec steps {vec.num_envs} envs, num_envs is {num_envs}")
    reset_key, noise_key = jax.random.split(key)
    act = jax.vmap(functools.partial(expert_action, env, config=config))

    def body(state: State, t: jax.Array) -> tuple[State, Trajectory]:
        noise = jax.random.normal(jax.random.fold_in(noise_key, t), (num_envs, env.action_size))
        action = jnp.clip(act(state) + noise_scale * noise, -1.0, 1.0)
        nxt = vec.step(state, action)
        row = Trajectory(
            obs=state.obs,
            action=action,
            reward=nxt.reward,
            done=nxt.done,
            truncation=nxt.info["truncation"],
            reset_step=nxt.info["reset_step"],
            success=nxt.metrics["success"],
            distance=nxt.metrics["distance"],
        )
        return nxt, row

    return jax.lax.scan(body, vec.reset(reset_key), jnp.arange(num_steps))


def make_rollout(
    env: ReachEnv,
    num_envs: int,
    num_steps: int,
    config: ExpertConfig = ExpertConfig(),
    compiler_options: dict[str, Any] | None = None,
) -> Callable[..., tuple[State, Trajectory]]:
    """`rollout` with its sizes and gains baked in and jitted.

    Args:
      env: the reach env.
      num_envs: batch size.
      num_steps: control steps to record.
      config: controller gains.
      compiler_options: XLA options for `jax.jit`; CPU tests pass
        `{"xla_backend_optimization_level": 0}`, which about halves the compile.

    Returns:
      `fn(key, noise_scale=0.0) -> (final_state, trajectory)`; `noise_scale` reaches the
      compiled function as a float32 array, so changing it never recompiles.
    """
    jitted = jax.jit(
        functools.partial(rollout, env, num_envs=num_envs, num_steps=num_steps, config=config),
        compiler_options=compiler_options,
    )

    def fn(key: jax.Array, noise_scale: float = 0.0) -> tuple[State, Trajectory]:
        return jitted(key, noise_scale=jnp.asarray(noise_scale, jnp.float32))

    return fn


def next_observations(traj: Trajectory, final_obs: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """The next observation of every row: `obs` shifted by one step, `final_obs` appended.

    Args:
      traj: a `Trajectory` with leading axes (T, B).
      final_obs: the final state's obs, leading axis (B,).

    Returns:
      A dict like `traj.obs`, (T, B, ...).
    """
    return jax.tree.map(lambda o, f: jnp.concatenate([o[1:], f[None]], axis=0), traj.obs, final_obs)


@jax.jit
def first_episode_stats(traj: Trajectory) -> tuple[jax.Array, jax.Array]:
    """Whether each env's first episode succeeded, and on which step.

    Args:
      traj: a `Trajectory` from the first reset on, (T, B), T >= the episode length.

    Returns:
      `reached` (B,) bool and `steps` (B,) int32: control steps until the first success
      (1-based), or T + 1 where the first episode did not succeed.
    """
    num_steps = traj.done.shape[0]
    t = jnp.arange(num_steps)[:, None]
    # Rows up to and including the first `done` belong to the first episode.
    first_done = jnp.argmax(traj.done > 0, axis=0)
    first_done = jnp.where(jnp.any(traj.done > 0, axis=0), first_done, num_steps - 1)
    hit = (traj.success > 0) & (t <= first_done[None])
    reached = jnp.any(hit, axis=0)
    steps = jnp.where(reached, jnp.argmax(hit, axis=0) + 1, num_steps + 1)
    return reached, steps.astype(jnp.int32)
