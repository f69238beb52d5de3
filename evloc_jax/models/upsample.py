"""RAFT's convex upsampling by 8 (method.md §8).

Every full-resolution pixel (8 y + i, 8 x + j) is a convex combination (softmax over 9 weights) of
8 x the coarse flow at the 3x3 neighbours of (y, x) (zero padded). Mask channel ``k * 64 + i * 8
+ j`` is the logit of neighbour k = 3 * (dy + 1) + (dx + 1) for sub-pixel (i, j), as in the
release's ``mask.view(N, 1, 9, 8, 8, H, W)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def convex_upsample(flow: jax.Array, mask: jax.Array, factor: int = 8) -> jax.Array:
    """flow (B, h, w, 2) px at 1/8, mask (B, h, w, 9 * factor^2) -> flow (B, 8h, 8w, 2) px."""
    b, h, w, c = flow.shape
    if mask.shape != (b, h, w, 9 * factor * factor):
        raise ValueError(f"mask must be {(b, h, w, 9 * factor * factor)}, got {mask.shape}")
    weights = jax.nn.softmax(mask.reshape(b, h, w, 9, factor, factor), axis=3)
    padded = jnp.pad(factor * flow, ((0, 0), (1, 1), (1, 1), (0, 0)))
    neigh = jnp.stack(
        [padded[:, dy : dy + h, dx : dx + w] for dy in range(3) for dx in range(3)], axis=3
    )  # (B, h, w, 9, c)
    up = jnp.einsum("bhwkij,bhwkc->bhiwjc", weights, neigh)
    return up.reshape(b, factor * h, factor * w, c)
