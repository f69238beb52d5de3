"""``evloc simulate``: write synthetic sequences in the M3ED layout (see docs/synthetic.md)."""

from __future__ import annotations

import argparse

HELP = "simulate synthetic event-camera + LiDAR-map sequences in the M3ED layout"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output directory (created if needed)")
    parser.add_argument("--sequences", type=int, default=1, help="number of sequences (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first sequence; sequence k uses seed + k")
    parser.add_argument("--width", type=int, default=320, help="event camera width in pixels")
    parser.add_argument("--height", type=int, default=240, help="event camera height in pixels")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per sequence")
    parser.add_argument("--prefix", default="synthetic", help="sequence names are PREFIX_<k>")
    parser.add_argument("--speed", type=float, default=1.0, help="flight speed in m/s")
    parser.add_argument("--contrast", type=float, default=0.2, help="contrast threshold (log intensity)")
    parser.add_argument("--noise-rate", type=float, default=0.1, help="background events per pixel per second")
    parser.add_argument("--hot-pixels", type=int, default=0, help="number of hot pixels")
    parser.add_argument("--map-spacing", type=float, default=0.07, help="LiDAR map point spacing in m")
    parser.add_argument("--map-holes", type=int, default=0, help="number of empty discs in the map")
    parser.add_argument("--map-outliers", type=float, default=0.0, help="fraction of outlier map points")
    parser.add_argument("--gt-offset-deg", type=float, default=0.0, help="max label rotation offset (deg)")
    parser.add_argument("--gt-offset-m", type=float, default=0.0, help="max label translation offset (m)")
    parser.add_argument("--max-log-step", type=float, default=1.0,
                        help="max per-pixel log change between renders, in contrast steps (default 1; "
                             "larger is proportionally faster, crossings stay interpolated)")
    parser.add_argument("--psf", type=float, default=1.0, help="lens blur sigma in pixels (default 1.0)")
    parser.add_argument("--no-right", action="store_true", help="simulate the left camera only")
    parser.add_argument("--no-grayscale", action="store_true", help="skip the /ovc grayscale frames")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from evloc_jax.data.synthetic.config import SimulationConfig
    from evloc_jax.data.synthetic import build_world, simulate_sequence

    if args.sequences < 1:
        raise ValueError(f"--sequences {args.sequences}: give at least 1")
    config = SimulationConfig(
        width=args.width, height=args.height, duration=args.duration, speed=args.speed,
        contrast=args.contrast, noise_rate_hz=args.noise_rate, hot_pixels=args.hot_pixels,
        map_spacing=args.map_spacing, map_holes=args.map_holes, map_outliers=args.map_outliers,
        gt_offset_deg=args.gt_offset_deg, gt_offset_m=args.gt_offset_m,
        right_camera=not args.no_right, grayscale=not args.no_grayscale,
        max_log_step=args.max_log_step, psf_sigma_px=args.psf,
    )
    seeds = [args.seed + k for k in range(args.sequences)]
    for s in seeds:  # every flight is checked before the first file is written
        build_world(config, s)
    n_cams = 2 if config.right_camera else 1
    total_us = int(round(config.duration * 1e6)) * n_cams * len(seeds)  # integer steps: exact total
    with tqdm(total=total_us, unit="sim-s", unit_scale=1e-6, desc="simulate") as bar:
        for k, s in enumerate(seeds):
            name = f"{args.prefix}_{k}"
            report: dict = {}
            paths = simulate_sequence(args.out, name, config, s, progress=lambda ds: bar.update(int(round(ds * 1e6))),
                                      report=report)
            counts = ", ".join(f"{cam} {r['events']} events / {r['renders']} renders"
                               + (f" + {r['tile_renders']} tile renders" if "tile_renders" in r else "")
                               for cam, r in report.items())
            bar.write(f"{name}: {paths.data.name}, {paths.pose_gt.name}, {paths.global_pcd.name} ({counts})")
    return 0
