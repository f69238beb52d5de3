"""Checkpoints with orbax: the latest ``keep`` steps and the best one by validation EPE.

Layout under ``directory``: ``latest/<step>/`` and ``best/<step>/``, each holding ``state``
(params, batch_stats, opt_state, step, rng; orbax's array format) and ``extra`` (JSON: the
resolved config, the input iterator's opaque state, the epoch and the best EPE so far; a best
step also its ``epe``). Steps set aside are kept under ``damaged/`` and ``replaced/``
(``<latest|best>-<step>``), never deleted.

What cannot strand a run (docs/training.md, "Resume"):

- a step is written by orbax under a temporary name and renamed when complete; a save that
  fails or is interrupted removes its temporary folder (a kill leaves it, and the next
  ``Checkpointer`` on the folder removes it), so a numbered step folder is always complete;
  old steps are renamed out of the way before they are deleted;
- ``resume`` takes the newest readable step of ``latest/`` and ``best/`` together (a best step
  holds everything a latest one does), moves every damaged step it meets to ``damaged/`` (so
  a retrained step can be saved again under its number) and says which step it used; a damaged
  best step is written again from the same step of ``latest/`` when that one is readable;
- the configuration is compared (``extra``, JSON) before any array is read, and the arrays'
  names and shapes (orbax's metadata) before their values: a checkpoint of another model is
  refused with the differences named, never mistaken for a damaged one;
- a full disk during a save is one ``WriteError`` line, with the half-written step removed.

Several processes (``jax.distributed``): one process writes and reads, alone (the training loop
uses process 0, ``parallel.on_primary``, and sends what it read to the others). Its orbax
checkpointers then sync with no other process, and a state replicated over the processes' devices
is saved from its host copy (numpy arrays: the same values, read back like any step), so every
rule above holds unchanged. With one process nothing of this applies.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import time
import warnings
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
import orbax.checkpoint as ocp

from evloc_jax.errors import ConfigMismatchError, MissingInputError, WriteError, is_disk_full
from evloc_jax.options import differences, to_plain

log = logging.getLogger(__name__)

# fields that may change between the run that wrote a checkpoint and the one resuming it
# what a resumed run may change: bookkeeping, and the sections that only evaluation reads (a
# name ending in "." is a whole section)
RESUMABLE_CHANGES = ("train.workdir", "train.log_every", "train.epochs", "localize.", "edge_align.",
                     "eval.")


def _allowed(key: str, allowed_changes) -> bool:
    return any(key == a or (a.endswith(".") and key.startswith(a)) for a in allowed_changes)
TMP_SUFFIX = ".orbax-checkpoint-tmp"  # orbax's name for a step being written
DELETING = ".deleting-"  # prefix of an old step being removed
FOLDERS = ("latest", "best")


class FreshModulesWarning(UserWarning):
    """Fine-tuning: some modules of the model are not in the checkpoint (kept as initialised)."""


class CheckpointFallbackWarning(UserWarning):
    """A checkpoint step could not be read; another one was used (the message names both)."""


class ArchitectureMismatchError(ConfigMismatchError):
    """The checkpoint's arrays do not fit the model (names and shapes listed)."""


class ResumePoint(NamedTuple):
    """Where ``Checkpointer.resume`` continues: the restored ``state`` and ``extra``, its
    ``step`` and step folder ``path``, the damaged steps set aside (``skipped``: one line each)
    and the best validation EPE so far (``best_epe``; inf when none is kept)."""

    state: object
    extra: dict
    step: int
    path: Path
    skipped: tuple[str, ...]
    best_epe: float


class LoadedWeights(NamedTuple):
    """What ``load_weights_info`` read: ``params``, ``batch_stats``, the step folder (or the
    ``.pth`` file) they came from (``path``), its ``step`` (None for a ``.pth``) and the
    unreadable steps passed over on the way (``skipped``: one line each)."""

    params: dict
    batch_stats: dict
    path: Path
    step: int | None
    skipped: tuple[str, ...]


class _Damaged(Exception):
    """A step that cannot be read (corrupt or missing files)."""


