"""`evloc demo`: help, the missing-checkpoint error, and the whole path (simulate -> localise ->
table, CSV, JSON, PNGs) with a tiny randomly initialised network (accuracy is not checked: the
weights are random; the outputs must be complete and consistent)."""

from __future__ import annotations

import csv
import json

import pytest

from conftest import MODEL, random_checkpoint, write_toml


def test_demo_help_and_missing_checkpoint(tmp_path, capsys):
    from evloc_jax.cli import main
    from evloc_jax.commands import demo

    with pytest.raises(SystemExit) as exc:
        main(["demo", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "--ckpt" in out and "--out" in out and "--seed" in out
    assert demo.DEFAULT_CKPT.name == "demo_small.pth" and demo.DEFAULT_CKPT.parent.name == "assets"
    assert main(["demo", "--ckpt", str(tmp_path / "missing.pth"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "missing.pth does not exist" in err and "--ckpt" in err
    assert not (tmp_path / "o").exists()  # nothing simulated before the checkpoint is checked


def run_demo(tmp_path, capsys):
    from evloc_jax.cli import main
    from evloc_jax.config import load_config

    cfg_path = write_toml(tmp_path / "demo_tiny.toml", {
        "data": {"crop": [48, 64], "batch_size": 2}, "model": MODEL, "localize": {"iters": 2}})
    cfg = load_config(cfg_path)
    random_checkpoint(cfg, tmp_path / "run", seed=1)
    out = tmp_path / "demo_out"
    args = ["demo", "--ckpt", str(tmp_path / "run"), "--out", str(out), "--width", "64",
            "--height", "48", "--duration", "1.0", "--overlays", "2", "--seed", "9", "--no-progress"]
    rc = main(args)
    text = capsys.readouterr()
    assert rc == 0, text.err
    return out, text.out, args


def check_outputs(out, text):
    assert "initial" in text and "refined" in text and "outliers" in text and "seed 9" in text
    summary = json.loads((out / "summary.json").read_text())
    # 1 s at 20 Hz (the small sensor's pose rate) = 21 poses, 3 skipped at each end
    assert summary["samples"] == 15 and summary["evaluated"] + summary["empty_views"] == 15
    assert summary["initial"]["t_mean_cm"] > 5 and summary["epe_px"] > 0
    with open(out / "samples.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 15 and {r["sequence"] for r in rows} == {"demo_heldout"}
    assert all(float(r["init_t_cm"]) > 0 for r in rows)
    assert (out / "data" / "demo_heldout_data.h5").is_file()
    assert (out / "data" / "demo_heldout_left_init_poses_seed9_5.00_0.50.csv").is_file()
    import matplotlib.image as mpimg

    pngs = [out / "errors.png", *sorted((out / "overlays").glob("*.png"))]
    assert len(pngs) == 3
    for p in pngs:
        img = mpimg.imread(p)
        assert img.ndim == 3 and min(img.shape[:2]) > 100


def test_demo_end_to_end_with_a_tiny_network(tmp_path, capsys):
    out, text, _ = run_demo(tmp_path, capsys)
    check_outputs(out, text)
    # the demo is `evloc evaluate` on the sequence it simulated: the same poses, sample by sample
    from evloc_jax.cli import main

    data = out / "data"
    overrides = [f"data.root='{data}'", "data.test_sequence='demo_heldout'",
                 "data.test_perturbations=''", "data.perturbation_seed=9", "data.margin=3"]
    again = tmp_path / "again"
    assert main(["evaluate", "--config", str(tmp_path / "demo_tiny.toml"), "--ckpt",
                 str(tmp_path / "run"), "--out", str(again), "--overlays", "0", "--no-progress",
                 *[x for o in overrides for x in ("--set", o)]]) == 0
    capsys.readouterr()
    rows = [list(csv.DictReader(open(d / "samples.csv"))) for d in (out, again)]
    est = [f"est_{c}" for c in ("tx", "ty", "tz", "rx", "ry", "rz")]
    assert len(rows[0]) == len(rows[1]) == 15
    for a, b in zip(*rows):
        assert [a[c] for c in est + ["status", "ref_t_cm"]] == [b[c] for c in est + ["status", "ref_t_cm"]]
    assert any(float(r["est_tx"]) != 0.0 for r in rows[0])  # not a comparison of identities
