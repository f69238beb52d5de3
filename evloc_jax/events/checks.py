"""The event gate: one validation of event arrays for every entry point (docs/events.md).

Readers (data/m3ed.py, data/mvsec.py), the batched pipeline (data/samples.py), ``event_frame``,
``EventStream`` and the representation functions called on concrete arrays all pass their
events through ``check_events`` before any frame is computed. Checks, vectorised (no loop over
events): 1-D arrays of one length; x, y, t integers, or floats that are finite and
integer-valued (t may be any finite float in the device form); 0 <= x < width, 0 <= y < height;
p in {0, 1}; t non-decreasing. With ``valid`` only the valid events are checked (padding is
ignored, as the representations ignore it). ``check_index_map`` checks an index into event
arrays (M3ED's ``ms_map_idx``): integer, non-decreasing, within the arrays.

A failed check raises ``EventError`` (a ValueError), one line: what failed, how many events, the
first offending index (``index_offset`` added, so a reader can report file positions) and how
to fix it. ``name`` starts the message and ``labels`` names each array (a reader passes the
file and its keys, e.g. ``labels={"t": "/prophesee/left/t"}``). Pure: numpy only.
"""

from __future__ import annotations

import numpy as np


class EventError(ValueError):
    """Event arrays that fail the gate. ``key``: the array at fault ("x", "y", "t", "p" or
    None for the arrays together); ``index``: the first offending event (or None)."""

    def __init__(self, message: str, key: str | None = None, index: int | None = None):
        super().__init__(message)
        self.key = key
        self.index = index


def _count_msg(n: int, what: str) -> str:
    """'1 event lies outside' / '3 events lie outside' (what is given in the plural form)."""
    if n == 1:
        what = what.replace("have ", "has ", 1).replace("lie ", "lies ", 1)
    return f"{n} event{'s' if n != 1 else ''} {what}"


def check_events(x, y, t, p, height: int, width: int, *, name: str = "events", valid=None,
                 labels: dict | None = None, index_offset: int = 0,
                 integer_times: bool = True) -> None:
    """Raise EventError if the arrays do not form a valid event window of a height x width sensor.

    x, y: (N,) column / row; t: (N,) times; p: (N,) polarity 0/1; valid: optional (N,) bool,
    only those events are checked. integer_times: t must be integer-valued (absolute
    microseconds); False accepts any finite float (relative device times). The message says
    which check failed, how many events fail it, the first offending index, and how to fix it.
    """
    label = (lambda k: (labels or {}).get(k, k))  # noqa: E731
    if int(height) <= 0 or int(width) <= 0:
        raise EventError(f"{name}: sensor size must be positive, got height={height}, width={width}")
    arrays = {"x": np.asarray(x), "y": np.asarray(y), "t": np.asarray(t), "p": np.asarray(p)}
    for key, a in arrays.items():
        if a.ndim != 1:
            raise EventError(f"{name}: {label(key)} must be a 1-D array, got shape {a.shape}", key)
    lengths = {k: a.shape[0] for k, a in arrays.items()}
    if valid is not None:
        valid = np.asarray(valid, bool).reshape(-1)
        lengths["valid"] = valid.shape[0]
    if len(set(lengths.values())) != 1:
        detail = ", ".join(f"{k} {n}" for k, n in lengths.items())
        raise EventError(f"{name}: mismatched lengths ({detail}); x, y, t and p need one entry "
                         "per event")
    if valid is not None and not valid.all():
        keep = np.flatnonzero(valid)
        arrays = {k: a[keep] for k, a in arrays.items()}
        where = lambda i: int(keep[i]) + index_offset  # noqa: E731
    else:
        where = lambda i: int(i) + index_offset  # noqa: E731
    xa, ya, ta, pa = arrays["x"], arrays["y"], arrays["t"], arrays["p"]
    for key, a in (("x", xa), ("y", ya), ("t", ta)):
        if a.dtype.kind == "f":
            bad = ~np.isfinite(a)
            if key != "t" or integer_times:
                bad |= a != np.round(np.where(np.isfinite(a), a, 0))
            if bad.any():
                i = int(np.argmax(bad))
                kind = "non-integer or non-finite" if key != "t" or integer_times else "non-finite"
                raise EventError(
                    f"{name}: {_count_msg(int(bad.sum()), f'have a {kind} {label(key)}')} "
                    f"(first at index {where(i)}: {a[i]!r}); event coordinates and times must "
                    "be finite integers", key, where(i))
        elif a.dtype.kind not in "iub":
            raise EventError(f"{name}: {label(key)} must be integer (or integer-valued float), "
                             f"got dtype {a.dtype}", key)
    outside = (xa < 0) | (xa >= width) | (ya < 0) | (ya >= height)
    if outside.any():
        i = int(np.argmax(outside))
        key = "x" if (xa[i] < 0 or xa[i] >= width) else "y"
        raise EventError(
            f"{name}: {_count_msg(int(outside.sum()), 'lie outside the sensor')} of width {width} x "
            f"height {height} (need 0 <= {label('x')} < {width}, 0 <= {label('y')} < {height}; "
            f"first at index {where(i)}: x={xa[i]}, y={ya[i]}); check the resolution or "
            "drop/undistort-and-clip those events", key, where(i))
    if pa.dtype.kind == "f" and not np.isfinite(pa).all():
        i = int(np.argmax(~np.isfinite(pa)))
        raise EventError(f"{name}: {label('p')} is not finite at index {where(i)}", "p", where(i))
    bad_p = (pa != 0) & (pa != 1)
    if bad_p.any():
        i = int(np.argmax(bad_p))
        what = f"have a polarity {label('p')} other than 0 or 1" if labels else \
            "have a polarity other than 0 or 1"
        raise EventError(
            f"{name}: {_count_msg(int(bad_p.sum()), what)} "
            f"(first at index {where(i)}: p={pa[i]}); convert with EventStream.from_mvsec for p "
            "in {-1, +1}", "p", where(i))
    check_sorted(ta, name=name, label=label("t"), index_of=where)


