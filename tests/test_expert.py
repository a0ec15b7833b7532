"""The scripted reacher: success, bounds, determinism, and its DLS law against MuJoCo CPU.

One batched rollout (128 envs, one episode) of conftest's default `env` is compiled once for the
module and shared.
"""

from __future__ import annotations

import chex
import jax
import mujoco
import numpy as np
import pytest

from mjx_reach import expert
from mjx_reach.env import ARM_JOINTS, VELOCITY_LIMITS, EnvConfig

NUM_ENVS = 128
# Roughly halves the CPU compile of the rollout (the file's main cost) for a slower run;
# these tests check behaviour, not speed.
FAST_COMPILE = {"xla_backend_optimization_level": 0}


@pytest.fixture(scope="module")
def traced() -> list[int]:
    return []


@pytest.fixture(scope="module")
def run(env, traced):
    rollout = expert.rollout

    def counted(*args, **kwargs):
        traced.append(1)
        return rollout(*args, **kwargs)

    # `make_rollout` binds the function it is given at build time; wrap it to count traces.
    expert.rollout = counted
    try:
        return expert.make_rollout(
            env, NUM_ENVS, env.config.episode_length, compiler_options=FAST_COMPILE
        )
    finally:
        expert.rollout = rollout


@pytest.fixture(scope="module")
def result(run):
    return run(jax.random.key(0))


def test_expert_reaches_targets(result, record_property):
    _, traj = result
    reached, steps = expert.first_episode_stats(traj)
    rate = float(np.mean(reached))
    mean_steps = float(np.mean(np.asarray(steps)[np.asarray(reached)]))
    record_property("success_rate", rate)
    record_property("mean_steps", mean_steps)
    print(f"expert success {rate:.3f} over {NUM_ENVS} targets, mean steps {mean_steps:.1f}")
    assert rate >= 0.97


def test_actions_finite_and_bounded(result):
    _, traj = result
    action = np.asarray(traj.action)
    assert action.shape == (EnvConfig().episode_length, NUM_ENVS, len(ARM_JOINTS))
    assert action.dtype == np.float32
    assert np.all(np.isfinite(action))
    assert np.all(np.abs(action) <= 1.0)


def test_trajectory_layout(env, result):
    final, traj = result
    steps = env.config.episode_length
    for name, shape in env.observation_shapes.items():
        assert traj.obs[name].shape == (steps, NUM_ENVS, *shape)
    for leaf in (traj.reward, traj.done, traj.truncation, traj.reset_step, traj.success):
        assert leaf.shape == (steps, NUM_ENVS)
    # Row t + 1 starts a new episode exactly when row t ended one (next-step auto-reset).
    np.testing.assert_array_equal(traj.reset_step[1:], traj.done[:-1])
    assert np.all(np.asarray(traj.reset_step[0]) == 0)
    nxt = expert.next_observations(traj, final.obs)
    np.testing.assert_array_equal(nxt["joints"][:-1], traj.obs["joints"][1:])
    np.testing.assert_array_equal(nxt["joints"][-1], final.obs["joints"])


def test_deterministic_for_a_key(run, result, traced):
    final, traj = run(jax.random.key(0))
    chex.assert_trees_all_equal(traj, result[1])
    np.testing.assert_array_equal(final.data.qpos, result[0].data.qpos)
    # Each env gets its own key: no two first targets coincide.
    targets = np.asarray(traj.obs["target"][0])
    assert len(np.unique(targets, axis=0)) == NUM_ENVS
    assert len(traced) == 1


def test_noise_perturbs_within_bounds(run, result, traced):
    _, noisy = run(jax.random.key(0), noise_scale=0.3)
    action = np.asarray(noisy.action)
    assert np.all(np.abs(action) <= 1.0) and np.all(np.isfinite(action))
    reached, _ = expert.first_episode_stats(noisy)
    print(f"expert success with noise 0.3: {np.mean(reached):.3f}")
    assert np.mean(reached) >= 0.9
    # Same reset (same key), different actions from the first step.
    np.testing.assert_array_equal(noisy.obs["target"][0], result[1].obs["target"][0])
    assert not np.allclose(action[0], np.asarray(result[1].action[0]))
    assert len(traced) == 1


