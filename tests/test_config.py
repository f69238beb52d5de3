import dataclasses
import sys
import types
from pathlib import Path

import pytest

from evloc_jax.config import (Config, DataConfig, ModelConfig, TrainConfig, config_from_dict,
                              config_to_dict, diff_configs, load_config, model_config,
                              read_saved_config, save_config)

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.toml"))


def write(tmp_path, text, name="exp.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_defaults_follow_the_spec():
    cfg = Config()
    assert cfg.data.crop == (600, 960) and cfg.data.window_us == 100_000
    assert cfg.data.max_rot_deg == 5.0 and cfg.data.max_trans == 0.5 and cfg.data.max_z == 0.1
    assert cfg.data.train_cameras == ("left", "right") and cfg.data.batch_size == 2
    assert (cfg.train.lr, cfg.train.weight_decay, cfg.train.eps) == (4e-5, 1e-4, 1e-8)
    assert (cfg.train.iters, cfg.eval.iters, cfg.train.gamma) == (12, 24, 0.8)
    assert (cfg.train.warmup, cfg.train.clip_norm, cfg.train.oam_gradient) == (0.05, 1.0, "stop")
    assert cfg.model == ModelConfig(2, 256, 128, 128, 4, 4, 0.0, False, 0.1, "release", False)
    hash(cfg)  # hashable: usable as a static jit argument


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_every_shipped_config_loads_and_names_its_command(path):
    cfg = load_config(path)
    assert isinstance(cfg, Config)
    assert f"evloc train --config configs/{path.name}" in path.read_text().split("\n[")[0]


def test_the_paper_experiments_are_there():
    names = {p.stem for p in CONFIGS}
    for rep in ("tsts", "ts", "silc", "voxel", "grayscale"):
        assert f"m3ed_falcon_indoor_{rep}" in names
    assert {"m3ed_falcon_indoor_tsts_oam", "synthetic_tiny"} <= names
    voxel = load_config(Path(CONFIGS[0]).parent / "m3ed_falcon_indoor_voxel.toml")
    assert voxel.model.event_channels == 10


def test_types_lists_and_ints_for_floats(tmp_path):
    cfg = load_config(write(tmp_path, 'seed = 3\n[data]\ncrop = [64, 96]\nmax_trans = 1\n'
                                      'train_sequences = ["a", "b"]\n'))
    assert cfg.seed == 3 and cfg.data.crop == (64, 96)
    assert cfg.data.max_trans == 1.0 and isinstance(cfg.data.max_trans, float)
    assert cfg.data.train_sequences == ("a", "b")


@pytest.mark.parametrize("text,needle", [
    ("[train]\nlearning_rate = 1e-4\n", "unknown key train.learning_rate"),
    ("[trainn]\nlr = 1e-4\n", "unknown key trainn"),
    ('[train]\nlr = "fast"\n', "train.lr must be a number"),
    ("[train]\nepochs = 1.5\n", "train.epochs must be an integer"),
    ("[data]\naugment = 1\n", "data.augment must be true or false"),
    ("[data]\ncrop = [600]\n", "data.crop must be a list of 2 values"),
    ("[data]\ncrop = [600, 950]\n", "multiples of 8"),
    ('[data]\nrepresentation = "voxel"\n', "model.event_channels = 2"),
    ('[train]\noam_gradient = "maybe"\n', "train.oam_gradient"),
    ('[data]\ntrain_cameras = ["middle"]\n', "train_cameras"),
    ("seed = true\n", "seed must be an integer"),
    ("[data]\nsmall_offset_p = 1.5\n", "data.small_offset_p = 1.5 must lie in [0, 1]"),
    ("[train]\npose_loss_weight = -1.0\n", "train.pose_loss_weight = -1.0 must be >= 0"),
    ("[model]\noam = true\n[train]\npose_loss_weight = 1.0\n", "not supported with model.oam"),
    ("[train]\npose_loss_inlier_px = -2.0\n", "train.pose_loss_inlier_px = -2.0 must be >= 0"),
])
def test_bad_files_name_the_key_and_the_file(tmp_path, text, needle):
    path = write(tmp_path, text)
    with pytest.raises(ValueError) as err:
        load_config(path)
    assert needle in str(err.value) and str(path) in str(err.value)


def test_invalid_toml_and_missing_file(tmp_path):
    with pytest.raises(ValueError, match="not valid TOML"):
        load_config(write(tmp_path, "[train\nlr = 1"))
    with pytest.raises(FileNotFoundError):
        load_config(tmp_path / "nope.toml")


def test_overrides_are_toml_values(tmp_path):
    path = write(tmp_path, "[train]\nlr = 4e-5\n")
    cfg = load_config(path, overrides=["train.lr=1e-4", "seed=7", 'data.root="/x"',
                                       "data.representation=voxel", "model.event_channels=10",
                                       "data.crop=[16, 24]"])
    assert cfg.train.lr == 1e-4 and cfg.seed == 7 and cfg.data.root == "/x"
    assert cfg.data.representation == "voxel" and cfg.data.crop == (16, 24)
    with pytest.raises(ValueError, match="train.epochs must be an integer"):
        load_config(path, overrides=["train.epochs=many"])
    with pytest.raises(ValueError, match="section.key=value"):
        load_config(path, overrides=["train.lr"])
    with pytest.raises(ValueError, match="unknown key train.nope"):
        load_config(path, overrides=["train.nope=1"])


def test_save_read_round_trip_and_diff(tmp_path):
    cfg = load_config(CONFIGS[0])
    save_config(cfg, tmp_path / "run" / "config.json")
    assert read_saved_config(tmp_path / "run" / "config.json") == cfg
    assert not list((tmp_path / "run").glob("*.tmp"))
    other = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, lr=1.0), seed=99)
    diffs = diff_configs(cfg, other)
    assert diffs == [f"seed: {cfg.seed!r} != 99", f"train.lr: {cfg.train.lr!r} != 1.0"]
    assert diff_configs(cfg, other, ignore=("seed", "train.lr")) == []
    assert config_to_dict(cfg)["data"]["crop"] == list(cfg.data.crop)
    assert config_from_dict(config_to_dict(cfg)) == cfg


