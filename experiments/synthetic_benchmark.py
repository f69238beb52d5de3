"""Proof on synthetic data: train on simulated scenes, localise on held-out ones (docs/results.md).

    python experiments/synthetic_benchmark.py --data data/synthetic            # everything
    python experiments/synthetic_benchmark.py --data DIR --ckpt evloc_jax/assets/demo_small.pth  # shipped

1. simulates the sequences of ``experiments/synthetic_data.py`` that are missing (the config's
   training scenes, seeds 0..59 and 1000..1239, the validation scene seed 60, held-out test
   scenes seeds 100, 101);
2. trains with the project's command, ``evloc train --config configs/synthetic_small.toml --set
   data.root=DIR`` (1 epoch over 300 scenes, ~87 min on 2 cores; skipped when ``--ckpt`` is
   given or the run folder already has checkpoints), and exports the weights as a float16
   release-layout ``.pth`` (``--export``, default ``<workdir>/demo_small.pth``, with the config
   copied beside it as ``demo_small.toml``; through ``models.release``), which is what is
   evaluated. The shipped ``evloc_jax/assets/demo_small.pth`` is the export of the longer chain
   of ``experiments/synthetic_chain.py``; evaluate it with ``--ckpt``;
3. evaluates (method.md §10, 11) on each held-out sequence, left camera, with the fixed perturbation CSV
   ``experiments/perturbations/<seq>_left.csv`` (+-5 deg, +-0.5 m, |z| <= 0.1 m, perturbation
   seeds 0 and 1, generated once), and prints the method.md §11 table per sequence and over both, the
   refined / initial ratios of the medians, and whether the proof holds: both median ratios
   <= 0.5 and fewer than 5 % outliers (PnP failures, method.md §10).
Results (tables, summary.json, per-sample CSVs, plots) go to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

TEST_SEQUENCES = ("synth_test_0", "synth_test_1")
CONFIG = ROOT / "configs" / "synthetic_small.toml"


CONFIG_HELP = "experiment TOML (default: the .toml beside a --ckpt .pth, else configs/synthetic_small.toml)"


def experiment_config(ckpt: str | None, config: str | None = None) -> str:
    """``config`` when given; else a ``.pth`` checkpoint's own settings (the TOML exported beside
    it, ``pose.weights.config_beside``); else the experiment's ``configs/synthetic_small.toml``."""
    from evloc_jax.pose.weights import config_beside

    return str(config or (ckpt and config_beside(ckpt)) or CONFIG)


def perturbation_csv(sequence: str) -> Path:
    return ROOT / "experiments" / "perturbations" / f"{sequence}_left.csv"


def train(config: Path, data: str, workdir: str, extra=()) -> None:
    cmd = [sys.executable, "-m", "evloc_jax", "train", "--config", str(config),
           "--set", f"data.root='{data}'", "--workdir", workdir, "--no-progress", *extra]
    print("$", " ".join(cmd), flush=True)
    t0 = time.time()
    subprocess.run(cmd, check=True, cwd=ROOT)
    print(f"training took {time.time() - t0:.0f} s", flush=True)


def export_half(run: str, cfg, path: Path, config: Path) -> Path:
    """The run's weights (best, else latest) as a float16 release-layout .pth at ``path``, and
    the experiment TOML ``config`` copied beside it (``<stem>.toml``: the demo and ``evloc
    evaluate`` read the network and data settings of a .pth from there)."""
    import shutil

    import numpy as np

    from evloc_jax.config import model_config
    from evloc_jax.models import release
    from evloc_jax.pose.weights import load_model

    _, variables = load_model(run, cfg)
    sd = release.variables_to_state_dict(variables, model_config(cfg))
    sd = {k: v.astype(np.float16) if v.dtype == np.float32 else v for k, v in sd.items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    release.write_state_dict(path, sd)
    shutil.copyfile(config, path.with_suffix(".toml"))
    print(f"exported {run} -> {path} ({path.stat().st_size / 1e6:.1f} MB)", flush=True)
    return path


def evaluate_sequences(cfg, model, variables, sequences, out: Path | None, overlays: int = 2,
                       limit: int | None = None):
    """{sequence: EvalResult} and the EvalResult-like summary over all of them."""
    import dataclasses

    import numpy as np

    from evloc_jax.pose import report
    from evloc_jax.pose.evaluate import evaluate, model_predictor

    predict = model_predictor(model, variables, cfg.eval.iters, cfg.eval.confident_share)
    results = {}
    for seq in sequences:
        data = dataclasses.replace(cfg.data, test_sequence=seq,
                                   test_perturbations=str(perturbation_csv(seq)))
        c = dataclasses.replace(cfg, data=data)
        results[seq] = evaluate(c, predict, out_dir=None if out is None else out / seq,
                                overlays=overlays, progress=False, title=f"{seq} (left)",
                                limit=limit)
    records = {k: np.concatenate([r.records[k] for r in results.values()])
               for k in next(iter(results.values())).records}
    summary = report.summarize(records, metric=cfg.eval.metric, edge_align=cfg.eval.edge_align)
    return results, records, summary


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
    if "pnp" in summary:  # eval.edge_align: also the PnP estimate alone (method.md §10), for comparison
        pnp = summary["pnp"]
        lines.insert(1, f"  before the edge alignment (PnP, method.md §10): translation "
                        f"{pnp['t_median_cm'] / init['t_median_cm']:.3f}, rotation "
                        f"{pnp['r_median_deg'] / init['r_median_deg']:.3f}")
    return lines, ok


def main() -> int:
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
                   help="config override for the evaluation, e.g. eval.iters=24")
    a = p.parse_args()

    from synthetic_data import simulate

    from evloc_jax.config import load_config
    from evloc_jax.data import files
    from evloc_jax.pose import report
    from evloc_jax.pose.weights import load_model

    config = experiment_config(a.ckpt, a.config)
    cfg = load_config(config, [f"data.root='{a.data}'", *a.overrides])
    # what the config trains and validates on, and the held-out scenes
    simulate(a.data, [*cfg.data.train_sequences, cfg.data.test_sequence, *TEST_SEQUENCES])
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
        f"\nevaluation: {summary['evaluated']} samples, {cfg.eval.iters} iterations, {seconds:.0f} s"
    print(text)
    out.mkdir(parents=True, exist_ok=True)
    report.write_json(out / "summary.json", {"all": summary, "proof": ok, "weights": str(ckpt),
                                             **{s: r.summary for s, r in results.items()}})
    files.write_text(out / "table.txt", text + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
