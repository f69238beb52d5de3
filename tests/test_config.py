import dataclasses
import json
from pathlib import Path

import pytest

from evloc_jax.config import (
    Config,
    config_from_dict,
    config_to_dict,
    diff_configs,
    load_config,
    read_saved_config,
    save_config,
)
from evloc_jax.data.config import DataConfig
from evloc_jax.models.config import RAFTConfig
from evloc_jax.training.config import TrainConfig

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.toml"))


def write(tmp_path, text, name="exp.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_defaults_follow_the_method():
    cfg = Config()
    assert cfg.data.crop == (600, 960) and cfg.data.window_us == 100_000
    assert cfg.data.max_rot_deg == 5.0 and cfg.data.max_trans == 0.5 and cfg.data.max_z == 0.1
    assert cfg.data.train_cameras == ("left", "right") and cfg.data.batch_size == 2
    assert (cfg.train.lr, cfg.train.weight_decay, cfg.train.eps) == (4e-5, 1e-4, 1e-8)
    assert (cfg.train.iters, cfg.localize.iters, cfg.train.gamma) == (12, 24, 0.8)
    assert (cfg.train.warmup, cfg.train.clip_norm, cfg.train.oam_gradient) == (0.05, 1.0, "stop")
    assert (cfg.localize.max_reproj_error, cfg.localize.passes, cfg.localize.edge_align) == (12.0, 1, False)
    assert cfg.model == RAFTConfig(2, 256, 128, 128, 4, 4, 12, 0.0, False, (600, 960), 0.1,
                                   "release", False, "batch", (64, 96, 128))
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
    ('[data]\nrepresentation = "events"\n', "data.representation = 'events'"),
    ('[train]\noam_gradient = "maybe"\n', "train.oam_gradient"),
    ('[data]\ntrain_cameras = ["middle"]\n', "train_cameras"),
    ("seed = true\n", "seed must be an integer"),
    ("[data]\nsmall_offset_p = 0.5\n", "unknown key data.small_offset_p"),
    ("[localize]\npasses = 0\n", "localize.passes = 0 must be >= 1"),
    ("[edge_align]\npx = []\n", "edge_align.px = [] must be a non-empty list"),
    ('[eval]\nmetric = "l2"\n', "eval.metric = 'l2'"),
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
                                       "data.representation=voxel", "data.crop=[16, 24]"])
    assert cfg.train.lr == 1e-4 and cfg.seed == 7 and cfg.data.root == "/x"
    assert cfg.data.representation == "voxel" and cfg.data.crop == (16, 24)
    assert cfg.model.event_channels == 10 and cfg.model.image_size == (16, 24)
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


def test_the_model_section_is_the_network_config_with_derived_fields():
    from evloc_jax.models import RAFTConfig

    cfg = load_config(Path(CONFIGS[0]).parent / "synthetic_tiny.toml")
    assert isinstance(cfg.model, RAFTConfig)
    assert cfg.model.image_size == cfg.data.crop and cfg.model.iters == cfg.train.iters
    assert (cfg.model.feature_dim, cfg.model.corr_levels, cfg.model.oam) == (32, 2, False)
    assert Config().model == RAFTConfig()  # the defaults agree
    voxel = config_from_dict({"data": {"representation": "voxel", "crop": [32, 48]},
                              "train": {"iters": 3}})
    assert (voxel.model.event_channels, voxel.model.image_size, voxel.model.iters) == (10, (32, 48), 3)
    grey = config_from_dict({"data": {"representation": "grayscale"}})
    assert grey.model.event_channels == 1


@pytest.mark.parametrize("model,needle", [
    ({"event_channels": 10}, "model.event_channels = 10 but it is derived"),
    ({"image_size": [64, 64]}, "model.image_size = [64, 64] but it is derived"),
    ({"iters": 5}, "model.iters = 5 but it is derived"),
    ({"context_norm": "group"}, "context_norm must be 'batch' or 'instance'"),
])
def test_derived_and_bad_model_fields_name_the_key(tmp_path, model, needle):
    text = "[model]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in model.items())
    path = write(tmp_path, text)
    with pytest.raises(ValueError) as err:
        load_config(path)
    assert needle in str(err.value) and str(path) in str(err.value)


