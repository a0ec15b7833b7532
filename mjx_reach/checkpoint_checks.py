"""What a checkpoint must match, and how its failures read: `CheckpointError`, the comparison of
a stored tree's shapes and dtypes with the restore target (Orbax would cast silently), and the
messages for corrupt checkpoints, bad steps and configs that are not JSON.

The checks under `checkpoint.py`'s save and restore; pure Python over pytrees and Orbax's metadata,
no I/O of its own.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

_MAX_LISTED = 8


class CheckpointError(RuntimeError):
    """A checkpoint cannot be saved, found or restored; the message says why and how to fix it."""


def corrupt(path: Path, step: int, steps: list[int], what: str, e: Exception) -> CheckpointError:
    """The error for checkpoint `step` in `path` whose `what` failed to read with `e`, naming the
    newest older step of `steps` to fall back to."""
    older = [s for s in steps if s < step]
    fallback = ""
    if older:  # eval and export read an older step without deleting anything
        last = older[-1]
        fallback = f", step {last} (eval and export take --step {last}; step={last} in code)"
    return CheckpointError(
        f"Checkpoint {path / str(step)} is corrupt or incomplete: reading {what} failed "
        f"({describe(e)}). Fix: delete {path / str(step)} to go back to the previous "
        f"checkpoint{fallback}, or retrain."
    )


def check_against_metadata(
    manager: ocp.CheckpointManager, path: Path, step: int, target: Any
) -> None:
    """Compare the stored tree with the target before reading data (Orbax would cast dtypes)."""
    try:
        stored = manager.item_metadata(step)["state"].tree
        stored_leaves = _flat(stored)
    except Exception:
        return  # unreadable metadata: let the restore itself report the corruption
    target_leaves = {k: _storage_spec(v) for k, v in _flat(target).items()}
    stored_leaves = {k: _spec(v) for k, v in stored_leaves.items()}
    _raise_if_differ(path, step, stored_leaves, target_leaves)


def check_restored(path: Path, step: int, target: Any, state: Any) -> None:
    """Raise if the restored `state` differs from `target` in tree, shapes or dtypes."""
    target_leaves = {k: _storage_spec(v) for k, v in _flat(target).items()}
    state_leaves = {k: _storage_spec(v) for k, v in _flat(state).items()}
    _raise_if_differ(path, step, state_leaves, target_leaves)


def _raise_if_differ(path: Path, step: int, stored: dict, target: dict) -> None:
    missing = sorted(k for k in target if k not in stored)
    extra = sorted(k for k in stored if k not in target)
    differ = sorted(
        f"{k}: checkpoint {_fmt(stored[k])} vs target {_fmt(target[k])}"
        for k in target
        if k in stored and None not in (stored[k], target[k]) and stored[k] != target[k]
    )
    if not (missing or extra or differ):
        return
    parts = []
    if missing:
        parts.append(f"in the target but not the checkpoint: {listing(missing)}")
    if extra:
        parts.append(f"in the checkpoint but not the target: {listing(extra)}")
    if differ:
        parts.append(f"shape/dtype differ: {listing(differ)}")
    raise CheckpointError(
        f"Checkpoint {path / str(step)} does not match the abstract target; "
        + "; ".join(parts)
        + ". Fix: use the mjx_reach version that saved it, or start a new run; in code, build "
        "the abstract state from the config saved with it (load_config(directory, step))."
    )


def _flat(tree: Any) -> dict[str, Any]:
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {".".join(_key_name(k) for k in keys): leaf for keys, leaf in leaves}


def _key_name(key: Any) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(key, attr):
            return str(getattr(key, attr))
    return str(key)


def _spec(leaf: Any) -> tuple[tuple[int, ...], str] | None:
    """(shape, dtype) of a stored leaf's metadata, None when it has none."""
    shape, dtype = getattr(leaf, "shape", None), getattr(leaf, "dtype", None)
    if shape is None or dtype is None:
        return None
    return tuple(int(d) for d in shape), str(np.dtype(dtype))


def _storage_spec(leaf: Any) -> tuple[tuple[int, ...], str] | None:
    """(shape, dtype) a leaf is stored as: typed keys as their uint32 key data."""
    dtype = getattr(leaf, "dtype", None)
    if is_key_dtype(dtype):
        data = jax.eval_shape(jax.random.key_data, jax.ShapeDtypeStruct(leaf.shape, dtype))
        return tuple(data.shape), str(data.dtype)
    if dtype is None or getattr(leaf, "shape", None) is None:
        return None
    return tuple(int(d) for d in leaf.shape), str(np.dtype(dtype))


def _fmt(spec: tuple[tuple[int, ...], str] | None) -> str:
    return "?" if spec is None else f"{spec[1]}{list(spec[0])}"


def is_key_dtype(dtype: Any) -> bool:
    """Whether `dtype` is a typed PRNG key's (`jax.random.key`)."""
    return dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)


def as_step(step: Any) -> int:
    """`step` as a checkpoint step (a non-negative int), or a CheckpointError."""
    value = int(step)
    if value != step or value < 0:
        raise CheckpointError(f"A checkpoint step must be a non-negative integer, got {step!r}.")
    return value


def check_json(config: Mapping[str, Any]) -> dict[str, Any]:
    """`config` as the dict a save writes, or a CheckpointError if it is not JSON."""
    if not isinstance(config, Mapping):
        raise CheckpointError(
            f"The config must be a dict, got {type(config).__name__}. Fix: pass "
            "dataclasses.asdict(cfg)."
        )
    try:
        json.dumps(config)
    except (TypeError, ValueError) as e:
        raise CheckpointError(
            f"The config is not JSON-serialisable ({e}). Fix: pass plain numbers, strings, bools, "
            "None, lists and dicts (dataclasses.asdict(cfg); convert arrays with .tolist())."
        ) from e
    return dict(config)


def listing(items: list[str]) -> str:
    """`[a, b, ...]` of at most 8 items and how many more: for the messages here and in
    `run_dir.py`."""
    shown = ", ".join(items[:_MAX_LISTED])
    more = f" and {len(items) - _MAX_LISTED} more" if len(items) > _MAX_LISTED else ""
    return f"[{shown}{more}]"


def describe(e: BaseException) -> str:
    """`e` on one line of at most 300 characters, for the messages."""
    text = " ".join(str(e).split())
    if len(text) > 300:
        text = text[:300] + "..."
    return f"{type(e).__name__}: {text}"
