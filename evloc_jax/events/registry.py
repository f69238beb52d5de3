"""Representations by name, so that a config can name its input ([data] representation).

``get_representation("voxel", bins=5)`` -> Representation(name, fn, channels) with the keyword
parameters bound into ``fn``; ``event_frame(name, x, y, t, p, height, width)`` is the one-call
host path: one window of events (numpy, int64 us) -> the normalised (H, W, C) float32 frame.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import numpy as np

from evloc_jax.events.checks import check_events
from evloc_jax.events.count import event_count
from evloc_jax.events.normalize import normalize
from evloc_jax.events.silc import silc
from evloc_jax.events.time_surface import time_surface
from evloc_jax.events.tsts import tsts
from evloc_jax.events.voxel import voxel_grid
from evloc_jax.events.windows import BUCKETS, pad_events


class Representation(NamedTuple):
    """name; fn(x, y, t, p, *, height, width, valid=None, ...) -> (H, W, channels) float32 (raw)."""

    name: str
    fn: Callable
    channels: int


#: name -> (function, channel count from its parameters)
REPRESENTATIONS: dict[str, tuple[Callable, Callable[..., int]]] = {
    "tsts": (tsts, lambda **kw: 2),
    "ts": (time_surface, lambda **kw: 2),
    "silc": (silc, lambda **kw: 2),
    "voxel": (voxel_grid, lambda bins=10, **kw: int(bins)),
    "count": (event_count, lambda **kw: 2),
}


def get_representation(name: str, **params) -> Representation:
    """The representation called ``name`` with ``params`` (e.g. bins=10, clip="window") bound."""
    if name not in REPRESENTATIONS:
        raise ValueError(f"unknown event representation {name!r}; choose one of {sorted(REPRESENTATIONS)}")
    fn, channels = REPRESENTATIONS[name]
    return Representation(name, partial(fn, **params) if params else fn, channels(**params))


def event_frame(name, x, y, t, p, height, width, *, buckets=BUCKETS, check=True, **params) -> np.ndarray:
    """One host window -> normalised frame (H, W, C) float32 numpy in [0, 1].

    x, y: (N,) int column / row; t: (N,) int64 absolute microseconds, sorted; p: (N,) 0/1.
    The window is padded to its bucket (one compilation per bucket size) and validated first
    (the event gate: EventError, a ValueError, unless check=False). An empty window gives an all-zero frame.
    """
    rep = get_representation(name, **params)
    if check:
        check_events(x, y, t, p, height, width, name=f"event_frame({name!r})")
    pw = pad_events(x, y, np.asarray(t, np.int64), p, buckets=buckets)
    frame = rep.fn(pw.x, pw.y, pw.t, pw.p, height=height, width=width, valid=pw.valid,
                   t_origin=np.float32(pw.t_origin), check=False)  # checked above
    return np.asarray(normalize(frame))
