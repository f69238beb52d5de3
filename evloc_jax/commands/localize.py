"""``evloc localize``: one window of events + a LiDAR map + an initial pose -> a refined pose.

Events (one of):
  --events F.npz      arrays x, y (pixels), t (int microseconds), p (0/1), optional height, width;
                      the window is (t_end - window, t_end], t_end = --t-end or the last event
  --h5 SEQ_data.h5    an M3ED-layout sequence (its _pose_gt.h5 and _global.pcd beside it) and
                      --t-end (microseconds): the window of --camera before t_end; the
                      calibration (intrinsics, size) comes from the file
  --frame F.npy       a ready event frame (H, W, C) in [0, 1]
Map: --map F (.pcd or .npy (N, 3), metres). Without --pose it is in the initial camera frame;
with --pose P (4 x 4 T_world_cam of the initial camera, camera -> world; .npy or text) it is in
the world frame. Intrinsics: --intrinsics fx,fy,cx,cy of the full image (--size H,W for --events
without height/width). The event frame is cropped (centred) to --crop H,W (default data.crop),
and the map's depth input is projected on that crop.

The window is localised by the one pipeline (``pose.localize.localize``, with the config's
[localize] and [edge_align] sections: the same as ``evloc evaluate``). Output: the estimate S
(initial camera -> refined camera, method.md §5), the refined camera pose (``T_world_cam @
inv(S)`` with --pose, else ``inv(S)`` in initial-camera coordinates), the outcome (``status``:
"ok", or why the window was not localised, in which case S is the identity) and the counts;
printed and written as JSON to --out. ``S_init_to_pnp`` is the estimate before the edge
alignment (``localize.edge_align``, on in the shipped demo config).
"""

from __future__ import annotations

import argparse

from evloc_jax.commands import inputs
from evloc_jax.errors import UserError

HELP = "localise one event window in a LiDAR map from an initial pose (prints and writes JSON)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--events", help="npz with x, y, t (us), p (0/1) [, height, width]")
    src.add_argument("--h5", help="M3ED-layout <seq>_data.h5 (with --t-end)")
    src.add_argument("--frame", help="npy event frame (H, W, C) in [0, 1]")
    parser.add_argument("--t-end", type=int, default=None, help="window end, microseconds")
    parser.add_argument("--camera", default="left", choices=("left", "right"), help="--h5 camera")
    parser.add_argument("--map", required=True, help="map points: .pcd or .npy (N, 3) metres")
    parser.add_argument("--pose", default=None,
                        help="4x4 T_world_cam of the initial camera (.npy or text): the map is in the "
                             "world frame; without it the map is in the initial camera frame")
    parser.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy of the full image (pixels)")
    parser.add_argument("--size", default=None, help="H,W of the full image (pixels)")
    parser.add_argument("--crop", default=None, help="H,W centred crop (default: data.crop)")
    parser.add_argument("--ckpt", required=True, help="orbax checkpoint folder or release .pth")
    parser.add_argument("--config", default=None, help="experiment TOML (default: the checkpoint's)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override a config value (repeatable), e.g. --set localize.passes=2")
    parser.add_argument("--out", default="localize.json", help="JSON output file")


