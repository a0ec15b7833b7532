"""The greedy evaluation of a run's seeds (`evaluation.evaluate_agents`): the seeds' envs step as
one batch, and each seed's figures are those of its agent evaluated alone on the same episodes.

The agents are noise at the shapes of a run's init (nothing trained or compiled to make them), so
the two seeds act differently. `MAX_EVAL_ENVS` is cut to 2 so that 3 episodes run as two batches,
the last episode of the second left out.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_reach import evaluation, sac, training
from mjx_reach.env import EnvConfig

FAST_COMPILE = {"xla_backend_optimization_level": 0}  # as the other CPU tests: quicker compiles
EPISODES = 3
TWO = training.Trainer(
    training.TrainConfig(num_envs=2, steps_per_epoch=5, seed=3, seeds=2),
    EnvConfig(episode_length=12),
    sac.SACConfig(actor_hidden=(16,), critic_hidden=(16,), buffer_size=8, min_replay_size=4),
)
ONE = dataclasses.replace(TWO, config=dataclasses.replace(TWO.config, seeds=1))


def _noise_agents(trainer: training.Trainer) -> sac.SACState:
    """Agents of `trainer`'s init shapes: float leaves N(0, 0.5^2), the rest zeros."""
    shapes = jax.eval_shape(trainer.init_seeds, training.seed_keys(trainer.config)).agent
    rng = np.random.default_rng(0)

    def leaf(s: jax.ShapeDtypeStruct) -> jax.Array:
        if jnp.issubdtype(s.dtype, jnp.floating):
            return jnp.asarray(0.5 * rng.standard_normal(s.shape), s.dtype)
        return jnp.zeros(s.shape, s.dtype)

    return jax.tree.map(leaf, shapes)


def _program(trainer: training.Trainer):
    """`jit(agents) -> evaluate_agents(...)` on `EPISODES` episodes of the evaluation key."""
    key = jax.random.key(evaluation.EVAL_SEED)
    return jax.jit(
        lambda agents: evaluation.evaluate_agents(trainer, agents, EPISODES, key),
        compiler_options=FAST_COMPILE,
    )


def test_each_seed_scores_as_its_agent_alone_on_the_same_episodes(monkeypatch):
    monkeypatch.setattr(evaluation, "MAX_EVAL_ENVS", 2)
    agents = _noise_agents(TWO)
    both = jax.device_get(_program(TWO)(agents))
    assert both["eval/final_distance"].shape == (2,)
    distance = both["eval/final_distance"]
    assert distance[0] != distance[1]  # each seed's own agent acted
    one = _program(ONE)
    for k in range(2):
        alone = jax.device_get(one(jax.tree.map(lambda x: x[k : k + 1], agents)))  # noqa: B023
        # Another program (the actor vmapped over the seeds): the same floats to rounding.
        np.testing.assert_allclose(distance[k], alone["eval/final_distance"][0], rtol=1e-5)
        assert both["eval/success_rate"][k] == pytest.approx(alone["eval/success_rate"][0])
