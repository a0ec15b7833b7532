"""Replay buffer: shapes and dtypes, wrap-around, transition consistency across auto-resets,
demo mixing and pre-fill."""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_reach import replay

E = 3  # envs
A = 2

_add = jax.jit(replay.add)
_sample = jax.jit(replay.sample, static_argnames="shape")
_sample_mixed = jax.jit(replay.sample_mixed, static_argnames=("shape", "demo_fraction"))


def _step(t: int, marker: float = 0.0, boundary=False, terminal=0.0) -> replay.Step:
    """Slot t of E envs; every field encodes (t, env) so samples can be traced back."""
    env = np.arange(E)
    return {
        "obs": {
            "t": jnp.full((E,), t, jnp.int32),
            "env": jnp.asarray(env, jnp.int32),
            "marker": jnp.full((E,), marker, jnp.float32),
            "pixels": jnp.asarray(np.full((E, 2, 2, 3), t % 256), jnp.uint8),
        },
        "action": jnp.asarray(np.stack([np.full(E, t), env], -1), jnp.float32),
        "reward": jnp.asarray(10.0 * t + env, jnp.float32),
        "terminal": jnp.broadcast_to(jnp.asarray(terminal, jnp.float32), (E,)),
        "boundary": jnp.broadcast_to(jnp.asarray(boundary), (E,)),
    }


def _np(tree):
    return jax.tree.map(np.asarray, tree)


def test_shapes_and_dtypes():
    buf = replay.init(_step(0), capacity=4 * E)
    assert buf.max_steps == 4 and buf.num_envs == E
    assert buf.data["obs"]["pixels"].shape == (4, E, 2, 2, 3)
    assert buf.data["obs"]["pixels"].dtype == jnp.uint8
    for t in range(3):
        buf = _add(buf, _step(t))
    batch = _sample(buf, jax.random.key(0), shape=(5, 7))
    assert set(batch) == {"obs", "next_obs", "action", "reward", "terminal", "mask"}
    assert batch["obs"]["pixels"].shape == (5, 7, 2, 2, 3)
    assert batch["obs"]["pixels"].dtype == jnp.uint8
    assert batch["next_obs"]["pixels"].dtype == jnp.uint8
    assert batch["action"].shape == (5, 7, A)
    assert batch["reward"].shape == batch["terminal"].shape == batch["mask"].shape == (5, 7)
    np.testing.assert_array_equal(np.asarray(batch["mask"]), 1.0)


def test_empty_and_single_slot_give_mask_zero():
    buf = replay.init(_step(0), capacity=4 * E)
    assert int(replay.num_valid(buf)) == 0
    np.testing.assert_array_equal(np.asarray(_sample(buf, jax.random.key(0), (4,))["mask"]), 0.0)
    buf = _add(buf, _step(0))  # no successor yet
    assert int(replay.num_valid(buf)) == 0
    buf = _add(buf, _step(1))
    assert int(replay.num_valid(buf)) == E


def test_add_with_a_traced_write_flag_writes_or_leaves_the_buffer_as_it_was():
    add = jax.jit(replay.add)
    buf = replay.init(_step(0), capacity=4 * E)
    for t in range(5):  # wrapped: slot 1 is the next, and holds t = 1
        buf = _add(buf, _step(t))
    kept = add(buf, _step(9), jnp.asarray(False))
    jax.tree.map(np.testing.assert_array_equal, _np(kept), _np(buf))
    written = add(buf, _step(9), jnp.asarray(True))
    jax.tree.map(np.testing.assert_array_equal, _np(written), _np(_add(buf, _step(9))))


def test_wrap_around_and_consistency():
    buf = replay.init(_step(0), capacity=5 * E)
    for t in range(8):
        buf = _add(buf, _step(t))
    assert int(buf.ptr) == 3 and int(buf.size) == 5
    np.testing.assert_array_equal(np.asarray(buf.data["obs"]["t"][:, 0]), [5, 6, 7, 3, 4])

    b = _np(_sample(buf, jax.random.key(1), (4000,)))
    t, env = b["obs"]["t"], b["obs"]["env"]
    # Oldest is 3, newest 7 (no successor yet): valid slots are t = 3..6 for every env.
    assert set(np.unique(t)) == {3, 4, 5, 6}
    assert set(np.unique(env)) == set(range(E))
    np.testing.assert_array_equal(b["next_obs"]["t"], t + 1)
    np.testing.assert_array_equal(b["next_obs"]["env"], env)
    np.testing.assert_array_equal(b["next_obs"]["pixels"][:, 0, 0, 0], (t + 1) % 256)
    np.testing.assert_array_equal(b["action"], np.stack([t, env], -1))
    np.testing.assert_array_equal(b["reward"], 10.0 * t + env)
    # Uniform over the 4 * E valid slots.
    counts = np.unique(t * E + env, return_counts=True)[1]
    assert counts.min() > 0.7 * 4000 / (4 * E)


