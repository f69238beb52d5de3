"""The shipped small checkpoint (evloc_jax/assets/demo_small.pth + .toml): it is small, its shapes
agree with the config beside it, and `evloc demo` with it, as a newcomer runs it, makes the poses
of a freshly simulated scene (a seed no training, validation or test scene uses) better: a
loader, crop or config that went wrong would leave the errors at their initial size."""

from __future__ import annotations

import json

import numpy as np
import pytest


def test_shipped_checkpoint_is_small_and_matches_its_config():
    from evloc_jax.commands.demo import DEFAULT_CKPT
    from evloc_jax.config import load_config
    from evloc_jax.models import release

    assert DEFAULT_CKPT.is_file(), f"{DEFAULT_CKPT} is missing from the checkout"
    assert DEFAULT_CKPT.stat().st_size < 6e6
    cfg = load_config(DEFAULT_CKPT.with_suffix(".toml"))
    assert cfg.data.crop == (128, 160)  # the whole "small" preset camera, as the last stages trained
    state = release.read_state_dict(DEFAULT_CKPT)
    floats = [v for v in state.values() if np.issubdtype(v.dtype, np.floating)]
    assert floats and all(v.dtype == np.float16 for v in floats)  # exported in float16
    assert all(np.isfinite(v).all() for v in floats)
    n = sum(int(np.prod(v.shape)) for v in floats)
    assert 2e6 < n < 3e6  # 2.35 M parameters (docs/results.md)
    inferred = release.infer_config(state)
    expected = cfg.model
    assert tuple(inferred.encoder_widths) == tuple(expected.encoder_widths)
    assert inferred.hidden_dim == expected.hidden_dim
    assert inferred.corr_levels == expected.corr_levels
    assert inferred.oam == expected.oam and inferred.feature_dim == expected.feature_dim


@pytest.mark.slow
def test_demo_with_the_shipped_checkpoint_localises(tmp_path, capsys):
    from evloc_jax.cli import main

    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--no-progress"]) == 0, capsys.readouterr().err
    printed = capsys.readouterr().out
    assert "initial" in printed and "refined" in printed
    s = json.loads((out / "summary.json").read_text())
    assert s["evaluated"] >= 30 and s["outliers"] == 0
    assert s["refined"]["t_median_cm"] < 0.5 * s["initial"]["t_median_cm"]
    assert s["refined"]["r_median_deg"] < 0.85 * s["initial"]["r_median_deg"]
    assert len(list((out / "overlays").glob("*.png"))) >= 1
