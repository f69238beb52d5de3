"""``evloc evaluate --config F --ckpt C [--metric exact|reference] [--out DIR] [--limit N]``.

Runs the network over the test split of the config, solves PnP per sample and prints the table
of method.md §11; writes ``samples.csv``, ``summary.json``, ``errors.png`` and ``overlays/*.png`` to
``--out`` (default ``eval.out_dir``).
"""

from __future__ import annotations

import argparse

HELP = "evaluate a checkpoint on the test split: pose errors before/after, EPE, F1, plots"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="experiment TOML file")
    parser.add_argument("--ckpt", required=True,
                        help="training run folder / its checkpoints folder (orbax), or a release .pth")
    parser.add_argument("--metric", choices=("exact", "reference"), default=None,
                        help="pose error metric (default: eval.metric of the config; method.md §11)")
    parser.add_argument("--out", default=None, help="output folder (default: eval.out_dir)")
    parser.add_argument("--limit", type=int, default=None, help="evaluate only the first N samples")
    parser.add_argument("--iters", type=int, default=None, help="RAFT iterations (default: eval.iters)")
    parser.add_argument("--overlays", type=int, default=4, help="samples drawn as overlays (default 4)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override a config value (repeatable), e.g. --set data.batch_size=4")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from evloc_jax.config import load_config
    from evloc_jax.pose.evaluate import evaluate, model_predictor
    from evloc_jax.pose.weights import load_model

    cfg = load_config(args.config, overrides=args.set)
    iters = cfg.eval.iters if args.iters is None else args.iters
    if iters < 1:
        raise ValueError(f"--iters must be >= 1, got {iters}")
    model, variables = load_model(args.ckpt, cfg)
    out = cfg.eval.out_dir if args.out is None else args.out
    predict = model_predictor(model, variables, iters, cfg.eval.confident_share)
    result = evaluate(cfg, predict, metric=args.metric,
                      limit=args.limit, out_dir=out, overlays=args.overlays,
                      progress=not args.no_progress,
                      title=f"{cfg.data.test_sequence} ({cfg.data.test_camera}), {args.ckpt}, "
                            f"{iters} iterations")
    print(result.table)
    print(f"wrote {result.files['csv']}, {result.files['summary']}, {result.files['errors_plot']} "
          f"and {len(result.files['overlays'])} overlays in {out}")
    return 0
