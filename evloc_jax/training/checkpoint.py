"""Checkpoints with orbax: the latest ``keep`` steps and the best one by validation EPE.

Layout under ``directory``: ``latest/<step>/`` and ``best/<step>/``, each holding ``state``
(params, batch_stats, opt_state, step, rng; orbax's array format) and ``extra`` (JSON: the
resolved config, the input iterator's opaque state, the epoch and the best EPE so far).

Orbax writes a step to a temporary folder and renames it when complete, so an interrupted save
leaves the earlier steps intact and is never listed. A step that cannot be read (corrupt files)
is skipped with a ``CheckpointFallbackWarning`` naming it, and the previous step is restored.
A checkpoint written with another configuration is refused with the list of differences.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import jax
import orbax.checkpoint as ocp

from evloc_jax.options import differences, to_plain

# fields that may change between the run that wrote a checkpoint and the one resuming it
RESUMABLE_CHANGES = ("train.workdir", "train.log_every", "train.epochs")


class FreshModulesWarning(UserWarning):
    """Fine-tuning: some modules of the model are not in the checkpoint (kept as initialised)."""


class CheckpointFallbackWarning(UserWarning):
    """A checkpoint step could not be read; an older one was used."""


def _manager(path: Path, keep: int, best: bool) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep,
        create=True,
        cleanup_tmp_directories=True,  # leftovers of an interrupted save
        enable_async_checkpointing=False,
        best_fn=(lambda m: m["epe"]) if best else None,
        best_mode="min",
        keep_checkpoints_without_metrics=not best,
    )
    return ocp.CheckpointManager(path.resolve(), options=options, item_names=("state", "extra"))


class Checkpointer:
    """Latest and best checkpoints of one run directory.

    directory: the run's checkpoint folder; keep: how many latest steps stay on disk.
    """

    def __init__(self, directory: str | Path, keep: int = 3):
        self.directory = Path(directory)
        self.latest = _manager(self.directory / "latest", keep, best=False)
        self.best = _manager(self.directory / "best", 1, best=True)

    # ------------------------------------------------------------------ save
    def _save(self, manager, state, extra: dict, metrics=None) -> None:
        try:
            json.dumps(extra)
        except (TypeError, ValueError) as err:
            raise ValueError(f"checkpoint extra data (config, iterator state) is not JSON: {err}; "
                             "the data pipeline's state() must return plain values") from None
        step = int(jax.device_get(state.step))
        args = ocp.args.Composite(state=ocp.args.StandardSave(state.to_dict()),
                                  extra=ocp.args.JsonSave(extra))
        manager.save(step, args=args, metrics=metrics, force=True)
        manager.wait_until_finished()

    def save(self, state, *, config, data_state: dict | None = None, **info) -> None:
        """Save ``state`` as the newest step; ``info`` (JSON-able) goes into ``extra``."""
        extra = {"config": to_plain(config), "data_state": data_state, **info}
        self._save(self.latest, state, extra)

    def save_best(self, state, epe: float, *, config, data_state: dict | None = None, **info) -> None:
        """Save ``state`` as the best checkpoint (call when the validation EPE improved)."""
        extra = {"config": to_plain(config), "data_state": data_state, "epe": float(epe), **info}
        self._save(self.best, state, extra, metrics={"epe": float(epe)})

    def latest_step(self) -> int | None:
        return self.latest.latest_step()

    # --------------------------------------------------------------- restore
    def restore(self, state, *, config=None, which: str = "latest",
                allowed_changes: tuple[str, ...] = RESUMABLE_CHANGES):
        """Restore into the structure of ``state`` (a TrainState used as template).

        Returns (state, extra) of the newest readable step, or None when there is no checkpoint.
        With ``config``, a checkpoint written with a different configuration (beyond
        ``allowed_changes``) raises ValueError listing the differences.
        """
        manager = {"latest": self.latest, "best": self.best}[which]
        manager.reload()
        steps = sorted(manager.all_steps(), reverse=True)
        template = state.to_dict()
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
        for i, step in enumerate(steps):
            path = self.directory / which / str(step)
            try:
                restored = manager.restore(step, args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract), extra=ocp.args.JsonRestore()))
                tree = _same_structure(template, restored.state, path)
                extra = dict(restored.extra)
            except Exception as err:  # noqa: BLE001 (any read failure means: try the previous)
                older = f"falling back to step {steps[i + 1]}" if i + 1 < len(steps) else "no older step"
                warnings.warn(f"checkpoint {path} is unreadable ({type(err).__name__}: {err}); {older}",
                              CheckpointFallbackWarning, stacklevel=2)
                continue
            if config is not None:
                diffs = [d for d in differences(extra["config"], to_plain(config))
                         if d.split(":")[0] not in allowed_changes]
                if diffs:
                    raise ValueError(
                        f"checkpoint {path} was written with another configuration "
                        f"(saved != current): {'; '.join(diffs)}. Use the same config, or start "
                        "a new workdir (fine-tuning: set train.init_from instead)"
                    )
            return state.from_dict(tree), extra
        return None


def _same_structure(template, restored, path):
    """Put restored leaves into the template's tree structure (optax states are NamedTuples)."""
    leaves_t, treedef = jax.tree.flatten(template)
    leaves_r = jax.tree.leaves(restored)
    if len(leaves_t) != len(leaves_r):
        raise ValueError(f"{path}: {len(leaves_r)} arrays, the model state has {len(leaves_t)}")
    for a, b in zip(leaves_t, leaves_r):
        if a.shape != b.shape or a.dtype != b.dtype:
            raise ValueError(f"{path}: array {b.shape} {b.dtype} where the state has {a.shape} {a.dtype}")
    return jax.tree.unflatten(treedef, leaves_r)


