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

A non-finite loss stops the run with ``TrainingDiverged`` naming the step; the state is not
updated by that step and the last good checkpoint stays the newest.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import jax
import numpy as np

from evloc_jax.data.files import write_text
from evloc_jax.options import to_plain
from evloc_jax.training import parallel
from evloc_jax.training.checkpoint import Checkpointer, load_weights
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


def _log(path: Path, record: dict) -> None:
    with path.open("a") as f:
        f.write(json.dumps(record) + "\n")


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
                       progress: bool = True):
    """Train ``model`` per ``config``; returns the final TrainState.

    workdir: run folder (created). resume: continue from ``workdir``'s newest readable checkpoint
    (a workdir that has checkpoints is refused without it). max_steps: stop (with a checkpoint)
    after this global step, e.g. to split a run. ``train.init_from`` (when not resuming) loads
    params and batch_stats from another run's checkpoints and starts the optimiser afresh.
    """
    from tqdm import tqdm  # noqa: PLC0415

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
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
    ckpt = Checkpointer(workdir / "checkpoints", keep=config.train.keep)
    best_epe = math.inf
    if ckpt.latest_step() is not None and not resume:
        raise ValueError(f"{workdir} already holds checkpoints (step {ckpt.latest_step()}); "
                         "resume it (--resume) or choose another workdir")
    restored = ckpt.restore(state, config=config) if resume else None
    if restored is not None:
        state, extra = restored
        best_epe = extra.get("best_epe", math.inf) or math.inf
        if extra.get("data_state") is not None and hasattr(train_iter, "restore"):
            train_iter.restore(extra["data_state"])
        elif not hasattr(train_iter, "restore"):
            for _ in range(int(state.step)):
                next(train_iter)
    elif config.train.init_from:
        params, batch_stats = load_weights(config.train.init_from, state.params, state.batch_stats)
        state = state.replace(params=params, batch_stats=batch_stats)
    write_text(workdir / "config.json", json.dumps(to_plain(config), indent=2, sort_keys=True) + "\n")

    state = parallel.replicate(state, mesh)
    train_step, eval_step = _compiled_steps(model, config, mesh)
    lr_fn = learning_rate_schedule(config.train, steps_per_epoch)
    log_path = workdir / "metrics.jsonl"
    data_state = (lambda: train_iter.state()) if hasattr(train_iter, "state") else (lambda: None)
    last_saved = ckpt.latest_step()

    def save(step):
        nonlocal last_saved
        ckpt.save(state, config=config, data_state=data_state(), epoch=step // steps_per_epoch,
                  best_epe=None if math.isinf(best_epe) else best_epe)
        last_saved = step

    step = int(jax.device_get(state.step))
    bar = tqdm(total=stop, initial=step, disable=not progress, desc="train", unit="step")
    window = []
    while step < stop:
        batch = parallel.shard_batch(select_batch(next(train_iter)), mesh)
        lr = float(lr_fn(step))
        state, metrics = train_step(state, batch)
        m = _to_host(metrics)
        step += 1
        if not m.pop("finite"):
            _log(log_path, {"step": step, "split": "train", "lr": lr, **m})
            bar.close()
            raise TrainingDiverged(step, last_saved)
        window.append(m)
        if step % config.train.log_every == 0 or step == stop:
            mean = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
            _log(log_path, {"step": step, "split": "train", "lr": lr, **mean})
            bar.set_postfix(loss=f"{mean['loss']:.3f}", epe=f"{mean['epe']:.2f}")
            window = []
        bar.update(1)
        epoch_end = step % steps_per_epoch == 0
        validate = val_iter is not None and epoch_end and \
            (step // steps_per_epoch) % config.train.val_every == 0
        if validate:
            val = evaluate(eval_step, state, val_iter, mesh)
            _log(log_path, {"step": step, "split": "val", **val})
            if val["epe"] < best_epe:
                best_epe = val["epe"]
                ckpt.save_best(state, best_epe, config=config, data_state=data_state())
        if epoch_end or step == stop:
            save(step)
    bar.close()
    return state
