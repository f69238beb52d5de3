"""Normalisation of an event frame (method.md §3): negatives to 0, then divide by the maximum."""

from __future__ import annotations

import jax.numpy as jnp


def normalize(frame):
    """(..., H, W, C) -> same shape float32 in [0, 1]: max(frame, 0) / its max over (H, W, C).

    Leading axes are a batch: each frame is divided by its own maximum. An all-zero (or all
    negative) frame stays all zero, with no NaN.
    """
    f = jnp.maximum(jnp.asarray(frame, jnp.float32), 0.0)
    if f.ndim < 3:
        raise ValueError(f"normalize: expected a frame (..., H, W, C), got shape {f.shape}")
    m = jnp.max(f, axis=(-3, -2, -1), keepdims=True)
    return jnp.where(m > 0, f / jnp.where(m > 0, m, 1.0), 0.0)
