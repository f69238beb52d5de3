"""How good must the flow be? PnP on the validation scene with the network's flow and with
corrupted copies of the target flow (docs/results.md).

    python -m experiments.diagnostics.pnp_sensitivity --ckpt runs/synthetic_small \
        --data data/synthetic [--set "data.cache_dir='DIR'"] [--threshold 8] [--noise 4 8]
        [--scale 0.8] [--cell 8 32] [--parallax 0.8 0.6]

Rows, each evaluated like ``evloc evaluate`` on the config's validation split (``split="val"``;
for ``synthetic_small``: synth_val_0, never a test scene) with the PnP threshold ``--threshold``:
  model            the network's flow (``localize.iters`` iterations);
  target           the target flow itself: exact where supervised, 0 at the other depth pixels;
  ... on supervised pixels   the same predictor, but PnP sees only the pixels with a target
                   (the flow is NaN elsewhere, which drops those pixels from PnP);
  target x s       the target shrunk by ``--scale`` (an under-confident network);
  target + N(0, s) the target plus Gaussian noise of s px per component (``--noise``), seed 0,
                   independent per pixel;
  ... smooth, cell c   the same noise drawn on a grid of c x c px cells and bilinearly upsampled
                   (``--cell``): errors correlated over ~c px, like a network's coarse flow;
  target, parallax x s   the part of the target that varies with inverse depth (``parallax_fit``)
                   scaled by s about its mean (``--parallax``), the rest kept: a flow whose near
                   points move too little against the far ones, which PnP reads as rotation.
With ``--only-model`` just the model's row. Also printed: the model's implied pose error
(``training.pose_loss.implied_pose_error``, the first-order least-squares pose error of its flow
error), median size and per-axis signed median and spread, to set beside its PnP row.
Comparing the model's row with corrupted targets of the same EPE tells which kind of error the
model makes, and what EPE a network must reach before PnP localises.
Also printed: the model's mean EPE on supervised pixels, its least-squares scale k against the
target (pred ~ k target) and the EPE left after that scale; and, over samples, how the model's
per-sample ``parallax_fit`` coefficients follow the target's (slope and correlation of the
inverse-depth term, what translation moves, and of the constant term, what rotation moves).
"""

from __future__ import annotations

import argparse
import dataclasses

from experiments.common import CONFIG_HELP, experiment_config, validation_split

MIN_PIXELS = 10  # supervised pixels a sample needs before its flow is fitted or rescaled


def supervised(batch):
    """(B, H, W) bool: the pixels of ``batch`` that have a target flow."""
    return batch["mask"].astype(bool).reshape(batch["depth"].shape[:3])


def on_supervised_pixels(predict):
    """``predict`` with its flow set to NaN where the batch has no target: PnP drops a pixel of
    non-finite flow (``pose.pnp.correspondences``), so it sees only the supervised pixels, and the
    EPE, taken over those pixels, is unchanged."""
    import numpy as np

    def wrapped(batch):
        flow = np.asarray(predict(batch), np.float32)
        return np.where(supervised(batch)[..., None], flow, np.float32(np.nan))
    return wrapped


def parallax_fit(flow, inv_depth, mask):
    """Least-squares fit of one flow field as ``a + b / d + c (x - W/2) + e (y - H/2)``.

    flow: (H, W, 2) px; inv_depth: (H, W) 1/m; mask: (H, W) bool, the pixels to fit (>= 4, with
    some spread in inverse depth). Returns (4, 2) float64: rows a (px), b (px m), c, e; columns
    the x and y flow. For a small camera motion b ~ f t and a ~ f omega (translation and rotation
    across the optical axis): how PnP tells them apart is b against a.
    """
    import numpy as np

    ys, xs = np.nonzero(mask)
    if len(xs) < 4:
        raise ValueError(f"parallax_fit needs >= 4 masked pixels, got {len(xs)}")
    h, w = mask.shape
    design = np.stack([np.ones(len(xs)), inv_depth[ys, xs], xs - w / 2, ys - h / 2], 1)
    return np.linalg.lstsq(design, np.asarray(flow, np.float64)[ys, xs], rcond=None)[0]


