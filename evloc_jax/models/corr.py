"""All-pairs correlation pyramid and its windowed lookup (RAFT, method.md §8).

Shapes: features (B, h, w, C) at 1/8 resolution; the volume (B, h, w, h2, w2) holds, for every
pixel of the first image (depth), its dot products with every pixel of the second (events),
divided by sqrt(C). Level l of the pyramid averages 2x2 blocks of the second image l times
(PyTorch avg_pool2d, odd sizes floored).

Lookup: at coordinates (x, y) (pixels of level 0; level l uses (x, y) / 2^l) the volume of each
pixel is sampled bilinearly, zero outside (grid_sample align_corners=True), on the (2r+1)^2 grid of
integer offsets. Channel order follows the release (RAFT's quirk): channel ``a * (2r+1) + b`` is
the sample at ``(x + a - r, y + b - r)``, i.e. the first offset axis moves x; levels are
concatenated from fine to coarse, giving levels * (2r+1)^2 channels.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def correlation_volume(fmap1: jax.Array, fmap2: jax.Array) -> jax.Array:
    """fmap1 (B, h, w, C), fmap2 (B, h2, w2, C) -> (B, h, w, h2, w2) = <f1, f2> / sqrt(C)."""
    c = fmap1.shape[-1]
    return jnp.einsum("bhwc,bijc->bhwij", fmap1, fmap2) / math.sqrt(c)


def _avg_pool_2x2(corr: jax.Array) -> jax.Array:
    """Average 2x2 blocks over the last two axes (floor odd sizes, as avg_pool2d)."""
    *lead, h, w = corr.shape
    h2, w2 = h // 2, w // 2
    c = corr[..., : 2 * h2, : 2 * w2].reshape(*lead, h2, 2, w2, 2)
    return c.mean(axis=(-3, -1))


def build_pyramid(corr: jax.Array, levels: int) -> tuple[jax.Array, ...]:
    """corr (B, h, w, h2, w2) -> tuple of ``levels`` volumes, level l of size h2/2^l x w2/2^l."""
    out = [corr]
    for _ in range(levels - 1):
        out.append(_avg_pool_2x2(out[-1]))
    return tuple(out)


def _lookup_level(corr: jax.Array, coords: jax.Array, radius: int) -> jax.Array:
    """corr (B, h, w, h2, w2), coords (B, h, w, 2) xy in this level's pixels -> (B, h, w, (2r+1)^2)."""
    b, h, w, h2, w2 = corr.shape
    x, y = coords[..., 0], coords[..., 1]
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = (x - x0)[..., None, None], (y - y0)[..., None, None]
    offs = jnp.arange(-radius, radius + 2)  # 2r+2 integer positions cover all bilinear corners
    xs = x0.astype(jnp.int32)[..., None] + offs  # (B, h, w, 2r+2)
    ys = y0.astype(jnp.int32)[..., None] + offs
    valid = ((ys >= 0) & (ys < h2))[..., :, None] & ((xs >= 0) & (xs < w2))[..., None, :]
    idx = jnp.clip(ys, 0, h2 - 1)[..., :, None] * w2 + jnp.clip(xs, 0, w2 - 1)[..., None, :]
    n = 2 * radius + 2
    win = jnp.take_along_axis(corr.reshape(b, h, w, h2 * w2), idx.reshape(b, h, w, n * n), axis=-1)
    win = jnp.where(valid, win.reshape(b, h, w, n, n), 0.0)  # [y index, x index]
    rows = win[..., :-1, :] * (1.0 - fy) + win[..., 1:, :] * fy  # (.., 2r+1 y, 2r+2 x)
    val = rows[..., :-1] * (1.0 - fx) + rows[..., 1:] * fx  # (.., 2r+1 y, 2r+1 x)
    k = 2 * radius + 1
    return jnp.swapaxes(val, -1, -2).reshape(b, h, w, k * k)  # channel = x_offset * k + y_offset


def lookup(pyramid: tuple[jax.Array, ...], coords: jax.Array, radius: int) -> jax.Array:
    """Sample every level around coords (B, h, w, 2) [x, y] -> (B, h, w, levels * (2r+1)^2)."""
    return jnp.concatenate(
        [_lookup_level(c, coords / (2**i), radius) for i, c in enumerate(pyramid)], axis=-1
    )
