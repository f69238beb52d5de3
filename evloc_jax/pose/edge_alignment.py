"""Edge alignment: refine a pose by moving the map's edges onto the events (an extension).

    options = EdgeAlignment()            # the [edge_align] section of a config
    S_refined, used = refine_poses(S_est, maps_init, event_frames, intrinsics, options)

Not part of the method (docs/method.md) or the paper: a classical refinement after PnP (docs/evaluation.md). Events fire
where the image brightness changes, which in a scene of plain faces is where faces meet or
occlude; those places are the map's edges, the points of high surface variation
(``geometry.surface``). Starting from an estimate ``S`` (initial camera -> true camera, method.md §5),
it minimises over S the robust sum, over the map's edge points visible from S, of the distance
from each projected point to the nearest event pixel:

    cost(S) = sum_i tukey(D(pi(S X_i)); tau),   D = distance transform of the event pixels (px)

with Levenberg-Marquardt steps (reweighted Gauss-Newton, a step kept only when it lowers the
cost) on a left twist, ``S <- exp(xi) S``. The Tukey biweight drops points farther than ``tau``
px from any event (edges that fire none, or that are still far off); ``tau`` shrinks stage by
stage (``px``), and at the start of each stage the visible edge points are
chosen again from the occlusion-filtered depth map at the current estimate (method.md §4: the z-buffer
winners that survive the filter). It only polishes: from the initial pose (±5°, ±0.5 m) it has
no basin to fall into; from the network's PnP estimate it has (docs/results.md).

All functions are jnp with static shapes, one sample at a time; ``align_edges_batch`` vmaps and
``refine_poses`` is the host-side entry (padding, edge selection).
"""

from __future__ import annotations

import dataclasses
import functools
from functools import partial

import jax
import jax.numpy as jnp

from evloc_jax.geometry.camera import Intrinsics
from evloc_jax.geometry.depth import OCCLUSION_KERNEL, OCCLUSION_THRESHOLD, pad_rows, visible_depth_map
from evloc_jax.geometry.se3 import se3_exp
from evloc_jax.geometry.surface import surface_variation


@dataclasses.dataclass(frozen=True)
class EdgeAlignment:
    """The ``[edge_align]`` section. px: the Tukey cut-off of each stage, px (decreasing: coarse
    to fine); steps: Levenberg-Marquardt steps per stage; variation: surface variation above
    which a map point is an edge (``geometry.surface``; 0.04 picks creases in a map with 1 cm
    noise); cell: its voxel edge, m (about 1.5-2 x the map's point spacing; variation and cell
    were chosen on a validation scene, docs/results.md); damping: the initial
    Levenberg-Marquardt damping of each stage, as a share of the mean diagonal of the normal
    matrix; min_points: a step moves only with at least this many edge points inside the
    cut-off. Whether it runs at all is ``localize.edge_align``."""

    px: tuple[float, ...] = (8.0, 6.0, 4.0, 3.0)
    steps: int = 5
    variation: float = 0.04
    cell: float = 0.06
    damping: float = 1e-3
    min_points: int = 10

    def __post_init__(self):
        px = tuple(float(p) for p in self.px)
        object.__setattr__(self, "px", px)
        if not px or any(p <= 0 for p in px):
            raise ValueError(f"edge_align.px = {list(px)} must be a non-empty list of cut-offs > 0 "
                             "pixels, coarse to fine (e.g. [8, 6, 4, 3])")
        if int(self.steps) < 1:
            raise ValueError(f"edge_align.steps = {self.steps} must be >= 1")
        if not 0.0 < float(self.variation) < 1.0 / 3.0:
            raise ValueError(f"edge_align.variation = {self.variation} must lie in (0, 1/3) (a "
                             "surface variation)")
        if float(self.cell) <= 0:
            raise ValueError(f"edge_align.cell = {self.cell} must be > 0 m")
        if not float(self.damping) > 0 or int(self.min_points) < 1:
            raise ValueError(f"edge_align.damping must be > 0 and edge_align.min_points >= 1, got "
                             f"{self.damping} and {self.min_points}")


@jax.jit
def distance_to_events(event_mask):
    """Euclidean distance ``(H, W)`` float32, px, from every pixel to the nearest True pixel of
    ``event_mask (H, W)``; with no True pixel at all, H + W everywhere. Exact: squared distances
    by two separable min-plus passes (along rows, then columns), O(H W (H + W)) work and, mapped
    over 16 lines at a time, O(16 max(H, W)^2) memory."""
    mask = jnp.asarray(event_mask, bool)
    h, w = mask.shape
    f = jnp.where(mask, 0.0, float((h + w) ** 2))

    def lower_envelope(lines):  # (n, L) -> (n, L): min over l' of (l - l')^2 + lines[l']
        pos = jnp.arange(lines.shape[-1], dtype=jnp.float32)
        square = (pos[:, None] - pos[None, :]) ** 2
        return jax.lax.map(lambda line: jnp.min(square + line[None, :], axis=-1), lines,
                           batch_size=16)

    g = lower_envelope(f)  # along each row
    d2 = lower_envelope(g.T).T  # then along each column
    return jnp.sqrt(jnp.minimum(d2, float(h + w) ** 2))


