"""The gate: whether the tracker accepts a window's estimate (docs/tracking.md).

An estimate is accepted when the window was localised (events, a map in view, PnP succeeded;
``pose.localize``), PnP kept at least ``min_inliers`` inliers, the median reprojection error of
the window's flow matches at the estimate is at most ``max_residual_px`` (``search_max_residual_px``
while searching), and the correction from
the prediction (the camera's move and turn) is at most ``max_jump_m`` / ``max_jump_deg`` while
tracking, ``search_jump_m`` / ``search_jump_deg`` while searching (the first window, or lost).
A rejected window keeps the prediction. The thresholds are the ``[track]`` section.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from evloc_jax.pose.pnp import correspondences
from evloc_jax.tracking.motion import rotation_deg


class Decision(NamedTuple):
    accepted: bool
    reason: str  # "accepted", or the first test that failed, with its numbers
    # "" when accepted, else "not localised: <why>", "inliers", "residual" or "jump" (and "fit":
    # the tracker's rejection of an estimate that passed here but is an outlier of the motion fit)
    kind: str


def gate(cfg, *, status: str, inliers: int, residual_px: float, jump_m: float, jump_deg: float,
         searching: bool) -> Decision:
    """The decision for one window; ``cfg`` is the ``[track]`` section (``TrackConfig``)."""
    if status != "ok":
        return Decision(False, status, f"not localised: {status.split(' (')[0]}")
    if inliers < cfg.min_inliers:
        return Decision(False, f"{inliers} inliers < {cfg.min_inliers}", "inliers")
    limit_px = cfg.search_max_residual_px if searching else cfg.max_residual_px
    if not residual_px <= limit_px:  # NaN fails too
        return Decision(False, f"residual {residual_px:.2f} px > {limit_px:g}", "residual")
    limit_m = cfg.search_jump_m if searching else cfg.max_jump_m
    limit_deg = cfg.search_jump_deg if searching else cfg.max_jump_deg
    if not jump_m <= limit_m:
        return Decision(False, f"jump {100 * jump_m:.1f} cm > {100 * limit_m:g}", "jump")
    if not jump_deg <= limit_deg:
        return Decision(False, f"jump {jump_deg:.2f} deg > {limit_deg:g}", "jump")
    return Decision(True, "accepted", "")


def jump(S: np.ndarray) -> tuple[float, float]:
    """The correction S (predicted camera -> estimated camera, docs/method.md §5) as the camera's
    move (m) and turn (deg): the estimated camera sits at ``-R^T t`` in the predicted one."""
    S = np.asarray(S, np.float64)
    return float(np.linalg.norm(S[:3, :3].T @ S[:3, 3])), rotation_deg(S[:3, :3])


def residual(flow: np.ndarray, depth_m: np.ndarray, intrinsics, S: np.ndarray) -> float:
    """The median distance (px) between the flow's matches (docs/method.md §10: integer event
    pixels, so their centres ``+ 0.5`` are compared) and the projections of their 3D points at the
    estimate ``S``; NaN without a match or with every point behind the camera."""
    points2d, points3d = correspondences(flow, depth_m, intrinsics)
    if len(points2d) == 0:
        return float("nan")
    S = np.asarray(S, np.float64)
    X = points3d @ S[:3, :3].T + S[:3, 3]
    front = X[:, 2] > 1e-6
    if not front.any():
        return float("nan")
    fx, fy, cx, cy = np.asarray(intrinsics, np.float64).reshape(4)
    u = fx * X[front, 0] / X[front, 2] + cx
    v = fy * X[front, 1] / X[front, 2] + cy
    d = np.hypot(u - (points2d[front, 0] + 0.5), v - (points2d[front, 1] + 0.5))
    return float(np.median(d))
