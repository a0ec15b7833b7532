"""Checkpoints of the training state with their config, over Orbax's `CheckpointManager`.

A shell helper (it does I/O). One checkpoint is one training step's state pytree (nested
`flax.struct` dataclasses, dicts, lists of jax/numpy arrays: params, optimiser states, typed PRNG
keys, large uint8 replay buffers) saved with the run's config as JSON beside it, so that eval can
read the config first, build an abstract state from it, then restore into that.

The checkpoints of a run live in `checkpoint_dir(logdir)`; the rest of the run directory (its
layout, and when it may be cleared or continued) is `run_dir.py`'s, and the checks a restore
makes and the errors it raises are `checkpoint_checks.py`'s. Inside it::

    checkpoints/
      <step>/                one checkpoint, e.g. checkpoints/20000/
        state/               the pytree (Orbax StandardSave: OCDBT/zarr, zstd-compressed)
        config/metadata      the config dict as JSON (Orbax JsonSave)
      <step>.orbax-checkpoint-tmp-*   a save in progress or interrupted: ignored

Notes on Orbax 0.12.8 that this module relies on or guards against:

- Typed PRNG key arrays (`jax.random.key`, any impl) are saved natively: Orbax writes their
  `key_data` and records the impl, and restores a typed key even into a
  `ocp.utils.to_shape_dtype_struct` target (which itself shows a key as `uint32 (..., 2)`). If that
  record is lost but the target says "key" (`abstract_state` keeps key dtypes), the raw `uint32`
  data is wrapped back with the target's impl here.
- Orbax casts silently when the target's dtype differs from the stored one, and silently skips a
  save whose step is not newer than the latest; both are errors here (`CheckpointError`).
- Saves are asynchronous: `save` returns once the arrays are copied to host memory (so donating
  the state's buffers right after is safe; the host copy needs RAM the size of the state), and
  the write finishes in a background thread. Call `wait_until_finished()` (or `close()`, or use
  the saver as a context manager) before restoring from the same directory and before exiting.
"""

from __future__ import annotations

import asyncio
import dataclasses
import gc
import inspect
import logging
import math
import os
import shutil
import sys
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp

from mjx_reach.checkpoint_checks import (
    CheckpointError,
    as_step,
    check_against_metadata,
    check_json,
    check_restored,
    corrupt,
    describe,
    is_key_dtype,
    listing,
)

T = TypeVar("T")
PathLike = str | os.PathLike

CHECKPOINT_SUBDIR = "checkpoints"


def checkpoint_dir(logdir: PathLike) -> Path:
    """The checkpoint directory of a run: `<logdir>/checkpoints`."""
    return Path(logdir) / CHECKPOINT_SUBDIR


def abstract_state(state: T) -> T:
    """The abstract target to restore `state`'s structure into: `ShapeDtypeStruct` leaves.

    Like `jax.tree.map(ocp.utils.to_shape_dtype_struct, state)` (which `restore` accepts too), but
    typed PRNG keys keep their key dtype, so the restored keys' impl is checked against it.
    """

    def leaf(x: Any) -> Any:
        if is_key_dtype(getattr(x, "dtype", None)):
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None))
        return ocp.utils.to_shape_dtype_struct(x)

    return jax.tree.map(leaf, state)


