"""Experiment configuration: one TOML file -> one frozen ``Config`` of the modules' own sections.

    seed = 0
    [data]        data.config.DataConfig           which sequences, how samples are built
    [model]       models.config.RAFTConfig         the network
    [train]       training.config.TrainConfig      optimisation and the run folder
    [localize]    pose.localize.LocalizeOptions    the pipeline: iterations, PnP, passes, alignment
    [edge_align]  pose.edge_alignment.EdgeAlignment  the edge alignment's settings
    [eval]        evaluation.config.EvalConfig     the metric, where reports go
    [track]       tracking.config.TrackConfig      following a flight: motion model, gate, search

Each section is the option type of the module it configures, with its defaults written once
there. Three [model] fields are derived, not set: ``event_channels`` (from
``data.representation``), ``image_size`` (``data.crop``) and ``iters`` (``train.iters``). An
unknown key, a wrong type or a bad value raises one ``ValueError`` naming the key and the file;
``--set section.key=value`` overrides any field. Units: metres, degrees where the name says
``_deg``, microseconds (``window_us``), pixels.

    cfg = load_config("configs/m3ed_falcon_indoor_tsts.toml", overrides=["train.lr=1e-4"])
    save_config(cfg, workdir / "config.json"); diff_configs(cfg, other) -> ["train.lr: ..."]
"""

from __future__ import annotations

import dataclasses
import json
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from evloc_jax import options
from evloc_jax.data.config import DataConfig
from evloc_jax.evaluation.config import EvalConfig
from evloc_jax.models.config import RAFTConfig
from evloc_jax.pose.edge_alignment import EdgeAlignment
from evloc_jax.pose.localize import LocalizeOptions
from evloc_jax.tracking.config import TrackConfig
from evloc_jax.training.config import TrainConfig


@dataclass(frozen=True)
class Config:
    seed: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    model: RAFTConfig = field(default_factory=lambda: _model({}, DataConfig(), TrainConfig()))
    train: TrainConfig = field(default_factory=TrainConfig)
    localize: LocalizeOptions = field(default_factory=LocalizeOptions)
    edge_align: EdgeAlignment = field(default_factory=EdgeAlignment)
    eval: EvalConfig = field(default_factory=EvalConfig)
    track: TrackConfig = field(default_factory=TrackConfig)

    def __post_init__(self):
        # dataclasses.replace(cfg, data=...) must not leave the network out of step with the data
        derived = _derived_model_fields(self.data, self.train)
        stale = {k: v for k, v in derived.items() if getattr(self.model, k) != v}
        if stale:
            raise ValueError(f"model.{', model.'.join(stale)} must follow the data and training "
                             f"settings ({stale}); build the config with with_overrides (or "
                             "replace the model section too)")


SECTIONS = {"data": DataConfig, "model": RAFTConfig, "train": TrainConfig,
            "localize": LocalizeOptions, "edge_align": EdgeAlignment, "eval": EvalConfig,
            "track": TrackConfig}
# keys of earlier layouts, with where the setting lives now (a clear error for an old file)
MOVED = {"eval.iters": "localize.iters", "eval.max_reproj_error": "localize.max_reproj_error",
         "eval.passes": "localize.passes", "eval.edge_align": "localize.edge_align",
         "eval.edge_align_px": "edge_align.px", "eval.edge_align_steps": "edge_align.steps",
         "eval.edge_variation": "edge_align.variation", "eval.edge_cell": "edge_align.cell"}


def _derived_model_fields(data: DataConfig, train: TrainConfig) -> dict:
    return {"event_channels": data.frame_channels, "image_size": tuple(data.crop),
            "iters": train.iters}


def _model(table: dict, data: DataConfig, train: TrainConfig, source: str = "<defaults>"):
    return options.from_table(RAFTConfig, table, section="model", source=source,
                              fixed=_derived_model_fields(data, train))


def _check_moved(raw: dict, source: str) -> None:
    for old, new in MOVED.items():
        section, key = old.split(".")
        if isinstance(raw.get(section), dict) and key in raw[section]:
            raise ValueError(f"{source}: {old} is now {new}; move it to [{new.split('.')[0]}]")


def _validate(cfg: Config, source: str) -> None:
    """The rules that span sections (each section checks its own values)."""
    if cfg.train.pose_loss_weight > 0.0 and cfg.model.oam:
        raise ValueError(f"{source}: train.pose_loss_weight > 0 is not supported with model.oam = "
                         "true (the OAM's targets change per iteration); set one of them off")


