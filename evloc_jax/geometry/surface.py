"""Surface variation of a point cloud: how far each point's neighbourhood is from a plane.

    variation = surface_variation(points, valid, cell=0.06)   # (N,) in [0, 1/3]

For a point p, the neighbourhood is every valid point in the 3 x 3 x 3 block of voxels (edge
``cell`` metres) around p's voxel; with the eigenvalues l0 <= l1 <= l2 of its covariance the
variation is ``l0 / (l0 + l1 + l2)`` (Pauly et al. 2002): ~0 on a plane (plus the map's noise),
larger where faces meet (a crease, a box's edge) or at a thin object. Used to pick a LiDAR map's
edges, the places that fire events (``pose.edge_alignment``).

Pure jnp, jit-friendly, static shapes: points are sorted by voxel key, each voxel's moments (count,
sum and outer products relative to the voxel's centre, so float32 keeps its precision far from
the origin) are segment sums, and each point gathers its 27 neighbour voxels by binary search.
Cost O(27 N log N); no neighbour lists. A voxel grid has at most ``GRID`` cells per axis (1024:
61 m at 6 cm), relative to the valid points' minimum; points beyond are clamped to the last cell.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

GRID = 1024  # voxels per axis; keys are i * GRID**2 + j * GRID + k in int32
_EMPTY = np.iinfo(np.int32).max


def _voxel_keys(points, valid, cell):
    low = jnp.min(jnp.where(valid[:, None], points, jnp.inf), axis=0)
    low = jnp.where(jnp.isfinite(low), low, 0.0)
    ijk = jnp.clip(jnp.floor((points - low) / cell), 0, GRID - 1).astype(jnp.int32)
    key = (ijk[:, 0] * GRID + ijk[:, 1]) * GRID + ijk[:, 2]
    return jnp.where(valid, key, _EMPTY), ijk, low


@jax.jit
def surface_variation(points, valid, cell: float = 0.06):
    """Surface variation ``(N,)`` float32 of points ``(N, 3)`` metres (invalid rows: 0).

    Args:
        points: (N, 3) float, any frame (the variation is invariant to rigid motion, up to the
            voxel grid's placement).
        valid: (N,) bool; invalid points are neither scored nor anyone's neighbours.
        cell: voxel edge in metres; the neighbourhood is a cube of 3 ``cell`` (choose ~1.5-2
            times the map's point spacing: 0.06 for the synthetic maps' 3.5 cm, as
            ``edge_align.cell``).
    """
    points = jnp.asarray(points, jnp.float32)
    valid = jnp.asarray(valid, bool)
    n = points.shape[0]
    key, ijk, low = _voxel_keys(points, valid, cell)
    centre = low + (ijk.astype(jnp.float32) + 0.5) * cell  # (N, 3) centre of each point's voxel
    order = jnp.argsort(key)
    skey = key[order]
    first = jnp.concatenate([jnp.ones(1, bool), skey[1:] != skey[:-1]])
    seg = jnp.cumsum(first) - 1  # (N,) voxel number in sorted order
    rel = (points - centre)[order] * valid[order, None]
    count = jax.ops.segment_sum(valid[order].astype(jnp.float32), seg, num_segments=n)
    s1 = jax.ops.segment_sum(rel, seg, num_segments=n)
    s2 = jax.ops.segment_sum(rel[:, :, None] * rel[:, None, :], seg, num_segments=n)
    voxel_key = jnp.full(n, _EMPTY, jnp.int32).at[seg].min(skey)  # sorted; unused slots: _EMPTY

    offsets = jnp.stack(jnp.meshgrid(*([jnp.arange(-1, 2)] * 3), indexing="ij"), -1).reshape(-1, 3)

    def gather(carry, off):
        m0, m1, m2 = carry
        nb = ijk + off
        inside = jnp.all((nb >= 0) & (nb < GRID), axis=1)
        nkey = (nb[:, 0] * GRID + nb[:, 1]) * GRID + nb[:, 2]
        slot = jnp.clip(jnp.searchsorted(voxel_key, nkey), 0, n - 1)
        hit = inside & valid & (voxel_key[slot] == nkey)
        c, a, b = count[slot] * hit, s1[slot] * hit[:, None], s2[slot] * hit[:, None, None]
        d = off.astype(jnp.float32) * cell  # neighbour centre - own centre
        m0 = m0 + c
        m1 = m1 + a + c[:, None] * d
        m2 = (m2 + b + a[:, :, None] * d[None, None, :] + d[None, :, None] * a[:, None, :]
              + c[:, None, None] * (d[:, None] * d[None, :]))
        return (m0, m1, m2), None

    zero = (jnp.zeros(n), jnp.zeros((n, 3)), jnp.zeros((n, 3, 3)))
    (m0, m1, m2), _ = jax.lax.scan(gather, zero, offsets)
    m0 = jnp.maximum(m0, 1.0)
    mean = m1 / m0[:, None]
    cov = m2 / m0[:, None, None] - mean[:, :, None] * mean[:, None, :]
    variation = smallest_eigenvalue(cov) / jnp.maximum(jnp.trace(cov, axis1=-2, axis2=-1), 1e-12)
    return jnp.where(valid, jnp.clip(variation, 0.0, 1.0 / 3.0), 0.0)


def smallest_eigenvalue(A):
    """Smallest eigenvalue ``(...)`` of symmetric ``A (..., 3, 3)``, in closed form (the
    trigonometric solution of the characteristic cubic; ~10x faster than ``eigvalsh`` on CPU)."""
    q = jnp.trace(A, axis1=-2, axis2=-1) / 3.0
    off = A[..., 0, 1] ** 2 + A[..., 0, 2] ** 2 + A[..., 1, 2] ** 2
    diag = (A[..., 0, 0] - q) ** 2 + (A[..., 1, 1] - q) ** 2 + (A[..., 2, 2] - q) ** 2
    p = jnp.sqrt((diag + 2.0 * off) / 6.0)
    safe = jnp.where(p > 0, p, 1.0)
    B = (A - q[..., None, None] * jnp.eye(3, dtype=A.dtype)) / safe[..., None, None]
    det = (B[..., 0, 0] * (B[..., 1, 1] * B[..., 2, 2] - B[..., 1, 2] * B[..., 2, 1])
           - B[..., 0, 1] * (B[..., 1, 0] * B[..., 2, 2] - B[..., 1, 2] * B[..., 2, 0])
           + B[..., 0, 2] * (B[..., 1, 0] * B[..., 2, 1] - B[..., 1, 1] * B[..., 2, 0]))
    r = jnp.clip(det / 2.0, -1.0, 1.0)
    phi = jnp.arccos(r) / 3.0
    return jnp.where(p > 0, q + 2.0 * p * jnp.cos(phi + 2.0 * jnp.pi / 3.0), q)