class CheckpointSaver:
    """Keeps the last `max_to_keep` checkpoints of a run in `directory`, saved asynchronously.

    Use it as a context manager (or call `close()`), so that the last save is finished on exit::

        with CheckpointSaver(checkpoint_dir(logdir), max_to_keep=3) as saver:
            for ...:
                saver.save(step, train_state, dataclasses.asdict(cfg))

    Args:
        directory: the checkpoint directory (`checkpoint_dir(logdir)`); created if missing.
        max_to_keep: how many of the newest checkpoints to keep; older ones are deleted.
        async_save: write in a background thread (default); False blocks in `save`.
    """

    def __init__(self, directory: PathLike, max_to_keep: int = 3, *, async_save: bool = True):
        if max_to_keep < 1:
            raise ValueError(f"max_to_keep must be >= 1, got {max_to_keep}")
        self.directory = Path(directory).absolute()
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep,
            create=True,
            enable_async_checkpointing=async_save,
        )
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def save(self, step: int, state: Any, config: Mapping[str, Any]) -> None:
        """Start saving `state` and `config` as checkpoint `step` (returns before it is written).

        Args:
            step: the training step; must be newer than every checkpoint already in the directory.
            state: the training-state pytree. Its buffers may be donated once this returns.
            config: a JSON-serialisable dict (e.g. `dataclasses.asdict(cfg)`); tuples come back
                as lists.

        Raises:
            CheckpointError: the config is not JSON, the step is not newer than the latest
                checkpoint, or a previous asynchronous save failed.
        """
        step = as_step(step)
        config = check_json(config)
        latest = self._manager.latest_step()
        if latest is not None and step <= latest:
            raise CheckpointError(
                f"Not saving step {step} in {self.directory}: it already holds a checkpoint at "
                f"step {latest}, and Orbax would skip this save silently. Fix: save only steps "
                "after the one you resumed from, or start a new run (run_dir.prepare_run_dir "
                "with overwrite=True)."
            )
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(_drop_empty(state)), config=ocp.args.JsonSave(config)
        )
        try:
            saved = self._manager.save(step, args=args)
        except Exception as e:
            raise CheckpointError(
                f"Saving step {step} in {self.directory} failed ({describe(e)}). Fix: check the "
                f"disk (space, permissions) and that the state holds only arrays."
            ) from e
        if not saved:
            raise CheckpointError(f"Orbax declined to save step {step} in {self.directory}.")

    def wait_until_finished(self) -> None:
        """Block until the pending save is on disk; raises CheckpointError if it failed."""
        try:
            self._manager.wait_until_finished()
        except Exception as e:
            raise CheckpointError(
                f"An asynchronous save in {self.directory} failed ({describe(e)}). Fix: check the "
                f"disk (space, permissions); the last complete checkpoint is still usable."
            ) from e

    def latest_step(self) -> int | None:
        """The newest finished (or pending) checkpoint's step, None if there is none."""
        return self._manager.latest_step()

    def restore(self, abstract: T, step: int | None = None) -> tuple[T, dict[str, Any], int]:
        """`restore(self.directory, abstract, step)` after waiting for the pending save."""
        self.wait_until_finished()
        return restore(self.directory, abstract, step)

    def close(self) -> None:
        """Wait for the pending save, then release Orbax's threads."""
        try:
            self.wait_until_finished()
        finally:
            self._manager.close()

    def __enter__(self) -> CheckpointSaver:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def config_from_json(cls: type[T], values: Mapping[str, Any]) -> T:
    """The frozen dataclass `cls` of its saved JSON dict `values`: lists back to tuples, nested
    dataclass fields read the same way, missing fields at their defaults (what runs saved
    before a field existed used).

    Raises:
        CheckpointError: `values` names fields `cls` does not have (saved by another version).
    """
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = set(values) - fields
    if unknown:
        raise CheckpointError(f"unknown {cls.__name__} fields {sorted(unknown)}")
    hints = typing.get_type_hints(cls)

    def read(name: str, value: Any) -> Any:
        if dataclasses.is_dataclass(hints[name]) and isinstance(value, Mapping):
            return config_from_json(hints[name], value)
        return _tuples(value)

    return cls(**{k: read(k, v) for k, v in values.items()})


def _tuples(x: Any) -> Any:
    return tuple(_tuples(v) for v in x) if isinstance(x, list | tuple) else x


def latest_step(directory: PathLike) -> int | None:
    """The newest complete checkpoint's step in `directory`; None if none or no such directory."""
    path = Path(directory)
    if not path.is_dir():
        return None
    manager = _reader(path)
    try:
        return manager.latest_step()
    finally:
        manager.close()


