"""depth: z-buffer and occlusion filter against analytic scenes and slow numpy loops."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evloc_jax.geometry.camera import Intrinsics
from evloc_jax.geometry.depth import depth_map, occlusion_filter, visible_depth_map

H, W = 40, 50
INTR = Intrinsics(60.0, 55.0, 24.5, 19.0)


def points_at_pixels(u, v, z, intr=INTR):
    """Points whose projection is exactly (u, v) at depth z (float64 back-projection)."""
    x = (u - intr.cx) * z / intr.fx
    y = (v - intr.cy) * z / intr.fy
    return np.stack([x, y, z], 1).astype(np.float32)


def zbuffer_loop(points, valid, intr, h, w):
    """Slow reference: one point at a time, strictly nearer wins (so ties keep the first)."""
    depth = np.zeros((h, w), np.float32)
    index = -np.ones((h, w), np.int32)
    for i, (x, y, z) in enumerate(points.astype(np.float64)):
        if not valid[i] or not z > 0:
            continue
        u, v = intr.fx * x / z + intr.cx, intr.fy * y / z + intr.cy
        if not (0.1 <= u < w and 0.1 <= v < h):
            continue
        r, c = int(v), int(u)
        if index[r, c] < 0 or z < depth[r, c]:
            depth[r, c], index[r, c] = z, i
    return depth, index


def occlusion_loop(depth, intr, k, threshold):
    """Slow reference of method.md §4, per pixel and per neighbour, in float64."""
    h, w = depth.shape
    d = depth.astype(np.float64)
    out = d.copy()
    P = lambda r, c: np.array([(c - intr.cx) * d[r, c] / intr.fx, (r - intr.cy) * d[r, c] / intr.fy, d[r, c]])
    for r in range(h):
        for c in range(w):
            if d[r, c] <= 0:
                continue
            p = P(r, c)
            to_cam = -p / np.linalg.norm(p)
            best = []
            for rows, cols in (((-k, 0), (-k, 0)), ((0, k), (-k, 0)), ((-k, 0), (0, k)), ((0, k), (0, k))):
                m = -1.0
                for dy in range(rows[0], rows[1] + 1):
                    for dx in range(cols[0], cols[1] + 1):
                        rr, cc = r + dy, c + dx
                        if (dy, dx) == (0, 0) or not (0 <= rr < h and 0 <= cc < w) or d[rr, cc] <= 0:
                            continue
                        e = P(rr, cc) - p
                        m = max(m, float(to_cam @ e / np.linalg.norm(e)))
                best.append(m)
            if sum(best) >= threshold:
                out[r, c] = 0
    return out.astype(np.float32)


def test_fronto_parallel_plane_gives_analytic_depth():
    vv, uu = np.mgrid[0:H, 0:W]
    pts = points_at_pixels(uu.ravel() + 0.5, vv.ravel() + 0.5, np.full(H * W, 2.5))
    depth, index = depth_map(pts, np.ones(len(pts), bool), INTR, H, W)
    assert depth.dtype == jnp.float32 and index.dtype == jnp.int32
    # Row 0 / column 0 hold points at 0.5 >= 0.1: every pixel is covered, by its own point.
    np.testing.assert_allclose(depth, 2.5, rtol=1e-6)
    np.testing.assert_array_equal(index, np.arange(H * W).reshape(H, W))
    # A plane z = 2.5 is seen head-on: nothing is occluded.
    filtered = occlusion_filter(depth, INTR)
    np.testing.assert_array_equal(filtered, depth)


def test_pixel_bounds_of_spec4():
    # u = 0.05 is dropped (u < 0.1), u = 0.15 is kept in column 0; u = W - 0.01 is kept.
    pts = points_at_pixels(np.array([0.05, 0.15, W - 0.01, 3.5]), np.array([5.5, 6.5, 7.5, 0.05]), np.full(4, 1.0))
    _, index = depth_map(pts, np.ones(4, bool), INTR, H, W)
    assert set(np.asarray(index).ravel()) - {-1} == {1, 2}
    assert index[6, 0] == 1 and index[7, W - 1] == 2


@pytest.mark.parametrize("seed", [0, 1])
def test_zbuffer_matches_numpy_loop(seed):
    rng = np.random.default_rng(seed)
    n = 3000
    u = rng.integers(-5, W + 5, n) + rng.uniform(0.2, 0.8, n)  # away from pixel edges
    v = rng.integers(-5, H + 5, n) + rng.uniform(0.2, 0.8, n)
    z = rng.uniform(0.5, 8.0, n)
    pts = points_at_pixels(u, v, z)
    pts[::17] *= -1  # some points behind the camera
    pts[5::23] = pts[4::23][: len(pts[5::23])]  # exact duplicates: ties go to the smaller index
    valid = rng.uniform(size=n) > 0.1
    depth, index = depth_map(pts, valid, INTR, H, W)
    ref_d, ref_i = zbuffer_loop(pts, valid, INTR, H, W)
    np.testing.assert_array_equal(index, ref_i)
    np.testing.assert_array_equal(depth, ref_d)


@pytest.mark.parametrize("seed,density,k,threshold", [(0, 0.3, 5, 3.0), (1, 0.6, 5, 3.0), (2, 0.3, 2, 2.5)])
def test_occlusion_filter_matches_numpy_loop(seed, density, k, threshold):
    rng = np.random.default_rng(seed)
    # A smooth surface plus noise, sparsely sampled: a mix of kept and occluded pixels.
    vv, uu = np.mgrid[0:H, 0:W]
    surface = 3.0 + 0.03 * uu + 0.5 * np.sin(vv / 6.0)
    depth = np.where(rng.uniform(size=(H, W)) < density, surface + rng.normal(0, 0.6, (H, W)), 0.0)
    depth = np.clip(depth, 0, None).astype(np.float32)
    out = occlusion_filter(depth, INTR, kernel=k, threshold=threshold)
    ref = occlusion_loop(depth, INTR, k, threshold)
    removed = (depth > 0) & (ref == 0)
    assert 0.05 < removed.sum() / (depth > 0).sum() < 0.95  # the test is not trivial
    np.testing.assert_array_equal(out, ref)


def test_plane_in_front_of_wall_hides_the_wall():
    h, w = 60, 80
    intr = Intrinsics(80.0, 80.0, 40.0, 30.0)
    vv, uu = np.mgrid[0:h, 0:w]
    wall = points_at_pixels(uu.ravel() + 0.5, vv.ravel() + 0.5, np.full(h * w, 6.0), intr)
    # A sparse small plane at 2 m in front of the wall's centre: every 3rd pixel sampled.
    pv, pu = np.mgrid[15:45:3, 20:60:3]
    plate = points_at_pixels(pu.ravel() + 0.5, pv.ravel() + 0.5, np.full(pu.size, 2.0), intr)
    pts = np.concatenate([wall, plate])
    depth, index = visible_depth_map(pts, np.ones(len(pts), bool), intr, h, w)
    raw, _ = depth_map(pts, np.ones(len(pts), bool), intr, h, w)
    raw, depth, index = np.asarray(raw), np.asarray(depth), np.asarray(index)
    inner = np.zeros((h, w), bool)
    inner[18:42, 23:57] = True  # well inside the plate
    wall_in_gaps = inner & (raw > 5.0)
    assert wall_in_gaps.sum() > 300  # the z-buffer alone lets the wall show through the gaps
    assert (depth[wall_in_gaps] > 0).mean() < 0.05  # the filter hides it
    plate_px = raw < 3.0
    assert (depth[plate_px] > 0).mean() > 0.95  # the plate itself stays
    far = np.zeros((h, w), bool)
    far[:8], far[-8:], far[:, :12], far[:, -12:] = True, True, True, True
    assert (depth[far] > 0).mean() > 0.95  # unoccluded wall stays
    np.testing.assert_array_equal(index >= 0, depth > 0)


def test_unoccluded_scene_keeps_95_percent():
    h, w = 60, 80
    intr = Intrinsics(70.0, 70.0, 40.0, 30.0)
    rng = np.random.default_rng(0)
    vv, uu = np.mgrid[0:h, 0:w]
    # A tilted, gently curved surface, sampled at 60% of the pixels with jitter inside each pixel.
    z = 3.0 + 0.02 * uu + 0.01 * vv + 0.2 * np.cos(uu / 15.0)
    keep = rng.uniform(size=(h, w)) < 0.6
    pts = points_at_pixels(uu[keep] + rng.uniform(0.2, 0.8, keep.sum()),
                           vv[keep] + rng.uniform(0.2, 0.8, keep.sum()), z[keep], intr)
    depth, _ = visible_depth_map(pts, np.ones(len(pts), bool), intr, h, w)
    raw, _ = depth_map(pts, np.ones(len(pts), bool), intr, h, w)
    assert (np.asarray(depth) > 0).sum() >= 0.95 * (np.asarray(raw) > 0).sum()


def test_empty_view_is_valid():
    pts = points_at_pixels(np.array([10.5, 20.5]), np.array([5.5, 6.5]), np.array([2.0, 3.0]))
    pts[:, 2] *= -1  # behind the camera
    depth, index = visible_depth_map(pts, np.ones(2, bool), INTR, H, W)
    assert not np.any(depth) and np.all(index == -1)
    depth, index = depth_map(pts, np.zeros(2, bool), INTR, H, W)
    assert not np.any(depth) and np.all(index == -1)


def test_vmap_and_jit_over_a_batch():
    rng = np.random.default_rng(3)
    pts = np.stack([points_at_pixels(rng.uniform(0, W, 500), rng.uniform(0, H, 500), rng.uniform(1, 5, 500))
                    for _ in range(3)])
    valid = rng.uniform(size=(3, 500)) > 0.2
    intr = Intrinsics.from_array(np.array([[60.0, 55.0, 24.5, 19.0], [50.0, 50.0, 20.0, 20.0],
                                           [70.0, 60.0, 25.0, 18.0]], np.float32))
    fn = jax.jit(jax.vmap(lambda p, m, i: visible_depth_map(p, m, i, H, W)))
    depth, index = fn(pts, valid, intr)
    assert depth.shape == (3, H, W) and index.shape == (3, H, W)
    for b in range(3):
        d1, i1 = visible_depth_map(pts[b], valid[b], Intrinsics.from_array(intr.as_array()[b]), H, W)
        np.testing.assert_array_equal(depth[b], d1)
        np.testing.assert_array_equal(index[b], i1)


def test_bad_input():
    pts = points_at_pixels(np.array([10.5, 20.5]), np.array([5.5, 6.5]), np.array([2.0, 3.0]))
    ok = np.ones(2, bool)
    nan = pts.copy()
    nan[1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        depth_map(nan, ok, INTR, H, W)
    d, _ = depth_map(nan, np.array([True, False]), INTR, H, W)  # NaN in a padded slot is fine
    assert (np.asarray(d) > 0).sum() == 1
    with pytest.raises(ValueError, match="empty"):
        depth_map(np.zeros((0, 3), np.float32), np.zeros(0, bool), INTR, H, W)
    with pytest.raises(ValueError, match="fx must be > 0"):
        depth_map(pts, ok, Intrinsics(-1.0, 55.0, 24.5, 19.0), H, W)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        depth_map(pts[:, :2], ok, INTR, H, W)
    with pytest.raises(ValueError, match="valid"):
        depth_map(pts, ok[:1], INTR, H, W)
    with pytest.raises(ValueError, match="height and width"):
        depth_map(pts, ok, INTR, 0, W)
    with pytest.raises(ValueError, match="depth must be finite"):
        occlusion_filter(np.full((H, W), np.nan, np.float32), INTR)
    with pytest.raises(ValueError, match="kernel"):
        occlusion_filter(np.zeros((H, W), np.float32), INTR, kernel=0)
