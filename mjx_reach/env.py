"""The UR3 reach task as pure JAX functions over MJX (paper: "Reach Task", "Reward Benchmark").

A UR3 with six velocity-controlled joints must bring the tip of its head within `success_radius`
of a red ball placed uniformly at random in a reachable box. Observations are the six joint
angles, the privileged tip and ball positions (for the state pipeline and rewards only) and, when
the config asks for them, two 64x64 RGB camera frames (front, wrist). Actions are joint
velocities, given in [-1, 1] and scaled to the UR3's limits (180 deg/s base/shoulder/elbow,
360 deg/s wrists).

`ReachEnv.reset/step` handle one env and `jax.vmap` over a batch; `vec_env.VecReachEnv` is the
batched helper for training (all envs rendered at once, next-step auto-reset).

`ReachEnv` also follows the Brax (`brax.envs.Env`) and MuJoCo Playground (`MjxEnv`) interface: its
state is Playground's (`data`, `obs`, `reward`, `done`, `metrics`, `info`), the episode's step
and ball live in `data` (`time`, `mocap_pos`), which is what their auto-resets restore, and
`EnvConfig(brax=True)` hands the time limit to Brax's `EpisodeWrapper` (`mjx_reach.brax`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from importlib import resources
from typing import Any, Literal

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from mjx_reach import randomize, render
from mjx_reach.randomize import RandomizeConfig

ARM_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
CAMERAS = ("front", "wrist")
DETECTOR_CAMERA = "front"
"""The camera the detector reads (and whose ray the `pixel` pipeline's demos sweep)."""
# Joint velocity limits of the UR3 (rad/s): 180 deg/s for the big joints, 360 deg/s for wrists.
VELOCITY_LIMITS = (np.pi, np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi)


XML = "assets/ur3_reach.xml"


def load_model(distractor: bool = False) -> mujoco.MjModel:
    """The UR3 reach scene of `assets/ur3_reach.xml` as a `mujoco.MjModel`; with `distractor`,
    plus the distractor ball of domain randomisation (`randomize.add_distractor`)."""
    xml = resources.files("mjx_reach").joinpath(XML).read_text()
    if not distractor:
        return mujoco.MjModel.from_xml_string(xml)
    spec = mujoco.MjSpec.from_string(xml)
    randomize.add_distractor(spec)
    return spec.compile()


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Reach task settings. Frozen, so it can be a static argument and a checkpoint field."""

    episode_length: int = 100
    """Control steps per episode (the paper's T)."""
    n_substeps: int = 5
    """MJX physics steps of the model's 0.01 s timestep per control step (0.05 s control period)."""
    reward: Literal["continuous", "sparse"] = "continuous"
    """`continuous`: exp(-d) + 100 within eps; `sparse`: 1 within eps else 0 (d: tip to ball)."""
    success_radius: float = 0.025
    """eps of the paper: the tip must come within this distance (m) of the ball centre."""
    terminate_on_success: bool = True
    """End the episode (a true terminal, not a timeout) on the first step within eps."""
    target_low: tuple[float, float, float] = (0.15, -0.25, 0.05)
    """Lower corner (m, world frame) of the box the ball is sampled in."""
    target_high: tuple[float, float, float] = (0.40, 0.25, 0.35)
    """Upper corner (m, world frame) of the box the ball is sampled in."""
    home_qpos: tuple[float, ...] = (0.0, -2.0, 1.3, -0.87, -1.5708, 0.0)
    """Joint angles at reset: head pointing down, tip 5 cm above the top of the target box."""
    init_noise: float = 0.05
    """Half-width (rad) of the uniform noise added to `home_qpos` at reset."""
    render: bool = False
    """Render both cameras into `obs["pixels"]`; state-only runs leave it off and pay nothing."""
    image_size: int = 64
    """Height and width of each camera frame."""
    render_backend: Literal["jax", "pallas", "warp"] = "jax"
    """`jax`: the pure-JAX ray caster; `pallas`: the same caster as one fused Pallas kernel
    (Triton on a GPU, the slow Pallas interpreter elsewhere); `warp`: MJX's Warp batch renderer
    (needs warp-lang)."""
    brax: bool = False
    """Brax / Playground conventions: the env never ends an episode at `episode_length` (Brax's
    `EpisodeWrapper` does, as a truncation), and the frames are `obs["pixels/front"]` and
    `obs["pixels/wrist"]` (H, W, 3) float32 in [0, 1], one entry per camera as Brax's vision
    networks read them. Off (the project's trainer): timeouts end episodes here and the frames
    are `obs["pixels"]` (2, H, W, 3) uint8."""
    randomize: RandomizeConfig = RandomizeConfig()
    """Per-episode randomisation of the frames (colours, light, cameras, image, a distractor;
    `mjx_reach.randomize`), all off by default. It changes rendered frames only, so it applies
    only with `render`."""

    def __post_init__(self) -> None:
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")
        if self.n_substeps < 1:
            raise ValueError(f"n_substeps must be >= 1, got {self.n_substeps}")
        if self.reward not in ("continuous", "sparse"):
            raise ValueError(f"reward must be 'continuous' or 'sparse', got {self.reward!r}")
        if self.success_radius <= 0:
            raise ValueError(f"success_radius must be > 0, got {self.success_radius}")
        if any(lo > hi for lo, hi in zip(self.target_low, self.target_high, strict=True)):
            raise ValueError(
                f"target_low {self.target_low} must be <= target_high {self.target_high}"
            )
        if len(self.home_qpos) != len(ARM_JOINTS):
            raise ValueError(f"home_qpos needs {len(ARM_JOINTS)} angles, got {len(self.home_qpos)}")
        if self.image_size < 8:
            raise ValueError(f"image_size must be >= 8, got {self.image_size}")
        if self.render_backend not in ("jax", "pallas", "warp"):
            raise ValueError(
                f"render_backend must be 'jax', 'pallas' or 'warp', got {self.render_backend!r}"
            )
        randomize.check_backend(self.randomize, self.render_backend)


@struct.dataclass
class State:
    """One env (or, with a leading axis, a batch of envs).

    Playground's `mjx_env.State` field for field, so Brax's and Playground's wrappers take it.
    `obs`: joints (6,), tip (3,), target (3,), state (12,: the three concatenated, what Brax's
    MLPs read) and, when rendering, the frames (`EnvConfig.brax` says in which layout).
    `metrics`: distance (m), success (this step within eps), reached (within eps at any step of
    this episode), nan_resets (physics blow-ups so far, cumulative), bad_actions (non-finite action
    entries this step). `info`: target_pos (3,) and step, copies of what `data` holds (the ball's
    mocap position; `data.time` in control steps), truncation (1 at a timeout), reset_step (1
    when this state starts a new episode, so the transition into it must not be learned from),
    rng (this env's key for its next reset) and, when the frames are randomised, randomize (the
    episode's `randomize.Draws`; the distractor's position is in `data.mocap_pos`).
    """

    data: mjx.Data
    obs: dict[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array]
    info: dict[str, Any]


class ReachEnv:
    """The UR3 reach task. `reset(key)` and `step(state, action)` are pure and jit/vmap-able."""

    def __init__(self, config: EnvConfig = EnvConfig()):
        self.config = config
        randomized = config.render and config.randomize.enabled
        self.mj_model = load_model(distractor=randomized and config.randomize.distractor)
        self.mjx_model = mjx.put_model(self.mj_model)
        m = self.mj_model
        self._qpos_adr = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS])
        self._qvel_adr = np.array([m.jnt_dofadr[m.joint(j).id] for j in ARM_JOINTS])
        self._tip_site = m.site("tip").id
        self._target_mocap = m.body_mocapid[m.body("target").id]
        self._joint_low = np.array([m.jnt_range[m.joint(j).id][0] for j in ARM_JOINTS])
        self._joint_high = np.array([m.jnt_range[m.joint(j).id][1] for j in ARM_JOINTS])
        self._velocity_limits = np.array(VELOCITY_LIMITS, np.float32)
        self._control_dt = m.opt.timestep * config.n_substeps
        self._scene = (
            render.make_scene(m, config.image_size, config.image_size, CAMERAS)
            if config.render
            else None
        )
        self.randomizer = (
            randomize.Randomizer(
                config.randomize, m, self._scene, (config.target_low, config.target_high)
            )
            if randomized
            else None
        )
        """The draws and their use, when the frames are randomised; else None."""

    @property
    def action_size(self) -> int:
        return len(ARM_JOINTS)

    @property
    def observation_shapes(self) -> dict[str, tuple[int, ...]]:
        """Shape of each `obs` field of one env."""
        shapes = {"joints": (len(ARM_JOINTS),), "tip": (3,), "target": (3,), "state": (12,)}
        if self.config.render:
            frame = (self.config.image_size, self.config.image_size, 3)
            if self.config.brax:
                shapes.update({f"pixels/{camera}": frame for camera in CAMERAS})
            else:
                shapes["pixels"] = (len(CAMERAS), *frame)
        return shapes

    # ---- the Brax / Playground env interface ----------------------------------------------------

    @property
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        """Brax's and Playground's name for `observation_shapes`."""
        return self.observation_shapes

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        """Control period (s)."""
        return self._control_dt

    @property
    def sim_dt(self) -> float:
        """Physics timestep (s)."""
        return float(self.mj_model.opt.timestep)

    @property
    def n_substeps(self) -> int:
        return self.config.n_substeps

    @property
    def xml_path(self) -> str:
        return str(resources.files("mjx_reach").joinpath(XML))

    @property
    def unwrapped(self) -> ReachEnv:
        return self

    # ---- pure functions of one env -------------------------------------------------------------

    def reset(self, key: jax.Array) -> State:
        """A new episode: home pose with noise, ball sampled in the target box."""
        return self.render_state(self.reset_physics(key))

    def step(self, state: State, action: jax.Array) -> State:
        """One control step: `action` (6,) in [-1, 1], scaled to the joint velocity limits."""
        return self.render_state(self.step_physics(state, action))

    def reset_physics(self, key: jax.Array) -> State:
        """`reset` without rendering: `obs["pixels"]` (if configured) is zeros."""
        cfg = self.config
        reset_key = key
        key, noise_key, target_key = jax.random.split(key, 3)
        noise = jax.random.uniform(
            noise_key, (len(ARM_JOINTS),), minval=-cfg.init_noise, maxval=cfg.init_noise
        )
        qpos = (
            jnp.asarray(self.mj_model.qpos0, jnp.float32)
            .at[self._qpos_adr]
            .set(jnp.asarray(cfg.home_qpos, jnp.float32) + noise)
        )
        target = jax.random.uniform(
            target_key,
            (3,),
            minval=jnp.asarray(cfg.target_low, jnp.float32),
            maxval=jnp.asarray(cfg.target_high, jnp.float32),
        )
        mocap, placed = self._target_mocap, target
        rand = self.randomizer
        if rand is not None and rand.distractor_mocap is not None:
            mocap = np.asarray([mocap, rand.distractor_mocap])
            placed = jnp.stack([target, rand.distractor_position(reset_key, target)])
        # Positions only: `mjx.step` runs the full forward pass itself before integrating.
        data = posed_data(self.mjx_model, mocap, qpos, placed)
        distance = self._distance(data, target)
        zero = jnp.zeros((), jnp.float32)
        metrics = {
            "distance": distance,
            "success": zero,
            "reached": zero,
            "nan_resets": zero,
            "bad_actions": zero,
        }
        info = {
            "target_pos": target,
            "step": jnp.zeros((), jnp.int32),
            "truncation": zero,
            "reset_step": jnp.ones((), jnp.float32),
            "rng": key,
        }
        if rand is not None:
            info[randomize.INFO_KEY] = rand.draw(reset_key)
        obs = self._observe(data, target)
        return State(data=data, obs=obs, reward=zero, done=zero, metrics=metrics, info=info)

    def step_physics(self, state: State, action: jax.Array) -> State:
        """`step` without rendering: `obs["pixels"]` keeps the previous frame.

        A physics blow-up (non-finite qpos/qvel) must not poison the batch: that env starts over
        (`info["reset_step"]` 1) and `metrics["nan_resets"]` counts it.
        """
        stepped, blew_up = self.advance(state, action)
        return select_state(blew_up, self.restart(state, stepped, blew_up), stepped)

    def restart(self, state: State, stepped: State, blew_up: jax.Array) -> State:
        """A fresh episode from `state`'s reset key, carrying the NaN count (and old frame).

        `info` and `metrics` entries the env does not own (a wrapper's, such as Brax's episode
        counters) are carried over from `stepped`, so the result has `stepped`'s structure.
        """
        fresh = self.reset_physics(state.info["rng"])
        nan_resets = stepped.metrics["nan_resets"] + blew_up.astype(jnp.float32)
        return fresh.replace(
            metrics={**stepped.metrics, **fresh.metrics, "nan_resets": nan_resets},
            info={**stepped.info, **fresh.info},
            obs={**fresh.obs, **_pixels_of(state.obs)},
        )

    def advance(self, state: State, action: jax.Array) -> tuple[State, jax.Array]:
        """One control step of physics, rewards and bookkeeping, and whether the physics blew up
        (then the returned state is garbage and must be replaced by `restart`)."""
        cfg = self.config
        finite = jnp.isfinite(action)
        action = jnp.clip(jnp.where(finite, action, 0.0), -1.0, 1.0)
        qpos = state.data.qpos[self._qpos_adr]
        velocity = self._limit_velocity(qpos, action * self._velocity_limits)
        data = state.data.replace(ctrl=velocity)
        data = jax.lax.fori_loop(0, cfg.n_substeps, lambda _, d: mjx.step(self.mjx_model, d), data)
        # The servo lags its command, so a joint can coast a little past its range: stop it there.
        q = data.qpos[self._qpos_adr]
        at_stop = (q < self._joint_low) | (q > self._joint_high)
        data = data.replace(
            qpos=data.qpos.at[self._qpos_adr].set(jnp.clip(q, self._joint_low, self._joint_high)),
            qvel=data.qvel.at[self._qvel_adr].multiply(jnp.where(at_stop, 0.0, 1.0)),
        )
        # mjx.step leaves poses one substep behind the integrated qpos: bring sites, geoms and
        # cameras up to date so rewards, frames and joint angles describe the same instant.
        data = pose(self.mjx_model, data)
        # The step count lives in `data.time`, so an auto-reset that restores `data` restarts it;
        # snapped to the control grid, so float32 rounding cannot build up over an episode.
        step = self._step_of(state.data) + 1
        data = data.replace(time=(step * self._control_dt).astype(data.time.dtype))

        target = self._target_of(data)
        distance = self._distance(data, target)
        success = (distance < cfg.success_radius).astype(jnp.float32)
        if cfg.reward == "continuous":
            reward = jnp.exp(-distance) + 100.0 * success
        else:
            reward = success
        if cfg.brax:  # Brax's EpisodeWrapper ends the episode at its time limit
            timeout = jnp.zeros((), jnp.float32)
        else:
            timeout = (step >= cfg.episode_length).astype(jnp.float32)
        terminal = success if cfg.terminate_on_success else jnp.zeros_like(success)
        done = jnp.maximum(terminal, timeout)
        # `reached` starts over with the episode even when only `data` was reset.
        reached = jnp.where(step == 1, 0.0, state.metrics["reached"])
        metrics = {
            **state.metrics,
            "distance": distance,
            "success": success,
            "reached": jnp.maximum(reached, success),
            "bad_actions": jnp.sum(~finite).astype(jnp.float32),
        }
        info = {
            **state.info,
            "target_pos": target,
            "step": step,
            "truncation": timeout * (1.0 - terminal),
            "reset_step": jnp.zeros((), jnp.float32),
        }
        obs = {**self._observe(data, target), **_pixels_of(state.obs)}
        stepped = State(data=data, obs=obs, reward=reward, done=done, metrics=metrics, info=info)
        blew_up = ~(jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel)))
        return stepped, blew_up

    def render_state(self, state: State) -> State:
        """Fill `obs["pixels"]` (2, H, W, 3) uint8 with the JAX ray caster, if rendering is on
        (randomised as the episode's draws say)."""
        if self._scene is None:
            return state
        rand = self.randomizer
        if rand is None:
            rgb = render.render(self._scene, state.data).rgb
        else:
            draws = state.info[randomize.INFO_KEY]
            rgb = render.render(self._scene, rand.view(state.data, draws), draws.look).rgb
            rgb = rand.develop(rgb, draws, state.info["step"])
        return state.replace(obs={**state.obs, **self.pixel_obs(rgb)})

    def pixel_obs(self, rgb: jax.Array) -> dict[str, jax.Array]:
        """Camera frames `rgb` (..., 2, H, W, 3) uint8 as the `obs` entries of `EnvConfig.brax`'s
        layout: `pixels` as they are, or `pixels/<camera>` (..., H, W, 3) float32 in [0, 1]."""
        if not self.config.brax:
            return {"pixels": rgb}
        return {
            f"pixels/{camera}": rgb[..., i, :, :, :].astype(jnp.float32) / 255.0
            for i, camera in enumerate(CAMERAS)
        }

    # ---- helpers ------------------------------------------------------------------------------

    def _observe(self, data: mjx.Data, target: jax.Array) -> dict[str, jax.Array]:
        joints, tip = data.qpos[self._qpos_adr], data.site_xpos[self._tip_site]
        obs = {
            "joints": joints,
            "tip": tip,
            "target": target,
            "state": jnp.concatenate([joints, tip, target]),
        }
        if self.config.render:
            size = self.config.image_size
            obs.update(self.pixel_obs(jnp.zeros((len(CAMERAS), size, size, 3), jnp.uint8)))
        return obs

    def _step_of(self, data: mjx.Data) -> jax.Array:
        """Control steps since the episode's reset, from `data.time`."""
        return jnp.round(data.time / self._control_dt).astype(jnp.int32)

    def _target_of(self, data: mjx.Data) -> jax.Array:
        return data.mocap_pos[self._target_mocap]

    def _distance(self, data: mjx.Data, target: jax.Array) -> jax.Array:
        return jnp.linalg.norm(data.site_xpos[self._tip_site] - target)

    def _limit_velocity(self, qpos: jax.Array, velocity: jax.Array) -> jax.Array:
        # Joint limits are kept by the velocity command, not by MuJoCo limit constraints (disabled
        # in the model): a servoed arm stops at its limit, and MJX then runs no constraint solver.
        low = (self._joint_low - qpos) / self._control_dt
        high = (self._joint_high - qpos) / self._control_dt
        return jnp.clip(velocity, jnp.minimum(low, 0.0), jnp.maximum(high, 0.0))


