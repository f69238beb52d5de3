"""How the localiser's estimate depends on its start, on the tracking validation flights.

    python -m experiments.diagnostics.tracking_response --data data/tracking [--stride 12] \
        [--set localize.passes=2] [--flights track_val_0]

For every ``--stride``-th window of the first 6 s of each validation flight (never a test
flight), the window is localised (``pose.localize.localize_batch``, the tracker's map handling)
from the true pose moved by each of a few fixed offsets, one axis at a time, in the true camera
(``T_start = T_true @ S``, docs/method.md §5): none, 20 cm along each camera axis (z: the optical
axis, both signs), 3 deg about each axis. Per offset it prints the estimate's error in the true
camera frame as the share of the offset left in it along the offset's axis (1: not corrected,
0: fully corrected; the median over windows), and the median error of the estimate. The
estimator's noise is the error from the true pose (offset "none"); how strongly the errors of
one window from different starts agree is the correlation printed last.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

SECONDS = 6.0  # the first 6 s of each flight
OFFSETS = (  # name, (tx, ty, tz m, rx, ry, rz deg)
    ("none", (0, 0, 0, 0, 0, 0)),
    ("tx +20 cm", (0.2, 0, 0, 0, 0, 0)),
    ("ty +20 cm", (0, 0.2, 0, 0, 0, 0)),
    ("tz +20 cm", (0, 0, 0.2, 0, 0, 0)),
    ("tz -20 cm", (0, 0, -0.2, 0, 0, 0)),
    ("rx +3 deg", (0, 0, 0, 3, 0, 0)),
    ("ry +3 deg", (0, 0, 0, 0, 3, 0)),
    ("rz +3 deg", (0, 0, 0, 0, 0, 3)),
)


def error_vector(T_true: np.ndarray, T_est: np.ndarray) -> np.ndarray:
    """(6,): the estimated camera's position (m) and rotation vector (deg) in the true camera."""
    from scipy.spatial.transform import Rotation

    E = np.linalg.inv(T_true) @ T_est
    return np.concatenate([E[:3, 3], np.degrees(Rotation.from_matrix(E[:3, :3]).as_rotvec())])


def main(argv=None) -> int:
    from evloc_jax.data.m3ed import M3EDSequence
    from evloc_jax.pose.localize import localize_batch, network_predictor
    from evloc_jax.tracking.tracker import EventFrames, LocalMaps, ground_truth, in_view
    from evloc_jax.weights import load_model, resolve_config
    from experiments.track_benchmark import CKPT, MARGIN, VALIDATION

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="data/tracking")
    p.add_argument("--ckpt", default=str(CKPT))
    p.add_argument("--stride", type=int, default=12)
    p.add_argument("--flights", default=",".join(VALIDATION))
    p.add_argument("--set", dest="overrides", action="append", default=[])
    a = p.parse_args(argv)
    flights = a.flights.split(",")
    if any(f not in VALIDATION for f in flights):
        p.error(f"--flights: validation flights only ({', '.join(VALIDATION)})")
    cfg = resolve_config(a.ckpt, None, a.overrides)
    model, variables = load_model(a.ckpt, cfg)
    predict = network_predictor(model, variables, cfg.localize.iters, cfg.localize.input_scale)
    d = cfg.data
    offsets = np.array([o for _, o in OFFSETS], np.float64)
    S_off = []
    for o in offsets:
        from scipy.spatial.transform import Rotation

        S = np.eye(4)
        S[:3, :3] = Rotation.from_rotvec(np.radians(o[3:])).as_matrix()
        S[:3, 3] = o[:3]
        S_off.append(S)
    errs = []  # (windows, offsets, 6)
    for name in flights:
        seq = M3EDSequence(Path(a.data), name, window_us=d.window_us, local_map_x=d.local_map_x,
                           local_map_y=d.local_map_y)
        frames, maps, gt = EventFrames(seq, "left", d, ()), LocalMaps(seq, "left", d), ground_truth(seq)
        h, w = frames.crop
        rel = (seq.ts - seq.ts[0]) / 1e6
        idx = np.flatnonzero(rel <= rel[MARGIN] + SECONDS + 1e-9)[MARGIN:][::a.stride]
        for i in idx:
            ev = frames(int(seq.ts[i]))[0]
            row = []
            for start in range(0, len(S_off), 4):
                T0 = [gt[i] @ S for S in S_off[start:start + 4]]
                pts = [in_view(maps(T), frames.intrinsics, h, w, cfg.track.view_margin_px) for T in T0]
                out = localize_batch(predict, np.stack([ev] * 4), pts,
                                     np.tile(frames.intrinsics, (4, 1)), options=cfg.localize,
                                     edge=cfg.edge_align, max_depth=d.max_depth,
                                     kernel=d.occlusion_kernel, threshold=d.occlusion_threshold)
                for j, T in enumerate(T0):
                    row.append(error_vector(gt[i], T @ np.linalg.inv(out.S[j])) if out.success[j]
                               else np.full(6, np.nan))
            errs.append(row)
            print(f"{name} window {i}: " + ", ".join(
                f"{n} {100 * np.linalg.norm(e[:3]):.1f} cm/{np.linalg.norm(e[3:]):.2f} deg"
                for (n, _), e in zip(OFFSETS, row)), flush=True)
    errs = np.asarray(errs)
    print(f"\n{len(errs)} windows, {cfg.localize}, overrides {a.overrides}")
    print("| start offset | share left along its axis (median) | median error t [cm] / r [deg] | "
          "median error along z [cm] |")
    print("|---|---|---|---|")
    for k, (n, o) in enumerate(OFFSETS):
        e = errs[:, k]
        axis = int(np.argmax(np.abs(o))) if np.any(o) else None
        scale = 1.0 if axis is None else (o[axis] if axis < 3 else o[axis])
        left = "" if axis is None else f"{np.nanmedian(e[:, axis] / scale):.2f}"
        print(f"| {n} | {left} | {100 * np.nanmedian(np.linalg.norm(e[:, :3], axis=1)):.1f} / "
              f"{np.nanmedian(np.linalg.norm(e[:, 3:], axis=1)):.2f} | "
              f"{100 * np.nanmedian(np.abs(e[:, 2])):.1f} |")
    base = errs[:, 0]
    corr = [np.corrcoef(base[:, c], errs[:, k, c])[0, 1] for k in range(1, len(OFFSETS)) for c in range(6)]
    print(f"correlation of each window's error from the true pose with its error from the other "
          f"starts (per axis, median): {np.nanmedian(corr):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
