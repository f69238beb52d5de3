"""``evloc evaluate --config F --ckpt C [--split test|val] [--metric exact|reference] [--out DIR]``.

Localises every sample of the split with the one pipeline (``pose.localize``) and prints the
table of docs/method.md §11; writes ``samples.csv``, ``summary.json``, ``errors.png`` and
``overlays/*.png`` to ``--out`` (default ``eval.out_dir``). Choices (settings, checkpoints) are
made with ``--split val``; the test split is evaluated once per candidate.
"""

from __future__ import annotations

import argparse

HELP = "evaluate a checkpoint on a split: pose errors before/after, EPE, F1, plots"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="experiment TOML file")
    parser.add_argument("--ckpt", required=True,
                        help="training run folder / its checkpoints folder (orbax), or a .pth")
    parser.add_argument("--split", choices=("test", "val"), default="test",
                        help="the test split (default) or the validation split")
    parser.add_argument("--metric", choices=("exact", "reference"), default=None,
                        help="pose error metric (default: eval.metric of the config)")
    parser.add_argument("--out", default=None, help="output folder (default: eval.out_dir)")
    parser.add_argument("--limit", type=int, default=None, help="evaluate only the first N samples")
    parser.add_argument("--overlays", type=int, default=4, help="samples drawn as overlays (default 4)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override a config value (repeatable), e.g. --set localize.iters=12")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from evloc_jax.commands.inputs import output_dir
    from evloc_jax.config import load_config
    from evloc_jax.evaluation import evaluate
    from evloc_jax.evaluation.report import write_json
    from evloc_jax.pose.localize import network_predictor
    from evloc_jax.weights import load_model_info

    if args.limit is not None and args.limit < 1:
        raise ValueError(f"--limit {args.limit}: give at least 1 sample")
    if args.overlays < 0:
        raise ValueError(f"--overlays {args.overlays}: give 0 or more")
    cfg = load_config(args.config, overrides=args.set)
    out = output_dir(cfg.eval.out_dir if args.out is None else args.out)
    model, variables, source = load_model_info(args.ckpt, cfg)
    sequence = cfg.data.test_sequence if args.split == "test" else (cfg.data.val_sequence
                                                                    or "validation share")
    predict = network_predictor(model, variables, cfg.localize.iters, cfg.localize.input_scale)
    result = evaluate(cfg, predict,
                      split=args.split, metric=args.metric, limit=args.limit, out_dir=out,
                      overlays=args.overlays, progress=not args.no_progress,
                      title=f"{args.split}: {sequence}, weights {source}, "
                            f"{cfg.localize.iters} iterations")
    write_json(result.files["summary"], {**result.summary, "weights": source, "split": args.split})
    print(result.table)
    print(f"wrote {result.files['csv']}, {result.files['summary']}, {result.files['errors_plot']} "
          f"and {len(result.files['overlays'])} overlays in {out}")
    return 0
