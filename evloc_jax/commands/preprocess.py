"""``evloc preprocess --config F``: cache the event frames and local maps of every sample.

What is cached and where: ``data.preprocess``. Existing files are kept, so an interrupted run
resumes where it stopped.
"""

from __future__ import annotations

import argparse

HELP = "cache event frames and local maps of the train/val/test samples (resumable)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="experiment TOML ([data] section)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override a config value, e.g. --set data.cache_dir=cache")
    parser.add_argument("--split", choices=("train", "val", "test", "all"), default="all")
    parser.add_argument("--map-dtype", choices=("float32", "float16"), default=None,
                        help="dtype of cached local maps (float16 halves the disk, as the release); "
                             "default: the dtype the cache holds, float32 for a new one")
    parser.add_argument("--chunk", type=int, default=8, help="event windows per batched call")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from evloc_jax.config import load_config
    from evloc_jax.data.preprocess import preprocess

    cfg = load_config(args.config, overrides=list(args.set)).data
    stats = preprocess(cfg, split=args.split, map_dtype=args.map_dtype, chunk=args.chunk,
                       progress=not args.no_progress)
    print(f"preprocess: {stats['frames']} frames and {stats['maps']} local maps written, "
          f"{stats['skipped']} poses already cached, {stats['empty_windows']} empty windows, "
          f"{stats['seconds']:.1f} s -> {cfg.cache_dir}")
    return 0