def remove_unfinished_saves(directory: PathLike) -> list[Path]:
    """Delete the temporary folders of saves that never finished (a run killed while saving
    leaves `<step>.orbax-checkpoint-tmp-*`, which no restore reads): only what Orbax itself
    names temporary, nothing else. Returns what was deleted (none: no such directory)."""
    path = Path(directory).absolute()
    if not path.is_dir():
        return []
    unfinished = [path / name for name in sorted(ocp.path.step.tmp_checkpoints(path))]
    for folder in unfinished:
        shutil.rmtree(folder)
    return unfinished


def load_config(directory: PathLike, step: int | None = None) -> dict[str, Any]:
    """Only the config dict saved with checkpoint `step` (default: the latest).

    Raises:
        CheckpointError: no such directory or checkpoint, or the config is missing or not JSON.
    """
    path, step = _find_step(directory, step)
    manager = _reader(path)
    try:
        restored = manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))
        config = restored.config
    except Exception as e:
        raise corrupt(path, step, manager.all_steps(), "its config", e) from e
    finally:
        manager.close()
    if not isinstance(config, dict):
        raise corrupt(path, step, [], "its config", TypeError(f"a {type(config).__name__}"))
    return config


def restore(
    directory: PathLike, abstract: T, step: int | None = None
) -> tuple[T, dict[str, Any], int]:
    """Restore checkpoint `step` (default: the latest) into the structure of `abstract`.

    Args:
        directory: the checkpoint directory (`checkpoint_dir(logdir)`).
        abstract: the target: the state pytree with `jax.ShapeDtypeStruct` leaves, from
            `abstract_state(state)`, `jax.tree.map(ocp.utils.to_shape_dtype_struct, state)` or
            `jax.eval_shape(init_fn, ...)`. Leaves without a sharding go to the default device.
        step: which checkpoint; None for the latest.

    Returns:
        `(state, config, step)`: the state, bitwise equal to what was saved, in `abstract`'s
        pytree types; the config dict; the step restored.

    Raises:
        CheckpointError: no such directory or checkpoint; the checkpoint's tree, shapes or dtypes
            differ from `abstract` (the message lists them); the checkpoint is corrupt or partial.
    """
    path, step = _find_step(directory, step)
    full_target = jax.tree.map(_with_sharding, abstract)
    target = _drop_empty(full_target)
    manager = _reader(path)
    try:
        check_against_metadata(manager, path, step, target)
        args = ocp.args.Composite(
            state=ocp.args.StandardRestore(target), config=ocp.args.JsonRestore()
        )
        # Recorded before the read: its other reads can be reported while its failure unwinds.
        read = str(path / str(step))
        _ABORTED_READ_LOG_FILTER.read.add(read)
        try:
            restored = manager.restore(step, args=args)
        except Exception as e:
            _retire_dead_loop_leftovers()
            raise corrupt(path, step, manager.all_steps(), "it", e) from e
        else:  # a read that succeeded leaves no reports behind
            _ABORTED_READ_LOG_FILTER.read.discard(read)
    finally:
        manager.close()
    state = _fill_empty(full_target, jax.tree.map(_rewrap_key, target, restored.state))
    check_restored(path, step, full_target, state)
    config = restored.config
    if not isinstance(config, dict):
        raise corrupt(path, step, [], "its config", TypeError(f"a {type(config).__name__}"))
    return state, config, step


# --- helpers -------------------------------------------------------------------------------------


