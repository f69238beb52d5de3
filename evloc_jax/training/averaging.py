"""Weight averaging: the mean of several checkpoints of one network (SWA-style).

Checkpoints taken along one training trajectory (e.g. the ends of chained fine-tuning stages)
often generalise better averaged than any one of them (Izmailov et al. 2018, "Averaging Weights
Leads to Wider Optima and Better Generalization"). ``experiments/average_weights.py`` writes the
mean as a release-layout ``.pth`` that every evaluation tool reads.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np


def average_variables(variables: Sequence, weights: Sequence[float] | None = None):
    """Weighted mean of variable trees of one network, leaf by leaf, accumulated in float64.

    Args:
        variables: two or more pytrees of the same structure and leaf shapes (e.g. ``{"params",
            "batch_stats"}``); leaves are arrays.
        weights: one non-negative weight per tree (default: equal), normalised to sum 1.
    Returns:
        a tree of the same structure; floating leaves are the weighted means in the first tree's
        dtype, integer leaves (counters) must agree and are kept.
    Raises:
        ValueError: fewer than two trees, a different structure or shape, bad weights, or integer
            leaves that differ.
    """
    if len(variables) < 2:
        raise ValueError(f"average_variables needs two or more checkpoints, got {len(variables)}")
    if weights is None:
        weights = [1.0] * len(variables)
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (len(variables),) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError(f"weights {list(weights)} must be {len(variables)} non-negative numbers "
                         "with a positive sum")
    w = w / w.sum()
    flat = [jax.tree_util.tree_flatten_with_path(v) for v in variables]
    treedef = flat[0][1]
    for i, (_, td) in enumerate(flat[1:], start=1):
        if td != treedef:
            raise ValueError(f"checkpoint {i} has another structure than checkpoint 0 (different "
                             "networks cannot be averaged): check model settings")
    out = []
    for j, (path, leaf0) in enumerate(flat[0][0]):
        name = jax.tree_util.keystr(path)
        leaves = [np.asarray(f[0][j][1]) for f in flat]
        shapes = {leaf.shape for leaf in leaves}
        if len(shapes) != 1:
            raise ValueError(f"{name}: shapes differ between checkpoints: {sorted(shapes)}")
        dtype = np.asarray(leaf0).dtype
        if np.issubdtype(dtype, np.floating):
            acc = sum(wi * leaf.astype(np.float64) for wi, leaf in zip(w, leaves))
            out.append(acc.astype(dtype))
        else:
            if any(not np.array_equal(leaves[0], leaf) for leaf in leaves[1:]):
                raise ValueError(f"{name}: integer values differ between checkpoints")
            out.append(leaves[0])
    return jax.tree_util.tree_unflatten(treedef, out)
