"""The training loop: ``train_and_evaluate(config, workdir, model=..., train_iter=..., val_iter=...)``.

Model-agnostic: the model (a flax module with the EventDepthRAFT call contract) and the data are
arguments. ``train_iter`` is an endless iterator of batches (dicts of host arrays, see steps.py),
e.g. ``evloc_jax.data.pipeline.Loader``; its length per epoch is ``steps_per_epoch`` (default
``train_iter.steps_per_epoch``, else ``len(train_iter)``); if it has ``state() -> dict`` and
``restore(dict)`` its position is saved with each checkpoint and restored on resume (otherwise a
resumed run skips the batches already seen). ``val_iter`` is an
iterable of batches, or a callable returning one, walked once per validation.

Files under ``workdir``: ``config.json`` (the resolved config), ``metrics.jsonl`` (one JSON object
per line: ``{"step", "split": "train"|"val", ...}``), ``checkpoints/{latest,best}/<step>``.
Checkpoints are written at the end of every epoch, at validations and at the end.

Resume (docs/training.md): the workdir must hold a run (``config.json`` or checkpoints) whose
configuration equals this one but for ``RESUMABLE_CHANGES`` (else one error naming the keys,
before anything is written); it continues from the newest readable step of ``latest/`` and
``best/`` (``Checkpointer.resume``: damaged steps are set aside and named), drops the lines of
``metrics.jsonl`` after that step (they are computed again, identically) and ends with the same
parameters as an uninterrupted run. A run folder with no complete checkpoint yet starts again
from step 0.

A non-finite loss stops the run with ``TrainingDiverged`` naming the step; the state is not
updated by that step and the last good checkpoint stays the newest.

Several processes (``jax.distributed``; docs/training.md, "Several processes"): every process
calls this with its own share of each batch (``train_iter.process_share`` must be this process's,
e.g. ``Loader(..., process_index=, process_count=)``; an iterator without one is refused) and
``val_iter`` likewise. Process 0 alone reads and writes the run folder (the checks, the
checkpoints, ``metrics.jsonl``, ``config.json``) and shows the progress bar and the ``log`` line;
the starting state and what it read are sent to the others, and an error there stops every
process. With one process the loop is the single-process one, step for step.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import warnings
from pathlib import Path

import jax
import numpy as np

from evloc_jax.data import files
from evloc_jax.errors import MissingInputError, UserError
from evloc_jax.options import to_plain
from evloc_jax.training import parallel
from evloc_jax.training.checkpoint import (
    RESUMABLE_CHANGES,
    Checkpointer,
    CheckpointFallbackWarning,
    check_config,
    load_weights,
)
from evloc_jax.training.optim import learning_rate_schedule
from evloc_jax.training.state import create_train_state, seed_keys
from evloc_jax.training.steps import eval_step_fn, select_batch, train_step_fn


class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite at ``step``."""

    def __init__(self, step: int, last_checkpoint: int | None):
        self.step = step
        self.last_checkpoint = last_checkpoint
        super().__init__(f"non-finite loss at step {step}; stopped. Last good checkpoint: "
                         f"step {last_checkpoint}")


_logger = logging.getLogger(__name__)


def _log(path: Path, record: dict) -> None:
    files.append_line(path, json.dumps(record))


def _run_exists(workdir: Path, ckpt: Checkpointer | None = None) -> bool:
    ckpt = ckpt or Checkpointer(workdir / "checkpoints", clean=False)
    return (workdir / "config.json").is_file() or ckpt.has_steps()


def check_resumable(config, workdir) -> None:
    """Raise before anything is written when ``workdir`` cannot be resumed with ``config``: a
    missing folder or one with no run in it (MissingInputError), or a run whose ``config.json``
    differs beyond ``RESUMABLE_CHANGES`` (ConfigMismatchError naming the keys)."""
    workdir = Path(workdir)
    if not workdir.is_dir():
        raise MissingInputError(f"--resume: the run folder {workdir} does not exist; drop --resume "
                                "to start a run there, or name the folder of the run to continue")
    saved = workdir / "config.json"
    if not saved.is_file() and not Checkpointer(workdir / "checkpoints", clean=False).has_steps():
        raise MissingInputError(f"--resume: {workdir} holds no training run (no config.json, no "
                                "checkpoints/); drop --resume to start one there")
    if saved.is_file():
        try:
            raw = json.loads(saved.read_text())
        except ValueError as err:
            warnings.warn(f"{saved} is damaged ({err}); the checkpoints' own configuration is "
                          "compared instead", CheckpointFallbackWarning, stacklevel=3)
            return
        check_config(raw, config, f"the run {workdir} ({saved.name})", RESUMABLE_CHANGES)


