"""The gate: whether the tracker accepts a window's estimate (docs/tracking.md).

An estimate is accepted when the window was localised (events, a map in view, PnP succeeded;
``pose.localize``), PnP kept at least ``min_inliers`` inliers, the median reprojection error of
the window's flow matches at the estimate is at most ``max_residual_px`` (``search_max_residual_px``
while searching), and the correction from
the prediction (the camera's move and turn) is at most ``max_jump_m`` / ``max_jump_deg`` while
tracking, ``search_jump_m`` / ``search_jump_deg`` while searching (the first window, or lost),
and, where the probe runs (``max_probe_ratio`` / ``search_max_probe_ratio`` finite), the
estimate from the probe's start agrees with it: ``probe_ratio`` at most that limit.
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
    # "" when accepted, else "not localised: <why>", "inliers", "residual", "jump" or "probe"
    # (and "fit": the tracker's rejection of an estimate that passed here but is an outlier of
    # the motion fit)
    kind: str


def gate(cfg, *, status: str, inliers: int, residual_px: float, jump_m: float, jump_deg: float,
         searching: bool, probe_ratio: float | None = None) -> Decision:
    """The decision for one window; ``cfg`` is the ``[track]`` section (``TrackConfig``);
    ``probe_ratio`` (``probe_ratio()``, NaN when the probe's window was not localised) is tested
    where the probe runs (``probing``)."""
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
    limit = cfg.search_max_probe_ratio if searching else cfg.max_probe_ratio
    if probing(cfg, searching) and not (probe_ratio is not None and probe_ratio <= limit):
        return Decision(False, f"probe ratio {probe_ratio:.2f} > {limit:g}" if
                        probe_ratio is not None and np.isfinite(probe_ratio) else
                        "the probe's window was not localised", "probe")
    return Decision(True, "accepted", "")


def probing(cfg, searching: bool) -> bool:
    """Whether a window of this state (searching or tracking) is localised from the probe's
    start too: where its limit is finite."""
    return bool(np.isfinite(cfg.search_max_probe_ratio if searching else cfg.max_probe_ratio))


def probe_offset(cfg) -> np.ndarray:
    """The probe's start relative to the prediction (4, 4), predicted camera -> probe camera
    pose: the camera moved by ``probe_m`` along (1, 1, 1) / sqrt(3) and turned by ``probe_deg``
    about (1, -1, 1) / sqrt(3)."""
    axis = np.array([1.0, -1.0, 1.0]) / np.sqrt(3.0)
    a = np.radians(cfg.probe_deg)
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    D = np.eye(4)
    D[:3, :3] = np.eye(3) + np.sin(a) * K + (1.0 - np.cos(a)) * K @ K
    D[:3, 3] = cfg.probe_m * np.ones(3) / np.sqrt(3.0)
    return D


def probe_ratio(cfg, T_est: np.ndarray, T_probe_est: np.ndarray) -> float:
    """How far the two estimates (camera -> map, 4 x 4) of a window, from the prediction and from
    the probe's start, are apart, in the probe's size: ``|(d / probe_m, a / probe_deg)| /
    sqrt(2)`` with d the distance of the camera positions (m) and a the angle between them (deg).
    0: the estimator lands at the same pose from both starts; 1: it moved with its start."""
    T_est, T_probe_est = np.asarray(T_est, np.float64), np.asarray(T_probe_est, np.float64)
    d = float(np.linalg.norm(T_est[:3, 3] - T_probe_est[:3, 3]))
    a = rotation_deg(T_est[:3, :3].T @ T_probe_est[:3, :3])
    return float(np.hypot(d / cfg.probe_m, a / cfg.probe_deg) / np.sqrt(2.0))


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
