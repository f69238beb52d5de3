"""TS, SILC, voxel grid, event count, normalize and the registry against slow numpy loops."""

import jax
import numpy as np
import pytest

from evloc_jax.events import (
    event_count,
    event_frame,
    get_representation,
    normalize,
    pad_events,
    silc,
    stack_windows,
    time_surface,
    voxel_grid,
)

H, W = 11, 14


def _events(n=400, seed=0):
    rng = np.random.default_rng(seed)
    x, y = rng.integers(0, W, n), rng.integers(0, H, n)
    x[:30], y[:30] = rng.choice([0, W - 1], 30), rng.choice([0, H - 1], 30)  # corners and borders
    t = np.sort(rng.integers(7_000_000, 7_050_000, n)).astype(np.int64)
    p = rng.integers(0, 2, n)
    x[60:70], y[60:70], p[60:70], t[60:70] = x[60], y[60], p[60], t[60]  # duplicated events
    return x, y, t, p


def slow_ts(x, y, t, p):
    out = np.zeros((H, W, 2), np.float64)
    for xi, yi, ti, pi in zip(x, y, t, p):
        c = 0 if pi == 1 else 1
        out[yi, xi, c] = ti - t[0]  # sorted: the last one is the latest
    return out


def slow_count(x, y, t, p):
    out = np.zeros((H, W, 2))
    for xi, yi, pi in zip(x, y, p):
        out[yi, xi, 0 if pi == 1 else 1] += 1
    return out


def slow_voxel(x, y, t, p, bins):
    out = np.zeros((H, W, bins))
    span = max(t[-1] - t[0], 1)
    for xi, yi, ti, pi in zip(x, y, t, p):
        tn = (bins - 1) * (ti - t[0]) / span
        for b in range(bins):
            out[yi, xi, b] += (1.0 if pi == 1 else -1.0) * max(0.0, 1.0 - abs(b - tn))
    return out


def slow_silc(x, y, t, p, R):
    S = np.zeros((2, H, W))
    for xi, yi, pi in zip(x, y, p):
        c = 0 if pi == 1 else 1
        centre = S[c, yi, xi]
        for yy in range(max(yi - R, 0), min(yi + R + 1, H)):
            for xx in range(max(xi - R, 0), min(xi + R + 1, W)):
                if S[c, yy, xx] >= centre:
                    S[c, yy, xx] = max(S[c, yy, xx] - 1, 0)
        S[c, yi, xi] = (2 * R + 1) ** 2
    return S.transpose(1, 2, 0)


def test_time_surface_matches_loop():
    e = _events()
    out = np.asarray(time_surface(*e, height=H, width=W))
    np.testing.assert_array_equal(out, slow_ts(*e))


def test_event_count_matches_loop():
    e = _events()
    np.testing.assert_array_equal(np.asarray(event_count(*e, height=H, width=W)), slow_count(*e))


@pytest.mark.parametrize("bins", [10, 3])
def test_voxel_grid_matches_loop(bins):
    e = _events()
    out = np.asarray(voxel_grid(*e, height=H, width=W, bins=bins))
    assert out.shape == (H, W, bins)
    np.testing.assert_allclose(out, slow_voxel(*e, bins), atol=1e-4)


@pytest.mark.parametrize("R", [6, 2])
def test_silc_matches_loop(R):
    e = _events(n=300)
    np.testing.assert_array_equal(np.asarray(silc(*e, height=H, width=W, radius=R)), slow_silc(*e, R))


@pytest.mark.parametrize("name", ["ts", "silc", "voxel", "count"])
def test_padding_and_vmap_change_nothing(name):
    rep = get_representation(name)
    wins = [_events(n, s) for n, s in ((200, 1), (90, 2))]
    one = [np.asarray(rep.fn(*e, height=H, width=W)) for e in wins]
    assert one[0].shape == (H, W, rep.channels)
    fn = lambda a, b, c, d, v, o: rep.fn(a, b, c, d, height=H, width=W, valid=v, t_origin=o)  # noqa: E731
    for size in (256, 512):
        pw = pad_events(*wins[0], size)
        np.testing.assert_allclose(np.asarray(fn(pw.x, pw.y, pw.t, pw.p, pw.valid, np.float32(pw.t_origin))),
                                   one[0], atol=1e-5)
    b = stack_windows([pad_events(*e) for e in wins])
    out = np.asarray(jax.vmap(fn)(b.x, b.y, b.t, b.p, b.valid, b.t_origin.astype(np.float32)))
    for k in range(2):
        np.testing.assert_allclose(out[k], one[k], atol=1e-5)


@pytest.mark.parametrize("name", ["ts", "silc", "voxel", "count"])
def test_empty_window_gives_zeros(name):
    e = np.zeros(0, np.int64)
    frame = event_frame(name, e, e, e, e, H, W)
    assert np.isfinite(frame).all() and not frame.any()
    raw = np.asarray(get_representation(name).fn(e, e, e, e, height=H, width=W))
    assert raw.shape[:2] == (H, W) and not raw.any()


def test_normalize_clips_divides_and_keeps_zero_frames():
    f = np.array([[[-2.0, 1.0], [4.0, 0.0]]], np.float32)
    np.testing.assert_allclose(np.asarray(normalize(f)), [[[0.0, 0.25], [1.0, 0.0]]])
    assert not np.asarray(normalize(np.zeros((3, 4, 2)))).any()
    assert not np.isnan(np.asarray(normalize(-np.ones((3, 4, 2))))).any()
    batch = np.stack([f, 2 * f, np.zeros_like(f)])
    out = np.asarray(normalize(batch))
    np.testing.assert_allclose(out[1], out[0])
    assert not out[2].any()


def test_registry_names_channels_and_errors():
    assert get_representation("tsts").channels == 2
    assert get_representation("voxel").channels == 10
    assert get_representation("voxel", bins=5).channels == 5
    with pytest.raises(ValueError, match="unknown event representation 'grey'"):
        get_representation("grey")
    e = _events()
    frame = event_frame("voxel", *e, H, W, bins=4)
    ref = np.maximum(slow_voxel(*e, 4), 0)
    np.testing.assert_allclose(frame, ref / ref.max(), atol=1e-5)


def test_event_frame_rejects_bad_windows():
    x, y, t, p = _events()
    with pytest.raises(ValueError, match="1 event lies outside"):
        event_frame("ts", np.r_[x[:-1], W], y, t, p, H, W)
    with pytest.raises(ValueError, match="not sorted"):
        event_frame("ts", x, y, t[::-1].copy(), p, H, W)