def _truncate_log(path: Path, step: int) -> None:
    """Keep the records of ``step`` and before (those after it are computed again)."""
    if not path.exists():
        return
    records = files.read_jsonl(path)
    kept = [r for r in records if int(r.get("step", 0)) <= step]
    if len(kept) != len(records) or not path.read_bytes().endswith(b"\n"):
        files.write_text(path, "".join(json.dumps(r) + "\n" for r in kept))


def _to_host(metrics: dict) -> dict:
    return {k: float(v) for k, v in jax.device_get(metrics).items()}


@functools.lru_cache(maxsize=8)
def _compiled_steps(model, config, mesh):
    """Sharded train and eval steps, built once per (model, config, mesh)."""
    train_step = parallel.jit_sharded(train_step_fn(model, config), mesh)
    eval_step = parallel.jit_sharded(eval_step_fn(model, config), mesh, donate=False,
                                     returns_state=False)
    return train_step, eval_step


def evaluate(eval_step, state, val_iter, mesh) -> dict:
    """Metrics over a validation set, weighted by valid pixels (pixel-level EPE, F1, ...)."""
    batches = val_iter() if callable(val_iter) else val_iter
    totals, count, n = {}, 0.0, 0
    for batch in batches:
        m = _to_host(eval_step(state, parallel.shard_batch(select_batch(batch), mesh)))
        w = m.pop("valid")
        for k, v in m.items():
            totals[k] = totals.get(k, 0.0) + v * w
        count += w
        n += 1
    if n == 0:
        raise ValueError("the validation iterator yielded no batch")
    out = {k: v / max(count, 1.0) for k, v in totals.items()}
    out["valid"] = count
    return out


