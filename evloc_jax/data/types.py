"""The records every reader returns: one camera's calibration and one window of events."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class CameraCalib(NamedTuple):
    """Calibration of one event camera: intrinsics (4,) [fx, fy, cx, cy] pixels, distortion model
    name and coefficients, resolution, and ``T_cam_lidar`` (4, 4) float64 (LiDAR -> this camera)."""

    intrinsics: np.ndarray
    distortion_model: str
    distortion_coeffs: np.ndarray
    width: int
    height: int
    T_cam_lidar: np.ndarray


class EventWindow(NamedTuple):
    """Events of one window: x, y (N,) int32 pixels, t (N,) int64 us, p (N,) int8 0/1, and the
    window ``(t_start, t_end]`` in us."""

    x: np.ndarray
    y: np.ndarray
    t: np.ndarray
    p: np.ndarray
    t_start: int
    t_end: int
