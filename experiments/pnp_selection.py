"""Would choosing PnP's pixels help? Oracle selections and the confidence head (docs/results.md).

    python experiments/pnp_selection.py --ckpt evloc_jax/assets/demo_small.pth --data data/synthetic \
        [--set "data.cache_dir='DIR'"] [--shares 0.1 0.25 0.5] [--blocks 8 16 32] [--threshold 8]

On the held-out scenes (``synthetic_benchmark``'s test sequences, their fixed perturbations), PnP
on the network's flow restricted, per sample, to a share of the depth pixels:

- *oracle, pixels*: those with the smallest end-point error against the target (every flow kept,
  ``out_of_view=True``): what a perfect per-pixel confidence could give;
- *oracle, blocks of b px*: the pixels of the b x b blocks with the smallest mean error: what a
  confidence that is right only about regions could give;
- *confidence head* (weights with ``model.confidence``): the most confident pixels
  (``models.confidence.top_share``), and the head's within-sample AUC for the best quarter of
  pixels (0.5 = no better than chance).

Prints refined / initial median ratios (translation / rotation) and outliers per row.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

from border_bias import heldout_flows  # noqa: E402
from synthetic_benchmark import CONFIG_HELP, experiment_config  # noqa: E402


def best_pixels(error, valid, share: float, block: int = 1):
    """Per sample, the ``share`` of the ``valid`` pixels with the smallest error (or, with
    ``block`` > 1, the pixels of the blocks with the smallest mean error over their valid pixels).

    error: (N, H, W) px (inf or NaN = no target: never picked); valid: (N, H, W) bool; H and W
    multiples of ``block``. Returns (N, H, W) bool, a subset of ``valid`` and of the finite errors.
    """
    import numpy as np

    from evloc_jax.models.confidence import top_share

    error = np.where(np.isfinite(error), np.asarray(error, np.float64), np.nan)
    valid = np.asarray(valid, bool) & np.isfinite(error)
    n, height, width = error.shape
    if height % block or width % block:
        raise ValueError(f"the image {height} x {width} is not a multiple of the block {block}")
    error = np.where(valid, error, np.nan)
    if block > 1:  # every pixel gets its block's mean error over the block's valid pixels
        blocks = error.reshape(n, height // block, block, width // block, block)
        count = np.sum(np.isfinite(blocks), axis=(2, 4))
        mean = np.nansum(blocks, axis=(2, 4)) / np.maximum(count, 1)
        error = np.where(valid, np.repeat(np.repeat(mean, block, 1), block, 2), np.nan)
    return top_share(-error, valid, share)  # the smallest errors are the most trusted


def within_sample_auc(score, error, valid, quantile: float = 0.25) -> float:
    """Mean over samples of the AUC of ``score`` (higher = trusted) for the label "error below the
    sample's ``quantile``" over its ``valid`` pixels (rank formula; 0.5 = chance)."""
    import numpy as np

    aucs = []
    for s, e, m in zip(np.asarray(score), np.asarray(error), np.asarray(valid, bool)):
        s, e = s[m], e[m]
        if e.size < 2:
            continue
        label = e < np.quantile(e, quantile)
        pos, neg = int(label.sum()), int((~label).sum())
        if pos == 0 or neg == 0:
            continue
        ranks = np.argsort(np.argsort(s, kind="stable"), kind="stable") + 1
        aucs.append((ranks[label].sum() - pos * (pos + 1) / 2) / (pos * neg))
    return float(np.mean(aucs)) if aucs else float("nan")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", required=True, help="run folder, checkpoints/latest or .pth")
    p.add_argument("--config", help=CONFIG_HELP)
    p.add_argument("--data", default="data/synthetic", help="folder of the simulated sequences")
    p.add_argument("--shares", type=float, nargs="+", default=[0.1, 0.25, 0.5])
    p.add_argument("--blocks", type=int, nargs="+", default=[8, 16, 32], help="block sizes, px")
    p.add_argument("--threshold", type=float, default=8.0, help="PnP inlier threshold, px")
    p.add_argument("--iters", type=int, default=12)
    p.add_argument("--set", dest="overrides", action="append", default=[], help="config override")
    a = p.parse_args()
    if any(not 0 < x <= 1 for x in a.shares) or any(b < 2 for b in a.blocks) or a.iters < 1 \
            or a.threshold <= 0:
        p.error("--shares must lie in (0, 1], --blocks be >= 2, --iters >= 1, --threshold > 0")

    import numpy as np

    from evloc_jax.config import load_config
    from evloc_jax.models.confidence import top_share
    from evloc_jax.pose.errors import pose_error
    from evloc_jax.pose.pnp import PnPOptions, solve_pnp_batch
    from evloc_jax.pose.weights import load_model

    cfg = load_config(experiment_config(a.ckpt, a.config), [f"data.root='{a.data}'", *a.overrides])
    model, variables = load_model(a.ckpt, cfg)
    h = heldout_flows(cfg, model, variables, a.iters)
    pred, depth, S_true = h["pred"], h["depth"], h["S_true"]
    error = np.where(h["kept_mask"], np.linalg.norm(pred - h["kept_flow"], axis=-1), np.inf)
    valid = depth > 0
    init_t, init_r = pose_error(np.tile(np.eye(4), (len(S_true), 1, 1)), S_true)
    options = PnPOptions(max_reproj_error=a.threshold)

    def row(name, keep):
        results = solve_pnp_batch(pred, np.where(keep, depth, 0.0) * cfg.data.max_depth,
                                  h["intrinsics"], options=options)
        t, r = pose_error(np.stack([res.pose for res in results]), S_true)
        fails = sum(not res.success for res in results)
        print(f"{name:44s} {100 * keep.sum() / valid.sum():6.1f} % {np.median(t) / np.median(init_t):7.3f}"
              f" {np.median(r) / np.median(init_r):7.3f} {fails:6d}", flush=True)

    print(f"{len(pred)} held-out samples, weights {a.ckpt}, {a.iters} iterations, PnP {a.threshold:g} px")
    print(f"{'PnP on':44s} {'pixels':>8s} {'t ratio':>7s} {'r ratio':>7s} {'outl.':>6s}")
    row("every depth pixel (method.md §10)", valid)
    for share in a.shares:
        row(f"oracle, pixels: best {share:g} per sample", best_pixels(error, valid, share))
    for block in a.blocks:
        for share in a.shares:
            row(f"oracle, {block} px blocks: best {share:g}", best_pixels(error, valid, share, block))
    if "confidence" in h:
        print(f"confidence head: within-sample AUC for the best quarter of pixels "
              f"{within_sample_auc(h['confidence'], error, valid & h['kept_mask']):.3f}")
        for share in a.shares:
            row(f"confidence head: top {share:g}", top_share(h["confidence"], valid, share))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
