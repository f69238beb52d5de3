"""The synthetic benchmark: a network on every test scene of a camera, once (docs/results.md).

    python -m experiments.synthetic_benchmark --data data/synthetic --ckpt evloc_jax/assets/demo_small.pth
    python -m experiments.synthetic_benchmark --data DIR --camera large --ckpt runs/large/demo_large.pth
    python -m experiments.synthetic_benchmark --data DIR --legacy --ckpt C      # the earlier two scenes

1. simulates the test scenes of ``--camera`` (``evloc_jax.data.synthetic.splits``: 24 scenes per
   camera, seeds disjoint from every training and validation scene) that are missing; without
   ``--ckpt`` also the config's training and validation scenes, then trains with ``evloc train``
   (``common.train``) and exports the weights as a float16 ``.pth`` (``common.export_half``);
2. localises every sample of every test scene, left camera, with the one pipeline; each scene's
   perturbations (+-5 deg, +-0.5 m, |z| <= 0.1 m) come from its own seed;
3. prints the per-scene table (medians, ratios refined / initial, outliers: they keep their
   initial pose), the pooled ratios with a 95 % bootstrap interval over scenes
   (``evaluation.statistics``), for PnP alone (method.md §10) and, with
   ``localize.edge_align``, after the edge alignment; and whether the bar holds for PnP alone:
   both pooled ratios <= 0.5, the upper ends of their intervals <= 0.6, outliers < 5 %.
Each test evaluation of a network is appended to ``experiments/test_ledger.jsonl`` (the weights'
hash, the camera, the figures); a network the ledger already holds for that camera is refused
unless ``--again`` (recorded as a repeat): the test scenes are looked at once per candidate, and
every choice is made on validation (``experiments.tune_on_validation``).
``--legacy`` evaluates the two scenes of the earlier rounds with their committed perturbation
files instead (the figures of docs/results.md before the 24-scene test split; no ledger entry);
``--validation`` the camera's validation scenes (4 per camera, each with its own seed), the same
tables, no ledger entry: e.g. the small camera's network on the large camera's scenes,
``--camera large --validation --ckpt evloc_jax/assets/demo_small.pth --set "data.crop=[256, 320]"``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from datetime import date
from pathlib import Path

from experiments.common import (
    CONFIG_HELP,
    ROOT,
    TEST_SEQUENCES,
    evaluate_sequences,
    experiment_config,
    export_half,
    train,
)

LEDGER = ROOT / "experiments" / "test_ledger.jsonl"
BAR = {"ratio": 0.5, "upper": 0.6, "outliers": 0.05}


def weights_hash(path) -> str:
    """sha256 of a .pth file, or of the newest step's files of a checkpoint folder (16 hex)."""
    path = Path(path)
    h = hashlib.sha256()
    for f in ([path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())):
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def ledger_entries(camera: str, digest: str) -> list[dict]:
    if not LEDGER.exists():
        return []
    return [e for e in (json.loads(line) for line in LEDGER.read_text().splitlines() if line.strip())
            if e["camera"] == camera and e["weights_sha256"] == digest]


def check_ledger(ckpt, camera: str, refuse: bool) -> str:
    """The weights' hash; SystemExit when ``refuse`` and the ledger already holds them."""
    digest = weights_hash(ckpt)
    if refuse and ledger_entries(camera, digest):
        raise SystemExit(f"the test ledger ({LEDGER.name}) already holds {ckpt} ({digest}) for "
                         f"camera {camera}: the test scenes are evaluated once per network; make "
                         "choices on validation, or pass --again to record a repeat")
    return digest


