"""simulate_sequence: one synthetic sequence in the M3ED layout, written atomically.

Frames (see docs/synthetic.md): world W (scene), left camera C (x right, y down, z forward),
LiDAR L (x forward, y left, z up) with T_C_L = ``trajectory.lidar_to_camera()``, map frame L0 =
the LiDAR frame at t = 0. Written keys:
  <name>_data.h5     /prophesee/{left,right}/{x,y,t,p,ms_map_idx}, .../calib/*,
                     /ouster/calib/T_to_prophesee_left (= T_C_L), /ovc/left/data, /ovc/ts,
                     /ovc/ts_map_prophesee_left_t (optional grayscale frames)
  <name>_pose_gt.h5  Ln_T_L0, Cn_T_C0 (N, 4, 4) float64, ts (N,) int64 us,
                     ts_map_prophesee_left (N,) uint64 = index of the first left event with t >= ts
  <name>_global.pcd  map points in L0, binary float32 x y z
so that camera-frame points at pose i are ``T_C_L @ Ln_T_L0[i] @ X_L0``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from evloc_jax.data.synthetic.config import SimulationConfig
from evloc_jax.data.synthetic.events import EventCamera
from evloc_jax.data.synthetic.lidar import sample_map
from evloc_jax.data.synthetic.refine import refine_interval, segment_events, tile_pixels, to_tiles
from evloc_jax.data.synthetic.scene import Scene, make_scene
from evloc_jax.data.synthetic.trajectory import (
    Flight, _euler_zyx, check_flight, default_orbit_radius, lidar_to_camera, make_flight, right_to_left)
from evloc_jax.data.synthetic import writer


class SequencePaths(NamedTuple):
    data: Path
    pose_gt: Path
    global_pcd: Path


class World(NamedTuple):
    """Everything a sequence is simulated from (also handy for tests and previews)."""

    scene: Scene
    flight: Flight
    T_C_L: np.ndarray  # (4, 4) LiDAR -> left camera
    T_Cl_Cr: np.ndarray  # (4, 4) right camera -> left camera


def build_world(config: SimulationConfig, seed: int) -> World:
    """Scene, flight and rig of a sequence; raises ValueError if the flight leaves the room."""
    probe = make_scene(seed, config.room_size, n_objects=0, n_panels=0)  # same room draw as below
    radius = default_orbit_radius(probe) if config.orbit_radius is None else config.orbit_radius
    keep_out = max(0.2, radius - 1.3)  # objects stay >= ~1 m from the orbit (wobble 0.25 m)
    scene = make_scene(seed, config.room_size, n_objects=config.n_objects, n_panels=config.n_panels,
                       keep_out_radius=keep_out, texture_contrast=config.texture_contrast)
    flight = make_flight(seed, scene, speed=config.speed, orbit_radius=radius, wobble_deg=config.wobble_deg)
    T_Cl_Cr = right_to_left(config.baseline)
    check_flight(flight, scene, config.duration, [T_Cl_Cr] if config.right_camera else [])
    return World(scene, flight, lidar_to_camera(), T_Cl_Cr)


def label_offsets(n: int, rng: np.random.Generator, max_deg: float, max_m: float) -> np.ndarray:
    """(n, 4, 4) offsets D_i (D_0 = I) with angles uniform in +-max_deg, shifts in +-max_m."""
    ang = np.deg2rad(rng.uniform(-max_deg, max_deg, (n, 3)))
    D = np.tile(np.eye(4), (n, 1, 1))
    D[:, :3, :3] = _euler_zyx(ang[:, 0], ang[:, 1], ang[:, 2])
    D[:, :3, 3] = rng.uniform(-max_m, max_m, (n, 3))
    D[0] = np.eye(4)
    return D


def pose_labels(world: World, ts_us: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ln_T_L0 and Cn_T_C0 (N, 4, 4) of the labelled poses ``T_C_W_label[i] = D_i @ T_C_W[i]``."""
    T_W_C = world.flight.camera_poses(ts_us * 1e-6)
    T_C_W_lab = offsets @ np.linalg.inv(T_W_C)
    Cn_T_C0 = T_C_W_lab @ T_W_C[0]
    T_L_C = np.linalg.inv(world.T_C_L)
    Ln_T_L0 = T_L_C @ Cn_T_C0 @ world.T_C_L
    return Ln_T_L0, Cn_T_C0


def _render_fn(world: World, config: SimulationConfig, T_off: np.ndarray):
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


def _tile_render_fn(world: World, config: SimulationConfig, T_off: np.ndarray):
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
    render = _render_fn(world, config, T_off)
    render_t = _tile_render_fn(world, config, T_off)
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
    render = _render_fn(world, config, T_off)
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


