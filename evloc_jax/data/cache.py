"""The on-disk cache of preprocessed samples (see docs/data.md for the layout).

``<cache_dir>/<sequence>/<camera>/<kind>/<pose index:06d>.npy`` with kind ``frames_<repr>`` (event
frames, (H, W, C) float32, normalised) or ``local_map`` ((N, 3) camera-frame points, float32 or
float16). One file per pose makes the cache resumable item by item; every file is written to a
temporary name in the same folder, then renamed, so a file that exists is complete.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def item_path(cache_dir: str | os.PathLike, sequence: str, camera: str, kind: str,
              index: int) -> Path:
    """Path of one cached item; ``kind`` is ``frames_<representation>`` or ``local_map``."""
    return Path(cache_dir) / sequence / camera / kind / f"{int(index):06d}.npy"


def save_atomic(path: str | os.PathLike, array: np.ndarray) -> None:
    """np.save to ``path`` via a temporary file and os.replace (never a half-written file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npy")
    np.save(tmp, np.asarray(array))
    os.replace(tmp, path)


def load(path: str | os.PathLike) -> np.ndarray:
    """Load a cached array; a damaged file raises ValueError naming it (delete it and rerun)."""
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise
    except Exception as err:  # noqa: BLE001 - any decoding failure means a damaged file
        raise ValueError(f"cache file {path} is damaged ({err}); delete it and rerun "
                         f"`evloc preprocess`") from None
