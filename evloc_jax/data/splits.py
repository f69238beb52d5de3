"""Train / test splits (method.md §1, 5) and the fixed test perturbations.

A sample is identified by (sequence, camera, pose index). Both splits skip ``margin`` (70) pose
indices at each end of a sequence; training uses every sequence of ``train_sequences`` with every
camera of ``train_cameras``, testing ``test_sequence`` with ``test_camera``. Test sample k uses row
k of the perturbation CSV.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import numpy as np


class SampleId(NamedTuple):
    sequence: str
    camera: str
    index: int


def check_pose_index(index: int, num_poses: int, sequence: str = "") -> int:
    """``index`` as an int if ``0 <= index < num_poses``, else a ValueError naming the sequence."""
    if not 0 <= int(index) < num_poses:
        raise ValueError(f"pose index {index} is out of range for sequence {sequence!r} "
                         f"({num_poses} poses: 0..{num_poses - 1})")
    return int(index)


def pose_range(num_poses: int, margin: int, sequence: str = "") -> range:
    """Pose indices ``margin .. num_poses - margin - 1``; too short a sequence is a ValueError."""
    if num_poses <= 2 * margin:
        raise ValueError(f"sequence {sequence!r} has {num_poses} poses, too few for a margin of "
                         f"{margin} at each end: lower data.margin or use a longer sequence")
    return range(margin, num_poses - margin)


def train_ids(num_poses: dict[str, int], cameras, margin: int) -> list[SampleId]:
    """Every (sequence, camera, index) of the training split, sequences in the given order."""
    return [SampleId(s, c, i) for s, n in num_poses.items() for c in cameras
            for i in pose_range(n, margin, s)]


def make_test_ids(sequence: str, num_poses: int, camera: str, margin: int) -> list[SampleId]:
    return [SampleId(sequence, camera, i) for i in pose_range(num_poses, margin, sequence)]


def load_test_perturbations(path: str | os.PathLike, n: int, *, seed: int, max_rot_deg: float = 5.0,
                       max_trans: float = 0.5, max_z: float = 0.1) -> np.ndarray:
    """(n, 6) [tx, ty, tz, rx, ry, rz] (metres, radians) of a test set, one row per sample.

    A present file must have exactly ``n`` rows (else ValueError); a missing file is generated once
    from ``seed`` (method.md §5 distribution) and written atomically, never regenerated silently."""
    from evloc_jax.geometry import se3

    path = Path(path)
    if path.exists():
        params = np.asarray(se3.read_perturbations(path), np.float64)
        if params.shape != (n, 6):
            raise ValueError(f"perturbation file {path} has {len(params)} rows, the test set has "
                             f"{n} samples: use the file made for this test set, or delete it to "
                             f"generate a new one")
        return params
    import jax

    keys = jax.random.split(jax.random.PRNGKey(int(seed)), n)
    sample = jax.vmap(lambda k: se3.sample_perturbation(k, np.deg2rad(max_rot_deg), max_trans,
                                                        max_z))
    params = np.asarray(se3.transform_to_params(sample(keys)), np.float64)
    write_perturbations(path, params)
    return params


def write_perturbations(path: str | os.PathLike, params) -> None:
    """Write ``params (N, 6)`` [tx, ty, tz, rx, ry, rz] as a perturbation CSV (header
    ``geometry.se3.CSV_HEADER``; read back by ``se3.read_perturbations``), atomically and
    readable as the umask allows (``data.files``).

    Values are written with 17 significant digits so that ``read_perturbations`` returns them
    bit for bit. The file appears complete or not at all.
    """
    from evloc_jax.data import files
    from evloc_jax.geometry.se3 import CSV_HEADER

    params = np.asarray(params, dtype=np.float64)
    if params.ndim != 2 or params.shape[1] != 6:
        raise ValueError(f"write_perturbations: params must be (N, 6), got {params.shape}")
    if not np.all(np.isfinite(params)):
        raise ValueError("write_perturbations: params contain NaN or inf")
    rows = [",".join(CSV_HEADER)] + [f"{i}," + ",".join(repr(float(v)) for v in row)
                                     for i, row in enumerate(params)]
    files.write_text(path, "\n".join(rows) + "\n", newline="")


def train_perturbation(rng: np.random.Generator, max_rot_deg: float, max_trans: float,
                       max_z: float, small_offset_p: float = 0.0) -> np.ndarray:
    """(6,) [tx, ty, tz, rx, ry, rz] of one training sample from its own rng (method.md §5 ranges).

    Each component is uniform in its range; with probability ``small_offset_p`` (an extension,
    0 = the method) the whole vector is then scaled by one factor ~ U(0, 1), so the network also sees
    initial poses close to the true one (uniform boxes make a < 1 deg offset on all three angles
    rare: ~0.2 % at +-5 deg).
    """
    r = np.deg2rad(max_rot_deg)
    scale = np.array([max_trans, max_trans, min(max_trans, max_z), r, r, r])
    params = rng.uniform(-1.0, 1.0, 6) * scale
    if small_offset_p > 0.0 and rng.uniform() < small_offset_p:
        params = params * rng.uniform()
    return params