# Below this much work (sub-samples x seconds) a camera process's start-up (~3 s: importing JAX,
# compiling its own ray caster) costs more than the GIL contention of threads saves.
PROCESS_MIN_WORK = 1.0e6


def use_camera_processes(config: SimulationConfig, n_cams: int) -> bool:
    """The default of ``simulate_cameras(processes=None)``: one process per camera when there are
    several and the sequence is big enough (``PROCESS_MIN_WORK``), else threads."""
    work = config.width * config.height * config.supersample ** 2 * config.duration
    return n_cams > 1 and work >= PROCESS_MIN_WORK


def simulate_cameras(world: World, config: SimulationConfig, cams: list, sinks: list[Callable],
                     progress: Callable[[float], None] | None = None,
                     processes: bool | None = None) -> list[dict]:
    """Simulate several cameras (cams: [(T_off, rng)]) at once and feed each camera's batches to
    its sink ``sinks[i](batch, t_us)`` on the calling thread in an order that does not depend on
    timing: the pending batch with the smallest end time goes first (ties: the lower camera
    index). So the same seed writes byte-identical files however the cameras are run:
    ``processes`` True: one Python process per camera (``camera_process``; no shared GIL),
    False: one thread per camera (the ray caster releases the GIL, the numpy around it does not),
    None: ``use_camera_processes``. Returns each camera's render statistics (``simulate_camera``);
    an exception in a camera is raised here, and the other cameras are stopped."""
    import queue
    import threading

    if len(cams) == 1:
        return [simulate_camera(world, config, cams[0][0], cams[0][1], sinks[0], progress)]
    if processes is None:
        processes = use_camera_processes(config, len(cams))
    stop = threading.Event()
    queues = [queue.Queue(maxsize=4) for _ in cams]
    procs: list = []
    if processes:
        from evloc_jax.data.synthetic import camera_process

    def work(i: int) -> None:
        def put(item):
            while not stop.is_set():
                try:
                    queues[i].put(item, timeout=0.1)
                    return
                except queue.Full:
                    pass
            raise RuntimeError("simulation cancelled")

        try:
            if processes:
                for msg in camera_process.messages(procs[i]):
                    put(msg)
            else:
                T_off, rng = cams[i]
                stats = simulate_camera(world, config, T_off, rng, lambda b, t: put(("batch", b, t)))
                put(("done", stats, None))
        except BaseException as e:  # handed to the caller
            if not stop.is_set():
                put(("error", e, None))

    threads = [threading.Thread(target=work, args=(i,), daemon=True) for i in range(len(cams))]
    head: list = [None] * len(cams)
    stats: list = [None] * len(cams)
    last_t = [0] * len(cams)
    try:
        if processes:
            for T_off, rng in cams:
                procs.append(camera_process.start(world, config, T_off, rng))
        for th in threads:
            th.start()
        while any(st is None for st in stats):
            for i, q in enumerate(queues):
                while head[i] is None and stats[i] is None:
                    kind, a, b = q.get()
                    if kind == "error":
                        raise a
                    if kind == "done":
                        stats[i] = a
                    else:
                        head[i] = (a, b)
            ready = [i for i in range(len(cams)) if head[i] is not None]
            if not ready:
                continue
            i = min(ready, key=lambda j: (head[j][1], j))
            batch, t_us = head[i]
            head[i] = None
            sinks[i](batch, t_us)
            if progress is not None:
                progress((t_us - last_t[i]) * 1e-6)
            last_t[i] = t_us
    finally:
        stop.set()
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
        for th in threads:
            if th.is_alive():
                th.join()
        for proc in procs:
            proc.wait()
            proc.stdout.close()
    return stats


def _check_name(name: str) -> None:
    if not re.fullmatch(r"[A-Za-z0-9_.\-]+", name or "") or name.startswith("."):
        raise ValueError(f"sequence name {name!r} is not a plain file name; use letters, digits, _ - .")


