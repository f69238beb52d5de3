"""Train / validation / test splits (method.md §1, §5) and the fixed test perturbations.

A sample is identified by (sequence, camera, pose index). Every split skips ``margin`` (70) pose
indices at each end of a sequence; training uses every sequence of ``train_sequences`` with every
camera of ``train_cameras``, testing ``test_sequence`` with ``test_camera``; validation is
``val_sequence`` with ``val_camera``, or the last ``val_share`` of each training sequence's poses
(then not trained on). Test sample k uses row k of the perturbation CSV.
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


def held_out(indices: range, share: float) -> tuple[range, range]:
    """(kept, held out): the last ``ceil(share * len)`` indices of a sequence's pose range are
    held out (validation), the rest kept (training); ``share`` 0 holds out nothing."""
    n_out = int(np.ceil(share * len(indices))) if share > 0 else 0
    if share > 0 and not 0 < n_out < len(indices):
        raise ValueError(f"data.val_share = {share} of {len(indices)} poses leaves no training or "
                         "no validation sample: use a share in between")
    cut = indices.stop - n_out
    return range(indices.start, cut), range(cut, indices.stop)


def train_ids(num_poses: dict[str, int], cameras, margin: int, val_share: float = 0.0) -> list[SampleId]:
    """Every (sequence, camera, index) of the training split, sequences in the given order,
    without the validation share held out at the end of each sequence."""
    return [SampleId(s, c, i) for s, n in num_poses.items() for c in cameras
            for i in held_out(pose_range(n, margin, s), val_share)[0]]


def val_share_ids(num_poses: dict[str, int], camera: str, margin: int, share: float) -> list[SampleId]:
    """The validation samples held out of the training sequences (``held_out``), one camera."""
    return [SampleId(s, camera, i) for s, n in num_poses.items()
            for i in held_out(pose_range(n, margin, s), share)[1]]


def make_test_ids(sequence: str, num_poses: int, camera: str, margin: int) -> list[SampleId]:
    return [SampleId(sequence, camera, i) for i in pose_range(num_poses, margin, sequence)]


def draw_perturbations(n: int, *, seed: int, max_rot_deg: float = 5.0, max_trans: float = 0.5,
                       max_z: float = 0.1) -> np.ndarray:
    """(n, 6) [tx, ty, tz, rx, ry, rz] (metres, radians) drawn from ``seed`` (method.md §5)."""
    import jax

    from evloc_jax.geometry import se3

    keys = jax.random.split(jax.random.PRNGKey(int(seed)), n)
    sample = jax.vmap(lambda k: se3.sample_perturbation(k, np.deg2rad(max_rot_deg), max_trans,
                                                        max_z))
    return np.asarray(se3.transform_to_params(sample(keys)), np.float64)


def read_perturbation_file(path: str | os.PathLike, n: int) -> np.ndarray:
    """(n, 6) rows of a perturbation CSV, which must have exactly ``n`` rows."""
    from evloc_jax.geometry import se3

    path = Path(path)
    params = np.asarray(se3.read_perturbations(path), np.float64)
    if params.shape != (n, 6):
        raise ValueError(f"perturbation file {path} has {len(params)} rows, the split has "
                         f"{n} samples: use the file made for this split (or, for a test set, "
                         "set data.test_perturbations = '' to generate one from the seed)")
    return params


def load_test_perturbations(path: str | os.PathLike, n: int, *, seed: int, max_rot_deg: float = 5.0,
                            max_trans: float = 0.5, max_z: float = 0.1) -> np.ndarray:
    """(n, 6) [tx, ty, tz, rx, ry, rz] (metres, radians) of a test set, one row per sample.

    A present file must have exactly ``n`` rows (else ValueError); a missing file is generated once
    from ``seed`` (method.md §5 distribution) and written atomically, never regenerated silently."""

    path = Path(path)
    if path.exists():
        return read_perturbation_file(path, n)
    params = draw_perturbations(n, seed=seed, max_rot_deg=max_rot_deg, max_trans=max_trans,
                                max_z=max_z)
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
                       max_z: float) -> np.ndarray:
    """(6,) [tx, ty, tz, rx, ry, rz] of one training sample from its own rng (method.md §5 ranges).

    Each component is uniform in its range."""
    r = np.deg2rad(max_rot_deg)
    scale = np.array([max_trans, max_trans, min(max_trans, max_z), r, r, r])
    return rng.uniform(-1.0, 1.0, 6) * scale
