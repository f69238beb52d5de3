"""Ground-truth event-depth flow between the initial and the true pose (method.md §5, 6).

The local map is given in the true camera frame; the initial camera sees ``X_init = S^-1 X_true``.
Both views are z-buffered and occlusion-filtered (``visible_depth_map``); a point that wins its
pixel and survives the filter in both views gets ``flow = uv_true - uv_init`` written at its pixel
of the initial-pose depth map. Everything is jnp, one sample at a time, vmappable.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from evloc_jax.geometry.camera import Intrinsics, check_intrinsics
from evloc_jax.geometry.depth import (
    OCCLUSION_KERNEL,
    OCCLUSION_THRESHOLD,
    _check_size,
    check_points,
    pixel_indices,
    visible_depth_map,
)
from evloc_jax.geometry.se3 import check_se3, invert_transform, transform_points


class FlowTarget(NamedTuple):
    """flow ``(H, W, 2)`` float32 [du, dv] pixels (0 where not kept); mask ``(H, W)`` bool (the
    pixels that count in the loss); depth ``(H, W)`` float32 metres: the filtered initial-pose depth
    map (the network's depth input before division by the max depth)."""

    flow: jax.Array
    mask: jax.Array
    depth: jax.Array


def _clean(points, valid):
    # Padded (invalid) slots may hold anything, NaN included: zero them so that no NaN reaches a
    # gradient through the gathers below (0 * NaN = NaN in the backward pass).
    return jnp.where(valid[:, None], points, 0.0)


@jax.jit
def initial_view(points_true, S):
    """``(N, 3)`` float32: points of the true camera frame as the initial camera sees them,
    ``X_init = S^-1 X_true`` (method.md §5); the computation the targets below make, so that a
    depth map projected from it is the target's initial depth map, bit for bit."""
    return transform_points(invert_transform(jnp.asarray(S, jnp.float32)),
                            jnp.asarray(points_true, jnp.float32))


def _visibility(points_true, valid, S, intr, height, width, kernel, threshold):
    """Integer pipeline shared by both targets.

    Returns (keep_pix (H, W) bool: the initial-pose pixel holds a point visible in both views;
    idx (H, W) int32 winner index in the initial view (0 where not kept); depth_init (H, W);
    points_init (N, 3)).
    """
    n = points_true.shape[0]
    points_init = initial_view(points_true, S)
    depth_t, index_t = visible_depth_map(points_true, valid, intr, height, width,
                                         kernel=kernel, threshold=threshold)
    depth_i, index_i = visible_depth_map(points_init, valid, intr, height, width,
                                         kernel=kernel, threshold=threshold)
    # Per point: does it own a pixel after filtering in the true view?
    seen_t = jnp.zeros((n + 1,), bool).at[jnp.where(index_t >= 0, index_t, n).ravel()].set(True)
    idx = jnp.where(index_i >= 0, index_i, 0)
    keep = (index_i >= 0) & seen_t[idx]
    return keep, jnp.where(keep, idx, 0), depth_i, points_init


def _finish(flow, keep, depth, max_flow):
    nonzero = (flow[..., 0] != 0) | (flow[..., 1] != 0)
    norm = jnp.sqrt(jnp.sum(flow * flow, axis=-1))
    mask = keep & nonzero & (norm < max_flow)
    flow = jnp.where(keep[..., None], flow, 0.0)
    return FlowTarget(flow, mask, depth)


@partial(jax.jit, static_argnames=("height", "width", "kernel"))
def _target_flow(points_true, valid, S, intr, height, width, kernel, threshold, max_flow):
    points_true = _clean(points_true, valid)
    keep, idx, depth_i, _ = _visibility(points_true, valid, S, intr, height, width, kernel,
                                        threshold)
    flat_t, _, _, _ = pixel_indices(points_true, valid, intr, height, width)
    row_t, col_t = flat_t // width, flat_t % width
    rows = jnp.arange(height, dtype=jnp.int32)[:, None]
    cols = jnp.arange(width, dtype=jnp.int32)[None, :]
    # Integer pixels of method.md §4: the initial pixel is where the point sits in depth_init.
    du = (col_t[idx] - cols).astype(jnp.float32)
    dv = (row_t[idx] - rows).astype(jnp.float32)
    return _finish(jnp.stack([du, dv], axis=-1), keep, depth_i, max_flow)


@partial(jax.jit, static_argnames=("height", "width", "kernel"))
def _target_flow_float(points_true, valid, S, intr, height, width, kernel, threshold, max_flow):
    sg = jax.lax.stop_gradient
    points_true = _clean(points_true, valid)
    keep, idx, depth_i, _ = _visibility(sg(points_true), valid, sg(S), intr, height, width,
                                        kernel, threshold)
    keep, idx = sg(keep), sg(idx)
    # Float projections, differentiable w.r.t. S and the points.
    pts_init = transform_points(invert_transform(S), points_true)
    p_t, p_i = points_true[idx], pts_init[idx]  # (H, W, 3)
    safe = lambda z: jnp.where(keep, z, 1.0)
    fx, fy = jnp.asarray(intr.fx, p_t.dtype), jnp.asarray(intr.fy, p_t.dtype)
    du = fx * (p_t[..., 0] / safe(p_t[..., 2]) - p_i[..., 0] / safe(p_i[..., 2]))
    dv = fy * (p_t[..., 1] / safe(p_t[..., 2]) - p_i[..., 1] / safe(p_i[..., 2]))
    return _finish(jnp.stack([du, dv], axis=-1), keep, depth_i, max_flow)


def _check(points_true, valid, S, intr, height, width, kernel, max_flow):
    check_points(points_true, valid, "points_true")
    check_se3(S, "perturbation S")
    if np.shape(S) != (4, 4):
        raise ValueError(f"perturbation S must be (4, 4) (vmap for a batch), got {np.shape(S)}")
    check_intrinsics(intr)
    _check_size(height, width)
    if not isinstance(kernel, (int, np.integer)) or kernel < 1:
        raise ValueError(f"kernel must be a Python int >= 1, got {kernel!r}")
    if not isinstance(max_flow, jax.core.Tracer) and not max_flow > 0:
        raise ValueError(f"max_flow must be > 0 pixels, got {max_flow}")


def target_flow(points_true, valid, S, intr: Intrinsics, height: int, width: int, *,
                kernel: int = OCCLUSION_KERNEL, threshold: float = OCCLUSION_THRESHOLD,
                max_flow: float = 400.0) -> FlowTarget:
    """Ground-truth flow (method.md §6) with the integer pixels of method.md §4.

    points_true ``(N, 3)`` metres in the true camera frame, valid ``(N,)`` bool, S ``(4, 4)`` the
    perturbation (initial camera sees ``S^-1 X``). flow[v, u] = (u_true - u, v_true - v) for each
    initial-pose pixel (u, v) holding a point visible in both views; mask = flow != 0 (either
    component) and |flow| < max_flow. An empty view gives zero flow and an empty mask.
    """
    _check(points_true, valid, S, intr, height, width, kernel, max_flow)
    return _target_flow(jnp.asarray(points_true), jnp.asarray(valid, bool), jnp.asarray(S), intr,
                        height, width, kernel, threshold, max_flow)


def target_flow_float(points_true, valid, S, intr: Intrinsics, height: int, width: int, *,
                      kernel: int = OCCLUSION_KERNEL, threshold: float = OCCLUSION_THRESHOLD,
                      max_flow: float = 400.0) -> FlowTarget:
    """Like ``target_flow`` but flow = float projection of the true view minus float projection
    of the initial view, differentiable w.r.t. S (and the points). Which pixels hold a flow
    (visibility, winners, mask's support) comes from the integer pipeline under stop_gradient.
    Used by the differentiable OAM (``oam_gradient = "through"``)."""
    _check(points_true, valid, S, intr, height, width, kernel, max_flow)
    return _target_flow_float(jnp.asarray(points_true), jnp.asarray(valid, bool), jnp.asarray(S),
                              intr, height, width, kernel, threshold, max_flow)
