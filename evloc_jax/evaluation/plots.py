"""Evaluation figures (matplotlib, Agg backend, PNG written to a temporary name then renamed).

- ``error_distributions``: the paper's Fig. 3 in spirit: the distributions of the translation
  (cm) and rotation (deg) errors at the initial and at the refined pose, as histograms (top) and
  cumulative distributions (bottom).
- ``overlay``: the event frame as the base image with the map's edges drawn over it as sparse,
  outlined dots, at the initial, the refined and the true pose, with a legend; a good refinement
  puts the middle panel's dots on the event edges, as in the right one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from evloc_jax.data import files


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path) -> Path:
    """The figure as a PNG, written whole or not at all (``data.files``)."""
    try:
        with files.atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    finally:
        _pyplot().close(fig)
    return Path(path)


def error_distributions(init_t_cm, init_r_deg, ref_t_cm, ref_r_deg, path, *,
                        metric: str = "exact") -> Path:
    """Histograms and CDFs of translation / rotation errors, initial vs refined, as a PNG.

    All inputs are (N,) arrays over the same samples (outliers at their initial pose)."""
    plt = _pyplot()
    data = {"translation error [cm]": (np.asarray(init_t_cm), np.asarray(ref_t_cm)),
            "rotation error [deg]": (np.asarray(init_r_deg), np.asarray(ref_r_deg))}
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    for col, (label, (init, ref)) in enumerate(data.items()):
        both = np.concatenate([init, ref]) if len(init) else np.zeros(1)
        top = float(np.max(both)) if np.max(both) > 0 else 1.0
        bins = np.linspace(0.0, top * 1.02, 31)
        ax = axes[0, col]
        for values, colour, name in ((init, "tab:red", "initial"), (ref, "tab:blue", "refined")):
            median = np.median(values) if len(values) else float("nan")
            ax.hist(values, bins=bins, alpha=0.55, color=colour, label=f"{name} (median {median:.2f})")
        ax.set_xlabel(label)
        ax.set_ylabel("samples")
        ax.legend()
        ax = axes[1, col]
        for values, colour, name in ((init, "tab:red", "initial"), (ref, "tab:blue", "refined")):
            v = np.sort(values)
            ax.step(v, np.arange(1, len(v) + 1) / max(len(v), 1), where="post", color=colour, label=name)
        ax.set_xlabel(label)
        ax.set_ylabel("fraction of samples <= error")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
    fig.suptitle(f"pose errors before and after refinement ({len(data['translation error [cm]'][0])} "
                 f"samples, {metric} metric)")
    return _save(fig, path)


def _event_image(events: np.ndarray) -> np.ndarray:
    """(H, W) grey image of an (H, W, C) event frame for drawing under the map: white where no
    event fired, darker the more recent the pixel's event (the channel maximum)."""
    events = np.asarray(events, np.float32)
    value = events.max(axis=-1) if events.ndim == 3 else events
    top = float(value.max()) if value.size and value.max() > 0 else 1.0
    return np.where(value > 0, 0.6 - 0.5 * value / top, 1.0)


