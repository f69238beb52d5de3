"""Shared input handling of the representations: the host/device time split and the valid mask.

JAX runs without x64, so an int64 microsecond timestamp cannot enter a jitted function. Every
representation therefore works on times relative to the window start plus the absolute origin:

* host call, ``t`` a numpy int64 array of absolute microseconds: the window start t0 (``t_start``
  or the first valid event) is subtracted here on the host, exactly, in int64; the device gets
  int32 relative times and ``t_origin + t0`` as a float scalar;
* device call (inside jit / vmap, or any non-int64 ``t``): ``t`` is already relative to
  ``t_origin`` (int32 or float32 microseconds, e.g. from ``pad_events``), ``t_start`` is in the same
  units and defaults to the first valid event.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from evloc_jax.events.checks import EventError, check_events
from evloc_jax.events.windows import relative_times


def _is_host_int64(t) -> bool:
    return isinstance(t, np.ndarray) and t.dtype.kind in "iu" and t.dtype.itemsize == 8


def is_concrete(*arrays) -> bool:
    """True when no argument is a JAX tracer (values can be checked on the host)."""
    return not any(isinstance(a, jax.core.Tracer) for a in arrays)


def gate(x, y, t, p, valid, t_start, t_origin, *, height, width, name: str) -> None:
    """The event gate (events/checks.py) on concrete inputs of a representation; skipped under
    jit/vmap (tracers), where the caller checks on the host first (``event_frame``,
    ``data.samples.event_frames``)."""
    if not is_concrete(x, y, t, p, valid, t_start, t_origin):
        return
    for key, v in (("t_start", t_start), ("t_origin", t_origin)):
        if v is not None and not np.isfinite(np.asarray(v, np.float64)).all():
            raise EventError(f"{name}: {key} = {v!r} is not finite", key)
    check_events(np.asarray(x), np.asarray(y), np.asarray(t), np.asarray(p), height, width,
                 name=name, valid=None if valid is None else np.asarray(valid),
                 integer_times=_is_host_int64(t))


def prepare(x, y, t, p, valid, t_start, t_origin, *, height=None, width=None, name="events",
            check=True):
    """Return (x, y, p int32, valid bool, t_rel float32 = t - t_start, window_start_abs float32).

    ``window_start_abs`` is the absolute time (us) of the window start; with t_rel it gives
    absolute times as ``window_start_abs + t_rel`` (only TSTS's release clip needs it).
    With ``height``/``width`` and ``check``, concrete inputs pass the event gate first (``gate``).
    """
    if check and height is not None and width is not None:
        gate(x, y, t, p, valid, t_start, t_origin, height=int(height), width=int(width), name=name)
    lengths = {k: np.shape(a)[-1] for k, a in (("x", x), ("y", y), ("t", t), ("p", p))}
    if valid is not None:
        lengths["valid"] = np.shape(valid)[-1]
    if len(set(lengths.values())) != 1:
        detail = ", ".join(f"{k} {n}" for k, n in lengths.items())
        raise ValueError(f"mismatched lengths ({detail}); every event needs x, y, t and p")
    n = lengths["t"]
    if _is_host_int64(t):
        t_rel, t0 = relative_times(t, t_start, None if valid is None else np.asarray(valid))
        valid = jnp.ones((n,), bool) if valid is None else jnp.asarray(valid, bool)
        t_rel = jnp.asarray(t_rel)
        start_abs = jnp.float32(np.float64(t_origin) + t0)
        t_f = t_rel.astype(jnp.float32)
    else:
        valid = jnp.ones((n,), bool) if valid is None else jnp.asarray(valid, bool)
        t = jnp.asarray(t)
        if t_start is None:
            first = jnp.argmax(valid) if n else 0
            t_start = t[first] if n else jnp.zeros((), t.dtype)
        t_start = jnp.asarray(t_start, t.dtype)
        t_f = (t - t_start).astype(jnp.float32)  # integer subtraction first: exact for int32
        start_abs = jnp.asarray(t_origin, jnp.float32) + t_start.astype(jnp.float32)
    as_i32 = lambda a: jnp.asarray(a).astype(jnp.int32)  # noqa: E731
    return as_i32(x), as_i32(y), as_i32(p), valid, t_f, start_abs