def _bilinear(image, u, v):
    """``image (H, W)`` at float pixels ``u, v (N,)`` (clamped to the image), bilinear."""
    h, w = image.shape
    u = jnp.clip(u, 0.0, w - 1.001)
    v = jnp.clip(v, 0.0, h - 1.001)
    u0, v0 = jnp.floor(u).astype(jnp.int32), jnp.floor(v).astype(jnp.int32)
    a, b = u - u0, v - v0
    return (image[v0, u0] * (1 - a) * (1 - b) + image[v0, u0 + 1] * a * (1 - b)
            + image[v0 + 1, u0] * (1 - a) * b + image[v0 + 1, u0 + 1] * a * b)


def _residuals(S, points, use_point, dist, intr, tau):
    """Projections of ``points`` under S: (Y (N, 3), z = Y's depth clamped to >= 1 mm (so that
    the Jacobian stays finite), u, v, r = distance to the nearest event px, use = seen, in view
    and within the cut-off ``tau``)."""
    h, w = dist.shape
    Y = points @ S[:3, :3].T + S[:3, 3]
    z = jnp.maximum(Y[:, 2], 1e-3)
    u = intr.fx * Y[:, 0] / z + intr.cx
    v = intr.fy * Y[:, 1] / z + intr.cy
    r = _bilinear(dist, u, v)
    inside = use_point & (Y[:, 2] > 0.1) & (u >= 0) & (u < w - 1) & (v >= 0) & (v < h - 1)
    return Y, z, u, v, r, inside & (r < tau)


def _tukey_cost(r, use, use_point, tau):
    """Sum of Tukey's rho over the seen edge points: r >= tau (or out of view) costs tau^2 / 6."""
    rho = tau**2 / 6.0 * (1.0 - (1.0 - jnp.minimum(r / tau, 1.0) ** 2) ** 3)
    return jnp.sum(jnp.where(use, rho, tau**2 / 6.0) * use_point)


def _levenberg_marquardt_step(S, lam, points, use_point, dist, grad_u, grad_v, intr, tau,
                              options):
    """One Levenberg-Marquardt step of the Tukey cost (iteratively reweighted Gauss-Newton on a
    left twist); the step is taken only when it lowers the cost (then the damping ``lam`` falls
    3x, else it rises 4x). Returns (S', lam', points used)."""
    Y, z, u, v, r, use = _residuals(S, points, use_point, dist, intr, tau)
    x, y = Y[:, 0], Y[:, 1]
    weight = jnp.where(use, (1.0 - (r / tau) ** 2) ** 2, 0.0)
    gu, gv = _bilinear(grad_u, u, v), _bilinear(grad_v, u, v)
    zero = jnp.zeros_like(z)
    # d(u, v) / d(omega, nu) for Y <- exp(xi) Y (left twist: omega rotation, nu translation)
    du = jnp.stack([-intr.fx * x * y / z**2, intr.fx * (1 + x**2 / z**2), -intr.fx * y / z,
                    intr.fx / z, zero, -intr.fx * x / z**2], axis=1)
    dv = jnp.stack([-intr.fy * (1 + y**2 / z**2), intr.fy * x * y / z**2, intr.fy * x / z,
                    zero, intr.fy / z, -intr.fy * y / z**2], axis=1)
    J = gu[:, None] * du + gv[:, None] * dv
    Jw = J * weight[:, None]
    H = Jw.T @ J
    g = Jw.T @ r
    xi = -jnp.linalg.solve(H + (lam * jnp.trace(H) / 6.0 + 1e-9) * jnp.eye(6), g)
    S_new = se3_exp(xi) @ S
    *_, r_new, use_new = _residuals(S_new, points, use_point, dist, intr, tau)
    n_used = jnp.sum(use)
    better = ((_tukey_cost(r_new, use_new, use_point, tau) < _tukey_cost(r, use, use_point, tau))
              & (n_used >= options.min_points))
    S = jnp.where(better, S_new, S)
    lam = jnp.clip(jnp.where(better, lam / 3.0, lam * 4.0), 1e-6, 1e4)
    return S, lam, n_used


