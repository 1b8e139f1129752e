"""Device placement: a 1-D data mesh over every device, batches sharded along it, state
replicated (the layout of big_vision's ``sharding.py``, reduced to data parallelism)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from hdgt_jax.batch import Batch

# ----------------------------------------------------------------------------------------
# Placement on devices
# ----------------------------------------------------------------------------------------


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis "data" over ``devices`` (default: all devices of all processes)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), ("data",))


def shard_batch(batch: Batch, mesh: Mesh) -> Batch:
    """Places this process's part of a global batch on the mesh, split on the batch axis.

    Every leaf of ``batch`` holds this process's rows; the result is one global array per leaf
    (rows of all processes), sharded ``PartitionSpec("data")``.
    """
    local_devices = mesh.local_mesh.devices.size
    check_divisible(int(batch.scene_index.shape[0]), local_devices, "local devices")
    sharding = NamedSharding(mesh, PartitionSpec("data"))
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, x), batch)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Places a pytree of arrays (train state, parameters) fully replicated on the mesh.

    Built from a host copy on every process, so it also works when the mesh spans hosts
    (each process must pass the same values, e.g. an initialisation from the same key).
    """
    sharding = NamedSharding(mesh, PartitionSpec())

    def place(x):
        host = np.asarray(jax.device_get(x))
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(place, tree)


def check_divisible(batch_size: int, count: int, what: str) -> None:
    if batch_size < 1 or batch_size % count:
        raise ValueError(
            f"batch size {batch_size} must be a positive multiple of the {count} {what}"
        )
