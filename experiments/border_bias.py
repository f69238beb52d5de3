"""The border bias of method.md §6's target flow, and what a network does with it (docs/results.md).

    python experiments/border_bias.py --ckpt evloc_jax/assets/demo_small.pth --data data/synthetic \
        [--set "data.cache_dir='DIR'"] [--band 10] [--threshold 8] [--iters 12]

method.md §6 keeps a point's flow only when the point is seen in both views, so near a border only the
flows that stay inside the image are supervised, and those point inwards on average.
``geometry.flow_target.target_flow(..., out_of_view=True)`` keeps the others too (the training
option ``data.target_out_of_view``). On the held-out scenes (``synthetic_benchmark``'s test
sequences, their fixed perturbations, centred crop) this prints:

- the mean ``du`` over the ``--band`` left and right columns and the mean ``dv`` over the top and
  bottom rows, for method.md §6's target, for the target with every flow kept, and for the network's
  flow on all depth pixels;
- for the pixels whose point leaves the view: how many per sample, the share whose predicted
  match still lands inside the image (PnP keeps those), their EPE against the kept flow and how
  far the prediction falls short of it along the true direction (px);
- the refined / initial median ratios of PnP on the network's flow as it is, without those
  pixels, and on method.md §6's supervised pixels only.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

from synthetic_benchmark import CONFIG_HELP, TEST_SEQUENCES, experiment_config, perturbation_csv  # noqa: E402


def border_means(flow, mask, band: int) -> tuple[float, float, float, float]:
    """Mean du over the ``band`` left / right columns and mean dv over the top / bottom rows.

    flow: (N, H, W, 2) px; mask: (N, H, W) bool, the pixels that count. NaN for an empty band.
    """
    import numpy as np

    flow, mask = np.asarray(flow, np.float64), np.asarray(mask, bool)
    width, height = flow.shape[2], flow.shape[1]
    cols, rows = np.arange(width), np.arange(height)

    def mean(component, where):
        sel = mask & where
        return float(flow[..., component][sel].mean()) if sel.any() else float("nan")

    return (mean(0, (cols < band)[None, None, :]), mean(0, (cols >= width - band)[None, None, :]),
            mean(1, (rows < band)[None, :, None]), mean(1, (rows >= height - band)[None, :, None]))


def leaving_pixels(pred, kept_flow, leaving) -> tuple[float, float, float]:
    """For the pixels whose point leaves the view (``leaving`` (N, H, W) bool, their flow
    ``kept_flow`` (N, H, W, 2)): the share (%) whose predicted match lands inside the image, the
    EPE of those (px), and the mean shortfall of the prediction along the true flow (px; > 0:
    the prediction stops short, inwards)."""
    import numpy as np

    pred, kept_flow = np.asarray(pred, np.float64), np.asarray(kept_flow, np.float64)
    height, width = pred.shape[1:3]
    vv, uu = np.mgrid[0:height, 0:width]
    land_u, land_v = uu + pred[..., 0], vv + pred[..., 1]
    inside = (land_u >= 0) & (land_u < width) & (land_v >= 0) & (land_v < height)
    error = pred - kept_flow
    norm = np.linalg.norm(kept_flow, axis=-1, keepdims=True)
    direction = kept_flow / np.maximum(norm, 1e-9)
    shortfall = -np.sum(error * direction, axis=-1)
    kept_inside = leaving & inside
    epe = float(np.linalg.norm(error, axis=-1)[kept_inside].mean()) if kept_inside.any() else float("nan")
    return (100.0 * kept_inside.sum() / max(int(leaving.sum()), 1), epe,
            float(shortfall[leaving].mean()) if leaving.any() else float("nan"))


def heldout_flows(cfg, model, variables, iters: int) -> dict:
    """The network's flow on the held-out samples (``TEST_SEQUENCES``, their fixed perturbations,
    centred crop) and what they are judged against, stacked over the samples:
    pred (N, H, W, 2) px; spec_flow / spec_mask: method.md §6's target; kept_flow / kept_mask: the
    target with every flow kept (``out_of_view=True``); depth (N, H, W) in [0, 1] (times
    ``data.max_depth`` = metres); S_true (N, 4, 4) float64; intrinsics (N, 4); with the
    confidence head also confidence (N, H, W) logits."""
    import numpy as np

    from evloc_jax.data import augment
    from evloc_jax.data.samples import SampleSource, assemble
    from evloc_jax.geometry.se3 import params_to_transform
    from evloc_jax.pose.localize import predict_flow, predict_flow_confidence

    spec, kept, S_true = [], [], []
    for seq in TEST_SEQUENCES:
        data = dataclasses.replace(cfg.data, test_sequence=seq,
                                   test_perturbations=str(perturbation_csv(seq)))
        source = SampleSource(data, "test")
        for k in range(len(source)):
            frame, points, intr, _, _ = source.inputs(source.ids[k])
            S = np.asarray(params_to_transform(np.asarray(source.perturbations[k], np.float32)),
                           np.float32)
            offset = augment.crop_offset(frame.shape[0], frame.shape[1], data.crop, None)
            common = dict(crop=data.crop, offset=offset, max_depth=data.max_depth,
                          kernel=data.occlusion_kernel, threshold=data.occlusion_threshold)
            spec.append(assemble(frame, points, intr, S, **common))
            kept.append(assemble(frame, points, intr, S, out_of_view=True, **common))
            S_true.append(S.astype(np.float64))
    with_confidence = bool(getattr(model.config, "confidence", False))
    batch = int(cfg.data.batch_size)
    pred, confidence = [], []
    for i in range(0, len(spec), batch):
        chunk = spec[i:i + batch]
        chunk = chunk + [chunk[-1]] * (batch - len(chunk))  # one compiled shape
        depth_in = np.stack([c["depth"] for c in chunk])
        events = np.stack([c["events"] for c in chunk])
        n = min(batch, len(spec) - i)
        if with_confidence:
            flow, conf = predict_flow_confidence(model, variables, depth_in, events, iters=iters)
            confidence.append(conf[:n])
        else:
            flow = predict_flow(model, variables, depth_in, events, iters=iters)
        pred.append(np.asarray(flow)[:n])
    stack = lambda items, key: np.stack([s[key] for s in items])
    out = {"pred": np.concatenate(pred), "spec_flow": stack(spec, "flow"),
           "spec_mask": stack(spec, "mask"), "kept_flow": stack(kept, "flow"),
           "kept_mask": stack(kept, "mask"), "depth": stack(spec, "depth")[..., 0],
           "S_true": np.stack(S_true), "intrinsics": stack(spec, "intrinsics")}
    if with_confidence:
        out["confidence"] = np.concatenate(confidence)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", required=True, help="run folder, checkpoints/latest or .pth")
    p.add_argument("--config", help=CONFIG_HELP)
    p.add_argument("--data", default="data/synthetic", help="folder of the simulated sequences")
    p.add_argument("--band", type=int, default=10, help="border band, px")
    p.add_argument("--threshold", type=float, default=8.0, help="PnP inlier threshold, px")
    p.add_argument("--iters", type=int, default=12)
    p.add_argument("--set", dest="overrides", action="append", default=[], help="config override")
    a = p.parse_args()
    if a.band < 1 or a.threshold <= 0 or a.iters < 1:
        p.error("--band and --iters must be >= 1 and --threshold > 0 pixels")

    import numpy as np

    from evloc_jax.config import load_config
    from evloc_jax.pose.errors import pose_error
    from evloc_jax.pose.pnp import PnPOptions, solve_pnp_batch
    from evloc_jax.pose.weights import load_model

    cfg = load_config(experiment_config(a.ckpt, a.config), [f"data.root='{a.data}'", *a.overrides])
    model, variables = load_model(a.ckpt, cfg)
    h = heldout_flows(cfg, model, variables, a.iters)
    pred, spec_mask, kept_mask, kept_flow, depth = (h[k] for k in ("pred", "spec_mask", "kept_mask",
                                                                   "kept_flow", "depth"))
    leaving = kept_mask & ~spec_mask

    print(f"{len(pred)} held-out samples ({', '.join(TEST_SEQUENCES)}), weights {a.ckpt}, "
          f"{a.iters} iterations; mean flow in the {a.band} px border bands [px]")
    print(f"{'':36s}{'du left':>9s}{'du right':>9s}{'dv top':>9s}{'dv bottom':>10s}")
    rows = (("target, method.md §6 (seen in both views)", h["spec_flow"], spec_mask),
            ("target, every flow kept", kept_flow, kept_mask),
            ("network, every depth pixel", pred, depth > 0))
    for name, flow, mask in rows:
        print(f"{name:36s}" + "".join(f"{x:+9.2f}" for x in border_means(flow, mask, a.band)))
    share, epe, shortfall = leaving_pixels(pred, kept_flow, leaving)
    print(f"pixels whose point leaves the view: {leaving.sum() / len(pred):.0f} per sample; "
          f"predicted match inside the image {share:.0f} % (EPE {epe:.2f} px); "
          f"shortfall along the true flow {shortfall:+.2f} px")

    options = PnPOptions(max_reproj_error=a.threshold)
    S_true = h["S_true"]
    init_t, init_r = pose_error(np.tile(np.eye(4), (len(S_true), 1, 1)), S_true)
    for name, keep in (("PnP on the network's flow", None),
                       ("... without the pixels whose point leaves the view", ~leaving),
                       ("... on method.md §6's supervised pixels only", spec_mask)):
        flow = pred.copy()
        if keep is not None:
            flow[~keep] = 1e6  # such a match lands outside the image: PnP drops it (method.md §10)
        results = solve_pnp_batch(flow, depth * cfg.data.max_depth, h["intrinsics"],
                                  options=options)
        t, r = pose_error(np.stack([res.pose for res in results]), S_true)
        fails = sum(not res.success for res in results)
        print(f"{name:52s} ratios {np.median(t) / np.median(init_t):.3f} / "
              f"{np.median(r) / np.median(init_r):.3f}, outliers {fails}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