def _reference_action(model: mujoco.MjModel, qpos: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The expert's control law in float64 NumPy on MuJoCo CPU kinematics."""
    cfg = expert.ExpertConfig()
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    tip = model.site("tip").id
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    mujoco.mj_jacSite(model, data, jacp, jacr, tip)
    dofs = [model.jnt_dofadr[model.joint(j).id] for j in ARM_JOINTS]
    jp, jr = jacp[:, dofs], jacr[:, dofs]
    jp_pinv = jp.T @ np.linalg.inv(jp @ jp.T + cfg.damping**2 * np.eye(3))
    qdot = jp_pinv @ (cfg.gain * (target - data.site_xpos[tip]))
    z = data.xmat[model.site_bodyid[tip]].reshape(3, 3)[:, 2]
    radius = np.hypot(target[0], target[1])
    lean = cfg.lean * (radius - cfg.lean_radius)
    want = np.array([lean * target[0] / radius, lean * target[1] / radius, -1.0])
    omega = cfg.wrist_gain * np.cross(z, want / np.linalg.norm(want))
    jr_pinv = jr.T @ np.linalg.inv(jr @ jr.T + cfg.wrist_damping**2 * np.eye(3))
    qdot = qdot + (np.eye(6) - jp_pinv @ jp) @ jr_pinv @ omega
    action = qdot / np.asarray(VELOCITY_LIMITS)
    return action / max(1.0, np.max(np.abs(action)))


def test_action_matches_numpy_reference(env, result):
    # Reset states (row 0, joint speeds saturated) and unsaturated states near the ball.
    _, traj = result
    action = np.asarray(traj.action)
    unsaturated = np.argwhere((np.abs(action).max(-1) < 0.9) & (np.asarray(traj.distance) > 0))
    rows = [(0, 0), (0, 1), (0, 2), *map(tuple, unsaturated[:: max(1, len(unsaturated) // 6)])]
    assert len(rows) >= 6
    for t, b in rows:
        want = _reference_action(
            env.mj_model,
            np.asarray(traj.obs["joints"][t, b], np.float64),
            np.asarray(traj.obs["target"][t, b], np.float64),
        )
        np.testing.assert_allclose(action[t, b], want, atol=2e-4)


def test_config_validation():
    with pytest.raises(ValueError):
        expert.ExpertConfig(gain=0.0)
    with pytest.raises(ValueError):
        expert.ExpertConfig(damping=-1.0)
    with pytest.raises(ValueError, match="aim"):
        expert.ExpertConfig(aim="tip")


def test_ray_target_joins_then_sweeps_the_camera_ray():
    """Hand case: camera at the origin, ball on +x, box x in [0.5, 2]: off the ray the target is
    `ray_lead_in` before the box; on it, `sweep_step` beyond the tip, never past the box."""
    cfg = expert.ExpertConfig(aim="ray", ray_capture=0.02, sweep_step=0.03, ray_lead_in=0.04)
    cam, ball = np.zeros(3), np.array([1.2, 0.0, 0.0])
    low, high = np.array([0.5, -1.0, -1.0]), np.array([2.0, 1.0, 1.0])

    def target(tip):
        return np.asarray(expert.ray_target(cam, ball, np.asarray(tip), low, high, cfg))

    np.testing.assert_allclose(target([1.0, 0.3, 0.0]), [0.46, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(target([0.8, 0.01, 0.0]), [0.83, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(target([1.99, 0.0, 0.01]), [2.0, 0.0, 0.0], atol=1e-6)


def test_ray_expert_reaches_targets(env):
    """The pixel pipeline's demonstrator, which never uses the ball's depth, still reaches it."""
    run = expert.make_rollout(
        env,
        64,
        env.config.episode_length,
        expert.ExpertConfig(aim="ray"),
        compiler_options=FAST_COMPILE,
    )
    _, traj = run(jax.random.key(1))
    reached, _ = expert.first_episode_stats(traj)
    assert float(np.mean(reached)) >= 0.97
