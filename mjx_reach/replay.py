"""Device-resident circular replay buffer for batched envs, and demo mixing, as pure functions.

Layout: every leaf is stored as `(T, num_envs, ...)`, one time slot per env step for all envs at
once (`T = capacity // num_envs`). A slot holds what the env saw and did at step t:

    obs_t (dict), action_t, reward_{t+1}, terminal_{t+1}, boundary_{t+1}

and the next observation is *not* stored: it is `obs` of slot t+1 of the same env, so every frame
(pixels stay uint8) is kept once. `boundary` is 1 when slot t+1 of that env does not follow from
slot t: with the env's next-step auto-reset, the state after a terminal/timeout state is a fresh
episode (`info["reset_step"] = 1`), and the pair (terminal obs -> first obs) is no transition.
`sample` draws uniformly, with replacement, over valid slots only: filled, not the newest (its
successor is not written yet, or has been overwritten), and without `boundary`; such slots are
never returned. `terminal` (1 only at true terminal states) is kept apart from timeouts, which
are neither terminal nor boundaries of the slot before them, so the critic bootstraps through them.

Demos (RLPD, Ball et al. 2023): keep them in a second buffer of the same layout and draw a fixed
fraction of every batch from it (`sample_mixed`), or write them into the main buffer before
training (the paper's "demos in the agent's buffer"). A run's epoch writes them slot by slot
(`add` with `write`, `training.DemoPhase`); `add_trajectories` writes a recorded rollout
(`expert.Trajectory`, made slots by `steps_from_trajectory`) at once, in the same layout.

Why not flashbax (0.1.3 runs on this JAX): its flat buffer has the same per-env time layout, a
batched add and no frame duplication, but it samples every adjacent pair, auto-reset pairs
included, which would then have to be masked out of each batch (fewer useful samples, a batch
size that varies); here they are excluded from sampling exactly. Sampling costs one cumsum over
the `(T, E)` validity mask per call, O(capacity), plus a binary search per sample.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

Step = dict[str, Any]
"""One time slot for all envs: `obs` (dict of (E, ...)), `action` (E, A), `reward` (E,),
`terminal` (E,), `boundary` (E,); extra leaves are stored and sampled as well."""

REQUIRED_KEYS = ("obs", "action", "reward", "terminal", "boundary")


@struct.dataclass
class ReplayBuffer:
    """`data` leaves are `(T, num_envs, ...)`; `ptr` is the next slot to write, `size` the
    number of filled slots (<= T)."""

    data: Step
    ptr: jax.Array
    size: jax.Array

    @property
    def max_steps(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[0]

    @property
    def num_envs(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[1]


def _slot(
    obs: dict[str, jax.Array],
    action: jax.Array,
    reward: jax.Array,
    done: jax.Array,
    truncation: jax.Array,
    reset_step: jax.Array,
    obs_keys: tuple[str, ...],
) -> Step:
    if obs_keys:
        obs = {k: obs[k] for k in obs_keys}
    done = jnp.asarray(done, jnp.float32)
    return {
        "obs": dict(obs),
        "action": jnp.asarray(action, jnp.float32),
        "reward": jnp.asarray(reward, jnp.float32),
        "terminal": done * (1.0 - jnp.asarray(truncation, jnp.float32)),
        "boundary": jnp.asarray(reset_step) > 0,
    }


def make_step(
    obs: dict[str, jax.Array], action: jax.Array, next_state: Any, obs_keys: tuple[str, ...] = ()
) -> Step:
    """The slot to `add` after stepping a batch of envs from `obs` with `action`.

    Args:
        obs: observations the action was chosen from, dict of `(E, ...)`.
        action: `(E, A)`.
        next_state: the batched env state returned by that step (anything with `reward`, `done`
            and `info["truncation"]`, `info["reset_step"]`, all `(E,)`).
        obs_keys: keep only these observation entries (all when empty).

    Returns:
        `obs`, `action`, `reward` (float32), `terminal` = done and not a timeout (float32),
        `boundary` = the next state starts a new episode (bool).
    """
    info = next_state.info
    return _slot(
        obs,
        action,
        next_state.reward,
        next_state.done,
        info["truncation"],
        info["reset_step"],
        obs_keys,
    )


def steps_from_trajectory(trajectory: Any, obs_keys: tuple[str, ...] = ()) -> Step:
    """Slots `(L, E, ...)` for `add_trajectories` from recorded rows in this file's layout.

    `trajectory` has `obs`, `action` and the next state's `reward`, `done`, `truncation`,
    `reset_step`, each with leading axes `(L, E)` (as `expert.Trajectory`). The last row's next
    obs is not part of it, so `add_trajectories(..., close=True)` drops that one transition.
    """
    t = trajectory
    return _slot(t.obs, t.action, t.reward, t.done, t.truncation, t.reset_step, obs_keys)


def init(example_step: Step, capacity: int) -> ReplayBuffer:
    """An empty buffer for `capacity` transitions of `E` envs, E the leading axis of the example.

    Args:
        example_step: a `Step` of E envs (leaves `(E, ...)`); only shapes and dtypes are used.
        capacity: total transitions; rounded down to a multiple of E (`T = capacity // E >= 2`).
    """
    missing = [k for k in REQUIRED_KEYS if k not in example_step]
    if missing:
        raise ValueError(f"a replay step needs keys {REQUIRED_KEYS}; missing {missing}")
    num_envs = jax.tree.leaves(example_step)[0].shape[0]
    max_steps = capacity // num_envs
    if max_steps < 2:
        raise ValueError(f"capacity {capacity} must hold at least 2 steps of {num_envs} envs")
    data = jax.tree.map(
        lambda x: jnp.zeros((max_steps,) + jnp.shape(x), jnp.asarray(x).dtype), example_step
    )
    zero = jnp.zeros((), jnp.int32)
    return ReplayBuffer(data=data, ptr=zero, size=zero)


def _check_leaves(buffer: ReplayBuffer, steps: Step, lead: int) -> None:
    """Same tree as the buffer, and each leaf's shape past `lead` axes matches (trace time)."""
    if jax.tree.structure(steps) != jax.tree.structure(buffer.data):
        raise ValueError(
            f"step tree {jax.tree.structure(steps)} != buffer tree "
            f"{jax.tree.structure(buffer.data)}"
        )

    def check(stored: jax.Array, new: jax.Array) -> None:
        if jnp.shape(new)[lead:] != stored.shape[2:]:
            raise ValueError(f"leaf shape {jnp.shape(new)} does not fit buffer {stored.shape}")

    jax.tree.map(check, buffer.data, steps)