@partial(jax.jit, static_argnames=("options", "kernel", "threshold"))
def align_edges(S, points, valid, edge_index, edge_valid, event_mask, intr: Intrinsics,
                options: EdgeAlignment, kernel: int = OCCLUSION_KERNEL,
                threshold: float = OCCLUSION_THRESHOLD):
    """Refine the estimate ``S (4, 4)`` (initial camera -> true camera) against an event frame.

    Args:
        S: (4, 4) float32, the estimate to refine (e.g. PnP's).
        points: (N, 3) float32, the local map in the initial camera frame, metres (the frame the
            depth input was projected in); all of it decides what is visible.
        valid: (N,) bool.
        edge_index: (K,) int32, the rows of ``points`` that are edges
            (``surface_variation(...) > options.variation``); edge_valid: (K,) bool, padding False.
        event_mask: (H, W) bool, the pixels with events (the network's event frame != 0); pixel
            (row v, column u) is centred on the projection (u, v), as in OpenCV and the simulator.
        intr: the image's intrinsics (crop-adjusted when the frame is a crop).
        kernel, threshold: the occlusion filter (method.md §4) that decides what is visible.
    Returns:
        (S refined (4, 4), edge points used in the last step (int)).
    """
    h, w = event_mask.shape
    dist = distance_to_events(event_mask)
    grad_v, grad_u = jnp.gradient(dist)
    edge_points = points[edge_index]

    def stage(carry, tau):
        S, _ = carry
        Y = points @ S[:3, :3].T + S[:3, 3]
        _, index = visible_depth_map(Y, valid, intr, h, w, kernel=kernel, threshold=threshold)
        seen = jnp.zeros(points.shape[0], bool).at[index.reshape(-1)].set(True, mode="drop")
        use_point = seen[edge_index] & edge_valid

        def step(carry, _):
            S, lam, _ = carry
            return _levenberg_marquardt_step(S, lam, edge_points, use_point, dist, grad_u,
                                             grad_v, intr, tau, options), None

        carry, _ = jax.lax.scan(step, (S, jnp.float32(options.damping), jnp.int32(0)), None,
                                length=int(options.steps))
        return (carry[0], carry[2]), None

    taus = jnp.asarray(options.px, jnp.float32)
    (S, used), _ = jax.lax.scan(stage, (jnp.asarray(S, jnp.float32), jnp.int32(0)), taus)
    return S, used


@functools.cache
def _batched(options: EdgeAlignment, kernel: int, threshold: float):
    return jax.jit(jax.vmap(partial(align_edges, options=options, kernel=kernel,
                                    threshold=threshold)))


def align_edges_batch(S, points, valid, edge_index, edge_valid, event_mask, intr: Intrinsics,
                      options: EdgeAlignment, kernel: int = OCCLUSION_KERNEL,
                      threshold: float = OCCLUSION_THRESHOLD):
    """``align_edges`` over a leading batch axis B of every argument (intrinsics with (B,)
    fields), one compilation per options and shapes. Returns (S (B, 4, 4), used (B,))."""
    return _batched(options, int(kernel), float(threshold))(S, points, valid, edge_index,
                                                            edge_valid, event_mask, intr)


_variation_batch = jax.jit(jax.vmap(surface_variation, in_axes=(0, 0, None)))


def refine_poses(S, points_init, event_frames, intrinsics, options: EdgeAlignment, *,
                 kernel: int = OCCLUSION_KERNEL, threshold: float = OCCLUSION_THRESHOLD):
    """Host-side ``align_edges_batch`` over a list of samples of any point counts.

    Args:
        S: (B, 4, 4) estimates (initial camera -> true camera).
        points_init: B arrays (N_i, 3), each sample's local map in its initial camera frame, m.
        event_frames: (B, H, W, C) the network's event input (an event pixel is any channel != 0).
        intrinsics: (B, 4) [fx, fy, cx, cy] of the (H, W) frames.
        kernel, threshold: the occlusion filter (method.md §4).
    Returns:
        (S refined (B, 4, 4) float64, used (B,) int: edge points in each sample's last step).
    The maps are padded to one power-of-two size per call (``geometry.depth.points_bucket``), so
    a run compiles once per size.
    """
    import numpy as np

    S = np.asarray(S, np.float64)
    frames = np.asarray(event_frames)
    if S.ndim != 3 or S.shape[1:] != (4, 4) or len(points_init) != len(S) or len(frames) != len(S):
        raise ValueError(f"refine_poses: need S (B, 4, 4), B maps and B frames; got {S.shape}, "
                         f"{len(points_init)} maps, {frames.shape}")
    points, valid = pad_rows(points_init)
    variation = np.asarray(_variation_batch(points, valid, float(options.cell)))
    edges = [np.flatnonzero(valid[i] & (variation[i] > options.variation)) for i in range(len(S))]
    edge_index, edge_valid = pad_rows(edges, dtype=np.int32, minimum=256)
    intr = Intrinsics(*np.asarray(intrinsics, np.float32).T)
    mask = np.any(frames != 0, axis=-1)
    S_ref, used = align_edges_batch(jnp.asarray(S, jnp.float32), points, valid, edge_index,
                                    edge_valid, mask, intr, options, kernel, threshold)
    return np.asarray(S_ref, np.float64), np.asarray(used, np.int64)
