"""The jitted training epoch: one trace, exact checkpoint/resume, determinism, learning, demo modes.

Compiling an epoch (MJX step + SAC update + replay, one `lax.scan`) is most of this file's cost on
CPU, so three trainers are compiled once for the module and shared: `PLAIN` (no demos),
`SEPARATE` (demos in their own buffer) and `PREFILL` (demos in the main buffer; the epoch records
them, `training.DemoPhase`). All three share one env and one tiny SAC config. The easy target
box sits 9-12 cm straight below the home tip (about (0.147, 0.112, 0.399)): uniform random joint
velocities rarely bring the tip within 2.5 cm of the ball in a 30-step episode, while SAC with
demos learns it in a few thousand updates.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jit_count import CountingJit

from mjx_reach import checkpoint, expert, replay, runs, sac, sharding, training
from mjx_reach.env import EnvConfig

# About halves the CPU compiles (as in tests/test_expert.py); every comparison below is between
# runs of the same compiled functions, so the tests do not depend on it.
FAST_COMPILE = {"xla_backend_optimization_level": 0}

ENV_CONFIG = EnvConfig(
    episode_length=30,
    target_low=(0.127, 0.092, 0.28),
    target_high=(0.167, 0.132, 0.31),
)
SAC_CONFIG = sac.SACConfig(
    batch_size=16,
    updates_per_step=2,
    actor_hidden=(32, 32),
    critic_hidden=(32, 32),
    buffer_size=2000,
    min_replay_size=40,
    actor_lr=1e-3,
    critic_lr=1e-3,
)
# 10 steps of 4 envs fill 40 slots, < 40 sampleable transitions: the first epoch from an empty
# buffer acts uniformly at random and never updates; SAC starts updating in the second.
PLAIN = training.Trainer(
    training.TrainConfig(num_envs=4, steps_per_epoch=10), ENV_CONFIG, SAC_CONFIG
)
# 5 steps an epoch (20 slots, fewer than min_replay_size: see PLAIN): the demo phase of 16 demos
# (4 rounds of a reset and 30 steps, then the training envs' reset: 125 steps) ends with the 25th.
SEPARATE = dataclasses.replace(
    PLAIN,
    config=dataclasses.replace(PLAIN.config, demos=16, demo_mode="separate", steps_per_epoch=5),
)
PREFILL = dataclasses.replace(
    SEPARATE, config=dataclasses.replace(SEPARATE.config, demo_mode="prefill")
)
DEMO_EPOCHS = SEPARATE.demo_steps // SEPARATE.config.steps_per_epoch
assert DEMO_EPOCHS * SEPARATE.config.steps_per_epoch == SEPARATE.demo_steps
# What a checkpoint stores beside the state (JSON: tuples come back as lists).
CONFIG_JSON = json.loads(json.dumps(dataclasses.asdict(PLAIN.config)))
LOSS_KEYS = ("train/critic_loss", "train/actor_loss", "train/alpha_loss")


@dataclasses.dataclass
class Compiled:
    """A trainer's `init` and `epoch`, jitted as `train.py` does (the state donated)."""

    init: Callable[[jax.Array], training.TrainState]
    epoch: CountingJit

    def run(self, state: training.TrainState, epochs: int):
        """`epochs` epochs from `state` (donated); the final state and each epoch's metrics."""
        history = []
        for _ in range(epochs):
            state, metrics = self.epoch(state)
            history.append(metrics)
        return state, jax.device_get(history)


def _compile(trainer: training.Trainer) -> Compiled:
    init = jax.jit(trainer.init, compiler_options=FAST_COMPILE)

    def committed_init(key: jax.Array) -> training.TrainState:
        # Committed to the device, as restored arrays are: jit compiles a committed and an
        # uncommitted argument separately (one trace, two compiles). train.py never mixes them.
        return jax.device_put(init(key), jax.devices()[0])

    return Compiled(
        init=committed_init,
        epoch=CountingJit(trainer.make_epoch(), donate_argnums=0, compiler_options=FAST_COMPILE),
    )


