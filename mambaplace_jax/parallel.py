"""Data parallelism with ``jax.sharding``: a 1-D ``data`` mesh, batch sharded, state replicated."""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec


def data_mesh(batch_size: int) -> jax.sharding.Mesh:
    """1-D ``data`` mesh over as many local devices as divide the batch."""
    devices = jax.local_devices()
    n = max(d for d in range(1, len(devices) + 1) if batch_size % d == 0)
    return jax.sharding.Mesh(np.array(devices[:n]), ("data",))


def shard_batch(batch: dict, mesh: jax.sharding.Mesh) -> dict:
    """Split every array of a batch along its leading (batch) axis over the mesh."""
    sharding = NamedSharding(mesh, PartitionSpec("data"))
    return {k: jax.device_put(v, sharding) for k, v in batch.items()}


def replicate(tree, mesh: jax.sharding.Mesh):
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))
