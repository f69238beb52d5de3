"""flow_target: ground-truth flow between the initial and the true pose (method.md §6)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evloc_jax.geometry import se3
from evloc_jax.geometry.camera import Intrinsics
from evloc_jax.geometry.depth import visible_depth_map
from evloc_jax.geometry.flow_target import target_flow, target_flow_float

H, W = 40, 50
INTR = Intrinsics(60.0, 55.0, 24.5, 19.0)


def plane(z=3.0, step=1, margin=0):
    vv, uu = np.mgrid[-margin:H + margin:step, -margin:W + margin:step]
    u, v = uu.ravel() + 0.5, vv.ravel() + 0.5
    zz = np.full(u.shape, z)
    return np.stack([(u - INTR.cx) * zz / INTR.fx, (v - INTR.cy) * zz / INTR.fy, zz], 1).astype(np.float32)


def scene(seed=0, n=4000):
    """A tilted wall with a box in front of it, randomly sampled (true camera frame)."""
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(-5, W + 5, n), rng.uniform(-5, H + 5, n)
    z = 4.0 + 0.02 * u
    box = (u > 15) & (u < 30) & (v > 10) & (v < 25)
    z = np.where(box, 2.5, z)
    return np.stack([(u - INTR.cx) * z / INTR.fx, (v - INTR.cy) * z / INTR.fy, z], 1).astype(np.float32)


def test_identity_gives_zero_flow_and_empty_mask():
    pts = scene()
    out = target_flow(pts, np.ones(len(pts), bool), np.eye(4, dtype=np.float32), INTR, H, W)
    assert out.flow.shape == (H, W, 2) and out.flow.dtype == jnp.float32
    assert out.mask.shape == (H, W) and out.mask.dtype == jnp.bool_
    assert not np.any(out.mask) and not np.any(out.flow)
    depth, _ = visible_depth_map(pts, np.ones(len(pts), bool), INTR, H, W)
    np.testing.assert_array_equal(out.depth, depth)
    assert (np.asarray(out.depth) > 0).sum() > 500


def shifted_plane(Z, du, dv, margin=0):
    """(points, valid, S): the plane at depth Z (``margin`` px wider than the view on every side)
    and a sideways translation that moves it by (du, dv) px, padded to the 4000 points of
    scene() with invalid NaN slots (shares the compiled functions)."""
    t = np.array([du * Z / INTR.fx, dv * Z / INTR.fy, 0.0])
    S = np.asarray(se3.make_transform(np.eye(3), t), np.float32)
    pts = plane(Z, margin=margin)
    valid = np.r_[np.ones(len(pts), bool), np.zeros(4000 - len(pts), bool)]
    pts = np.concatenate([pts, np.full((4000 - len(pts), 3), np.nan, np.float32)])
    return pts, valid, S


def test_pure_translation_gives_the_analytic_flow():
    Z = 3.0
    du, dv = 5, 3  # pixels: f * t / Z
    pts, valid, S = shifted_plane(Z, du, dv)
    out = target_flow(pts, valid, S, INTR, H, W)
    # X_init = X_true - t: the point at true pixel (c, r) sits at (c - 5, r - 3) initially, so the
    # initial pixels of columns 0..W-6 and rows 0..H-4 all have flow (5, 3) and nothing else does.
    expected = np.zeros((H, W), bool)
    expected[: H - dv, : W - du] = True
    np.testing.assert_array_equal(out.mask, expected)
    np.testing.assert_array_equal(np.asarray(out.flow)[expected], np.tile([du, dv], (expected.sum(), 1)))
    np.testing.assert_allclose(np.asarray(out.depth)[expected], Z, rtol=1e-6)
    fl = target_flow_float(pts, valid, S, INTR, H, W)
    np.testing.assert_array_equal(fl.mask, expected)
    np.testing.assert_allclose(np.asarray(fl.flow)[expected], np.tile([du, dv], (expected.sum(), 1)), atol=1e-4)


@pytest.mark.parametrize("seed", [0, 1])
def test_flow_agrees_with_per_point_projection(seed):
    pts = scene(seed)
    valid = np.ones(len(pts), bool)
    S = np.asarray(se3.sample_perturbation(jax.random.PRNGKey(seed), np.deg2rad(3.0), 0.2), np.float64)
    out = target_flow(pts, valid, S.astype(np.float32), INTR, H, W)
    mask, flow = np.asarray(out.mask), np.asarray(out.flow)
    assert mask.sum() > 300
    pts_init = (np.linalg.inv(S) @ np.c_[pts, np.ones(len(pts))].T).T[:, :3]
    _, idx_init = visible_depth_map(pts_init.astype(np.float32), valid, INTR, H, W)
    _, idx_true = visible_depth_map(pts, valid, INTR, H, W)
    seen_true = set(np.asarray(idx_true).ravel()) - {-1}
    rows, cols = np.nonzero(mask)
    for r, c in zip(rows, cols):
        i = int(idx_init[r, c])
        assert i in seen_true  # visible in both views
        x, y, z = pts[i].astype(np.float64)
        ut, vt = int(INTR.fx * x / z + INTR.cx), int(INTR.fy * y / z + INTR.cy)
        assert (ut - c, vt - r) == tuple(flow[r, c])
    assert np.all(flow[~mask] == 0)  # small perturbation: no flow reaches 400 px
    fl = target_flow_float(pts, valid, S.astype(np.float32), INTR, H, W)
    kept = mask & np.asarray(fl.mask)
    assert np.abs(np.asarray(fl.flow)[kept] - flow[kept]).max() < 1.0 + 1e-4  # truncation only


def test_float_flow_gradient_matches_finite_differences():
    with jax.enable_x64(True):  # local to this test
        pts = jnp.asarray(scene(2, n=600), jnp.float64)
        valid = jnp.ones(len(pts), bool)
        w = jnp.asarray(np.random.default_rng(0).normal(size=(H, W, 2)))
        p0 = jnp.array([0.05, -0.03, 0.02, 0.01, -0.02, 0.015], jnp.float64)

        def f(p):
            return jnp.sum(w * target_flow_float(pts, valid, se3.params_to_transform(p), INTR, H, W).flow)

        g = jax.grad(f)(p0)
        eps = 1e-6
        fd = np.array([(f(p0 + eps * e) - f(p0 - eps * e)) / (2 * eps) for e in np.eye(6)])
        assert np.all(np.isfinite(g)) and np.abs(g).max() > 1.0
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-4)
        # NaN in padded (invalid) slots changes neither the flow nor the gradient (no NaN leak).
        pts_nan = pts.at[0].set(jnp.nan).at[7].set(jnp.nan)
        valid_nan = valid.at[0].set(False).at[7].set(False)
        def loss(p):
            return jnp.sum(w * target_flow_float(pts_nan, valid_nan, se3.params_to_transform(p), INTR, H, W).flow)

        g_nan = jax.grad(loss)(p0)
        assert np.all(np.isfinite(g_nan))


def test_empty_view_and_vmap():
    pts = scene()
    pts[:, 2] *= -1  # everything behind the camera
    out = target_flow(pts, np.ones(len(pts), bool), np.eye(4, dtype=np.float32), INTR, H, W)
    assert not np.any(out.mask) and not np.any(out.depth) and not np.any(out.flow)
    pts = scene(1)
    S = jax.vmap(lambda k: se3.sample_perturbation(k, 0.05, 0.3))(jax.random.split(jax.random.PRNGKey(0), 2))
    batched = jax.vmap(lambda s: target_flow(pts, np.ones(len(pts), bool), s, INTR, H, W))(S)
    assert batched.flow.shape == (2, H, W, 2)
    single = target_flow(pts, np.ones(len(pts), bool), S[1], INTR, H, W)
    np.testing.assert_array_equal(batched.flow[1], single.flow)
    np.testing.assert_array_equal(batched.mask[1], single.mask)


def test_bad_input():
    pts = scene()
    ok = np.ones(len(pts), bool)
    bad_S = np.eye(4, dtype=np.float32)
    bad_S[0, 0] = 2.0
    with pytest.raises(ValueError, match="perturbation S"):
        target_flow(pts, ok, bad_S, INTR, H, W)
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        target_flow(pts, ok, np.stack([np.eye(4)] * 2), INTR, H, W)
    nan = pts.copy()
    nan[3, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        target_flow_float(nan, ok, np.eye(4), INTR, H, W)
    with pytest.raises(ValueError, match="empty"):
        target_flow(np.zeros((0, 3), np.float32), np.zeros(0, bool), np.eye(4), INTR, H, W)
    with pytest.raises(ValueError, match="fy must be > 0"):
        target_flow(pts, ok, np.eye(4), Intrinsics(60.0, 0.0, 24.5, 19.0), H, W)