def _alone():
    """Orbax options for a save or read by this process alone when there are several (None with
    one process: orbax's defaults)."""
    if jax.process_count() == 1:
        return None
    me = jax.process_index()
    return ocp.options.MultiprocessingOptions(primary_host=me, active_processes={me})


def _composite_checkpointer() -> ocp.Checkpointer:
    """Orbax's checkpointer of a step folder (``state`` and ``extra`` items)."""
    mp = _alone()
    if mp is None:
        return ocp.Checkpointer(ocp.CompositeCheckpointHandler())
    handler = ocp.CompositeCheckpointHandler(
        state=ocp.StandardCheckpointHandler(multiprocessing_options=mp),
        extra=ocp.JsonCheckpointHandler(multiprocessing_options=mp),
        composite_options=ocp.CompositeOptions(multiprocessing_options=mp))
    return ocp.Checkpointer(handler, multiprocessing_options=mp)


def _host_copy(tree):
    """With several processes, the state's arrays as this process's numpy copies (orbax saves
    no array from one process that spans another's devices); with one, ``tree`` itself."""
    if jax.process_count() == 1:
        return tree

    def copy(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            if not x.is_fully_replicated:
                raise ValueError(f"a checkpoint array of shape {x.shape} is split over the "
                                 f"processes ({x.sharding}); only a replicated state is saved")
            x = x.addressable_data(0)
        return np.asarray(x)

    return jax.tree.map(copy, tree)


def _steps(folder: Path) -> list[int]:
    """Numbered step folders of ``folder``, newest first (temporary ones are not listed)."""
    if not folder.is_dir():
        return []
    return sorted((int(p.name) for p in folder.iterdir() if p.is_dir() and p.name.isdigit()),
                  reverse=True)


def _leaf_name(path) -> str:
    parts = []
    for k in path:
        for attr in ("key", "name", "idx"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
        else:
            parts.append(str(k))
    return ".".join(parts)


def _describe(leaf) -> str:
    return f"{tuple(leaf.shape)} {leaf.dtype}"


def read_extra(step_dir: Path) -> dict:
    """The JSON ``extra`` item of a step folder (``_Damaged`` when it cannot be read)."""
    try:
        mp = _alone()
        reader = ocp.Checkpointer(ocp.JsonCheckpointHandler()) if mp is None else ocp.Checkpointer(
            ocp.JsonCheckpointHandler(multiprocessing_options=mp), multiprocessing_options=mp)
        extra = reader.restore(Path(step_dir).absolute() / "extra")
    except Exception as err:  # noqa: BLE001 - any read failure: a damaged step
        raise _Damaged(f"its extra item cannot be read: {type(err).__name__}: {err}") from None
    if not isinstance(extra, dict):
        raise _Damaged("its extra item is not a JSON object")
    return dict(extra)


def _check_arrays(step_dir: Path, template) -> None:
    """Compare the saved arrays' names, shapes and dtypes (orbax metadata, no values read) with
    ``template``: ``_Damaged`` when the metadata is unreadable, ArchitectureMismatchError when it
    differs."""
    try:
        mp = _alone()
        reader = ocp.StandardCheckpointer() if mp is None else \
            ocp.StandardCheckpointer(multiprocessing_options=mp)
        meta = reader.metadata(Path(step_dir).absolute() / "state")
        meta = getattr(meta, "item_metadata", meta)
        saved = {_leaf_name(p): leaf for p, leaf in jax.tree_util.tree_flatten_with_path(meta)[0]}
    except Exception as err:  # noqa: BLE001
        raise _Damaged(f"its array metadata cannot be read: {type(err).__name__}: {err}") from None
    if not saved or not all(hasattr(v, "shape") and hasattr(v, "dtype") for v in saved.values()):
        raise _Damaged("its array metadata is missing or unreadable")
    want = {_leaf_name(p): leaf for p, leaf in jax.tree_util.tree_flatten_with_path(template)[0]}
    diffs = [f"{k} missing from the checkpoint" for k in sorted(set(want) - set(saved))]
    diffs += [f"{k} not in the model" for k in sorted(set(saved) - set(want))]
    diffs += [f"{k}: checkpoint {_describe(saved[k])}, model {_describe(want[k])}"
              for k in sorted(set(want) & set(saved))
              if tuple(saved[k].shape) != tuple(want[k].shape) or saved[k].dtype != want[k].dtype]
    if diffs:  # the parameters first: what the [model] settings shape
        diffs.sort(key=lambda d: (not d.startswith("params."), d.startswith("opt_state.")))
        more = f" (and {len(diffs) - 4} more)" if len(diffs) > 4 else ""
        raise ArchitectureMismatchError(
            f"checkpoint {step_dir} does not fit this model: {'; '.join(diffs[:4])}{more}. Use the "
            "[model] settings it was trained with, or another workdir")


def check_config(saved_raw: dict, config, where, allowed_changes=RESUMABLE_CHANGES) -> None:
    """ConfigMismatchError naming every key (beyond ``allowed_changes``) where ``config``
    differs from the saved configuration ``saved_raw`` (a plain dict) read from ``where``."""
    diffs = [d for d in differences(saved_raw, to_plain(config))
             if not _allowed(d.split(":")[0], allowed_changes)]
    if diffs:
        raise ConfigMismatchError(
            f"{where} was written with another configuration (saved != current): "
            f"{'; '.join(diffs)}. Use the same config, or start a new workdir (fine-tuning: set "
            "train.init_from instead)")


class Checkpointer:
    """Latest and best checkpoints of one run directory.

    directory: the run's checkpoint folder; keep: how many latest steps stay on disk.
    Opening it removes what an interrupted save or deletion left (temporary folders only).
    """

    def __init__(self, directory: str | os.PathLike, keep: int = 3, *, clean: bool = True):
        self.directory = Path(directory)
        self.keep = max(1, int(keep))
        if clean:  # False: only look (a check that may refuse must change nothing)
            self.remove_leftovers()

    # ---------------------------------------------------------------- layout
    def folder(self, which: str) -> Path:
        if which not in FOLDERS:
            raise ValueError(f"which must be one of {FOLDERS}, got {which!r}")
        return self.directory / which

    def steps(self, which: str = "latest") -> list[int]:
        """Step numbers in ``latest/`` or ``best/``, newest first."""
        return _steps(self.folder(which))

    def latest_step(self) -> int | None:
        steps = self.steps("latest")
        return steps[0] if steps else None

    def has_steps(self) -> bool:
        return any(self.steps(w) for w in FOLDERS)

    def remove_leftovers(self) -> list[Path]:
        """Delete temporary folders of interrupted saves and deletions; returns them."""
        gone = []
        for which in FOLDERS:
            folder = self.folder(which)
            if not folder.is_dir():
                continue
            for p in folder.iterdir():
                if TMP_SUFFIX in p.name or p.name.startswith(DELETING):
                    shutil.rmtree(p, ignore_errors=True)
                    gone.append(p)
        return gone

    def set_aside(self, step_dir: Path, kind: str) -> Path:
        """Move a step folder to ``<directory>/<kind>/<latest|best>-<step>[-n]``; returns it."""
        dest_dir = self.directory / kind
        dest_dir.mkdir(parents=True, exist_ok=True)
        base = f"{step_dir.parent.name}-{step_dir.name}"
        dest, n = dest_dir / base, 1
        while dest.exists():
            n += 1
            dest = dest_dir / f"{base}-{n}"
        os.replace(step_dir, dest)
        return dest

    def _delete(self, step_dir: Path) -> None:
        """Remove an old step: renamed out of the listing first, so a kill during the removal
        leaves a leftover (removed when the folder is next opened), never a half step."""
        gone = step_dir.with_name(DELETING + step_dir.name)
        os.replace(step_dir, gone)
        shutil.rmtree(gone, ignore_errors=True)

    # ------------------------------------------------------------------ save
    def _save(self, which: str, state, extra: dict) -> Path:
        try:
            json.dumps(extra)
        except (TypeError, ValueError) as err:
            raise ValueError(f"checkpoint extra data (config, iterator state) is not JSON: {err}; "
                             "the data pipeline's state() must return plain values") from None
        step = int(jax.device_get(state.step))
        folder = self.folder(which)
        final = folder / str(step)
        try:
            folder.mkdir(parents=True, exist_ok=True)
            if final.exists():  # a step of an earlier attempt at this step: kept, not overwritten
                self.set_aside(final, "replaced")
        except OSError as err:
            raise WriteError(f"cannot write checkpoints in {folder}: {err.strerror or err}",
                             err.errno) from None
        args = ocp.args.Composite(state=ocp.args.StandardSave(_host_copy(state.to_dict())),
                                  extra=ocp.args.JsonSave(extra))
        try:
            _composite_checkpointer().save(final.absolute(), args=args)
        except BaseException as err:
            self._remove_partial(final)
            if isinstance(err, Exception) and (is_disk_full(err) or isinstance(err, OSError)):
                newest = [s for s in self.steps(which) if s != step]
                left = f"{folder}/{newest[0]}" if newest else "none"
                reason = "No space left on device" if is_disk_full(err) else str(err)
                raise WriteError(
                    f"saving checkpoint {final} failed: {reason}; the half-written step was "
                    f"removed (newest complete step there: {left}): free space and continue "
                    "with --resume", getattr(err, "errno", None)) from None
            raise
        # retention: the newest ``keep`` latest steps, the one best step
        keep = self.keep if which == "latest" else 1
        for old in [s for s in self.steps(which) if s != step][keep - 1:]:
            self._delete(folder / str(old))
        return final

    def _remove_partial(self, final: Path) -> None:
        """Remove the temporary folder of a failed save. Writes of the other item may still be
        finishing in orbax's threads (one item failed, the others go on): remove until it stays
        gone for a moment."""
        quiet = 0
        for _ in range(60):
            partial = list(final.parent.glob(final.name + TMP_SUFFIX + "*"))
            for p in partial:
                shutil.rmtree(p, ignore_errors=True)
            quiet = 0 if partial else quiet + 1
            if quiet >= 3:
                break
            time.sleep(0.05)
        if final.exists() and not (final / "commit_success.txt").exists() and not \
                (final / "_CHECKPOINT_METADATA").exists():
            shutil.rmtree(final, ignore_errors=True)

    def save(self, state, *, config, data_state: dict | None = None, **info) -> Path:
        """Save ``state`` as the newest step; ``info`` (JSON-able) goes into ``extra``.
        Returns the step folder."""
        extra = {"config": to_plain(config), "data_state": data_state, **info}
        return self._save("latest", state, extra)

    def save_best(self, state, epe: float, *, config, data_state: dict | None = None,
                  **info) -> Path:
        """Save ``state`` as the best checkpoint (call when the validation EPE improved); the
        previous best step is removed once this one is complete. Returns the step folder."""
        extra = {"config": to_plain(config), "data_state": data_state, "epe": float(epe),
                 **info}
        return self._save("best", state, extra)

    # --------------------------------------------------------------- restore
    def _read(self, step_dir: Path, template, config=None,
              allowed_changes: tuple[str, ...] = RESUMABLE_CHANGES):
        """(tree, extra) of one step; _Damaged, ConfigMismatchError, ArchitectureMismatchError."""
        extra = read_extra(step_dir)
        if config is not None:
            if not isinstance(extra.get("config"), dict):
                raise _Damaged("its extra item holds no configuration")
            check_config(extra["config"], config, f"checkpoint {step_dir}", allowed_changes)
        _check_arrays(step_dir, template)
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
        try:
            restored = _composite_checkpointer().restore(
                step_dir.absolute(), args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
            tree = _same_structure(template, restored.state, step_dir)
        except ArchitectureMismatchError:
            raise
        except Exception as err:  # noqa: BLE001 - any read failure means a damaged step
            raise _Damaged(f"its arrays cannot be read: {type(err).__name__}: {err}") from None
        return tree, extra

    def restore(self, state, *, config=None, which: str = "latest",
                allowed_changes: tuple[str, ...] = RESUMABLE_CHANGES):
        """Restore into the structure of ``state`` (a TrainState used as template), read-only.

        Returns (state, extra) of the newest readable step of ``which``, or None when there is
        none; an unreadable step is passed over with a ``CheckpointFallbackWarning`` naming it and
        the step used. With ``config``, a checkpoint written with a different configuration
        (beyond ``allowed_changes``) raises ConfigMismatchError listing the differences; arrays
        that do not fit ``state`` raise ArchitectureMismatchError. (``resume`` is the training
        loop's: it also looks in ``best/`` and sets damaged steps aside.)
        """
        steps = self.steps(which)
        template = state.to_dict()
        for i, step in enumerate(steps):
            path = self.folder(which) / str(step)
            try:
                tree, extra = self._read(path, template, config, allowed_changes)
            except _Damaged as err:
                older = f"falling back to step {steps[i + 1]}" if i + 1 < len(steps) else "no older step"
                warnings.warn(f"checkpoint {path} is unreadable ({err}); {older}",
                              CheckpointFallbackWarning, stacklevel=2)
                continue
            return state.from_dict(tree), extra
        return None

    def resume(self, state, *, config, allowed_changes: tuple[str, ...] = RESUMABLE_CHANGES
               ) -> ResumePoint | None:
        """The step a resumed run continues from: the newest readable one of ``latest/`` and
        ``best/`` (at equal steps, latest). Damaged steps met on the way are moved to
        ``damaged/`` (each named in a ``CheckpointFallbackWarning``); a damaged newest best step
        is written again from ``latest/`` when that step is readable there, else the best EPE
        falls back to the surviving best step's. None when no step is readable.
        Raises ConfigMismatchError / ArchitectureMismatchError (nothing is moved then)."""
        template = state.to_dict()
        candidates = sorted(((s, w) for w in FOLDERS for s in self.steps(w)),
                            key=lambda c: (-c[0], FOLDERS.index(c[1])))
        skipped, found = [], None
        for step, which in candidates:
            path = self.folder(which) / str(step)
            try:
                found = (step, path, *self._read(path, template, config, allowed_changes))
                break
            except _Damaged as err:
                skipped.append(self._note_damaged(path, err))
        if found is None:
            return None
        step, path, tree, extra = found
        best_epe = extra.get("best_epe")
        best_epe = math.inf if best_epe is None else float(best_epe)
        best_epe = self._check_best(template, step, tree, extra, best_epe, skipped, state)
        if skipped:
            warnings.warn(f"checkpoints {self.directory}: resuming from {path} (step {step}); "
                          f"{len(skipped)} damaged step(s) set aside", CheckpointFallbackWarning,
                          stacklevel=2)
        return ResumePoint(state.from_dict(tree), extra, step, path, tuple(skipped), best_epe)

    def _note_damaged(self, path: Path, err) -> str:
        dest = self.set_aside(path, "damaged")
        line = f"checkpoint {path} is damaged ({err}); moved to {dest}"
        warnings.warn(line, CheckpointFallbackWarning, stacklevel=3)
        return line

    def _check_best(self, template, step, tree, extra, best_epe, skipped, state) -> float:
        """Resume's look at ``best/``: its newest step must be readable, else it is set aside and
        written again from ``latest/`` at the same step when that one is readable; returns the
        best EPE the resumed run compares against (that of the best step kept, inf for none)."""
        damaged, survivor = None, None
        for b in self.steps("best"):
            path = self.folder("best") / str(b)
            try:
                self._read(path, template)
                survivor = (b, path)
                break
            except _Damaged as err:
                skipped.append(self._note_damaged(path, err))
                damaged = b if damaged is None else damaged
        if damaged is None or damaged > step:
            return best_epe  # best/ is sound, or its lost step is one the resumed run redoes
        source = (tree, extra) if damaged == step else None
        if source is None and (self.folder("latest") / str(damaged)).is_dir():
            try:
                source = self._read(self.folder("latest") / str(damaged), template)
            except _Damaged:
                source = None
        if source is not None and math.isfinite(best_epe):
            src_tree, src_extra = source
            info = {k: v for k, v in src_extra.items() if k not in ("config", "data_state", "epe")}
            path = self.save_best(state.from_dict(src_tree), best_epe,
                                  config=src_extra["config"],
                                  data_state=src_extra.get("data_state"), **info)
            warnings.warn(f"best checkpoint of step {damaged} written again as {path} from "
                          f"the same step of latest/", CheckpointFallbackWarning, stacklevel=3)
            return best_epe
        if survivor is not None:
            epe = read_extra(survivor[1]).get("epe")
            warnings.warn(f"the best checkpoint (step {damaged}) is damaged and no other copy of "
                          f"that step is left; best/ falls back to {survivor[1]} until a "
                          "validation improves on it", CheckpointFallbackWarning, stacklevel=3)
            return math.inf if epe is None else float(epe)
        warnings.warn(f"the best checkpoint (step {damaged}) is damaged and no other copy of that "
                      "step is left; best/ holds no step until the next validation",
                      CheckpointFallbackWarning, stacklevel=3)
        return math.inf


def _same_structure(template, restored, path):
    """Put restored leaves into the template's tree structure (optax states are NamedTuples)."""
    leaves_t, treedef = jax.tree.flatten(template)
    leaves_r = jax.tree.leaves(restored)
    if len(leaves_t) != len(leaves_r):
        raise ArchitectureMismatchError(f"checkpoint {path}: {len(leaves_r)} arrays, the model "
                                        f"state has {len(leaves_t)}")
    named = jax.tree_util.tree_flatten_with_path(template)[0]
    for (name, a), b in zip(named, leaves_r):
        if a.shape != b.shape or a.dtype != b.dtype:
            raise ArchitectureMismatchError(
                f"checkpoint {path}: array {_leaf_name(name)} is {b.shape} {b.dtype} where the "
                f"model has {a.shape} {a.dtype} (different [model] settings?)")
    return jax.tree.unflatten(treedef, leaves_r)


def _merge_modules(want: dict, got: dict, where) -> tuple[dict, list[str]]:
    """``want``'s top-level modules filled from ``got``; modules that ``got`` lacks keep their
    values (returned by name). A module of ``got`` that ``want`` lacks, or any shape mismatch
    inside a shared module, is an error."""
    extra = sorted(set(got) - set(want))
    if extra:
        raise ArchitectureMismatchError(
            f"{where}: the checkpoint has modules this model lacks ({', '.join(extra)}): "
            "different [model] settings?")
    out, fresh = {}, []
    for name, value in want.items():
        if name in got:
            if jax.tree.structure(value) != jax.tree.structure(got[name]):
                raise ArchitectureMismatchError(f"{where}: module {name} does not fit this model "
                                                "(different [model] settings?)")
            out[name] = _same_structure(value, got[name], f"{where} ({name})")
        else:
            out[name], fresh = value, fresh + [name]
    return out, fresh


def load_weights(path: str | os.PathLike, params, batch_stats, *, allow_fresh: bool = True):
    """Params and batch_stats of the best (else latest) checkpoint under ``path`` (fine-tuning).

    The same as ``load_weights_info(...)[:2]``; see there. When a step was passed over, a
    ``CheckpointFallbackWarning`` names it and the step used.
    """
    info = load_weights_info(path, params, batch_stats, allow_fresh=allow_fresh, stacklevel=3)
    return info.params, info.batch_stats


def load_weights_info(path: str | os.PathLike, params, batch_stats, *, allow_fresh: bool = True,
                      stacklevel: int = 2) -> LoadedWeights:
    """``LoadedWeights(params, batch_stats, path, step, skipped)`` of the best (else latest)
    checkpoint under ``path``: the step folder it used and its step say where the weights came
    from (an evaluation table or summary names them).

    path: a run's ``checkpoints`` folder (its ``best``, else its ``latest``), or one of those two
    folders itself (its newest readable step: ``.../checkpoints/latest`` starts from where a run
    stopped rather than from its best validation), or a release-layout ``.pth`` file (the
    authors' or ``models.release.export``'s; float16 weights become float32).
    params, batch_stats: templates of the current model (fresh initialisation or shapes). Every
    module of the checkpoint must exist in the model with the same shapes (else
    ArchitectureMismatchError naming the array); modules of the model that the checkpoint lacks
    (e.g. the OAM's ``offset_head`` when fine-tuning a plain RAFT with the OAM) keep their
    initialisation with a ``FreshModulesWarning`` naming them, or, with ``allow_fresh=False``
    (evaluation), are an ArchitectureMismatchError. An unreadable step is passed over: a
    ``CheckpointFallbackWarning`` names it and the step used instead.
    """
    path = Path(path)
    if path.suffix == ".pth":
        return _load_release_weights(path, params, batch_stats, allow_fresh, stacklevel + 1)
    folders = [path / "best", path / "latest"]
    if not any(f.is_dir() for f in folders):
        folders = [path]  # a best/ or latest/ folder itself
    skipped = []
    for folder in folders:
        for step in _steps(folder):
            step_dir = folder / str(step)
            try:
                restored = _composite_checkpointer().restore(
                    step_dir.absolute(), args=ocp.args.Composite(state=ocp.args.StandardRestore()))
                got = restored.state
                got_params, got_stats = got["params"], got.get("batch_stats")
            except Exception as err:  # noqa: BLE001 - unreadable: try the next step
                skipped.append(f"checkpoint {step_dir} is unreadable ({type(err).__name__}: {err})")
                continue
            new_params, new_stats = _fill_modules(params, batch_stats, got_params, got_stats,
                                                  step_dir, path, "the checkpoint", allow_fresh,
                                                  stacklevel=stacklevel + 1)
            if skipped:
                warnings.warn(f"{'; '.join(skipped)}; using {step_dir} (step {step})",
                              CheckpointFallbackWarning, stacklevel=stacklevel + 1)
            log.info("weights from %s (step %d)", step_dir, step)
            return LoadedWeights(new_params, new_stats, step_dir, step, tuple(skipped))
    detail = f" ({'; '.join(skipped)})" if skipped else ""
    raise MissingInputError(f"train.init_from = {path}: no readable checkpoint under {path}/best, "
                            f"{path}/latest or {path} itself{detail}")


def _load_release_weights(path: Path, params, batch_stats, allow_fresh: bool, stacklevel: int):
    """``load_weights`` from a release ``.pth``: its network (inferred from the file) must have
    this model's shapes, module by module; modules it lacks keep their initialisation."""
    from evloc_jax.models import release  # noqa: PLC0415 (lazy: the reader is only needed here)

    if not path.is_file():
        raise MissingInputError(f"train.init_from = {path}: no such .pth file")
    _, variables = release.load(path)
    p, s = _fill_modules(params, batch_stats, variables["params"], variables.get("batch_stats"),
                         path, path, "the .pth", allow_fresh, stacklevel=stacklevel + 1)
    return LoadedWeights(p, s, path, None, ())


def _fill_modules(params, batch_stats, got_params, got_stats, where, init_from, source: str,
                  allow_fresh: bool = True, *, stacklevel: int):
    """``load_weights``' merge: the model's params and batch_stats filled module by module from
    the restored ones (``where`` names them in errors); at least one module must be shared, and
    the modules the model keeps fresh are named in a ``FreshModulesWarning`` (``stacklevel``:
    pointing at ``load_weights``' caller), or refused when not ``allow_fresh``."""
    new_params, fresh = _merge_modules(dict(params), dict(got_params), where)
    if len(fresh) == len(new_params):
        raise ArchitectureMismatchError(f"{where}: no module of {source} is in this model")
    new_stats, _ = _merge_modules(dict(batch_stats or {}), dict(got_stats or {}), where)
    if fresh and not allow_fresh:
        raise ArchitectureMismatchError(
            f"{where}: modules {', '.join(fresh)} of this model are not in {source}; use the "
            "[model] settings it was trained with")
    if fresh:
        warnings.warn(f"train.init_from = {init_from}: modules {', '.join(fresh)} are not in "
                      f"{source} and keep their fresh initialisation", FreshModulesWarning,
                      stacklevel=stacklevel)
    return new_params, new_stats