def scale_parallax(flow, inv_depth, mask, s):
    """``flow`` with its fitted inverse-depth term (``parallax_fit``) scaled by ``s`` about its
    mean over ``mask``; the constant, affine and unexplained parts are kept. (H, W, 2)."""
    import numpy as np

    b = parallax_fit(flow, inv_depth, mask)[1]
    out = np.array(flow, np.float64)
    mean = inv_depth[mask].mean()
    out[mask] += (s - 1.0) * (inv_depth[mask] - mean)[:, None] * b
    return out.astype(np.asarray(flow).dtype)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", required=True, help="run folder or .pth")
    p.add_argument("--config", help=CONFIG_HELP)
    p.add_argument("--data", default="data/synthetic", help="folder of the simulated sequences")
    p.add_argument("--threshold", type=float, default=8.0, help="PnP max reprojection error, px")
    p.add_argument("--noise", type=float, nargs="*", default=[4.0, 8.0], help="sigmas, px")
    p.add_argument("--scale", type=float, nargs="*", default=[0.8])
    p.add_argument("--cell", type=int, nargs="*", default=[8, 32], help="smooth-noise cells, px")
    p.add_argument("--parallax", type=float, nargs="*", default=[0.8, 0.6],
                   help="scales of the target's inverse-depth term")
    p.add_argument("--only-model", action="store_true", help="only the model's row")
    p.add_argument("--set", dest="overrides", action="append", default=[], help="config override")
    a = p.parse_args(argv)
    if a.threshold <= 0 or any(c < 1 for c in a.cell):
        p.error("--threshold must be > 0 pixels and --cell >= 1")

    import jax.numpy as jnp
    import numpy as np

    from evloc_jax.config import load_config
    from evloc_jax.evaluation import evaluate, memoised
    from evloc_jax.pose.localize import network_predictor
    from evloc_jax.training.pose_loss import R_UNIT, T_UNIT, implied_pose_error
    from evloc_jax.weights import load_model

    cfg = load_config(experiment_config(a.ckpt, a.config), [f"data.root='{a.data}'", *a.overrides])
    cfg = dataclasses.replace(cfg, localize=dataclasses.replace(cfg.localize,
                                                                max_reproj_error=a.threshold))
    split = validation_split(cfg)
    model, variables = load_model(a.ckpt, cfg)
    # the model rows
    net = memoised(network_predictor(model, variables, cfg.localize.iters, cfg.localize.input_scale))
    sums = np.zeros(3)  # EPE, k, EPE after the scale k (sums over samples)
    count = [0]
    fits = []  # (target, model) parallax_fit coefficients per sample
    implied = []  # the model's implied pose error per sample (tx, ty, tz per 0.1 m, w per degree)
    max_depth = float(cfg.data.max_depth)

    def inverse_depth(batch):
        d = np.asarray(batch["depth"], np.float64)[..., 0] * max_depth
        return np.where(d > 0, 1.0 / np.maximum(d, 1e-6), 0.0)

    def model_flow(batch):
        flow = net(batch)
        sup, inv_depth = supervised(batch), inverse_depth(batch)
        mask = sup & (np.asarray(batch["depth"])[..., 0] > 0)
        xi = implied_pose_error(jnp.asarray(flow - batch["flow"]), jnp.asarray(inv_depth, jnp.float32),
                                jnp.asarray(mask), jnp.asarray(batch["intrinsics"]))
        implied.extend(x for x, m in zip(np.asarray(xi), mask) if m.sum() >= MIN_PIXELS)
        for f, t, m, inv in zip(flow, batch["flow"], sup, inv_depth):
            if m.sum() < MIN_PIXELS:
                continue
            fits.append((parallax_fit(t, inv, m), parallax_fit(f, inv, m)))
            pred, target = f[m], t[m]
            k = float((pred * target).sum() / (target * target).sum())
            sums[:] += (np.linalg.norm(pred - target, axis=1).mean(), k,
                        np.linalg.norm(pred - k * target, axis=1).mean())
            count[0] += 1
        return flow

    rng = np.random.default_rng(0)

    def smooth_noise(shape, sigma, cell):
        import cv2

        b, h, w, _ = shape
        coarse = rng.normal(0, sigma, (b, -(-h // cell), -(-w // cell), 2)).astype(np.float32)
        return np.stack([np.stack([cv2.resize(c[..., k], (w, h), interpolation=cv2.INTER_LINEAR)
                                   for k in range(2)], -1) for c in coarse])

    rows = [("model", model_flow), ("model on supervised pixels", on_supervised_pixels(net)),
            ("target", lambda b: b["flow"]),
            ("target on supervised pixels", on_supervised_pixels(lambda b: b["flow"]))]

    def noisy(sigma, cell=None):
        if cell is None:
            return lambda b: b["flow"] + rng.normal(0, sigma, b["flow"].shape).astype(np.float32)
        return lambda b: b["flow"] + smooth_noise(b["flow"].shape, sigma, cell)

    rows += [(f"target x {s:g} on supervised pixels",
              on_supervised_pixels(lambda b, s=s: b["flow"] * s)) for s in a.scale]
    rows += [(f"target + N(0, {s:g}) on supervised pixels", on_supervised_pixels(noisy(s)))
             for s in a.noise]
    rows += [(f"target + N(0, {s:g}) smooth, cell {c}", on_supervised_pixels(noisy(s, c)))
             for c in a.cell for s in a.noise]

    def parallax_scaled(scale):
        def predict(b):
            return np.stack([scale_parallax(t, inv, m, scale) if m.sum() >= MIN_PIXELS else t
                             for t, m, inv in zip(b["flow"], supervised(b), inverse_depth(b))])
        return on_supervised_pixels(predict)

    rows += [(f"target, parallax x {s:g}, supervised pixels", parallax_scaled(s)) for s in a.parallax]
    if a.only_model:
        rows = rows[:1]
    print(f"{split}, weights {a.ckpt}, PnP threshold {a.threshold:g} px, "
          f"{cfg.localize.iters} iterations")
    print(f"{'flow':44s} {'t ratio':>7} {'r ratio':>7} {'outl.':>5} {'EPE':>6}")
    for name, predict in rows:
        s = evaluate(cfg, predict, split="val", progress=False, overlays=0).summary
        i_, r_ = s["initial"], s["refined"]
        print(f"{name:44s} {r_['t_median_cm'] / i_['t_median_cm']:>7.3f} "
              f"{r_['r_median_deg'] / i_['r_median_deg']:>7.3f} {s['outliers']:>5d} {s['epe_px']:>6.2f}",
              flush=True)
    epe, k, after = sums / max(count[0], 1)
    print(f"model on supervised pixels: EPE {epe:.2f} px, scale k {k:.3f}, "
          f"EPE after the scale {after:.2f} px")
    if implied:
        x = np.asarray(implied)
        x = np.concatenate([x[:, :3] * T_UNIT * 100, x[:, 3:] * np.rad2deg(R_UNIT)], 1)
        print(f"model's implied pose error: median {np.median(np.linalg.norm(x[:, :3], axis=1)):.2f} cm"
              f" / {np.median(np.linalg.norm(x[:, 3:], axis=1)):.2f} deg; per axis (tx ty tz cm, "
              "wx wy wz deg) signed median " + " ".join(f"{v:.2f}" for v in np.median(x, 0))
              + ", spread " + " ".join(f"{v:.2f}" for v in x.std(0)))
    if fits:
        f = np.asarray(fits)  # (N, 2 target|model, 4 terms, 2 axes)
        for term, label in ((1, "inverse-depth term b (translation)"), (0, "constant term a (rotation)")):
            for axis, name in ((0, "x"), (1, "y")):
                t, m = f[:, 0, term, axis], f[:, 1, term, axis]
                slope = float(np.polyfit(t, m, 1)[0]) if t.std() > 0 else float("nan")
                corr = float(np.corrcoef(t, m)[0, 1]) if t.std() > 0 and m.std() > 0 else float("nan")
                print(f"model's {label}, {name}: slope {slope:.3f} against the target's, "
                      f"correlation {corr:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