def test_model_config_builds_the_real_raftconfig():
    from evloc_jax.models import RAFTConfig

    cfg = load_config(Path(CONFIGS[0]).parent / "synthetic_tiny.toml")
    rc = model_config(cfg)
    assert isinstance(rc, RAFTConfig)
    assert rc.image_size == cfg.data.crop and rc.iters == cfg.train.iters
    assert (rc.feature_dim, rc.corr_levels, rc.oam) == (32, 2, False)
    assert model_config(Config()) == RAFTConfig()  # the defaults agree


def test_model_config_builds_raftconfig_lazily(monkeypatch):
    """With a stand-in evloc_jax.models (the real one may not be merged yet)."""

    @dataclasses.dataclass(frozen=True)
    class RAFTConfig:
        event_channels: int = 2
        feature_dim: int = 256
        hidden_dim: int = 128
        context_dim: int = 128
        corr_levels: int = 4
        corr_radius: int = 4
        dropout: float = 0.0
        oam: bool = False
        iters: int = 12
        image_size: tuple = (600, 960)

    fake = types.ModuleType("evloc_jax.models")
    fake.RAFTConfig = RAFTConfig
    monkeypatch.setitem(sys.modules, "evloc_jax.models", fake)
    cfg = config_from_dict({"data": {"crop": [32, 48]}, "model": {"feature_dim": 32, "oam": True},
                            "train": {"iters": 3}})
    rc = model_config(cfg)
    assert rc == RAFTConfig(feature_dim=32, oam=True, iters=3, image_size=(32, 48))

    @dataclasses.dataclass(frozen=True)
    class Narrow:
        event_channels: int = 2

    fake.RAFTConfig = Narrow
    assert model_config(Config()) == Narrow()
    with pytest.raises(ValueError, match="RAFTConfig has no field feature_dim"):
        model_config(cfg)


def test_sections_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        TrainConfig().lr = 1.0  # type: ignore[misc]
    assert DataConfig().representation == "tsts"