def bar_lines(figures: dict, kind: str) -> tuple[list[str], bool]:
    t, r = figures["translation"], figures["rotation"]
    out_frac = figures["outliers"] / max(figures["samples"], 1)
    ok = (t["ratio"] <= BAR["ratio"] and r["ratio"] <= BAR["ratio"] and t["high"] <= BAR["upper"]
          and r["high"] <= BAR["upper"] and out_frac < BAR["outliers"])
    return [f"{kind}: pooled median ratio translation {t['ratio']:.3f} [{t['low']:.3f}, "
            f"{t['high']:.3f}], rotation {r['ratio']:.3f} [{r['low']:.3f}, {r['high']:.3f}], "
            f"outliers {100 * out_frac:.1f} %  (bar: <= {BAR['ratio']}, upper <= {BAR['upper']}, "
            f"< {100 * BAR['outliers']:.0f} %): {'PASS' if ok else 'FAIL'}"], ok


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="data/synthetic", help="folder of the simulated sequences")
    p.add_argument("--camera", default="small", choices=("small", "large"),
                   help="whose test scenes (default small: the shipped checkpoint's camera)")
    p.add_argument("--config", help=CONFIG_HELP)
    p.add_argument("--workdir", default="runs/synthetic_small", help="training run folder")
    p.add_argument("--train-set", dest="train_overrides", action="append", default=[],
                   help="config override for training only, e.g. \"data.cache_dir='DIR'\"")
    p.add_argument("--ckpt", help="evaluate these weights (.pth or run folder) instead of training")
    p.add_argument("--export", help="where the trained weights are exported (float16 .pth) and "
                   "evaluated from (default <workdir>/demo_small.pth)")
    p.add_argument("--out", default="runs/synthetic_benchmark", help="results folder")
    p.add_argument("--legacy", action="store_true", help="the two scenes of the earlier rounds")
    p.add_argument("--validation", action="store_true",
                   help="the camera's validation scenes instead (where choices are made; no ledger "
                        "entry, exit status 0)")
    p.add_argument("--again", action="store_true",
                   help="evaluate a network the test ledger already holds (recorded as a repeat)")
    p.add_argument("--limit", type=int, help="only the first N samples of each scene (smoke test; "
                   "no ledger entry)")
    p.add_argument("--draws", type=int, default=10_000, help="bootstrap draws (default 10000)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   help="config override for the evaluation, e.g. localize.edge_align=false")
    a = p.parse_args(argv)

    from evloc_jax.config import load_config
    from evloc_jax.data import files
    from evloc_jax.data.synthetic import splits
    from evloc_jax.evaluation import report, statistics
    from evloc_jax.weights import load_model
    from experiments.synthetic_data import simulate

    config = experiment_config(a.ckpt, a.config)
    cfg = load_config(config, [f"data.root='{a.data}'", *a.overrides])
    if a.legacy and a.validation:
        p.error("--legacy and --validation: choose one set of scenes")
    names = (list(TEST_SEQUENCES) if a.legacy else
             [s.name for s in splits.scenes(a.camera, "val" if a.validation else "test")])
    record = not (a.legacy or a.limit or a.validation)
    if a.ckpt is not None:
        check_ledger(a.ckpt, a.camera, record and not a.again)
    if a.ckpt is None:
        simulate(a.data, [n for n in dict.fromkeys([*cfg.data.train_sequences,
                                                    cfg.data.val_sequence]) if n])
    simulate(a.data, names)
    ckpt = a.ckpt
    if ckpt is None:
        if not (Path(a.workdir) / "checkpoints" / "latest").is_dir():
            train(Path(config), a.data, a.workdir, [x for o in a.train_overrides for x in ("--set", o)])
        ckpt = str(export_half(a.workdir, cfg, Path(a.export or Path(a.workdir) / "demo_small.pth"),
                               Path(config)))
    digest = check_ledger(ckpt, a.camera, record and not a.again)
    model, variables = load_model(ckpt, cfg)
    out = Path(a.out) / (("legacy" if a.legacy else f"val_{a.camera}" if a.validation else a.camera)
                         + f"_{digest}")
    t0 = time.time()
    results, records, summary = evaluate_sequences(cfg, model, variables, names, out, overlays=1,
                                                   limit=a.limit, legacy=a.legacy)
    seconds = time.time() - t0
    per_scene = {n: r.records for n, r in results.items()}
    kinds = {"PnP alone": "pnp"}
    if cfg.localize.edge_align:
        kinds["PnP + edge alignment"] = "ref"
    text, figures, passed = [report.format_table(summary, title=f"{len(names)} scenes together "
                                                                f"(weights {ckpt})")], {}, None
    for kind, prefix in kinds.items():
        view = {n: {**rec, "ref_t_cm": rec[f"{prefix}_t_cm"], "ref_r_deg": rec[f"{prefix}_r_deg"]}
                for n, rec in per_scene.items()}
        lines, figures[kind] = statistics.scene_table(view, draws=a.draws)
        bar, ok = bar_lines(figures[kind], kind)
        passed = ok if passed is None else passed
        text += [f"\n{kind}", *lines, *bar]
    text.append(f"\nevaluation: {summary['evaluated']} samples of {len(names)} scenes, "
                f"{cfg.localize.iters} iterations, {seconds:.0f} s")
    print("\n".join(text))
    files.write_text(out / "table.txt", "\n".join(text) + "\n")
    report.write_json(out / "summary.json", {"all": summary, "figures": figures, "weights": str(ckpt),
                                             "weights_sha256": digest, "camera": a.camera,
                                             **{s: r.summary for s, r in results.items()}})
    if record:
        entry = {"date": date.today().isoformat(), "camera": a.camera, "weights": str(ckpt),
                 "weights_sha256": digest, "config": str(config), "repeat": bool(a.again),
                 "overrides": a.overrides,
                 "pnp": {k: figures["PnP alone"][k] for k in ("translation", "rotation", "outliers",
                                                              "samples")}}
        if "PnP + edge alignment" in figures:
            entry["aligned"] = {k: figures["PnP + edge alignment"][k]
                                for k in ("translation", "rotation", "outliers", "samples")}
        files.append_line(LEDGER, json.dumps(entry, sort_keys=True))
        print(f"recorded in {LEDGER}")
    return 0 if passed or a.validation else 1


if __name__ == "__main__":
    raise SystemExit(main())
