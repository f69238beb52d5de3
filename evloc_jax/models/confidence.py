"""The confidence head: which pixels' flow to trust in PnP (an extension, not in the paper).

A read-out of the last RAFT iteration: from the GRU state, the correlation lookup at the final
match and the flow (all at 1/8 resolution) it predicts, for every full-resolution pixel, the logit
that the flow's end-point error is below ``train.confidence_px``. Its inputs are detached, so
training it never changes the flow. ``eval.confident_share`` then keeps only that share of the
depth pixels, the most confident, for PnP (``pose/evaluate.py``); docs/results.md says why.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from evloc_jax.models.layers import Conv2d


class ConfidenceHead(nn.Module):
    """net (B, h, w, hidden), corr (B, h, w, levels*(2r+1)^2), flow (B, h, w, 2) px at 1/8
    -> logits (B, 8h, 8w): channel ``8 i + j`` of cell (y, x) is pixel (8 y + i, 8 x + j)."""

    @nn.compact
    def __call__(self, net: jax.Array, corr: jax.Array, flow: jax.Array) -> jax.Array:
        x = jax.lax.stop_gradient(jnp.concatenate([net, corr, flow / 8.0], axis=-1))
        x = nn.relu(Conv2d(128, 3, 1, 1, name="conv1")(x))
        x = nn.relu(Conv2d(64, 3, 1, 1, name="conv2")(x))
        x = Conv2d(64, 1, 1, 0, name="conv3")(x)
        b, h, w, _ = x.shape
        return x.reshape(b, h, w, 8, 8).transpose(0, 1, 3, 2, 4).reshape(b, 8 * h, 8 * w)


def top_share(confidence, valid, share: float):
    """Per sample, the ``share`` of the ``valid`` pixels with the highest confidence.

    confidence: (B, H, W) logits (or any score, higher = trusted); valid: (B, H, W) bool (the
    depth pixels); share in (0, 1].
    Returns (B, H, W) bool, a subset of ``valid`` (all of it when share = 1); ties at the cut are
    kept, so a sample may keep a few more pixels than the share.
    """
    import numpy as np

    if not 0.0 < share <= 1.0:
        raise ValueError(f"eval.confident_share must be in (0, 1], got {share}")
    confidence, valid = np.asarray(confidence), np.asarray(valid, bool)
    if confidence.shape != valid.shape:
        raise ValueError(f"confidence {confidence.shape} and valid {valid.shape} differ in shape")
    keep = valid.copy()
    if share == 1.0:
        return keep
    for i in range(len(keep)):  # a loop over the batch, not over pixels
        values = confidence[i][valid[i]]
        if values.size:
            cut = np.quantile(values, 1.0 - share, method="higher")
            keep[i] &= confidence[i] >= cut
    return keep
