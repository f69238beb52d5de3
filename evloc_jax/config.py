"""Experiment configuration: one TOML file -> frozen dataclasses.

A file has a top-level ``seed`` and the sections ``[data]``, ``[model]``, ``[train]``, ``[eval]``;
every key is optional (defaults follow docs/method.md and the authors' release). An unknown key or a
value of the wrong type raises one ``ValueError`` naming the key and the file. Lists become tuples
so that a config is hashable and can be a static argument of ``jax.jit``.

    cfg = load_config("configs/m3ed_falcon_indoor_tsts.toml", overrides=["train.lr=1e-4"])
    model_cfg = model_config(cfg)          # the models' RAFTConfig, built lazily
    save_config(cfg, workdir / "config.json"); diff_configs(cfg, other) -> ["train.lr: ..."]

Units: metres, degrees only where the name says ``_deg``, microseconds (``window_us``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# channels of each event representation (method.md §3); "grayscale" is the conventional-camera baseline
REPRESENTATION_CHANNELS = {"tsts": 2, "ts": 2, "silc": 2, "voxel": 10, "count": 2, "grayscale": 1}


@dataclass(frozen=True)
class DataConfig:
    """Which sequences, how samples are built (method.md §1-7)."""

    dataset: str = "m3ed"  # "m3ed" | "mvsec"; synthetic sequences use the m3ed layout
    root: str = "data"  # folder holding <seq>_data.h5, <seq>_pose_gt.h5, <seq>_global.pcd
    train_sequences: tuple[str, ...] = ()
    train_cameras: tuple[str, ...] = ("left", "right")
    test_sequence: str = ""
    test_camera: str = "left"
    # CSV id,tx,ty,tz,rx,ry,rz (method.md §5); a missing file is generated once from perturbation_seed
    test_perturbations: str = ""
    perturbation_seed: int = 0
    max_rot_deg: float = 5.0
    max_trans: float = 0.5  # metres
    max_z: float = 0.1  # metres, limit of |tz|
    # training only, an extension (method.md §5 is uniform in the box): this share of the training
    # perturbations is scaled by one U(0, 1) factor, so offsets near zero are seen (0 = the method)
    small_offset_p: float = 0.0
    # training only, an extension (method.md §6 drops them): also supervise the flow of the initial-view
    # pixels whose point projects outside the true image (geometry/flow_target.py)
    target_out_of_view: bool = False
    margin: int = 70  # pose indices skipped at each end of a sequence
    window_us: int = 100_000
    crop: tuple[int, int] = (600, 960)  # (H, W) pixels
    local_map_x: tuple[float, float] = (-1.0, 10.0)  # metres, LiDAR frame
    local_map_y: tuple[float, float] = (-5.0, 5.0)
    max_depth: float = 10.0  # metres; depth input = depth / max_depth
    occlusion_kernel: int = 5
    occlusion_threshold: float = 3.0
    representation: str = "tsts"
    augment: bool = True
    mirror_p: float = 0.5
    rotate_deg: float = 5.0
    cache_dir: str = ""  # "" = no cache
    batch_size: int = 2
    num_workers: int = 0
    shuffle_seed: int = 0


@dataclass(frozen=True)
class ModelConfig:
    """Mirrors the models' RAFTConfig (method.md §8); the image size comes from ``data.crop``."""

    event_channels: int = 2
    feature_dim: int = 256
    hidden_dim: int = 128
    context_dim: int = 128
    corr_levels: int = 4
    corr_radius: int = 4
    dropout: float = 0.0
    oam: bool = False
    oam_dropout: float = 0.1
    oam_warp: str = "release"  # "release" | "exact" feature warp in the OAM
    remat: bool = False  # rematerialise update iterations (less memory, more compute)
    context_norm: str = "batch"  # "batch" (release) | "instance" (no batch statistics)
    encoder_widths: tuple[int, int, int] = (64, 96, 128)  # encoder stages at 1/2, 1/4, 1/8 (RAFT's)
    confidence: bool = False  # the confidence head (an extension; models/confidence.py)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation (method.md §9). ``weight_decay`` is the paper's 1e-4 (the release uses 5e-5)."""

    lr: float = 4e-5
    weight_decay: float = 1e-4
    eps: float = 1e-8
    epochs: int = 100
    schedule: str = "onecycle"  # "onecycle" | "constant"
    warmup: float = 0.05  # one-cycle pct_start
    clip_norm: float = 1.0
    iters: int = 12
    gamma: float = 0.8
    oam_gradient: str = "stop"  # "stop" (release) | "through"
    # > 0 (an extension, not in the paper): add this times the size of the pose error the flow
    # error implies (training/pose_loss.py; 1 unit = 0.1 m or 1 degree) to the flow loss
    pose_loss_weight: float = 0.0
    # > 0: the pose loss fits only the pixels whose flow error is below this many pixels (as
    # RANSAC keeps its inliers); 0: every supervised pixel
    pose_loss_inlier_px: float = 0.0
    # with model.confidence: the head's loss (binary cross-entropy of "end-point error below
    # confidence_px" over the depth pixels; unsupervised pixels count as not accurate) is added
    # with confidence_weight
    confidence_weight: float = 1.0
    confidence_px: float = 3.0
    # in (0, 1): label instead the pixels below their sample's error quantile (a ranking within
    # each sample); 0: the absolute confidence_px
    confidence_quantile: float = 0.0
    # true: train only the confidence head (the flow network is frozen: a read-out of a trained one)
    freeze_flow: bool = False
    workdir: str = "runs/default"
    keep: int = 3  # latest checkpoints kept
    val_every: int = 1  # epochs between validations
    log_every: int = 50  # steps between metric lines
    init_from: str = ""  # fine-tuning: a run's checkpoints/ (best, else latest) or its latest/


