"""Pose from flow: event-depth flow -> 2D-3D correspondences -> PoseLib PnP (method.md §10).

Runs on the host (numpy + PoseLib). Conventions (method.md §0): pixels (u, v) = (column, row), metres,
camera x right, y down, z forward.

The initial-pose depth map gives, for every non-empty pixel (u, v), a 3D point in the initial
camera frame (back-projection of (u, v, depth)); the flow moves that pixel to its match in the
event image, which sees the scene from the true pose. PnP on these pairs gives the rigid motion
``S`` with ``x_true = R X_init + t``: the perturbation of method.md §5 that the method must recover.

Integer matches (as the release): the match is ``trunc(u + du), trunc(v + dv)``, the float sum
computed exactly (float64) and truncated towards zero, so a sum in (-1, 0) becomes 0 and stays
inside the image; a match is kept when ``0 <= column < W`` and ``0 <= row < H`` after truncation.
A non-finite flow value drops its pixel like a match outside the image. The 2D point handed to
PoseLib is the integer match itself, the 3D point the back-projection of the integer depth pixel
(no half-pixel shift): both coordinates are truncated, which bounds the accuracy that a perfect
flow can reach to the sub-pixel noise of truncation (see docs/pose.md).
"""

from __future__ import annotations

import dataclasses
import os
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np
import poselib

# Robust losses that PoseLib 2.0.5 knows; an unknown name silently falls back to CAUCHY there,
# so it is rejected here instead.
LOSSES = ("TRIVIAL", "TRUNCATED", "HUBER", "CAUCHY", "TRUNCATED_LE_ZACH")
CAMERA_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")


@dataclasses.dataclass(frozen=True)
class PnPOptions:
    """Options of the PnP solve. Defaults: method.md §10 (12 px, Huber with scale 1, fixed seed).

    RANSAC: ``max_reproj_error`` (pixels), ``seed``, ``max_iterations``, ``min_iterations``,
    ``success_prob``. Final refinement (bundle adjustment on the inliers): ``loss`` (one of
    ``LOSSES``), ``loss_scale`` (pixels), ``refine_iterations``. ``min_matches``: fewer
    correspondences than this make the sample an outlier without calling the solver (at least 4).
    ``camera_model``: "PINHOLE" (fx, fy, cx, cy) or "SIMPLE_PINHOLE" (f = (fx + fy) / 2, cx, cy).
    The iteration counts default to PoseLib 2.0.5's own defaults, written out so that every
    option reaching PoseLib is explicit.
    """

    max_reproj_error: float = 12.0
    loss: str = "HUBER"
    loss_scale: float = 1.0
    seed: int = 0
    max_iterations: int = 100_000
    min_iterations: int = 1000
    success_prob: float = 0.9999
    refine_iterations: int = 100
    min_matches: int = 4
    camera_model: str = "PINHOLE"

    def __post_init__(self):
        if not self.max_reproj_error > 0:
            raise ValueError(f"PnPOptions.max_reproj_error must be > 0 pixels, got {self.max_reproj_error}")
        if not self.loss_scale > 0:
            raise ValueError(f"PnPOptions.loss_scale must be > 0 pixels, got {self.loss_scale}")
        if self.loss.upper() not in LOSSES:
            raise ValueError(f"PnPOptions.loss must be one of {LOSSES}, got {self.loss!r}")
        if self.camera_model not in CAMERA_MODELS:
            raise ValueError(f"PnPOptions.camera_model must be one of {CAMERA_MODELS}, got {self.camera_model!r}")
        if self.min_matches < 4:
            raise ValueError(f"PnPOptions.min_matches must be >= 4, got {self.min_matches}")
        if not 0 < self.success_prob < 1:
            raise ValueError(f"PnPOptions.success_prob must be in (0, 1), got {self.success_prob}")
        if self.min_iterations < 0 or self.max_iterations < max(1, self.min_iterations):
            raise ValueError(
                "PnPOptions needs 0 <= min_iterations <= max_iterations and max_iterations >= 1, got "
                f"{self.min_iterations}, {self.max_iterations}"
            )
        if self.refine_iterations < 0:
            raise ValueError(f"PnPOptions.refine_iterations must be >= 0, got {self.refine_iterations}")

    def ransac_dict(self) -> dict:
        """The RANSAC options for PoseLib, each key checked against the installed binding."""
        return checked_options(
            {
                "max_reproj_error": float(self.max_reproj_error),
                "seed": int(self.seed),
                "max_iterations": int(self.max_iterations),
                "min_iterations": int(self.min_iterations),
                "success_prob": float(self.success_prob),
            },
            dict(poselib.RansacOptions()),
            "poselib.RansacOptions",
        )

    def bundle_dict(self) -> dict:
        """The refinement options for PoseLib, each key checked against the installed binding."""
        return checked_options(
            {
                "loss_type": self.loss.upper(),
                "loss_scale": float(self.loss_scale),
                "max_iterations": int(self.refine_iterations),
            },
            dict(poselib.BundleOptions()),
            "poselib.BundleOptions",
        )


