"""Evaluation figures (matplotlib, Agg backend, PNG written to a temporary name then renamed).

- ``error_distributions``: the paper's Fig. 3 in spirit: the distributions of the translation
  (cm) and rotation (deg) errors at the initial and at the refined pose, as histograms (top) and
  cumulative distributions (bottom).
- ``overlay``: the event frame with the depth map drawn over it (inverse depth, coloured) at the
  initial, the refined and the true pose; a good refinement makes the middle panel look like the
  right one, with the depth edges on the event edges.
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
    """(H, W) grey image of an (H, W, C) event frame: the channel maximum."""
    events = np.asarray(events, np.float32)
    return events.max(axis=-1) if events.ndim == 3 else events


def overlay(events, depth_init, depth_refined, depth_true, path, *, title: str = "",
            labels=("initial pose", "refined pose", "true pose"), max_depth: float = 10.0) -> Path:
    """Event frame (H, W, C) under the depth maps (H, W) metres (0 = empty) of three poses, PNG."""
    plt = _pyplot()
    grey = _event_image(events)
    depths = [np.asarray(d, np.float32) for d in (depth_init, depth_refined, depth_true)]
    h, w = grey.shape
    fig, axes = plt.subplots(1, 3, figsize=(3 * max(3.0, 4.0 * w / max(h, 1)), 4.0))
    for ax, depth, label in zip(axes, depths, labels):
        ax.imshow(grey, cmap="gray", vmin=0.0, vmax=max(float(grey.max()), 1e-6), interpolation="nearest")
        rows, cols = np.nonzero(depth > 0)
        # inverse depth: near points stand out, as in the usual LiDAR overlays
        sc = ax.scatter(cols, rows, c=1.0 / depth[rows, cols], s=max(0.5, 2000.0 / max(h * w, 1) ** 0.5),
                        cmap="turbo", vmin=1.0 / max_depth, vmax=1.0, alpha=0.6, linewidths=0)
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.set_title(label, fontsize=9)
        ax.set_axis_off()
    fig.colorbar(sc, ax=axes, fraction=0.02, label="inverse depth [1/m]")
    if title:
        fig.suptitle(title)
    return _save(fig, path)
