"""Trajectories in the TUM format: one pose per line, ``timestamp tx ty tz qx qy qz qw``.

The timestamp is in seconds, the pose is the camera in the map frame (``T_map_cam``, camera ->
map: the position of the camera and its orientation), the quaternion Hamilton with the scalar
last (the TUM RGB-D benchmark's order; ``geometry.se3`` keeps (w, x, y, z) inside the code).
Lines starting with ``#`` are comments. Values are written with 9 decimals (a nanosecond, a
nanometre); the quaternion written comes from ``geometry.se3.matrix_to_quaternion`` (float32,
about 1e-7), and a file is read in float64 (the unit quaternion's matrix, worked here), so that
every reader of the same file (evo too) gets the same poses to 1e-15.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from evloc_jax.data.files import atomic_path
from evloc_jax.geometry.se3 import matrix_to_quaternion


def poses_to_rows(times_s, poses) -> np.ndarray:
    """(N, 8) float64 rows ``t tx ty tz qx qy qz qw`` of N poses (N, 4, 4)."""
    poses = np.asarray(poses, np.float64)
    times = np.asarray(times_s, np.float64).reshape(-1)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) != len(times):
        raise ValueError(f"need N times and N poses (N, 4, 4), got {times.shape} and {poses.shape}")
    if not (np.all(np.isfinite(poses)) and np.all(np.isfinite(times))):
        raise ValueError("a trajectory to write holds NaN or inf")
    q = np.asarray(matrix_to_quaternion(poses[:, :3, :3].astype(np.float32)), np.float64)  # w x y z
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.column_stack([times, poses[:, :3, 3], q[:, 1:], q[:, :1]])


def rows_to_poses(rows) -> tuple[np.ndarray, np.ndarray]:
    """(times (N,) s, poses (N, 4, 4) float64) of TUM rows (N, 8)."""
    rows = np.asarray(rows, np.float64).reshape(-1, 8)
    q = rows[:, [7, 4, 5, 6]]
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)
    poses[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0].copy(), poses


def write_tum(path: str | os.PathLike, times_s, poses, header: str = "") -> Path:
    """Write a trajectory atomically (a temporary file beside ``path``, then renamed)."""
    rows = poses_to_rows(times_s, poses)
    lines = [f"# {h}" for h in header.splitlines()] if header else []
    lines.append("# timestamp tx ty tz qx qy qz qw")
    lines += [" ".join(f"{v:.9f}" for v in row) for row in rows]
    with atomic_path(path) as tmp:
        Path(tmp).write_text("\n".join(lines) + "\n")
    return Path(path)


def read_tum(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(times (N,) s, poses (N, 4, 4)) of a TUM file; ValueError naming the line of a bad row."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"trajectory file {path} does not exist")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        try:
            values = [float(v) for v in text.replace(",", " ").split()]
        except ValueError:
            values = []
        if len(values) != 8 or not np.all(np.isfinite(values)):
            raise ValueError(f"{path}:{n}: a TUM row is 8 finite numbers (timestamp tx ty tz qx qy "
                             f"qz qw), got {text!r}")
        rows.append(values)
    return rows_to_poses(np.asarray(rows, np.float64).reshape(-1, 8))
