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


def test_process_shares_split_each_batch_disjointly_and_resume():
    """Two processes' shares of a global batch of 4: disjoint, in process order exactly the batch
    of one process (samples and their noise), seeded, no sample twice in an epoch, and a state
    that any share (or one process) resumes from."""
    n, steps = 13, 7  # 3 batches per epoch: runs into the second and third epochs
    one = _take(Loader(_source(n), 4, seed=3), steps)
    shares = [_take(Loader(_source(n), 4, seed=3, process_index=i, process_count=2), steps)
              for i in (0, 1)]
    for k, batch in enumerate(one):
        a, b = shares[0][k], shares[1][k]
        assert len(a["index"]) == len(b["index"]) == 2
        assert not set(a["index"].tolist()) & set(b["index"].tolist())
        for key in batch:  # the union, in process order, is the one-process batch
            np.testing.assert_array_equal(np.concatenate([a[key], b[key]]), batch[key])
    epoch0 = np.concatenate([s[k]["index"] for k in range(3) for s in shares])
    assert len(set(epoch0.tolist())) == 12  # no sample twice in an epoch
    again = _take(Loader(_source(n), 4, seed=3, process_index=1, process_count=2), steps)
    assert _same(again, shares[1])  # deterministic
    other = _take(Loader(_source(n), 4, seed=4, process_index=1, process_count=2), steps)
    assert not _same(other, shares[1])

    first = Loader(_source(n), 4, seed=3, process_index=1, process_count=2)
    _take(first, 4)
    state = json.loads(json.dumps(first.state()))
    ref = Loader(_source(n), 4, seed=3)
    _take(ref, 4)
    assert state == ref.state()  # the same position on every process (and for one process)
    for i in (0, 1):
        resumed = Loader(_source(n), 4, seed=3, process_index=i, process_count=2)
        resumed.restore(state)
        assert _same(_take(resumed, steps - 4), shares[i][4:])
    single = Loader(_source(n), 4, seed=3)
    single.restore(state)
    assert _same(_take(single, steps - 4), one[4:])


def test_process_share_settings_are_checked():
    with pytest.raises(ValueError, match="does not split over 2 processes; make data.batch_size a "
                                         "multiple of 2"):
        Loader(_source(), 3, process_index=0, process_count=2)
    with pytest.raises(ValueError, match="process_index 2 of process_count 2"):
        Loader(_source(), 4, process_index=2, process_count=2)
    lo = Loader(_source(11), 4, shuffle=False, drop_remainder=False, process_index=1,
                process_count=2)
    last = list(lo.epoch_batches())[-1]  # indices 8..11 padded: this share is 10, (11 -> 0)
    np.testing.assert_array_equal(last["index"], [10, 0])
    np.testing.assert_array_equal(last["batch_valid"], [True, False])
