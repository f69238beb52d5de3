"""``evloc track --ckpt C --sequence S [--config F] [--init POSE | --init-perturbation ...]``.

Tracks a whole M3ED-layout sequence (``tracking.track``): from one initial pose at the first
window, every window is localised from the pose predicted by the previous estimates, and gated.
``--sequence`` names the files ``S_data.h5``, ``S_pose_gt.h5``, ``S_global.pcd`` (a path without
the suffix, or the ``_data.h5`` file itself). The initial pose: ``--init`` a camera -> map 4 x 4
matrix (``.npy`` or text) or a text file whose first pose line is TUM (``[t] tx ty tz qx qy qz
qw``); or ``--init-perturbation tx,ty,tz,rx,ry,rz`` (metres, degrees) of the ground truth at the
first window (docs/method.md §5); neither: the ground truth. Prints the summary (windows,
frames/s, accepted/rejected, losses, errors, ATE, RPE) and writes to ``--out``: estimate.tum,
groundtruth.tum, frames.csv, summary.json, trajectory.png, errors.png, overlays/
(``tracking.report``). Bad input (a sequence shorter than one window, an initial pose outside
the map or holding NaN, an output folder that cannot be written) is one line and exit status 2,
before any file is written.
"""

from __future__ import annotations

import argparse

HELP = "track a whole sequence from one initial pose (TUM trajectories, CSV, JSON, plots)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ckpt", required=True, help="orbax checkpoint folder or release .pth")
    parser.add_argument("--config", default=None, help="experiment TOML (default: the checkpoint's)")
    parser.add_argument("--sequence", required=True,
                        help="M3ED-layout sequence: DIR/NAME (or DIR/NAME_data.h5)")
    parser.add_argument("--camera", default="left", choices=("left", "right"), help="event camera")
    init = parser.add_mutually_exclusive_group()
    init.add_argument("--init", default=None,
                      help="initial camera -> map pose: a 4x4 matrix (.npy or text) or a TUM line")
    init.add_argument("--init-perturbation", default=None, metavar="TX,TY,TZ,RX,RY,RZ",
                      help="the ground truth at the first window moved by this perturbation "
                           "(metres, degrees; docs/method.md §5)")
    parser.add_argument("--t-start", type=float, default=None,
                        help="first window end, seconds from the first pose")
    parser.add_argument("--t-end", type=float, default=None, help="last window end, seconds")
    parser.add_argument("--max-frames", type=int, default=None, help="track at most N windows")
    parser.add_argument("--out", default="evloc_track", help="output folder (default ./evloc_track)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override a config value (repeatable), e.g. --set track.gain=1.0")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _sequence_path(text: str):
    from pathlib import Path

    path = Path(text)
    name = path.name[:-len("_data.h5")] if path.name.endswith("_data.h5") else path.name
    if not name:
        from evloc_jax.errors import UserError

        raise UserError(f"--sequence {text!r}: give DIR/NAME of the files NAME_data.h5, "
                         "NAME_pose_gt.h5, NAME_global.pcd")
    return path.parent, name


def read_pose(path: str):
    """A camera -> map pose (4, 4): a .npy or text 4 x 4 rigid matrix (``commands.inputs``), or
    a text file whose first pose line is TUM (``[timestamp] tx ty tz qx qy qz qw``)."""
    import numpy as np

    from evloc_jax.commands import inputs
    from evloc_jax.errors import UserError

    p = inputs.input_file(path, "--init")
    if p.suffix != ".npy":
        lines = [line for line in p.read_text(errors="replace").splitlines()
                 if line.strip() and not line.strip().startswith("#")]
        try:
            first = [float(v) for v in lines[0].replace(",", " ").split()] if lines else []
        except ValueError:
            first = []
        if len(first) in (7, 8):  # a TUM line
            from evloc_jax.tracking.trajectory import rows_to_poses

            row = first if len(first) == 8 else [0.0, *first]
            if not np.all(np.isfinite(row)):
                raise UserError(f"--init {path}: the pose holds NaN or inf; give a finite pose")
            return rows_to_poses(np.asarray(row))[1][0]
    if p.suffix != ".npy" and "nan" in p.read_text(errors="replace").lower():
        raise UserError(f"--init {path}: the pose holds NaN; give a finite camera -> map pose")
    return inputs.rigid_pose(p, "--init")


def parse_perturbation(text: str):
    """(6,) tx, ty, tz (m), rx, ry, rz (rad) from 'tx,ty,tz,rx,ry,rz' in metres and degrees."""
    import numpy as np

    from evloc_jax.errors import UserError

    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 6:
        raise UserError(f"--init-perturbation {text!r}: give 6 comma-separated numbers "
                        "tx,ty,tz,rx,ry,rz (metres, degrees)")
    p = np.asarray(values, np.float64)
    if not np.all(np.isfinite(p)):
        raise UserError(f"--init-perturbation {text!r} holds NaN or inf: give 6 finite numbers")
    return np.concatenate([p[:3], np.radians(p[3:])])


def run(args: argparse.Namespace) -> int:
    import time

    from evloc_jax.commands.inputs import output_dir
    from evloc_jax.data.m3ed import M3EDSequence
    from evloc_jax.pose.localize import network_predictor
    from evloc_jax.tracking import report
    from evloc_jax.tracking.tracker import track, window_indices
    from evloc_jax.weights import load_model, resolve_config

    start = time.time()
    out = output_dir(args.out)
    T_init = read_pose(args.init) if args.init else None
    perturbation = parse_perturbation(args.init_perturbation) if args.init_perturbation else None
    root, name = _sequence_path(args.sequence)
    cfg = resolve_config(args.ckpt, args.config, args.set)
    sequence = M3EDSequence(root, name, window_us=cfg.data.window_us,
                            local_map_x=cfg.data.local_map_x, local_map_y=cfg.data.local_map_y)
    window_indices(sequence, cfg.data.window_us, t_start_s=args.t_start, t_end_s=args.t_end,
                   max_frames=args.max_frames)  # a bad selection fails before the model loads
    model, variables = load_model(args.ckpt, cfg)
    predict = network_predictor(model, variables, cfg.localize.iters, cfg.localize.input_scale)
    search = (predict if cfg.track.search_iters == cfg.localize.iters else
              network_predictor(model, variables, cfg.track.search_iters, cfg.localize.input_scale))
    result = track(predict, sequence, cfg, camera=args.camera, T_init=T_init,
                   init_perturbation=perturbation, t_start_s=args.t_start, t_end_s=args.t_end,
                   max_frames=args.max_frames, predict_search=search,
                   progress=not args.no_progress)
    files = report.write_outputs(result, out, cfg, sequence)
    print(report.format_summary(report.summarize(result)))
    print(f"wrote {', '.join(p.name for k, p in files.items() if k != 'overlays')} and "
          f"{len(files['overlays'])} overlays in {out} ({time.time() - start:.0f} s)")
    return 0
