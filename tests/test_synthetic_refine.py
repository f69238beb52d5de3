"""Per-tile temporal refinement: tiles equal full renders, the one-step rule, brute-force events."""

import dataclasses

import numpy as np
import pytest

from evloc_jax.data.synthetic import SimulationConfig
from evloc_jax.data.synthetic.refine import refine_interval, tile_pixels, to_tiles
from evloc_jax.data.synthetic.render import render_log_intensity, render_tiles, scene_arrays
from evloc_jax.data.synthetic.render_loop import render_fn, simulate_camera, tile_render_fn
from evloc_jax.data.synthetic.world import build_world

CFG = SimulationConfig(width=40, height=36, duration=0.1, right_camera=False, grayscale=False,
                       noise_rate_hz=0.0, refine_tile_px=16)


def test_tiles_at_their_own_poses_equal_full_renders():
    world = build_world(CFG, 3)
    arrays = scene_arrays(world.scene)
    times = np.array([0.0, 0.031, 0.077])
    T = world.flight.camera_poses(times)
    corners = np.array([[0, 0], [16, 32], [32, 16]])  # the last two stick out of the 40 x 36 image
    tiles = np.asarray(render_tiles(arrays, T, CFG.intrinsics, corners, height=36, width=40, tile=16,
                                    ss=2, psf_sigma=1.0))
    for k, (r, c) in enumerate(corners):
        full = np.asarray(render_log_intensity(arrays, T[k], CFG.intrinsics, height=36, width=40, ss=2,
                                               psf_sigma=1.0))
        h, w = min(16, 36 - r), min(16, 40 - c)
        np.testing.assert_allclose(tiles[k, :h, :w], full[r:r + h, c:c + w], atol=1e-5)


def test_refinement_keeps_every_pixel_within_one_step():
    cfg = dataclasses.replace(CFG, width=64, height=48)
    world = build_world(cfg, 3)
    render, render_t = render_fn(world, cfg, np.eye(4)), tile_render_fn(world, cfg, np.eye(4))
    valid = (tile_pixels(48, 64, 16) >= 0).reshape(-1, 16, 16)
    t0, t1 = 40_000, 50_000
    F0, F1 = (to_tiles(render(t).astype(np.float32), 16) for t in (t0, t1))
    step = cfg.contrast * cfg.max_log_step
    seg, n = refine_interval(render_t, F0, F1, t0, t1, tile=16, step=step, min_dt_us=100, valid=valid)
    assert n > 0 and seg.tile.size > F0.shape[0]  # something was refined
    assert not seg.floor.any()
    change = np.where(valid[seg.tile], np.abs(seg.Lb - seg.La), 0).max(axis=(1, 2))
    assert change.max() <= step  # the rule, per pixel, on consecutive samples
    for k in range(F0.shape[0]):  # each tile's segments chain from t0 to t1
        s = seg.tile == k
        np.testing.assert_array_equal(seg.ta[s][1:], seg.tb[s][:-1])
        assert seg.ta[s][0] == t0 and seg.tb[s][-1] == t1
        np.testing.assert_array_equal(seg.La[s][1:], seg.Lb[s][:-1])
    # the refined samples are the images at their times (independent full renders)
    inner = np.flatnonzero((seg.ta > t0) & (seg.tile == seg.tile[np.argmax(seg.ta > t0)]))
    for i in inner[:3]:
        full = to_tiles(render(int(seg.ta[i])).astype(np.float32), 16)[seg.tile[i]]
        np.testing.assert_allclose(seg.La[i], full, atol=1e-5)


def _events(world, cfg):
    got = []
    stats = simulate_camera(world, cfg, np.eye(4), np.random.default_rng(0), lambda b, t: got.append(b))
    cat = lambda k: np.concatenate([getattr(b, k) for b in got]).astype(np.int64)
    return stats, cat("x"), cat("y"), cat("t"), cat("p")


def test_events_match_a_brute_force_fine_step_render():
    cfg = dataclasses.replace(CFG, width=48, height=32, duration=0.04, pose_rate_hz=100.0,
                              refractory_us=0, max_log_step=0.25, speed=3.0)
    world = build_world(cfg, 3)
    _, xa, ya, ta, pa = _events(world, cfg)
    brute = dataclasses.replace(cfg, refine_tile_px=0, max_log_step=100.0, min_render_dt_us=20,
                                max_render_dt_us=20)  # every 20 us, no adaptivity
    stats_b, xb, yb, tb, pb = _events(world, brute)
    assert stats_b["renders"] == 2001 and tb.size > 100
    assert np.all(np.diff(ta) >= 0)
    assert abs(ta.size - tb.size) <= 0.05 * tb.size
    key_a, key_b = (ya * 48 + xa) * 2 + pa, (yb * 48 + xb) * 2 + pb
    near = [np.abs(ta[key_a == k] - t).min(initial=10**9) for k, t in zip(key_b, tb)]
    assert np.mean(np.array(near) <= 500) >= 0.9, np.percentile(near, [50, 90])


