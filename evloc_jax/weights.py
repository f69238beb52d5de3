"""Network weights for evaluation: an orbax training checkpoint or a release ``.pth``.

``load_model(ckpt, cfg)`` returns ``(model, variables)`` for either kind:

- a ``.pth`` file (the authors' PyTorch release, or ``models.release.export``): read with
  ``models.release.load``; the network configuration comes from the file itself;
- an orbax checkpoint folder written by ``training.checkpoint.Checkpointer``: the run folder
  (``<workdir>``, holding ``checkpoints/``), its ``checkpoints`` folder, or any folder holding
  ``best/`` or ``latest/``. The best step is used when there is one, else the newest
  (``training.checkpoint.load_weights``); naming ``checkpoints/latest`` (or ``best``) itself
  uses that folder's newest step (where a run stopped). The network configuration is ``cfg``'s, or the one the
  checkpoint was written with (``checkpoint_config``).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

from evloc_jax.errors import MissingInputError


def checkpoint_root(path) -> Path:
    """The folder holding ``best/`` and/or ``latest/`` for a run folder or checkpoint folder, or
    a ``best/`` or ``latest/`` folder itself (one that holds numbered steps)."""
    path = Path(path)
    if path.name in ("best", "latest") and _steps(path):
        return path
    for candidate in (path, path / "checkpoints"):
        if (candidate / "best").is_dir() or (candidate / "latest").is_dir():
            return candidate
    raise FileNotFoundError(
        f"checkpoint {path}: no best/ or latest/ folder in it or in {path / 'checkpoints'}; give a "
        "training run folder, its checkpoints/ folder (or checkpoints/latest), or a release .pth "
        "file")


def _steps(folder: Path) -> list[Path]:
    if not folder.is_dir():
        return []
    steps = [p for p in folder.iterdir() if p.is_dir() and p.name.isdigit()]
    return sorted(steps, key=lambda p: int(p.name), reverse=True)


def checkpoint_config(path):
    """The ``evloc_jax.config.Config`` an orbax checkpoint was written with.

    Reads the ``extra`` item (JSON) of the best, else the newest, step under ``path`` (see
    ``checkpoint_root``). Raises FileNotFoundError when there is no step, ValueError when the step
    holds no configuration.
    """
    import orbax.checkpoint as ocp

    from evloc_jax.config import config_from_dict

    root = checkpoint_root(path)
    folders = [root] if root.name in ("best", "latest") and _steps(root) else \
        [root / "best", root / "latest"]
    for folder in folders:
        for step_dir in _steps(folder):
            try:
                extra = ocp.Checkpointer(ocp.JsonCheckpointHandler()).restore(step_dir / "extra")
            except Exception:  # noqa: BLE001 - an unreadable step: try the next one
                continue
            if not isinstance(extra, dict) or "config" not in extra:
                raise ValueError(f"checkpoint {step_dir}: its extra item holds no 'config'; pass "
                                 "--config with the experiment file it was trained with")
            return config_from_dict(extra["config"], f"{step_dir}/extra")
    raise FileNotFoundError(f"checkpoint {root}: no readable step under best/ or latest/")


class LoadedModel(NamedTuple):
    """A network ready to run: ``model`` (EventDepthRAFT), ``variables`` ({"params",
    "batch_stats"}) and ``source``, where the weights came from (the ``.pth`` file, or the
    checkpoint step folder that was read, e.g. ``runs/x/checkpoints/best/5370``): what an
    evaluation table and summary name."""

    model: object
    variables: dict
    source: str


def load_model(ckpt, cfg=None):
    """``(model, variables)`` of a release ``.pth`` or an orbax checkpoint; see ``load_model_info``."""
    loaded = load_model_info(ckpt, cfg)
    return loaded.model, loaded.variables


def load_model_info(ckpt, cfg=None) -> LoadedModel:
    """The network of a release ``.pth`` or an orbax checkpoint (module docstring).

    Args:
        ckpt: path of a ``.pth`` file or of a checkpoint folder.
        cfg: an ``evloc_jax.config.Config``; for orbax it fixes the network (default: the
            checkpoint's own config); a ``.pth`` fixes the network's sizes itself, and ``cfg``'s
            [model] must agree with them (else ValueError naming the fields) and completes what
            shapes cannot say (lookup radius, OAM warp, remat). A checkpoint that does not fit the
            configured network, or lacks a module of it, raises ValueError naming the arrays; a
            damaged newest step is passed over with a warning that names the step used.
    """
    path = Path(ckpt)
    if not path.exists():
        raise MissingInputError(f"checkpoint {path} does not exist: give a training run folder, "
                                "its checkpoints/ folder or a .pth file")
    if path.is_file():
        from evloc_jax.models import release

        # the state_dict fixes every size but the lookup radius (and the OAM's input size)
        sd = release.read_state_dict(path)
        if cfg is None:
            config = release.infer_config(sd)
        else:
            config = _agree(release.infer_config(sd, image_size=tuple(cfg.data.crop),
                                                 corr_radius=int(cfg.model.corr_radius)),
                            cfg.model, path)
        model, variables = release.state_dict_to_variables(sd, config, source=str(path))
        return LoadedModel(model, variables, str(path))

    from evloc_jax.models import EventDepthRAFT
    from evloc_jax.models.raft import variable_shapes
    from evloc_jax.training.checkpoint import load_weights_info

    root = checkpoint_root(path)
    if cfg is None:
        cfg = checkpoint_config(root)
    model = EventDepthRAFT(cfg.model)
    # shapes only: nothing initialised, the checkpoint supplies the values
    abstract = variable_shapes(model)
    info = load_weights_info(root, abstract["params"], abstract.get("batch_stats", {}),
                             allow_fresh=False)
    variables = {"params": info.params}
    if info.batch_stats:
        variables["batch_stats"] = info.batch_stats
    return LoadedModel(model, variables, str(info.path))


# the network settings that a .pth's shapes fix
SHAPE_FIELDS = ("event_channels", "feature_dim", "hidden_dim", "context_dim", "corr_levels", "oam",
                "context_norm", "encoder_widths")


def _agree(inferred, configured, path):
    """``configured`` (a RAFTConfig) with the sizes of a .pth, after checking that they agree."""
    import dataclasses

    wrong = [f"model.{k} = {getattr(configured, k)!r} but the file has {getattr(inferred, k)!r}"
             for k in SHAPE_FIELDS if getattr(configured, k) != getattr(inferred, k)]
    if wrong:
        raise ValueError(f"checkpoint {path} does not fit the configured network: "
                         f"{'; '.join(wrong)}; use the config it was trained with (the .toml "
                         "beside it) or change [model] to match")
    return dataclasses.replace(configured, **{k: getattr(inferred, k) for k in SHAPE_FIELDS})


def config_beside(ckpt) -> Path | None:
    """The TOML beside a checkpoint file with the same stem (``model.pth`` -> ``model.toml``,
    what ``export`` writes with a ``.pth``), or None when ``ckpt`` is not a file or has none."""
    path = Path(ckpt)
    toml = path.with_suffix(".toml")
    return toml if path.is_file() and toml.is_file() else None


def resolve_config(ckpt, config_path=None, overrides=()):
    """The experiment config for a checkpoint: ``config_path`` when given; else the one an orbax
    checkpoint was written with; else, for a ``.pth``, the TOML beside it with the same stem
    (``model.pth`` -> ``model.toml``) when there is one, or the defaults."""
    from evloc_jax.config import Config, config_to_dict, load_config, with_overrides

    path = Path(ckpt)
    config_path = config_path or config_beside(path)
    if config_path:
        return load_config(config_path, overrides=list(overrides))
    cfg = checkpoint_config(path) if path.is_dir() else Config()
    if overrides:
        cfg = with_overrides(config_to_dict(cfg), list(overrides), str(ckpt))
    return cfg
