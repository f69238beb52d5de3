"""experiments/pnp_selection.py: its oracle selections and the within-sample AUC."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

from pnp_selection import best_pixels, within_sample_auc  # noqa: E402


def test_best_pixels_against_a_sort():
    rng = np.random.default_rng(0)
    error = rng.uniform(0, 10, (2, 8, 12))
    valid = rng.uniform(size=(2, 8, 12)) > 0.2
    error[0, 0, :3] = np.inf  # no target: never picked
    valid[0, 0, :3] = True
    for share in (0.1, 0.5, 1.0):
        keep = best_pixels(error, valid, share)
        for i in range(2):
            ok = valid[i] & np.isfinite(error[i])
            values = np.sort(error[i][ok])
            n = max(int(np.floor(share * (len(values) - 1))) + 1, 1)  # numpy's "lower" quantile
            np.testing.assert_array_equal(keep[i], ok & (error[i] <= values[n - 1]))
        assert not keep[0, 0, :3].any()


def test_best_blocks_pick_whole_blocks_by_their_mean():
    """Errors constant per 4 x 4 block (0, 1, 2, ...): the best third are the lowest blocks, whole."""
    means = np.arange(6, dtype=np.float64).reshape(2, 3)
    error = np.repeat(np.repeat(means, 4, 0), 4, 1)[None] + np.zeros((1, 8, 12))
    error[0, 0, 0] = 100.0  # one bad pixel raises its block's mean above the others
    valid = np.ones((1, 8, 12), bool)
    keep = best_pixels(error, valid, 1 / 3, block=4)
    want = np.zeros((8, 12), bool)
    want[0:4, 4:8] = want[0:4, 8:12] = True  # blocks 1 and 2; block 0's mean is now 6.2
    np.testing.assert_array_equal(keep[0], want)
    with pytest.raises(ValueError, match="multiple of the block"):
        best_pixels(error, valid, 0.5, block=5)


def test_within_sample_auc():
    rng = np.random.default_rng(1)
    error = rng.uniform(0, 5, (3, 10, 10))
    valid = np.ones_like(error, bool)
    assert within_sample_auc(-error, error, valid) == pytest.approx(1.0)
    assert within_sample_auc(error, error, valid) == pytest.approx(0.0)
    assert abs(within_sample_auc(rng.normal(size=error.shape), error, valid) - 0.5) < 0.1
