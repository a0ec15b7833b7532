"""Data-parallel layout of a `TrainState` over several devices: one mesh axis, `envs`.

The envs are split across devices; the learner's params are replicated. With the layout fixed on
the jitted epoch's inputs and outputs (`train_state_shardings`), XLA's SPMD partitioner turns the
single-device epoch into a data-parallel one; `training.py` only takes the batch's sharding
(below), and the batched env (`vec_env.py`) takes `per_env_shard` for the one part XLA cannot
split by itself. This module knows a `TrainState` only by its fields (`env`, `buffer`,
`demo_buffer`), so it sits below `training.py` and `vec_env.py`:

- env states (every leaf `(E, ...)`, per-env reset keys included) are split along axis 0, so each
  device steps `E / num_devices` envs;
- replay (and demo) buffer `data` leaves `(T, E, ...)` are split along axis 1, so each device
  writes only its envs' columns and holds `1 / num_devices` of the frames;
- params, optimiser states, CURL's state, episode statistics, the global PRNG key, the buffer's
  `ptr`/`size` and the step counter are replicated.

The `(G, B)` SAC batch is a gather from the split buffer (the buffer itself never moves).
`Trainer.make_epoch(batch_sharding(mesh))` then splits every gradient step's B rows over the
devices: each runs the networks on `B / num_devices` rows and the compiler all-reduces the
gradients, so the replicated params stay identical. Without it, every device would run the
whole update (replicated compute; only env stepping, rendering and buffer memory shared). With
`jax_threefry_partitionable` (the default) random bits do not depend on the layout, so a run on
N devices matches one on a single device up to float reduction order.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

from mjx_reach import replay

T = TypeVar("T")
ENV_AXIS = "envs"
"""Mesh axis the envs are split over in a multi-device run."""


def make_mesh(num_devices: int | None = None, devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis `envs` over the first `num_devices` devices (default: all).

    Args:
        num_devices: how many devices to use; None for all of `devices`.
        devices: the devices to pick from; default `jax.devices()` (all processes' devices in a
            multi-host run).

    Raises:
        ValueError: `num_devices` is < 1 or more than there are, or, in a multi-host run, not
            all of them (every process must take part in the same program).
    """
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices) if num_devices is None else num_devices
    if not 1 <= n <= len(devices):
        raise ValueError(
            f"asked for {n} devices, but {len(devices)} are visible "
            f"({devices[0].platform}). Fix: pass --devices between 1 and {len(devices)}."
        )
    if jax.process_count() > 1 and n != len(devices):
        raise ValueError(
            f"a multi-host run ({jax.process_count()} processes) must use all {len(devices)} "
            f"devices, got --devices {n}. Fix: leave --devices out."
        )
    return jax.make_mesh((n,), (ENV_AXIS,), axis_types=(AxisType.Auto,), devices=devices[:n])


def check_divisible(num_envs: int, num_devices: int) -> None:
    """Raise a ValueError naming both numbers unless the envs split evenly over the devices."""
    _check_split(num_envs, num_devices, "TrainConfig.num_envs", "steps the same number of envs")


def check_batch_divisible(batch_size: int, num_devices: int) -> None:
    """Raise a ValueError naming both numbers unless the batch splits evenly over the devices."""
    _check_split(
        batch_size, num_devices, "SACConfig.batch_size", "takes the same share of each batch"
    )


