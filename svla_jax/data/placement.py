"""Placement of host-local numpy batches on a device mesh, as global jax.Arrays sharded over the batch.

Each process passes its own local batch (its B = batch_size / process_count samples);
`jax.make_array_from_process_local_data` assembles the global array [batch_size, ...] whose dim 0 is
split over the mesh axes `batch_axes` (default ('data', 'fsdp'), jointly) and replicated over the
others. Which global rows a process's samples become follows the mesh's device order (contiguous
blocks, process by process, for meshes from jax.make_mesh); on one process the global batch is the
local batch as is.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from svla_jax.data.errors import DataConfigError

BATCH_AXES = ("data", "fsdp")


def batch_sharding(mesh: Mesh, batch_axes: Sequence[str] = BATCH_AXES) -> NamedSharding:
    """NamedSharding splitting dim 0 over `batch_axes` of `mesh` (all must exist in it)."""
    missing = [a for a in batch_axes if a not in mesh.axis_names]
    if missing:
        raise DataConfigError(
            f"mesh axes {tuple(mesh.axis_names)} lack batch axes {missing}; build the mesh with them "
            f"(size 1 is fine) or pass batch_axes from {tuple(mesh.axis_names)}"
        )
    return NamedSharding(mesh, PartitionSpec(tuple(batch_axes)))


def place_on_mesh(
    batch: Mapping[str, np.ndarray], mesh: Mesh, batch_axes: Sequence[str] = BATCH_AXES
) -> dict[str, jax.Array]:
    """{name: local numpy [B, ...]} -> {name: global jax.Array [B * process_count, ...]} sharded on dim 0."""
    sharding = batch_sharding(mesh, batch_axes)
    shards = int(np.prod([mesh.shape[a] for a in batch_axes]))
    placed = {}
    for name, local in batch.items():
        global_shape = (local.shape[0] * jax.process_count(),) + tuple(local.shape[1:])
        if global_shape[0] % shards:
            raise DataConfigError(
                f"global batch {global_shape[0]} of '{name}' does not split over mesh axes {tuple(batch_axes)} "
                f"of total size {shards}; make data.batch_size a multiple of {shards}"
            )
        placed[name] = jax.make_array_from_process_local_data(sharding, local, global_shape)
    return placed
