"""Small h5py helpers: open a file with a clear error, get a key with a clear error."""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np


def open_h5(path: str | os.PathLike) -> h5py.File:
    """Open an HDF5 file read-only; a missing file -> FileNotFoundError, a truncated or
    damaged one -> ValueError, both naming the file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"HDF5 file {path} does not exist")
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise ValueError(f"HDF5 file {path} cannot be opened ({err}); it is truncated or "
                         f"damaged: download or write it again") from None


def dataset(f: h5py.File, key: str) -> h5py.Dataset:
    """``f[key]`` as a dataset; a missing key -> KeyError naming the file and the key."""
    if key not in f:
        raise KeyError(f"HDF5 file {f.filename} has no key {key!r}")
    obj = f[key]
    if not isinstance(obj, h5py.Dataset):
        raise KeyError(f"HDF5 file {f.filename}: {key!r} is a group, expected a dataset")
    return obj


def read(ds: h5py.Dataset, sel=()) -> np.ndarray:
    """``ds[sel]``; a read failure (truncated data) -> ValueError naming the file and the key."""
    try:
        return ds[sel]
    except OSError as err:
        raise ValueError(f"HDF5 file {ds.file.filename}: reading {ds.name!r} failed ({err}); the "
                         f"file is truncated or damaged") from None
