"""Ablations at the synthetic small scale, one table (docs/results.md).

    python -m experiments.ablations --data data/synthetic [--cache DIR] [--rows tsts,ts,...]

Rows (every row: configs/synthetic_small.toml with a reduced budget, seed 0):
  tsts, ts, voxel       representation (method.md §3), OAM off, exact labels, from scratch: training
                        scenes synth_train_0..9, 1 epoch (292 steps of batch 4)
  bias_off              fine-tuning of the main TS run (``--bias-init``, default
                        runs/synthetic_small: configs/synthetic_small.toml's full training) on
                        synth_biased_0/1 (the scenes and events of synth_train_0/1, labels offset
                        by up to 1 deg / 5 cm per pose: the simulator's ground-truth offset knob),
                        no OAM, 2 epochs (148 steps), lr 1e-4
  bias_oam_stop         the same with the OAM (its head freshly initialised, the rest from the
                        main run), train.oam_gradient = "stop" (release)
  bias_oam_through      the same with the OAM, train.oam_gradient = "through"
``--bias-set`` adds config overrides to the biased-label rows (training and test), e.g.
``"data.crop=[128,160]"`` when ``--bias-init`` was trained on the whole sensor (the shipped chain).
The one-cycle schedule spans the row's epochs + 100 steps (the release's length), so the lr ends at
30-45 % of its peak; no validation. Then the evaluation of experiments.synthetic_benchmark on
both held-out scenes (exact labels, ``common.evaluate_sequences``). ``--max-steps`` caps every row (smoke tests).
Each row is trained with ``evloc train`` into ``--runs/<row>``; a finished row's result is kept in
``<runs>/<row>/result.json`` and not redone. The table is printed and written to
``<runs>/table.md``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from experiments.common import CONFIG, TEST_SEQUENCES, evaluate_sequences, train

CLEAN = [f"synth_train_{k}" for k in range(10)]
BIASED = ["synth_biased_0", "synth_biased_1"]
CLEAN_BUDGET = [f"data.train_sequences={CLEAN}", "train.epochs=1"]
# fine-tuning of the main run (--bias-init) on the biased labels, lr 1e-4 one-cycle
BIASED_BUDGET = [f"data.train_sequences={BIASED}", "data.representation='ts'", "train.epochs=2",
                 "train.lr=1e-4"]
ROWS = {
    "tsts": ("TSTS", CLEAN_BUDGET + ["data.representation='tsts'"]),
    "ts": ("TS", CLEAN_BUDGET + ["data.representation='ts'"]),
    "voxel": ("voxel grid (10 bins)", CLEAN_BUDGET + ["data.representation='voxel'"]),
    "bias_off": ("biased labels, TS, OAM off", BIASED_BUDGET),
    "bias_oam_stop": ("biased labels, TS, OAM, gradient stop",
                      BIASED_BUDGET + ["model.oam=true", "train.oam_gradient='stop'"]),
    "bias_oam_through": ("biased labels, TS, OAM, gradient through",
                         BIASED_BUDGET + ["model.oam=true", "train.oam_gradient='through'"]),
}
BUDGET = ["train.val_every=1000", "train.keep=1", "train.log_every=10"]


def run_row(name: str, data: str, runs: Path, max_steps: int | None, cache: str = "",
            bias_init: str = "", bias_overrides=()) -> dict:
    from evloc_jax.config import load_config
    from evloc_jax.weights import load_model

    workdir = runs / name
    done = workdir / "result.json"
    if done.exists():
        return json.loads(done.read_text())
    label, overrides = ROWS[name]
    overrides = BUDGET + overrides + ([f"data.cache_dir='{cache}'"] if cache else [])
    if name.startswith("bias_"):
        if not (Path(bias_init) / "checkpoints").is_dir():
            raise SystemExit(f"row {name} fine-tunes {bias_init}, which has no checkpoints: train "
                             "configs/synthetic_small.toml first or pass --bias-init")
        overrides.append(f"train.init_from='{Path(bias_init) / 'checkpoints'}'")
        overrides.extend(bias_overrides)
    extra = [a for o in overrides for a in ("--set", o)]
    if max_steps is not None:
        extra += ["--max-steps", str(max_steps)]
    if "model.oam=true" in overrides:
        extra += ["--points-size", "262144"]  # data version 3 maps: ~115 k points in view
    t0 = time.time()
    if not (workdir / "checkpoints" / "latest").is_dir():
        train(CONFIG, data, str(workdir), extra)
    train_s = time.time() - t0
    cfg = load_config(CONFIG, [f"data.root='{data}'", *overrides])
    model, variables = load_model(workdir, cfg)
    t1 = time.time()
    _, records, summary = evaluate_sequences(cfg, model, variables, TEST_SEQUENCES, None)
    metrics = [json.loads(x) for x in (workdir / "metrics.jsonl").read_text().splitlines()]
    last = [m for m in metrics if m["split"] == "train"][-1]
    result = {"row": name, "label": label, "overrides": overrides, "steps": last["step"],
              "train_s": train_s, "eval_s": time.time() - t1, "train_epe_last": last["epe"],
              "summary": summary}
    from evloc_jax.data import files

    files.write_text(done, json.dumps(result, indent=1))
    return result


def table(results) -> str:
    lines = ["| row | steps | train s | init t / r (median) | refined t mean / median [cm] | "
             "refined r mean / median [deg] | ratio t / r | outliers | EPE px |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        s = r["summary"]
        i, f = s["initial"], s["refined"]
        lines.append(
            f"| {r['label']} | {r['steps']} | {r['train_s']:.0f} | {i['t_median_cm']:.1f} / "
            f"{i['r_median_deg']:.2f} | {f['t_mean_cm']:.1f} / {f['t_median_cm']:.1f} | "
            f"{f['r_mean_deg']:.2f} / {f['r_median_deg']:.2f} | "
            f"{f['t_median_cm'] / i['t_median_cm']:.2f} / {f['r_median_deg'] / i['r_median_deg']:.2f}"
            f" | {s['outliers']}/{s['evaluated']} | {s['epe_px']:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="data/synthetic")
    p.add_argument("--runs", default="runs/ablations")
    p.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated, of {list(ROWS)}")
    p.add_argument("--cache", default="", help="data.cache_dir of the rows (evloc preprocess)")
    p.add_argument("--max-steps", type=int, help="cap on the training steps of every row")
    p.add_argument("--bias-init", default="runs/synthetic_small",
                   help="run folder that the biased-label rows fine-tune")
    p.add_argument("--bias-set", dest="bias_overrides", action="append", default=[],
                   help="config override of the biased-label rows (training and test), e.g. "
                        "\"data.crop=[128,160]\" for a --bias-init trained on the whole sensor")
    a = p.parse_args(argv)
    names = [r.strip() for r in a.rows.split(",") if r.strip()]
    for n in names:
        if n not in ROWS:
            raise SystemExit(f"unknown row {n!r}; choose from {list(ROWS)}")
    from experiments.synthetic_data import GROUPS, simulate

    # the sequences the rows train and test on, and the config's validation scene, which
    # `evloc train` opens (its val_every = 1000 never validates within a row's epochs)
    simulate(a.data, CLEAN + GROUPS["val"] + GROUPS["test"] + BIASED)
    runs = Path(a.runs)
    results = []
    for n in names:
        results.append(run_row(n, a.data, runs, a.max_steps, a.cache, a.bias_init,
                               a.bias_overrides))
        print(table(results[-1:]).splitlines()[-1], flush=True)
    text = table(results)
    print(text)
    from evloc_jax.data import files

    files.write_text(runs / "table.md", text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