def check_sorted(t, *, name: str = "events", label: str = "t", index_offset: int = 0,
                 index_of=None) -> None:
    """EventError unless the times ``t`` (1-D) are finite and non-decreasing."""
    t = np.asarray(t)
    where = index_of or (lambda i: int(i) + index_offset)
    if t.dtype.kind == "f" and not np.isfinite(t).all():
        i = int(np.argmax(~np.isfinite(t)))
        raise EventError(f"{name}: {label} is not finite at index {where(i)} ({t[i]!r})", "t",
                         where(i))
    if t.shape[0] > 1:
        dec = t[1:] < t[:-1]
        if dec.any():
            i = int(np.argmax(dec))
            raise EventError(
                f"{name}: timestamps {label} are not sorted: {int(dec.sum())} step(s) go back in "
                f"time (first at index {where(i + 1)}: {t[i]} -> {t[i + 1]}); sort the events by "
                "t (np.argsort(t, kind='stable'))", "t", where(i + 1))


def check_index_map(index, n_events: int, *, name: str = "index map", label: str = "ms_map_idx",
                    index_offset: int = 0) -> np.ndarray:
    """``index`` (1-D, entries into arrays of ``n_events``) as int64, or EventError when an
    entry is not an integer, lies outside 0..n_events, or goes back (the map must be
    non-decreasing)."""
    a = np.asarray(index)
    if a.ndim != 1:
        raise EventError(f"{name}: {label} must be 1-D, got shape {a.shape}")
    if a.dtype.kind == "f":
        bad = ~np.isfinite(a) | (a != np.round(np.where(np.isfinite(a), a, 0)))
        if bad.any():
            i = int(np.argmax(bad))
            raise EventError(f"{name}: {label}[{i + index_offset}] = {a[i]!r} is not an integer "
                             "index", None, i + index_offset)
    elif a.dtype.kind not in "iu":
        raise EventError(f"{name}: {label} must hold integer indices, got dtype {a.dtype}")
    a = a.astype(np.int64)
    out = (a < 0) | (a > n_events)
    if out.any():
        i = int(np.argmax(out))
        raise EventError(
            f"{name}: {label}[{i + index_offset}] = {a[i]} points outside the {n_events} events "
            f"(valid: 0..{n_events}); the index map does not belong to these arrays: rebuild it",
            None, i + index_offset)
    if a.shape[0] > 1:
        dec = a[1:] < a[:-1]
        if dec.any():
            i = int(np.argmax(dec)) + 1
            raise EventError(
                f"{name}: {label} goes back at [{i + index_offset}] ({a[i - 1]} -> {a[i]}); an "
                "index map of sorted events is non-decreasing: rebuild it", None, i + index_offset)
    return a
