"""Devices and processes: the data-parallel mesh, multi-host start-up and batch placement.

One `Mesh` over every device (axis "data"); a batch is sharded on its leading (scene) axis
with `NamedSharding(mesh, P("data"))` and parameters are replicated. Several processes
(`jax.distributed`): each feeds its rows of the global batch and they agree on stopping.
"""
from __future__ import annotations

import os
from typing import Any, Callable, Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from adapt_jax.batch import Batch
from adapt_jax.config import ConfigError


def maybe_initialize_distributed() -> bool:
    """Calls `jax.distributed.initialize()` when cluster variables announce several
    processes; returns whether it did. Must run before any JAX computation."""
    env = os.environ
    multi = ("JAX_COORDINATOR_ADDRESS" in env
             or int(env.get("SLURM_NTASKS", "1") or 1) > 1 and "SLURM_JOB_ID" in env
             or int(env.get("OMPI_COMM_WORLD_SIZE", "1") or 1) > 1)
    if not multi:
        return False
    kwargs = {}
    if "JAX_COORDINATOR_ADDRESS" in env:
        kwargs = dict(coordinator_address=env["JAX_COORDINATOR_ADDRESS"],
                      num_processes=int(env["JAX_NUM_PROCESSES"]) if "JAX_NUM_PROCESSES" in env else None,
                      process_id=int(env["JAX_PROCESS_ID"]) if "JAX_PROCESS_ID" in env else None)
    try:
        jax.distributed.initialize(**kwargs)
    except RuntimeError as e:  # already initialized (e.g. by the caller)
        if "already" not in str(e).lower():
            raise
    return True


def agree_to_stop(signum: int, over_budget: bool) -> tuple[int, bool]:
    """(the largest signal number any process received, 0 if none; whether any process is
    over its time budget): the same answer on every process of a multi-host run (a
    host-side all-gather), the inputs themselves in a single process."""
    if jax.process_count() == 1:
        return signum, over_budget
    from jax.experimental import multihost_utils

    flags = np.asarray(multihost_utils.process_allgather(np.array([signum, int(over_budget)], np.int32)))
    return int(flags[:, 0].max()), bool(flags[:, 1].any())


def make_mesh(devices: Optional[Sequence[jax.Device]] = None) -> Mesh:
    """A 1-D mesh (axis "data") over `devices` (default: every device of every process)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), ("data",))


def check_batch_size(batch_size: int, mesh: Mesh, what: str = "train.batch_size") -> None:
    n = mesh.devices.size
    if batch_size % n:
        fix = n * max(1, round(batch_size / n))
        hint = f"{what} {fix}" if what.startswith("-") else f"--set {what}={fix}"
        raise ConfigError(f"{what}={batch_size} is not divisible by the {n} devices; "
                          f"use a multiple of {n} (e.g. {hint})")


def batch_putter(mesh: Mesh) -> Callable[[Batch], Batch]:
    """A function placing a host (numpy) batch on the mesh, sharded on its leading axis."""
    sharding = NamedSharding(mesh, P("data"))
    if jax.process_count() == 1:
        return lambda batch: jax.device_put(batch, sharding)
    n, pid = jax.process_count(), jax.process_index()

    def put(batch: Batch) -> Batch:
        def local(x):
            x = np.asarray(x)
            rows = x.shape[0] // n
            return jax.make_array_from_process_local_data(sharding, x[pid * rows : (pid + 1) * rows], x.shape)

        return jax.tree.map(local, batch)

    return put


def replicate(tree: Any, mesh: Mesh) -> Any:
    return jax.device_put(tree, NamedSharding(mesh, P()))
