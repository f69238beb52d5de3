"""The ESIM-style event camera: analytic ramps, refractory period, noise, and events on edges."""

import numpy as np

from evloc_jax.data.synthetic import SimulationConfig
from evloc_jax.data.synthetic.events import EventCamera
from evloc_jax.data.synthetic.render_loop import simulate_camera
from evloc_jax.data.synthetic.world import build_world


def _camera(h=2, w=3, **kw):
    args = dict(contrast=0.2, contrast_sigma=0.0, refractory_us=0, noise_rate_hz=0.0, hot_pixels=0,
                hot_pixel_rate_hz=0.0, rng=np.random.default_rng(0))
    args.update(kw)
    return EventCamera(h, w, **args)


def test_linear_ramp_gives_one_event_per_threshold_at_interpolated_times():
    cam = _camera()
    L0 = np.zeros((2, 3))
    cam.reset(L0)
    L1 = L0.copy()
    L1[0, 1] = 0.7  # +3 crossings (0.2, 0.4, 0.6)
    L1[1, 2] = -0.45  # -2 crossings
    b = cam.step(L0, L1, 1000, 2000)
    pos = b.p == 1
    np.testing.assert_array_equal(b.t[pos], np.rint(1000 + np.array([0.2, 0.4, 0.6]) / 0.7 * 1000))
    np.testing.assert_array_equal(b.x[pos], 1)
    np.testing.assert_array_equal(b.y[pos], 0)
    np.testing.assert_array_equal(b.t[~pos], np.rint(1000 + np.array([0.2, 0.4]) / 0.45 * 1000))
    np.testing.assert_array_equal(b.x[~pos], 2)
    assert np.all(np.diff(b.t) >= 0)
    # the reference kept the remainder: continuing the ramp to 0.9 crosses 0.8 once more
    L2 = L1.copy()
    L2[0, 1] = 0.9
    b2 = cam.step(L1, L2, 2000, 3000)
    assert len(b2) == 1 and b2.p[0] == 1 and b2.t[0] == 2500


def test_refractory_period_drops_close_events():
    cam = _camera(refractory_us=300)
    L0 = np.zeros((2, 3))
    cam.reset(L0)
    L1 = L0.copy()
    L1[0, 0] = 1.0  # crossings at 200, 400, 600, 800, 1000 us
    b = cam.step(L0, L1, 0, 1000)
    np.testing.assert_array_equal(b.t, [200, 600, 1000])


def test_noise_rate_and_hot_pixels():
    h, w = 40, 50
    cam = _camera(h, w, noise_rate_hz=5.0, hot_pixels=2, hot_pixel_rate_hz=1000.0)
    L = np.zeros((h, w))
    cam.reset(L)
    batches = [cam.step(L, L, k * 10_000, (k + 1) * 10_000) for k in range(100)]  # 1 s, static
    x = np.concatenate([b.x for b in batches]).astype(int)
    y = np.concatenate([b.y for b in batches]).astype(int)
    t = np.concatenate([b.t for b in batches])
    pix = y * w + x
    hot = np.isin(pix, cam.hot)
    n_ba = int((~hot).sum())
    assert abs(n_ba - 5.0 * h * w) < 5 * np.sqrt(5.0 * h * w)  # Poisson mean 10000
    assert abs(int(hot.sum()) - 2000) < 5 * np.sqrt(2000)
    assert np.all(np.diff(t) >= 0) and t.min() > 0 and t.max() <= 1_000_000


def _static_config(**kw):
    base = dict(width=64, height=48, duration=0.2, speed=0.0, wobble_deg=0.0, right_camera=False,
                noise_rate_hz=0.0, grayscale=False)
    base.update(kw)
    return SimulationConfig(**base)


def _collect(config, seed=0):
    world = build_world(config, seed)
    got = []
    stats = simulate_camera(world, config, np.eye(4), np.random.default_rng(0),
                            lambda b, t: got.append(b))
    t = np.concatenate([b.t for b in got])
    x = np.concatenate([b.x for b in got])
    y = np.concatenate([b.y for b in got])
    return world, stats, x, y, t


def test_static_camera_emits_only_noise():
    _, _, _, _, t = _collect(_static_config())
    assert t.size == 0
    cfg = _static_config(noise_rate_hz=20.0)
    _, _, _, _, t = _collect(cfg)
    expected = 20.0 * 64 * 48 * 0.2
    assert abs(t.size - expected) < 5 * np.sqrt(expected)


def _dilate(mask, r):
    out = mask.copy()
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            out |= np.roll(np.roll(mask, dy, 0), dx, 1)
    return out


def test_events_lie_on_intensity_edges():
    cfg = SimulationConfig(width=96, height=72, duration=0.3, right_camera=False, noise_rate_hz=0.0,
                           grayscale=False)
    world, stats, x, y, t = _collect(cfg, seed=3)
    assert stats["max_log_change"] <= cfg.contrast * cfg.max_log_step + 1e-9
    assert stats["floor_intervals"] <= 0.2 * stats["intervals"], stats
    assert t.size > 500
    from evloc_jax.data.synthetic.render_loop import render_fn

    render = render_fn(world, cfg, np.eye(4))
    scores = []
    for t_c in (100_000, 200_000, 300_000):
        L = render(t_c)
        gy, gx = np.gradient(L)
        edges = np.hypot(gx, gy) > 0.2  # log-intensity edges of the rendered image (per pixel)
        near = _dilate(edges, 2)
        sel = (t > t_c - 3000) & (t <= t_c)  # the last 3 ms of events
        assert sel.sum() > 50
        score = near[y[sel], x[sel]].mean()
        scores.append(score)
        assert score >= near.mean() + 0.2  # far above chance (the area within 2 px of an edge)
    assert min(scores) >= 0.8, scores