@pytest.fixture(scope="module")
def plain() -> Compiled:
    return _compile(PLAIN)


@pytest.fixture(scope="module")
def separate() -> Compiled:
    return _compile(SEPARATE)


@pytest.fixture(scope="module")
def prefill() -> Compiled:
    return _compile(PREFILL)


_select_action = jax.jit(sac.select_action, static_argnames="deterministic")


def _leaves(tree: Any) -> dict[str, np.ndarray]:
    """Every leaf by its path, as a host array; typed PRNG keys as their raw key data."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        out[jax.tree_util.keystr(path)] = np.asarray(leaf)
    return out


def _bitwise_equal(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def assert_trees_equal(actual: Any, expected: Any) -> None:
    """Same pytree structure (static fields included) and bitwise-equal leaves."""
    assert jax.tree.structure(actual) == jax.tree.structure(expected)
    a, b = _leaves(actual), _leaves(expected)
    differ = [k for k in b if not _bitwise_equal(a[k], b[k])]
    assert not differ, f"{len(differ)} of {len(b)} leaves differ: {differ[:10]}"


def _differs(a: Any, b: Any) -> bool:
    la, lb = _leaves(a), _leaves(b)
    return any(not _bitwise_equal(la[k], lb[k]) for k in lb)


def _agent_obs(state: training.TrainState) -> dict[str, jax.Array]:
    return {k: state.env.obs[k] for k in PLAIN.pipeline.obs_keys}


def _assert_finite_losses(history: list[dict[str, np.ndarray]]) -> None:
    for i, metrics in enumerate(history):
        bad = [k for k, v in metrics.items() if not np.all(np.isfinite(v))]
        assert not bad, f"epoch {i}: {bad} not finite"
    assert all(k in history[-1] for k in LOSS_KEYS)


# --- compile once --------------------------------------------------------------------------------


def test_epoch_is_traced_once(plain):
    state = plain.init(jax.random.key(0))
    keys = None
    for _ in range(3):
        old = state
        state, metrics = plain.epoch(state)
        # Donated as in train.py: the old state's buffers are gone, only the rebinding is live.
        assert old.buffer.data["action"].is_deleted()
        assert keys is None or set(metrics) == keys
        keys = set(metrics)
        assert all(np.shape(v) == () for v in metrics.values())
    assert int(state.agent.step) > 0, "SAC never updated: the learn branch went untested"
    # A state from another init (another seed) has the same types and shapes: no retrace either.
    plain.epoch(plain.init(jax.random.key(1)))
    assert plain.epoch.traces == 1


# --- checkpoints and resume ----------------------------------------------------------------------


def _save(directory, step: int, state: training.TrainState) -> None:
    with checkpoint.CheckpointSaver(directory) as saver:
        saver.save(step, state, CONFIG_JSON)


def _restore(directory, trainer: training.Trainer):
    # As train.py does: the target is the abstract state of a fresh init, never a live state.
    abstract = checkpoint.abstract_state(jax.eval_shape(trainer.init, jax.random.key(0)))
    return checkpoint.restore(directory, abstract)


def test_checkpoint_round_trip_gives_identical_actions(plain, tmp_path):
    state, _ = plain.run(plain.init(jax.random.key(1)), epochs=3)
    assert int(state.agent.step) > 0  # trained params and Adam moments, not the init's
    directory = checkpoint.checkpoint_dir(tmp_path)
    _save(directory, 3, state)

    restored, config, step = _restore(directory, PLAIN)

    assert (step, config) == (3, CONFIG_JSON)
    assert_trees_equal(restored, state)
    obs, key = _agent_obs(state), jax.random.key(7)
    actions = {}
    for deterministic in (True, False):
        expected = _select_action(state.agent, obs, key, deterministic=deterministic)
        got = _select_action(restored.agent, obs, key, deterministic=deterministic)
        assert _bitwise_equal(np.asarray(got), np.asarray(expected)), deterministic
        actions[deterministic] = np.asarray(got)
    # The stochastic check means something only if the sample is not the mean.
    assert not np.allclose(actions[True], actions[False])


def test_resume_equals_uninterrupted_run(plain, tmp_path):
    n = 3
    key = jax.random.key(2)
    straight, _ = plain.run(plain.init(key), epochs=2 * n)
    # What the comparison covers: SAC updates on both sides of the break, finished episodes.
    assert int(straight.agent.step) > 0
    assert int(straight.stats.finished) > 0

    first, _ = plain.run(plain.init(key), epochs=n)
    directory = checkpoint.checkpoint_dir(tmp_path)
    _save(directory, n, first)
    del first
    restored, _, _ = _restore(directory, PLAIN)
    traces = plain.epoch.traces
    resumed, _ = plain.run(restored, epochs=n)

    assert plain.epoch.traces == traces, "a restored state retraced the epoch"
    assert_trees_equal(resumed.agent, straight.agent)
    assert_trees_equal(resumed.buffer, straight.buffer)
    assert_trees_equal(resumed.key, straight.key)
    assert_trees_equal(resumed, straight)  # env states, episode stats and step count too


def test_restored_state_is_committed_to_its_device(plain, tmp_path):
    state, _ = plain.run(plain.init(jax.random.key(8)), epochs=1)
    directory = checkpoint.checkpoint_dir(tmp_path)
    _save(directory, 1, state)

    restored, _, _ = _restore(directory, PLAIN)

    flat = jax.tree_util.tree_flatten_with_path(restored)[0]
    loose = [jax.tree_util.keystr(path) for path, leaf in flat if not leaf.committed]
    assert not loose, f"{len(loose)} of {len(flat)} leaves not committed: {loose[:5]}"


# --- determinism ---------------------------------------------------------------------------------


def test_same_seed_same_state_other_seed_differs(plain):
    # train.py seeds a run with jax.random.key(cfg.seed).
    a, _ = plain.run(plain.init(jax.random.key(3)), epochs=3)
    b, _ = plain.run(plain.init(jax.random.key(3)), epochs=3)
    c, _ = plain.run(plain.init(jax.random.key(4)), epochs=3)

    assert_trees_equal(a, b)
    parts = {
        "actor params": lambda s: s.agent.actor_params,
        "critic params": lambda s: s.agent.critic_params,
        "replay buffer": lambda s: s.buffer.data,
        "ball positions": lambda s: s.env.info["target_pos"],
        "PRNG key": lambda s: s.key,
    }
    same = [name for name, part in parts.items() if not _differs(part(a), part(c))]
    assert not same, f"seeds 3 and 4 give the same {same}"


# --- the seed axis --------------------------------------------------------------------------------

# Float tolerance of agent k of a vmapped run against its one-seed run: vmap batches every matmul
# and reduction, and XLA may order their sums differently (float32 rounding, ~1e-7 relative per
# op); 30 env steps and 40 updates carry that to at most RELATIVE_TOL of each leaf's scale.
RELATIVE_TOL = 1e-4


def _assert_close_to(actual: training.TrainState, expected: training.TrainState, what: str):
    """Integer leaves (counters, keys, buffer slots) equal; float leaves within RELATIVE_TOL of
    each leaf's scale (joint accelerations are ~1e3, params ~1e-1). Returns the worst error."""
    mine, theirs = _leaves(actual), _leaves(expected)
    assert mine.keys() == theirs.keys()
    worst = 0.0
    for path, want in theirs.items():
        if want.dtype.kind in "iub":
            np.testing.assert_array_equal(mine[path], want, err_msg=f"{what} {path}")
        elif want.size:
            scale = max(float(np.max(np.abs(want))), 1e-3)
            err = float(np.max(np.abs(mine[path] - want))) / scale
            worst = max(worst, err)
            assert err <= RELATIVE_TOL, f"{what} {path}: error {err:.1e} of its scale"
    return worst


