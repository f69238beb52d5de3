"""Choose the test-time RAFT iterations and the PnP inlier threshold on the validation scene.

    python experiments/tune_on_validation.py --ckpt runs/synthetic_small \
        --data data/synthetic --iters 6 12 24 --thresholds 1 2 3 5 8 --passes 1 2 3 \
        [--shares 0.2 0.3 1]

Evaluates the weights on ``data.test_sequence`` of the config (for ``synthetic_small``:
``synth_val_0``, a scene that is neither trained on nor tested) with its perturbation CSV, for
every (iterations, ``eval.max_reproj_error``, ``eval.passes``, ``eval.confident_share``) setting
(shares below 1 need weights with the confidence head), and prints one row per setting: median initial and refined errors, their ratios, outliers, EPE. A flow is predicted
once per (iterations, depth input) and reused. The held-out test scenes are never read, so the
choice does not peek at the numbers it is reported with. Picks the setting with the smallest
max(translation ratio, rotation ratio) among those with < 5 % outliers, for each pass count.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

from synthetic_benchmark import CONFIG_HELP, experiment_config  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", required=True, help="run folder or .pth to evaluate")
    p.add_argument("--config", help=CONFIG_HELP)
    p.add_argument("--data", default="data/synthetic", help="folder of the simulated sequences")
    p.add_argument("--iters", type=int, nargs="+", default=[6, 12, 24])
    p.add_argument("--thresholds", type=float, nargs="+", default=[1, 2, 3, 5, 8])
    p.add_argument("--passes", type=int, nargs="+", default=[1])
    p.add_argument("--shares", type=float, nargs="+", default=[1.0],
                   help="eval.confident_share values (< 1 needs the confidence head)")
    p.add_argument("--set", dest="overrides", action="append", default=[], help="config override")
    a = p.parse_args()
    if any(i < 1 for i in a.iters + a.passes) or any(t <= 0 for t in a.thresholds):
        p.error("--iters and --passes must be >= 1 and --thresholds > 0 pixels")
    if any(not 0 < x <= 1 for x in a.shares):
        p.error("--shares must lie in (0, 1]")

    from evloc_jax.config import load_config
    from evloc_jax.models.confidence import top_share
    from evloc_jax.pose.evaluate import Prediction, evaluate, memoised, model_predictor
    from evloc_jax.pose.localize import predict_flow_confidence
    from evloc_jax.pose.pnp import PnPOptions
    from evloc_jax.pose.weights import load_model

    cfg = load_config(experiment_config(a.ckpt, a.config), [f"data.root='{a.data}'", *a.overrides])
    model, variables = load_model(a.ckpt, cfg)
    print(f"validation: {cfg.data.test_sequence} ({cfg.data.test_camera}), "
          f"perturbations {cfg.data.test_perturbations}, weights {a.ckpt}")
    header = (f"{'iters':>5} {'passes':>6} {'share':>5} {'thr px':>6} {'init t':>7} {'ref t':>7} {'init r':>6} {'ref r':>6} "
              f"{'t ratio':>7} {'r ratio':>7} {'outl.':>5} {'EPE':>6}")
    print(header)
    best: dict = {}
    for iters in a.iters:
        if a.shares == [1.0]:
            plain = memoised(model_predictor(model, variables, iters))
        else:  # flow and confidence once per input, the share applied afterwards
            plain = memoised(lambda b, n=iters: predict_flow_confidence(
                model, variables, b["depth"], b["events"], iters=n))

        def predictor(share, raw=plain):
            if a.shares == [1.0]:
                return raw

            def predict(b):
                flow, confidence = raw(b)
                return Prediction(flow, top_share(confidence, b["depth"][..., 0] > 0, share))

            return predict

        settings = [(n, x, t) for n in a.passes for x in a.shares for t in a.thresholds]
        for passes, share, thr in settings:
            predict = predictor(share)
            c = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, iters=iters, max_reproj_error=thr,
                                                                  passes=passes))
            res = evaluate(c, predict, progress=False, overlays=0,
                           pnp_options=PnPOptions(max_reproj_error=float(thr)))
            s = res.summary
            i_, r_ = s["initial"], s["refined"]
            rt, rr = r_["t_median_cm"] / i_["t_median_cm"], r_["r_median_deg"] / i_["r_median_deg"]
            out = s["outliers"] / max(s["evaluated"], 1)
            print(f"{iters:>5} {passes:>6} {share:>5g} {thr:>6g} {i_['t_median_cm']:>7.2f} {r_['t_median_cm']:>7.2f} "
                  f"{i_['r_median_deg']:>6.2f} {r_['r_median_deg']:>6.2f} {rt:>7.3f} {rr:>7.3f} "
                  f"{100 * out:>4.1f}% {s['epe_px']:>6.2f}",
                  flush=True)
            score = max(rt, rr)
            if out < 0.05 and (passes not in best or score < best[passes][0]):
                best[passes] = (score, iters, thr, share)
    if not best:
        print("no setting has < 5 % outliers")
        return 1
    for passes, (score, iters, thr, share) in sorted(best.items()):
        print(f"best on validation with eval.passes = {passes}: eval.iters = {iters}, "
              f"eval.max_reproj_error = {thr:g}, eval.confident_share = {share:g} "
              f"(max median ratio {score:.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
