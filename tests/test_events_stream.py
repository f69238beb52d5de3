"""EventStream validation, dataset constructors, window selection, padding and batching."""

import numpy as np
import pytest

from evloc_jax.events import EventStream, bucket_size, pad_events, stack_windows, window_bounds


def _events(n=50, seed=0, h=20, w=30):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(1_000_000, 1_200_000, n)).astype(np.int64)
    x, y = rng.integers(0, w, n).astype(np.uint16), rng.integers(0, h, n).astype(np.uint16)
    return x, y, t, rng.integers(0, 2, n).astype(np.int8)


def test_m3ed_stream_keeps_values_and_types():
    x, y, t, p = _events()
    s = EventStream.from_m3ed(x, y, t, p, height=20, width=30)
    assert len(s) == 50 and s.t.dtype == np.int64 and s.x.dtype == np.int32
    np.testing.assert_array_equal(s.x, x.astype(np.int32))
    np.testing.assert_array_equal(s.t, t)


def test_mvsec_converts_seconds_and_polarity():
    ev = np.array([[3.0, 4.0, 10.5000004, -1.0], [5.0, 6.0, 10.500002, 1.0]])
    s = EventStream.from_mvsec(ev, height=260, width=346)
    np.testing.assert_array_equal(s.t, [10_500_000, 10_500_002])
    np.testing.assert_array_equal(s.p, [0, 1])
    np.testing.assert_array_equal(s.x, [3, 5])


def _swap(t, i):
    t = t.copy()
    t[i], t[i + 1] = t[i + 1] + 1, t[i]  # exactly one step back in time
    return t


@pytest.mark.parametrize(
    "break_it, words",
    [
        (lambda x, y, t, p: (x, y, _swap(t, 10), p), ["not sorted", "1 step", "index 11"]),
        (lambda x, y, t, p: (np.r_[x[:-2], 30, 99].astype(np.int64), y, t, p), ["2 events", "outside", "index 48"]),
        (lambda x, y, t, p: (x, y, t, np.r_[p[:-3], -1, 2, 5]), ["3 events", "polarity"]),
        (lambda x, y, t, p: (x[:-1], y, t, p), ["mismatched lengths", "x 49", "y 50"]),
    ],
)
def test_bad_input_names_the_problem_and_count(break_it, words):
    x, y, t, p = break_it(*_events(n=50))
    with pytest.raises(ValueError) as err:
        EventStream.from_m3ed(x, y, t, p, height=20, width=30)
    for word in words:
        assert word in str(err.value), str(err.value)


def test_mvsec_rejects_m3ed_polarity():
    ev = np.array([[3.0, 4.0, 1.0, 0.0], [5.0, 6.0, 2.0, 1.0]])
    with pytest.raises(ValueError, match="1 event has a polarity other than -1 or"):
        EventStream.from_mvsec(ev, height=260, width=346)


def test_window_bounds_match_a_brute_force_selection():
    rng = np.random.default_rng(3)
    t = np.sort(rng.integers(0, 1_000_000, 5000)).astype(np.int64)
    t[100:110] = t[100]  # duplicates on a window edge
    for t_end in [t[100], t[100] + 100_000, 999_999, 5, 2_000_000]:
        start, stop = window_bounds(t, t_end, 100_000)
        inside = np.flatnonzero((t > t_end - 100_000) & (t <= t_end))
        if inside.size:
            assert (start, stop) == (inside[0], inside[-1] + 1)
        else:
            assert start == stop
    starts, stops = window_bounds(t, np.array([t[100], 500_000]), 100_000)
    assert starts.shape == (2,) and stops[0] == window_bounds(t, t[100])[1]


def test_stream_window_is_the_selected_slice():
    x, y, t, p = _events(n=200)
    s = EventStream.from_m3ed(x, y, t, p, height=20, width=30)
    w = s.window(int(t[150]), 50_000)
    keep = (t > t[150] - 50_000) & (t <= t[150])
    np.testing.assert_array_equal(w.t, t[keep])
    np.testing.assert_array_equal(w.x, x[keep])


def test_pad_events_buckets_mask_and_relative_time():
    x, y, t, p = _events(n=50)
    assert bucket_size(50, (16, 64, 256)) == 64
    with pytest.raises(ValueError, match="exceeds the largest bucket"):
        bucket_size(300, (16, 64, 256))
    pw = pad_events(x, y, t, p, buckets=(16, 64, 256))
    assert pw.x.shape == (64,) and pw.t.dtype == np.int32 and int(pw.count) == 50
    np.testing.assert_array_equal(pw.valid, np.arange(64) < 50)
    np.testing.assert_array_equal(pw.t[:50].astype(np.int64) + int(pw.t_origin), t)
    assert np.all(np.diff(pw.t) >= 0)  # padding keeps the times sorted
    with pytest.raises(ValueError, match="do not fit"):
        pad_events(x, y, t, p, 32)


def test_stack_windows_repads_to_one_size():
    a = pad_events(*_events(n=10, seed=1), buckets=(16,))
    b = pad_events(*_events(n=40, seed=2), buckets=(64,))
    batch = stack_windows([a, b])
    assert batch.x.shape == (2, 64) and batch.t_origin.shape == (2,)
    np.testing.assert_array_equal(batch.t[0, :10], a.t[:10])
    assert batch.valid[0].sum() == 10 and batch.valid[1].sum() == 40
    assert batch.t_origin[0] == a.t_origin
