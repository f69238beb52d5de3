"""What a network trained on one camera does on a camera with twice its pixels per degree.

    python -m experiments.diagnostics.camera_scale --data data/synthetic_large \
        --cache data/synthetic_large_cache [--ckpt evloc_jax/assets/demo_small.pth] [--batches 15]

Reads samples of the large camera's training scenes (``--scenes``, default large_train_0..7;
the shipped small network never saw them; no augmentation, the whole 320 x 256 sensor) and
reports the flow error, in full-resolution pixels, of three ways to run the network:

  full          on the inputs as they are (flows twice as long, structures twice as wide, in
                pixels, as the network was trained on);
  half          on the inputs pooled 2 x 2 (the small camera's scale: the depth keeps the nearest
                surface of each block, the time surface the newest event), its flow upsampled
                and doubled;
  half + full K the half-resolution flow as the start (``flow_init``) of K iterations at full
                resolution.

The preprocessed cache of those scenes must exist (``evloc preprocess --config
configs/synthetic_large.toml --split train``). docs/results.md has the figures.
"""

from __future__ import annotations

import argparse

import numpy as np

from evloc_jax.pose.input_scale import pool_depth, pool_events, upsample_flow
from experiments.common import ROOT


def grid_init(flow_half: np.ndarray) -> np.ndarray:
    """(B, h, w, 2) px of the pooled image -> (B, 2h/8, 2w/8, 2): the flow in cells of the full
    image's 1/8 grid (4 x 4 pooled pixels per cell, averaged; a pooled pixel is 2 full pixels,
    a cell 8)."""
    b, h, w, _ = flow_half.shape
    cells = flow_half.reshape(b, h // 4, 4, w // 4, 4, 2).mean(axis=(2, 4))
    return cells * 2.0 / 8.0


def flow_errors(pred: np.ndarray, target: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """End-point errors (N,) px at the supervised pixels."""
    return np.linalg.norm(pred - target, axis=-1)[mask]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="folder of the large camera's sequences")
    p.add_argument("--cache", required=True, help="the cache of `evloc preprocess`")
    p.add_argument("--ckpt", default=str(ROOT / "evloc_jax" / "assets" / "demo_small.pth"))
    p.add_argument("--scenes", default=",".join(f"large_train_{k}" for k in range(8)))
    p.add_argument("--batches", type=int, default=15, help="batches of 4 samples")
    p.add_argument("--iters", type=int, default=12, help="iterations of each run")
    p.add_argument("--refine-iters", default="6,12", help="K of the 'half + full K' rows")
    a = p.parse_args(argv)

    import jax

    from evloc_jax.config import load_config
    from evloc_jax.data.pipeline import Loader
    from evloc_jax.data.samples import SampleSource
    from evloc_jax.weights import load_model

    scenes = [s.strip() for s in a.scenes.split(",") if s.strip()]
    config = ROOT / "configs" / "synthetic_large.toml"
    cfg = load_config(config, [f"data.root='{a.data}'", f"data.cache_dir='{a.cache}'",
                               f"data.train_sequences={scenes}", "data.augment=false",
                               "data.crop=[256, 320]"])
    model, variables = load_model(a.ckpt, cfg)

    def run(iters):
        return jax.jit(lambda v, d, e, init: model.apply(
            v, d, e, iters=iters, train=False, every_iteration=False, flow_init=init).flow_up[-1])

    plain = run(a.iters)
    refine = {int(k): run(int(k)) for k in a.refine_iters.split(",")}
    rows = {"full": [], "half": [], **{f"half + full {k}": [] for k in refine}}
    magnitude = []
    loader = Loader(SampleSource(cfg.data, "train"), 4, seed=0, shuffle=True,
                    drop_remainder=True, num_workers=0)
    for i, batch in enumerate(loader.epoch_batches()):
        if i >= a.batches:
            break
        depth, events, target, mask = batch["depth"], batch["events"], batch["flow"], batch["mask"]
        magnitude.append(np.linalg.norm(target, axis=-1)[mask])
        rows["full"].append(flow_errors(np.asarray(plain(variables, depth, events, None)),
                                        target, mask))
        half = np.asarray(plain(variables, pool_depth(depth), pool_events(events), None))
        rows["half"].append(flow_errors(upsample_flow(half), target, mask))
        for k, f in refine.items():
            flow = np.asarray(f(variables, depth, events, grid_init(half)))
            rows[f"half + full {k}"].append(flow_errors(flow, target, mask))
        print(f"batch {i + 1}/{a.batches}", flush=True)
    magnitude = np.concatenate(magnitude)
    print(f"\n{magnitude.size} supervised pixels of {', '.join(scenes)}; target |flow| mean "
          f"{magnitude.mean():.2f} px, median {np.median(magnitude):.2f} px\n")
    print("| run | EPE mean px | EPE median px | < 1 px | < 3 px |")
    print("|---|---|---|---|---|")
    for name, errs in rows.items():
        e = np.concatenate(errs)
        print(f"| {name} | {e.mean():.2f} | {np.median(e):.2f} | {(e < 1).mean():.3f} | "
              f"{(e < 3).mean():.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
