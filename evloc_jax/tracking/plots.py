"""Tracking figures (matplotlib, Agg; written through ``evaluation.plots``' atomic PNG save).

- ``top_view``: the map seen from above (a density image of its points in the map's x-y plane:
  walls, stacks of points, are dark) with the true and the estimated camera positions, the
  start, and the windows whose estimate was rejected.
- ``errors_over_time``: the translation and rotation errors of the tracked poses over time,
  accepted windows as dots, rejected ones as crosses, the times lost shaded.
"""

from __future__ import annotations

import numpy as np

from evloc_jax.evaluation.plots import _pyplot, _save


def top_view(result, map_points, path):
    plt = _pyplot()
    P = np.asarray(map_points, np.float64)
    est = result.T_est[:, :3, 3]
    pos = [est] + ([] if result.T_gt is None else [result.T_gt[:, :3, 3]])
    allp = np.concatenate(pos)
    lo, hi = allp[:, :2].min(0) - 1.5, allp[:, :2].max(0) + 1.5
    if len(P):  # the whole room when the map is small enough, else the flight's surroundings
        lo, hi = np.minimum(lo, np.percentile(P[:, :2], 0.5, axis=0)), \
            np.maximum(hi, np.percentile(P[:, :2], 99.5, axis=0))
    fig, ax = plt.subplots(figsize=(7, 7))
    if len(P):
        H, xe, ye = np.histogram2d(P[:, 0], P[:, 1], bins=300, range=[[lo[0], hi[0]], [lo[1], hi[1]]])
        ax.imshow(np.log1p(H.T), origin="lower", extent=(xe[0], xe[-1], ye[0], ye[-1]), cmap="Greys",
                  aspect="equal", alpha=0.8)
    accepted = np.asarray(result.frames["accepted"], bool)
    if result.T_gt is not None:
        gt = result.T_gt[:, :3, 3]
        ax.plot(gt[:, 0], gt[:, 1], "-", color="tab:green", lw=2.0, label="ground truth")
    ax.plot(est[:, 0], est[:, 1], "-", color="tab:blue", lw=1.2, label="tracked")
    if (~accepted).any():
        ax.plot(est[~accepted, 0], est[~accepted, 1], "x", color="tab:red", ms=5,
                label="rejected window (prediction kept)")
    ax.plot(*result.T_init[:2, 3], "o", color="tab:orange", ms=8, mec="black", label="initial pose")
    ax.plot(*est[0, :2], "s", color="tab:blue", ms=6, mec="black", label="first estimate")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_xlabel("map x [m]")
    ax.set_ylabel("map y [m]")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"{result.sequence}: top view on the map ({len(est)} windows)")
    return _save(fig, path)


def errors_over_time(result, path):
    plt = _pyplot()
    f = result.frames
    t = np.asarray(result.times_s, np.float64)
    accepted = np.asarray(f["accepted"], bool)
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for ax, key, label in ((axes[0], "t_err_cm", "translation error [cm]"),
                           (axes[1], "r_err_deg", "rotation error [deg]")):
        e = np.asarray(f[key], np.float64)
        ax.plot(t, e, "-", color="0.6", lw=0.8)
        ax.plot(t[accepted], e[accepted], ".", color="tab:blue", ms=4, label="accepted")
        ax.plot(t[~accepted], e[~accepted], "x", color="tab:red", ms=5, label="rejected")
        for loss in result.losses:
            end = loss["recovered_s"] if loss["recovered_s"] is not None else t[-1]
            ax.axvspan(loss["lost_s"], end, color="tab:red", alpha=0.12)
        ax.set_ylabel(label)
        ax.set_yscale("symlog", linthresh=1.0)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel("time [s]")
    fig.suptitle(f"{result.sequence}: errors of the tracked poses (shaded: lost)")
    return _save(fig, path)
