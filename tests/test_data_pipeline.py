"""The input pipeline: same seed, same batches; resumable mid-epoch; worker-independent."""

from __future__ import annotations

import json

import numpy as np
import pytest

from evloc_jax.data.pipeline import ArrayDataset, Loader, epoch_order


def _source(n=11):
    return ArrayDataset({"x": np.arange(n, dtype=np.float32)[:, None] * [1.0, -1.0]}, noise=True)


def _take(loader, k):
    return [next(loader) for _ in range(k)]


def _same(a, b):
    return all(set(x) == set(y) and all(np.array_equal(x[k], y[k]) for k in x) for x, y in zip(a, b))


def test_order_is_a_seeded_permutation():
    o = epoch_order(3, 0, 11)
    assert sorted(o.tolist()) == list(range(11))
    assert np.array_equal(o, epoch_order(3, 0, 11))
    assert not np.array_equal(o, epoch_order(3, 1, 11))
    assert not np.array_equal(o, epoch_order(4, 0, 11))


def test_same_seed_same_batches_other_seed_differs():
    a = _take(Loader(_source(), 3, seed=7), 8)
    b = _take(Loader(_source(), 3, seed=7), 8)
    c = _take(Loader(_source(), 3, seed=8), 8)
    assert _same(a, b)
    assert not _same(a, c)
    # batches are what the order says, and a sample's noise is its own (seed, epoch, index)
    lo = Loader(_source(), 3, seed=7)
    for k, batch in enumerate(a[:3]):  # epoch 0 has 11 // 3 = 3 batches
        idx, _ = lo.batch_indices(0, k)
        np.testing.assert_array_equal(batch["index"], idx)
        np.testing.assert_array_equal(batch["x"][:, 0], idx.astype(np.float32))
    np.testing.assert_array_equal(a[3]["index"], epoch_order(7, 1, 11)[:3])


def test_resume_mid_epoch_gives_the_same_continuation():
    full = _take(Loader(_source(), 3, seed=1, num_workers=2), 7)
    first = Loader(_source(), 3, seed=1, num_workers=2)
    _take(first, 2)
    state = json.loads(json.dumps(first.state()))
    assert state["epoch"] == 0 and state["position"] == 2
    first.close()
    second = Loader(_source(), 3, seed=1)
    second.restore(state)
    assert _same(_take(second, 5), full[2:])
    with pytest.raises(ValueError, match="seed"):
        Loader(_source(), 3, seed=2).restore(state)


def test_workers_and_processes_give_the_same_batches():
    ref = _take(Loader(_source(), 4, seed=5), 4)
    with Loader(_source(), 4, seed=5, num_workers=3, prefetch=3) as lo:
        assert _same(_take(lo, 4), ref)
    with Loader(_source(), 4, seed=5, num_workers=2, worker="process") as lo:
        assert _same(_take(lo, 4), ref)


def test_pad_and_mask_last_batch():
    lo = Loader(_source(11), 4, seed=0, shuffle=False, drop_remainder=False)
    batches = list(lo.epoch_batches())
    assert len(batches) == 3 and lo.epoch == 1
    np.testing.assert_array_equal(batches[-1]["batch_valid"], [True, True, True, False])
    np.testing.assert_array_equal(np.concatenate([b["index"][b["batch_valid"]] for b in batches]),
                                  np.arange(11))
    with pytest.raises(ValueError, match="fewer than one batch"):
        Loader(_source(2), 4)
