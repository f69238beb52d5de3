"""Event count (method.md §3): the number of events per pixel and polarity."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from evloc_jax.events._inputs import prepare


@partial(jax.jit, static_argnames=("height", "width"))
def _event_count(x, y, p, valid, *, height, width):
    idx = (y * width + x) * 2 + jnp.where(p > 0, 0, 1)
    n_out = height * width * 2
    idx = jnp.clip(idx, 0, n_out - 1)  # in bounds by construction: lets XLA skip its checks
    flat = jnp.zeros((n_out,), jnp.float32).at[idx].add(valid.astype(jnp.float32), mode="promise_in_bounds")
    return flat.reshape(height, width, 2)


def event_count(x, y, t, p, *, height, width, valid=None, t_start=None, t_origin=0.0, check=True):
    """Event count (H, W, 2) float32: events per pixel and polarity (channel 0 = positive).

    x, y: (N,) int column / row; t: (N,) us (unused; kept for the common signature); p: (N,) 0/1;
    valid: (N,) bool, padding events (False) are not counted.
    """
    x, y, p, valid, _, _ = prepare(x, y, t, p, valid, t_start, t_origin, height=height, width=width,
                                   name="event_count", check=check)
    return _event_count(x, y, p, valid, height=int(height), width=int(width))
