"""Crop and training augmentation (method.md §7), on the host in numpy/OpenCV.

Every transform acts on the three things that must stay consistent: the event frame (H, W, C),
the local map points (N, 3) in the true camera frame, and the intrinsics [fx, fy, cx, cy]:

- mirror: points x -> -x, frame columns reversed, cx -> W - cx. With the truncation convention of
  method.md §4 (pixel j covers [j, j+1)), u -> W - u sends pixel j to W - 1 - j: exactly the flip.
- rotation by ``angle`` about the optical axis: points X -> Rz(angle) X. Their projections move by
  the affine map u' - c = A (u - c), A = diag(fx, fy) R2(angle) diag(1/fx, 1/fy) (exact for any
  fx, fy because Rz keeps z; a rotation about the principal point only when fx == fy). The frame
  is warped with the same A (nearest neighbour, zeros outside), written for pixel centres j + 0.5.
- crop: slice rows/cols, principal point minus the offset.
"""

from __future__ import annotations

import cv2
import numpy as np


def mirror(frame: np.ndarray, points: np.ndarray, intr: np.ndarray):
    """Horizontal mirror: (frame (H,W,C), points (N,3), intr (4,)) -> the same, mirrored."""
    from evloc_jax.geometry.camera import Intrinsics
    from evloc_jax.geometry.camera import mirror as mirror_intrinsics

    width = frame.shape[1]
    pts = np.asarray(points, np.float32) * np.array([-1.0, 1.0, 1.0], np.float32)
    m = mirror_intrinsics(Intrinsics(*np.asarray(intr, np.float64)), width)
    return np.ascontiguousarray(frame[:, ::-1]), pts, np.array(m, np.float64)


def rot_z(angle: float) -> np.ndarray:
    """(3, 3) rotation about the camera z-axis (optical axis) by ``angle`` radians."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_affine(intr: np.ndarray, angle: float) -> np.ndarray:
    """(2, 3) forward pixel-index map of a rotation of the points by ``angle`` about z:
    continuous u' = c + A (u - c), in OpenCV's pixel-centre index coordinates (u = j + 0.5)."""
    fx, fy, cx, cy = np.asarray(intr, np.float64)
    c, s = np.cos(angle), np.sin(angle)
    A = np.array([[c, -s * fx / fy], [s * fy / fx, c]])
    centre = np.array([cx, cy])
    b = A @ (0.5 - centre) + centre - 0.5
    return np.concatenate([A, b[:, None]], axis=1)


def warp_frame(frame: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Warp (H, W, C) by the forward affine (2, 3), nearest neighbour, zeros outside."""
    h, w = frame.shape[:2]
    chans = [cv2.warpAffine(np.ascontiguousarray(frame[..., k]), M, (w, h),
                            flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
             for k in range(frame.shape[-1])]
    return np.stack(chans, axis=-1).astype(frame.dtype)


def rotate(frame: np.ndarray, points: np.ndarray, intr: np.ndarray, angle: float):
    """In-plane rotation by ``angle`` radians: points Rz(angle) X, frame warped alike; the
    intrinsics are unchanged. Returns (frame, points, intr)."""
    if angle == 0.0:
        return frame, np.asarray(points, np.float32), np.asarray(intr, np.float64)
    pts = (np.asarray(points, np.float64) @ rot_z(angle).T).astype(np.float32)
    return warp_frame(frame, rotation_affine(intr, angle)), pts, np.asarray(intr, np.float64)


def crop_offset(height: int, width: int, crop, rng: np.random.Generator | None):
    """(top, left) of a ``crop`` = (h, w) window: uniform when ``rng`` is given (training),
    centred otherwise (test: (60, 160) for 720 x 1280 -> 600 x 960)."""
    ch, cw = int(crop[0]), int(crop[1])
    if ch > height or cw > width:
        raise ValueError(f"crop {ch}x{cw} is larger than the image {height}x{width}; set "
                         f"data.crop to at most [{height}, {width}]")
    if rng is None:
        return (height - ch) // 2, (width - cw) // 2
    return int(rng.integers(0, height - ch + 1)), int(rng.integers(0, width - cw + 1))


def draw(rng: np.random.Generator, mirror_p: float, rotate_deg: float) -> tuple[bool, float]:
    """(mirror?, angle in radians) of one training sample."""
    do_mirror = bool(rng.uniform() < mirror_p)
    angle = float(np.deg2rad(rng.uniform(-rotate_deg, rotate_deg))) if rotate_deg > 0 else 0.0
    return do_mirror, angle
