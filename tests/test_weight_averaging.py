"""training.averaging.average_variables against a plain numpy mean, and its refusals."""

import numpy as np
import pytest

from evloc_jax.training.averaging import average_variables


def _tree(rng):
    return {"params": {"conv": {"kernel": rng.standard_normal((3, 3, 2, 4)).astype(np.float32),
                                "bias": rng.standard_normal(4).astype(np.float32)}},
            "batch_stats": {"norm": {"mean": rng.standard_normal(4).astype(np.float32)}},
            "count": np.array(7, np.int32)}


def test_weighted_mean_matches_numpy():
    rng = np.random.default_rng(0)
    trees = [_tree(rng) for _ in range(3)]
    w = [1.0, 2.0, 5.0]
    out = average_variables(trees, w)
    for path in (("params", "conv", "kernel"), ("params", "conv", "bias"),
                 ("batch_stats", "norm", "mean")):
        leaves = []
        for t in trees:
            node = t
            for p in path:
                node = node[p]
            leaves.append(node.astype(np.float64))
        want = (1 * leaves[0] + 2 * leaves[1] + 5 * leaves[2]) / 8
        got = out
        for p in path:
            got = got[p]
        assert got.dtype == np.float32
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
    assert int(out["count"]) == 7


def test_equal_weights_and_identity():
    rng = np.random.default_rng(1)
    a, b = _tree(rng), _tree(rng)
    mid = average_variables([a, b])
    np.testing.assert_allclose(mid["params"]["conv"]["bias"],
                               (a["params"]["conv"]["bias"] + b["params"]["conv"]["bias"]) / 2,
                               rtol=1e-6)
    same = average_variables([a, a, a])
    np.testing.assert_array_equal(same["params"]["conv"]["kernel"], a["params"]["conv"]["kernel"])
    # all the weight on one tree gives that tree
    one = average_variables([a, b], [0.0, 3.0])
    np.testing.assert_array_equal(one["params"]["conv"]["kernel"], b["params"]["conv"]["kernel"])


def test_refusals():
    rng = np.random.default_rng(2)
    a, b = _tree(rng), _tree(rng)
    with pytest.raises(ValueError, match="two or more"):
        average_variables([a])
    with pytest.raises(ValueError, match="non-negative"):
        average_variables([a, b], [1.0, -1.0])
    with pytest.raises(ValueError, match="non-negative"):
        average_variables([a, b], [1.0])
    c = _tree(rng)
    c["params"]["extra"] = np.zeros(2, np.float32)
    with pytest.raises(ValueError, match="another structure"):
        average_variables([a, c])
    d = _tree(rng)
    d["params"]["conv"]["bias"] = np.zeros(5, np.float32)
    with pytest.raises(ValueError, match="shapes differ"):
        average_variables([a, d])
    e = _tree(rng)
    e["count"] = np.array(8, np.int32)
    with pytest.raises(ValueError, match="integer values differ"):
        average_variables([a, e])
