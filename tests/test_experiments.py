"""The experiments package: every module imports, every script answers --help (in-process and as
``python -m experiments.<name>`` from the repository root), and choices are made on validation
only (``experiments.common.validation_split``)."""

from __future__ import annotations

import dataclasses
import importlib
import pkgutil
import subprocess
import sys

import pytest

import experiments
from conftest import REPO_ROOT  # tests/ is on sys.path (rootdir)

# the scripts the walk must find (a walk that finds nothing must not pass)
EXPECTED = {"ablations", "bench_events", "bench_geometry", "bench_simulator", "device_bench", "synthetic_benchmark",
            "synthetic_chain", "synthetic_data", "tune_on_validation",
            "diagnostics.perturbation_scaling", "diagnostics.pnp_sensitivity",
            "diagnostics.simulate_preview"}


def _modules() -> list[str]:
    return sorted(m.name for m in pkgutil.walk_packages(experiments.__path__, "experiments."))


MODULES = _modules()


def _scripts() -> list[str]:
    return [name for name in MODULES if callable(getattr(importlib.import_module(name), "main", None))]


SCRIPTS = _scripts()


def test_the_walk_finds_every_script_and_the_shared_modules():
    found = {name.removeprefix("experiments.") for name in SCRIPTS}
    assert EXPECTED <= found, sorted(EXPECTED - found)
    assert {"experiments.common", "experiments.diagnostics"} <= set(MODULES)


@pytest.mark.parametrize("name", MODULES)
def test_every_module_imports(name):
    module = importlib.import_module(name)
    assert module.__doc__ and module.__doc__.strip(), f"{name} has no docstring"


@pytest.mark.parametrize("name", SCRIPTS)
def test_every_script_answers_help_in_process(name, capsys):
    with pytest.raises(SystemExit) as exc:
        importlib.import_module(name).main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage:") and "--help" in out