def add(buffer: ReplayBuffer, step: Step, write: bool | jax.Array = True) -> ReplayBuffer:
    """Write one time slot for all envs (leaves `(E, ...)`), overwriting the oldest when full.

    `write` may be a traced bool: where it is False the buffer is left as it was (its next slot
    is rewritten with what it held, so one program serves both without copying the buffer).
    """
    _check_leaves(buffer, step, lead=1)

    def put(stored: jax.Array, new: jax.Array) -> jax.Array:
        new = jnp.asarray(new, stored.dtype)
        if write is not True:
            old = jax.lax.dynamic_index_in_dim(stored, buffer.ptr, axis=0, keepdims=False)
            new = jnp.where(write, new, old)
        return jax.lax.dynamic_update_index_in_dim(stored, new, buffer.ptr, axis=0)

    advance = 1 if write is True else jnp.asarray(write, jnp.int32)
    return buffer.replace(
        data=jax.tree.map(put, buffer.data, step),
        ptr=(buffer.ptr + advance) % buffer.max_steps,
        size=jnp.minimum(buffer.size + advance, buffer.max_steps),
    )


def add_trajectories(buffer: ReplayBuffer, steps: Step, close: bool = True) -> ReplayBuffer:
    """Write `L` consecutive slots at once, e.g. demo rollouts, with leaves `(L, E_d, ...)`.

    `E_d` may be any multiple `k * E` of the buffer's env count: env `j * E + e` of the rollout
    goes to env column `e`, in block `j` of `L` slots, each block closed with a boundary so no
    transition is made up across blocks. With `close`, the last written slot is a boundary too, so
    the next `add` (a new rollout) is not taken as its successor. Needs `k * L <= T`.
    """
    num_envs = buffer.num_envs
    length, demo_envs = jax.tree.leaves(steps)[0].shape[:2]
    if demo_envs % num_envs:
        raise ValueError(f"rollout envs {demo_envs} must be a multiple of buffer envs {num_envs}")
    blocks = demo_envs // num_envs
    total = blocks * length
    if total > buffer.max_steps:
        raise ValueError(f"{total} slots do not fit a buffer of {buffer.max_steps}")
    _check_leaves(buffer, steps, lead=2)

    def to_slots(x: jax.Array) -> jax.Array:
        # (L, k*E, ...) -> (k, L, E, ...) -> (k*L, E, ...): each env column, block after block.
        x = jnp.reshape(x, (length, blocks, num_envs) + x.shape[2:])
        return jnp.reshape(jnp.swapaxes(x, 0, 1), (total, num_envs) + x.shape[3:])

    slots = jax.tree.map(to_slots, steps)
    cut = (jnp.arange(total) % length == length - 1) & (close | (jnp.arange(total) < total - 1))
    boundary = slots["boundary"].astype(bool) | cut[:, None]
    slots = {**slots, "boundary": boundary}

    index = (buffer.ptr + jnp.arange(total)) % buffer.max_steps
    data = jax.tree.map(
        lambda stored, new: stored.at[index].set(jnp.asarray(new, stored.dtype)),
        buffer.data,
        slots,
    )
    return buffer.replace(
        data=data,
        ptr=(buffer.ptr + total) % buffer.max_steps,
        size=jnp.minimum(buffer.size + total, buffer.max_steps),
    )


def valid_mask(buffer: ReplayBuffer) -> jax.Array:
    """`(T, E)` bool: slot holds a transition whose next obs is the same env's next slot."""
    t = jnp.arange(buffer.max_steps)
    age = (t - buffer.ptr + buffer.size) % buffer.max_steps  # 0 for the oldest filled slot
    has_successor = age < buffer.size - 1
    return has_successor[:, None] & ~buffer.data["boundary"].astype(bool)


