"""Tests of the UR3 reach scene and env: kinematics against standard DH, MJX against MuJoCo CPU,
the reset/step contract, rewards, bad inputs, recompiles and joint limits.

All batched work goes through the session fixtures of `conftest.py` (one compile of the jitted
reset and step for the whole suite); tests rebuild states with `.replace` outside jit on purpose,
and the trace-count test at the end checks that none of that made the step recompile.
"""

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import NUM_ENVS
from mujoco import mjx

from mjx_reach.env import ARM_JOINTS, VELOCITY_LIMITS, EnvConfig, ReachEnv, load_model
from mjx_reach.vec_env import reset_by_step, reset_next

# Standard DH of the UR3 (m, rad).
DH_D = np.array([0.1519, 0.0, 0.0, 0.11235, 0.08535, 0.0819])
DH_A = np.array([0.0, -0.24365, -0.21325, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
LINKS = (
    "shoulder_link",
    "upper_arm_link",
    "forearm_link",
    "wrist_1_link",
    "wrist_2_link",
    "wrist_3_link",
)
LINK_MASSES = (2.0, 3.42, 1.26, 0.8, 0.8, 0.35)
UNREACHABLE = (0.0, 0.0, -1.0)  # below the floor: no step can succeed, so no episode ends early


def dh_flange(q: np.ndarray) -> np.ndarray:
    """World <- flange (4, 4) for joints `q` (6,): T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)."""
    world_base = np.eye(4)
    world_base[:3, :3] = np.diag([-1.0, -1.0, 1.0])  # pi about z
    world_base[2, 3] = 0.04
    t = world_base
    for qi, d, a, alpha in zip(q, DH_D, DH_A, DH_ALPHA, strict=True):
        c, s, ca, sa = np.cos(qi), np.sin(qi), np.cos(alpha), np.sin(alpha)
        t = t @ np.array(
            [
                [c, -s * ca, s * sa, a * c],
                [s, c * ca, -c * sa, a * s],
                [0.0, sa, ca, d],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
    return t


def native_tips(m: mujoco.MjModel, joints: np.ndarray) -> np.ndarray:
    """Tip site positions (B, 3) for joint angles `joints` (B, 6), by MuJoCo in float64."""
    d = mujoco.MjData(m)
    tips = []
    for q in np.asarray(joints, np.float64):
        d.qpos[[m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS]] = q
        mujoco.mj_kinematics(m, d)
        tips.append(d.site("tip").xpos.copy())
    return np.array(tips)


def leaves(tree) -> list[np.ndarray]:
    """The leaves of a pytree as NumPy arrays, PRNG keys as their raw data."""

    def as_np(x):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.asarray(x)

    return [as_np(x) for x in jax.tree.leaves(tree)]


def assert_finite(tree) -> None:
    for x in leaves(tree):
        if np.issubdtype(x.dtype, np.floating):
            assert np.all(np.isfinite(x))


def with_targets(state, targets):
    """`state` with the ball moved to `targets` (B, 3): in the task info and in the scene."""
    targets = jnp.asarray(targets, jnp.float32)
    data = state.data.replace(mocap_pos=state.data.mocap_pos.at[:, 0].set(targets))
    return state.replace(data=data, info={**state.info, "target_pos": targets})


def tip_positions(env: ReachEnv, state) -> np.ndarray:
    return np.asarray(state.data.site_xpos[:, env.mj_model.site("tip").id])


@pytest.fixture(scope="module")
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


def random_actions(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(-1.0, 1.0, (NUM_ENVS, len(ARM_JOINTS))).astype(np.float32)


# ---- the model ---------------------------------------------------------------------------------


def test_flange_matches_standard_dh():
    m = load_model()
    d = mujoco.MjData(m)
    qpos_adr = [m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS]
    for q in np.random.default_rng(1).uniform(-np.pi, np.pi, (20, 6)):
        d.qpos[qpos_adr] = q
        mujoco.mj_kinematics(m, d)
        expected = dh_flange(q)
        np.testing.assert_allclose(d.site("flange").xpos, expected[:3, 3], atol=1e-6, rtol=0)
        np.testing.assert_allclose(
            d.site("flange").xmat.reshape(3, 3), expected[:3, :3], atol=1e-6, rtol=0
        )


def test_link_masses():
    m = load_model()
    np.testing.assert_allclose([m.body(b).mass[0] for b in LINKS], LINK_MASSES, rtol=1e-12)


def test_actuators_are_velocity_servos_at_the_ur3_limits():
    m = load_model()
    assert m.nu == len(ARM_JOINTS)
    limits = (np.pi,) * 3 + (2 * np.pi,) * 3
    np.testing.assert_allclose(VELOCITY_LIMITS, limits, rtol=1e-12)
    for i, joint in enumerate(ARM_JOINTS):
        assert m.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT
        assert m.actuator_trnid[i, 0] == m.joint(joint).id
        assert m.actuator_ctrllimited[i]
        np.testing.assert_allclose(m.actuator_ctrlrange[i], (-limits[i], limits[i]), atol=1e-8)
        # A velocity actuator: force = kv * (ctrl - qvel).
        kv = m.actuator_gainprm[i, 0]
        assert kv > 0
        np.testing.assert_allclose(m.actuator_biasprm[i, :3], (0.0, 0.0, -kv))


def test_joint_ranges():
    m = load_model()
    elbow = m.joint("elbow").id
    assert m.jnt_limited[elbow]
    np.testing.assert_allclose(m.jnt_range[elbow], (-np.pi, np.pi), atol=1e-8)
    for joint in ARM_JOINTS:
        low, high = m.jnt_range[m.joint(joint).id]
        assert low < 0 < high


def test_no_geom_pair_can_collide():
    m = load_model()
    assert np.all(m.geom_contype == 0)
    assert np.all(m.geom_conaffinity == 0)
    d = mujoco.MjData(m)
    for q in np.random.default_rng(2).uniform(-np.pi, np.pi, (5, m.nq)):
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        assert d.ncon == 0
        assert d.nefc == 0  # no contacts and (disabled) limits: MJX runs no constraint solver


# ---- MJX against MuJoCo CPU --------------------------------------------------------------------


def test_mjx_matches_mujoco_cpu():
    """100 physics steps (1 s) of random velocity commands from the same state.

    MJX runs in float32: rounding gives errors ~1e-6 in qpos here (6.7e-7 measured; the platform
    notes saw 1.5e-6 over 5 s). 1e-4 leaves two orders of magnitude for that and still fails on a
    model-level difference: a 1% change of the joint damping moves qpos by 1.5e-4 in this run,
    MJX ignoring gravity compensation by 0.1.
    """
    m = load_model()
    mx = mjx.put_model(m)
    rng = np.random.default_rng(3)
    q0 = (np.asarray(EnvConfig().home_qpos) + rng.uniform(-0.3, 0.3, m.nq)).astype(np.float32)
    ctrls = (rng.uniform(-1.0, 1.0, (100, m.nu)) * m.actuator_ctrlrange[:, 1]).astype(np.float32)

    @jax.jit
    def rollout(q0, ctrls):
        def body(d, ctrl):
            d = mjx.step(mx, d.replace(ctrl=ctrl))
            return d, d.qpos

        return jax.lax.scan(body, mjx.make_data(mx).replace(qpos=q0), ctrls)[1]

    qpos_mjx = np.asarray(rollout(q0, ctrls))

    d = mujoco.MjData(m)
    d.qpos[:] = q0
    qpos_cpu = []
    for ctrl in ctrls:
        d.ctrl[:] = ctrl
        mujoco.mj_step(m, d)
        qpos_cpu.append(d.qpos.copy())
    qpos_cpu = np.array(qpos_cpu)

    assert np.abs(qpos_cpu - q0).max() > 0.3  # the arm did move
    np.testing.assert_allclose(qpos_mjx, qpos_cpu, atol=1e-4, rtol=0)


# ---- reset / step contract ---------------------------------------------------------------------


def test_reset_and_step_shapes_and_dtypes(env, vec_reset, vec_step, rng):
    state = vec_reset(jax.random.key(0))
    stepped = vec_step(state, random_actions(rng))
    for s in (state, stepped):
        assert set(s.obs) == set(env.observation_shapes)
        for name, shape in env.observation_shapes.items():
            assert s.obs[name].shape == (NUM_ENVS, *shape)
            assert s.obs[name].dtype == jnp.float32
        assert s.reward.shape == s.done.shape == (NUM_ENVS,)
        assert set(s.metrics) == {"distance", "success", "reached", "nan_resets", "bad_actions"}
        for x in s.metrics.values():
            assert x.shape == (NUM_ENVS,)
            assert x.dtype == jnp.float32
        assert s.info["target_pos"].shape == (NUM_ENVS, 3)
        assert s.info["step"].dtype == jnp.int32
        assert s.info["rng"].shape == (NUM_ENVS,)
    # The pytree never changes structure, shape or dtype (so it can be a `lax.scan` carry).
    assert jax.tree.structure(stepped) == jax.tree.structure(state)
    for x, y in zip(jax.tree.leaves(stepped), jax.tree.leaves(state), strict=True):
        assert (x.shape, x.dtype) == (y.shape, y.dtype)
    np.testing.assert_array_equal(stepped.obs["joints"], stepped.data.qpos)
    np.testing.assert_array_equal(stepped.obs["target"], stepped.info["target_pos"])


def test_same_key_same_state_different_keys_different_targets(env, vec_reset):
    cfg = env.config
    a, b = vec_reset(jax.random.key(7)), vec_reset(jax.random.key(7))
    for x, y in zip(leaves(a), leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)

    states = [vec_reset(jax.random.key(k)) for k in range(5)]
    targets = np.concatenate([np.asarray(s.info["target_pos"]) for s in states])  # (5 * B, 3)
    assert len(np.unique(targets, axis=0)) == len(targets)
    assert np.all(targets >= np.asarray(cfg.target_low, np.float32))
    assert np.all(targets <= np.asarray(cfg.target_high, np.float32))
    for s in states:
        # The ball in the scene is where the task says it is.
        np.testing.assert_array_equal(s.data.mocap_pos[:, 0], s.info["target_pos"])
        ball = env.mj_model.body("target").id
        np.testing.assert_allclose(s.data.xpos[:, ball], s.info["target_pos"], atol=1e-6)
        noise = np.asarray(s.obs["joints"]) - np.asarray(cfg.home_qpos, np.float32)
        assert np.all(np.abs(noise) <= cfg.init_noise + 1e-6)
        assert np.all(np.asarray(s.info["step"]) == 0)
        assert np.all(np.asarray(s.info["reset_step"]) == 1)


def test_random_episode_has_no_nans(vec_reset, vec_step, rng):
    state = vec_reset(jax.random.key(1))
    for _ in range(100):
        state = vec_step(state, random_actions(rng))
        assert_finite(state)


def test_episode_truncates_then_vec_env_resets(env, vec_reset, vec_step, rng):
    length = env.config.episode_length
    state = with_targets(vec_reset(jax.random.key(2)), np.tile(UNREACHABLE, (NUM_ENVS, 1)))
    for t in range(1, length + 1):
        state = vec_step(state, random_actions(rng))
        np.testing.assert_array_equal(state.info["step"], t)
        np.testing.assert_array_equal(state.done, float(t == length))
        np.testing.assert_array_equal(state.info["truncation"], float(t == length))
    assert_finite(state)
    np.testing.assert_array_equal(state.metrics["success"], 0.0)

    restarted = vec_step(state, random_actions(rng))
    np.testing.assert_array_equal(restarted.info["reset_step"], 1.0)
    np.testing.assert_array_equal(restarted.info["step"], 0)
    np.testing.assert_array_equal(restarted.done, 0.0)
    np.testing.assert_array_equal(restarted.info["truncation"], 0.0)
    targets = np.asarray(restarted.info["target_pos"])
    assert np.all(targets >= np.asarray(env.config.target_low, np.float32))
    np.testing.assert_array_equal(restarted.data.mocap_pos[:, 0], targets)
    # A fresh episode: home pose at rest, not the pose the truncated episode ended in.
    np.testing.assert_array_equal(restarted.data.qvel, 0.0)
    assert np.all(np.abs(restarted.obs["joints"] - np.asarray(env.config.home_qpos)) <= 0.051)

    after = vec_step(restarted, random_actions(rng))
    np.testing.assert_array_equal(after.info["reset_step"], 0.0)
    np.testing.assert_array_equal(after.info["step"], 1)


# ---- rewards -----------------------------------------------------------------------------------

# Ball offsets from the tip (m) against success_radius 0.025: on the tip, inside, outside, far.
OFFSETS = np.array([0.0, 0.015, 0.035, 0.3])


def balls_near_tips(env, state):
    """`state` with env i's ball placed `OFFSETS[i]` above its tip."""
    tips = tip_positions(env, state)
    return with_targets(state, tips + np.outer(OFFSETS, (0.0, 0.0, 1.0)))


def test_continuous_reward_success_and_termination(env, vec_reset, vec_step):
    eps = env.config.success_radius
    state = balls_near_tips(env, vec_reset(jax.random.key(3)))
    # A zero action from rest holds the arm (gravity is compensated), so the offsets stay put.
    stepped = vec_step(state, np.zeros((NUM_ENVS, 6), np.float32))
    distance = np.asarray(stepped.metrics["distance"])
    np.testing.assert_allclose(distance, OFFSETS, atol=1e-5)
    success = np.less(OFFSETS, eps).astype(np.float32)
    np.testing.assert_array_equal(stepped.metrics["success"], success)
    np.testing.assert_array_equal(stepped.metrics["reached"], success)
    np.testing.assert_allclose(stepped.reward, np.exp(-distance) + 100.0 * success, rtol=1e-6)
    # Success is a true terminal (terminate_on_success), not a timeout.
    np.testing.assert_array_equal(stepped.done, success)
    np.testing.assert_array_equal(stepped.info["truncation"], 0.0)

    # Next step: the envs that succeeded start over, the others go on.
    after = vec_step(stepped, np.zeros((NUM_ENVS, 6), np.float32))
    np.testing.assert_array_equal(after.info["reset_step"], success)
    np.testing.assert_array_equal(after.info["step"], np.where(success > 0, 0, 2))
    moved = np.any(after.info["target_pos"] != stepped.info["target_pos"], axis=-1)
    np.testing.assert_array_equal(moved, success > 0)
    np.testing.assert_array_equal(after.metrics["reached"], 0.0)


def test_continuous_reward_formula_under_random_actions(env, vec_reset, vec_step, rng):
    eps = env.config.success_radius
    state = vec_reset(jax.random.key(4))
    for _ in range(5):
        state = vec_step(state, random_actions(rng))
        d = np.asarray(state.metrics["distance"])
        expected = np.where(d < eps, np.exp(-d) + 100.0, np.exp(-d))
        np.testing.assert_allclose(state.reward, expected, rtol=1e-6)


def test_distance_and_tip_are_measured_at_the_observed_joints(env, vec_reset, vec_step, rng):
    """The reward's tip-to-ball distance and the observed tip are those of the pose the
    observation reports (MuJoCo's own forward kinematics at the observed joint angles)."""
    state = vec_reset(jax.random.key(5))
    for _ in range(3):
        state = vec_step(state, random_actions(rng))
        tips = native_tips(env.mj_model, state.obs["joints"])
        np.testing.assert_allclose(state.obs["tip"], tips, atol=1e-4)
        expected = np.linalg.norm(tips - np.asarray(state.info["target_pos"]), axis=-1)
        np.testing.assert_allclose(state.metrics["distance"], expected, atol=1e-4)


@pytest.fixture(scope="module")
def sparse_env():
    """A sparse-reward env that does not end on success, its step jitted without vmap (one env)."""
    env = ReachEnv(EnvConfig(reward="sparse", terminate_on_success=False))
    return env, jax.jit(env.step)


def test_sparse_reward_without_termination(sparse_env, vec_reset):
    env, step = sparse_env
    # The state pytree does not depend on the reward settings: start from the shared reset.
    states = balls_near_tips(env, vec_reset(jax.random.key(6)))
    for i, offset in enumerate(OFFSETS):
        state = jax.tree.map(lambda x, i=i: x[i], states)
        stepped = step(state, jnp.zeros(6, jnp.float32))
        assert stepped.obs["joints"].shape == env.observation_shapes["joints"]
        success = float(offset < env.config.success_radius)
        np.testing.assert_allclose(stepped.metrics["distance"], offset, atol=1e-5)
        assert float(stepped.reward) == success
        assert float(stepped.metrics["success"]) == success
        assert float(stepped.metrics["reached"]) == success
        assert float(stepped.done) == 0.0
        assert float(stepped.info["truncation"]) == 0.0


# ---- bad inputs --------------------------------------------------------------------------------


def test_bad_actions_are_zeroed_or_clipped_and_counted(env, vec_reset, vec_step, rng):
    nan, inf = np.nan, np.inf
    actions = np.array(
        [
            [nan] * 6,
            [inf, -inf, nan, 1e6, -1e6, 0.5],
            [5.0, -5.0, 2.0, -2.0, 1e30, -1e30],
            [0.1, -0.2, 0.3, -0.4, 0.5, -0.6],
        ],
        np.float32,
    )
    state = vec_reset(jax.random.key(8))
    stepped = vec_step(state, actions)
    assert_finite(stepped)
    np.testing.assert_array_equal(stepped.metrics["bad_actions"], (6.0, 3.0, 0.0, 0.0))
    # Non-finite entries command zero velocity; finite ones are clipped to [-1, 1], then scaled.
    expected = np.where(np.isfinite(actions), np.clip(actions, -1.0, 1.0), 0.0)
    expected = expected * np.asarray(VELOCITY_LIMITS, np.float32)
    np.testing.assert_allclose(stepped.data.ctrl, expected, rtol=1e-6)

    # The count is per step, not cumulative.
    again = vec_step(stepped, random_actions(rng))
    np.testing.assert_array_equal(again.metrics["bad_actions"], 0.0)
    assert_finite(again)


def test_nan_physics_resets_only_that_env(vec_reset, vec_step, rng):
    state = vec_reset(jax.random.key(9))
    for _ in range(3):
        state = vec_step(state, random_actions(rng))
    actions = random_actions(rng)
    clean = vec_step(state, actions)
    poisoned = state.replace(data=state.data.replace(qvel=state.data.qvel.at[1, 2].set(jnp.nan)))
    stepped = vec_step(poisoned, actions)

    assert_finite(stepped)
    np.testing.assert_array_equal(stepped.metrics["nan_resets"], (0.0, 1.0, 0.0, 0.0))
    assert float(stepped.info["reset_step"][1]) == 1.0
    assert int(stepped.info["step"][1]) == 0
    assert float(stepped.done[1]) == 0.0
    np.testing.assert_array_equal(stepped.data.qvel[1], 0.0)
    assert np.any(stepped.info["target_pos"][1] != state.info["target_pos"][1])
    # The other envs are untouched: bit for bit the step without the NaN.
    others = np.array([0, 2, 3])
    for x, y in zip(leaves(stepped), leaves(clean), strict=True):
        if x.ndim:
            np.testing.assert_array_equal(x[others], y[others])

    # The count is cumulative over the env's life.
    after = vec_step(stepped, random_actions(rng))
    np.testing.assert_array_equal(after.metrics["nan_resets"], (0.0, 1.0, 0.0, 0.0))
    assert_finite(after)


# ---- the Brax / Playground conventions ---------------------------------------------------------


def test_an_auto_reset_of_data_and_obs_restarts_the_episode(vec_reset, vec_step, rng):
    """Brax's and Playground's auto-resets restore only `data` and `obs`: the step count and the
    ball live there (`data.time`, `data.mocap_pos`), and `reached` starts over with them."""
    first = with_targets(vec_reset(jax.random.key(13)), np.tile(UNREACHABLE, (NUM_ENVS, 1)))
    state = first
    for _ in range(3):
        state = vec_step(state, random_actions(rng))
    np.testing.assert_array_equal(state.info["step"], 3)
    reached = {**state.metrics, "reached": jnp.ones(NUM_ENVS)}
    replayed = state.replace(data=first.data, obs=first.obs, metrics=reached)
    after = vec_step(replayed, random_actions(rng))
    np.testing.assert_array_equal(after.info["step"], 1)
    np.testing.assert_array_equal(after.info["target_pos"], np.tile(UNREACHABLE, (NUM_ENVS, 1)))
    np.testing.assert_array_equal(after.metrics["reached"], 0.0)
    np.testing.assert_allclose(after.data.time, 0.05, rtol=1e-6)


def test_a_reset_through_the_step_starts_reset_s_episodes(vec_env, vec_reset, vec_step, rng):
    """`reset_by_step` and `reset_next` start episodes with the step's own auto-reset: the state
    the next step returns is `reset`'s of the same keys (to float rounding: another program),
    from a placeholder or from an episode under way, for the marked envs only."""
    key = jax.random.key(15)
    reset = vec_reset(key)
    started = vec_step(reset_by_step(vec_env, key), random_actions(rng))
    close = functools.partial(np.testing.assert_allclose, rtol=1e-6, atol=1e-6)
    parts = ("data", "obs", "metrics", "reward", "done")
    jax.tree.map(close, *([getattr(s, p) for p in parts] for s in (started, reset)))
    np.testing.assert_array_equal(*(jax.random.key_data(s.info["rng"]) for s in (started, reset)))
    under_way = vec_step(vec_step(reset, random_actions(rng)), random_actions(rng))
    keys = jax.random.split(key, NUM_ENVS)
    marked = np.arange(NUM_ENVS) < 2
    restarted = vec_step(reset_next(under_way, keys, marked), random_actions(rng))
    np.testing.assert_allclose(restarted.obs["joints"][:2], reset.obs["joints"][:2], atol=1e-6)
    np.testing.assert_array_equal(restarted.info["step"], [0, 0, 3, 3])
    assert vec_step.traces == 1


def test_restart_keeps_the_entries_a_wrapper_added(env, vec_reset):
    """A physics blow-up restart returns the incoming state's structure, wrapper keys included
    (it used to rebuild `info` and `metrics`, so a wrapped step failed to trace)."""
    state = jax.tree.map(lambda x: x[0], vec_reset(jax.random.key(14)))
    state = state.replace(
        info={**state.info, "steps": jnp.zeros(())}, metrics={**state.metrics, "reward": 0.0}
    )
    stepped = jax.eval_shape(env.step, state, jnp.zeros(6))
    assert jax.tree.structure(stepped) == jax.tree.structure(state)


def test_brax_layout_has_one_float_frame_per_camera():
    env = ReachEnv(EnvConfig(render=True, image_size=8, brax=True))
    shapes = env.observation_size
    assert shapes["pixels/front"] == shapes["pixels/wrist"] == (8, 8, 3)
    assert "pixels" not in shapes and shapes["state"] == (12,)
    state = jax.eval_shape(env.reset, jax.random.key(0))
    assert {k: v.shape for k, v in state.obs.items()} == shapes
    assert state.obs["pixels/front"].dtype == jnp.float32
    assert (env.backend, env.dt, env.n_substeps, env.unwrapped) == ("mjx", 0.05, 5, env)


# ---- limits and recompiles ---------------------------------------------------------------------


def test_joints_stay_within_limits_at_full_speed(env, vec_reset, vec_step):
    """The elbow (range ±pi) alone, then all joints, driven into their limits for 3 s (60 steps).

    The env keeps the limits by clipping the velocity command; the tolerance of 1e-3 rad is far
    above float32 rounding (~5e-7 at 2 pi), so it only allows for numerics, not for overshoot.
    """
    elbow = ARM_JOINTS.index("elbow")
    actions = np.zeros((NUM_ENVS, 6), np.float32)
    actions[0, elbow] = 1.0
    actions[1, elbow] = -1.0
    actions[2] = 1.0
    actions[3] = -1.0
    m = env.mj_model
    low = np.array([m.joint(j).range[0] for j in ARM_JOINTS])
    high = np.array([m.joint(j).range[1] for j in ARM_JOINTS])
    state = with_targets(vec_reset(jax.random.key(10)), np.tile(UNREACHABLE, (NUM_ENVS, 1)))
    trajectory = []
    for _ in range(60):
        state = vec_step(state, actions)
        trajectory.append(np.asarray(state.obs["joints"]))
    trajectory = np.array(trajectory)  # (T, B, 6)
    assert not np.any(np.asarray(state.done))
    # Not vacuous: the elbow got to its limits, both ways.
    assert trajectory[:, 0, elbow].max() > np.pi - 0.01
    assert trajectory[:, 1, elbow].min() < -np.pi + 0.01
    overshoot = np.maximum(np.maximum(trajectory - high, low - trajectory), 0).max(axis=0)  # (B, 6)
    assert np.all(overshoot <= 1e-3), f"rad past the joint range, (env, joint):\n{overshoot}"


def test_step_compiles_once(vec_reset, vec_step, rng):
    """New arrays (host NumPy, device, states edited outside jit) must not retrace the step.

    Runs last in this file, so the count also covers every call the tests above made.
    """
    state = vec_reset(jax.random.key(11))
    state = vec_step(state, random_actions(rng))
    state = vec_step(state, jnp.asarray(random_actions(rng)))
    state = vec_step(with_targets(state, np.tile(UNREACHABLE, (NUM_ENVS, 1))), random_actions(rng))
    state = vec_step(vec_reset(jax.random.key(12)), random_actions(rng))
    jax.block_until_ready(state)
    assert vec_step.traces == 1
    assert vec_reset.traces == 1
