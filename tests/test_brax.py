"""Brax's own wrappers and PPO on the reach env (`pip install -e ".[brax]"`; skipped without brax).

One short `ppo.train` (about 1,000 env steps) is shared by the module; its policy is then scored
by the project's evaluator on the session's `VecReachEnv`.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import NUM_ENVS

pytest.importorskip("brax")

from brax.training.agents.ppo import train as ppo  # noqa: E402

from mjx_reach import brax as mjx_brax  # noqa: E402
from mjx_reach import evaluation  # noqa: E402
from mjx_reach.env import EnvConfig, ReachEnv  # noqa: E402

LENGTH = 100  # the wrapper's time limit, the task's episode
STEPS = 105
FAST_COMPILE = {"xla_backend_optimization_level": 0}  # as the other CPU tests: quicker compiles


@pytest.fixture(scope="module")
def brax_env() -> ReachEnv:
    return ReachEnv(EnvConfig(brax=True))


@pytest.fixture(scope="module")
def rollout(brax_env):
    """The reset state of 3 envs under Brax's wrapping and 105 zero-action steps from it, env 2's
    physics poisoned (NaN) at the start. No step can succeed: from the home pose the tip is 5 cm
    above the ball's box."""
    wrapped = mjx_brax.wrap_for_training(brax_env, episode_length=LENGTH)
    reset = jax.jit(wrapped.reset, compiler_options=FAST_COMPILE)
    first = reset(jax.random.split(jax.random.PRNGKey(0), 3))
    poisoned = first.replace(data=first.data.replace(qvel=first.data.qvel.at[2, 2].set(jnp.nan)))

    @functools.partial(jax.jit, compiler_options=FAST_COMPILE)
    def run(state):
        def body(s, _):
            s = wrapped.step(s, jnp.zeros((3, brax_env.action_size)))
            return s, s

        return jax.lax.scan(body, state, None, length=STEPS)[1]

    return first, run(poisoned)


def test_timeout_is_a_truncation_and_the_episode_starts_over(rollout):
    first, states = rollout
    done = np.asarray(states.done)  # (STEPS, 3)
    ended = np.zeros_like(done)
    ended[LENGTH - 1] = 1.0  # the step that reaches the time limit, only
    np.testing.assert_array_equal(done, ended)
    np.testing.assert_array_equal(states.info["truncation"], ended)
    np.testing.assert_array_equal(states.metrics["success"], 0.0)
    # Brax's counter and the env's own (read from `data.time`) both restart after the reset.
    t = np.arange(1, STEPS + 1)
    expected = np.broadcast_to(np.where(t <= LENGTH, t, t - LENGTH)[:, None], done.shape)
    np.testing.assert_array_equal(states.info["steps"], expected)
    np.testing.assert_array_equal(states.info["step"][LENGTH:, :2], expected[LENGTH:, :2])
    # The done state is the replayed first state; the ball is the first episode's.
    restored = jax.tree.map(lambda x: x[LENGTH - 1], states)
    np.testing.assert_array_equal(restored.obs["state"], first.obs["state"])
    np.testing.assert_array_equal(restored.data.time, 0.0)
    np.testing.assert_array_equal(states.info["target_pos"][-1, :2], first.info["target_pos"][:2])


def test_physics_blow_up_restarts_under_brax_wrappers(rollout):
    """The env's NaN restart keeps the wrappers' info and metrics entries (it used to rebuild
    them from scratch, so no wrapped step could be traced): env 2 starts over at once, counted,
    and Brax's episode goes on."""
    _, states = rollout
    np.testing.assert_array_equal(states.metrics["nan_resets"][:, :2], 0.0)
    np.testing.assert_array_equal(states.metrics["nan_resets"][:, 2], 1.0)
    np.testing.assert_array_equal(states.info["reset_step"][0], (0.0, 0.0, 1.0))
    np.testing.assert_array_equal(states.info["step"][0], (1, 1, 0))
    for leaf in jax.tree.leaves(states.data):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert np.all(np.isfinite(np.asarray(leaf)))


def test_wrapping_needs_the_brax_time_limit(env):
    with pytest.raises(ValueError, match="brax=True"):
        mjx_brax.wrap_for_training(env, episode_length=LENGTH)


@pytest.fixture(scope="module")
def trained(brax_env):
    """Brax PPO for about 1,000 env steps (8 envs, 20-step episodes)."""
    make_policy, params, metrics = ppo.train(
        brax_env,
        num_timesteps=1_000,
        episode_length=20,
        num_envs=8,
        batch_size=8,
        num_minibatches=2,
        unroll_length=10,
        num_updates_per_batch=1,
        num_evals=1,
        run_evals=False,  # the project's evaluator scores the policy below
        normalize_observations=True,
        wrap_env_fn=mjx_brax.wrap_for_training,
        seed=0,
    )
    return make_policy, params, metrics


def test_ppo_train_is_finite(trained):
    _, params, metrics = trained
    for leaf in jax.tree.leaves(params):
        assert np.all(np.isfinite(np.asarray(leaf)))
    losses = [v for k, v in metrics.items() if k.startswith("training/") and "loss" in k]
    assert losses and np.all(np.isfinite(losses))


def test_brax_policy_is_scored_by_the_project_evaluator(trained, vec_env):
    make_policy, params, _ = trained
    policy = make_policy(params, deterministic=True)
    evaluate = jax.jit(evaluation.make_evaluate(vec_env, policy), compiler_options=FAST_COMPILE)
    out = evaluate(jax.random.key(0))
    assert out["reached"].shape == out["final_distance"].shape == (NUM_ENVS,)
    assert np.all(np.isin(np.asarray(out["reached"]), (0.0, 1.0)))
    assert np.all(np.isfinite(np.asarray(out["final_distance"])))
    assert np.all(np.asarray(out["final_distance"]) > 0.0)
