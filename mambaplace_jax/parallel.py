"""Data parallelism with ``jax.sharding``: a 1-D ``data`` mesh, batch sharded, state replicated.

One process or several (``jax.distributed``, ``initialize``): with several, the mesh spans every
process's devices, each process feeds its own rows of the global batch (``shard_batch`` builds
the global array with ``jax.make_array_from_process_local_data``), and host-side reads of
replicated arrays take the local copy (``fetch``).
"""

from __future__ import annotations

from typing import Any, Optional

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from mambaplace_jax.errors import UserError


def initialize(coordinator: Optional[str] = None, num_processes: Optional[int] = None,
               process_id: Optional[int] = None, *, timeout_s: int = 300,
               auto: bool = False) -> bool:
    """Join a multi-process run (``jax.distributed.initialize``); True when there is one.

    Args:
      coordinator, num_processes, process_id: ``HOST:PORT`` of process 0, the process count and
        this process's index; all three, or none with ``auto`` (SLURM, Open MPI and Cloud TPU
        set them in the environment, and JAX reads them there).
      timeout_s: how long to wait for the other processes at start, and how long a process that
        stopped answering is waited for before the others stop with an error.
      auto: with no flags, initialize from the environment when it describes a cluster.

    Must run before anything touches a JAX device. On CPU the collectives go through gloo.
    """
    given = [coordinator, num_processes, process_id]
    if any(v is not None for v in given) and not all(v is not None for v in given):
        raise UserError("multi-process training needs all of --coordinator HOST:PORT, "
                        "--num-processes N and --process-id I (or none, on SLURM / TPU)")
    if not any(v is not None for v in given) and not (auto and _cluster_environment()):
        return False
    if num_processes is not None and not 0 <= process_id < num_processes:
        raise UserError(f"--process-id {process_id} must be in 0..{num_processes - 1}")
    # Configures the CPU client's collectives only; GPU / TPU ones are unaffected.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id, initialization_timeout=timeout_s,
                               heartbeat_timeout_seconds=timeout_s)
    return True


def _cluster_environment() -> bool:
    import os

    env = os.environ
    return (int(env.get("SLURM_NTASKS", "1")) > 1 or int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1
            or "TPU_WORKER_HOSTNAMES" in env or "MEGASCALE_COORDINATOR_ADDRESS" in env)


def is_primary() -> bool:
    """Process 0: the one that writes logs, metrics, plots and the work dir's own files."""
    return jax.process_index() == 0


def data_mesh(batch_size: int, *, all_processes: bool = False) -> jax.sharding.Mesh:
    """1-D ``data`` mesh over as many of this process's devices as divide the batch; with
    ``all_processes`` (training) over every device of a multi-process run, which the batch must
    divide. Evaluation and validation run whole in each process, on its own devices."""
    if jax.process_count() > 1 and all_processes:
        devices = jax.devices()
        if batch_size % len(devices):
            raise UserError(f"the batch size {batch_size} does not divide over the "
                            f"{len(devices)} devices of {jax.process_count()} processes; choose a "
                            f"batch size that is a multiple of {len(devices)}")
        return jax.sharding.Mesh(np.array(devices), ("data",))
    devices = jax.local_devices()
    n = max(d for d in range(1, len(devices) + 1) if batch_size % d == 0)
    return jax.sharding.Mesh(np.array(devices[:n]), ("data",))


def process_rows(batch_size: int) -> tuple[int, int]:
    """``(start, stop)``: the rows of a global batch this process feeds."""
    n, i = jax.process_count(), jax.process_index()
    per = batch_size // n
    return i * per, (i + 1) * per


def shard_batch(batch: dict, mesh: jax.sharding.Mesh) -> dict:
    """Split every array of a batch along its leading (batch) axis over the mesh.

    With several processes, ``batch`` holds this process's rows (``process_rows``)."""
    sharding = NamedSharding(mesh, PartitionSpec("data"))
    if jax.process_count() > 1 and not _is_local(mesh):
        return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v))
                for k, v in batch.items()}
    return {k: jax.device_put(v, sharding) for k, v in batch.items()}


def replicate(tree, mesh: jax.sharding.Mesh):
    sharding = NamedSharding(mesh, PartitionSpec())
    if jax.process_count() > 1 and not _is_local(mesh):
        # Every process holds the same values; each contributes its local copy.
        return jax.tree.map(lambda x: jax.make_array_from_process_local_data(
            sharding, np.asarray(fetch(x))), tree)
    return jax.device_put(tree, sharding)


def fetch(tree) -> Any:
    """Host numpy copies of (replicated) arrays: the local copy of arrays that span processes."""
    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return np.asarray(x.addressable_data(0))
        return np.asarray(x) if isinstance(x, jax.Array) else x
    return jax.tree.map(one, tree)


def local(tree):
    """Arrays replicated over processes as arrays of this process's first device (what a
    process-local computation, e.g. validation, can take)."""
    return jax.tree.map(lambda x: x.addressable_data(0) if isinstance(x, jax.Array)
                        and not x.is_fully_addressable else x, tree)


def any_process(signal: Optional[str], *, every: bool = True) -> Optional[str]:
    """The stop signal if any process has one (all processes get the same answer); only when
    ``every`` (a collective: the loop asks at log and checkpoint steps, not every step)."""
    if jax.process_count() == 1:
        return signal
    if not every:
        return None
    from jax.experimental import multihost_utils

    flags = multihost_utils.process_allgather(np.array(signal is not None))
    return signal or ("a signal to another process" if bool(np.any(flags)) else None)


def barrier(name: str) -> None:
    """Wait for every process (a no-op with one)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def _is_local(mesh) -> bool:
    return all(d.process_index == jax.process_index() for d in mesh.devices.flat)