def num_valid(buffer: ReplayBuffer) -> jax.Array:
    """Number of transitions `sample` can return (int32 scalar)."""
    return jnp.sum(valid_mask(buffer), dtype=jnp.int32)


def sample(
    buffer: ReplayBuffer,
    key: jax.Array,
    shape: tuple[int, ...],
    n_step: int = 1,
    gamma: float = 1.0,
) -> dict[str, Any]:
    """Uniform sample, with replacement, of valid transitions, e.g. `shape=(G, B)`.

    With `n_step` > 1 each transition runs on through the same env's next slots, up to `n_step`
    of them, and stops after a terminal slot or before one that is no transition (a boundary,
    the newest slot): `reward` is then the `gamma`-discounted sum of the slots' rewards,
    `terminal` the last slot's, `next_obs` the obs after it, and `discount` is gamma^m for the
    m slots taken (the factor of the bootstrapped value; DrQ-v2's n-step return).

    Returns:
        dict with the stored fields of slot t (`obs`, `action`, `reward`, `terminal`, extras;
        not `boundary`), `next_obs` (the obs of slot t+1 of the same env) and `mask` (float32,
        1 everywhere; 0 everywhere if the buffer holds no valid transition yet), all with leading
        axes `shape`, and with `n_step` > 1 `discount` (float32). Stored dtypes are kept (uint8
        pixels stay uint8).
    """
    if n_step < 1:
        raise ValueError(f"n_step must be >= 1, got {n_step}")
    max_steps, num_envs = buffer.max_steps, buffer.num_envs
    n = math.prod(shape)
    valid = valid_mask(buffer)
    # Inverse-CDF sampling over the flat (T * E) validity mask: exact, one cumsum per call.
    cdf = jnp.cumsum(valid.reshape(-1), dtype=jnp.int32)
    total = cdf[-1]
    u = jax.random.randint(key, (n,), 0, jnp.maximum(total, 1))
    flat = jnp.minimum(jnp.searchsorted(cdf, u, side="right"), max_steps * num_envs - 1)
    t, e = flat // num_envs, flat % num_envs

    def take(x: jax.Array, rows: jax.Array) -> jax.Array:
        return jnp.reshape(x[rows, e], shape + x.shape[2:])

    fields = {k: v for k, v in buffer.data.items() if k != "boundary"}
    batch = jax.tree.map(lambda x: take(x, t), fields)
    taken = jnp.ones_like(t)  # slots in each sample's return so far
    if n_step > 1:
        reward, terminal = (jnp.reshape(batch[k], (n,)) for k in ("reward", "terminal"))
        for k in range(1, n_step):
            slot = (t + k) % max_steps
            more = (taken == k) & (terminal == 0) & valid[slot, e]
            reward = reward + jnp.where(more, gamma**k * buffer.data["reward"][slot, e], 0.0)
            terminal = jnp.where(more, buffer.data["terminal"][slot, e], terminal)
            taken = taken + more
        batch["reward"] = jnp.reshape(reward, shape)
        batch["terminal"] = jnp.reshape(terminal, shape)
        batch["discount"] = jnp.reshape(gamma ** taken.astype(jnp.float32), shape)
    t_next = (t + taken) % max_steps
    batch["next_obs"] = jax.tree.map(lambda x: take(x, t_next), buffer.data["obs"])
    batch["mask"] = jnp.broadcast_to(total > 0, shape).astype(jnp.float32)
    return batch


def sample_mixed(
    buffer: ReplayBuffer,
    demos: ReplayBuffer,
    key: jax.Array,
    shape: tuple[int, ...],
    demo_fraction: float,
    n_step: int = 1,
    gamma: float = 1.0,
) -> dict[str, Any]:
    """Batch whose last axis is `round(B * demo_fraction)` demo and the rest online samples.

    Both buffers must store the same fields. The demo part comes first along the last axis of
    `shape`, and `batch["demo"]` (float32, `shape`) is 1 on its rows; `demo_fraction` is a Python
    float (static), so the split is exact in every batch. `n_step`, `gamma`: as `sample`'s.
    """
    if not 0.0 <= demo_fraction <= 1.0:
        raise ValueError(f"demo_fraction must be in [0, 1], got {demo_fraction}")
    *lead, width = shape
    n_demo = round(width * demo_fraction)
    is_demo = jnp.broadcast_to(jnp.arange(width) < n_demo, shape).astype(jnp.float32)
    if n_demo == 0:
        return {**sample(buffer, key, shape, n_step, gamma), "demo": is_demo}
    if n_demo == width:
        return {**sample(demos, key, shape, n_step, gamma), "demo": is_demo}
    demo_key, online_key = jax.random.split(key)
    demo = sample(demos, demo_key, (*lead, n_demo), n_step, gamma)
    online = sample(buffer, online_key, (*lead, width - n_demo), n_step, gamma)
    axis = len(lead)
    batch = jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=axis), demo, online)
    return {**batch, "demo": is_demo}