def _event_input(args, cfg):
    """(frame (H, W, C) float32, intrinsics (4,) or None, window description)."""
    import numpy as np

    from evloc_jax.data.samples import event_frame
    from evloc_jax.data.types import EventWindow
    from evloc_jax.events.checks import EventError, check_events

    rep = cfg.data.representation
    if args.frame:
        path = inputs.input_file(args.frame, "--frame")
        try:
            frame = np.asarray(np.load(path, allow_pickle=False), np.float32)
        except (ValueError, OSError, EOFError) as err:
            raise UserError(f"--frame {path} is not a .npy array ({err})") from None
        if frame.ndim != 3 or not np.all(np.isfinite(frame)) or frame.min() < 0 or frame.max() > 1:
            raise UserError(f"--frame {path}: expected a finite (H, W, C) event frame in [0, 1], "
                            f"got shape {frame.shape}")
        return frame, None, {"frame": str(path)}
    if args.t_end is not None and args.t_end < 0:
        raise UserError(f"--t-end {args.t_end}: give the window's end in microseconds, >= 0")
    if args.h5:
        from evloc_jax.data.m3ed import M3EDSequence

        path = inputs.input_file(args.h5, "--h5")
        if not path.name.endswith("_data.h5"):
            raise UserError(f"--h5 {path}: expected an M3ED <sequence>_data.h5 file")
        if args.t_end is None:
            raise UserError("--h5 needs --t-end (the window's end, microseconds)")
        seq = M3EDSequence(path.parent, path.name[:-len("_data.h5")], window_us=cfg.data.window_us)
        calib = seq.calib(args.camera)
        window = seq.events_between(args.t_end - cfg.data.window_us, args.t_end, args.camera)
        frame, _ = event_frame(window, rep, calib.height, calib.width)
        return frame, np.asarray(calib.intrinsics, np.float64), {
            "h5": str(path), "camera": args.camera, "t_end_us": args.t_end, "events": len(window.t)}
    path = inputs.input_file(args.events, "--events")
    try:
        data = dict(np.load(path, allow_pickle=False))
    except (ValueError, OSError, EOFError) as err:
        raise UserError(f"--events {path} is not an .npz archive ({err})") from None
    missing = [k for k in ("x", "y", "t", "p") if k not in data]
    if missing:
        raise UserError(f"--events {path}: missing arrays {missing} (need x, y, t, p)")
    if "height" in data and "width" in data:
        h, w = int(data["height"]), int(data["width"])
    elif args.size:
        h, w = (int(v) for v in inputs.floats(args.size, 2, "--size"))
    else:
        raise UserError(f"--events {path} has no height/width arrays: pass --size H,W")
    try:  # the one event gate: sorted integer times, pixels inside the sensor, p in {0, 1}
        check_events(data["x"], data["y"], data["t"], data["p"], h, w, name=f"--events {path}")
    except EventError as err:
        raise UserError(str(err)) from None
    t = np.asarray(data["t"], np.int64)
    t_end = int(t.max()) if args.t_end is None and len(t) else int(args.t_end or 0)
    t_start = t_end - cfg.data.window_us
    keep = (t > t_start) & (t <= t_end)
    window = EventWindow(np.asarray(data["x"], np.int32)[keep], np.asarray(data["y"], np.int32)[keep],
                         t[keep], np.asarray(data["p"], np.int8)[keep], t_start, t_end)
    frame, _ = event_frame(window, rep, h, w)
    return frame, None, {"events_file": str(path), "t_end_us": t_end, "events": int(keep.sum())}


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from evloc_jax.data import augment
    from evloc_jax.evaluation.report import write_json
    from evloc_jax.geometry.camera import Intrinsics
    from evloc_jax.geometry.camera import crop as crop_intrinsics
    from evloc_jax.geometry.se3 import check_se3
    from evloc_jax.pose.localize import localize
    from evloc_jax.weights import load_model, resolve_config

    out = inputs.output_file(args.out)  # checked before the work, so no result is lost
    cfg = resolve_config(args.ckpt, args.config, args.set)
    points = inputs.point_map(args.map)
    T_world_init = inputs.rigid_pose(args.pose) if args.pose else None
    frame, intr, window = _event_input(args, cfg)
    if args.intrinsics:
        intr = np.asarray(inputs.floats(args.intrinsics, 4, "--intrinsics"), np.float64)
    if intr is None:
        raise UserError("pass --intrinsics fx,fy,cx,cy (pixels, full image)")
    if not (intr[0] > 0 and intr[1] > 0):
        raise UserError(f"--intrinsics {list(intr)}: the focal lengths fx, fy must be > 0 pixels")
    crop = (tuple(int(v) for v in inputs.floats(args.crop, 2, "--crop")) if args.crop
            else tuple(cfg.data.crop))
    h, w = frame.shape[:2]
    if crop[0] > h or crop[1] > w or min(crop) < 8 or crop[0] % 8 or crop[1] % 8:
        raise UserError(f"--crop {crop[0]},{crop[1]} must be multiples of 8 that fit the {h}x{w} "
                        "image: pass --crop H,W")

    if T_world_init is not None:  # world -> initial camera
        T = np.linalg.inv(T_world_init)
        points = points @ T[:3, :3].T + T[:3, 3]
    points = points.astype(np.float32)
    if not (points[:, 2] > 0).any():
        raise UserError(f"no map point of {args.map} lies in front of the initial camera: check "
                         "--pose (camera -> world) and the map's frame")
    top, left = augment.crop_offset(h, w, crop, None)
    frame = np.ascontiguousarray(frame[top:top + crop[0], left:left + crop[1]])
    intr_crop = np.asarray(crop_intrinsics(Intrinsics(*intr), top, left), np.float64)
    model, variables = load_model(args.ckpt, cfg)
    d = cfg.data
    S, info = localize(frame, points, intr_crop, model, variables, options=cfg.localize,
                       edge=cfg.edge_align, max_depth=d.max_depth, kernel=d.occlusion_kernel,
                       threshold=d.occlusion_threshold)
    check_se3(S, "the estimated pose")  # never a non-rigid result written
    S_inv = np.linalg.inv(S)
    aligned = cfg.localize.edge_align and info["success"]
    result = {
        "S_init_to_refined": S.tolist(), "S_init_to_pnp": np.asarray(info["S_pnp"]).tolist(),
        "success": info["success"], "status": info["status"], "num_matches": info["num_matches"],
        "num_inliers": info["num_inliers"], "edge_aligned": bool(aligned),
        "edge_points": info["edge_points"],
        "correction_translation_cm": float(np.linalg.norm(S_inv[:3, 3]) * 100.0),
        "correction_rotation_deg": float(np.degrees(np.arccos(np.clip((np.trace(S[:3, :3]) - 1) / 2,
                                                                      -1, 1)))),
        "crop": list(crop), "crop_intrinsics": intr_crop.tolist(),
        "iters": cfg.localize.iters, "passes": cfg.localize.passes, "window": window,
    }
    if T_world_init is not None:
        result["T_world_cam_initial"] = T_world_init.tolist()
        result["T_world_cam_refined"] = (T_world_init @ S_inv).tolist()
    else:
        result["T_init_cam_refined"] = S_inv.tolist()
    write_json(out, result)
    if info["success"]:
        print(f"localised: {info['num_matches']} matches, {info['num_inliers']} inliers"
              + (f"; then aligned the map's edges with the events ({info['edge_points']} edge "
                 "points)" if aligned else ""))
    else:
        print(f"NOT localised ({info['status']}): the initial pose is kept")
    print(f"correction: {result['correction_translation_cm']:.2f} cm, "
          f"{result['correction_rotation_deg']:.3f} deg")
    key = "T_world_cam_refined" if T_world_init is not None else "T_init_cam_refined"
    print(f"{key} =\n{np.array2string(np.asarray(result[key]), precision=5, suppress_small=True)}")
    print(f"wrote {out}")
    return 0