# ---- auto-reset envs -----------------------------------------------------------------------------


class FakeVecEnv:
    """Next-step auto-reset like `vec_env.VecReachEnv`: env e runs episodes of 2 + e steps; even
    envs end in a true terminal, odd ones in a timeout. A `done` state is returned as is; the next
    step resets it (reward 0, done 0, `reset_step` 1). Obs: episode id and global step."""

    def __init__(self):
        self.length = 2 + np.arange(E)
        self.timeout = np.arange(E) % 2 == 1

    def reset(self):
        self.t = np.zeros(E, int)
        self.episode = np.arange(E) * 1000
        self.clock = 0
        return self._state(np.zeros(E), np.zeros(E), np.zeros(E), np.ones(E))

    def step(self, state, action):
        self.clock += 1
        was_done = np.asarray(state.done) > 0
        self.t = np.where(was_done, 0, self.t + 1)
        self.episode = np.where(was_done, self.episode + 1, self.episode)
        done = (~was_done) & (self.t >= self.length)
        reward = np.where(was_done, 0.0, 1.0 + done)
        return self._state(reward, done, done & self.timeout, was_done)

    def _state(self, reward, done, truncation, reset_step):
        obs = {
            "episode": jnp.asarray(self.episode, jnp.int32),
            "clock": jnp.full((E,), self.clock, jnp.int32),
            "pixels": jnp.full((E, 2, 2, 3), self.clock % 256, jnp.uint8),
        }
        info = {
            "truncation": jnp.asarray(truncation, jnp.float32),
            "reset_step": jnp.asarray(reset_step, jnp.float32),
        }
        return types.SimpleNamespace(
            obs=obs,
            reward=jnp.asarray(reward, jnp.float32),
            done=jnp.asarray(done, jnp.float32),
            info=info,
        )