def _check_split(count: int, num_devices: int, name: str, why: str) -> None:
    """`name`: the config field, e.g. `TrainConfig.num_envs` (train.py's flag is its last part)."""
    if count % num_devices:
        up = -(-count // num_devices) * num_devices
        flag = "--" + name.rpartition(".")[2].replace("_", "-")
        raise ValueError(
            f"{flag} {count} ({name}) is not divisible by the {num_devices} devices: every "
            f"device {why}. "
            f"Fix: pass {flag} {up} (a multiple of {num_devices}), or --devices a divisor of "
            f"{count}."
        )


def replicated(mesh: Mesh) -> NamedSharding:
    """Every device holds the whole array (params, scalars, metrics)."""
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """SAC's `(G, B, ...)` batches split along B: each device takes `B / num_devices` rows of
    every gradient step, and the compiled update all-reduces the gradients."""
    return NamedSharding(mesh, PartitionSpec(None, ENV_AXIS))


def train_state_shardings(state: T, mesh: Mesh, num_envs: int, seed_axis: bool = False) -> T:
    """The layout of a `training.TrainState` on `mesh`: its pytree of `NamedSharding` leaves.

    For `jax.jit(..., in_shardings=(s,), out_shardings=(s, replicated(mesh)))` of the epoch,
    `out_shardings=s` of `Trainer.init`, `device_put` and checkpoint restore targets.

    Args:
        state: a live state or an abstract one (`jax.eval_shape(trainer.init, key)`).
        mesh: from `make_mesh`, with axis `envs`.
        num_envs: the run's env count (`TrainConfig.num_envs`): every env-state leaf has it as
            axis 0, every buffer `data` leaf as axis 1.
        seed_axis: the state has a leading seed axis (`Trainer.init_seeds`), which stays whole:
            the env and buffer axes are then one further in.

    Raises:
        ValueError: `num_envs` does not split over the mesh's devices, or a leaf that should be
            per env does not have `num_envs` on its env axis.
    """
    check_divisible(num_envs, mesh.shape[ENV_AXIS])
    full = replicated(mesh)
    lead = int(seed_axis)

    def split(axis: int, where: str):
        axis += lead
        spec = NamedSharding(mesh, PartitionSpec(*([None] * axis), ENV_AXIS))

        def leaf(path: Any, x: Any) -> NamedSharding:
            shape = np.shape(x)
            if len(shape) <= axis or shape[axis] != num_envs:
                name = f"{where}{jax.tree_util.keystr(path)}"
                raise ValueError(
                    f"{name} has shape {shape}, but its axis {axis} should be the "
                    f"{num_envs} envs. Fix: pass the run's num_envs."
                )
            return spec

        return leaf

    def buffer_shardings(buffer: replay.ReplayBuffer | None, where: str):
        if buffer is None:
            return None
        data = jax.tree_util.tree_map_with_path(split(1, f"{where}.data"), buffer.data)
        return buffer.replace(data=data, ptr=full, size=full)

    shardings = jax.tree.map(lambda _: full, state)
    return shardings.replace(
        env=jax.tree_util.tree_map_with_path(split(0, "env"), state.env),
        buffer=buffer_shardings(state.buffer, "buffer"),
        demo_buffer=buffer_shardings(state.demo_buffer, "demo_buffer"),
    )


def with_shardings(abstract: T, shardings: T) -> T:
    """`abstract` (`jax.ShapeDtypeStruct` leaves) carrying `shardings`: a restore target.

    `checkpoint.restore(directory, with_shardings(abstract, s))` reads each leaf straight into
    its shards, whatever layout (device count) the checkpoint was saved from.
    """
    return jax.tree.map(
        lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shardings
    )


def per_env_shard(fn: Callable[[Any], Any]) -> Callable[[Any], Any]:
    """`fn` of a batch (every leaf's axis 0 is the envs), run by each device on its own envs
    when traced under a mesh (`jax.set_mesh`) that splits axis `envs`, else called as is.

    The compiler partitions plain JAX ops by itself, but not a custom call such as the Pallas
    renderer's Triton kernel: without this it would gather every env's poses onto every device
    and render the whole batch there.
    """

    def run(batch: Any) -> Any:
        mesh = jax.sharding.get_abstract_mesh()
        if mesh.empty or mesh.shape.get(ENV_AXIS, 1) == 1:
            return fn(batch)
        spec = jax.sharding.PartitionSpec(ENV_AXIS)
        return jax.shard_map(fn, in_specs=spec, out_specs=spec)(batch)

    return run
