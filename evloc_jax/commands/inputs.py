"""What the commands read from the command line and check before any work: output paths, pose
files, maps, number lists. Each check raises one ``UserError`` naming the argument and the fix."""

from __future__ import annotations

import os
from pathlib import Path

from evloc_jax.errors import MissingInputError, UserError


def output_file(path, flag: str = "--out") -> Path:
    """``path`` as a file that can be written: not a folder, in a folder that exists or can be
    made, and may be written (checked without creating anything)."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{flag} {path} is a folder; give a file name (e.g. {path / 'result.json'})")
    _writable(path.parent, flag, path)
    return path


def output_dir(path, flag: str = "--out") -> Path:
    """``path`` as a folder that can be written into: not a file; when missing, its nearest
    existing parent is a writable folder (nothing is created here)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{flag} {path} is a file; give a folder (it is created when missing)")
    _writable(path, flag, path)
    return path


def _writable(folder: Path, flag: str, what: Path) -> None:
    existing = folder.absolute()
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise UserError(f"{flag} {what}: {existing} is a file, so the folder cannot be made; "
                        "choose another place")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise UserError(f"{flag} {what}: {existing} is not writable; choose another place")


def input_file(path, flag: str) -> Path:
    """An existing file (not a folder)."""
    path = Path(path)
    if not path.exists():
        raise MissingInputError(f"{flag} {path} does not exist")
    if not path.is_file():
        raise UserError(f"{flag} {path} is a folder; give a file")
    return path


def floats(text: str, n: int, flag: str) -> list[float]:
    """``n`` comma-separated finite numbers."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != n or not all(abs(v) < float("inf") for v in values):
        raise UserError(f"{flag} must be {n} comma-separated finite numbers, got {text!r}")
    return values


def rigid_pose(path, flag: str = "--pose"):
    """A 4 x 4 rigid transform from ``.npy`` or a text file of 4 rows of 4 numbers (float64)."""
    import numpy as np

    from evloc_jax.geometry.se3 import check_se3

    path = input_file(path, flag)
    try:
        T = np.load(path) if path.suffix == ".npy" else np.loadtxt(path, ndmin=2)
    except (ValueError, OSError, EOFError) as err:
        raise UserError(f"{flag} {path} is not a 4 x 4 matrix of numbers ({err}); write 4 rows "
                        "of 4 numbers, or a .npy of shape (4, 4)") from None
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4):
        raise UserError(f"{flag} {path}: expected a 4 x 4 matrix, got shape {T.shape}")
    try:
        check_se3(T, f"{flag} {path}")
    except ValueError as err:
        raise UserError(f"{err} (a camera pose T_world_cam: a rotation and a translation, "
                        "last row 0 0 0 1)") from None
    return T


def point_map(path, flag: str = "--map"):
    """(N, 3) float64 finite map points from a ``.pcd`` or a ``.npy`` (N, 3) file."""
    import numpy as np

    from evloc_jax.data.pcd import read_pcd

    path = input_file(path, flag)
    try:
        points = read_pcd(path) if path.suffix == ".pcd" else np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, KeyError) as err:
        raise UserError(f"{flag} {path} is not a point map ({err}); give a .pcd file or a .npy "
                        "array of shape (N, 3) in metres") from None
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise UserError(f"{flag} {path}: expected (N, 3) points with N > 0, got shape "
                        f"{points.shape}")
    if not np.all(np.isfinite(points)):
        raise UserError(f"{flag} {path}: {int((~np.isfinite(points)).any(axis=1).sum())} points "
                        "are NaN or infinite; drop them")
    return points
