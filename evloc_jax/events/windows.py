"""Event windows: select by time with a binary search, pad to fixed bucket sizes, stack batches.

JAX compiles one program per input shape, and event windows have every length. A window is
therefore padded to the next *bucket* size (powers of two by default) with a validity mask;
padding events are ignored by every representation, so one compiled function serves all windows
of a bucket. Times leave the host relative to the window start (int32 microseconds) together with
the absolute origin (a float), because JAX runs without 64-bit integers (see docs/events.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

#: default bucket sizes: 2**10 ... 2**23 events (8.4 M; a 100 ms M3ED window has up to a few M)
BUCKETS: tuple[int, ...] = tuple(2**k for k in range(10, 24))

_INT32_MAX = np.iinfo(np.int32).max


def window_bounds(t, t_end, duration_us: int = 100_000):
    """Index range [start, stop) of the events with t in (t_end - duration_us, t_end].

    t: (N,) int64 microseconds, sorted (non-decreasing; not re-checked here). t_end: scalar or
    array of window end times (us). A binary search (np.searchsorted), O(log N) per window.
    Returns (start, stop) as ints (or int64 arrays when t_end is an array).
    """
    t = np.asarray(t)
    t_end = np.asarray(t_end, dtype=np.int64)
    if int(duration_us) <= 0:
        raise ValueError(f"window_bounds: duration_us must be positive, got {duration_us}")
    start = np.searchsorted(t, t_end - int(duration_us), side="right")
    stop = np.searchsorted(t, t_end, side="right")
    if t_end.ndim == 0:
        return int(start), int(stop)
    return start.astype(np.int64), stop.astype(np.int64)


def bucket_size(n: int, buckets: Sequence[int] = BUCKETS) -> int:
    """Smallest bucket >= n (>= 1). ValueError if n exceeds the largest bucket."""
    for b in sorted(buckets):
        if b >= max(int(n), 1):
            return int(b)
    raise ValueError(
        f"bucket_size: a window of {n} events exceeds the largest bucket {max(buckets)}; "
        f"pass larger buckets (or a shorter window)"
    )


class PaddedEvents(NamedTuple):
    """A window padded to a fixed size S (or a batch: every array gets a leading axis B).

    x, y: (S,) int32 pixel column / row; t: (S,) int32 microseconds relative to ``t_origin``;
    p: (S,) int32 polarity 0/1; valid: (S,) bool, False for padding; t_origin: () float64 absolute
    time in microseconds of t = 0 (the window start); count: () int64 number of valid events.
    Padding sits after the valid events, at pixel (0, 0) with the last valid timestamp.
    """

    x: np.ndarray
    y: np.ndarray
    t: np.ndarray
    p: np.ndarray
    valid: np.ndarray
    t_origin: np.ndarray
    count: np.ndarray


def relative_times(t, t_start=None, valid=None):
    """Host split of int64 microseconds into (t_rel int32, t0 int) with t = t0 + t_rel exactly.

    t0 = t_start if given, else the first valid event's timestamp (0 for an empty window).
    ValueError if a relative time does not fit in int32 (a window longer than 35 minutes).
    """
    t = np.asarray(t)
    if valid is None:
        first = 0 if t.shape[0] else None
    else:
        idx = np.flatnonzero(np.asarray(valid))
        first = int(idx[0]) if idx.size else None
    if t_start is not None:
        t0 = int(t_start)
    else:
        t0 = int(t[first]) if first is not None else 0
    rel = t.astype(np.int64) - t0
    if rel.size and (rel.max() > _INT32_MAX or rel.min() < -_INT32_MAX):
        raise ValueError(
            f"relative_times: the window spans {rel.min()}..{rel.max()} us from its start, more than int32 "
            f"holds; select a shorter window first (window_bounds)"
        )
    return rel.astype(np.int32), t0


def pad_events(x, y, t, p, size: int | None = None, *, t_start=None, buckets: Sequence[int] = BUCKETS) -> PaddedEvents:
    """Pad one host window (N events, t int64 us) to ``size`` (default: the bucket of N).

    The window start ``t_start`` (us, absolute) defaults to the first event's timestamp; the
    returned ``t`` is relative to it and ``t_origin`` holds it. ValueError if N > size.
    """
    x, y, t, p = (np.asarray(a) for a in (x, y, t, p))
    n = int(t.shape[0])
    if not (x.shape[0] == y.shape[0] == n == p.shape[0]):
        raise ValueError(f"pad_events: mismatched lengths (x {x.shape[0]}, y {y.shape[0]}, t {n}, p {p.shape[0]})")
    size = bucket_size(n, buckets) if size is None else int(size)
    if n > size:
        raise ValueError(f"pad_events: {n} events do not fit a bucket of {size}; pass a larger size")
    t_rel, t0 = relative_times(t, t_start)
    pad = size - n
    last_t = t_rel[-1] if n else 0

    def fill(a, value, dtype):
        out = np.full(size, value, dtype=dtype)
        out[:n] = a
        return out

    return PaddedEvents(
        x=fill(x, 0, np.int32),
        y=fill(y, 0, np.int32),
        t=fill(t_rel, last_t, np.int32),
        p=fill(p, 0, np.int32),
        valid=np.arange(size) < n if pad else np.ones(size, bool),
        t_origin=np.float64(t0),
        count=np.int64(n),
    )


def stack_windows(windows: Sequence[PaddedEvents], size: int | None = None) -> PaddedEvents:
    """Stack padded windows into one batch (leading axis B), re-padding all to one size.

    size defaults to the largest size among the windows. Each array of the result has shape
    (B, S) (t_origin and count: (B,)); feed it to a representation through jax.vmap.
    """
    if not windows:
        raise ValueError("stack_windows: need at least one window")
    size = max(int(w.t.shape[0]) for w in windows) if size is None else int(size)
    rows = []
    for w in windows:
        n = int(w.count)
        if n > size:
            raise ValueError(f"stack_windows: a window of {n} events does not fit size {size}")
        if w.t.shape[0] != size:
            p0 = pad_events(w.x[:n], w.y[:n], w.t[:n].astype(np.int64), w.p[:n], size, t_start=0)
            w = p0._replace(t_origin=w.t_origin)
        rows.append(w)
    return PaddedEvents(*(np.stack([getattr(w, f) for w in rows]) for f in PaddedEvents._fields))
