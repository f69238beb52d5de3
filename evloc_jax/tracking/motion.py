"""The motion model of the tracker: constant velocity on SE(3) (docs/tracking.md).

Poses are ``T_map_cam`` (4, 4) float64, camera -> map (docs/method.md §0). The velocity is the
body-frame twist of the motion between two output poses of the trajectory, the latest one
``T_k`` (time ``t_k``) and the latest one at least ``span_s`` before it ``T_j``:

    xi = log(T_j^-1 T_k) / (t_k - t_j)         (rad/s, m/s; geometry.se3.se3_log)
    T_pred(t) = T_k exp(xi (t - t_k))          (geometry.se3.se3_exp)

so a flight along a screw (constant linear and angular velocity in the camera frame) is predicted
exactly; ``span_s`` = 0, and a trajectory shorter than ``span_s``, is constant position (a
velocity from the first two estimates would carry their noise into every later prediction). A span of several windows
averages the noise of the estimates out of the velocity: the difference of two neighbouring
estimates 50 ms apart carries their whole noise into the prediction.

``blend(T_pred, T_est, gain)`` moves the prediction the share ``gain`` of the way to the estimate
along the geodesic, ``T_pred exp(gain log(T_pred^-1 T_est))``: a constant-gain filter.
"""

from __future__ import annotations

import numpy as np

from evloc_jax.geometry.se3 import se3_exp, se3_log


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _exp(xi: np.ndarray) -> np.ndarray:
    return np.asarray(se3_exp(np.asarray(xi, np.float32)), np.float64)


def _log(T: np.ndarray) -> np.ndarray:
    return np.asarray(se3_log(np.asarray(T, np.float32)), np.float64)


def relative(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """``T_a^-1 T_b``: pose b seen from pose a (float64)."""
    return _inv(np.asarray(T_a, np.float64)) @ np.asarray(T_b, np.float64)


def velocity(times_s, poses, span_s: float) -> np.ndarray:
    """The body-frame twist (6,) = (omega rad/s, nu m/s) of the trajectory's latest pose (module
    docstring); zeros for constant position (one pose, or ``span_s`` = 0)."""
    times = np.asarray(times_s, np.float64)
    poses = np.asarray(poses, np.float64)
    if len(times) != len(poses) or len(times) == 0:
        raise ValueError(f"velocity: need as many times as poses, at least one; got {len(times)} "
                         f"times and {len(poses)} poses")
    if np.any(np.diff(times) <= 0):
        raise ValueError(f"velocity: the pose times must increase, got {times.tolist()[:8]} s")
    if span_s <= 0 or len(times) == 1 or times[-1] - times[0] < span_s - 1e-9:
        return np.zeros(6)  # no baseline of span_s yet: constant position
    older = np.flatnonzero(times <= times[-1] - span_s + 1e-9)  # window times are 50 ms apart: no float slack
    j = int(older[-1]) if len(older) else 0
    dt = times[-1] - times[j]
    # the relative motion in float64, its log in float32 (small, so precise to ~1e-7)
    return _log(relative(poses[j], poses[-1])) / dt


def predict(times_s, poses, t_next_s: float, span_s: float) -> np.ndarray:
    """``T_map_cam`` (4, 4) at ``t_next_s`` from the trajectory so far (module docstring)."""
    times = np.asarray(times_s, np.float64)
    xi = velocity(times, poses, span_s)
    step = float(t_next_s) - float(times[-1])
    last = np.asarray(poses, np.float64)[-1]
    if not np.any(xi):
        return last.copy()
    return last @ _exp(xi * step)


def blend(T_pred: np.ndarray, T_est: np.ndarray, gain: float) -> np.ndarray:
    """The pose the share ``gain`` in [0, 1] of the way from ``T_pred`` to ``T_est``."""
    if gain >= 1.0:
        return np.asarray(T_est, np.float64).copy()
    if gain <= 0.0:
        return np.asarray(T_pred, np.float64).copy()
    return np.asarray(T_pred, np.float64) @ _exp(gain * _log(relative(T_pred, T_est)))


def rotation_deg(R: np.ndarray) -> float:
    """The angle of a rotation (3, 3), degrees."""
    c = (np.trace(np.asarray(R, np.float64)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
