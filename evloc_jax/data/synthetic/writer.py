"""Deterministic HDF5 writers for the M3ED layout (method.md §13): event streams, calibration, poses.

Every dataset is created with fixed settings (lzf, fixed chunk sizes, ``track_times=False``) and
the file with a fixed ``libver``, so the same content gives byte-identical files. Compressed
chunks are encoded here (``lzf.compress``, deterministic) and written with HDF5's direct chunk
write: h5py's LZF filter can encode the same chunk to different bytes from run to run (see
``lzf.py``). A chunk that LZF does not shrink is stored raw with the filter skipped (filter mask
1), as HDF5 does for an optional filter. Readers decode both with the ordinary LZF filter.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from evloc_jax.data.synthetic import lzf
from evloc_jax.data.synthetic.events import EventBatch

EVENT_CHUNK = 1 << 16
LIBVER = ("earliest", "v110")


def open_h5(path: Path) -> h5py.File:
    return h5py.File(path, "w", libver=LIBVER)


def put(group: h5py.Group, name: str, data, *, compress: bool = False) -> None:
    """Write one fixed dataset (arrays chunked + lzf when ``compress``), without timestamps."""
    if isinstance(data, str):
        group.create_dataset(name, data=data, track_times=False)
        return
    data = np.asarray(data)
    if compress and data.size:
        write_chunked(group, name, data, (min(len(data), 1024),) + data.shape[1:])
    else:
        group.create_dataset(name, data=data, track_times=False)


def _distances(chunk: np.ndarray) -> tuple[int, ...]:
    """Back-reference distances tried for a chunk: the element size (numbers), and the byte and
    the row for images ((..., H, W, C) uint8)."""
    if chunk.dtype == np.uint8 and chunk.ndim >= 3:
        return (1, chunk.shape[-2] * chunk.shape[-1])
    return (chunk.dtype.itemsize,)


def write_chunk(ds: h5py.Dataset, offset: tuple[int, ...], chunk: np.ndarray) -> None:
    """Write one chunk at ``offset``: ``chunk`` has the shape ``ds.chunks`` or, at the dataset's
    far edge, fewer rows (zero-padded here to a whole chunk). LZF-encoded by ``lzf.compress``,
    or raw (filter mask 1) if that is not smaller."""
    chunk = np.asarray(chunk, ds.dtype)
    if len(chunk) < ds.chunks[0]:
        pad = np.zeros((ds.chunks[0] - len(chunk),) + chunk.shape[1:], ds.dtype)
        chunk = np.concatenate([chunk, pad])
    chunk = np.ascontiguousarray(chunk)
    raw = chunk.tobytes()
    enc = lzf.compress(chunk, _distances(chunk))
    if len(enc) < len(raw):
        ds.id.write_direct_chunk(offset, enc, filter_mask=0)
    else:
        ds.id.write_direct_chunk(offset, raw, filter_mask=1)


def write_chunked(group: h5py.Group, name: str, data: np.ndarray, chunks: tuple[int, ...]) -> h5py.Dataset:
    """A chunked, LZF dataset holding ``data``, every chunk written by ``write_chunk`` (the chunk
    grid runs along axis 0 only: ``chunks[1:] == data.shape[1:]``)."""
    if tuple(chunks[1:]) != data.shape[1:]:
        raise ValueError(f"write_chunked: chunks {chunks} must span every axis but the first of {data.shape}")
    ds = group.create_dataset(name, shape=data.shape, dtype=data.dtype, chunks=chunks,
                              compression="lzf", track_times=False)
    for start in range(0, len(data), chunks[0]):
        write_chunk(ds, (start,) + (0,) * (data.ndim - 1), data[start:start + chunks[0]])
    return ds


def write_calib(group: h5py.Group, intrinsics, width: int, height: int, T_to_left: np.ndarray) -> None:
    """M3ED camera calib group: pinhole + radtan with zero distortion (the simulator has none)."""
    put(group, "intrinsics", np.asarray(intrinsics, np.float64))
    put(group, "distortion_model", "radtan")
    put(group, "distortion_coeffs", np.zeros(4, np.float64))
    put(group, "resolution", np.array([width, height], np.int64))
    put(group, "T_to_prophesee_left", np.asarray(T_to_left, np.float64))
    put(group, "camera_model", "pinhole")


class FirstIndex:
    """Streaming ``searchsorted(all_t, queries, 'left')`` for events arriving in sorted batches.

    queries: sorted int64 times (us). Call ``add(batch_t, covered_until)`` after each batch, where
    every later event has t > covered_until; ``result()`` gives (len(queries),) uint64.
    """

    def __init__(self, queries: np.ndarray):
        self.q = np.asarray(queries, np.int64)
        self.out = np.zeros(len(self.q), np.uint64)
        self.j = 0
        self.count = 0

    def add(self, t: np.ndarray, covered_until: int) -> None:
        stop = int(np.searchsorted(self.q, covered_until, side="right"))
        if stop > self.j:
            self.out[self.j : stop] = self.count + np.searchsorted(t, self.q[self.j : stop], side="left")
            self.j = stop
        self.count += len(t)

    def result(self) -> np.ndarray:
        self.out[self.j :] = self.count
        self.j = len(self.q)
        return self.out


class EventWriter:
    """Append sorted event batches to /prophesee/<cam>/{x,y,t,p} and index them.

    duration_us: sequence length; ms_map_idx gets ``duration_us // 1000 + 1`` entries (entry k =
    index of the first event with t >= k ms). ``extra_queries`` (sorted us) are indexed the same way.
    """

    def __init__(self, group: h5py.Group, duration_us: int, extra_queries: np.ndarray | None = None):
        self.group = group
        self.sets = {}
        for name, dtype in (("x", np.uint16), ("y", np.uint16), ("t", np.int64), ("p", np.int8)):
            self.sets[name] = group.create_dataset(
                name, shape=(0,), maxshape=(None,), dtype=dtype, chunks=(EVENT_CHUNK,),
                compression="lzf", track_times=False)
        self.ms = FirstIndex(np.arange(duration_us // 1000 + 1, dtype=np.int64) * 1000)
        self.extra = FirstIndex(np.zeros(0) if extra_queries is None else extra_queries)
        self.n = 0  # events appended
        self.written = 0  # events in whole chunks already written
        self.pending = {name: [] for name in self.sets}
        self.last_t = -1

    def append(self, batch: EventBatch, covered_until: int) -> None:
        if len(batch):
            if batch.t[0] < self.last_t or np.any(np.diff(batch.t) < 0):
                raise ValueError("EventWriter.append: events are not sorted by time")
            for name in self.sets:
                self.pending[name].append(getattr(batch, name))
            self.n += len(batch)
            self.last_t = int(batch.t[-1])
            if self.n - self.written >= EVENT_CHUNK:
                self._flush(final=False)
        self.ms.add(batch.t, covered_until)
        self.extra.add(batch.t, covered_until)

    def _flush(self, final: bool) -> None:
        """Write the pending events' whole chunks (and, when ``final``, the last partial one)."""
        n_chunks = (self.n - self.written) // EVENT_CHUNK
        end = self.n if final else self.written + n_chunks * EVENT_CHUNK
        if end == self.written:
            return
        done = end - self.written
        for name, ds in self.sets.items():
            ds.resize((end,))  # grows only: a shrink would rewrite the edge chunk through h5py's filter
            buf = np.concatenate(self.pending[name])
            for k in range(0, done, EVENT_CHUNK):
                write_chunk(ds, (self.written + k,), buf[k:min(k + EVENT_CHUNK, done)])
            self.pending[name] = [buf[done:]] if done < len(buf) else []
        self.written = end

    def finish(self) -> np.ndarray:
        """Write the last events and ms_map_idx; return the index of the extra queries (uint64)."""
        self._flush(final=True)
        put(self.group, "ms_map_idx", self.ms.result(), compress=True)
        return self.extra.result()

