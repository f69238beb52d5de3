"""Data parallelism with jax.sharding: one mesh axis ``data`` over all devices.

The batch is split along its first axis across devices; the parameters, optimiser state and
RNG are replicated. The step is the same pure function as on one device, compiled with explicit
in/out shardings, so XLA inserts the gradient all-reduce (and batch norm statistics are computed
over the global batch, exactly as on one device).

Multi-host: call ``initialize_distributed()`` first in every process. When
``JAX_COORDINATOR_ADDRESS`` (host:port of process 0), ``JAX_NUM_PROCESSES`` and
``JAX_PROCESS_ID`` are set it calls ``jax.distributed.initialize`` with them (on SLURM or TPU pods
JAX detects them itself when ``EVLOC_DISTRIBUTED=1``). Each process then feeds its own part of
the global batch (``batch_size / process_count`` samples); ``shard_batch`` assembles the global
array. Only the single-host path is tested.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"


def initialize_distributed() -> bool:
    """Join a multi-process run when the environment describes one; returns True if it did."""
    address = os.environ.get("JAX_COORDINATOR_ADDRESS")
    if address:
        try:
            num = int(os.environ["JAX_NUM_PROCESSES"])
            pid = int(os.environ["JAX_PROCESS_ID"])
        except KeyError as err:
            raise ValueError(f"JAX_COORDINATOR_ADDRESS is set but {err.args[0]} is not; set "
                             "JAX_NUM_PROCESSES and JAX_PROCESS_ID for every process") from None
        jax.distributed.initialize(coordinator_address=address, num_processes=num, process_id=pid)
        return True
    if os.environ.get("EVLOC_DISTRIBUTED") == "1":
        jax.distributed.initialize()  # cluster auto-detection (SLURM, TPU, ...)
        return True
    return False


def make_mesh(devices=None) -> Mesh:
    """A 1-D mesh over ``devices`` (default: every device of every process) named ``data``."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (DATA_AXIS,))


def data_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def shard_batch(batch: dict, mesh: Mesh) -> dict:
    """Host arrays (this process's part of the batch, leading axis B_local) -> global arrays
    sharded on the leading axis. B_local * process_count must divide by the device count."""
    sharding = data_sharding(mesh)
    n = mesh.devices.size
    out = {}
    for key, value in batch.items():
        value = np.asarray(value)
        global_b = value.shape[0] * jax.process_count()
        if global_b % n:
            raise ValueError(f"batch entry {key!r}: global batch {global_b} does not split over "
                             f"{n} devices; make data.batch_size a multiple of {n}")
        out[key] = jax.make_array_from_process_local_data(sharding, value)
    return out


def replicate(tree, mesh: Mesh):
    """Place a pytree (e.g. the TrainState) on every device of ``mesh``."""
    return jax.device_put(tree, replicated(mesh))


def jit_sharded(step_fn, mesh: Mesh, *, donate: bool = True, returns_state: bool = True):
    """Compile ``step_fn(state, batch)`` with the state replicated and the batch sharded.

    returns_state: True for a train step (returns (state, metrics)), False for an eval step
    (returns metrics). Metrics come back replicated.
    """
    repl, data = replicated(mesh), data_sharding(mesh)
    return jax.jit(step_fn, in_shardings=(repl, data),
                   out_shardings=(repl, repl) if returns_state else repl,
                   donate_argnums=(0,) if donate else ())