def train_and_evaluate(config, workdir, *, model, train_iter, val_iter=None, resume: bool = False,
                       steps_per_epoch: int | None = None, max_steps: int | None = None,
                       progress: bool = True, log=None):
    """Train ``model`` per ``config``; returns the final TrainState.

    workdir: run folder (created). resume: continue from ``workdir``'s newest readable checkpoint
    (module docstring; a workdir that holds a run is refused without it). max_steps: stop (with
    a checkpoint) after this global step, e.g. to split a run. ``train.init_from`` (when not
    resuming) loads params and batch_stats from another run's checkpoints and starts the
    optimiser afresh. log: called with one line saying where a resumed run continues (default:
    the ``logging`` module, level INFO).
    """
    from tqdm import tqdm  # noqa: PLC0415

    say = log or _logger.info
    workdir = Path(workdir)
    primary = parallel.is_primary()
    parallel.check_share(train_iter, "train_iter")

    def check():
        """Refuse a run folder that cannot be used, before anything is written; create it.
        Files are read and written by process 0 alone (``parallel.on_primary``)."""
        if resume:
            check_resumable(config, workdir)
        elif workdir.is_dir() and _run_exists(workdir):
            held_by = Checkpointer(workdir / "checkpoints", clean=False)
            held = f"checkpoints (step {held_by.latest_step()})" \
                if held_by.latest_step() is not None else "a run"
            raise UserError(f"{workdir} already holds {held}; resume it (--resume) or choose "
                            "another workdir")
        try:
            workdir.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise MissingInputError(f"cannot create the run folder {workdir}: "
                                    f"{err.strerror}") from None

    parallel.on_primary(check)
    if steps_per_epoch is None:
        steps_per_epoch = getattr(train_iter, "steps_per_epoch", None)
    if steps_per_epoch is None:
        try:
            steps_per_epoch = len(train_iter)
        except TypeError:
            raise ValueError("pass steps_per_epoch: train_iter has no len()") from None
    if steps_per_epoch <= 0:
        raise ValueError(f"steps_per_epoch = {steps_per_epoch} must be > 0 (empty training set?)")
    total = config.train.epochs * steps_per_epoch
    stop = total if max_steps is None else min(total, max_steps)

    keys = seed_keys(config.seed)
    mesh = parallel.make_mesh()
    state = create_train_state(model, config, keys["init"], steps_per_epoch=steps_per_epoch,
                               train_rng=keys["train"])
    ckpt = None
    log_path = workdir / "metrics.jsonl"

    def start():
        """The starting point (process 0): the state, kept here, and what every process needs."""
        nonlocal ckpt, state
        ckpt = Checkpointer(workdir / "checkpoints", keep=config.train.keep)
        best, data = math.inf, None
        point = ckpt.resume(state, config=config) if resume else None
        if point is not None:
            state, best = point.state, point.best_epe
            data = point.extra.get("data_state")
            say(f"resuming {workdir} from {point.path} (step {point.step})")
        else:
            if resume:
                warnings.warn(f"{workdir}: no complete checkpoint to resume from; starting again "
                              "from step 0", CheckpointFallbackWarning, stacklevel=4)
                say(f"resuming {workdir} from step 0 (no complete checkpoint)")
            if config.train.init_from:
                params, batch_stats = load_weights(config.train.init_from, state.params,
                                                   state.batch_stats)
                state = state.replace(params=params, batch_stats=batch_stats)
        if resume:
            _truncate_log(log_path, int(jax.device_get(state.step)))
        files.write_json(workdir / "config.json", to_plain(config), indent=2, sort_keys=True)
        return {"best_epe": None if math.isinf(best) else best, "data_state": data,
                "resumed": point is not None, "last_saved": ckpt.latest_step()}

    begin = parallel.on_primary(start)
    state = parallel.broadcast_tree(state)  # process 0's starting state on every process
    best_epe = math.inf if begin["best_epe"] is None else float(begin["best_epe"])
    if begin["resumed"]:
        if begin["data_state"] is not None and hasattr(train_iter, "restore"):
            train_iter.restore(begin["data_state"])
        elif not hasattr(train_iter, "restore"):
            for _ in range(int(jax.device_get(state.step))):
                next(train_iter)

    state = parallel.replicate(state, mesh)
    train_step, eval_step = _compiled_steps(model, config, mesh)
    lr_fn = learning_rate_schedule(config.train, steps_per_epoch)
    data_state = (lambda: train_iter.state()) if hasattr(train_iter, "state") else (lambda: None)
    last_saved = begin["last_saved"]

    def save(step):
        nonlocal last_saved

        def write():
            ckpt.save(state, config=config, data_state=data_state(), epoch=step // steps_per_epoch,
                      best_epe=None if math.isinf(best_epe) else best_epe)

        parallel.on_primary(write)
        last_saved = step

    def record_validation(step, val):
        """Log a validation and keep the best step (process 0); returns the best EPE so far."""
        _log(log_path, {"step": step, "split": "val", **val})
        best = best_epe
        if val["epe"] < best:
            best = val["epe"]
            # best first: a kill between the two saves leaves best/<step>, which resume
            # reads like a latest step (the latest one would otherwise know a best EPE
            # whose weights were never written)
            ckpt.save_best(state, best, config=config, data_state=data_state(),
                           epoch=step // steps_per_epoch, best_epe=best)
        return best

    step = int(jax.device_get(state.step))
    bar = tqdm(total=stop, initial=step, disable=not (progress and primary), desc="train",
               unit="step")
    window = []
    try:
        while step < stop:
            batch = parallel.shard_batch(select_batch(next(train_iter)), mesh)
            lr = float(lr_fn(step))
            state, metrics = train_step(state, batch)
            m = _to_host(metrics)
            step += 1
            if not m.pop("finite"):  # the same on every process (replicated metrics)
                if primary:
                    _log(log_path, {"step": step, "split": "train", "lr": lr, **m})
                raise TrainingDiverged(step, last_saved)
            window.append(m)
            if step % config.train.log_every == 0 or step == stop:
                mean = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
                if primary:
                    _log(log_path, {"step": step, "split": "train", "lr": lr, **mean})
                bar.set_postfix(loss=f"{mean['loss']:.3f}", epe=f"{mean['epe']:.2f}")
                window = []
            bar.update(1)
            epoch_end = step % steps_per_epoch == 0
            validate = val_iter is not None and epoch_end and \
                (step // steps_per_epoch) % config.train.val_every == 0
            if validate:
                val = evaluate(eval_step, state, val_iter, mesh)
                best_epe = float(parallel.on_primary(functools.partial(record_validation, step,
                                                                        val)))
            if epoch_end or step == stop:
                save(step)
    finally:
        bar.close()
    return state
