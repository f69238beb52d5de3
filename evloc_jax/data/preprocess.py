"""The cache of event frames and local maps of every sample (``evloc preprocess``).

For each (sequence, camera) of the train, validation and test splits of ``[data]``, every pose index of the
split (margins excluded) gets ``frames_<representation>/<index>.npy`` ((H, W, C) float32,
normalised) and ``local_map/<index>.npy`` ((N, 3) camera-frame points, float32 or float16) under
``cache_dir/<sequence>/<camera>/`` (layout: evloc_jax/data/cache.py). Existing files are skipped,
so an interrupted run resumes; files are written to a temporary name then renamed (nothing
half-written on any error, a full disk included). Every event window passes the event gate
(unsorted times, pixels outside the sensor, a bad ``ms_map_idx``: one BadDataError naming the
file and key, and no frame of that chunk is written); ``--chunk`` must be positive and
``--map-dtype`` must match the dtype the cache already holds. Event frames
go through the batched representation: a chunk of windows is padded to one bucket and the
representation is jax.vmap-ed over it.
"""

from __future__ import annotations

import functools


def plan(cfg, split: str = "all") -> list[tuple[str, str, range]]:
    """[(sequence, camera, pose indices)] to preprocess for ``split`` ("train", "val", "test" or
    "all"); a (sequence, camera) that two splits share appears once."""
    from evloc_jax.data.samples import open_sequence
    from evloc_jax.data.splits import pose_range

    wanted = []
    if split in ("train", "all"):
        wanted += [(s, c) for s in cfg.train_sequences for c in cfg.train_cameras]
    if split in ("val", "all"):
        if cfg.val_sequence:
            wanted.append((cfg.val_sequence, cfg.val_camera))
        elif cfg.val_share > 0:
            wanted += [(s, cfg.val_camera) for s in cfg.train_sequences]
    if split in ("test", "all") and cfg.test_sequence:
        wanted.append((cfg.test_sequence, cfg.test_camera))
    jobs, counts = [], {}
    for s, c in dict.fromkeys(wanted):
        if s not in counts:
            counts[s] = open_sequence(cfg, s).num_poses
        jobs.append((s, c, pose_range(counts[s], cfg.margin, s)))
    return jobs


def preprocess(cfg, *, split: str = "all", map_dtype: str | None = None, chunk: int = 8,
               progress: bool = True) -> dict:
    """Fill the cache (``map_dtype``: None = the dtype the cache holds, float32 for a new one;
    another dtype than the cache's is refused); returns counts {"frames": written, "maps":
    written, "skipped": n, "empty_windows": n, "seconds": wall time}."""
    import time

    import numpy as np
    from tqdm import tqdm

    from evloc_jax.data import cache
    from evloc_jax.data.samples import event_frames, open_sequence
    from evloc_jax.errors import UserError

    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise UserError(f"--chunk {chunk}: the number of event windows per batched call must be "
                        "a positive integer (default 8)")
    if split not in ("train", "val", "test", "all"):
        raise UserError(f"--split {split!r}: choose train, val, test or all")
    if map_dtype not in (None, "float32", "float16"):
        raise UserError(f"--map-dtype {map_dtype!r}: choose float32 or float16")
    if not cfg.cache_dir:
        raise UserError("data.cache_dir is empty: set it in the config (or --set "
                        "data.cache_dir=DIR) to say where the cache goes")
    if cfg.representation == "grayscale":
        raise UserError("representation 'grayscale' has nothing to preprocess (images are read "
                        "directly); choose an event representation")
    rep = cfg.representation
    cache.check_settings(cfg)  # both checks before anything is written
    cache.check_map_dtype(cfg.cache_dir, map_dtype)
    cache.check_settings(cfg, write=True)
    map_dtype = cache.check_map_dtype(cfg.cache_dir, map_dtype, write=True)
    jobs = plan(cfg, split)
    total = sum(len(r) for *_, r in jobs)
    stats = {"frames": 0, "maps": 0, "skipped": 0, "empty_windows": 0}
    t0 = time.perf_counter()
    bar = tqdm(total=total, desc="preprocess", unit="pose", disable=not progress)
    for seq_name, cam, indices in jobs:
        seq = open_sequence(cfg, seq_name)
        calib = seq.calib(cam)
        fpath = functools.partial(cache.item_path, cfg.cache_dir, seq_name, cam, f"frames_{rep}")
        mpath = functools.partial(cache.item_path, cfg.cache_dir, seq_name, cam, "local_map")
        todo = []
        for i in indices:
            if fpath(i).exists() and mpath(i).exists():
                stats["skipped"] += 1
                bar.update(1)
            else:
                todo.append(i)
        for k in range(0, len(todo), chunk):
            part = todo[k:k + chunk]
            need = [i for i in part if not fpath(i).exists()]
            if need:
                windows = [seq.event_window(i, cam) for i in need]
                stats["empty_windows"] += sum(len(w.t) == 0 for w in windows)
                frames = event_frames(windows, rep, calib.height, calib.width, chunk=chunk)
                for i, f in zip(need, frames):
                    cache.save_atomic(fpath(i), f.astype(np.float32))
                    stats["frames"] += 1
            for i in part:
                if not mpath(i).exists():
                    cache.save_atomic(mpath(i), seq.local_map(i, cam).astype(map_dtype))
                    stats["maps"] += 1
            bar.update(len(part))
    bar.close()
    stats["seconds"] = time.perf_counter() - t0
    return stats