def map_edges(points, poses, intrinsics, depths, *, variation: float = 0.04, cell: float = 0.06,
              max_points: int = 500) -> list[np.ndarray]:
    """The pixels ``(M, 2)`` (column, row) of the map's edges as each pose sees them.

    ``points`` (N, 3): the map in the initial camera frame; ``poses`` (P, 4, 4): initial camera ->
    view (docs/method.md §5); ``depths`` (P, H, W): each view's occlusion-filtered depth map (m, 0 =
    empty). An edge point is a map point of surface variation above ``variation`` (voxel
    ``cell``; ``geometry.surface``, as the edge alignment picks them); it is drawn where it is
    visible: its pixel holds a depth within 3 % (+ 2 cm) of its own. At most ``max_points`` per
    view, an evenly spread subset, so that the events stay visible between them. A map without
    edges gives a sparse subset of its visible points instead."""
    from evloc_jax.geometry.depth import pad_rows
    from evloc_jax.geometry.surface import surface_variation

    pts = np.asarray(points, np.float32)
    fx, fy, cx, cy = (float(v) for v in np.asarray(intrinsics, np.float64).reshape(4))
    if len(pts):
        padded, valid = pad_rows([pts])
        var = np.asarray(surface_variation(padded[0], valid[0], float(cell)))[:len(pts)]
        chosen = pts[var > variation] if np.any(var > variation) else pts
    else:
        chosen = pts
    out = []
    for S, depth in zip(np.asarray(poses, np.float64), np.asarray(depths, np.float32)):
        h, w = depth.shape
        X = chosen.astype(np.float64) @ S[:3, :3].T + S[:3, 3]
        front = X[:, 2] > 1e-3
        z = np.where(front, X[:, 2], 1.0)
        u, v = fx * X[:, 0] / z + cx, fy * X[:, 1] / z + cy
        inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        ui, vi = u[inside].astype(int), v[inside].astype(int)
        d = depth[vi, ui]
        seen = (d > 0) & (np.abs(d - X[inside, 2]) <= 0.03 * d + 0.02)
        uv = np.stack([u[inside][seen], v[inside][seen]], axis=-1)
        if len(uv) > max_points:
            uv = uv[np.linspace(0, len(uv) - 1, max_points).round().astype(int)]
        out.append(uv)
    return out


POSE_COLOURS = ("tab:orange", "tab:blue", "tab:green")


def overlay(events, path, *, points, poses, depths, intrinsics, title: str = "",
            labels=("initial pose", "refined pose", "true pose"), variation: float = 0.04,
            cell: float = 0.06) -> Path:
    """One panel per pose: the event frame (H, W, C) as the base image (grey, recent events
    darker) and over it the map's edges as that pose sees them (``map_edges``: outlined dots of
    the pose's colour), with a legend. ``points`` (N, 3): the map in the initial camera frame;
    ``poses`` (P, 4, 4): initial camera -> each view; ``depths`` (P, H, W) m: their filtered
    depth maps; ``labels``: P panel titles. A good estimate puts its dots on the dark event
    edges as the true pose's do."""
    plt = _pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    grey = _event_image(events)
    h, w = grey.shape
    poses = np.asarray(poses, np.float64)
    edges = map_edges(points, poses, intrinsics, depths, variation=variation, cell=cell)
    n = len(poses)
    fig, axes = plt.subplots(1, n, figsize=(n * max(3.0, 4.0 * w / max(h, 1)), 4.3), squeeze=False)
    size = max(4.0, 3000.0 / max(h * w, 1) ** 0.5)
    for k, (ax, uv, label) in enumerate(zip(axes[0], edges, labels)):
        ax.imshow(grey, cmap="gray", vmin=0.0, vmax=1.0, interpolation="nearest")
        colour = POSE_COLOURS[min(k, len(POSE_COLOURS) - 1)]
        if len(uv):
            # a pixel (u, v) of method.md §4 covers [u, u + 1): its centre is drawn at u + 0.5 - 0.5
            ax.scatter(uv[:, 0] - 0.5, uv[:, 1] - 0.5, s=size, c=colour, edgecolors="black",
                       linewidths=0.4, alpha=0.9)
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.set_title(label, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    handles = [Patch(facecolor="0.25", edgecolor="none", label="events (darker: more recent)")]
    handles += [Line2D([], [], marker="o", linestyle="", markerfacecolor=POSE_COLOURS[min(k, 2)],
                       markeredgecolor="black", markeredgewidth=0.4,
                       label=f"map edges at the {label.split(':')[0].split(' (')[0]}")
                for k, label in enumerate(labels[:n])]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
    fig.subplots_adjust(bottom=0.12)
    if title:
        fig.suptitle(title)
    return _save(fig, path)