@dataclass(frozen=True)
class EvalConfig:
    iters: int = 24
    metric: str = "exact"  # "exact" | "reference" (method.md §11)
    max_reproj_error: float = 12.0  # pixels
    # 1 = method.md §10 (one flow + PnP). n > 1 (an extension, not in the paper): re-project the map at
    # the estimate and run flow + PnP again, n - 1 more times (evaluate.py)
    passes: int = 1
    # 1 = method.md §10 (PnP on every depth pixel). < 1 (an extension, needs model.confidence): PnP only on
    # this share of each sample's depth pixels, those the confidence head trusts most
    confident_share: float = 1.0
    # (H, W) of the centred test crop, pixels; empty: data.crop. The network is fully convolutional
    # (without the OAM, whose FC fixes the size), so it can be tested on more of the image than it
    # was trained on: a wider view separates rotation from translation better (docs/results.md)
    crop: tuple[int, ...] = ()
    # false = method.md §10 (the PnP estimate is the result). true (an extension, not in the paper): the
    # estimate is then refined by aligning the map's edges (points of surface variation above
    # edge_variation, voxel edge_cell m) with the event pixels, Levenberg-Marquardt on a Tukey cost
    # whose cut-off shrinks over the stages edge_align_px (px), edge_align_steps steps each
    # (pose/edge_alignment.py, docs/evaluation.md)
    edge_align: bool = False
    edge_align_px: tuple[float, ...] = (8.0, 6.0, 4.0, 3.0)
    edge_align_steps: int = 5
    edge_variation: float = 0.04
    edge_cell: float = 0.06  # ~1.5-2 x the map's point spacing (3.5 cm in the synthetic maps)
    out_dir: str = "results"


@dataclass(frozen=True)
class Config:
    seed: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


SECTIONS = {"data": DataConfig, "model": ModelConfig, "train": TrainConfig, "eval": EvalConfig}
CHOICES = {
    "data.dataset": ("m3ed", "mvsec"),
    "data.test_camera": ("left", "right"),
    "data.representation": tuple(REPRESENTATION_CHANNELS),
    "model.oam_warp": ("release", "exact"),
    "train.schedule": ("onecycle", "constant"),
    "train.oam_gradient": ("stop", "through"),
    "eval.metric": ("exact", "reference"),
}


