"""SILC, the speed-invariant time surface (Manderscheid et al. 2019, method.md §3), as a lax.scan.

Per event at (x, y) in channel p: every pixel of the (2R+1)^2 window whose value is >= the
centre's current value is decreased by 1 (and clipped at 0, so values stay in [0, (2R+1)^2]);
then the centre is set to (2R+1)^2. Same padded-state scheme as TSTS: pad by R, one patch
read and written per event, padding pixels are never copied out.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax import lax

from evloc_jax.events._inputs import prepare


@partial(jax.jit, static_argnames=("height", "width", "radius", "unroll"))
def _silc(x, y, p, valid, *, height, width, radius, unroll):
    R = radius
    K = 2 * R + 1
    top = jnp.float32(K * K)
    chan = jnp.arange(2)[None, None, :]
    centre = (jnp.arange(K)[:, None, None] == R) & (jnp.arange(K)[None, :, None] == R)

    def step(state, ev):
        xi, yi, ci, vi = ev
        patch = lax.dynamic_slice(state, (yi, xi, 0), (K, K, 2))
        mine = (chan == ci) & vi
        c_val = jnp.where(ci == 0, patch[R, R, 0], patch[R, R, 1])
        patch = jnp.where(mine & (patch >= c_val), jnp.maximum(patch - 1.0, 0.0), patch)
        patch = jnp.where(mine & centre, top, patch)
        patch = lax.optimization_barrier(patch)  # keeps the update in place (see tsts.py)
        return lax.dynamic_update_slice(state, patch, (yi, xi, 0)), None

    state0 = jnp.zeros((height + 2 * R, width + 2 * R, 2), jnp.float32)
    c = jnp.where(p > 0, 0, 1).astype(jnp.int32)
    state, _ = lax.scan(step, state0, (x, y, c, valid), unroll=unroll)
    return state[R : R + height, R : R + width, :]


def silc(x, y, t, p, *, height, width, radius=6, valid=None, t_start=None, t_origin=0.0, unroll=1, check=True):
    """SILC frame (H, W, 2) float32 with values in [0, (2R+1)^2]; channel 0 = positive polarity.

    x, y: (N,) int column / row; t: (N,) us, only their order matters (events must be sorted);
    p: (N,) 0/1; radius: R; valid: (N,) bool, padding events (False) change nothing.
    """
    if int(radius) < 0:
        raise ValueError(f"silc: radius must be >= 0, got {radius}")
    x, y, p, valid, _, _ = prepare(x, y, t, p, valid, t_start, t_origin, height=height, width=width,
                                   name="silc", check=check)
    return _silc(x, y, p, valid, height=int(height), width=int(width), radius=int(radius), unroll=int(unroll))
