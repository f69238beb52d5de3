"""Per-tile adaptive temporal refinement of the renders between two full frames.

Full frames are rendered at a coarse interval; only the image tiles (``tile`` x ``tile`` pixels)
in which some pixel's log intensity changes by more than ``step`` between two samples are
re-rendered at the midpoint time, recursively, until every tile's consecutive samples differ by
at most ``step`` at every pixel (or the sub-interval reaches ``min_dt_us``). The re-renders of one
bisection level are batched into jitted calls over tiles (each with its own pose), at most 64
tiles per call padded to a multiple of 16 (``chunks``), so the ray caster compiles four times.
Events are then generated per pixel from its own tile's (time, log intensity) samples with
linear interpolation between them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np


class Segments(NamedTuple):
    """Accepted sub-intervals, one row per (tile, sub-interval): tile (n,) int64 ids, ta, tb (n,)
    int64 us, La, Lb (n, tile, tile) float32 log intensity at ta and tb, floor (n,) bool (still
    above the step at the shortest allowed sub-interval)."""

    tile: np.ndarray
    ta: np.ndarray
    tb: np.ndarray
    La: np.ndarray
    Lb: np.ndarray
    floor: np.ndarray


def to_tiles(img: np.ndarray, tile: int) -> np.ndarray:
    """(H, W) -> (n_ty * n_tx, tile, tile), row-major tile order, zero-padded at the far edges."""
    H, W = img.shape
    ny, nx = -(-H // tile), -(-W // tile)
    pad = np.zeros((ny * tile, nx * tile), img.dtype)
    pad[:H, :W] = img
    return pad.reshape(ny, tile, nx, tile).transpose(0, 2, 1, 3).reshape(ny * nx, tile, tile)


def tile_pixels(height: int, width: int, tile: int) -> np.ndarray:
    """(n_tiles, tile*tile) flat pixel ids of every tile's pixels, -1 beyond the image."""
    ids = np.arange(height * width).reshape(height, width)
    ny, nx = -(-height // tile), -(-width // tile)
    pad = np.full((ny * tile, nx * tile), -1, np.int64)
    pad[:height, :width] = ids
    return pad.reshape(ny, tile, nx, tile).transpose(0, 2, 1, 3).reshape(ny * nx, tile * tile)


def bucket(n: int, smallest: int = 16) -> int:
    """Smallest power of four times ``smallest`` that holds n (kept for callers that want few
    sizes; the simulator pads with ``chunks`` instead)."""
    size = smallest
    while size < n:
        size *= 4
    return size


def chunks(n: int, step: int = 16, largest: int = 64) -> list[tuple[int, int, int]]:
    """Split a batch of n into calls of at most ``largest`` items, each padded to a multiple of
    ``step``: [(start, stop, padded size)]. Only ``largest // step`` sizes ever occur (few
    compiles) and at most ``step - 1`` padded items per batch (power-of-four buckets padded the
    simulator's tile batches by 2.2x on average)."""
    out = []
    for start in range(0, n, largest):
        stop = min(n, start + largest)
        out.append((start, stop, -(-(stop - start) // step) * step))
    return out


def refine_interval(render_tiles: Callable, F0: np.ndarray, F1: np.ndarray, t0: int, t1: int, *,
                    tile: int, step: float, min_dt_us: int, valid: np.ndarray) -> tuple[Segments, int]:
    """Bisect [t0, t1] per tile until no pixel changes by more than ``step`` between samples.

    render_tiles(tile_ids (K,), t_us (K,)) -> (K, tile, tile) log intensity; F0, F1: (n_tiles,
    tile, tile) full frames at t0, t1 (as ``to_tiles``); valid: (n_tiles, tile, tile) bool, the
    pixels inside the image. Returns the accepted segments (sorted by tile, then time) and the
    number of tiles re-rendered.
    """
    n_tiles = F0.shape[0]
    tl = np.arange(n_tiles)
    ta = np.full(n_tiles, t0, np.int64)
    tb = np.full(n_tiles, t1, np.int64)
    La, Lb = F0, F1
    done: list[tuple] = []
    n_rendered = 0
    while tl.size:
        change = np.max(np.where(valid[tl], np.abs(Lb - La), 0.0), axis=(1, 2))
        over = change > step
        split = over & (tb - ta >= 2 * min_dt_us)
        keep = ~split
        done.append((tl[keep], ta[keep], tb[keep], La[keep], Lb[keep], over[keep]))
        if not split.any():
            break
        tl, ta, tb, La, Lb = tl[split], ta[split], tb[split], La[split], Lb[split]
        tm = (ta + tb) // 2
        Lm = render_tiles(tl, tm)
        n_rendered += tl.size
        tl = np.concatenate([tl, tl])
        ta, tb = np.concatenate([ta, tm]), np.concatenate([tm, tb])
        La, Lb = np.concatenate([La, Lm]), np.concatenate([Lm, Lb])
    cols = [np.concatenate(c) for c in zip(*done)]
    order = np.lexsort((cols[1], cols[0]))  # by tile, then start time
    return Segments(*(c[order] for c in cols)), n_rendered


def segment_events(cam, seg: Segments, pixels: np.ndarray, t0: int, t1: int):
    """Events of one coarse interval from its accepted segments (see ``refine_interval``).

    cam: an ``EventCamera``; pixels: (n_tiles, tile*tile) flat pixel ids (``tile_pixels``). Each
    pixel's segments are fed to ``cam.crossings`` in time order (a loop over the segment rank
    within a tile, vectorised over tiles and pixels); then background noise over (t0, t1].
    Returns an EventBatch sorted by t.
    """
    n = seg.tile.size
    first = np.r_[True, seg.tile[1:] != seg.tile[:-1]]
    start = np.flatnonzero(first)
    rank = np.arange(n) - np.repeat(start, np.diff(np.r_[start, n]))
    xs, ys, ts, ps = [], [], [], []
    for r in range(int(rank.max()) + 1 if n else 0):
        s = np.flatnonzero(rank == r)
        pix = pixels[seg.tile[s]]  # (m, tile*tile)
        ok = pix >= 0
        m = ok.sum(axis=1)
        cam.crossings(pix[ok], seg.La[s].reshape(s.size, -1)[ok], seg.Lb[s].reshape(s.size, -1)[ok],
                      np.repeat(seg.ta[s], m), np.repeat(seg.tb[s], m), xs, ys, ts, ps)
    cam.noise(t0, t1, xs, ys, ts, ps)
    return cam.batch(xs, ys, ts, ps, t0, t1)