def posed_data(
    mjx_model: mjx.Model, mocap: int | np.ndarray, qpos: jax.Array, ball: jax.Array
) -> mjx.Data:
    """One scene's `mjx.Data` at joint angles `qpos` (nq,) with mocap body `mocap` (the ball) at
    `ball` (3,) (or mocap bodies (k,) at (k, 3)): positions and cameras computed (`kinematics` +
    `camlight`), no dynamics."""
    data = mjx.make_data(mjx_model)
    data = data.replace(qpos=qpos, mocap_pos=data.mocap_pos.at[mocap].set(ball))
    return pose(mjx_model, data)


@jax.jit
def pose(mjx_model: mjx.Model, data: mjx.Data) -> mjx.Data:
    """`data` with body, site, geom and camera poses computed from its qpos and mocap poses
    (`kinematics` + `camlight`). Jitted so that a program calling it more than once (after the
    step's substeps, in the reset of the step's auto-reset) traces MJX's kinematics once."""
    return mjx.camlight(mjx_model, mjx.kinematics(mjx_model, data))


def make_pose_sampler(
    mj_model: mujoco.MjModel,
    ball_low: tuple[float, float, float],
    ball_high: tuple[float, float, float],
    joint_limit: float = np.pi,
) -> Callable[[jax.Array, int], mjx.Data]:
    """Jitted `(key, n) -> mjx.Data` of n random scenes for renderer and detector checks.

    Every joint uniform in [-joint_limit, joint_limit], the ball (mocap body `target`) uniform in
    the box; positions and cameras computed (`kinematics` + `camlight`), no physics step.
    """
    mx = mjx.put_model(mj_model)
    mocap = mj_model.body_mocapid[mj_model.body("target").id]

    def sample(key: jax.Array, n: int) -> mjx.Data:
        joint_key, ball_key = jax.random.split(key)
        qpos = jax.random.uniform(
            joint_key, (n, mj_model.nq), minval=-joint_limit, maxval=joint_limit
        )
        ball = jax.random.uniform(
            ball_key, (n, 3), minval=jnp.asarray(ball_low), maxval=jnp.asarray(ball_high)
        )
        return jax.vmap(lambda q, b: posed_data(mx, mocap, q, b))(qpos, ball)

    return jax.jit(sample, static_argnums=1)


def _pixels_of(obs: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """The frame entries of `obs`, in either layout."""
    return {k: v for k, v in obs.items() if k == "pixels" or k.startswith("pixels/")}


def select_state(pred: jax.Array, on_true: State, on_false: State) -> State:
    """Per-env `where` over whole states; `pred` has the batch shape of `on_true.done` (one
    env's physics blow-up here, ended episodes in `vec_env.VecReachEnv`)."""

    def pick(a: jax.Array, b: jax.Array) -> jax.Array:
        p = jnp.reshape(pred, pred.shape + (1,) * (a.ndim - pred.ndim))
        return jnp.where(p, a, b)

    return jax.tree.map(pick, on_true, on_false)
