"""``evloc train`` end to end: simulated sequences -> data pipeline -> EventDepthRAFT -> checkpoints."""

import json
from pathlib import Path

import pytest

from evloc_jax.cli import main

CONFIG = str(Path(__file__).resolve().parents[1] / "configs" / "synthetic_tiny.toml")


def test_bad_override_is_one_error_line(capsys, tmp_path):
    assert main(["train", "--config", CONFIG, "--set", "train.lr=fast"]) == 2
    err = capsys.readouterr().err
    assert "evloc train: error:" in err and "train.lr must be a number" in err


def test_missing_data_is_one_error_line(capsys, tmp_path):
    assert main(["train", "--config", CONFIG, "--set", f'data.root="{tmp_path}"']) == 2
    assert "synthetic_0" in capsys.readouterr().err


@pytest.mark.slow
def test_train_on_simulated_sequences_then_resume(tmp_path, capsys):
    from evloc_jax.data.synthetic import simulate_sequence
    from evloc_jax.data.synthetic.config import SimulationConfig

    sim = SimulationConfig(width=96, height=64, duration=0.8, right_camera=False, grayscale=True)
    for i in (0, 1):
        simulate_sequence(tmp_path / "data", f"synthetic_{i}", sim, seed=i)
    # grayscale input: the path that needs no event representation
    args = ["train", "--config", CONFIG, "--set", f'data.root="{tmp_path / "data"}"',
            "--set", "data.margin=1", "--set", "data.representation=grayscale",
            "--set", "train.epochs=2",
            "--workdir", str(tmp_path / "run"), "--no-progress"]
    assert main(args + ["--max-steps", "2"]) == 0
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [(x["step"], x["split"]) for x in lines] == [(1, "train"), (2, "train"), (2, "val")]
    assert all(x["epe"] == x["epe"] and x["valid"] > 0 for x in lines)  # finite, non-empty
    assert (tmp_path / "run" / "checkpoints" / "latest" / "2").is_dir()
    assert (tmp_path / "run" / "checkpoints" / "best" / "2").is_dir()
    assert main(args) == 2  # the workdir holds checkpoints: refused without --resume
    assert main(args + ["--resume"]) == 0
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines if x["split"] == "train"] == [1, 2, 3, 4]
    assert "step 4" in capsys.readouterr().out
