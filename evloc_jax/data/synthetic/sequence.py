"""simulate_sequence: one synthetic sequence in the M3ED layout, written atomically.

Frames (see docs/synthetic.md): world W (scene), left camera C (x right, y down, z forward),
LiDAR L (x forward, y left, z up) with T_C_L = ``trajectory.lidar_to_camera()``, map frame L0 =
the LiDAR frame at t = 0. Written keys:
  <name>_data.h5     /prophesee/{left,right}/{x,y,t,p,ms_map_idx}, .../calib/*,
                     /ouster/calib/T_to_prophesee_left (= T_C_L), /ovc/left/data, /ovc/ts,
                     /ovc/ts_map_prophesee_left_t (optional grayscale frames)
  <name>_pose_gt.h5  Ln_T_L0, Cn_T_C0 (N, 4, 4) float64, ts (N,) int64 us,
                     ts_map_prophesee_left (N,) uint64 = index of the first left event with t >= ts
  <name>_global.pcd  map points in L0, binary float32 x y z (``data.pcd.write_pcd``)
so that camera-frame points at pose i are ``T_C_L @ Ln_T_L0[i] @ X_L0``.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np

from evloc_jax.data.pcd import write_pcd
from evloc_jax.data.synthetic import writer
from evloc_jax.data.synthetic.config import SimulationConfig
from evloc_jax.data.synthetic.render_loop import render_fn
from evloc_jax.data.synthetic.schedule import simulate_cameras
from evloc_jax.data.synthetic.world import World, build_world, label_offsets, map_points, pose_labels


class SequencePaths(NamedTuple):
    data: Path
    pose_gt: Path
    global_pcd: Path


def check_name(name: str) -> None:
    """Raise ValueError unless ``name`` is a plain file name (the three files are named after it)."""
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
    check_name(name)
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
    write_pcd(paths.global_pcd, map_points(world, config, rng_map))


def _write_grayscale(f, world: World, config: SimulationConfig, ts: np.ndarray, ts_map: np.ndarray) -> None:
    """/ovc/left/data (N, H, W, 1) uint8 frames at the pose times, rendered from the left camera's
    pose and intrinsics (so /ovc/left/calib/T_to_prophesee_left is the identity)."""
    from evloc_jax.data.synthetic.render import LOG_EPS

    render = render_fn(world, config, np.eye(4))
    frames = np.stack([np.exp(render(int(t))) - LOG_EPS for t in ts])
    frames = np.clip(np.rint(frames * 255), 0, 255).astype(np.uint8)[..., None]
    grp = f.create_group("ovc/left")
    writer.write_chunked(grp, "data", frames, (1, config.height, config.width, 1))
    writer.write_calib(grp.create_group("calib"), config.intrinsics, config.width, config.height, np.eye(4))
    writer.put(f["ovc"], "ts", ts)
    writer.put(f["ovc"], "ts_map_prophesee_left_t", ts_map.astype(np.uint64))
