"""Running the network on pooled inputs: a network trained on a camera with k times fewer pixels
per degree, used at its own scale on a finer camera (docs/results.md, "The large camera").

The depth input keeps per k x k block the nearest surface (the smallest non-zero value, 0 where
the block has no point), the event frame the newest event (the largest value); the flow found on
the pooled image is repeated over each block and multiplied by k.
"""

from __future__ import annotations

import numpy as np


def _blocks(x: np.ndarray, k: int) -> np.ndarray:
    b, h, w, c = x.shape
    if h % k or w % k:
        raise ValueError(f"an input of {h} x {w} px cannot be pooled {k} x {k}: choose a crop "
                         f"whose sides are multiples of {k} (and of 8 after pooling)")
    return x.reshape(b, h // k, k, w // k, k, c)


def pool_depth(depth: np.ndarray, k: int = 2) -> np.ndarray:
    """(B, H, W, 1) depth input (0 = no point) -> (B, H/k, W/k, 1): per k x k block the smallest
    non-zero value (the nearest surface), 0 where the block has no point."""
    blocks = _blocks(np.asarray(depth), k)
    nearest = np.where(blocks > 0, blocks, np.inf).min(axis=(2, 4))
    return np.where(np.isfinite(nearest), nearest, 0.0).astype(depth.dtype)


def pool_events(events: np.ndarray, k: int = 2) -> np.ndarray:
    """(B, H, W, C) event frame in [0, 1] -> (B, H/k, W/k, C): per k x k block the largest value
    (for a time surface, the newest event)."""
    return _blocks(np.asarray(events), k).max(axis=(2, 4))


def upsample_flow(flow: np.ndarray, k: int = 2) -> np.ndarray:
    """(B, h, w, 2) px of the pooled image -> (B, k h, k w, 2) px of the full image: each pooled
    pixel's flow over its k x k block (nearest), times k."""
    return float(k) * np.repeat(np.repeat(np.asarray(flow), k, axis=1), k, axis=2)