TWO = dataclasses.replace(PLAIN, config=dataclasses.replace(PLAIN.config, seed=3, seeds=2))


@functools.cache
def _two_seeds(batched: bool) -> tuple[Callable, CountingJit]:
    """A 2-seed run's init and epoch as train.py's (`Trainer.make_seeds_epoch`: each seed held
    once it has finished the episodes target, an argument per seed), vmapped or one seed after
    the other: compiled once per mode for both seed-axis tests below."""
    over = functools.partial(training.over_seeds, seeds=2, batched=batched)
    init = jax.jit(over(TWO.init), compiler_options=FAST_COMPILE)
    hold = training.hold_finished(TWO.make_epoch(), TWO.config.num_envs)
    return init, CountingJit(over(hold), compiler_options=FAST_COMPILE)


def _targets(episodes: int) -> jax.Array:
    return jnp.full((2,), episodes, jnp.int32)


@pytest.mark.parametrize("batched", [True, False], ids=["vmap", "one-by-one"])
def test_seed_axis_agent_k_is_the_one_seed_run(plain, batched):
    assert TWO.seeds_batched  # a state learner; the frame learners run one by one
    init, epoch = _two_seeds(batched)
    state = init(training.seed_keys(TWO.config))
    for _ in range(3):  # the first epoch fills the buffer, the next two update
        state, metrics = epoch(state, _targets(TWO.config.episodes))
    assert metrics["episode/success_rate"].shape == (2,)
    np.testing.assert_array_equal(metrics["train/held"], [0.0, 0.0])

    for k, seed in enumerate((3, 4)):
        alone, _ = plain.run(plain.init(jax.random.key(seed)), epochs=3)
        assert int(alone.agent.step) > 0, "no update ran: the comparison would prove nothing"
        worst = _assert_close_to(training.select_seed(state, k), alone, f"seed {seed}")
        print(f"seed {seed}: largest error of any float leaf, relative to its scale, {worst:.1e}")