def test_make_step_terminal_vs_timeout():
    obs = {"x": jnp.zeros((4, 1))}
    nxt = types.SimpleNamespace(
        reward=jnp.array([1.0, 2.0, 0.0, 3.0]),
        done=jnp.array([1.0, 1.0, 0.0, 0.0]),
        info={
            "truncation": jnp.array([0.0, 1.0, 0.0, 0.0]),
            "reset_step": jnp.array([0.0, 0.0, 1.0, 0.0]),
        },
    )
    step = replay.make_step(obs, jnp.zeros((4, A)), nxt)
    np.testing.assert_array_equal(np.asarray(step["terminal"]), [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(step["boundary"]), [False, False, True, False])
    np.testing.assert_array_equal(np.asarray(step["reward"]), [1.0, 2.0, 0.0, 3.0])


def _rollout(env: FakeVecEnv, buf: replay.ReplayBuffer, steps: int):
    state = env.reset()
    for _ in range(steps):
        action = jnp.zeros((E, A))
        nxt = env.step(state, action)
        buf = _add(buf, replay.make_step(state.obs, action, nxt))
        state = nxt
    return buf


def test_reset_transitions_are_never_sampled():
    env = FakeVecEnv()
    example = replay.make_step(env.reset().obs, jnp.zeros((E, A)), env.step(env.reset(), None))
    buf = _rollout(env, replay.init(example, capacity=16 * E), steps=30)  # wraps around
    b = _np(_sample(buf, jax.random.key(2), (5000,)))
    # Never across an auto-reset: obs and next_obs are always of the same episode, one step apart.
    np.testing.assert_array_equal(b["next_obs"]["episode"], b["obs"]["episode"])
    np.testing.assert_array_equal(b["next_obs"]["clock"], b["obs"]["clock"] + 1)
    env_id = b["obs"]["episode"] // 1000
    # The last transition of an episode gets reward 2: terminal for even envs, not for timeouts.
    last = b["reward"] == 2.0
    assert last.any()
    np.testing.assert_array_equal(b["terminal"][last], (env_id[last] % 2 == 0).astype(np.float32))
    np.testing.assert_array_equal(b["terminal"][~last], 0.0)
    assert (b["reward"] > 0).all()  # reward 0 only comes with a reset transition
    # Every valid transition is reachable: count them independently of `valid_mask`.
    clock = np.asarray(buf.data["obs"]["clock"])  # (T, E)
    episode = np.asarray(buf.data["obs"]["episode"])
    order = np.argsort(clock[:, 0])
    c, ep = clock[order], episode[order]
    expected = int(np.sum((ep[1:] == ep[:-1]) & (c[1:] == c[:-1] + 1)))
    assert int(replay.num_valid(buf)) == expected
    seen = {(int(k), int(e)) for k, e in zip(b["obs"]["clock"], env_id, strict=True)}
    assert len(seen) == expected


def test_n_step_returns_stop_at_episode_ends_and_the_newest_slot():
    env = FakeVecEnv()
    example = replay.make_step(env.reset().obs, jnp.zeros((E, A)), env.step(env.reset(), None))
    buf = _rollout(env, replay.init(example, capacity=16 * E), steps=30)
    gamma = 0.5
    sample = jax.jit(replay.sample, static_argnames=("shape", "n_step"))
    b = _np(sample(buf, jax.random.key(4), (5000,), n_step=3, gamma=gamma))
    one = _np(_sample(buf, jax.random.key(4), (5000,)))
    np.testing.assert_array_equal(b["obs"]["clock"], one["obs"]["clock"])  # the same draws
    taken = b["next_obs"]["clock"] - b["obs"]["clock"]
    np.testing.assert_array_equal(b["next_obs"]["episode"], b["obs"]["episode"])
    assert set(np.unique(taken)) == {1, 2, 3}
    np.testing.assert_allclose(b["discount"], gamma**taken)
    # Rewards by (env, clock of the slot's obs), read from the buffer.
    env_id = b["obs"]["episode"] // 1000
    clock = np.asarray(buf.data["obs"]["clock"])
    rewards = {
        (e, int(c)): float(r)
        for t_row, r_row in zip(clock, np.asarray(buf.data["reward"]), strict=True)
        for e, (c, r) in enumerate(zip(t_row, r_row, strict=True))
    }
    samples = list(zip(env_id, b["obs"]["clock"], taken, strict=True))
    last = [rewards[(e, c + m - 1)] for e, c, m in samples]
    expected = [sum(gamma**k * rewards[(e, c + k)] for k in range(m)) for e, c, m in samples]
    np.testing.assert_allclose(b["reward"], expected, rtol=1e-6)
    # Cut short only by an episode's last transition (reward 2) or the buffer's newest slot.
    newest = clock.max() - 1
    short = taken < 3
    ended = (np.asarray(last) == 2.0) | (b["obs"]["clock"] + taken - 1 == newest)
    assert short.any() and ended[short].all()
    np.testing.assert_array_equal(
        b["terminal"], ((np.asarray(last) == 2.0) & (env_id % 2 == 0)).astype(np.float32)
    )
    with pytest.raises(ValueError, match="n_step must be >= 1"):
        replay.sample(buf, jax.random.key(0), (4,), n_step=0)


def test_reach_env_transitions_stay_within_episodes():
    """The real env's next-step auto-reset: obs and next_obs share the episode's ball."""
    from mjx_reach import env as reach
    from mjx_reach.vec_env import VecReachEnv

    cfg = reach.EnvConfig(episode_length=3, n_substeps=1)
    vec = VecReachEnv(reach.ReachEnv(cfg), num_envs=2)
    reset, step = jax.jit(vec.reset), jax.jit(vec.step)
    state = reset(jax.random.key(0))
    action = jnp.zeros((2, 6))
    example = replay.make_step(state.obs, action, state)
    buf = replay.init(example, capacity=2 * 20)
    for _ in range(12):
        nxt = step(state, action)
        buf = _add(buf, replay.make_step(state.obs, action, nxt))
        state = nxt
    b = _np(_sample(buf, jax.random.key(3), (500,)))
    np.testing.assert_array_equal(b["next_obs"]["target"], b["obs"]["target"])
    np.testing.assert_array_equal(b["terminal"], 0.0)  # only timeouts with a zero action
    # Slots hold states 0..11; states 4 and 8 are resets, so slots 3 and 7 are boundaries, and
    # slot 11 (the newest) has no successor yet: 9 transitions per env.
    assert int(replay.num_valid(buf)) == 2 * 9


# ---- demos ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("fraction", [0.25, 0.5, 0.3])
def test_demo_fraction(fraction):
    main = replay.init(_step(0), capacity=8 * E)
    demos = replay.init(_step(0), capacity=8 * E)
    for t in range(6):
        main = _add(main, _step(t, marker=0.0))
        demos = _add(demos, _step(100 + t, marker=1.0))
    shape = (4, 10)
    b = _np(_sample_mixed(main, demos, jax.random.key(4), shape=shape, demo_fraction=fraction))
    n_demo = round(shape[1] * fraction)
    is_demo = b["obs"]["marker"] == 1.0
    np.testing.assert_array_equal(is_demo.sum(axis=1), n_demo)  # exact in every row
    assert is_demo[:, :n_demo].all()
    np.testing.assert_array_equal(b["demo"], is_demo.astype(np.float32))  # flags the demo rows
    np.testing.assert_array_equal(b["next_obs"]["marker"], b["obs"]["marker"])
    np.testing.assert_array_equal(b["next_obs"]["t"], b["obs"]["t"] + 1)
    assert b["obs"]["pixels"].dtype == np.uint8


def test_prefill_with_demo_rollouts():
    """Demos written into the main buffer: 2E demo envs of 4 steps land as 2 blocks per column,
    each closed, so no transition crosses blocks or runs into the next online slot."""
    buf = replay.init(_step(0), capacity=12 * E)
    length = 4
    steps = [_step(t, marker=1.0) for t in range(length)]
    demo = jax.tree.map(lambda *x: jnp.stack([jnp.concatenate([a, a]) for a in x]), *steps)
    demo["obs"]["env"] = jnp.broadcast_to(jnp.arange(2 * E, dtype=jnp.int32), (length, 2 * E))
    buf = jax.jit(replay.add_trajectories)(buf, demo)
    assert int(buf.ptr) == 2 * length and int(buf.size) == 2 * length
    for t in range(3):
        buf = _add(buf, _step(50 + t))
    # Per column: 2 blocks x 3 transitions, plus 2 online transitions (50->51, 51->52).
    assert int(replay.num_valid(buf)) == E * (2 * (length - 1) + 2)
    b = _np(_sample(buf, jax.random.key(5), (3000,)))
    np.testing.assert_array_equal(b["next_obs"]["t"], b["obs"]["t"] + 1)
    np.testing.assert_array_equal(b["next_obs"]["env"], b["obs"]["env"])
    np.testing.assert_array_equal(b["next_obs"]["marker"], b["obs"]["marker"])
    assert set(np.unique(b["obs"]["env"])) == set(range(2 * E))
    assert set(np.unique(b["obs"]["t"])) == {0, 1, 2, 50, 51}


def test_steps_from_trajectory_rows():
    """Rows like `expert.Trajectory` (obs of t, next state's fields) become closed slots."""
    length = 5
    rows = [_step(t, marker=1.0) for t in range(length)]
    traj = types.SimpleNamespace(
        obs={k: jnp.stack([r["obs"][k] for r in rows]) for k in ("t", "env", "marker", "pixels")},
        action=jnp.stack([r["action"] for r in rows]),
        reward=jnp.stack([r["reward"] for r in rows]),
        done=jnp.zeros((length, E)).at[2].set(1.0),
        truncation=jnp.zeros((length, E)).at[2, 1].set(1.0),  # env 1 times out at row 2
        reset_step=jnp.zeros((length, E)).at[3].set(1.0),  # the row after the end resets
    )
    steps = replay.steps_from_trajectory(traj)
    np.testing.assert_array_equal(np.asarray(steps["terminal"][2]), [1.0, 0.0, 1.0])
    buf = replay.add_trajectories(replay.init(_step(0), capacity=8 * E), steps)
    # Rows 0, 1, 2 are transitions; row 3 crosses the reset, row 4 has no next obs.
    assert int(replay.num_valid(buf)) == 3 * E
    b = _np(_sample(buf, jax.random.key(6), (500,)))
    assert set(np.unique(b["obs"]["t"])) == {0, 1, 2}


def test_add_rejects_a_wrong_step():
    buf = replay.init(_step(0), capacity=4 * E)
    bad = _step(0)
    bad["obs"]["pixels"] = jnp.zeros((E, 3, 3, 3), jnp.uint8)
    with pytest.raises(ValueError):
        replay.add(buf, bad)
    with pytest.raises(ValueError):
        replay.init({"obs": {}, "action": jnp.zeros((E, A))}, capacity=4 * E)
