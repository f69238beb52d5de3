"""Data parallelism with jax.sharding: one mesh axis ``data`` over all devices.

The batch is split along its first axis across devices; the parameters, optimiser state and
RNG are replicated. The step is the same pure function as on one device, compiled with explicit
in/out shardings, so XLA inserts the gradient all-reduce (and batch norm statistics are computed
over the global batch, exactly as on one device).

Several processes (one per host, or several on one host): call ``initialize_distributed()``
first in every process. When ``JAX_COORDINATOR_ADDRESS`` (host:port of process 0),
``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID`` are set it calls ``jax.distributed.initialize`` with
them (on SLURM or TPU pods JAX detects them itself when ``EVLOC_DISTRIBUTED=1``). The mesh then
spans every process's devices, process by process, so process ``i`` holds the rows
``[i * b, (i + 1) * b)`` of a global batch (``b = batch_size / process_count``): each process feeds
exactly that share (``data.pipeline.Loader(..., process_index=, process_count=)``) and
``shard_batch`` assembles the global array. What touches files (checks, checkpoints, logs) runs on
process 0 alone (``on_primary``); its results, and the starting state (``broadcast_tree``), are
sent to the others, so no file system needs to be shared.
"""

from __future__ import annotations

import json
import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from evloc_jax.errors import UserError

DATA_AXIS = "data"


class PrimaryProcessError(RuntimeError):
    """Raised on every other process when what process 0 ran for all of them failed."""


class PrimaryProcessUserError(UserError):
    """As ``PrimaryProcessError``, when process 0's error was a ``UserError`` (bad input)."""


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


def process_share() -> tuple[int, int]:
    """(process_index, process_count) of this process."""
    return jax.process_index(), jax.process_count()


def is_primary() -> bool:
    """True on process 0 (the one that writes files), and in a single-process run."""
    return jax.process_index() == 0


def check_share(iterator, name: str = "train_iter") -> None:
    """Refuse an input iterator that does not read this process's share of each batch: one that
    declares another ``process_share`` (index, count), or, with several processes, none; and a
    share (``local_batch_size``) that does not split over this process's devices."""
    share = getattr(iterator, "process_share", None)
    index, count = process_share()
    if share is not None or count > 1:
        if share is None or tuple(share) != (index, count):
            got = "reads every sample of each batch" if share is None else \
                f"reads the share of process {share[0]} of {share[1]}"
            raise ValueError(f"{name} {got}, but this is process {index} of {count}: give it "
                             f"this process's share (data.pipeline.Loader(..., "
                             f"process_index={index}, process_count={count}))")
    local_b, devices = getattr(iterator, "local_batch_size", None), jax.local_device_count()
    if local_b is not None and local_b % devices:
        where = f"{local_b} samples per batch" if count == 1 else \
            f"its share of {local_b} samples per batch on process {index}"
        raise ValueError(f"{name}: {where} do not split over the {devices} devices of this "
                         f"process; make data.batch_size a multiple of {devices * count}")


def make_mesh(devices=None) -> Mesh:
    """A 1-D mesh over ``devices`` (default: every device of every process) named ``data``,
    ordered process by process (the order within a process is kept), so that each process's
    devices hold one contiguous block of the batch."""
    devices = jax.devices() if devices is None else list(devices)
    devices = sorted(devices, key=lambda d: d.process_index)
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
    index, count = process_share()
    out = {}
    for key, value in batch.items():
        value = np.asarray(value)
        local_b = value.shape[0]
        global_b = local_b * count
        if global_b % n:
            where = "" if count == 1 else \
                f" ({local_b} samples on process {index}, over its {n // count} devices)"
            raise ValueError(f"batch entry {key!r}: global batch {global_b} does not split over "
                             f"{n} devices{where}; make data.batch_size a multiple of {n}")
        if count > 1:
            _check_rows(sharding, (global_b,) + value.shape[1:], index * local_b, local_b)
        out[key] = jax.make_array_from_process_local_data(sharding, value)
    return out


def _check_rows(sharding, global_shape, start: int, size: int) -> None:
    """This process's devices must hold rows [start, start + size) of the global batch (the
    share its loader read); a mesh that interleaves processes would mix the shares up."""
    rows = sorted((i[0].start or 0, global_shape[0] if i[0].stop is None else i[0].stop)
                  for i in sharding.addressable_devices_indices_map(global_shape).values())
    if rows[0][0] != start or rows[-1][1] != start + size or \
            any(a[1] != b[0] for a, b in zip(rows, rows[1:])):
        raise ValueError(f"the mesh gives process {jax.process_index()} the batch rows {rows}, "
                         f"not the block [{start}, {start + size}) its loader read; build the "
                         "mesh with make_mesh() (devices ordered process by process)")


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


def _from_primary(flat: np.ndarray) -> np.ndarray:
    """Process 0's (n,) uint8 buffer on every process, bit for bit (a sum in which only process 0
    contributes non-zero bytes)."""
    from jax.experimental import multihost_utils  # noqa: PLC0415

    out = multihost_utils.broadcast_one_to_all(flat, is_source=is_primary())
    return np.asarray(out).astype(np.uint8)


def broadcast_tree(tree):
    """Process 0's values of ``tree`` (arrays of the same shapes and dtypes on every process) on
    every process, bit for bit, as numpy arrays; with one process, ``tree`` itself."""
    if jax.process_count() == 1:
        return tree
    leaves, treedef = jax.tree.flatten(tree)
    host = [np.asarray(x) for x in leaves]
    sizes = [h.nbytes for h in host]
    flat = np.concatenate([np.ascontiguousarray(h).reshape(-1).view(np.uint8) for h in host]
                          + [np.zeros(0, np.uint8)])
    flat = _from_primary(flat)
    out, at = [], 0
    for h, size in zip(host, sizes):
        out.append(flat[at:at + size].view(h.dtype).reshape(h.shape))
        at += size
    return jax.tree.unflatten(treedef, out)


def broadcast_json(value):
    """Process 0's JSON-able ``value`` on every process (the others' ``value`` is ignored)."""
    if jax.process_count() == 1:
        return value
    data = np.frombuffer(json.dumps(value).encode(), np.uint8) if is_primary() else \
        np.zeros(0, np.uint8)
    size = int(broadcast_tree(np.array([data.size], np.int32))[0])
    buf = np.zeros(size, np.uint8)
    if is_primary():
        buf[:] = data
    return json.loads(bytes(broadcast_tree(buf)).decode())


def on_primary(fn):
    """``fn()`` on process 0 alone; every process returns its JSON-able result. When ``fn``
    raises on process 0, the error goes on there and every other process raises
    ``PrimaryProcessError`` (``PrimaryProcessUserError`` for a ``UserError``) with its message.
    With one process it is ``fn()`` itself (any result)."""
    if jax.process_count() == 1:
        return fn()
    if is_primary():
        try:
            result = fn()
        except Exception as err:
            user = isinstance(err, UserError)
            broadcast_json({"error": str(err) if user else f"{type(err).__name__}: {err}",
                            "user": user})
            raise
        return broadcast_json({"result": result})["result"]
    payload = broadcast_json(None)
    if "error" in payload:
        kind = PrimaryProcessUserError if payload["user"] else PrimaryProcessError
        raise kind(f"process 0 stopped the run: {payload['error']}")
    return payload["result"]