@pytest.mark.parametrize("batched", [True, False], ids=["vmap", "one-by-one"])
def test_a_seed_that_has_finished_its_episodes_is_held(batched):
    cfg = TWO.config
    init, epoch = _two_seeds(batched)
    state, _ = epoch(init(training.seed_keys(cfg)), _targets(cfg.episodes))
    # The buffer is full: the next epoch updates. Seed 3 has finished its episodes, seed 4 not.
    finished = state.stats.finished.at[0].set(cfg.episodes)
    state = state.replace(stats=state.stats.replace(finished=finished))

    after, metrics = epoch(state, _targets(cfg.episodes))
    np.testing.assert_array_equal(metrics["train/held"], [1.0, 0.0])
    # The target is an argument: another one holds neither seed, and compiles nothing new.
    free, more = epoch(state, _targets(cfg.episodes + 1))
    np.testing.assert_array_equal(more["train/held"], [0.0, 0.0])
    assert epoch.traces == 1
    before, held = _leaves(training.select_seed(state, 0)), _leaves(training.select_seed(after, 0))
    changed = [path for path in before if not _bitwise_equal(held[path], before[path])]
    assert not changed, f"the held seed's {changed} changed"
    for key in LOSS_KEYS:  # no steps: no means over them; the other seed's are real
        assert np.isnan(metrics[key][0]) and np.isfinite(metrics[key][1]), key
    assert int(metrics["episodes"][0]) == cfg.episodes
    # The other seed's epoch is the one it runs where neither is held.
    assert int(training.select_seed(after, 1).agent.step) > 0
    _assert_close_to(training.select_seed(after, 1), training.select_seed(free, 1), "seed 4")


def test_one_seed_state_is_the_plain_run_with_a_leading_axis(plain):
    # train.py always trains through `init_seeds`; one seed calls `init` itself, unbatched (a
    # program of its own, so its floats may round differently).
    init = jax.jit(PLAIN.init_seeds, compiler_options=FAST_COMPILE)
    stacked = init(training.seed_keys(PLAIN.config))
    assert jax.tree.leaves(stacked)[0].shape[0] == 1
    _assert_close_to(training.select_seed(stacked, 0), plain.init(jax.random.key(0)), "one seed")


# --- learning ------------------------------------------------------------------------------------


