"""Pinhole camera (method.md §0, 4, 7): intrinsics pytree, crop, mirror, projection, undistortion.

Camera frame: x right, y down, z forward (metres). Pixel (u, v) = (column, row), in pixels.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from evloc_jax.geometry.se3 import is_concrete


class Intrinsics(NamedTuple):
    """Pinhole intrinsics ``(fx, fy, cx, cy)`` in pixels. A pytree: fields may be arrays of a batch
    shape ``(...)`` (e.g. under ``vmap``)."""

    fx: object
    fy: object
    cx: object
    cy: object

    @classmethod
    def from_array(cls, a) -> Intrinsics:
        """``a (..., 4)`` = [fx, fy, cx, cy] -> Intrinsics with fields of shape ``(...)``."""
        a = jnp.asarray(a)
        if a.shape[-1:] != (4,):
            raise ValueError(f"Intrinsics.from_array: expected (..., 4) [fx, fy, cx, cy], got {a.shape}")
        return cls(a[..., 0], a[..., 1], a[..., 2], a[..., 3])

    def as_array(self):
        """-> ``(..., 4)`` [fx, fy, cx, cy]."""
        return jnp.stack(jnp.broadcast_arrays(*[jnp.asarray(f) for f in self]), axis=-1)


def check_intrinsics(intr: Intrinsics, name: str = "intrinsics") -> None:
    """Raise ValueError unless fx, fy > 0 and all fields are finite (concrete values only)."""
    if not isinstance(intr, Intrinsics):
        raise ValueError(f"{name} must be an Intrinsics(fx, fy, cx, cy), got {type(intr).__name__}")
    if not is_concrete(*intr):
        return
    vals = {k: np.asarray(v, dtype=np.float64) for k, v in intr._asdict().items()}
    for k, v in vals.items():
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name}.{k} is not finite: {v}")
    for k in ("fx", "fy"):
        if np.any(vals[k] <= 0):
            raise ValueError(f"{name}.{k} must be > 0 pixels, got {vals[k]}; check the calibration")


def crop(intr: Intrinsics, top, left) -> Intrinsics:
    """Intrinsics of the image cropped at row ``top``, column ``left``: the principal point moves."""
    return Intrinsics(intr.fx, intr.fy, intr.cx - left, intr.cy - top)


def mirror(intr: Intrinsics, width) -> Intrinsics:
    """Intrinsics after a horizontal mirror of a ``width``-pixel image (points get x -> -x):
    cx -> W - cx (method.md §7, the release's convention)."""
    return Intrinsics(intr.fx, intr.fy, width - intr.cx, intr.cy)


def _bcast(f, like):
    # A field of batch shape (...) broadcast against per-point arrays (..., N).
    return jnp.asarray(f, dtype=like.dtype)[..., None]


def project(X, intr: Intrinsics):
    """Project points ``X (..., N, 3)`` (camera frame, metres) -> (uv ``(..., N, 2)`` float pixels,
    z ``(..., N)`` metres). Points with z <= 0 give meaningless uv; filter on z."""
    X = jnp.asarray(X)
    z = X[..., 2]
    safe = jnp.where(z == 0, 1.0, z)
    u = _bcast(intr.fx, X) * X[..., 0] / safe + _bcast(intr.cx, X)
    v = _bcast(intr.fy, X) * X[..., 1] / safe + _bcast(intr.cy, X)
    return jnp.stack([u, v], axis=-1), z


def back_project(uv, depth, intr: Intrinsics):
    """Pixels ``uv (..., N, 2)`` with ``depth (..., N)`` (z, metres) -> points ``(..., N, 3)``."""
    uv, depth = jnp.asarray(uv), jnp.asarray(depth)
    x = (uv[..., 0] - _bcast(intr.cx, uv)) * depth / _bcast(intr.fx, uv)
    y = (uv[..., 1] - _bcast(intr.cy, uv)) * depth / _bcast(intr.fy, uv)
    return jnp.stack([x, y, depth], axis=-1)


def undistort_pixels(uv, intr: Intrinsics, coeffs, model: str = "radtan") -> np.ndarray:
    """Undistort raw pixel coordinates ``uv (N, 2)`` -> ideal pinhole pixels ``(N, 2)`` (numpy,
    host side, OpenCV). ``model``: "radtan" (M3ED; coeffs k1, k2, p1, p2[, k3]) or "equidistant"
    (MVSEC fisheye; coeffs k1..k4). The output uses the same intrinsics (P = K)."""
    import cv2

    check_intrinsics(intr)
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"undistort_pixels: uv must be (N, 2), got {uv.shape}")
    D = np.asarray(coeffs, dtype=np.float64).reshape(-1)
    K = np.array([[float(intr.fx), 0, float(intr.cx)], [0, float(intr.fy), float(intr.cy)], [0, 0, 1]])
    if len(uv) == 0:
        return uv.copy()
    pts = uv.reshape(-1, 1, 2)
    if model == "radtan":
        if D.size not in (4, 5, 8):
            raise ValueError(f"undistort_pixels: radtan needs 4, 5 or 8 coefficients, got {D.size}")
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
        out = cv2.undistortPoints(pts, K, D, R=None, P=K, criteria=crit)
    elif model == "equidistant":
        if D.size != 4:
            raise ValueError(f"undistort_pixels: equidistant needs 4 coefficients k1..k4, got {D.size}")
        out = cv2.fisheye.undistortPoints(pts, K, D.reshape(4, 1), R=np.eye(3), P=K)
    else:
        raise ValueError(f"undistort_pixels: model must be 'radtan' or 'equidistant', got {model!r}")
    return out.reshape(-1, 2)