def _merge_modules(want: dict, got: dict, where) -> tuple[dict, list[str]]:
    """``want``'s top-level modules filled from ``got``; modules that ``got`` lacks keep their
    values (returned by name). A module of ``got`` that ``want`` lacks, or any shape mismatch
    inside a shared module, is an error."""
    extra = sorted(set(got) - set(want))
    if extra:
        raise ValueError(f"{where}: the checkpoint has modules this model lacks ({', '.join(extra)}):"
                         " different [model] settings?")
    out, fresh = {}, []
    for name, value in want.items():
        if name in got:
            if jax.tree.structure(value) != jax.tree.structure(got[name]):
                raise ValueError(f"{where}: module {name} does not fit this model "
                                 "(different [model] settings?)")
            out[name] = _same_structure(value, got[name], f"{where} ({name})")
        else:
            out[name], fresh = value, fresh + [name]
    return out, fresh


def load_weights(path: str | Path, params, batch_stats):
    """Params and batch_stats of the best (else latest) checkpoint under ``path`` (fine-tuning).

    path: a run's ``checkpoints`` folder (its ``best``, else its ``latest``), or one of those two
    folders itself (its newest readable step: ``.../checkpoints/latest`` starts from where a run
    stopped rather than from its best validation), or a release-layout ``.pth`` file (the
    authors' or ``models.release.export``'s; float16 weights become float32).
    params, batch_stats: templates of the current model (fresh initialisation). Every module of
    the checkpoint must exist in the model with the same shapes; modules of the model that the
    checkpoint lacks (e.g. the OAM's ``offset_head`` when fine-tuning a plain RAFT with the OAM)
    keep their initialisation, with a ``FreshModulesWarning`` naming them.
    """
    path = Path(path)
    if path.suffix == ".pth":
        return _load_release_weights(path, params, batch_stats)
    folders = [path / "best", path / "latest"]
    if not any(f.is_dir() for f in folders):
        folders = [path]  # a best/ or latest/ folder itself
    for folder in folders:
        if not folder.is_dir():
            continue
        manager = _manager(folder, 1, best=False)
        for step in sorted(manager.all_steps(), reverse=True):
            try:
                restored = manager.restore(step, args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(), extra=ocp.args.JsonRestore()))
            except Exception as err:  # noqa: BLE001
                warnings.warn(f"checkpoint {folder / str(step)} is unreadable ({err}); trying older",
                              CheckpointFallbackWarning, stacklevel=2)
                continue
            return _fill_modules(params, batch_stats, restored.state["params"],
                                 restored.state["batch_stats"], folder / str(step), path,
                                 "the checkpoint", stacklevel=3)
    raise FileNotFoundError(f"train.init_from = {path}: no readable checkpoint under {path}/best, "
                            f"{path}/latest or {path} itself")


def _load_release_weights(path: Path, params, batch_stats):
    """``load_weights`` from a release ``.pth``: its network (inferred from the file) must have
    this model's shapes, module by module; modules it lacks keep their initialisation."""
    from evloc_jax.models import release  # noqa: PLC0415 (lazy: the reader is only needed here)

    if not path.is_file():
        raise FileNotFoundError(f"train.init_from = {path}: no such .pth file")
    _, variables = release.load(path)
    return _fill_modules(params, batch_stats, variables["params"], variables.get("batch_stats"),
                         path, path, "the .pth", stacklevel=4)


def _fill_modules(params, batch_stats, got_params, got_stats, where, init_from, source: str, *,
                  stacklevel: int):
    """``load_weights``' merge: the model's params and batch_stats filled module by module from
    the restored ones (``where`` names them in errors); at least one module must be shared, and
    the modules the model keeps fresh are named in a ``FreshModulesWarning`` (``stacklevel``:
    pointing at ``load_weights``' caller)."""
    new_params, fresh = _merge_modules(dict(params), dict(got_params), where)
    if len(fresh) == len(new_params):
        raise ValueError(f"{where}: no module of {source} is in this model")
    new_stats, _ = _merge_modules(dict(batch_stats or {}), dict(got_stats or {}), where)
    if fresh:
        warnings.warn(f"train.init_from = {init_from}: modules {', '.join(fresh)} are not in "
                      f"{source} and keep their fresh initialisation", FreshModulesWarning,
                      stacklevel=stacklevel)
    return new_params, new_stats
