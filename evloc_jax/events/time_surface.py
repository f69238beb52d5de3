"""Time surface (TS, method.md §3): the latest timestamp per pixel and polarity minus the window start."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from evloc_jax.events._inputs import prepare


@partial(jax.jit, static_argnames=("height", "width"))
def _time_surface(x, y, t_rel, p, valid, *, height, width):
    # one flat scatter-max; padding and events before the window start add max(., 0): no change
    c = jnp.where(p > 0, 0, 1)
    idx = (y * width + x) * 2 + c
    val = jnp.where(valid, t_rel, 0.0)
    n_out = height * width * 2
    idx = jnp.clip(idx, 0, n_out - 1)  # in bounds by construction: lets XLA skip its checks
    flat = jnp.zeros((n_out,), jnp.float32).at[idx].max(val, mode="promise_in_bounds")
    return flat.reshape(height, width, 2)


def time_surface(x, y, t, p, *, height, width, t_start=None, valid=None, t_origin=0.0, check=True):
    """Time surface (H, W, 2) float32: per pixel and polarity, the latest event time minus the
    window start, in microseconds; 0 where no event fired. Channel 0 = positive polarity.

    x, y: (N,) int column / row; t: (N,) us, numpy int64 absolute or int32/float32 relative to
    ``t_origin`` (see ``tsts``); p: (N,) 0/1; t_start: window start (default: first valid event);
    valid: (N,) bool, padding events (False) change nothing.
    """
    x, y, p, valid, t_f, _ = prepare(x, y, t, p, valid, t_start, t_origin, height=height, width=width,
                                     name="time_surface", check=check)
    return _time_surface(x, y, t_f, p, valid, height=int(height), width=int(width))
