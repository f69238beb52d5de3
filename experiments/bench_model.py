"""Speed of EventDepthRAFT: compile time and median step time, forward and training step.

    python experiments/bench_model.py            # 600 x 960 and 256 x 320
    python experiments/bench_model.py --small    # 256 x 320 only (CPU-friendly)
    python experiments/bench_model.py --oam --remat --repeats 5
    python experiments/bench_model.py --sizes 600x960 --train-batch 1 --remat   # fits 24 GB
    python experiments/bench_model.py --config configs/synthetic_small.toml --sizes 96x128 \
        --train-batch 4 --train-iters 6 --test-iters 12 --widths 64,96,128 32,48,64
        # the small model's encoder stage widths; ratios against the first

Forward: test mode (batch 1, 24 iterations). Training step: batch 2, 12 iterations, RAFT sequence
loss (gamma 0.8) against a random target on a random mask, gradients, AdamW (lr 4e-5, wd 1e-4,
eps 1e-8) with global-norm clipping 1.0, batch-norm statistics updated. Inputs are random; the
time does not depend on values. ``--config`` takes the network of an experiment TOML (its [model]
section) instead of the release's; ``--widths`` measures each listed ``encoder_widths`` in turn.
Prints one markdown table row per (size, widths, mode) as soon as it is measured, with the ratio
of its step time to the first widths' in this run.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _sequence_loss(preds, target, mask, gamma=0.8):
    """Minimal RAFT sequence loss (used when evloc_jax.training.loss is absent)."""
    import jax.numpy as jnp

    n = preds.shape[0]
    w = gamma ** jnp.arange(n - 1, -1, -1, dtype=jnp.float32)
    err = jnp.sqrt(jnp.sum((preds - target) ** 2, axis=-1))
    valid = mask.astype(jnp.float32)
    per_iter = jnp.sum(err * valid, axis=(1, 2, 3)) / (jnp.sum(valid) + 1e-5)
    return jnp.sum(w * per_iter)


def _timed(fn, args, repeats):
    import jax

    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, statistics.median(times), out


def bench(size, args, widths=None, baseline=None):
    import dataclasses

    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax

    from evloc_jax.models import EventDepthRAFT, RAFTConfig, count_params, init_variables

    try:
        from evloc_jax.training.loss import sequence_loss

        def loss_of(preds, target, mask):
            return sequence_loss(preds, target, mask, 0.8)[0]
    except ImportError:  # pragma: no cover - standalone use of the models package
        loss_of = _sequence_loss

    h, w = size
    if args.config:
        from evloc_jax.config import load_config, model_config

        cfg = dataclasses.replace(model_config(load_config(args.config)), image_size=(h, w),
                                  remat=args.remat)
    else:
        cfg = RAFTConfig(oam=args.oam, image_size=(h, w), remat=args.remat)
    if widths is not None:
        cfg = dataclasses.replace(cfg, encoder_widths=tuple(widths))
    label = f"{h}x{w} {'/'.join(map(str, cfg.encoder_widths))}"
    baseline = {} if baseline is None else baseline
    model = EventDepthRAFT(cfg)
    variables = init_variables(model, jax.random.PRNGKey(0))
    n_params = count_params(variables)
    rng = np.random.default_rng(0)
    rows = []

    d1 = jnp.asarray(rng.uniform(size=(1, h, w, 1)), jnp.float32)
    e1 = jnp.asarray(rng.uniform(size=(1, h, w, cfg.event_channels)), jnp.float32)
    fwd = jax.jit(lambda v, d, e: model.apply(v, d, e, iters=args.test_iters).flow_up[-1])
    c, m, _ = _timed(fwd, (variables, d1, e1), args.repeats)
    rows.append((label, f"forward b1 it{args.test_iters}", n_params, c, m,
                 m / baseline.setdefault((size, "fwd"), m)))
    _print_row(rows[-1])

    b = args.train_batch
    d2 = jnp.asarray(rng.uniform(size=(b, h, w, 1)), jnp.float32)
    e2 = jnp.asarray(rng.uniform(size=(b, h, w, cfg.event_channels)), jnp.float32)
    target = jnp.asarray(rng.normal(0, 5, size=(b, h, w, 2)), jnp.float32)
    mask = jnp.asarray(rng.uniform(size=(b, h, w)) < 0.3)
    tx = optax.chain(optax.clip_by_global_norm(1.0),
                     optax.adamw(4e-5, eps=1e-8, weight_decay=1e-4))
    params, bstats = variables["params"], variables.get("batch_stats", {})
    opt_state = tx.init(params)

    def step(params, bstats, opt_state, key):
        def loss_fn(p):
            out, upd = model.apply({"params": p, "batch_stats": bstats}, d2, e2,
                                   iters=args.train_iters, train=True, mutable=["batch_stats"],
                                   rngs={"dropout": key})
            return loss_of(out.flow_up, target, mask), upd["batch_stats"]

        (loss, new_bs), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), new_bs, opt_state, loss

    train = jax.jit(step)
    c, m, out = _timed(train, (params, bstats, opt_state, jax.random.PRNGKey(1)), args.repeats)
    assert np.isfinite(float(out[-1]))
    rows.append((label, f"train b{b} it{args.train_iters}", n_params, c, m,
                 m / baseline.setdefault((size, "train"), m)))
    _print_row(rows[-1])
    return rows


def _print_row(row) -> None:
    size, mode, n, c, m, ratio = row
    print(f"| {size} | {mode} | {n:,} | {c:.1f} | {m:.3f} | {ratio:.2f} |", flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--small", action="store_true", help="only 256 x 320")
    p.add_argument("--oam", action="store_true", help="with the OAM head")
    p.add_argument("--remat", action="store_true", help="rematerialise the update iterations")
    p.add_argument("--repeats", type=int, default=5, help="timed runs after compilation")
    p.add_argument("--test-iters", type=int, default=24)
    p.add_argument("--train-iters", type=int, default=12)
    p.add_argument("--train-batch", type=int, default=2)
    p.add_argument("--sizes", default=None, help="e.g. 600x960,256x320 (default: both, --small: 256x320)")
    p.add_argument("--config", default=None, help="experiment TOML whose [model] is measured")
    p.add_argument("--widths", nargs="+", default=None,
                   help="encoder stage widths to compare, e.g. 64,96,128 32,48,64 (first = baseline)")
    args = p.parse_args(argv)
    variants = [None] if not args.widths else [tuple(int(v) for v in x.split(",")) for x in args.widths]
    if any(v is not None and (len(v) != 3 or min(v) < 1) for v in variants):
        p.error("--widths takes three positive ints per variant, e.g. 32,48,64")
    import jax

    sizes = [(256, 320)] if args.small else [(600, 960), (256, 320)]
    if args.sizes:
        sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__},"
          f" oam={args.oam}, remat={args.remat}, repeats={args.repeats}")
    print("| size, widths | mode | params | compile s | median step s | ratio |")
    print("|---|---|---|---|---|---|", flush=True)
    baseline: dict = {}
    for size in sizes:
        for widths in variants:
            bench(size, args, widths, baseline)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
