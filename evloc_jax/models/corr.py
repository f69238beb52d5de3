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

Layout for the network: ``CorrPyramid`` keeps each level flat, one 1-D array of B*h*w*h2*w2
values (pixel of the first image major). The lookup is then one gather of single elements, its
window of (2r+2)^2 integer positions materialised once before the bilinear weights are applied
(XLA otherwise fuses the gather into the 4-tap combination and runs it four times), and its
gradient inside the scan's backward pass is a scatter-add of the accumulator's own shape, which
XLA applies in place on that accumulator. With the 5-D layout every iteration's cotangent was a
fresh pyramid-sized buffer of zeros (0.9 GB at 600 x 960, batch 2) then added to the
accumulator. ``build_pyramid`` / ``lookup`` on a tuple of 5-D volumes remain for tests and other
callers (the same values).
"""

from __future__ import annotations

import math

import flax.struct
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


@flax.struct.dataclass
class CorrPyramid:
    """The pyramid as the network's scan consumes it (a pytree; the sizes are static).

    levels: one flat (B*h*w*h2_l*w2_l,) array per level; pixels: (B, h, w) of the first image;
    sizes: ((h2_0, w2_0), (h2_1, w2_1), ...) of the second image at each level.
    """

    levels: tuple
    pixels: tuple = flax.struct.field(pytree_node=False)
    sizes: tuple = flax.struct.field(pytree_node=False)


def _avg_pool_features(f: jax.Array) -> jax.Array:
    """Average 2x2 pixel blocks of features (B, h, w, C) (floor odd sizes, as avg_pool2d)."""
    b, h, w, c = f.shape
    return f[:, : h // 2 * 2, : w // 2 * 2].reshape(b, h // 2, 2, w // 2, 2, c).mean(axis=(2, 4))


@jax.custom_vjp
def _correlate(f1: jax.Array, f2: jax.Array) -> jax.Array:
    """f1 (B, N, C), f2 (B, M, C) -> (B, N, M) dot products. The backward pass forms
    d f2 = (f1^T g)^T rather than g^T f1, which XLA would compute by transposing the whole
    (B, N, M) cotangent first (3.6 s for the finest level at 600 x 960, batch 2)."""
    return jnp.einsum("bnc,bmc->bnm", f1, f2)


def _correlate_fwd(f1, f2):
    return _correlate(f1, f2), (f1, f2)


def _correlate_bwd(res, g):
    f1, f2 = res
    d1 = jnp.einsum("bnm,bmc->bnc", g, f2)
    d2 = jnp.einsum("bcn,bnm->bcm", jnp.swapaxes(f1, 1, 2), g)
    return d1, jnp.swapaxes(d2, 1, 2)


_correlate.defvjp(_correlate_fwd, _correlate_bwd)


def flat_pyramid(fmap1: jax.Array, fmap2: jax.Array, levels: int) -> CorrPyramid:
    """The pyramid of ``build_pyramid(correlation_volume(fmap1, fmap2), levels)`` as a CorrPyramid.

    Level l is computed directly as the correlation of fmap1 with fmap2 averaged over 2x2 blocks
    l times (averaging the volume over the second image's blocks is averaging those features:
    the dot product is linear), each level one matrix product. Pooling the finest volume instead
    reads and writes it once per level in the forward pass, and its backward pass (spreading each
    coarse cotangent back over its blocks) took 7 s at 600 x 960, batch 2, where the products' take
    well under one. The 1/sqrt(C) scale is applied to fmap1 before the products."""
    b, h, w, c = fmap1.shape
    f1 = fmap1 * (1.0 / math.sqrt(c))
    f2, out, sizes = fmap2, [], []
    for lvl in range(levels):
        if lvl:
            f2 = _avg_pool_features(f2)
        out.append(_correlate(f1.reshape(b, h * w, c), f2.reshape(b, -1, c)).reshape(-1))
        sizes.append(tuple(f2.shape[1:3]))
    return CorrPyramid(levels=tuple(out), pixels=(b, h, w), sizes=tuple(sizes))


def _bilinear_window(win: jax.Array, fx: jax.Array, fy: jax.Array) -> jax.Array:
    """win (..., n, n) [y index, x index] integer samples, fx/fy (..., 1, 1) fractions ->
    (..., (n-1)^2) with channel = x offset * (n-1) + y offset."""
    rows = win[..., :-1, :] * (1.0 - fy) + win[..., 1:, :] * fy  # (.., n-1 y, n x)
    val = rows[..., :-1] * (1.0 - fx) + rows[..., 1:] * fx  # (.., n-1 y, n-1 x)
    k = win.shape[-1] - 1
    return jnp.swapaxes(val, -1, -2).reshape(*val.shape[:-2], k * k)


def _window_indices(x: jax.Array, y: jax.Array, h2: int, w2: int, radius: int):
    """Integer window of (2r+2)^2 positions around (x, y): flat indices (clipped) and validity."""
    offs = jnp.arange(-radius, radius + 2)  # 2r+2 integer positions cover all bilinear corners
    xs = jnp.floor(x).astype(jnp.int32)[..., None] + offs
    ys = jnp.floor(y).astype(jnp.int32)[..., None] + offs
    valid = ((ys >= 0) & (ys < h2))[..., :, None] & ((xs >= 0) & (xs < w2))[..., None, :]
    idx = jnp.clip(ys, 0, h2 - 1)[..., :, None] * w2 + jnp.clip(xs, 0, w2 - 1)[..., None, :]
    return idx, valid


def _lookup_level(corr: jax.Array, coords: jax.Array, radius: int) -> jax.Array:
    """corr (B, h, w, h2, w2), coords (B, h, w, 2) xy in this level's pixels -> (B, h, w, (2r+1)^2)."""
    b, h, w, h2, w2 = corr.shape
    x, y = coords[..., 0], coords[..., 1]
    fx, fy = (x - jnp.floor(x))[..., None, None], (y - jnp.floor(y))[..., None, None]
    idx, valid = _window_indices(x, y, h2, w2, radius)
    n = 2 * radius + 2
    win = jnp.take_along_axis(corr.reshape(b, h, w, h2 * w2), idx.reshape(b, h, w, n * n), axis=-1)
    win = jnp.where(valid, win.reshape(b, h, w, n, n), 0.0)  # [y index, x index]
    return _bilinear_window(win, fx, fy)


