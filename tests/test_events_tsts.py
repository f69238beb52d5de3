"""TSTS against the authors' release (fixture), a slow numpy loop, and padding / vmap invariance."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evloc_jax.events import event_frame, normalize, pad_events, stack_windows, tsts


def slow_tsts(x, y, t, p, height, width, radius=6, alpha=15.0, r=1, beta=0.7, relative=False):
    """Per-event numpy loop written from method.md §3 (float32; absolute times, or relative for 'window')."""
    t0 = int(t[0])
    times = (t - t0 if relative else t).astype(np.float32)
    S = np.zeros((2, height, width), np.float32)
    mark = np.zeros((height, width), bool)
    for i in range(len(t)):
        xi, yi, ti, c = int(x[i]), int(y[i]), times[i], 0 if p[i] == 1 else 1
        for yy in range(max(yi - radius, 0), min(yi + radius + 1, height)):
            for xx in range(max(xi - radius, 0), min(xi + radius + 1, width)):
                if S[c, yy, xx] > 0:
                    S[c, yy, xx] = max(S[c, yy, xx] - (ti - S[c, yy, xx]) / np.float32(alpha), np.float32(0))
        S[c, yi, xi] = ti
        win = (S[:, max(yi - r, 0):yi + r + 1, max(xi - r, 0):xi + r + 1] > 0).any(0)
        mark[yi, xi] = win.sum() / win.size < beta
    S[:, mark] = 0
    start = np.float32(0 if relative else t0)
    out = np.where(S > 0, S - start, 0).clip(0)
    return out.transpose(1, 2, 0)


def _random(n, h, w, seed, origin=3_000_000, span=20_000):
    rng = np.random.default_rng(seed)
    x = rng.integers(0, w, n)
    y = rng.integers(0, h, n)
    x[:40], y[:40] = rng.choice([0, w - 1], 40), rng.integers(0, h, 40)  # borders
    t = np.sort(rng.integers(origin, origin + span, n)).astype(np.int64)
    p = rng.integers(0, 2, n)
    x[50:60], y[50:60], p[50:60], t[50:60] = x[50], y[50], p[50], t[50]  # duplicated events
    order = np.argsort(t, kind="stable")
    return x[order], y[order], t[order], p[order]


def test_matches_the_release_fixture(shared_file):
    d = np.load(shared_file("fixtures/tsts/tsts_seed0.npz"))
    ref = d["frame_hwc_raw"]
    h, w = ref.shape[:2]
    out = np.asarray(tsts(d["x"], d["y"], d["t"], d["p"], height=h, width=w))
    assert out.shape == (90, 120, 2) and out.dtype == np.float32
    assert np.abs(out - ref).max() <= 1.0
    np.testing.assert_array_equal(out > 0, ref > 0)
    assert int((out.sum(-1) > 0).sum()) == 2318
    np.testing.assert_allclose(np.asarray(normalize(out)), d["frame_hwc_normalized"], atol=1e-5, rtol=0)
    # the one-call host path (padding to a bucket) gives the same normalised frame
    frame = event_frame("tsts", d["x"], d["y"], d["t"], d["p"], h, w)
    np.testing.assert_allclose(frame, d["frame_hwc_normalized"], atol=1e-5, rtol=0)


def test_release_clip_depends_on_the_origin_window_clip_does_not(shared_file):
    d = np.load(shared_file("fixtures/tsts/tsts_seed0.npz"))
    h, w = d["frame_hwc_raw"].shape[:2]
    late = d["t"] + 10_000_000  # the same window 10 s later in the recording (float32-exact)
    early_r = np.asarray(tsts(d["x"], d["y"], d["t"], d["p"], height=h, width=w))
    late_r = np.asarray(tsts(d["x"], d["y"], late, d["p"], height=h, width=w))
    assert (late_r > 0).sum() > (early_r > 0).sum()
    early_w = np.asarray(tsts(d["x"], d["y"], d["t"], d["p"], height=h, width=w, clip="window"))
    late_w = np.asarray(tsts(d["x"], d["y"], late, d["p"], height=h, width=w, clip="window"))
    np.testing.assert_array_equal(early_w, late_w)
    assert (early_w > 0).sum() <= (early_r > 0).sum()


@pytest.mark.parametrize("clip", ["release", "window"])
def test_matches_a_slow_numpy_loop(clip):
    h, w = 17, 23
    x, y, t, p = _random(1500, h, w, seed=1)
    ref = slow_tsts(x, y, t, p, h, w, relative=clip == "window")
    out = np.asarray(tsts(x, y, t, p, height=h, width=w, clip=clip))
    assert np.abs(out - ref).max() <= 1e-2  # a few float32 ulps at 2e4 us
    np.testing.assert_array_equal(out > 0, ref > 0)
    # and with other radii
    ref2 = slow_tsts(x, y, t, p, h, w, radius=2, r=2, beta=0.5, relative=clip == "window")
    out2 = np.asarray(tsts(x, y, t, p, height=h, width=w, radius=2, denoise_radius=2, beta=0.5, clip=clip))
    assert np.abs(out2 - ref2).max() <= 1e-2
    np.testing.assert_array_equal(out2 > 0, ref2 > 0)


def test_padding_and_vmap_change_nothing():
    h, w = 16, 20
    wins = [_random(n, h, w, seed=s) for n, s in ((700, 2), (300, 3), (1000, 4))]
    one = [np.asarray(tsts(*e, height=h, width=w)) for e in wins]
    fn = lambda a, b, c, d, v, o: tsts(a, b, c, d, height=h, width=w, valid=v, t_origin=o)  # noqa: E731
    for size in (1024, 2048):
        pw = pad_events(*wins[0], size)
        got = np.asarray(fn(pw.x, pw.y, pw.t, pw.p, pw.valid, np.float32(pw.t_origin)))
        np.testing.assert_array_equal(got, one[0])
    batch = stack_windows([pad_events(*e) for e in wins])
    out = np.asarray(jax.jit(jax.vmap(fn))(batch.x, batch.y, batch.t, batch.p, batch.valid,
                                           jnp.asarray(batch.t_origin, jnp.float32)))
    for k in range(3):
        np.testing.assert_array_equal(out[k], one[k])


def test_empty_window_gives_zeros():
    e = np.zeros(0, np.int64)
    out = np.asarray(tsts(e, e, e, e, height=8, width=9))
    assert out.shape == (8, 9, 2) and not out.any()
    frame = event_frame("tsts", e, e, e, e, 8, 9)
    assert frame.shape == (8, 9, 2) and np.isfinite(frame).all() and not frame.any()


def test_rejects_bad_options():
    e = np.zeros(3, np.int64)
    with pytest.raises(ValueError, match="clip must be one of"):
        tsts(e, e, e, e, height=8, width=9, clip="zero")
    with pytest.raises(ValueError, match="mismatched lengths"):
        tsts(e, e[:2], e, e, height=8, width=9)
