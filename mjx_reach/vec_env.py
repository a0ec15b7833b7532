"""The reach envs of a run stepped together: `VecReachEnv`, and `VecEnv`, what training, demos and
evaluation need of a batch (it or a wrapper of it such as `detector_obs.DetectorObsEnv`).

`VecReachEnv` renders all envs at once (so the Warp backend can be used) and resets finished envs
on the step after they end ("next-step" auto-reset), so the terminal observation of every episode
is seen once and no frame is rendered twice. One env's pure `reset` / `step` are `env.py`'s.

`reset_next` and `reset_by_step` reset envs through that auto-reset: a program that steps the envs
anyway (the training epoch, the evaluation) then starts episodes with the reset its step already
holds, instead of compiling the reset physics, cameras and detector a second time for `reset`.
"""

from __future__ import annotations

from typing import Protocol, TypeVar

import jax
import jax.numpy as jnp
from mujoco import mjx

from mjx_reach import randomize, render, renderers
from mjx_reach.env import CAMERAS, ReachEnv, State, select_state
from mjx_reach.sharding import per_env_shard

T = TypeVar("T")


class VecEnv(Protocol):
    """What training, demos and evaluation need of a batch of envs (`VecReachEnv` or a wrapper
    of it such as `detector_obs.DetectorObsEnv`)."""

    env: ReachEnv
    num_envs: int

    def reset(self, key: jax.Array) -> State: ...

    def step(self, state: State, action: jax.Array) -> State: ...


class VecReachEnv:
    """`num_envs` reach envs stepped together, with next-step auto-reset and batched rendering.

    A state with `done` is returned as is (its obs is the terminal observation); on the next
    `step` that env is reset instead of stepped, its action ignored, and `info["reset_step"]` is 1
    so training drops that transition.
    """

    def __init__(self, env: ReachEnv, num_envs: int):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.env = env
        self.num_envs = num_envs
        cfg = env.config
        self._render = (
            renderers.make_batch_renderer(
                env.mj_model,
                cfg.image_size,
                cfg.image_size,
                num_envs,
                backend=cfg.render_backend,
                cameras=CAMERAS,
            )
            if cfg.render
            else None
        )

    def reset(self, key: jax.Array) -> State:
        """Reset all envs; `key` is split into one key per env."""
        keys = jax.random.split(key, self.num_envs)
        return self._with_pixels(jax.vmap(self.env.reset_physics)(keys))

    def step(self, state: State, action: jax.Array) -> State:
        """Step all envs with `action` (num_envs, 6); envs that ended last step start over."""
        # One reset per env and step serves both ended episodes and physics blow-ups.
        stepped, blew_up = jax.vmap(self.env.advance)(state, action)
        fresh = jax.vmap(self.env.restart)(state, stepped, blew_up)
        return self._with_pixels(select_state((state.done > 0) | blew_up, fresh, stepped))

    def _with_pixels(self, state: State) -> State:
        if self._render is None:
            return state
        rand = self.env.randomizer
        data, look = state.data, None
        if rand is not None:  # the episode's cameras and look
            draws = state.info[randomize.INFO_KEY]
            data, look = jax.vmap(rand.view)(data, draws), draws.look

        def draw(batch: tuple[mjx.Data, render.Look | None]) -> jax.Array:
            data, look = batch
            return (self._render(data) if look is None else self._render(data, look)).rgb

        if self.env.config.render_backend != "warp":  # Warp is built for all envs at once
            draw = per_env_shard(draw)
        rgb = draw((data, look))
        if rand is not None:
            rgb = jax.vmap(rand.develop)(rgb, draws, state.info["step"])
        return state.replace(obs={**state.obs, **self.env.pixel_obs(rgb)})


def reset_next(state: State, keys: jax.Array, where: jax.Array | bool = True) -> State:
    """`state` with its envs marked to start afresh from their keys of `keys` (num_envs,) on the
    next `step` (the action then ignored), where `where` (a bool or one per env, traced or not)
    holds: that step returns for them the state `reset` gives from the same keys (`reset(key)`
    splits `key` into `jax.random.split(key, num_envs)`), whatever `state` held."""
    done = jnp.where(where, jnp.ones_like(state.done), state.done)
    rng = jnp.where(where, keys, state.info["rng"])
    return state.replace(done=done, info={**state.info, "rng": rng})


def reset_by_step(vec: VecEnv, key: jax.Array, copies: int = 1) -> State:
    """A state of `vec.reset(key)`'s shapes whose next `vec.step` gives `vec.reset(key)`'s state
    (to float rounding: another program); nothing is computed for it but the reset keys. With
    `copies` > 1 the envs are that many blocks of the same episodes: each block starts as the
    first `vec.num_envs // copies` envs of a `vec` that size would."""
    placeholder = _zeros(jax.eval_shape(vec.reset, key), key)
    keys = jax.random.split(key, vec.num_envs // copies)
    return reset_next(placeholder, jnp.tile(keys, copies) if copies > 1 else keys)


def _zeros(shapes: T, key: jax.Array) -> T:
    """A pytree of `shapes` (`jax.ShapeDtypeStruct` leaves): zeros, and keys split from `key`."""

    def leaf(s: jax.ShapeDtypeStruct) -> jax.Array:
        if jax.dtypes.issubdtype(s.dtype, jax.dtypes.prng_key):
            return jax.random.split(key, s.shape)
        return jnp.zeros(s.shape, s.dtype)

    return jax.tree.map(leaf, shapes)
