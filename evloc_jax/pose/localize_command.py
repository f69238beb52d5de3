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
without height/width). The map's depth image and the event frame are cropped (centred) to
--crop H,W (default: eval.crop of the config, else data.crop).

Output: the estimate S (initial camera -> refined camera, method.md §5), the refined camera pose
(``T_world_cam @ inv(S)`` with --pose, else ``inv(S)`` in initial-camera coordinates), PnP
success and counts; printed and written as JSON to --out. With ``eval.edge_align`` (the shipped
demo config has it) a successful PnP estimate is then refined by aligning the map's edges with
the events (``pose.edge_alignment``); the JSON also holds the PnP estimate, ``S_init_to_pnp``.
"""

from __future__ import annotations

import argparse

HELP = "localise one event window in a LiDAR map from an initial pose (prints and writes JSON)"


def _floats(text: str, n: int, name: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != n:
        raise ValueError(f"{name} must be {n} comma-separated numbers, got {text!r}")
    return values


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
    parser.add_argument("--crop", default=None, help="H,W centred crop (default: eval.crop, else data.crop)")
    parser.add_argument("--ckpt", required=True, help="orbax checkpoint folder or release .pth")
    parser.add_argument("--config", default=None, help="experiment TOML (default: the checkpoint's)")
    parser.add_argument("--iters", type=int, default=None, help="RAFT iterations (default eval.iters)")
    parser.add_argument("--out", default="localize.json", help="JSON output file")


def _read_matrix(path: str):
    import numpy as np

    T = np.load(path) if path.endswith(".npy") else np.loadtxt(path)
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"--pose {path}: expected a 4x4 matrix, got shape {T.shape}")
    return T


def _read_map(path: str):
    import numpy as np

    from evloc_jax.data.pcd import read_pcd

    points = read_pcd(path) if path.endswith(".pcd") else np.load(path)
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"--map {path}: expected (N, 3) points with N > 0, got shape {points.shape}")
    return points


def _event_input(args, cfg):
    """(frame (H, W, C) float32, intrinsics (4,) or None, window description)."""
    import numpy as np

    from evloc_jax.data.m3ed import EventWindow
    from evloc_jax.data.samples import event_frame

    rep = cfg.data.representation
    if args.frame:
        frame = np.asarray(np.load(args.frame), np.float32)
        if frame.ndim != 3:
            raise ValueError(f"--frame {args.frame}: expected (H, W, C), got shape {frame.shape}")
        return frame, None, {"frame": args.frame}
    if args.h5:
        from pathlib import Path

        from evloc_jax.data.m3ed import M3EDSequence

        path = Path(args.h5)
        if not path.name.endswith("_data.h5"):
            raise ValueError(f"--h5 {path}: expected an M3ED <sequence>_data.h5 file")
        if args.t_end is None:
            raise ValueError("--h5 needs --t-end (window end in microseconds)")
        seq = M3EDSequence(path.parent, path.name[:-len("_data.h5")], window_us=cfg.data.window_us)
        calib = seq.calib(args.camera)
        window = seq.events_between(args.t_end - cfg.data.window_us, args.t_end, args.camera)
        frame, _ = event_frame(window, rep, calib.height, calib.width)
        return frame, np.asarray(calib.intrinsics, np.float64), {
            "h5": str(path), "camera": args.camera, "t_end_us": args.t_end, "events": len(window.t)}
    data = np.load(args.events)
    missing = [k for k in ("x", "y", "t", "p") if k not in data]
    if missing:
        raise ValueError(f"--events {args.events}: missing arrays {missing} (need x, y, t, p)")
    if "height" in data and "width" in data:
        h, w = int(data["height"]), int(data["width"])
    elif args.size:
        h, w = (int(v) for v in _floats(args.size, 2, "--size"))
    else:
        raise ValueError(f"--events {args.events} has no height/width arrays: pass --size H,W")
    t = np.asarray(data["t"], np.int64)
    t_end = int(t.max()) if args.t_end is None and len(t) else int(args.t_end or 0)
    t_start = t_end - cfg.data.window_us
    keep = (t > t_start) & (t <= t_end)
    order = np.argsort(t[keep], kind="stable")
    x, y = np.asarray(data["x"], np.int32)[keep][order], np.asarray(data["y"], np.int32)[keep][order]
    if len(x) and (x.min() < 0 or y.min() < 0 or x.max() >= w or y.max() >= h):
        raise ValueError(f"--events {args.events}: pixels outside the {w}x{h} image")
    window = EventWindow(x, y, t[keep][order], np.asarray(data["p"], np.int8)[keep][order],
                         t_start, t_end)
    frame, _ = event_frame(window, rep, h, w)
    return frame, None, {"events_file": args.events, "t_end_us": t_end, "events": int(keep.sum())}


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from evloc_jax.config import evaluation_config
    from evloc_jax.data import augment
    from evloc_jax.data.samples import assemble
    from evloc_jax.pose.localize import localize
    from evloc_jax.pose.pnp import PnPOptions
    from evloc_jax.pose.report import write_json
    from evloc_jax.pose.weights import load_model, resolve_config

    cfg = resolve_config(args.ckpt, args.config)
    frame, intr, window = _event_input(args, cfg)
    if args.intrinsics:
        intr = np.asarray(_floats(args.intrinsics, 4, "--intrinsics"), np.float64)
    if intr is None:
        raise ValueError("pass --intrinsics fx,fy,cx,cy (pixels, full image)")
    crop = (tuple(int(v) for v in _floats(args.crop, 2, "--crop")) if args.crop
            else tuple(evaluation_config(cfg).data.crop))
    h, w = frame.shape[:2]
    if crop[0] > h or crop[1] > w:
        raise ValueError(f"crop {crop[0]}x{crop[1]} is larger than the {h}x{w} image: pass --crop H,W")

    points = _read_map(args.map)
    T_world_init = _read_matrix(args.pose) if args.pose else None
    if T_world_init is not None:  # world -> initial camera
        T = np.linalg.inv(T_world_init)
        points = points @ T[:3, :3].T + T[:3, 3]
    points = points[points[:, 2] > 0].astype(np.float32)
    if len(points) == 0:
        raise ValueError(f"no map point of {args.map} lies in front of the initial camera: check "
                         "--pose (camera -> world) and the map's frame")
    # the initial view: S = identity makes assemble's "true" camera the initial one
    sample = assemble(frame, points, intr, np.eye(4, dtype=np.float32), crop=crop,
                      offset=augment.crop_offset(h, w, crop, None), max_depth=cfg.data.max_depth,
                      kernel=cfg.data.occlusion_kernel, threshold=cfg.data.occlusion_threshold)
    model, variables = load_model(args.ckpt, cfg)
    iters = cfg.eval.iters if args.iters is None else int(args.iters)
    S, info = localize(sample["events"], sample["depth"], sample["intrinsics"], model, variables,
                       iters=iters, max_depth=cfg.data.max_depth,
                       pnp_options=PnPOptions(max_reproj_error=float(cfg.eval.max_reproj_error)),
                       confident_share=cfg.eval.confident_share)
    extra = {}
    if cfg.eval.edge_align and info["success"]:  # the extension after PnP (pose/edge_alignment.py)
        from evloc_jax.pose.edge_alignment import options_from_config, refine_poses

        S_pnp = S
        S_ref, used = refine_poses(S[None], [points], sample["events"][None],
                                   np.asarray(sample["intrinsics"])[None],
                                   options_from_config(cfg.eval, cfg.data))
        S = S_ref[0]
        extra = {"S_init_to_pnp": S_pnp.tolist(), "edge_points": int(used[0])}
    S_inv = np.linalg.inv(S)
    result = {
        "S_init_to_refined": S.tolist(),
        "success": info["success"], "num_matches": info["num_matches"],
        "num_inliers": info["num_inliers"], "edge_aligned": bool(extra), **extra,
        "correction_translation_cm": float(np.linalg.norm(S_inv[:3, 3]) * 100.0),
        "correction_rotation_deg": float(np.degrees(np.arccos(np.clip((np.trace(S[:3, :3]) - 1) / 2, -1, 1)))),
        "crop": list(crop), "crop_intrinsics": np.asarray(sample["intrinsics"], float).tolist(),
        "iters": iters, "window": window,
    }
    if T_world_init is not None:
        result["T_world_cam_initial"] = T_world_init.tolist()
        result["T_world_cam_refined"] = (T_world_init @ S_inv).tolist()
    else:
        result["T_init_cam_refined"] = S_inv.tolist()
    write_json(args.out, result)
    print(f"PnP {'succeeded' if info['success'] else 'FAILED (initial pose kept)'}: "
          f"{info['num_matches']} matches, {info['num_inliers']} inliers"
          + (f"; then aligned the map's edges with the events ({extra['edge_points']} edge points)"
             if extra else ""))
    print(f"correction: {result['correction_translation_cm']:.2f} cm, "
          f"{result['correction_rotation_deg']:.3f} deg")
    key = "T_world_cam_refined" if T_world_init is not None else "T_init_cam_refined"
    print(f"{key} =\n{np.array2string(np.asarray(result[key]), precision=5, suppress_small=True)}")
    print(f"wrote {args.out}")
    return 0
