"""The tracking report: summary, printed lines, and the files of ``evloc track`` (docs/tracking.md).

Files under the output folder, each written atomically (a temporary file beside it, then renamed)
after the whole flight was tracked, so a failed run leaves none of them half-written:
  estimate.tum, groundtruth.tum   the trajectories (``trajectory``: TUM, camera -> map)
  frames.csv                      one row per window (``tracker.FIELDS``)
  summary.json                    ``summarize``
  trajectory.png, errors.png      the top view on the map and the errors over time (``plots``)
  overlays/overlay_NNNNN.png      events under the map's edges at the predicted, the estimated
                                  and the true pose (``evaluation.plots.overlay``)
``evloc track`` checks the folder before any work (``commands.inputs.output_dir``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from evloc_jax.pose.localize import NO_EVENTS, NO_MAP
from evloc_jax.tracking import metrics

RPE_SECONDS = 1.0  # the RPE's delta: 1 s, as a number of frames of the flight's pose rate
CONVERGE_SECONDS = 1.0  # the start: the first second of the flight


def _stats(values) -> dict:
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return {"mean": None, "median": None, "max": None}
    return {"mean": float(np.mean(v)), "median": float(np.median(v)), "max": float(np.max(v))}


def rpe_frames(times_s) -> int:
    times = np.asarray(times_s, np.float64)
    if len(times) < 2:
        return 1
    return max(1, int(round(RPE_SECONDS / float(np.median(np.diff(times))))))


def summarize(result) -> dict:
    """JSON-able summary of a ``TrackResult``."""
    f = result.frames
    n = len(result.times_s)
    accepted = np.asarray(f["accepted"], bool)
    status = np.asarray(f["status"])
    reasons: dict = {}
    for kind in np.asarray(f["reject"])[~accepted]:
        reasons[str(kind)] = reasons.get(str(kind), 0) + 1
    out = {
        "sequence": result.sequence, "camera": result.camera, "frames": n,
        "t_first_s": float(result.times_s[0]), "t_last_s": float(result.times_s[-1]),
        "seconds": float(result.seconds), "frames_per_second": float(n / max(result.seconds, 1e-9)),
        "accepted": int(accepted.sum()), "rejected": int((~accepted).sum()),
        "rejected_by_reason": dict(sorted(reasons.items())),
        "windows_without_events": int(sum(str(x).startswith(NO_EVENTS) for x in status)),
        "windows_without_map": int(sum(str(x).startswith(NO_MAP) for x in status)),
        "searched": int(np.sum(np.asarray(f["state"]) == "search")),
        "losses": [dict(x) for x in result.losses],
        "lost_at_end": bool(np.asarray(f["lost"], bool)[-1]),
        "initial_pose_T_map_cam": np.asarray(result.T_init).tolist(),
    }
    if result.T_gt is not None:
        t = np.asarray(f["t_err_cm"], np.float64)
        r = np.asarray(f["r_err_deg"], np.float64)
        rel = np.asarray(result.times_s) - result.times_s[0]
        start = rel <= CONVERGE_SECONDS + 1e-9
        late = (rel > CONVERGE_SECONDS / 2) & start
        delta = rpe_frames(result.times_s)
        out["errors"] = {
            "t_cm": _stats(t), "r_deg": _stats(r),
            "after_first_second": {"t_cm": _stats(t[~start]), "r_deg": _stats(r[~start])},
            # the first window's prediction is the initial pose
            "initial": {"t_cm": float(f["pred_t_err_cm"][0]), "r_deg": float(f["pred_r_err_deg"][0])},
            # the second half of the first second: how far the start has converged
            "converging": {"t_cm": _stats(t[late]), "r_deg": _stats(r[late]),
                           "window_s": [CONVERGE_SECONDS / 2, CONVERGE_SECONDS]},
        }
        out["ate"] = metrics.ate(result.T_gt, result.T_est)
        out["rpe"] = {**metrics.rpe(result.T_gt, result.T_est, delta, all_pairs=True),
                      "delta_s": RPE_SECONDS}
    out["note"] = ("errors: the camera position (cm) and orientation (deg) in the map frame against "
                   "the ground truth, no alignment; the RPE over delta_frames (1 s), all pairs")
    return out


def format_summary(summary: dict) -> str:
    """The lines ``evloc track`` prints."""
    s = summary
    lines = [f"tracked {s['sequence']} ({s['camera']}): {s['frames']} windows, "
             f"{s['t_first_s']:.2f} .. {s['t_last_s']:.2f} s, {s['frames_per_second']:.2f} frames/s"]
    rej = ", ".join(f"{n} {k}" for k, n in s["rejected_by_reason"].items())
    lines.append(f"accepted {s['accepted']}, rejected {s['rejected']}" + (f" ({rej})" if rej else ""))
    if s["losses"]:
        parts = [f"{x['lost_s']:.2f} s -> " + (f"recovered {x['recovered_s']:.2f} s" if
                                                x["recovered_s"] is not None else "not recovered")
                 for x in s["losses"]]
        lines.append(f"lost {len(s['losses'])} time(s): " + "; ".join(parts))
    elif s["accepted"] == 0:  # "lost" starts from a track: a flight never acquired has none
        lines.append(f"never acquired: still searching after all {s['frames']} windows")
    else:
        lines.append("never lost")
    if "errors" in s:
        e = s["errors"]
        lines.append(f"error: median {e['t_cm']['median']:.2f} cm / {e['r_deg']['median']:.3f} deg, "
                     f"mean {e['t_cm']['mean']:.2f} cm / {e['r_deg']['mean']:.3f} deg "
                     f"(start {e['initial']['t_cm']:.1f} cm / {e['initial']['r_deg']:.2f} deg; "
                     f"{e['converging']['window_s'][0]:g}-{e['converging']['window_s'][1]:g} s: median "
                     f"{_num(e['converging']['t_cm']['median'])} cm / "
                     f"{_num(e['converging']['r_deg']['median'], 3)} deg)")
        a, r = s["ate"], s["rpe"]
        lines.append(f"ATE (no alignment) rmse {100 * a['trans_m']['rmse']:.2f} cm / "
                     f"{a['rot_deg']['rmse']:.3f} deg; RPE over {r['delta_s']:g} s "
                     f"({r['delta_frames']} frames) rmse "
                     + (f"{100 * r['trans_m']['rmse']:.2f} cm / {r['rot_deg']['rmse']:.3f} deg"
                        if r["pairs"] else "- (the flight is shorter)"))
    return "\n".join(lines)


def _num(v, digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def write_outputs(result, out_dir, cfg, sequence) -> dict:
    """Every file of the report (module docstring) under ``out_dir``; returns {kind: path(s)}."""
    from evloc_jax.evaluation import plots as eval_plots
    from evloc_jax.evaluation.report import write_csv, write_json
    from evloc_jax.pose.localize import depth_inputs
    from evloc_jax.tracking import plots
    from evloc_jax.tracking.tracker import FIELDS
    from evloc_jax.tracking.trajectory import write_tum

    out = Path(out_dir)
    summary = summarize(result)
    header = f"{result.sequence} ({result.camera}), camera -> map, evloc track"
    files = {"estimate": write_tum(out / "estimate.tum", result.stamps_us / 1e6, result.T_est,
                                   header=f"{header}: the estimate")}
    if result.T_gt is not None:
        files["groundtruth"] = write_tum(out / "groundtruth.tum", result.stamps_us / 1e6,
                                         result.T_gt, header=f"{header}: the ground truth")
    files["csv"] = write_csv(out / "frames.csv", result.frames, FIELDS)
    files["summary"] = write_json(out / "summary.json", summary)
    files["trajectory_plot"] = plots.top_view(result, sequence.global_map(), out / "trajectory.png")
    files["errors_plot"] = plots.errors_over_time(result, out / "errors.png")
    files["overlays"] = []
    d = cfg.data
    for item in result.overlays:
        h, w = item["events"].shape[:2]
        poses = [np.eye(4), item["S_est"]] + ([item["S_true"]] if item["S_true"] is not None else [])
        depth = depth_inputs([item["map"]] * len(poses), np.stack(poses),
                             np.tile(item["intrinsics"], (len(poses), 1)), h, w,
                             max_depth=d.max_depth, kernel=d.occlusion_kernel,
                             threshold=d.occlusion_threshold)[..., 0] * d.max_depth
        pt, pr, et, er = item["errors"]
        labels = [f"predicted pose: {pt:.1f} cm, {pr:.2f} deg",
                  f"estimate ({'accepted' if item['accepted'] else 'rejected'}): {et:.1f} cm, {er:.2f} deg"
                  if item["success"] else "estimate: not localised", "true pose"]
        path = out / "overlays" / f"overlay_{item['frame']:05d}.png"
        eval_plots.overlay(item["events"], path, points=item["map"], poses=np.stack(poses),
                           depths=depth, intrinsics=item["intrinsics"],
                           title=f"{result.sequence}, window {item['frame']} ({item['t_s']:.2f} s)",
                           labels=tuple(labels[:len(poses)]), variation=cfg.edge_align.variation,
                           cell=cfg.edge_align.cell)
        files["overlays"].append(path)
    return files
