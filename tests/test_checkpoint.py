"""Checkpoint round trips (bitwise, typed keys, uint8 buffers), keep-N, and every error path."""

import asyncio
import gc
import json
import logging
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest
from flax import struct
from orbax.checkpoint._src import asyncio_utils

from mjx_reach import checkpoint
from mjx_reach.checkpoint import (
    CheckpointError,
    CheckpointSaver,
    abstract_state,
    latest_step,
    load_config,
    restore,
)

CONFIG = {
    "env": {"num_envs": 4, "image_size": [16, 16]},
    "sac": {"lr": 3e-4, "tau": 0.005, "auto_alpha": True, "target_entropy": None},
    "pipeline": "curl",
}


@struct.dataclass
class Inner:
    w: jax.Array
    count: jax.Array


@struct.dataclass
class TrainState:
    params: dict
    inner: Inner
    key: jax.Array  # typed key, threefry
    env_keys: jax.Array  # (N,) typed keys
    rbg_key: jax.Array  # typed key, another impl
    pixels: jax.Array  # (capacity, cams, H, W, 3) uint8 replay
    layers: tuple
    name: str = struct.field(pytree_node=False, default="sac")


def make_state(seed: int = 0) -> TrainState:
    rng = np.random.default_rng(seed)
    return TrainState(
        params={
            "dense": {"kernel": jnp.asarray(rng.normal(size=(8, 4)), jnp.float32)},
            "bf16": jnp.asarray(rng.normal(size=(3,)), jnp.bfloat16),
        },
        inner=Inner(w=jnp.asarray(rng.normal(size=(5,)), jnp.float32), count=jnp.int32(seed)),
        key=jax.random.key(seed),
        env_keys=jax.random.split(jax.random.key(seed + 1), 4),
        rbg_key=jax.random.key(seed, impl="rbg"),
        pixels=jnp.asarray(rng.integers(0, 256, (64, 2, 16, 16, 3)), jnp.uint8),
        layers=(jnp.arange(3, dtype=jnp.int32), jnp.full((2, 2), -1.5, jnp.float32)),
    )


def raw(x):
    """Leaf as (dtype name, bytes), typed keys as (key dtype, key data bytes)."""
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        return str(x.dtype), np.asarray(jax.random.key_data(x)).tobytes()
    return str(x.dtype), np.asarray(x).tobytes()


def assert_bitwise_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert x.shape == y.shape
        assert raw(x) == raw(y)


def save(directory: Path, steps, max_to_keep: int = 3, config=CONFIG) -> dict[int, TrainState]:
    states = {}
    with CheckpointSaver(directory, max_to_keep=max_to_keep) as saver:
        for step in steps:
            states[step] = make_state(step)
            saver.save(step, states[step], config)
    return states


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> tuple[Path, dict[int, TrainState]]:
    """Checkpoints at steps 10 and 20 (read-only for the tests that use it)."""
    directory = tmp_path_factory.mktemp("run") / "checkpoints"
    return directory, save(directory, [10, 20])


@pytest.mark.parametrize(
    "make_target",
    [
        lambda s: jax.tree.map(ocp.utils.to_shape_dtype_struct, s),
        abstract_state,
        lambda s: jax.eval_shape(lambda: s),
    ],
    ids=["ocp_to_shape_dtype_struct", "abstract_state", "eval_shape"],
)
def test_round_trip_is_bitwise_exact(saved, make_target):
    directory, states = saved
    state, config, step = restore(directory, make_target(make_state(99)))
    assert step == 20
    assert isinstance(state, TrainState) and isinstance(state.inner, Inner)
    assert isinstance(state.layers, tuple)
    assert state.key.dtype == jax.random.key(0).dtype
    assert state.rbg_key.dtype == jax.random.key(0, impl="rbg").dtype
    assert state.pixels.dtype == jnp.uint8
    assert_bitwise_equal(state, states[20])
    assert config == CONFIG
    # The restored keys are usable and give the same stream.
    assert raw(jax.random.split(state.key)) == raw(jax.random.split(states[20].key))


def test_restore_older_step_and_load_config(saved):
    directory, states = saved
    state, _, step = restore(directory, abstract_state(make_state()), step=10)
    assert step == 10
    assert_bitwise_equal(state, states[10])
    assert load_config(directory) == CONFIG
    assert load_config(directory, step=10) == CONFIG
    assert latest_step(directory) == 20
    # Only a failed read's path is kept (to drop its leftover reports): not those that succeeded.
    assert not any(str(directory) in read for read in checkpoint._ABORTED_READ_LOG_FILTER.read)


def test_keep_n_and_latest_step(tmp_path):
    directory = tmp_path / "checkpoints"
    assert latest_step(directory) is None
    states = save(directory, [1, 2, 3, 4], max_to_keep=2)
    assert latest_step(directory) == 4
    assert sorted(int(p.name) for p in directory.iterdir() if p.name.isdigit()) == [3, 4]
    state, _, _ = restore(directory, abstract_state(make_state()), step=3)
    assert_bitwise_equal(state, states[3])
    with pytest.raises(CheckpointError, match=r"step 1 .*holds steps \[3, 4\]"):
        restore(directory, abstract_state(make_state()), step=1)