class _ReadOnlyNoticeFilter(logging.Filter):
    """Drops Orbax's warning that a manager is read-only: every read here opens one on purpose."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Given directory is read only")


_READ_ONLY_FILTER = _ReadOnlyNoticeFilter()


class _AbortedReadLogFilter(logging.Filter):
    """Drops asyncio's "never retrieved" / "destroyed but pending" reports of a failed Orbax
    read's other reads, collected before `_retire_dead_loop_leftovers` can mark them (during the
    read's own unwinding): their error is the one the CheckpointError reports. A read is known by
    its coroutine's name or, for tasks asyncio names after its own wrappers (`_wrap_awaitable`
    around a TensorStore future) and for the bare futures such reads await (no coroutine to
    name), by an error naming a checkpoint whose read is under way or failed (`read`: recorded
    before the read starts, since the reports can come before its error is raised, and dropped
    once it succeeds)."""

    def __init__(self) -> None:
        super().__init__()
        self.read: set[str] = set()

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        leftover = message.startswith(
            (
                "Task exception was never retrieved",
                "Future exception was never retrieved",
                "Task was destroyed but it is pending",
            )
        )
        if not leftover:
            return True
        if any(name in message for name in _ORBAX_READS):
            return False
        error = str(record.exc_info[1]) if record.exc_info else ""
        return not any(path in error for path in self.read)


_ORBAX_READS = ("async_deserialize", "_read_array_index_and_device_put")
"""Orbax's read coroutines, as asyncio names them in those reports."""
_ABORTED_READ_LOG_FILTER = _AbortedReadLogFilter()


def _is_aborted_read_leftover(unraisable: Any) -> bool:
    """What a failed Orbax read leaves behind in `sys.unraisablehook`, after the read itself has
    raised (and been reported as one CheckpointError): the callbacks of its TensorStore reads
    finding the asyncio loop closed, and its read coroutines dropped with their error."""
    exc, obj = unraisable.exc_value, unraisable.object
    if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
        return True
    return getattr(obj, "__qualname__", None) == "_read_array_index_and_device_put"


def _retire_dead_loop_leftovers() -> None:
    """Mark what a failed Orbax read left on its closed event loop as handled, so that Python
    does not print it when collected (tens of lines after the one-line error, at random).

    Orbax runs a restore's reads as asyncio tasks on a loop of its own and closes that loop once
    the first read fails, without cancelling the others (`asyncio_utils.run_sync`). When
    collected, the other reads, failed with the same error, would log "Task exception was never
    retrieved", and reads not yet started "Task was destroyed but it is pending!" and "coroutine
    ... was never awaited"; which of them there are depends on the threads' timing. A closed loop
    runs nothing again, so all of them exist when the read raises.
    """
    for obj in gc.get_objects():
        if not isinstance(obj, asyncio.Future) or not obj.get_loop().is_closed():
            continue
        if obj.done():
            if not obj.cancelled():
                obj.exception()  # retrieved: its error is the one already reported
        elif isinstance(obj, asyncio.Task):
            obj._log_destroy_pending = False  # as asyncio does for tasks it leaves pending
            coro = obj.get_coro()
            if (
                inspect.iscoroutine(coro)
                and inspect.getcoroutinestate(coro) == inspect.CORO_CREATED
            ):
                coro.close()


def _drop_aborted_read_leftovers() -> None:
    """Install (once per hook in place) an unraisable hook that drops those leftovers, which
    would print dozens of tracebacks after the one-line error, and passes on everything else."""
    previous = sys.unraisablehook
    if getattr(previous, "_drops_aborted_reads", False):
        return

    def hook(unraisable: Any) -> None:
        if not _is_aborted_read_leftover(unraisable):
            previous(unraisable)

    hook._drops_aborted_reads = True  # type: ignore[attr-defined]
    sys.unraisablehook = hook


