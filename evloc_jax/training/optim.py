"""The optax chain (method.md §9): global-norm clipping, AdamW, one-cycle or constant learning rate.

The one-cycle schedule follows PyTorch ``OneCycleLR(max_lr, total_steps, pct_start,
anneal_strategy='linear', div_factor=25, final_div_factor=1e4)`` (the release's scheduler):
it starts at ``max_lr / 25``, rises linearly to ``max_lr`` at step ``pct_start * total - 1``,
then falls linearly to ``max_lr / 25 / 1e4`` at step ``total - 1`` (and stays there).
``total = epochs * steps_per_epoch + 100`` as in the release.

Weight decay defaults to the paper's 1e-4 (the release's command line uses 5e-5); AdamW's decay
is multiplied by the learning rate and applied to every parameter, as torch.optim.AdamW does.
"""

from __future__ import annotations

import jax.numpy as jnp
import optax


def onecycle_linear(max_lr: float, total_steps: int, pct_start: float = 0.05,
                    div_factor: float = 25.0, final_div_factor: float = 1e4):
    """Schedule ``step -> lr`` with PyTorch OneCycleLR(anneal_strategy='linear') values."""
    if total_steps < 2:
        raise ValueError(f"onecycle_linear: total_steps = {total_steps} must be >= 2")
    initial = max_lr / div_factor
    final = initial / final_div_factor
    peak_step = float(pct_start * total_steps) - 1.0  # phase 1 ends here (PyTorch's end_step)
    last_step = float(total_steps - 1)

    def schedule(step):
        s = jnp.asarray(step, jnp.float32)
        # a * (1 - pct) + b * pct with both weights formed directly: no float32 cancellation
        if peak_step > 0:
            up = initial * jnp.clip((peak_step - s) / peak_step, 0.0, 1.0) + \
                max_lr * jnp.clip(s / peak_step, 0.0, 1.0)
        else:
            up = jnp.asarray(max_lr, jnp.float32)
        span = last_step - peak_step
        down = max_lr * jnp.clip((last_step - s) / span, 0.0, 1.0) + \
            final * jnp.clip((s - peak_step) / span, 0.0, 1.0)
        return jnp.where(s <= peak_step, up, down)

    return schedule


def total_steps(epochs: int, steps_per_epoch: int) -> int:
    """The release's schedule length: ``epochs * steps_per_epoch + 100``."""
    return int(epochs) * int(steps_per_epoch) + 100


def learning_rate_schedule(train_cfg, steps_per_epoch: int):
    """``train.schedule``: "onecycle" (from scratch) or "constant" (fine-tuning)."""
    if train_cfg.schedule == "constant":
        return optax.constant_schedule(train_cfg.lr)
    if train_cfg.schedule == "onecycle":
        return onecycle_linear(train_cfg.lr, total_steps(train_cfg.epochs, steps_per_epoch),
                               pct_start=train_cfg.warmup)
    raise ValueError(f"train.schedule = {train_cfg.schedule!r}; use 'onecycle' or 'constant'")


def make_optimizer(train_cfg, steps_per_epoch: int) -> optax.GradientTransformation:
    """clip_by_global_norm(clip_norm) -> AdamW(schedule, b1 0.9, b2 0.999, eps, weight_decay)."""
    return optax.chain(
        optax.clip_by_global_norm(train_cfg.clip_norm),
        optax.adamw(learning_rate_schedule(train_cfg, steps_per_epoch), b1=0.9, b2=0.999,
                    eps=train_cfg.eps, weight_decay=train_cfg.weight_decay),
    )
