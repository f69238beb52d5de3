"""The on-disk cache of preprocessed samples (see docs/data.md for the layout).

``<cache_dir>/<sequence>/<camera>/<kind>/<pose index:06d>.npy`` with kind ``frames_<repr>`` (event
frames, (H, W, C) float32, normalised) or ``local_map`` ((N, 3) camera-frame points, float32 or
float16). One file per pose makes the cache resumable item by item; every file is written to a
temporary name in the same folder, then renamed, so a file that exists is complete.

``<cache_dir>/settings.json`` records the data settings that shape the cached items but not their
paths (``SETTINGS``: the event window, the local-map box). ``evloc preprocess`` writes it and
reading samples checks it, so a cache made with another window is an error instead of frames of
the wrong length; a cache without the file (older ones) is read as it is.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

SETTINGS = ("window_us", "local_map_x", "local_map_y")
SETTINGS_FILE = "settings.json"


def settings_of(cfg) -> dict:
    """The ``SETTINGS`` of a data config (a DataConfig or an object with the same fields)."""
    out = {}
    for key in SETTINGS:
        value = getattr(cfg, key)
        out[key] = list(value) if isinstance(value, (tuple, list)) else value  # as JSON reads it
    return out


def check_settings(cfg, *, write: bool = False) -> None:
    """ValueError when ``cfg.cache_dir`` was filled with other ``SETTINGS`` than ``cfg``'s.
    ``write``: record ``cfg``'s settings when the cache has none yet (``evloc preprocess``)."""
    path = Path(cfg.cache_dir) / SETTINGS_FILE
    want = settings_of(cfg)
    if path.exists():
        try:
            have = json.loads(path.read_text())
        except ValueError as err:
            raise ValueError(f"{path} is damaged ({err}); delete it and rerun `evloc preprocess`") from None
        diff = [f"{k} = {have.get(k)!r} there, {want[k]!r} here" for k in SETTINGS
                if have.get(k) != want[k]]
        if diff:
            raise ValueError(f"the cache {cfg.cache_dir} was made with other data settings "
                             f"({'; '.join(diff)}): use another data.cache_dir for these settings "
                             "(and `evloc preprocess` it), or data.cache_dir = '' for no cache")
    elif write:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(want, indent=1) + "\n")
        os.replace(tmp, path)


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
