"""experiments.synthetic_chain: the stages chain up, their overrides are valid config, and the
whole-sensor config of the export is the committed config with one line changed."""

from __future__ import annotations

import dataclasses

import pytest

from conftest import REPO_ROOT  # tests/ is on sys.path (rootdir)
from experiments import common
from experiments import synthetic_chain as chain


def test_each_stage_starts_from_the_one_before():
    names = [s.name for s in chain.STAGES]
    assert len(set(names)) == len(names)
    assert chain.STAGES[0].init is None and chain.STAGES[0].overrides(REPO_ROOT / "runs") == []
    for before, stage in zip(chain.STAGES, chain.STAGES[1:]):
        assert stage.init == before.name
        assert stage.train_sequences and stage.lr > 0


def test_stage_overrides_load_as_config(tmp_path):
    from evloc_jax.config import load_config

    config = REPO_ROOT / "configs" / "synthetic_small.toml"
    base = load_config(config)
    last = chain.STAGES[-1]
    cfg = load_config(config, last.overrides(tmp_path))
    assert cfg.data.crop == (128, 160) and base.data.crop != cfg.data.crop
    assert list(cfg.data.train_sequences) == list(last.train_sequences)
    assert cfg.train.lr == last.lr and cfg.seed == last.seed and cfg.train.epochs == 1
    assert cfg.train.pose_loss_weight == last.pose_loss_weight
    assert cfg.train.pose_loss_inlier_px == last.pose_loss_inlier_px
    assert cfg.train.init_from == str(tmp_path / chain.STAGES[-2].name / "checkpoints" / "latest")
    # the model is the config's in every stage: the weights pass from stage to stage
    for stage in chain.STAGES:
        model = load_config(config, stage.overrides(tmp_path)).model  # image_size follows the crop
        assert dataclasses.replace(model, image_size=base.model.image_size) == base.model


def test_whole_sensor_config_changes_only_the_crop(tmp_path):
    from evloc_jax.config import load_config

    config = REPO_ROOT / "configs" / "synthetic_small.toml"
    text = config.read_text()
    out = chain.whole_sensor_config(text)
    changed = [(a, b) for a, b in zip(text.splitlines(), out.splitlines()) if a != b]
    assert len(changed) == 1 and changed[0][0].startswith("crop = [")
    path = tmp_path / "c.toml"
    path.write_text(out)
    assert load_config(path).data.crop == (128, 160)
    with pytest.raises(ValueError, match="one 'crop"):
        chain.whole_sensor_config(text + "crop = [1, 2]\n")


def test_experiment_scripts_read_the_config_beside_a_pth(tmp_path):
    """--config wins; else a .pth's own .toml (the shipped checkpoint's whole-sensor crop); else
    configs/synthetic_small.toml. The benchmark, the diagnostics and tune_on_validation use the
    one rule of experiments.common."""
    from experiments import synthetic_benchmark, tune_on_validation
    from experiments.diagnostics import perturbation_scaling, pnp_sensitivity

    shipped = REPO_ROOT / "evloc_jax" / "assets" / "demo_small.pth"
    assert common.experiment_config(str(shipped)) == str(shipped.with_suffix(".toml"))
    assert common.experiment_config(str(shipped), "other.toml") == "other.toml"
    bare = tmp_path / "bare.pth"
    bare.write_bytes(b"")
    assert common.experiment_config(str(bare)) == str(common.CONFIG)
    assert common.experiment_config(None) == str(common.CONFIG)
    for module in (synthetic_benchmark, perturbation_scaling, pnp_sensitivity, tune_on_validation):
        assert module.experiment_config is common.experiment_config
