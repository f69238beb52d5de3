"""Voxel grid (Zhu et al. 2019, method.md §3): polarity spread over B time bins with linear weights."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from evloc_jax.events._inputs import prepare


@partial(jax.jit, static_argnames=("height", "width", "bins"))
def _voxel_grid(x, y, t_rel, p, valid, *, height, width, bins):
    # times normalised to [0, B-1] between the first (t_rel = 0) and the last valid event
    t_last = jnp.max(jnp.where(valid, t_rel, -jnp.inf), initial=-jnp.inf)
    span = jnp.where(t_last > 0, t_last, 1.0)
    tn = (bins - 1) * t_rel / span
    b0 = jnp.floor(tn)
    pol = jnp.where(valid, 2.0 * (p > 0) - 1.0, 0.0)  # +1 / -1; padding adds 0
    base = (y * width + x) * bins
    n_out = height * width * bins
    flat = jnp.zeros((n_out,), jnp.float32)
    for b in (b0, b0 + 1.0):  # the two nearest bins, weight max(0, 1 - |b - tn|); two scatters beat one of 2N
        ok = (b >= 0) & (b <= bins - 1)
        idx = jnp.clip(jnp.where(ok, base + b.astype(jnp.int32), 0), 0, n_out - 1)  # in bounds: no checks
        val = jnp.where(ok, pol * jnp.maximum(0.0, 1.0 - jnp.abs(b - tn)), 0.0)
        flat = flat.at[idx].add(val, mode="promise_in_bounds")
    return flat.reshape(height, width, bins)


def voxel_grid(x, y, t, p, *, height, width, bins=10, t_start=None, valid=None, t_origin=0.0, check=True):
    """Voxel grid (H, W, bins) float32: each event adds +1 (p = 1) or -1 (p = 0) to its two
    nearest time bins, weighted max(0, 1 - |b - t_n|), with t_n = (bins - 1) (t - t_first) /
    (t_last - t_first) over the valid events (a zero span counts as 1 us).

    x, y: (N,) int column / row; t: (N,) us (see ``tsts`` for the host/device forms); p: (N,) 0/1;
    t_start: the time of t_n = 0 (default: the first valid event); valid: (N,) bool mask.
    """
    if int(bins) < 1:
        raise ValueError(f"voxel_grid: bins must be >= 1, got {bins}")
    x, y, p, valid, t_f, _ = prepare(x, y, t, p, valid, t_start, t_origin, height=height, width=width,
                                     name="voxel_grid", check=check)
    return _voxel_grid(x, y, t_f, p, valid, height=int(height), width=int(width), bins=int(bins))