def _coerce(value: Any, tp: Any, key: str, source: str) -> Any:
    """Check ``value`` against the annotation ``tp``; return it with lists turned into tuples."""

    def bad(expected: str) -> ValueError:
        return ValueError(f"{source}: {key} must be {expected}, got {value!r}")

    if tp is bool:
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad("an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad("a number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise bad("a string")
        return value
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise bad("a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]", source) for i, v in enumerate(value))
        if len(value) != len(args):
            raise bad(f"a list of {len(args)} values")
        return tuple(_coerce(v, a, f"{key}[{i}]", source) for i, (v, a) in enumerate(zip(value, args)))
    raise TypeError(f"unsupported annotation {tp} for {key}")  # a bug in this file, not bad input


def _build_section(cls: type, values: dict, section: str, source: str):
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in values.items():
        if key not in known:
            raise ValueError(
                f"{source}: unknown key {section}.{key}; known keys of [{section}]: "
                f"{', '.join(sorted(known))}"
            )
        kwargs[key] = _coerce(value, hints[key], f"{section}.{key}", source)
    return cls(**kwargs)


def _is_crop(crop) -> bool:
    """(H, W): two positive multiples of 8 pixels (the network's 1/8 grid)."""
    return len(crop) == 2 and all(v > 0 and v % 8 == 0 for v in crop)


