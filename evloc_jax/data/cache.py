"""The on-disk cache of preprocessed samples (see docs/data.md for the layout).

``<cache_dir>/<sequence>/<camera>/<kind>/<pose index:06d>.npy`` with kind ``frames_<repr>`` (event
frames, (H, W, C) float32, normalised) or ``local_map`` ((N, 3) camera-frame points, float32 or
float16). One file per pose makes the cache resumable item by item; every file is written to a
temporary name in the same folder, then renamed (``data.files``), so a file that exists is
complete. Reading an item checks it (``load_frame``, ``load_points``): the expected shape, a
float dtype, finite values (frames in [0, 1]); a bad item is a BadDataError naming the file.

``<cache_dir>/settings.json`` records the data settings that shape the cached items but not their
paths (``SETTINGS``: the event window, the local-map box). ``evloc preprocess`` writes it and
reading samples checks it, so a cache made with another window is an error instead of frames of
the wrong length; a cache without the file (older ones) is read as it is. It also records the local maps' dtype
(``map_dtype``, ``check_map_dtype``): a cache is filled with one dtype only.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from evloc_jax.data import files
from evloc_jax.errors import BadDataError, ConfigMismatchError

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
        have = _read_settings(path)
        diff = [f"{k} = {have.get(k)!r} there, {want[k]!r} here" for k in SETTINGS
                if have.get(k) != want[k]]
        if diff:
            raise ConfigMismatchError(f"the cache {cfg.cache_dir} was made with other data settings "
                             f"({'; '.join(diff)}): use another data.cache_dir for these settings "
                             "(and `evloc preprocess` it), or data.cache_dir = '' for no cache")
    elif write:
        files.write_text(path, json.dumps(want, indent=1) + "\n")


def _read_settings(path: Path) -> dict:
    try:
        have = json.loads(path.read_text())
    except ValueError as err:
        raise BadDataError(f"{path} is damaged ({err}); delete it and rerun `evloc preprocess`") from None
    if not isinstance(have, dict):
        raise BadDataError(f"{path} is damaged (not a JSON object); delete it and rerun "
                           "`evloc preprocess`")
    return have


def map_dtype_of(cache_dir: str | os.PathLike) -> tuple[str | None, Path | None]:
    """(dtype, where it was read) of the cache's local maps: recorded in settings.json, or, for a
    cache from before that record, read from one local-map file's header; (None, None) for a
    cache with neither."""
    path = Path(cache_dir) / SETTINGS_FILE
    have = _read_settings(path) if path.exists() else {}
    if have.get("map_dtype") is not None:
        return str(have["map_dtype"]), path
    sample = next(Path(cache_dir).glob("*/*/local_map/*.npy"), None)
    if sample is not None:
        return str(_npy_dtype(sample)), sample
    return None, None


def check_map_dtype(cache_dir: str | os.PathLike, map_dtype: str | None, *,
                    write: bool = False) -> str:
    """The dtype to fill the cache's local maps with: ``map_dtype``, or when None the one the
    cache holds (float32 for a new cache). ConfigMismatchError when the cache holds another
    dtype than an explicit ``map_dtype``; ``write`` records the dtype in settings.json."""
    found, source = map_dtype_of(cache_dir)
    if map_dtype is not None and found is not None and found != map_dtype:
        raise ConfigMismatchError(
            f"--map-dtype {map_dtype}: the cache {cache_dir} holds {found} local maps ({source}); "
            f"use --map-dtype {found} to fill it, or another data.cache_dir for {map_dtype} maps")
    dtype = map_dtype or found or "float32"
    path = Path(cache_dir) / SETTINGS_FILE
    have = _read_settings(path) if path.exists() else {}
    if write and have.get("map_dtype") != dtype:
        files.write_text(path, json.dumps({**have, "map_dtype": dtype}, indent=1) + "\n")
    return dtype


def _npy_dtype(path: Path) -> np.dtype:
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                np.lib.format.read_array_header_2_0
            _, _, dtype = read(f)
        return dtype
    except Exception as err:  # noqa: BLE001
        raise BadDataError(f"cache file {path} is damaged ({err}); delete it and rerun "
                           "`evloc preprocess`") from None


def item_path(cache_dir: str | os.PathLike, sequence: str, camera: str, kind: str,
              index: int) -> Path:
    """Path of one cached item; ``kind`` is ``frames_<representation>`` or ``local_map``."""
    return Path(cache_dir) / sequence / camera / kind / f"{int(index):06d}.npy"


def save_atomic(path: str | os.PathLike, array: np.ndarray) -> None:
    """np.save to ``path`` atomically, readable as the umask allows (``files.save_npy``)."""
    files.save_npy(path, array)


def load(path: str | os.PathLike) -> np.ndarray:
    """Load a cached array; a damaged file raises BadDataError naming it (delete it and rerun)."""
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise
    except Exception as err:  # noqa: BLE001 - any decoding failure means a damaged file
        raise BadDataError(f"cache file {path} is damaged ({err}); delete it and rerun "
                           f"`evloc preprocess`") from None


def _bad(path, what: str) -> BadDataError:
    return BadDataError(f"cache file {path} {what}; delete it and rerun `evloc preprocess` (or "
                        "use another data.cache_dir)")


def load_frame(path: str | os.PathLike, shape: tuple[int, int, int]) -> np.ndarray:
    """A cached event frame, checked: ``shape`` (H, W, C), float, finite, in [0, 1]."""
    a = load(path)
    if a.shape != tuple(shape):
        raise _bad(path, f"holds a {a.shape} frame where the sensor and representation give "
                         f"{tuple(shape)}")
    if a.dtype.kind != "f":
        raise _bad(path, f"holds {a.dtype} values, not a normalised float frame")
    if not np.isfinite(a).all():
        raise _bad(path, f"holds {int((~np.isfinite(a)).sum())} non-finite values")
    if a.size and (a.min() < 0 or a.max() > 1):
        raise _bad(path, f"holds values in [{a.min()}, {a.max()}], outside a normalised frame's "
                         "[0, 1]")
    return a


def load_points(path: str | os.PathLike) -> np.ndarray:
    """A cached local map, checked: (N, 3) float, finite."""
    a = load(path)
    if a.ndim != 2 or a.shape[1] != 3 or a.dtype.kind != "f":
        raise _bad(path, f"holds a {a.shape} {a.dtype} array, not (N, 3) points")
    if not np.isfinite(a).all():
        raise _bad(path, f"holds {int((~np.isfinite(a).all(axis=1)).sum())} non-finite points")
    return a
