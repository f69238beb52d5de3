"""Choose the test-time RAFT iterations and the PnP inlier threshold on the validation split.

    python -m experiments.tune_on_validation --ckpt runs/synthetic_small \
        --data data/synthetic --iters 6 12 24 --thresholds 1 2 3 5 8 --passes 1 2 3

Evaluates the weights on the config's validation split (``split="val"``: ``data.val_sequence``
with ``data.val_perturbations``, or ``data.val_share`` of the training sequences; for
``synthetic_small``: ``synth_val_0``, a scene that is neither trained on nor tested) for every
(``localize.iters``, ``localize.max_reproj_error``, ``localize.passes``) setting, and prints one
row per setting: median initial and refined errors, their ratios, outliers, EPE. A flow is
predicted once per (iterations, depth input) and reused. A config whose validation split is a
test sequence (its own ``data.test_sequence`` or a held-out scene of the benchmark) is refused,
so the choice does not peek at the numbers it is reported with. Picks the setting with the
smallest max(translation ratio, rotation ratio) among those with < 5 % outliers, for each pass
count.
"""

from __future__ import annotations

import argparse
import dataclasses

from experiments.common import CONFIG_HELP, experiment_config, validation_split


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", required=True, help="run folder or .pth to evaluate")
    p.add_argument("--config", help=CONFIG_HELP)
    p.add_argument("--data", default="data/synthetic", help="folder of the simulated sequences")
    p.add_argument("--iters", type=int, nargs="+", default=[6, 12, 24])
    p.add_argument("--thresholds", type=float, nargs="+", default=[1, 2, 3, 5, 8])
    p.add_argument("--passes", type=int, nargs="+", default=[1])
    p.add_argument("--set", dest="overrides", action="append", default=[], help="config override")
    a = p.parse_args(argv)
    if any(i < 1 for i in a.iters + a.passes) or any(t <= 0 for t in a.thresholds):
        p.error("--iters and --passes must be >= 1 and --thresholds > 0 pixels")

    from evloc_jax.config import load_config
    from evloc_jax.evaluation import evaluate, memoised
    from evloc_jax.pose.localize import network_predictor
    from evloc_jax.weights import load_model

    cfg = load_config(experiment_config(a.ckpt, a.config), [f"data.root='{a.data}'", *a.overrides])
    split = validation_split(cfg)
    model, variables = load_model(a.ckpt, cfg)
    print(f"{split}, weights {a.ckpt}")
    header = (f"{'iters':>5} {'passes':>6} {'thr px':>6} {'init t':>7} {'ref t':>7} {'init r':>6} "
              f"{'ref r':>6} {'t ratio':>7} {'r ratio':>7} {'outl.':>5} {'EPE':>6}")
    print(header)
    best: dict = {}
    for iters in a.iters:
        predict = memoised(network_predictor(model, variables, iters, cfg.localize.input_scale))
        for passes, thr in [(n, t) for n in a.passes for t in a.thresholds]:
            c = dataclasses.replace(cfg, localize=dataclasses.replace(
                cfg.localize, iters=iters, max_reproj_error=thr, passes=passes))
            s = evaluate(c, predict, split="val", progress=False, overlays=0).summary
            i_, r_ = s["initial"], s["refined"]
            rt, rr = r_["t_median_cm"] / i_["t_median_cm"], r_["r_median_deg"] / i_["r_median_deg"]
            out = s["outliers"] / max(s["evaluated"], 1)
            print(f"{iters:>5} {passes:>6} {thr:>6g} {i_['t_median_cm']:>7.2f} "
                  f"{r_['t_median_cm']:>7.2f} {i_['r_median_deg']:>6.2f} {r_['r_median_deg']:>6.2f} "
                  f"{rt:>7.3f} {rr:>7.3f} {100 * out:>4.1f}% {s['epe_px']:>6.2f}", flush=True)
            score = max(rt, rr)
            if out < 0.05 and (passes not in best or score < best[passes][0]):
                best[passes] = (score, iters, thr)
    if not best:
        print("no setting has < 5 % outliers")
        return 1
    for passes, (score, iters, thr) in sorted(best.items()):
        print(f"best on validation with localize.passes = {passes}: localize.iters = {iters}, "
              f"localize.max_reproj_error = {thr:g} (max median ratio {score:.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
