"""Sequence loss and flow metrics (method.md §9).

    loss = sum_i gamma^(n-i-1) * sum_valid |pred_i - target|_2 / (n_valid + 1e-5)

The mean is over the valid pixels of the whole batch (RAFT's masked mean), flows in pixels.
"""

from __future__ import annotations

import jax.numpy as jnp


def flow_metrics(pred, target, mask) -> dict:
    """EPE and outlier figures of one flow prediction.

    pred, target: (B, H, W, 2) pixels; mask: (B, H, W) bool.
    Returns floats: ``epe`` (mean end-point error over valid pixels, px), ``f1`` (percent of valid
    pixels with EPE > 3 px and EPE / |target| > 0.05), ``1px``/``3px``/``5px`` (fraction of valid
    pixels with EPE below 1/3/5 px) and ``valid`` (number of valid pixels).
    """
    valid = mask.astype(jnp.float32)
    count = jnp.sum(valid)
    denom = jnp.maximum(count, 1.0)
    epe = jnp.sqrt(jnp.sum((pred - target) ** 2, axis=-1))
    mag = jnp.sqrt(jnp.sum(target**2, axis=-1))
    # EPE / |target| > 0.05 written without a division (|target| may be 0 outside the mask)
    outlier = (epe > 3.0) & (epe > 0.05 * mag)
    epe = jnp.where(mask, epe, 0.0)
    return {
        "epe": jnp.sum(epe) / denom,
        "f1": 100.0 * jnp.sum(outlier * valid) / denom,
        "1px": jnp.sum((epe < 1.0) * valid) / denom,
        "3px": jnp.sum((epe < 3.0) * valid) / denom,
        "5px": jnp.sum((epe < 5.0) * valid) / denom,
        "valid": count,
    }


def sequence_loss(flow_preds, target, mask, gamma: float = 0.8):
    """RAFT's exponentially weighted sequence loss.

    flow_preds: (iters, B, H, W, 2) pixels, one prediction per iteration;
    target: (B, H, W, 2), or (iters, B, H, W, 2) when each iteration has its own target (OAM);
    mask: (B, H, W) bool, or (iters, B, H, W).
    Returns (loss scalar, metrics of the last iteration, see ``flow_metrics``).
    """
    n = flow_preds.shape[0]
    if (target.shape not in (flow_preds.shape, flow_preds.shape[1:])
            or mask.shape not in (flow_preds.shape[:-1], flow_preds.shape[1:-1])):
        raise ValueError(
            f"sequence_loss: flow_preds {flow_preds.shape}, target {target.shape}, mask {mask.shape} "
            "do not agree; expected (iters,B,H,W,2), (B,H,W,2) and (B,H,W)"
        )
    target = jnp.broadcast_to(target, flow_preds.shape)
    mask = jnp.broadcast_to(mask, flow_preds.shape[:-1])
    valid = mask.astype(jnp.float32)
    # gamma^(n-i-1) for i = 0..n-1: the last iteration weighs 1
    weights = gamma ** jnp.arange(n - 1, -1, -1, dtype=jnp.float32)
    err = jnp.sqrt(jnp.sum((flow_preds - target) ** 2, axis=-1))  # (iters, B, H, W)
    err = jnp.where(mask, err, 0.0)  # NaN/inf outside the mask must not leak (0 * NaN = NaN)
    per_iter = jnp.sum(err, axis=(1, 2, 3)) / (jnp.sum(valid, axis=(1, 2, 3)) + 1e-5)
    loss = jnp.sum(weights * per_iter)
    metrics = flow_metrics(flow_preds[-1], target[-1], mask[-1])
    metrics["loss"] = loss
    return loss, metrics
