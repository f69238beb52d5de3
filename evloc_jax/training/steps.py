"""Jitted train and eval steps (model-agnostic: the model is an argument).

    train_step = make_train_step(model, cfg)      # (state, batch) -> (state, metrics)
    eval_step = make_eval_step(model, cfg)        # (state, batch) -> metrics

batch: depth (B,H,W,1) in [0,1], events (B,H,W,C) in [0,1], flow (B,H,W,2) px, mask (B,H,W)
bool; with the OAM also points (B,N,3), valid (B,N), perturbation (B,4,4), intrinsics (B,4);
with ``train.pose_loss_weight`` > 0 also intrinsics (pose_loss.py).
The dropout key of step s is ``fold_in(state.rng, s)``, so a resumed run draws the same keys.
A step whose loss or gradient is not finite leaves the state unchanged (metrics show it); the
loop then stops.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from evloc_jax.models.raft import last_flow
from evloc_jax.training.loss import flow_metrics, sequence_loss
from evloc_jax.training.pose_loss import pose_loss
from evloc_jax.training.targets import OAM_KEYS, step_targets

BATCH_KEYS = ("depth", "events", "flow", "mask") + OAM_KEYS


def select_batch(batch: dict) -> dict:
    """The array entries a step uses (other keys, e.g. sample ids, stay on the host)."""
    missing = [k for k in BATCH_KEYS[:4] if k not in batch]
    if missing:
        raise ValueError(f"batch lacks {', '.join(missing)}; a batch needs depth, events, flow, mask")
    out = {k: batch[k] for k in BATCH_KEYS if k in batch}
    if "batch_valid" in batch:  # padding samples of a last, partial batch (data.pipeline) count not
        out["mask"] = np.asarray(out["mask"]) & np.asarray(batch["batch_valid"])[:, None, None]
    return out


def train_step_fn(model, cfg):
    """The pure (unjitted) train step; jit it yourself or use ``make_train_step``."""
    iters, gamma = cfg.train.iters, cfg.train.gamma
    pose_weight = float(cfg.train.pose_loss_weight)

    def loss_fn(params, state, batch, key):
        variables = {"params": params, "batch_stats": state.batch_stats}
        out, new_vars = model.apply(variables, batch["depth"], batch["events"], iters=iters,
                                    train=True, rngs={"dropout": key}, mutable=["batch_stats"])
        target, mask = step_targets(out, batch, cfg)
        with jax.named_scope("sequence_loss"):
            loss, metrics = sequence_loss(out.flow_up, target, mask, gamma)
        if pose_weight > 0.0:
            if "intrinsics" not in batch:
                raise ValueError("train.pose_loss_weight > 0 needs the batch's intrinsics")
            extra, metrics["pose_t_m"], metrics["pose_r_deg"] = pose_loss(
                out.flow_up, target, mask, batch["depth"], batch["intrinsics"],
                max_depth=cfg.data.max_depth, gamma=gamma, inlier_px=cfg.train.pose_loss_inlier_px)
            metrics["flow_loss"] = loss
            loss = loss + pose_weight * extra
            metrics["loss"] = loss
        return loss, (metrics, new_vars.get("batch_stats", state.batch_stats))

    def step(state, batch):
        key = jax.random.fold_in(state.rng, state.step)
        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
        (loss, (metrics, batch_stats)), grads = grad_fn(state.params, state, batch, key)
        with jax.named_scope("optimizer"):
            grad_norm = optax.tree.norm(grads)
            new_state = state.apply_gradients(grads, batch_stats)
        ok = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
        # a non-finite step keeps the previous state (the loop stops on it)
        new_state = jax.tree.map(lambda new, old: jnp.where(ok, new, old), new_state, state)
        metrics = dict(metrics, grad_norm=grad_norm, finite=ok)
        return new_state, metrics

    return step


@functools.lru_cache(maxsize=16)
def make_train_step(model, cfg):
    """``jax.jit`` of the train step, donating the state (one per (model, cfg), cached)."""
    return jax.jit(train_step_fn(model, cfg), donate_argnums=0)


def eval_step_fn(model, cfg):
    iters = cfg.localize.iters

    def step(state, batch):
        variables = {"params": state.params, "batch_stats": state.batch_stats}
        flow = last_flow(model, variables, batch["depth"], batch["events"], iters)
        return flow_metrics(flow, batch["flow"], batch["mask"])

    return step


@functools.lru_cache(maxsize=16)
def make_eval_step(model, cfg):
    """``jax.jit`` of the test-mode step (``localize.iters`` iterations, running batch statistics)."""
    return jax.jit(eval_step_fn(model, cfg))