def _validate(cfg: Config, source: str) -> None:
    for key, allowed in CHOICES.items():
        section, name = key.split(".")
        value = getattr(getattr(cfg, section), name)
        if value not in allowed:
            raise ValueError(f"{source}: {key} = {value!r}; choose one of {', '.join(allowed)}")
    for cam in cfg.data.train_cameras:
        if cam not in ("left", "right"):
            raise ValueError(f"{source}: data.train_cameras holds {cam!r}; use 'left' and/or 'right'")
    channels = REPRESENTATION_CHANNELS[cfg.data.representation]
    if cfg.model.event_channels != channels:
        raise ValueError(
            f"{source}: model.event_channels = {cfg.model.event_channels} but representation "
            f"{cfg.data.representation!r} has {channels} channels; set model.event_channels = {channels}"
        )
    if not _is_crop(cfg.data.crop):
        raise ValueError(f"{source}: data.crop = {list(cfg.data.crop)} must be positive multiples of 8")
    if cfg.eval.crop:
        if not _is_crop(cfg.eval.crop):
            raise ValueError(f"{source}: eval.crop = {list(cfg.eval.crop)} must be [] (data.crop) "
                             "or two positive multiples of 8, [H, W]")
        if cfg.model.oam and tuple(cfg.eval.crop) != tuple(cfg.data.crop):
            raise ValueError(f"{source}: eval.crop = {list(cfg.eval.crop)} differs from data.crop "
                             f"= {list(cfg.data.crop)}, but the OAM's FC layer fixes the input size; "
                             "drop eval.crop or turn model.oam off")
    positive = {"train.lr": cfg.train.lr, "train.epochs": cfg.train.epochs,
                "train.iters": cfg.train.iters, "eval.iters": cfg.eval.iters, "eval.passes": cfg.eval.passes,
                "data.batch_size": cfg.data.batch_size, "train.keep": cfg.train.keep,
                "train.val_every": cfg.train.val_every, "train.log_every": cfg.train.log_every}
    for key, value in positive.items():
        if value <= 0:
            raise ValueError(f"{source}: {key} = {value} must be > 0")
    if not 0.0 <= cfg.data.small_offset_p <= 1.0:
        raise ValueError(f"{source}: data.small_offset_p = {cfg.data.small_offset_p} must lie in "
                         "[0, 1] (the share of training perturbations scaled towards zero)")
    if cfg.train.pose_loss_weight < 0.0:
        raise ValueError(f"{source}: train.pose_loss_weight = {cfg.train.pose_loss_weight} must be "
                         ">= 0 (0 turns the pose loss off)")
    if cfg.train.pose_loss_inlier_px < 0.0:
        raise ValueError(f"{source}: train.pose_loss_inlier_px = {cfg.train.pose_loss_inlier_px} "
                         "must be >= 0 pixels (0 fits every supervised pixel)")
    if cfg.train.pose_loss_weight > 0.0 and cfg.model.oam:
        raise ValueError(f"{source}: train.pose_loss_weight > 0 is not supported with model.oam = "
                         "true (the OAM's targets change per iteration); set one of them off")
    if not 0.0 < cfg.train.warmup < 1.0:
        raise ValueError(f"{source}: train.warmup = {cfg.train.warmup} must lie in (0, 1)")
    if not cfg.eval.edge_align_px or any(p <= 0 for p in cfg.eval.edge_align_px):
        raise ValueError(f"{source}: eval.edge_align_px = {list(cfg.eval.edge_align_px)} must be a "
                         "non-empty list of cut-offs > 0 pixels, coarse to fine (e.g. [8, 6, 4, 3])")
    if cfg.eval.edge_align_steps < 1 or cfg.eval.edge_cell <= 0.0:
        raise ValueError(f"{source}: eval.edge_align_steps must be >= 1 and eval.edge_cell > 0 m, "
                         f"got {cfg.eval.edge_align_steps} and {cfg.eval.edge_cell}")
    if not 0.0 < cfg.eval.edge_variation < 1.0 / 3.0:
        raise ValueError(f"{source}: eval.edge_variation = {cfg.eval.edge_variation} must lie in "
                         "(0, 1/3) (a surface variation; 0.04 picks creases in a 1 cm-noise map)")
    if not 0.0 < cfg.eval.confident_share <= 1.0:
        raise ValueError(f"{source}: eval.confident_share = {cfg.eval.confident_share} must lie in "
                         "(0, 1] (1 = every depth pixel goes to PnP, method.md §10)")
    if cfg.eval.confident_share < 1.0 and not cfg.model.confidence:
        raise ValueError(f"{source}: eval.confident_share = {cfg.eval.confident_share} needs the "
                         "confidence head: set model.confidence = true (and weights that have it)")
    if cfg.train.freeze_flow and not cfg.model.confidence:
        raise ValueError(f"{source}: train.freeze_flow = true trains only the confidence head; set "
                         "model.confidence = true")
    if not 0.0 <= cfg.train.confidence_quantile < 1.0:
        raise ValueError(f"{source}: train.confidence_quantile = {cfg.train.confidence_quantile} "
                         "must lie in [0, 1) (0 = the absolute train.confidence_px)")
    if cfg.train.confidence_weight < 0.0 or cfg.train.confidence_px <= 0.0:
        raise ValueError(f"{source}: train.confidence_weight must be >= 0 and train.confidence_px "
                         f"> 0 pixels, got {cfg.train.confidence_weight} and {cfg.train.confidence_px}")


def config_from_dict(raw: dict, source: str = "<dict>") -> Config:
    """Build a Config from nested plain values (as read from TOML or JSON)."""
    kwargs: dict[str, Any] = {}
    for key, value in raw.items():
        if key == "seed":
            kwargs["seed"] = _coerce(value, int, "seed", source)
        elif key in SECTIONS:
            if not isinstance(value, dict):
                raise ValueError(f"{source}: [{key}] must be a table (section)")
            kwargs[key] = _build_section(SECTIONS[key], value, key, source)
        else:
            raise ValueError(
                f"{source}: unknown key {key}; top level holds seed, [data], [model], [train], [eval]"
            )
    cfg = Config(**kwargs)
    _validate(cfg, source)
    return cfg


