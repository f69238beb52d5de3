"""Proof on synthetic data: train on simulated scenes, localise on held-out ones (docs/results.md).

    python -m experiments.synthetic_benchmark --data data/synthetic            # everything
    python -m experiments.synthetic_benchmark --data DIR --ckpt evloc_jax/assets/demo_small.pth  # shipped

1. simulates the sequences of ``experiments.synthetic_data`` that are missing (the config's
   training scenes, seeds 0..59 and 1000..1239, the validation scene seed 60, held-out test
   scenes seeds 100, 101);
2. trains with the project's command, ``evloc train --config configs/synthetic_small.toml --set
   data.root=DIR`` (1 epoch over 300 scenes, ~87 min on 2 cores; skipped when ``--ckpt`` is
   given or the run folder already has checkpoints), and exports the weights as a float16
   release-layout ``.pth`` (``--export``, default ``<workdir>/demo_small.pth``, with the config
   copied beside it as ``demo_small.toml``; ``common.export_half``), which is what is
   evaluated. The shipped ``evloc_jax/assets/demo_small.pth`` is the export of the longer chain
   of ``experiments.synthetic_chain``; evaluate it with ``--ckpt``;
3. evaluates (method.md §10, 11) on each held-out sequence, left camera, with the fixed perturbation CSV
   ``experiments/perturbations/<seq>_left.csv`` (+-5 deg, +-0.5 m, |z| <= 0.1 m, perturbation
   seeds 0 and 1, generated once), and prints the method.md §11 table per sequence and over both, the
   refined / initial ratios of the medians, and whether the proof holds: both median ratios
   <= 0.5 and fewer than 5 % outliers (PnP failures, method.md §10).
Results (tables, summary.json, per-sample CSVs, plots) go to ``--out``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from experiments.common import CONFIG_HELP, TEST_SEQUENCES, evaluate_sequences, experiment_config, export_half, train


def proof_lines(summary: dict) -> tuple[list[str], bool]:
    init, ref = summary["initial"], summary["refined"]
    rt = ref["t_median_cm"] / init["t_median_cm"]
    rr = ref["r_median_deg"] / init["r_median_deg"]
    out_frac = summary["outliers"] / max(summary["evaluated"], 1)
    ok = rt <= 0.5 and rr <= 0.5 and out_frac < 0.05
    lines = [f"median ratio refined/initial: translation {rt:.3f}, rotation {rr:.3f} (need <= 0.5)",
             f"outliers {summary['outliers']} of {summary['evaluated']} = {100 * out_frac:.1f} % "
             f"(need < 5 %)",
             f"proof: {'PASS' if ok else 'FAIL'}"]
    if "pnp" in summary:  # localize.edge_align: also the PnP estimate alone (method.md §10), for comparison
        pnp = summary["pnp"]
        lines.insert(1, f"  before the edge alignment (PnP, method.md §10): translation "
                        f"{pnp['t_median_cm'] / init['t_median_cm']:.3f}, rotation "
                        f"{pnp['r_median_deg'] / init['r_median_deg']:.3f}")
    return lines, ok


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="data/synthetic", help="folder of the simulated sequences")
    p.add_argument("--config", help=CONFIG_HELP)
    p.add_argument("--workdir", default="runs/synthetic_small", help="training run folder")
    p.add_argument("--train-set", dest="train_overrides", action="append", default=[],
                   help="config override for training only, e.g. \"data.cache_dir='DIR'\"")
    p.add_argument("--ckpt", help="evaluate these weights (.pth or run folder) instead of training")
    p.add_argument("--export", help="where the trained weights are exported (float16 .pth) and "
                   "evaluated from (default <workdir>/demo_small.pth)")
    p.add_argument("--out", default="runs/synthetic_small/benchmark", help="results folder")
    p.add_argument("--limit", type=int, help="only the first N samples of each sequence (smoke test)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   help="config override for the evaluation, e.g. localize.iters=24")
    a = p.parse_args(argv)

    from evloc_jax.config import load_config
    from evloc_jax.data import files
    from evloc_jax.evaluation import report
    from evloc_jax.weights import load_model
    from experiments.synthetic_data import simulate

    config = experiment_config(a.ckpt, a.config)
    cfg = load_config(config, [f"data.root='{a.data}'", *a.overrides])
    # what the config trains and validates on, and the held-out scenes
    names = [*cfg.data.train_sequences, cfg.data.val_sequence, cfg.data.test_sequence,
             *TEST_SEQUENCES]
    simulate(a.data, [n for n in dict.fromkeys(names) if n])
    ckpt = a.ckpt
    if ckpt is None:
        if not (Path(a.workdir) / "checkpoints" / "latest").is_dir():
            train(Path(config), a.data, a.workdir, [x for o in a.train_overrides for x in ("--set", o)])
        export = Path(a.export or Path(a.workdir) / "demo_small.pth")
        ckpt = str(export_half(a.workdir, cfg, export, Path(config)))
    model, variables = load_model(ckpt, cfg)
    out = Path(a.out)
    t0 = time.time()
    results, records, summary = evaluate_sequences(cfg, model, variables, TEST_SEQUENCES, out,
                                                   limit=a.limit)
    seconds = time.time() - t0
    parts = [r.table for r in results.values()]
    parts.append(report.format_table(summary, title=f"held-out scenes {', '.join(TEST_SEQUENCES)}"
                                                    f" together (weights {ckpt})"))
    lines, ok = proof_lines(summary)
    text = "\n\n".join(parts) + "\n" + "\n".join(lines) + \
        f"\nevaluation: {summary['evaluated']} samples, {cfg.localize.iters} iterations, {seconds:.0f} s"
    print(text)
    out.mkdir(parents=True, exist_ok=True)
    report.write_json(out / "summary.json", {"all": summary, "proof": ok, "weights": str(ckpt),
                                             **{s: r.summary for s, r in results.items()}})
    files.write_text(out / "table.txt", text + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