def _reader(path: Path) -> ocp.CheckpointManager:
    absl_logger = logging.getLogger("absl")
    if _READ_ONLY_FILTER not in absl_logger.filters:
        absl_logger.addFilter(_READ_ONLY_FILTER)
    _drop_aborted_read_leftovers()
    asyncio_logger = logging.getLogger("asyncio")
    if _ABORTED_READ_LOG_FILTER not in asyncio_logger.filters:
        asyncio_logger.addFilter(_ABORTED_READ_LOG_FILTER)
    # save_interval_steps=0: what read_only sets anyway, but Orbax warns when it has to.
    options = ocp.CheckpointManagerOptions(create=False, read_only=True, save_interval_steps=0)
    # Handlers named up front, so that `item_metadata` can read the state's tree before restoring.
    handlers = {"state": ocp.StandardCheckpointHandler(), "config": ocp.JsonCheckpointHandler()}
    return ocp.CheckpointManager(path.absolute(), options=options, item_handlers=handlers)


def _find_step(directory: PathLike, step: int | None) -> tuple[Path, int]:
    """The existing checkpoint directory and step to read, or a CheckpointError saying why not."""
    path = Path(directory).absolute()
    if not path.is_dir():
        raise CheckpointError(
            f"Checkpoint directory {path} does not exist. Fix: pass the run directory of a run "
            f"that has saved at least once (train.py's --checkpoint takes it or its "
            f"{CHECKPOINT_SUBDIR}/ folder; in code, checkpoint_dir(logdir))."
        )
    manager = _reader(path)
    try:
        steps = sorted(manager.all_steps())
    finally:
        manager.close()
    if not steps:
        hint = ""
        if (path / CHECKPOINT_SUBDIR).is_dir():
            hint = f" Did you mean its {CHECKPOINT_SUBDIR}/ folder, {path / CHECKPOINT_SUBDIR}?"
        partial = [p.name for p in path.iterdir() if "tmp" in p.name]
        if partial:
            hint += f" Only unfinished saves were found: {listing(partial)}."
        raise CheckpointError(
            f"Checkpoint directory {path} holds no checkpoint (no finished <step>/ folder).{hint} "
            "Fix: train until the first save, or point at another run."
        )
    if step is None:
        return path, steps[-1]
    step = as_step(step)
    if step not in steps:
        raise CheckpointError(
            f"No checkpoint for step {step} in {path}; it holds steps {steps}. Fix: pass one of "
            "them as --step (step=...), or leave --step out (step=None) for the latest."
        )
    return path, step


def _is_empty(leaf: Any) -> bool:
    return hasattr(leaf, "shape") and math.prod(leaf.shape) == 0


def _drop_empty(tree: T) -> T:
    """Zero-size leaves (e.g. an MJX `Data`'s `act` for a model without activations) as None:
    Orbax refuses to save them, and they carry nothing but their shape, which the target has."""
    return jax.tree.map(lambda x: None if _is_empty(x) else x, tree)


def _fill_empty(target: T, restored: Any) -> T:
    """`restored` (from a `_drop_empty` target) with the zero-size leaves of `target` put back."""
    leaves, treedef = jax.tree.flatten(target)
    kept = iter(jax.tree.leaves(restored))
    # On the target's device, like the restored leaves: a mix would make jit compile twice.
    filled = [
        jnp.zeros(x.shape, x.dtype, device=getattr(x, "sharding", None))
        if _is_empty(x)
        else next(kept)
        for x in leaves
    ]
    return jax.tree.unflatten(treedef, filled)


def _with_sharding(leaf: Any) -> Any:
    """Give sharding-less abstract leaves the default device (Orbax would use the saved one)."""
    if isinstance(leaf, jax.ShapeDtypeStruct) and leaf.sharding is None:
        device = jax.local_devices()[0]
        sharding = jax.sharding.SingleDeviceSharding(device)
        return jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=sharding)
    return leaf


def _rewrap_key(target: Any, value: Any) -> Any:
    """Restored raw key data where the target asks for a typed key: wrap it with its impl."""
    dtype = getattr(target, "dtype", None)
    if is_key_dtype(dtype) and not is_key_dtype(getattr(value, "dtype", None)):
        return jax.random.wrap_key_data(value, dtype=dtype)
    return value
