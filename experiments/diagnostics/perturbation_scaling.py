"""What the network does with small, translation-only and rotation-only perturbations.

    python -m experiments.diagnostics.perturbation_scaling --ckpt RUN_OR_PTH --data data/synthetic \
        [--set "data.cache_dir='DIR'"] [--threshold 8] [--iters 12]

Evaluates like ``evloc evaluate`` on the config's validation split (``split="val"``; for
``synthetic_small``: synth_val_0, never a test scene), with its perturbations rescaled per row:

  full      the CSV as it is;
  t only    its translations, no rotation;      r only    its rotations, no translation;
  half      both halved;                        tiny      both x 0.02 (the pose is nearly right).

For each row: median initial -> refined errors, EPE, and an affine fit of the flow residual
(prediction - target, least squares over the supervised pixels of each sample): its mean
(dx, dy) px, its rotation-like part in degrees (on the image plane, x towards y) and its
scale-like part (expansion; 0.01 = 1 px at 100 px from the centre), as mean +- std over samples.
A residual that is the same for every sample of a scene is a bias of the network, not noise:
PnP turns a rotation-like residual into a rotation error however many pixels agree on it.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from experiments.common import CONFIG_HELP, experiment_config, validation_split

ROWS = (("full", 1.0, 1.0), ("t only", 1.0, 0.0), ("r only", 0.0, 1.0), ("half", 0.5, 0.5),
        ("tiny", 0.02, 0.02))


def affine_residual(residual, mask):
    """(dx, dy, rotation deg, scale) of one flow residual field.

    residual: (H, W, 2) px; mask: (H, W) bool, the pixels to fit (at least 3, not collinear).
    Fits r(x, y) = m + A [x - W/2, y - H/2] by least squares; returns the mean residual (dx, dy)
    over the mask, the rotation-like part asin((A10 - A01) / 2) in degrees and the scale-like part
    (A00 + A11) / 2.
    """
    import numpy as np

    ys, xs = np.nonzero(mask)
    if len(xs) < 3:
        raise ValueError(f"affine_residual needs >= 3 masked pixels, got {len(xs)}")
    h, w = mask.shape
    design = np.stack([np.ones(len(xs)), xs - w / 2, ys - h / 2], 1)
    d = np.asarray(residual, np.float64)[ys, xs]
    cu = np.linalg.lstsq(design, d[:, 0], rcond=None)[0]
    cv = np.linalg.lstsq(design, d[:, 1], rcond=None)[0]
    rot = np.degrees(np.arcsin(np.clip((cv[1] - cu[2]) / 2, -1, 1)))
    return float(d[:, 0].mean()), float(d[:, 1].mean()), float(rot), float((cu[1] + cv[2]) / 2)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", required=True, help="run folder, checkpoints/latest or .pth")
    p.add_argument("--config", help=CONFIG_HELP)
    p.add_argument("--data", default="data/synthetic", help="folder of the simulated sequences")
    p.add_argument("--iters", type=int, default=12)
    p.add_argument("--threshold", type=float, default=8.0, help="PnP inlier threshold, px")
    p.add_argument("--out", default="runs/perturbation_scaling", help="folder for the scaled CSVs")
    p.add_argument("--set", dest="overrides", action="append", default=[], help="config override")
    a = p.parse_args(argv)
    if a.iters < 1 or a.threshold <= 0:
        p.error("--iters must be >= 1 and --threshold > 0 pixels")

    import numpy as np

    from evloc_jax.config import load_config
    from evloc_jax.data.samples import SampleSource
    from evloc_jax.data.splits import write_perturbations
    from evloc_jax.evaluation import evaluate
    from evloc_jax.pose.localize import network_predictor
    from evloc_jax.weights import load_model

    cfg = load_config(experiment_config(a.ckpt, a.config), [f"data.root='{a.data}'", *a.overrides])
    split = validation_split(cfg)
    params = np.asarray(SampleSource(cfg.data, "val").perturbations, np.float64)
    model, variables = load_model(a.ckpt, cfg)
    base = network_predictor(model, variables, a.iters, cfg.localize.input_scale)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    name = cfg.data.val_sequence or "val_share"
    print(f"{split}, weights {a.ckpt}, {a.iters} iterations, PnP {a.threshold:g} px")
    print(f"{'row':8} {'init t':>7} {'init r':>6} {'ref t':>7} {'ref r':>6} {'EPE':>5}  "
          f"{'dx':>11} {'dy':>11} {'rot deg':>11} {'scale':>13}")
    for row, st, sr in ROWS:
        scaled = params * np.array([st] * 3 + [sr] * 3)
        csv = out / f"{name}_{cfg.data.val_camera}_{row.replace(' ', '_')}.csv"
        write_perturbations(csv, scaled)
        fits = []

        def predict(batch, fits=fits):
            flow = np.asarray(base(batch))
            mask = np.asarray(batch["mask"], bool).reshape(flow.shape[:3])
            for j in np.nonzero(np.asarray(batch["batch_valid"], bool) & mask.any((1, 2)))[0]:
                if mask[j].sum() >= 3:
                    fits.append(affine_residual(flow[j] - np.asarray(batch["flow"][j]), mask[j]))
            return flow

        c = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, val_perturbations=str(csv)),
                                localize=dataclasses.replace(cfg.localize, iters=a.iters,
                                                             max_reproj_error=a.threshold))
        s = evaluate(c, predict, split="val", progress=False, overlays=0).summary
        f = np.asarray(fits)
        cols = "  ".join(f"{m:>+6.2f}+-{sd:<4.2f}" for m, sd in zip(f.mean(0)[:3], f.std(0)[:3]))
        i_, r_ = s["initial"], s["refined"]
        print(f"{row:8} {i_['t_median_cm']:>7.2f} {i_['r_median_deg']:>6.2f} {r_['t_median_cm']:>7.2f} "
              f"{r_['r_median_deg']:>6.2f} {s['epe_px']:>5.2f}  {cols}  "
              f"{f[:, 3].mean():>+6.3f}+-{f[:, 3].std():.3f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