def _success_counts(state: training.TrainState) -> np.ndarray:
    return np.array([int(state.stats.successes), int(state.stats.finished)])


def test_tiny_run_learns_to_reach_beyond_random(separate):
    # Random baseline, same env and episode bookkeeping: with the main buffer emptied before each
    # epoch, it never holds min_replay_size transitions, so every action is uniform random.
    state = separate.init(jax.random.key(100))
    for _ in range(200):
        state = state.replace(buffer=jax.tree.map(jnp.zeros_like, state.buffer))
        state, metrics = separate.epoch(state)
        assert float(metrics["train/updating"]) == 0.0
    random_successes, random_episodes = _success_counts(state)
    random_rate = random_successes / random_episodes

    state, history = separate.run(separate.init(jax.random.key(0)), epochs=400)
    before = _success_counts(state)
    state, late = separate.run(state, epochs=200)
    successes, episodes = _success_counts(state) - before
    trained_rate = successes / episodes  # exploring policy, still updating: a lower bound

    _assert_finite_losses(history + late)
    assert late[-1]["train/updating"] == 1.0
    print(f"success: random {random_rate:.1%} of {random_episodes}, trained {trained_rate:.1%}")
    assert random_episodes >= 100 and episodes >= 100
    assert random_rate < 0.15, "the target box is too easy to tell learning from luck"
    assert trained_rate > random_rate + 0.25
    assert trained_rate > 0.4


# --- demo modes ----------------------------------------------------------------------------------


def _record_demos(compiled: Compiled, key: jax.Array):
    """A run's state once its demo phase is over (`DEMO_EPOCHS` epochs), and their metrics."""
    return compiled.run(compiled.init(key), epochs=DEMO_EPOCHS)


def test_the_epoch_records_the_expert_rollout_of_the_demo_key(separate):
    """The demo phase gives the demos that `expert.rollout` of all 16 demo envs at once gives
    (what the init recorded before; the same episodes, to float rounding: a batch of 4 envs
    rounds differently from one of 16), laid out as `add_trajectories` lays a rollout out; then
    the training envs start from the reset of a run without demos, and nothing else has moved."""
    key = jax.random.key(5)
    fresh = separate.init(key)
    fresh_key = jax.random.key_data(fresh.key)  # before the state is donated
    state, history = _record_demos(separate, key)

    assert [float(m["train/recording_demos"]) for m in history] == [1.0] * DEMO_EPOCHS
    assert all(float(m["train/updating"]) == 0.0 for m in history)
    np.testing.assert_array_equal(jax.random.key_data(state.key), fresh_key)
    assert int(state.env_steps) == int(state.stats.finished) == int(state.agent.step) == 0
    assert int(state.buffer.size) == 0
    assert int(state.demo_phase.step) == SEPARATE.demo_steps

    env_key, _, demo_key, _ = jax.random.split(key, 4)
    env, length = SEPARATE.make_env(), ENV_CONFIG.episode_length
    demo_envs = SEPARATE.config.demo_envs
    vec = SEPARATE.make_vec(demo_envs)
    rollout = functools.partial(expert.rollout, env, num_envs=demo_envs, num_steps=length, vec=vec)
    _, trajectory = jax.jit(rollout, compiler_options=FAST_COMPILE)(demo_key)
    steps = replay.steps_from_trajectory(trajectory, SEPARATE.pipeline.obs_keys)
    example = jax.tree.map(lambda x: x[0], state.demo_buffer.data)
    expected = replay.add_trajectories(replay.init(example, demo_envs * length), steps)
    assert (int(state.demo_buffer.ptr), int(state.demo_buffer.size)) == (0, 4 * length)
    worst = _assert_close_to(state.demo_buffer, expected, "demo buffer")
    print(f"demos: largest error of any float leaf, relative to its scale, {worst:.1e}")

    reset = jax.jit(SEPARATE.make_vec(4).reset, compiler_options=FAST_COMPILE)(env_key)
    _assert_close_to(state.env, reset, "training envs")