def _lookup_flat(level: jax.Array, size: tuple[int, int], coords: jax.Array, radius: int):
    """level (P*h2*w2,) flat, coords (P, 2) in this level's pixels -> (P, (2r+1)^2)."""
    h2, w2 = size
    p = coords.shape[0]
    x, y = coords[:, 0], coords[:, 1]
    fx, fy = (x - jnp.floor(x))[:, None, None], (y - jnp.floor(y))[:, None, None]
    idx, valid = _window_indices(x, y, h2, w2, radius)
    idx = idx + (jnp.arange(p, dtype=jnp.int32) * (h2 * w2))[:, None, None]
    win = level.at[idx].get(mode="promise_in_bounds")  # (P, n, n), indices clipped in range
    win = jax.lax.optimization_barrier(jnp.where(valid, win, 0.0))
    return _bilinear_window(win, fx, fy)


def lookup(pyramid, coords: jax.Array, radius: int) -> jax.Array:
    """Sample every level around coords (B, h, w, 2) [x, y] -> (B, h, w, levels * (2r+1)^2).

    ``pyramid`` is a CorrPyramid (the network's layout) or a tuple of 5-D volumes."""
    if isinstance(pyramid, CorrPyramid):
        b, h, w = pyramid.pixels
        flat = coords.reshape(b * h * w, 2)
        out = [_lookup_flat(lv, size, flat / (2**i), radius)
               for i, (lv, size) in enumerate(zip(pyramid.levels, pyramid.sizes))]
        return jnp.concatenate(out, axis=-1).reshape(b, h, w, -1)
    return jnp.concatenate(
        [_lookup_level(c, coords / (2**i), radius) for i, c in enumerate(pyramid)], axis=-1
    )