def test_pixel_filter_equals_blur_then_box_filter():
    """``_finish`` applies PSF and box filter as one strided filter: compare with a plain numpy
    Gaussian blur of the sub-samples (edge replicated, radius ceil(3 sigma)), then the ss x ss mean."""
    from evloc_jax.data.synthetic.render import LOG_EPS, _finish

    rng = np.random.default_rng(0)
    H, W, ss, sigma = 7, 9, 2, 1.0
    sub = rng.uniform(0.05, 1.0, (H * ss, W * ss)).astype(np.float32)
    s = sigma * ss
    r = int(np.ceil(3 * s))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / s) ** 2)
    k /= k.sum()
    pad = np.pad(sub.astype(np.float64), r, mode="edge")
    rows = np.stack([np.convolve(row, k, mode="valid") for row in pad])
    blur = np.stack([np.convolve(col, k, mode="valid") for col in rows.T]).T
    want = np.log(blur.reshape(H, ss, W, ss).mean(axis=(1, 3)) + LOG_EPS)
    got = np.asarray(_finish(sub.reshape(-1), height=H, width=W, ss=ss, psf_sigma=sigma))
    np.testing.assert_allclose(got, want, atol=2e-6)


def test_hit_face_and_face_coordinates_match_the_hit_point():
    """``_hit_face_k`` / ``_face_uv`` against the nearest-hit distance: the face's box is the hit
    box, the hit point (numpy, float64, from t) lies on that face's plane and u, v are its
    box-frame coordinates."""
    from evloc_jax.data.synthetic.render import _face_uv_j, _hit_face_k, _nearest_hit, _rays, box_kinds

    world = build_world(CFG, 3)
    arrays = scene_arrays(world.scene)
    T = world.flight.camera_poses(np.array([0.05]))[0].astype(np.float32)
    dirs = _rays(T, np.asarray(CFG.intrinsics, np.float32), 36, 40, 2)
    o = T[:3, 3]
    t, box = (np.asarray(a) for a in _nearest_hit(arrays, o, dirs))
    k = _hit_face_k(arrays, T, dirs, box_kinds(arrays))
    u, v = (np.asarray(a, np.float64) for a in _face_uv_j(arrays, o, dirs, k))
    k = np.asarray(k)
    np.testing.assert_array_equal(k // 6, box)
    sc = world.scene
    p = np.einsum("nji,nj->ni", sc.rotation[box], o + t[:, None] * np.asarray(dirs, np.float64) - sc.center[box])
    axis, sign = (k % 6) // 2, np.where(k % 2 == 1, 1.0, -1.0)
    n = np.arange(k.size)
    np.testing.assert_allclose(p[n, axis], sign * sc.half[box, axis], atol=1e-4)
    np.testing.assert_allclose(u, np.where(axis == 0, p[:, 1], p[:, 0]), atol=1e-4)
    np.testing.assert_allclose(v, np.where(axis == 2, p[:, 1], p[:, 2]), atol=1e-4)
    assert np.unique(k).size >= 4  # several faces in view


@pytest.mark.parametrize("processes", [False, True], ids=["threads", "processes"])
def test_parallel_cameras_give_the_sequential_events(processes):
    """``simulate_cameras`` (one thread or one process per camera) hands each sink exactly the
    batches that the camera gives when simulated alone, and re-raises a camera's error and a
    sink's."""
    from evloc_jax.data.synthetic.schedule import simulate_cameras

    cfg = dataclasses.replace(CFG, duration=0.1, right_camera=True)
    world = build_world(cfg, 3)
    cams = [(np.eye(4), 5), (world.T_Cl_Cr, 6)]
    alone = []
    for T_off, seed in cams:
        got = []
        simulate_camera(world, cfg, T_off, np.random.default_rng(seed), lambda b, t, got=got: got.append((t, b)))
        alone.append(got)
    both = [[], []]
    ds = []
    stats = simulate_cameras(world, cfg, [(T, np.random.default_rng(s)) for T, s in cams],
                             [lambda b, t, i=i: both[i].append((t, b)) for i in range(2)], ds.append,
                             processes=processes)
    assert len(stats) == 2 and stats[0]["renders"] > 1
    assert abs(sum(ds) - 2 * cfg.duration) < 1e-9
    for got, want in zip(both, alone):
        assert [t for t, _ in got] == [t for t, _ in want]
        for (_, a), (_, b) in zip(got, want):
            for key in "xytp":
                np.testing.assert_array_equal(getattr(a, key), getattr(b, key))

    def bad_sink(b, t):
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        simulate_cameras(world, cfg, [(T, np.random.default_rng(s)) for T, s in cams],
                         [bad_sink, lambda b, t: None], processes=processes)
    # a camera that fails inside its thread / process: a broken rng (None has no .normal)
    with pytest.raises(AttributeError, match="normal"):
        simulate_cameras(world, cfg, [(np.eye(4), np.random.default_rng(0)), (world.T_Cl_Cr, None)],
                         [lambda b, t: None] * 2, processes=processes)


def test_camera_processes_only_for_big_sequences():
    from evloc_jax.data.synthetic.schedule import use_camera_processes

    assert use_camera_processes(SimulationConfig(duration=10), 2)  # the 10 s 320 x 240 default
    assert not use_camera_processes(SimulationConfig(duration=10), 1)
    assert not use_camera_processes(dataclasses.replace(CFG, duration=2.0), 2)