def _apply_override(raw: dict, override: str) -> None:
    """``"train.lr=1e-4"``: the right-hand side is parsed as a TOML value (strings quoted or bare)."""
    if "=" not in override:
        raise ValueError(f"override {override!r} must look like section.key=value")
    path, text = (s.strip() for s in override.split("=", 1))
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        value = text  # a bare word such as representation=voxel
    parts = path.split(".")
    if len(parts) == 1 and parts[0] == "seed":
        raw["seed"] = value
    elif len(parts) == 2 and parts[0] in SECTIONS:
        raw.setdefault(parts[0], {})[parts[1]] = value
    else:
        raise ValueError(f"override {override!r}: key must be seed or <data|model|train|eval>.<name>")


def load_config(path: str | os.PathLike, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Read a TOML experiment file, apply ``section.key=value`` overrides, validate."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file {path} does not exist")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML: {err}") from None
    for override in overrides:
        _apply_override(raw, override)
    source = str(path) if not overrides else f"{path} (with overrides {list(overrides)})"
    return config_from_dict(raw, source)


def config_to_dict(cfg: Config) -> dict:
    """Nested plain dict (tuples as lists): JSON- and TOML-friendly."""

    def plain(x):
        if isinstance(x, (tuple, list)):
            return [plain(v) for v in x]
        if isinstance(x, dict):
            return {k: plain(v) for k, v in x.items()}
        return x

    return plain(dataclasses.asdict(cfg))


def save_config(cfg: Config, path: str | os.PathLike) -> None:
    """Write the resolved config as JSON (temp file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(config_to_dict(cfg), f, indent=2, sort_keys=True)
    os.replace(tmp, path)


def read_saved_config(path: str | os.PathLike) -> Config:
    """Read a config written by ``save_config``."""
    path = Path(path)
    return config_from_dict(json.loads(path.read_text()), str(path))


def diff_configs(a: Config, b: Config, ignore: tuple[str, ...] = ()) -> list[str]:
    """Lines ``"section.key: a_value != b_value"`` for every field that differs."""
    da, db = config_to_dict(a), config_to_dict(b)
    out = []
    for key in sorted(set(da) | set(db)):
        va, vb = da.get(key), db.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            for sub in sorted(set(va) | set(vb)):
                name = f"{key}.{sub}"
                if name not in ignore and va.get(sub) != vb.get(sub):
                    out.append(f"{name}: {va.get(sub)!r} != {vb.get(sub)!r}")
        elif key not in ignore and va != vb:
            out.append(f"{key}: {va!r} != {vb!r}")
    return out


def model_config(cfg: Config):
    """The models' ``RAFTConfig`` for this experiment (imports evloc_jax.models lazily).

    ``image_size`` is ``data.crop`` and ``iters`` is ``train.iters``, where RAFTConfig has those
    fields. A [model] value that RAFTConfig cannot take raises ValueError.
    """
    from evloc_jax.models import RAFTConfig  # noqa: PLC0415 (lazy on purpose)

    accepted = {f.name for f in dataclasses.fields(RAFTConfig)}
    values = dataclasses.asdict(cfg.model)
    derived = {"image_size": tuple(cfg.data.crop), "iters": cfg.train.iters}
    kwargs = {}
    for key, value in values.items():
        if key in accepted:
            kwargs[key] = value
        elif value != getattr(ModelConfig(), key):
            raise ValueError(f"model.{key} = {value!r} is set but RAFTConfig has no field {key}")
    for key, value in derived.items():
        if key in accepted:
            kwargs[key] = value
    return RAFTConfig(**kwargs)


def evaluation_config(cfg: Config) -> Config:
    """``cfg`` as the pose evaluation uses it: ``data.crop`` replaced by ``eval.crop`` when set."""
    if not cfg.eval.crop or tuple(cfg.eval.crop) == tuple(cfg.data.crop):
        return cfg
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, crop=tuple(cfg.eval.crop)))


__all__ = [
    "Config", "DataConfig", "ModelConfig", "TrainConfig", "EvalConfig", "REPRESENTATION_CHANNELS",
    "load_config", "config_from_dict", "config_to_dict", "save_config", "read_saved_config",
    "diff_configs", "model_config", "evaluation_config",
]