def checked_options(options: dict, known: dict, name: str) -> dict:
    """Return ``options`` unchanged after checking that every key exists in ``known``.

    PoseLib's binding ignores an unknown key without a word, so a misspelt option would silently
    keep its default; this raises ValueError instead, naming the key and the known ones.
    """
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise ValueError(
            f"{name} of the installed poselib {getattr(poselib, '__version__', '?')} has no option(s) "
            f"{unknown}; known: {sorted(known)}. Fix the option name or the poselib version."
        )
    return dict(options)


class PnPResult(NamedTuple):
    """One PnP solve.

    pose: (4, 4) float64, ``S_est`` mapping initial-camera points into the true camera
        (``x = R X + t``, metres). On failure (``success`` False) it is the identity: no
        correction, the initial pose stands.
    success: False when there were fewer than ``min_matches`` correspondences, the solver raised,
        returned a non-finite pose, or kept fewer than ``min_matches`` inliers (an outlier of
        method.md §10).
    num_matches: correspondences handed to the solver (after dropping and de-duplication).
    num_inliers: RANSAC inliers reported by PoseLib (0 on failure before the solve).
    """

    pose: np.ndarray
    success: bool
    num_matches: int
    num_inliers: int


def intrinsics_array(intrinsics) -> np.ndarray:
    """(..., 4) float64 [fx, fy, cx, cy] from an ``Intrinsics`` NamedTuple or an array-like."""
    if all(hasattr(intrinsics, f) for f in ("fx", "fy", "cx", "cy")):
        fields = [np.asarray(getattr(intrinsics, f), np.float64) for f in ("fx", "fy", "cx", "cy")]
        arr = np.stack(np.broadcast_arrays(*fields), axis=-1)
    else:
        arr = np.asarray(intrinsics, np.float64)
    if arr.shape[-1:] != (4,):
        raise ValueError(f"intrinsics must be [fx, fy, cx, cy] with last axis 4, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr[..., :2] <= 0):
        raise ValueError(f"intrinsics must be finite with fx, fy > 0, got {arr.tolist()}")
    return arr


def _check_pair(flow: np.ndarray, depth: np.ndarray) -> None:
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W) metres, got shape {depth.shape}")
    if flow.shape != depth.shape + (2,):
        raise ValueError(f"flow must be (H, W, 2) = {depth.shape + (2,)} like depth, got shape {flow.shape}")
    if not np.all(np.isfinite(depth)) or np.any(depth < 0):
        raise ValueError("depth must be finite and >= 0 metres (0 = empty pixel)")