def test_save_not_newer_than_latest_raises(tmp_path):
    directory = tmp_path / "checkpoints"
    save(directory, [5])
    with CheckpointSaver(directory) as saver, pytest.raises(CheckpointError, match="step 5"):
        saver.save(5, make_state(), CONFIG)


def test_state_may_be_donated_after_save(tmp_path):
    directory = tmp_path / "checkpoints"
    state, expected = make_state(3), make_state(3)
    with CheckpointSaver(directory) as saver:
        saver.save(1, state, CONFIG)
        for leaf in jax.tree.leaves(state):  # what donate_argnums does to the old carry
            leaf.delete()
        restored, _, _ = saver.restore(abstract_state(expected))
    assert_bitwise_equal(restored, expected)


def test_config_must_be_json(tmp_path):
    with CheckpointSaver(tmp_path / "checkpoints") as saver:
        with pytest.raises(CheckpointError, match="JSON"):
            saver.save(1, make_state(), {"lr": jnp.float32(1e-3)})
        with pytest.raises(CheckpointError, match="asdict"):
            saver.save(1, make_state(), ["not", "a", "dict"])


def test_missing_directory(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        restore(tmp_path / "nope", abstract_state(make_state()))
    with pytest.raises(CheckpointError, match="does not exist"):
        load_config(tmp_path / "nope")


def test_empty_directory_and_logdir_hint(tmp_path):
    (tmp_path / "checkpoints").mkdir()
    with pytest.raises(CheckpointError, match="holds no checkpoint") as info:
        restore(tmp_path, abstract_state(make_state()))
    assert "Did you mean" in str(info.value)
    # An interrupted save leaves only a temporary folder: still no checkpoint.
    (tmp_path / "checkpoints" / "7.orbax-checkpoint-tmp-123").mkdir()
    with pytest.raises(CheckpointError, match="unfinished saves"):
        load_config(tmp_path / "checkpoints")


def _data_files(step_dir: Path) -> list[Path]:
    """The array data files of a step: OCDBT data under state/d."""
    files = [p for p in (step_dir / "state" / "d").iterdir() if p.is_file()]
    assert files
    return files


def _delete_data(step_dir: Path) -> None:
    for p in _data_files(step_dir):
        p.unlink()


def _truncate_data(step_dir: Path) -> None:
    for p in _data_files(step_dir):
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _bad_config(step_dir: Path) -> None:
    (step_dir / "config" / "metadata").write_text('{"env": {"num_envs": 4,')


def _delete_config(step_dir: Path) -> None:
    (step_dir / "config" / "metadata").unlink()


# After a failed read, Orbax's async reader may be collected once its event loop is closed.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("damage", [_delete_data, _truncate_data, _bad_config, _delete_config])
def test_corrupt_checkpoint(tmp_path, damage):
    directory = tmp_path / "checkpoints"
    save(directory, [10, 20])
    damage(directory / "20")
    with pytest.raises(CheckpointError, match="corrupt or incomplete") as info:
        restore(directory, abstract_state(make_state()))
    message = str(info.value)
    assert str(directory / "20") in message and "step=10" in message
    if damage in (_bad_config, _delete_config):
        with pytest.raises(CheckpointError, match="corrupt or incomplete"):
            load_config(directory)
    # The older checkpoint is still fine.
    state, _, _ = restore(directory, abstract_state(make_state()), step=10)
    assert_bitwise_equal(state, make_state(10))


def _orbax_read_that_fails(*_, **__) -> None:
    """A read the way Orbax runs one (`asyncio_utils.run_sync`): its first failure closes the
    event loop while two other reads have failed too and a fourth has not started; the failing
    frames (held by the error's traceback) keep them."""

    async def fail() -> None:
        raise ValueError("DATA_LOSS")

    async def read() -> None:
        others = [asyncio.gather(fail(), fail())]
        await asyncio.sleep(0)  # the two fail
        # Scheduled as the loop stops (the failure's callback comes next): never started.
        asyncio.get_running_loop().call_soon(lambda: others.append(asyncio.ensure_future(fail())))
        raise ValueError("DATA_LOSS of the first read")

    asyncio_utils.run_sync(read())


def test_a_failed_read_leaves_nothing_that_prints_later(tmp_path, monkeypatch, caplog):
    """The one-line error is all: asyncio would log each unretrieved failure of the other reads
    and warn of the read never started, whenever they are collected (after the CLI's error)."""
    directory = tmp_path / "checkpoints"
    save(directory, [10])
    monkeypatch.setattr(ocp.CheckpointManager, "restore", _orbax_read_that_fails)
    with warnings.catch_warnings(record=True) as warned:
        warnings.simplefilter("always")
        with pytest.raises(CheckpointError, match="DATA_LOSS of the first read"):
            restore(directory, abstract_state(make_state()))
        gc.collect()
    assert [r.getMessage() for r in caplog.records if r.name == "asyncio"] == []
    assert [str(w.message) for w in warned] == []


def test_lost_key_metadata_is_rewrapped_from_target(tmp_path):
    """If Orbax's record of the key impl is lost, a key-typed target still gets typed keys."""
    directory = tmp_path / "checkpoints"
    states = save(directory, [1])
    for p in (directory / "1" / "state" / "array_metadatas").iterdir():
        p.unlink()
    state, _, _ = restore(directory, abstract_state(make_state()))
    assert_bitwise_equal(state, states[1])


@pytest.mark.parametrize(
    "change, expected",
    [
        (
            lambda s: s.replace(pixels=jnp.zeros((32, 2, 16, 16, 3), jnp.uint8)),
            r"pixels: checkpoint uint8\[64, 2, 16, 16, 3\] vs target uint8\[32, 2, 16, 16, 3\]",
        ),
        (
            lambda s: s.replace(inner=s.inner.replace(w=s.inner.w.astype(jnp.float16))),
            r"inner\.w: checkpoint float32\[5\] vs target float16\[5\]",
        ),
        (
            lambda s: s.replace(params={**s.params, "extra": jnp.zeros(2)}),
            r"in the target but not the checkpoint: \[params\.extra\]",
        ),
        (
            lambda s: s.replace(params={"bf16": s.params["bf16"]}),
            r"in the checkpoint but not the target: \[params\.dense\.kernel\]",
        ),
        (
            lambda s: s.replace(key=jax.random.key(0, impl="rbg")),
            r"key: checkpoint uint32\[2\] vs target uint32\[4\]",
        ),
    ],
    ids=["shape", "dtype", "missing", "extra", "key_impl"],
)
def test_mismatched_target(saved, change, expected):
    directory, _ = saved
    with pytest.raises(CheckpointError, match=expected) as info:
        restore(directory, abstract_state(change(make_state())))
    assert "load_config" in str(info.value)


def test_config_file_is_plain_json(saved):
    directory, _ = saved
    assert json.loads((directory / "20" / "config" / "metadata").read_text()) == CONFIG


def test_zero_size_leaves_round_trip(tmp_path):
    # MJX Data holds zero-size arrays (e.g. `act` without activations); Orbax refuses to save them.
    state = {"a": jnp.arange(3.0), "empty": jnp.zeros((0,)), "nested": {"z": jnp.zeros((4, 0))}}
    with CheckpointSaver(tmp_path) as saver:
        saver.save(1, state, {})
    restored, _, _ = restore(tmp_path, abstract_state(state))
    assert restored["empty"].shape == (0,) and restored["nested"]["z"].shape == (4, 0)
    np.testing.assert_array_equal(restored["a"], state["a"])


def test_asyncio_reports_of_a_failed_orbax_read_are_dropped_and_others_kept(caplog):
    """asyncio reports a failed task when it is collected, which Orbax's other reads may be
    while the first failure unwinds: those reports go, any other task's stay."""

    async def async_deserialize():  # named as Orbax's read coroutine
        raise ValueError("DATA_LOSS")

    async def other():
        raise ValueError("a real bug")

    failed = "/runs/x/checkpoints/5"  # a checkpoint being read (`restore` records it first)

    async def wrapped_read():  # asyncio names such a task after its wrapper, not Orbax's read
        raise ValueError(f'OUT_OF_RANGE: reading "{failed}/state/d/0"')

    asyncio_logger = logging.getLogger("asyncio")
    asyncio_logger.addFilter(checkpoint._ABORTED_READ_LOG_FILTER)
    checkpoint._ABORTED_READ_LOG_FILTER.read.add(failed)
    try:
        loop = asyncio.new_event_loop()
        tasks = [
            loop.create_task(async_deserialize()),
            loop.create_task(other()),
            loop.create_task(wrapped_read()),
        ]
        # A bare future with a read's error (what TensorStore's reads resolve to), and another.
        for error in (f'OUT_OF_RANGE: reading "{failed}/state/d/1"', "another bug"):
            future = loop.create_future()
            future.set_exception(ValueError(error))
            tasks.append(future)
        loop.run_until_complete(asyncio.sleep(0))
        loop.close()
        with caplog.at_level(logging.ERROR, logger="asyncio"):
            del tasks, future
            gc.collect()
    finally:
        asyncio_logger.removeFilter(checkpoint._ABORTED_READ_LOG_FILTER)
        checkpoint._ABORTED_READ_LOG_FILTER.read.discard(failed)
    reports = [r.getMessage() for r in caplog.records if r.name == "asyncio"]
    assert len(reports) == 2, reports
    assert "other()" in reports[0] and "Future exception" in reports[1], reports
    assert "another bug" in caplog.records[-1].getMessage() + str(caplog.records[-1].exc_info)