def simulate_sequence(out_dir, name: str, config: SimulationConfig = SimulationConfig(), seed: int = 0,
                      progress: Callable[[float], None] | None = None,
                      report: dict | None = None, camera_processes: bool | None = None) -> SequencePaths:
    """Simulate one sequence into ``out_dir`` (created if needed) and return its three paths.

    All three files are written to hidden temporary names in ``out_dir`` and renamed at the end,
    so an interrupted run never leaves a half-written file under a final name. ``progress(ds)``
    is called with each simulated time step in seconds (total = duration x number of cameras).
    ``report``, if given, receives per-camera render statistics (renders, rejected, max change)
    and event counts. ``camera_processes``: run the left and right cameras in a process each
    (True), in threads (False) or choose by size (None; ``use_camera_processes``); the files are
    the same either way. Raises ValueError (before writing anything) for a bad name, config or
    flight.
    """
    if not isinstance(config, SimulationConfig):
        raise ValueError(f"config must be a SimulationConfig, got {type(config).__name__}")
    _check_name(name)
    world = build_world(config, seed)  # validates the flight before any file exists
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    final = SequencePaths(out / f"{name}_data.h5", out / f"{name}_pose_gt.h5", out / f"{name}_global.pcd")
    temp = SequencePaths(*(out / f".{p.name}.partial" for p in final))
    try:
        _write_all(world, config, seed, temp, progress, {} if report is None else report,
                   camera_processes)
        for tmp, dst in zip(temp, final):
            os.replace(tmp, dst)
    finally:
        for tmp in temp:
            tmp.unlink(missing_ok=True)
    return final


def _write_all(world: World, config: SimulationConfig, seed: int, paths: SequencePaths, progress,
               report: dict, camera_processes: bool | None) -> None:
    root = np.random.SeedSequence([seed, 0xE7E47])
    rng_left, rng_right, rng_map, rng_gt = (np.random.default_rng(s) for s in root.spawn(4))
    end = int(round(config.duration * 1e6))
    period = int(round(1e6 / config.pose_rate_hz))
    ts = np.arange(0, end + 1, period, dtype=np.int64)
    w, h = config.width, config.height
    with writer.open_h5(paths.data) as f:
        cams = [("left", np.eye(4), rng_left)]
        if config.right_camera:
            cams.append(("right", world.T_Cl_Cr, rng_right))
        groups = [f.create_group(f"prophesee/{cam_name}") for cam_name, _, _ in cams]
        writers = [writer.EventWriter(grp, end, extra_queries=ts) for grp in groups]
        all_stats = simulate_cameras(world, config, [(T_off, rng) for _, T_off, rng in cams],
                                     [ew.append for ew in writers], progress, camera_processes)
        ts_map = None
        for (cam_name, T_off, _), grp, ew, stats in zip(cams, groups, writers, all_stats):
            idx = ew.finish()
            report[cam_name] = dict(stats, events=ew.n)
            if cam_name == "left":
                ts_map = idx
            writer.write_calib(grp.create_group("calib"), config.intrinsics, w, h, T_off)
        writer.put(f.create_group("ouster/calib"), "T_to_prophesee_left", world.T_C_L)
        if config.grayscale:
            _write_grayscale(f, world, config, ts, ts_map)
    with writer.open_h5(paths.pose_gt) as f:
        offsets = label_offsets(len(ts), rng_gt, config.gt_offset_deg, config.gt_offset_m)
        Ln_T_L0, Cn_T_C0 = pose_labels(world, ts, offsets)
        writer.put(f, "Ln_T_L0", Ln_T_L0.astype(np.float64))
        writer.put(f, "Cn_T_C0", Cn_T_C0.astype(np.float64))
        writer.put(f, "ts", ts)
        writer.put(f, "ts_map_prophesee_left", ts_map.astype(np.uint64))
    pts_W = sample_map(world.scene, rng_map, spacing=config.map_spacing, noise=config.map_noise,
                       holes=config.map_holes, outliers=config.map_outliers)
    T_W_L0 = world.flight.camera_poses(np.zeros(1))[0] @ world.T_C_L
    pts_L0 = (pts_W - T_W_L0[:3, 3]) @ T_W_L0[:3, :3]
    writer.write_pcd(paths.global_pcd, pts_L0)


def _write_grayscale(f, world: World, config: SimulationConfig, ts: np.ndarray, ts_map: np.ndarray) -> None:
    """/ovc/left/data (N, H, W, 1) uint8 frames at the pose times, rendered from the left camera's
    pose and intrinsics (so /ovc/left/calib/T_to_prophesee_left is the identity)."""
    from evloc_jax.data.synthetic.render import LOG_EPS

    render = _render_fn(world, config, np.eye(4))
    frames = np.stack([np.exp(render(int(t))) - LOG_EPS for t in ts])
    frames = np.clip(np.rint(frames * 255), 0, 255).astype(np.uint8)[..., None]
    grp = f.create_group("ovc/left")
    writer.write_chunked(grp, "data", frames, (1, config.height, config.width, 1))
    writer.write_calib(grp.create_group("calib"), config.intrinsics, config.width, config.height, np.eye(4))
    writer.put(f["ovc"], "ts", ts)
    writer.put(f["ovc"], "ts_map_prophesee_left_t", ts_map.astype(np.uint64))
