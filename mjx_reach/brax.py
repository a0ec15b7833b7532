"""Train the reach task with Brax's own agents (`pip install -e ".[brax]"`).

`ReachEnv` follows the MuJoCo Playground convention (its state's physics field is `data`), so
Brax's agents take it with Playground's wrapping, which `wrap_for_training` is:

    from brax.training.agents.ppo import train as ppo
    from mjx_reach import brax as mjx_brax
    from mjx_reach.env import EnvConfig, ReachEnv

    make_policy, params, _ = ppo.train(
        ReachEnv(EnvConfig(brax=True)), num_timesteps=..., episode_length=100,
        wrap_env_fn=mjx_brax.wrap_for_training, ...)

`EnvConfig(brax=True)` lets Brax's `EpisodeWrapper` end episodes at its `episode_length` (a
truncation, bootstrapped), and the policy reads `obs["state"]` (Brax's default key) or, for
vision PPO, `obs["pixels/front"]` and `obs["pixels/wrist"]`; Brax's SAC takes flat observations
only, so it trains `StateObsWrapper(env)`. `make_policy(params, True)` is a policy of
`evaluation.make_evaluate` (on `obs["state"]` for SAC's), so the project's evaluator scores it
on `VecReachEnv`.

Importing this module also gives jax the `jax.device_put_replicated` that brax 0.14.2 calls
(removed in jax 0.10; google/brax#671), as JAX's documented drop-in and only while jax lacks it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Wrapper
from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper

from mjx_reach.env import ReachEnv, State


def device_put_replicated(x: Any, devices: Sequence[jax.Device]) -> Any:
    """Every leaf of `x` stacked `len(devices)` times, one copy per device: JAX's drop-in for
    the removed `jax.device_put_replicated` (docs.jax.dev, migrate_pmap.html)."""
    mesh = jax.sharding.Mesh(np.array(devices), ("x",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("x"))
    return jax.tree.map(lambda y: jax.device_put(jnp.stack([y] * len(devices)), sharding), x)


if not hasattr(jax, "device_put_replicated"):  # jax >= 0.10 with a brax that still calls it
    jax.device_put_replicated = device_put_replicated


class AutoResetWrapper(Wrapper):
    """Brax's `AutoResetWrapper` for a Playground-style state: a done env starts over from the
    first `data` and `obs` of its first episode (as Brax's and Playground's do)."""

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        return state.replace(info={**state.info, "first_data": state.data, "first_obs": state.obs})

    def step(self, state: State, action: jax.Array) -> State:
        info = state.info
        if "steps" in info:  # EpisodeWrapper's counter starts over with the episode
            info = {**info, "steps": jnp.where(state.done > 0, 0, info["steps"])}
        state = self.env.step(state.replace(done=jnp.zeros_like(state.done), info=info), action)
        done = state.done > 0

        def where_done(first: jax.Array, current: jax.Array) -> jax.Array:
            return jnp.where(
                done.reshape(done.shape + (1,) * (current.ndim - done.ndim)), first, current
            )

        data = jax.tree.map(where_done, state.info["first_data"], state.data)
        obs = jax.tree.map(where_done, state.info["first_obs"], state.obs)
        return state.replace(data=data, obs=obs)


class StateObsWrapper(Wrapper):
    """The env with `obs["state"]` (12,) as its whole observation, for Brax's SAC (it takes flat
    observations only); wrap the env in it before `wrap_for_training`."""

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        return state.replace(obs=state.obs["state"])

    def step(self, state: State, action: jax.Array) -> State:
        # `ReachEnv.step` rebuilds the observation from `data` (and renders): it needs no old one.
        state = self.env.step(state.replace(obs={}), action)
        return state.replace(obs=state.obs["state"])

    @property
    def observation_size(self) -> int:
        return self.env.observation_size["state"][0]


def wrap_for_training(
    env: ReachEnv,
    episode_length: int,
    action_repeat: int = 1,
    randomization_fn: Callable[..., Any] | None = None,
) -> Wrapper:
    """Brax's training wrapping for `env` (the `wrap_env_fn` of Brax's `ppo.train`/`sac.train`):
    vmap, Brax's `EpisodeWrapper` (the time limit, as truncation) and `AutoResetWrapper`."""
    if randomization_fn is not None:
        raise ValueError("the reach env has no domain randomisation (randomization_fn)")
    if not env.unwrapped.config.brax:
        # Its own timeouts would reach Brax as true terminals, never bootstrapped.
        raise ValueError("Brax training needs ReachEnv(EnvConfig(brax=True))")
    wrapped = EpisodeWrapper(VmapWrapper(env), episode_length, action_repeat)
    return AutoResetWrapper(wrapped)