def test_separate_demo_mode_trains_and_keeps_demos_apart(separate):
    state, _ = _record_demos(separate, jax.random.key(5))
    assert state.demo_buffer is not None
    demos = jax.device_get(state.demo_buffer)
    assert int(replay.num_valid(state.demo_buffer)) > 0
    assert int(replay.num_valid(state.buffer)) == 0  # demos are not in the main buffer

    state, history = separate.run(state, epochs=4)

    _assert_finite_losses(history)
    assert history[0]["train/updating"] == 0.0 and history[-1]["train/updating"] == 1.0
    assert all(m["train/recording_demos"] == 0.0 for m in history)
    assert int(state.agent.step) > 0
    assert_trees_equal(state.demo_buffer, demos)  # sampled, never written by collection


def test_prefill_writes_the_demos_into_the_main_buffer(separate, prefill):
    key = jax.random.key(6)
    prefilled, _ = _record_demos(prefill, key)
    reference, _ = _record_demos(separate, key)  # same key: the same demos, in their own buffer

    assert prefilled.demo_buffer is None
    slots = reference.demo_buffer.max_steps
    assert slots == math.ceil(16 / 4) * ENV_CONFIG.episode_length
    assert int(prefilled.buffer.size) == int(prefilled.buffer.ptr) == slots
    # The main buffer's first slots are the demos, slot for slot.
    head = jax.tree.map(lambda x: x[:slots], prefilled.buffer.data)
    assert_trees_equal(head, reference.demo_buffer.data)
    valid = int(replay.num_valid(prefilled.buffer))
    assert 0 < valid <= PREFILL.config.demo_envs * (ENV_CONFIG.episode_length - 1)
    assert float(jnp.sum(prefilled.buffer.data["terminal"])) > 0  # the expert's successes
    # Enough to start SAC updates on the first step after the phase.
    assert valid >= SAC_CONFIG.min_replay_size
    state, history = prefill.run(prefilled, epochs=1)
    assert history[0]["train/updating"] == 1.0
    assert int(state.buffer.size) == slots + PREFILL.config.steps_per_epoch


@pytest.mark.parametrize("version", [runs.CONFIG_VERSION, 3])
def test_a_demo_run_restores_into_a_training_layout(separate, tmp_path, version):
    """A separate-demos run's checkpoint reads back into a one-device training layout (as
    `--resume` and `train.py eval` read it). Of version 3 (the demos recorded by the init: no
    `DemoPhase` saved) it reads back as the run it was, its demo phase over."""
    state, _ = _record_demos(separate, jax.random.key(7))
    saved = jax.tree.map(lambda x: x[None], state)  # the seed axis
    if version == 3:
        saved = saved.replace(demo_phase=None)
    directory = checkpoint.checkpoint_dir(tmp_path)
    with checkpoint.CheckpointSaver(directory) as saver:
        saver.save(1, saved, {"version": version})
    shapes = jax.eval_shape(SEPARATE.init_seeds, training.seed_keys(SEPARATE.config))
    mesh = sharding.make_mesh(1)
    layout = sharding.train_state_shardings(shapes, mesh, SEPARATE.config.num_envs, seed_axis=True)

    restored, step = runs.restore_run(directory, SEPARATE, {"version": version}, None, layout)

    assert step == 1
    assert jax.tree.structure(restored) == jax.tree.structure(shapes)
    if version == 3:
        assert_trees_equal(restored.replace(demo_phase=None), saved)
        assert int(restored.demo_phase.step[0]) == SEPARATE.demo_steps
        assert restored.demo_phase.keys.shape == state.demo_phase.keys[None].shape
    else:
        assert_trees_equal(restored, saved)


def test_prefill_demos_that_do_not_fit_the_buffer_are_refused():
    small = dataclasses.replace(
        PREFILL, sac_config=dataclasses.replace(SAC_CONFIG, buffer_size=100)
    )
    with pytest.raises(ValueError, match="raise --buffer-size"):
        jax.eval_shape(small.init, jax.random.key(0))  # 25 slots for 4 x 30 demo steps
