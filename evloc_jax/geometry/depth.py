"""Sparse depth map from LiDAR points: z-buffer and screen-space occlusion filter (method.md §4).

All functions are jitted jnp, one sample at a time, and vmap over a batch (points, valid and the
intrinsics' fields batched; height and width static). Depths are z in metres; 0 marks an empty
pixel, and index maps use -1 for empty.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from evloc_jax.geometry.camera import Intrinsics, check_intrinsics
from evloc_jax.geometry.se3 import is_concrete

# the occlusion filter's neighbourhood half-size k (pixels) and cosine-sum threshold (method.md §4):
# the one place these defaults are written
OCCLUSION_KERNEL = 5
OCCLUSION_THRESHOLD = 3.0
# metres: the network's depth input is depth / MAX_DEPTH (method.md §4)
MAX_DEPTH = 10.0


def points_bucket(n: int, minimum: int = 1024) -> int:
    """Padded point count: a power of two >= n, >= minimum, so one compilation serves many maps."""
    return max(minimum, 1 << max(int(n) - 1, 0).bit_length())


def pad_rows(rows, size: int | None = None, dtype=np.float32, minimum: int = 1024):
    """B arrays ``(n_i, ...)`` -> ``(B, size, ...)`` zero-padded and a ``(B, size)`` bool validity
    mask; ``size`` defaults to ``points_bucket`` of the longest (one compilation per bucket)."""
    rows = [np.asarray(r) for r in rows]
    if size is None:
        size = points_bucket(max(len(r) for r in rows), minimum=minimum)
    if any(len(r) > size for r in rows):
        raise ValueError(f"pad_rows: a row has {max(len(r) for r in rows)} entries, more than "
                         f"size={size}")
    out = np.zeros((len(rows), size) + rows[0].shape[1:], dtype)
    valid = np.zeros((len(rows), size), bool)
    for i, row in enumerate(rows):
        out[i, :len(row)] = row
        valid[i, :len(row)] = True
    return out, valid


def check_points(points, valid, name: str = "points") -> None:
    """Raise ValueError for a malformed point set (shape, N = 0, NaN/inf in a valid point).

    Shapes are checked always; values only on concrete arrays (skipped under jit/vmap).
    """
    shape = np.shape(points)
    if len(shape) != 2 or shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3) (camera frame, metres), got {shape}")
    if shape[0] == 0:
        raise ValueError(f"{name} is empty (N = 0); pad the map to a bucket size with valid=False")
    if np.shape(valid) != shape[:1]:
        raise ValueError(f"valid must have shape ({shape[0]},) to match {name}, got {np.shape(valid)}")
    if is_concrete(points, valid):
        p = np.asarray(points)
        bad = ~np.all(np.isfinite(p), axis=1) & np.asarray(valid, dtype=bool)
        if bad.any():
            raise ValueError(
                f"{name} has {int(bad.sum())} valid point(s) with NaN or inf (first at row "
                f"{int(np.argmax(bad))}); drop them or mark them valid=False"
            )


def _check_size(height, width) -> None:
    if not (isinstance(height, (int, np.integer)) and isinstance(width, (int, np.integer))):
        raise ValueError(f"height and width must be Python ints (static), got {height!r}, {width!r}")
    if height <= 0 or width <= 0:
        raise ValueError(f"height and width must be > 0, got {height} x {width}")


def pixel_indices(points, valid, intr: Intrinsics, height: int, width: int):
    """Integer pixels of points ``(N, 3)`` under method.md §4's rules (jnp, traceable).

    Returns (flat ``(N,)`` int32 = row * W + col, or H*W for a point out of view; inside ``(N,)``
    bool: valid, z > 0, 0.1 <= u < W, 0.1 <= v < H; z ``(N,)``; uv ``(N, 2)`` float pixels).
    """
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    front = valid & (z > 0)  # NaN compares False
    zs = jnp.where(front, z, 1.0)
    u = intr.fx * jnp.where(front, x, 0.0) / zs + intr.cx
    v = intr.fy * jnp.where(front, y, 0.0) / zs + intr.cy
    inside = front & (u >= 0.1) & (u < width) & (v >= 0.1) & (v < height)
    col = jnp.where(inside, u, 0.0).astype(jnp.int32)  # truncation (u > 0)
    row = jnp.where(inside, v, 0.0).astype(jnp.int32)
    flat = jnp.where(inside, row * width + col, height * width)
    return flat, inside, zs, jnp.stack([u, v], axis=-1)


@partial(jax.jit, static_argnames=("height", "width"))
def _depth_map(points, valid, intr, height, width):
    n, hw = points.shape[0], height * width
    flat, inside, z, _ = pixel_indices(points, valid, intr, height, width)
    z = jnp.where(inside, z, jnp.inf)
    # Z-buffer: scatter-min of z per pixel (slot hw collects the points out of view) ...
    zbuf = jnp.full((hw + 1,), jnp.inf, z.dtype).at[flat].min(z, mode="promise_in_bounds")
    # ... then the winner's index: the smallest point index whose z equals the pixel minimum.
    wins = inside & (z == zbuf[flat])
    cand = jnp.where(wins, jnp.arange(n, dtype=jnp.int32), n)
    idx = jnp.full((hw + 1,), n, jnp.int32).at[flat].min(cand, mode="promise_in_bounds")
    depth = jnp.where(jnp.isinf(zbuf[:hw]), 0.0, zbuf[:hw]).astype(jnp.float32)
    index = jnp.where(idx[:hw] == n, -1, idx[:hw])
    return depth.reshape(height, width), index.reshape(height, width)


def depth_map(points, valid, intr: Intrinsics, height: int, width: int):
    """Z-buffer of points ``(N, 3)`` (camera frame, metres) with ``valid (N,)`` bool.

    Returns (depth ``(H, W)`` float32 metres, 0 = empty; index ``(H, W)`` int32 of the winning
    point, -1 = empty). A point is drawn when valid, z > 0 and its projection satisfies
    0.1 <= u < W, 0.1 <= v < H; its pixel is (trunc(v), trunc(u)); the nearest z wins, ties go to
    the smallest index. A view with no point in front of the camera gives an empty map.
    """
    check_points(points, valid)
    check_intrinsics(intr)
    _check_size(height, width)
    return _depth_map(jnp.asarray(points), jnp.asarray(valid, bool), intr, height, width)


@partial(jax.jit, static_argnames=("kernel",))
def _occluded(depth, intr, kernel, threshold):
    """Occlusion mask ``(H, W)`` bool of method.md §4 (see ``occlusion_filter``).

    Each neighbour offset reads one shifted depth map only. With the centre ray r = (xc, yc, 1)
    (xc = (u - cx) / fx, yc = (v - cy) / fy, rho = |r|), the centre point is P = d r and the
    neighbour at offset (dx, dy) is Q = dn (r + o), o = (dx / fx, dy / fy, 0). With
    b = (r . o) / rho, N = rho d - (rho + b) dn and B2 = (|o|^2 - b^2) dn^2 > 0:
        cos = (-P / |P|) . (Q - P) / |Q - P| = N / sqrt(N^2 + B2)
    (|Q - P|^2 = N^2 + B2 exactly). cos is increasing in s = N |N| / B2, so each quadrant keeps
    the maximum of s (one division per offset, no square root) and converts it once at the end:
    cos = sign(s) / sqrt(1 + 1 / |s|) (s = -inf, an empty quadrant, gives -1).
    A fori_loop runs over (quadrant, row of the quadrant), 4 (k + 1) steps, each fusing the k + 1
    offsets of one row into one vectorised loop that updates its quadrant's running maximum in
    place: small to compile, and robust to XLA's fusion choices when nested in a larger jit.
    """
    h, w = depth.shape
    k = kernel
    d = depth.astype(jnp.float32)
    dt = d.dtype
    fx, fy, cx, cy = (jnp.asarray(a, dt) for a in intr)
    xc = (jnp.arange(w, dtype=dt)[None, :] - cx) / fx
    yc = (jnp.arange(h, dtype=dt)[:, None] - cy) / fy
    rho = jnp.sqrt(xc * xc + yc * yc + 1.0)
    px = jnp.broadcast_to(xc / (fx * rho), (h, w))  # b = dx * px + dy * py
    py = jnp.broadcast_to(yc / (fy * rho), (h, w))
    rho = jnp.broadcast_to(rho, (h, w))
    rho_d = rho * d
    zp = jnp.pad(d, k)  # depth 0 (empty) outside the image

    def row_step(step, smax):
        # Quadrants (method.md §4, sharing the centre row/column): 0 = up-left, 1 = down-left,
        # 2 = up-right, 3 = down-right; i = |dy| in 0..k.
        q, i = step // (k + 1), step % (k + 1)
        sy = jnp.where(q % 2 == 0, -1, 1)
        sx = jnp.where(q < 2, -1, 1)
        dy = sy * i
        rows = jax.lax.dynamic_slice_in_dim(zp, k + dy, h, axis=0)
        dyf = dy.astype(dt)
        b_row = dyf * py
        m = smax[q]
        for j in range(k + 1):  # |dx|
            dx = sx * j
            dn = jax.lax.dynamic_slice_in_dim(rows, k + dx, w, axis=1)
            dxf = dx.astype(dt)
            o2 = (dxf / fx) ** 2 + (dyf / fy) ** 2
            b = dxf * px + b_row
            num = rho_d - (rho + b) * dn
            s_val = num * jnp.abs(num) / ((o2 - b * b) * (dn * dn))
            ok = dn > 0
            if j == 0:
                ok = ok & (i != 0)  # not the centre itself
            m = jnp.maximum(m, jnp.where(ok, s_val, -jnp.inf))
        return smax.at[q].set(m)

    smax = jax.lax.fori_loop(0, 4 * (k + 1), row_step, jnp.full((4, h, w), -jnp.inf, dt))
    qmax = jnp.sign(smax) * jax.lax.rsqrt(1.0 + 1.0 / jnp.abs(smax))  # empty quadrant: -1
    total = (qmax[0] + qmax[1]) + (qmax[2] + qmax[3])
    return (d > 0) & (total >= threshold)


def _check_filter_args(depth, kernel, threshold):
    if np.ndim(depth) != 2:
        raise ValueError(f"depth must have shape (H, W), got {np.shape(depth)}")
    if not isinstance(kernel, (int, np.integer)) or kernel < 1:
        raise ValueError(f"kernel must be a Python int >= 1, got {kernel!r}")
    if is_concrete(depth, threshold):
        if not np.isfinite(threshold):
            raise ValueError(f"threshold must be finite, got {threshold}")
        dn = np.asarray(depth)
        if not np.all(np.isfinite(dn)) or np.any(dn < 0):
            raise ValueError("depth must be finite and >= 0 (0 = empty pixel)")


def occlusion_filter(depth, intr: Intrinsics, *, kernel: int = OCCLUSION_KERNEL,
                     threshold: float = OCCLUSION_THRESHOLD):
    """Screen-space visibility filter (method.md §4, after Pintus et al. 2011).

    ``depth (H, W)`` metres (0 = empty) -> filtered depth ``(H, W)`` float32, occluded pixels set
    to 0. For each non-empty pixel, its point P and the non-empty points of the (2k+1)^2
    neighbourhood are back-projected with integer pixel coordinates; in each of the four quadrants
    (which share the centre row/column) the largest cosine between -P/|P| and the direction from P
    to the neighbour is taken (-1 when the quadrant is empty); the pixel is occluded when the sum
    of the four is >= ``threshold``.
    """
    _check_filter_args(depth, kernel, threshold)
    check_intrinsics(intr)
    d = jnp.asarray(depth, jnp.float32)
    return jnp.where(_occluded(d, intr, kernel, threshold), 0.0, d)


def visible_depth_map(points, valid, intr: Intrinsics, height: int, width: int, *,
                      kernel: int = OCCLUSION_KERNEL, threshold: float = OCCLUSION_THRESHOLD):
    """``depth_map`` followed by ``occlusion_filter``: (depth ``(H, W)`` float32 metres, index
    ``(H, W)`` int32), occluded and empty pixels are 0 / -1."""
    if not isinstance(kernel, (int, np.integer)) or kernel < 1:
        raise ValueError(f"kernel must be a Python int >= 1, got {kernel!r}")
    depth, index = depth_map(points, valid, intr, height, width)
    occ = _occluded(depth, intr, kernel, threshold)
    return jnp.where(occ, 0.0, depth), jnp.where(occ, -1, index)