def test_a_saved_config_with_its_derived_fields_reads_back(tmp_path):
    cfg = config_from_dict({"data": {"representation": "voxel"}})
    assert config_from_dict(json.loads(json.dumps(config_to_dict(cfg)))) == cfg


def test_replacing_the_data_out_of_step_with_the_model_is_refused():
    cfg = Config()
    with pytest.raises(ValueError, match="must follow the data"):
        dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, crop=(64, 64)))


def test_moved_keys_say_where_they_went(tmp_path):
    with pytest.raises(ValueError, match="eval.iters is now localize.iters"):
        load_config(write(tmp_path, "[eval]\niters = 12\n"))
    with pytest.raises(ValueError, match="eval.edge_cell is now edge_align.cell"):
        load_config(write(tmp_path, "[eval]\nedge_cell = 0.05\n"))
    with pytest.raises(ValueError, match="eval.passes is now localize.passes"):
        load_config(write(tmp_path, ""), overrides=["eval.passes=2"])


def test_every_default_is_written_once():
    """The defaults that two sections share come from one place."""
    from evloc_jax.geometry import depth
    from evloc_jax.pose.pnp import PnPOptions

    cfg = Config()
    assert (cfg.data.occlusion_kernel, cfg.data.occlusion_threshold, cfg.data.max_depth) == (
        depth.OCCLUSION_KERNEL, depth.OCCLUSION_THRESHOLD, depth.MAX_DEPTH)
    assert cfg.localize.max_reproj_error == PnPOptions().max_reproj_error
    assert cfg.localize.pnp == PnPOptions()


@pytest.mark.parametrize("data,needle", [
    ({"val_sequence": "a", "train_sequences": ["a"]}, "also a training sequence"),
    ({"val_sequence": "t", "test_sequence": "t"}, "val_on_test"),
    ({"val_sequence": "v", "val_share": 0.1}, "both set"),
    ({"val_share": 1.0}, r"data.val_share = 1.0 must lie in \[0, 1\)"),
])
def test_validation_is_apart_from_test_and_training(data, needle):
    with pytest.raises(ValueError, match=needle):
        config_from_dict({"data": data})
    if "test_sequence" in data:  # selecting on the test set only when asked for explicitly
        cfg = config_from_dict({"data": {**data, "val_on_test": True}})
        assert cfg.data.val_sequence == cfg.data.test_sequence


def test_every_config_validates_apart_from_its_test_sequence():
    for path in CONFIGS:
        d = load_config(path).data
        assert d.has_validation, path.name
        assert d.val_sequence != d.test_sequence and not d.val_on_test, path.name


def test_sections_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        TrainConfig().lr = 1.0  # type: ignore[misc]
    assert DataConfig().representation == "tsts"


def test_shipped_experiments_load_by_name_from_anywhere(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no configs/ folder here: the packaged files are found by name
    assert load_config("synthetic_tiny").data.crop == (32, 48)
    assert load_config("configs/m3ed_falcon_indoor_voxel.toml").model.event_channels == 10
    with pytest.raises(FileNotFoundError, match="the shipped experiments: .*synthetic_small"):
        load_config("synthetic_typo")


@pytest.mark.slow
def test_the_wheel_ships_the_configs_and_the_demo_checkpoint(tmp_path):
    """What the README promises after `pip install`: every experiment file and the shipped
    checkpoint with its config are inside the built wheel."""
    import subprocess
    import sys
    import zipfile

    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q",
                    "-w", str(tmp_path), str(root)], check=True, timeout=600)
    names = set(zipfile.ZipFile(next(tmp_path.glob("evloc_jax-*.whl"))).namelist())
    expected = {f"evloc_jax/configs/{p.name}" for p in CONFIGS}
    expected |= {"evloc_jax/assets/demo_small.pth", "evloc_jax/assets/demo_small.toml"}
    assert len(CONFIGS) >= 10 and expected <= names, sorted(expected - names)