def correspondences(flow, depth, intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """2D-3D correspondences from a flow field and the initial-pose depth map (method.md §10).

    Args:
        flow: (H, W, 2) [du, dv] pixels, from the depth image towards the event image.
        depth: (H, W) metres in the initial camera, 0 = empty.
        intrinsics: [fx, fy, cx, cy] (crop-adjusted) or an ``Intrinsics``.
    Returns:
        points2d: (M, 2) float64 integer-valued event-image pixels (column, row).
        points3d: (M, 3) float64 metres, initial camera frame.
        Rows are ordered by event pixel (row-major). When several depth pixels land on one event
        pixel, the smallest depth wins; exact depth ties go to the first depth pixel in row-major
        order.
    """
    flow = np.asarray(flow)
    depth = np.asarray(depth)
    _check_pair(flow, depth)
    fx, fy, cx, cy = intrinsics_array(intrinsics).reshape(4)
    height, width = depth.shape

    rows, cols = np.nonzero(depth > 0)  # row-major order
    z = depth[rows, cols].astype(np.float64)
    f = flow[rows, cols].astype(np.float64)
    with np.errstate(invalid="ignore"):
        mu = np.trunc(cols + f[:, 0])  # exact float64 sum, truncated towards zero
        mv = np.trunc(rows + f[:, 1])
        keep = np.isfinite(mu) & np.isfinite(mv) & (mu >= 0) & (mu < width) & (mv >= 0) & (mv < height)
    rows, cols, z, mu, mv = rows[keep], cols[keep], z[keep], mu[keep], mv[keep]

    # z-buffer on the event image: sort by (event pixel, depth), keep the first of each pixel.
    key = mv.astype(np.int64) * width + mu.astype(np.int64)
    order = np.lexsort((z, key))  # stable: equal depths keep row-major order
    _, first = np.unique(key[order], return_index=True)
    pick = order[first]

    points2d = np.stack([mu[pick], mv[pick]], axis=-1)
    zp = z[pick]
    points3d = np.stack([(cols[pick] - cx) / fx * zp, (rows[pick] - cy) / fy * zp, zp], axis=-1)
    return points2d, points3d


def camera_dict(intrinsics, width: int, height: int, model: str = "PINHOLE") -> dict:
    """PoseLib camera dict for pinhole intrinsics [fx, fy, cx, cy] and an image of W x H pixels."""
    fx, fy, cx, cy = (float(v) for v in intrinsics_array(intrinsics).reshape(4))
    if model == "SIMPLE_PINHOLE":
        params = [(fx + fy) / 2, cx, cy]
    elif model == "PINHOLE":
        params = [fx, fy, cx, cy]
    else:
        raise ValueError(f"camera model must be one of {CAMERA_MODELS}, got {model!r}")
    return {"model": model, "width": int(width), "height": int(height), "params": params}


def _failure(num_matches: int, num_inliers: int = 0) -> PnPResult:
    return PnPResult(np.eye(4), False, int(num_matches), int(num_inliers))


def estimate_pose(points2d, points3d, intrinsics, width: int, height: int, *,
                  options: PnPOptions = PnPOptions()) -> PnPResult:
    """PoseLib absolute pose from correspondences; outliers are reported, never raised.

    Args:
        points2d: (M, 2) pixels (column, row) in the true (event) image.
        points3d: (M, 3) metres in the initial camera frame.
        intrinsics: [fx, fy, cx, cy]; width, height: image size in pixels.
    Returns:
        PnPResult with ``pose`` (4, 4) float64 such that ``x = R X + t``.
    """
    points2d = np.ascontiguousarray(points2d, np.float64)
    points3d = np.ascontiguousarray(points3d, np.float64)
    if points2d.ndim != 2 or points2d.shape[1] != 2 or points3d.shape != (len(points2d), 3):
        raise ValueError(f"points2d must be (M, 2) and points3d (M, 3), got {points2d.shape}, {points3d.shape}")
    camera = camera_dict(intrinsics, width, height, options.camera_model)
    ransac, bundle = options.ransac_dict(), options.bundle_dict()
    m = len(points2d)
    if m < options.min_matches:
        return _failure(m)
    try:
        pose, info = poselib.estimate_absolute_pose(points2d, points3d, camera, ransac, bundle)
    except (RuntimeError, ValueError):  # solver failure is an outlier of method.md §10
        return _failure(m)
    inliers = int(info.get("num_inliers", 0))
    T = np.eye(4)
    T[:3, :3] = np.asarray(pose.R, np.float64)
    T[:3, 3] = np.asarray(pose.t, np.float64)
    if not np.all(np.isfinite(T)) or inliers < options.min_matches:
        return _failure(m, inliers)
    return PnPResult(T, True, m, inliers)


def solve_pnp(flow, depth, intrinsics, *, options: PnPOptions = PnPOptions()) -> PnPResult:
    """Pose from flow for one sample: ``correspondences`` then ``estimate_pose``.

    Args:
        flow: (H, W, 2) pixels; depth: (H, W) metres (initial pose, 0 = empty);
        intrinsics: crop-adjusted [fx, fy, cx, cy] of the (H, W) image.
    Returns:
        PnPResult; ``pose`` estimates S (method.md §5), identity with ``success=False`` for an outlier.
    """
    points2d, points3d = correspondences(flow, depth, intrinsics)
    height, width = np.shape(depth)
    return estimate_pose(points2d, points3d, intrinsics, width, height, options=options)


def solve_pnp_batch(flows, depths, intrinsics, *, options: PnPOptions = PnPOptions(),
                    workers: int | None = None) -> list[PnPResult]:
    """``solve_pnp`` over a batch on the host, in a thread pool (PoseLib releases the GIL).

    Args:
        flows: (B, H, W, 2) pixels; depths: (B, H, W) metres;
        intrinsics: (4,) shared or (B, 4) per sample (or an ``Intrinsics`` with such fields).
        workers: threads (default: min(B, CPU count)); 1 runs serially. Results do not depend on
            it: every solve uses ``options.seed``.
    Returns:
        list of B PnPResult, in batch order.
    """
    flows = np.asarray(flows)
    depths = np.asarray(depths)
    if depths.ndim != 3 or flows.shape != depths.shape + (2,):
        raise ValueError(f"flows must be (B, H, W, 2) and depths (B, H, W), got {flows.shape}, {depths.shape}")
    batch = len(depths)
    intr = intrinsics_array(intrinsics)
    if intr.ndim == 1:
        intr = np.broadcast_to(intr, (batch, 4))
    if intr.shape != (batch, 4):
        raise ValueError(f"intrinsics must be (4,) or (B, 4) = ({batch}, 4), got shape {intr.shape}")
    workers = min(batch, os.cpu_count() or 1) if workers is None else int(workers)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")

    def one(i: int) -> PnPResult:
        return solve_pnp(flows[i], depths[i], intr[i], options=options)

    if workers == 1 or batch <= 1:
        return [one(i) for i in range(batch)]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(one, range(batch)))


def stack_results(results: list[PnPResult]) -> dict[str, np.ndarray]:
    """Stack PnP results: poses (B, 4, 4), success (B,) bool, num_matches, num_inliers (B,) int."""
    return {
        "poses": np.stack([r.pose for r in results]) if results else np.zeros((0, 4, 4)),
        "success": np.array([r.success for r in results], bool),
        "num_matches": np.array([r.num_matches for r in results], np.int64),
        "num_inliers": np.array([r.num_inliers for r in results], np.int64),
    }
