"""The render loop of one camera: renders placed by the one-step rule, events from them.

``simulate_camera`` runs one camera (T_W_cam = T_W_C @ T_off) of a ``World`` over the sequence and
hands each interval's events to a sink; it is the same code whether the camera runs in the
calling thread or in a worker process (``camera_process``), so the events depend only on the
world, the config and the Generator.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from evloc_jax.data.synthetic.config import SimulationConfig
from evloc_jax.data.synthetic.events import EventCamera
from evloc_jax.data.synthetic.refine import refine_interval, segment_events, tile_pixels, to_tiles
from evloc_jax.data.synthetic.world import World


def render_fn(world: World, config: SimulationConfig, T_off: np.ndarray):
    import jax.numpy as jnp

    from evloc_jax.data.synthetic.render import box_kinds, render_log_intensity, scene_arrays

    arrays = scene_arrays(world.scene)
    kinds = box_kinds(arrays)
    intr = jnp.asarray(config.intrinsics, jnp.float32)

    def render(t_us: int) -> np.ndarray:
        T = world.flight.camera_poses(np.array([t_us * 1e-6]))[0] @ T_off
        L = render_log_intensity(arrays, T, intr, height=config.height, width=config.width,
                                 ss=config.supersample, psf_sigma=config.psf_sigma_px, kinds=kinds)
        return np.asarray(L, np.float64)

    return render


def tile_render_fn(world: World, config: SimulationConfig, T_off: np.ndarray):
    """render(tile_ids (k,), t_us (k,)) -> (k, tile, tile) float32 log intensity of the tiles,
    each at its own time; calls of at most 64 tiles padded to a multiple of 16 (``chunks``)."""
    import jax.numpy as jnp

    from evloc_jax.data.synthetic.refine import chunks
    from evloc_jax.data.synthetic.render import box_kinds, render_tiles, scene_arrays

    arrays = scene_arrays(world.scene)
    kinds = box_kinds(arrays)
    intr = jnp.asarray(config.intrinsics, jnp.float32)
    tile = config.refine_tile_px
    nx = -(-config.width // tile)

    def render(tile_ids: np.ndarray, t_us: np.ndarray) -> np.ndarray:
        T_all = world.flight.camera_poses(np.asarray(t_us) * 1e-6) @ T_off
        out = []
        for start, stop, K in chunks(tile_ids.size):
            k = stop - start
            ids = np.zeros(K, np.int64)
            ids[:k] = tile_ids[start:stop]
            T = np.concatenate([T_all[start:stop], np.repeat(T_all[start:start + 1], K - k, axis=0)])
            corners = np.stack([ids // nx * tile, ids % nx * tile], axis=1)
            L = render_tiles(arrays, T, intr, corners, height=config.height, width=config.width,
                             tile=tile, ss=config.supersample, psf_sigma=config.psf_sigma_px, kinds=kinds)
            out.append(np.asarray(L)[:k])
        return np.concatenate(out)

    return render


def simulate_camera(world: World, config: SimulationConfig, T_off: np.ndarray, rng: np.random.Generator,
                    sink: Callable, progress: Callable[[float], None] | None = None) -> dict:
    """Events of one camera (T_W_cam = T_W_C @ T_off) into ``sink(batch, t_us)``; returns render
    statistics. ``config.refine_tile_px > 0``: per-tile refinement (``simulate_camera_tiles``),
    else the whole-frame adaptive loop (``simulate_camera_frames``)."""
    if config.refine_tile_px > 0:
        return simulate_camera_tiles(world, config, T_off, rng, sink, progress)
    return simulate_camera_frames(world, config, T_off, rng, sink, progress)


def simulate_camera_tiles(world: World, config: SimulationConfig, T_off: np.ndarray,
                          rng: np.random.Generator, sink: Callable,
                          progress: Callable[[float], None] | None = None) -> dict:
    """Per-tile refinement (see ``refine.py``): full frames every ``max_render_dt_us``; tiles in
    which a pixel changes by more than ``max_log_step * contrast`` are bisected (down to
    ``min_render_dt_us``) and only they are re-rendered. ``sink(batch, t_us)`` gets each coarse
    interval's events. Returns statistics: renders (full frames), tile_renders, intervals
    (accepted tile segments), floor_intervals (segments still above the step at the floor),
    max_log_change (largest pixel change over the other segments), full_frame_equivalent
    (renders + tile_renders * tile pixels / image pixels)."""
    render = render_fn(world, config, T_off)
    render_t = tile_render_fn(world, config, T_off)
    tile = config.refine_tile_px
    cam = EventCamera(config.height, config.width, contrast=config.contrast,
                      contrast_sigma=config.contrast_sigma, refractory_us=config.refractory_us,
                      noise_rate_hz=config.noise_rate_hz, hot_pixels=config.hot_pixels,
                      hot_pixel_rate_hz=config.hot_pixel_rate_hz, rng=rng)
    pixels = tile_pixels(config.height, config.width, tile)
    valid = (pixels >= 0).reshape(-1, tile, tile)
    end = int(round(config.duration * 1e6))
    step = config.max_log_step * config.contrast
    F_prev = render(0)
    cam.reset(F_prev)
    F_prev = to_tiles(F_prev.astype(np.float32), tile)
    t, n_render, n_tiles, n_seg, n_floor, max_change = 0, 1, 0, 0, 0, 0.0
    while t < end:
        t_next = min(t + config.max_render_dt_us, end)
        F_next = to_tiles(render(t_next).astype(np.float32), tile)
        n_render += 1
        seg, k = refine_interval(render_t, F_prev, F_next, t, t_next, tile=tile, step=step,
                                 min_dt_us=config.min_render_dt_us, valid=valid)
        n_tiles += k
        n_seg += seg.tile.size
        n_floor += int(seg.floor.sum())
        ok = ~seg.floor
        if ok.any():
            d = np.where(valid[seg.tile[ok]], np.abs(seg.Lb[ok] - seg.La[ok]), 0.0)
            max_change = max(max_change, float(d.max()))
        sink(segment_events(cam, seg, pixels, t, t_next), t_next)
        if progress is not None:
            progress((t_next - t) * 1e-6)
        t, F_prev = t_next, F_next
    ffe = n_render + n_tiles * tile * tile / (config.width * config.height)
    return {"renders": n_render, "tile_renders": n_tiles, "intervals": n_seg, "floor_intervals": n_floor,
            "max_log_change": max_change, "full_frame_equivalent": ffe}


def simulate_camera_frames(world: World, config: SimulationConfig, T_off: np.ndarray,
                           rng: np.random.Generator, sink: Callable,
                           progress: Callable[[float], None] | None = None) -> dict:
    """Adaptive render loop of one camera (T_W_cam = T_W_C @ T_off); ``sink(batch, t_us)`` gets
    each interval's events.

    Renders are placed so that no pixel's log intensity changes by more than
    ``max_log_step * contrast`` between two renders; an interval that changes more is split, down
    to ``min_render_dt_us``. Intervals still above the step at that floor come from sub-sample
    discontinuities (an edge crossing a sub-sample point flips it at once); their crossings are
    interpolated linearly like all others. Returns statistics: renders, rejected renders, accepted
    intervals, floor_intervals, and max_log_change over the intervals above the floor.
    """
    render = render_fn(world, config, T_off)
    cam = EventCamera(config.height, config.width, contrast=config.contrast,
                      contrast_sigma=config.contrast_sigma, refractory_us=config.refractory_us,
                      noise_rate_hz=config.noise_rate_hz, hot_pixels=config.hot_pixels,
                      hot_pixel_rate_hz=config.hot_pixel_rate_hz, rng=rng)
    end = int(round(config.duration * 1e6))
    step = config.max_log_step * config.contrast
    lo, hi = config.min_render_dt_us, config.max_render_dt_us
    t, L_prev = 0, render(0)
    cam.reset(L_prev)
    dt, n_render, n_reject, n_floor, n_accept, max_change = min(1000, hi), 1, 0, 0, 0, 0.0
    while t < end:
        t_next = min(t + dt, end)
        L_next = render(t_next)
        n_render += 1
        change = float(np.max(np.abs(L_next - L_prev)))
        scale = 0.8 * step / max(change, 1e-9)  # the interval that would have changed by 0.8 step
        if change > step and dt > lo:
            n_reject += 1
            dt = max(lo, int(dt * min(scale, 0.5)))
            continue
        sink(cam.step(L_prev, L_next, t, t_next), t_next)
        if progress is not None:
            progress((t_next - t) * 1e-6)
        n_accept += 1
        if change > step:  # at the floor: an edge jumped across a sub-sample point
            n_floor += 1
        else:
            max_change = max(max_change, change)
        t, L_prev = t_next, L_next
        dt = int(np.clip(dt * min(scale, 2.0), lo, hi))
    return {"renders": n_render, "rejected": n_reject, "intervals": n_accept,
            "floor_intervals": n_floor, "max_log_change": max_change}
