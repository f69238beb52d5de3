"""Preview a simulated sequence: event frame of a window next to the projected LiDAR map.

Simulates one short sequence (or reads an existing one with --data/--pose/--pcd), takes the
100 ms event window ending at a pose time, and writes a PNG with three panels: the event frame
(red = positive, blue = negative polarity), the map projected at the labelled pose (plain-numpy
z-buffer, colour = depth) and the two overlaid. Run:
    python -m experiments.diagnostics.simulate_preview --out preview_out --width 320 --height 240 \
        --duration 0.5
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import h5py
import numpy as np


def event_frame(x, y, p, h, w) -> np.ndarray:
    """(H, W, 3) uint8 BGR: counts per polarity, red positive, blue negative, on white."""
    pos = np.bincount(y[p == 1].astype(int) * w + x[p == 1], minlength=h * w).reshape(h, w)
    neg = np.bincount(y[p == 0].astype(int) * w + x[p == 0], minlength=h * w).reshape(h, w)
    img = np.full((h, w, 3), 255, np.uint8)
    img[pos > 0] = (40, 40, 230)
    img[neg > 0] = (230, 80, 40)
    img[(pos > 0) & (neg > 0)] = (120, 40, 120)
    return img


def projected_depth(points_C, intr, h, w, spacing, max_depth=10.0) -> np.ndarray:
    """(H, W) float depth of the nearest projected point (0 = empty), plain numpy. Each point is
    splatted to a square of about its spacing on the image, so near surfaces look closed."""
    fx, fy, cx, cy = intr
    X = points_C[(points_C[:, 2] > 0.1) & (points_C[:, 2] < max_depth)]
    z = X[:, 2]
    u = np.rint(fx * X[:, 0] / z + cx).astype(int)
    v = np.rint(fy * X[:, 1] / z + cy).astype(int)
    r_px = np.clip(np.rint(0.6 * spacing * fx / z), 0, 6).astype(int)
    depth = np.full(h * w, np.inf)
    for dy in range(-6, 7):
        for dx in range(-6, 7):
            m = r_px >= max(abs(dx), abs(dy))
            uu, vv = u[m] + dx, v[m] + dy
            ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            np.minimum.at(depth, vv[ok] * w + uu[ok], z[m][ok])
    depth[~np.isfinite(depth)] = 0
    return depth.reshape(h, w)


def depth_colour(depth, max_depth=10.0) -> np.ndarray:
    img = cv2.applyColorMap(np.clip(255 - depth / max_depth * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_JET)
    img[depth == 0] = 0
    return img


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="preview_out", help="directory for the sequence and the PNGs")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--duration", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pose", type=int, nargs="*", default=None, help="pose indices (default: all but 0)")
    ap.add_argument("--reuse", action="store_true", help="reuse the sequence in --out if it exists")
    args = ap.parse_args(argv)

    from evloc_jax.data.pcd import read_pcd
    from evloc_jax.data.synthetic import SimulationConfig, simulate_sequence

    out = Path(args.out)
    cfg = SimulationConfig(width=args.width, height=args.height, duration=args.duration, right_camera=False)
    name = f"preview_{args.seed}"
    paths = [out / f"{name}{s}" for s in ("_data.h5", "_pose_gt.h5", "_global.pcd")]
    if not (args.reuse and all(p.exists() for p in paths)):
        report: dict = {}
        paths = simulate_sequence(out, name, cfg, args.seed, report=report)
        print("simulated", paths[0], report)
    data, pose_gt, pcd = paths
    with h5py.File(data) as f, h5py.File(pose_gt) as g:
        ev = {k: f[f"prophesee/left/{k}"][()] for k in ("x", "y", "t", "p")}
        T_C_L = f["ouster/calib/T_to_prophesee_left"][()]
        intr = f["prophesee/left/calib/intrinsics"][()]
        w, h = (int(v) for v in f["prophesee/left/calib/resolution"][()])
        Ln, ts, idx = g["Ln_T_L0"][()], g["ts"][()], g["ts_map_prophesee_left"][()]
    pts = read_pcd(pcd).astype(np.float64)
    for i in args.pose if args.pose else range(1, len(ts)):
        start = int(np.searchsorted(ev["t"], ts[i] - 100_000, side="right"))  # window (t - 100 ms, t]
        stop = int(np.searchsorted(ev["t"], ts[i], side="right"))
        frame = event_frame(ev["x"][start:stop], ev["y"][start:stop], ev["p"][start:stop], h, w)
        X_L = pts @ Ln[i][:3, :3].T + Ln[i][:3, 3]
        crop = (X_L[:, 0] > -1) & (X_L[:, 0] < 10) & (X_L[:, 1] > -5) & (X_L[:, 1] < 5)  # method.md §2
        X_C = X_L[crop] @ T_C_L[:3, :3].T + T_C_L[:3, 3]
        depth = projected_depth(X_C, intr, h, w, cfg.map_spacing)
        dimg = depth_colour(depth)
        overlay = frame.copy()
        has = depth > 0
        overlay[has] = (0.5 * overlay[has] + 0.5 * dimg[has]).astype(np.uint8)
        png = out / f"preview_{args.seed}_pose{i:03d}.png"
        cv2.imwrite(str(png), np.concatenate([frame, dimg, overlay], axis=1))
        print(f"pose {i}: t = {ts[i]} us, {stop - start} events (index at pose {idx[i]}), "
              f"{int(has.sum())} map pixels -> {png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