@pytest.mark.parametrize("name", SCRIPTS)
def test_every_script_answers_help_as_a_module(name):
    res = subprocess.run([sys.executable, "-m", name, "--help"], cwd=REPO_ROOT, text=True,
                         capture_output=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("usage:")


def test_bad_arguments_are_refused_before_any_work(capsys):
    from experiments import ablations, tune_on_validation
    from experiments.diagnostics import perturbation_scaling, pnp_sensitivity

    for main, argv in ((tune_on_validation.main, ["--ckpt", "x", "--iters", "0"]),
                       (perturbation_scaling.main, ["--ckpt", "x", "--threshold", "0"]),
                       (pnp_sensitivity.main, ["--ckpt", "x", "--cell", "0"])):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
    with pytest.raises(SystemExit, match="unknown row 'nope'"):
        ablations.main(["--rows", "nope"])


def test_tune_on_validation_has_no_confidence_option(capsys):
    from experiments import tune_on_validation

    with pytest.raises(SystemExit) as exc:
        tune_on_validation.main(["--ckpt", "x", "--shares", "0.5"])
    assert exc.value.code == 2 and "--shares" in capsys.readouterr().err


def test_synthetic_chain_dry_run_prints_every_stage(tmp_path, capsys):
    from experiments import synthetic_chain

    assert synthetic_chain.main(["--dry-run", "--runs", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for stage in synthetic_chain.STAGES:
        assert f"--workdir {tmp_path / stage.name}" in out
    assert not any(tmp_path.iterdir())


def test_validation_split_refuses_a_test_sequence():
    from evloc_jax.config import load_config
    from experiments.common import CONFIG, TEST_SEQUENCES, validation_split

    cfg = load_config(CONFIG)
    assert cfg.data.val_sequence == "synth_val_0"
    assert validation_split(cfg).startswith("validation: synth_val_0 (left)")

    def data(**kw):
        return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, **kw))

    share = validation_split(data(val_sequence="", val_share=0.2))
    assert "the last 0.2 of each training sequence" in share
    with pytest.raises(SystemExit, match="no validation split"):
        validation_split(data(val_sequence=""))
    for seq in TEST_SEQUENCES:  # the benchmark's held-out scenes, the config's test sequence
        with pytest.raises(SystemExit, match="is a test sequence"):
            validation_split(data(val_sequence=seq, val_on_test=True))
    with pytest.raises(SystemExit, match="is a test sequence"):
        validation_split(data(test_sequence="other", val_sequence="other", val_on_test=True),
                         held_out=())


def test_no_script_reaches_removed_settings():
    """The removed extensions and the old [eval] keys are gone from every module's source."""
    gone = ("confident_share", "Prediction", "predict_flow_confidence", "model_config(",
            "pose.evaluate", "pose.weights", "pose import report", "eval.iters",
            "eval.max_reproj_error", "eval.passes", "eval.edge_align", "small_offset_p",
            "target_out_of_view", "eval.crop", "evaluation_config")
    for name in MODULES:
        module = importlib.import_module(name)
        path = getattr(module, "__file__", None)
        if not path:
            continue
        text = open(path).read()
        hits = [g for g in gone if g in text]
        assert not hits, f"{name}: {hits}"


def test_export_half_of_the_shipped_weights_gives_them_back(tmp_path, capsys):
    """The shipped .pth is a float16 export: exporting it again (through cfg.model) writes the
    same arrays, and its TOML beside it."""
    import numpy as np

    from evloc_jax.config import load_config
    from evloc_jax.models import release
    from experiments.common import export_half

    shipped = REPO_ROOT / "evloc_jax" / "assets" / "demo_small.pth"
    config = shipped.with_suffix(".toml")
    out = export_half(str(shipped), load_config(config), tmp_path / "again.pth", config)
    assert out.with_suffix(".toml").read_text() == config.read_text()
    a, b = release.read_state_dict(shipped), release.read_state_dict(out)
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k
    assert any(v.dtype == np.float16 for v in b.values())


def test_the_benchmark_evaluates_a_network_once_per_camera(tmp_path, monkeypatch):
    """The test ledger: the same weights (by hash) on the same camera are refused a second time
    unless --again; another camera or other weights are new candidates."""
    import json

    from experiments import synthetic_benchmark as bench

    a, b = tmp_path / "a.pth", tmp_path / "b.pth"
    a.write_bytes(b"weights a")
    b.write_bytes(b"weights b")
    assert bench.weights_hash(a) == bench.weights_hash(a) != bench.weights_hash(b)
    run = tmp_path / "run" / "checkpoints" / "latest" / "3"
    run.mkdir(parents=True)
    (run / "x").write_bytes(b"1")
    before = bench.weights_hash(tmp_path / "run")
    (run / "x").write_bytes(b"2")
    assert bench.weights_hash(tmp_path / "run") != before
    ledger = tmp_path / "ledger.jsonl"
    monkeypatch.setattr(bench, "LEDGER", ledger)
    assert bench.ledger_entries("small", bench.weights_hash(a)) == []
    ledger.write_text(json.dumps({"camera": "small", "weights_sha256": bench.weights_hash(a)}) + "\n")
    assert len(bench.ledger_entries("small", bench.weights_hash(a))) == 1
    assert bench.ledger_entries("large", bench.weights_hash(a)) == []
    assert bench.ledger_entries("small", bench.weights_hash(b)) == []
    with pytest.raises(SystemExit, match="already holds"):  # refused before any simulation
        bench.main(["--data", str(tmp_path / "data"), "--ckpt", str(a)])
    assert not (tmp_path / "data").exists()


def test_the_benchmark_validation_scenes_are_not_recorded(tmp_path, monkeypatch):
    """--validation reads the camera's validation scenes and never touches the test ledger, even
    for weights the ledger already holds; --legacy with it is refused."""
    import json

    from evloc_jax.data.synthetic import splits
    from experiments import synthetic_benchmark as bench

    a = tmp_path / "a.pth"
    a.write_bytes(b"weights a")
    ledger = tmp_path / "ledger.jsonl"
    ledger.write_text(json.dumps({"camera": "large", "weights_sha256": bench.weights_hash(a)}) + "\n")
    monkeypatch.setattr(bench, "LEDGER", ledger)
    simulated = []
    monkeypatch.setattr("experiments.synthetic_data.simulate",
                        lambda out, names, overrides=None: simulated.append(list(names)))
    monkeypatch.setattr("evloc_jax.weights.load_model",
                        lambda ckpt, cfg: (_ for _ in ()).throw(RuntimeError("stop after the checks")))
    with pytest.raises(RuntimeError, match="stop after the checks"):
        bench.main(["--data", str(tmp_path / "data"), "--camera", "large", "--validation",
                    "--ckpt", str(a)])
    assert simulated == [[s.name for s in splits.scenes("large", "val")]]
    assert len(ledger.read_text().splitlines()) == 1
    with pytest.raises(SystemExit):
        bench.main(["--legacy", "--validation", "--ckpt", str(a)])