def config_from_dict(raw: dict, source: str = "<dict>") -> Config:
    """A Config from nested plain values (as read from TOML or JSON)."""
    unknown = [k for k in raw if k != "seed" and k not in SECTIONS]
    if unknown:
        raise ValueError(f"{source}: unknown key {unknown[0]}; the top level holds seed and the "
                         f"sections {', '.join(f'[{s}]' for s in SECTIONS)}")
    _check_moved(raw, source)
    seed = options.coerce(raw.get("seed", 0), int, "seed", source)
    parts = {name: options.from_table(cls, raw.get(name, {}), section=name, source=source)
             for name, cls in SECTIONS.items() if name != "model"}
    parts["model"] = _model(raw.get("model", {}), parts["data"], parts["train"], source)
    cfg = Config(seed=seed, **parts)
    _validate(cfg, source)
    return cfg


def apply_override(raw: dict, override: str) -> None:
    """``"train.lr=1e-4"`` into ``raw``: the right-hand side is a TOML value (strings quoted or
    bare words)."""
    if "=" not in override:
        raise ValueError(f"override {override!r} must look like section.key=value")
    path, text = (s.strip() for s in override.split("=", 1))
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        value = text  # a bare word such as representation=voxel
    parts = path.split(".")
    if parts == ["seed"]:
        raw["seed"] = value
    elif len(parts) == 2 and parts[0] in SECTIONS:
        raw.setdefault(parts[0], {})[parts[1]] = value
    elif path in MOVED:
        raise ValueError(f"override {override!r}: {path} is now {MOVED[path]}")
    else:
        raise ValueError(f"override {override!r}: the key must be seed or "
                         f"<{'|'.join(SECTIONS)}>.<name>")


# the experiment files shipped with the package (configs/ in a checkout links here)
PACKAGED = Path(__file__).resolve().parent / "configs"


def config_path(name: str | os.PathLike) -> Path:
    """``name`` when it is a file; else the packaged experiment file of that name (with or
    without ``.toml``, e.g. ``m3ed_falcon_indoor_tsts``); else FileNotFoundError."""
    path = Path(name)
    if path.is_file():
        return path
    packaged = PACKAGED / (path.name if path.suffix == ".toml" else f"{path.name}.toml")
    if path.parent == Path(".") or path.parent.name == "configs":
        if packaged.is_file():
            return packaged
    shipped = ", ".join(sorted(p.stem for p in PACKAGED.glob("*.toml")))
    raise FileNotFoundError(f"config file {path} does not exist (the shipped experiments: {shipped})")


def load_config(path: str | os.PathLike, overrides=()) -> Config:
    """Read a TOML experiment file (a path, or the name of a shipped one), apply
    ``section.key=value`` overrides, validate."""
    path = config_path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid TOML: {err}") from None
    return with_overrides(raw, overrides, str(path))


def with_overrides(raw: dict, overrides, source: str) -> Config:
    """A Config from plain values and ``section.key=value`` overrides."""
    for override in overrides:
        apply_override(raw, override)
    return config_from_dict(raw, f"{source} (with overrides {list(overrides)})" if overrides
                            else source)


def config_to_dict(cfg: Config) -> dict:
    """Nested plain dict (tuples as lists): JSON- and TOML-friendly; the derived [model] fields
    included (``config_from_dict`` accepts them back when they agree)."""
    return options.to_plain(cfg)


def save_config(cfg: Config, path: str | os.PathLike) -> Path:
    """Write the resolved config as JSON (a temporary file, then renamed)."""
    from evloc_jax.data.files import write_json

    write_json(path, config_to_dict(cfg), indent=2, sort_keys=True)
    return Path(path)


def read_saved_config(path: str | os.PathLike) -> Config:
    """Read a config written by ``save_config``."""
    path = Path(path)
    return config_from_dict(json.loads(path.read_text()), str(path))


def diff_configs(a: Config, b: Config, ignore: tuple[str, ...] = ()) -> list[str]:
    """Lines ``"section.key: a_value != b_value"`` for every field that differs."""
    return options.differences(config_to_dict(a), config_to_dict(b), ignore)


def field_count() -> int:
    """Settings a user can write: every section's fields less the derived [model] ones."""
    derived = len(_derived_model_fields(DataConfig(), TrainConfig()))
    return 1 + sum(len(dataclasses.fields(cls)) for cls in SECTIONS.values()) - derived


__all__ = ["Config", "SECTIONS", "load_config", "config_from_dict", "config_to_dict",
           "save_config", "read_saved_config", "diff_configs", "apply_override", "with_overrides"]
