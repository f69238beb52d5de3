"""An event stream on the host: x, y, t, p numpy arrays plus the sensor size, validated once.

Conventions (method.md §0 and 13): ``x`` is the pixel column, ``y`` the row, ``t`` int64 microseconds,
``p`` 1 for a positive (brightness increase) event and 0 for a negative one. Events are sorted by
time (non-decreasing). Constructors convert the two dataset layouts into this one:
M3ED (``p`` in {0, 1}, ``t`` already int64 microseconds) and MVSEC (one (N, 4) float64 array of
x, y, t in seconds, p in {-1, +1}).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evloc_jax.events.checks import EventError, _count_msg, check_events
from evloc_jax.events.windows import window_bounds

__all__ = ["EventError", "EventStream", "check_events"]


@dataclass(frozen=True)
class EventStream:
    """Events of one camera. Arrays are 1-D of length N.

    x, y: int pixel column / row (uint16 or int32 kept as given, converted to int32 here);
    t: int64 microseconds, non-decreasing; p: int8 polarity, 1 = positive, 0 = negative;
    height, width: sensor size in pixels. Validated on construction (EventError, a ValueError, on bad input).
    """

    x: np.ndarray
    y: np.ndarray
    t: np.ndarray
    p: np.ndarray
    height: int
    width: int

    def __post_init__(self):
        check_events(self.x, self.y, self.t, self.p, self.height, self.width, name="EventStream")
        object.__setattr__(self, "x", np.asarray(self.x).astype(np.int32, copy=False))
        object.__setattr__(self, "y", np.asarray(self.y).astype(np.int32, copy=False))
        object.__setattr__(self, "t", np.asarray(self.t).astype(np.int64, copy=False))
        object.__setattr__(self, "p", np.asarray(self.p).astype(np.int8, copy=False))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "width", int(self.width))

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @classmethod
    def from_m3ed(cls, x, y, t, p, height: int, width: int) -> EventStream:
        """From M3ED arrays (``/prophesee/<cam>/{x,y,t,p}``): uint16 x/y, int64 t in us, p in {0,1}.

        ``height, width`` come from ``calib/resolution`` = [w, h] (note the order there).
        """
        t = np.asarray(t)
        if t.dtype.kind not in "iu":
            raise EventError(f"EventStream.from_m3ed: t must be integer microseconds, got dtype {t.dtype}")
        return cls(x, y, t, p, height, width)

    @classmethod
    def from_mvsec(cls, events, height: int, width: int) -> EventStream:
        """From MVSEC ``/davis/<cam>/events``: (N, 4) float64 columns x, y, t (seconds), p (-1/+1).

        Timestamps are rounded to the nearest microsecond; p = +1 -> 1, p = -1 -> 0.
        """
        ev = np.asarray(events)
        if ev.ndim != 2 or ev.shape[1] != 4:
            raise EventError(
                f"EventStream.from_mvsec: events must have shape (N, 4) = x, y, t [s], p [-1/+1], got {ev.shape}"
            )
        pol = ev[:, 3]
        bad = (pol != 1) & (pol != -1)
        if bad.any():
            i = int(np.argmax(bad))
            raise EventError(
                f"EventStream.from_mvsec: {_count_msg(int(bad.sum()), 'have a polarity other than -1 or +1')} "
                f"(first at index {i}: p={pol[i]}); MVSEC events carry p in {{-1, +1}}"
            )
        ts = ev[:, 2]
        if not np.all(np.isfinite(ts)):
            raise EventError(f"EventStream.from_mvsec: {int((~np.isfinite(ts)).sum())} timestamps are not finite")
        t_us = np.round(ts * 1e6).astype(np.int64)
        return cls(ev[:, 0], ev[:, 1], t_us, (pol > 0).astype(np.int8), height, width)

    def window(self, t_end: int, duration_us: int = 100_000) -> EventStream:
        """The events with t in (t_end - duration_us, t_end], as a new stream (array views, no copy)."""
        start, stop = window_bounds(self.t, t_end, duration_us)
        start, stop = int(start), int(stop)
        return EventStream._trusted(self, slice(start, stop))

    @staticmethod
    def _trusted(parent: EventStream, sl: slice) -> EventStream:
        # a slice of a validated stream is valid: skip the O(N) checks
        obj = object.__new__(EventStream)
        for key in ("x", "y", "t", "p"):
            object.__setattr__(obj, key, getattr(parent, key)[sl])
        object.__setattr__(obj, "height", parent.height)
        object.__setattr__(obj, "width", parent.width)
        return obj
