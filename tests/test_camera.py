"""camera: intrinsics pytree, projection, crop, mirror, undistortion."""

import jax
import numpy as np
import pytest

from evloc_jax.geometry.camera import (
    Intrinsics,
    back_project,
    check_intrinsics,
    crop,
    mirror,
    project,
    undistort_pixels,
)

INTR = Intrinsics(600.0, 610.0, 640.0, 360.0)


def test_project_analytic_and_round_trip():
    X = np.array([[1.0, -0.5, 2.0], [0.0, 0.0, 4.0]], np.float32)
    uv, z = project(X, INTR)
    np.testing.assert_allclose(uv, [[600 * 0.5 + 640, 610 * -0.25 + 360], [640, 360]], rtol=1e-6)
    np.testing.assert_allclose(z, [2.0, 4.0])
    np.testing.assert_allclose(back_project(uv, z, INTR), X, rtol=1e-6, atol=1e-6)


def test_batched_intrinsics_pytree():
    a = np.array([[500.0, 500.0, 100.0, 80.0], [300.0, 310.0, 50.0, 40.0]], np.float32)
    intr = Intrinsics.from_array(a)
    np.testing.assert_array_equal(intr.as_array(), a)
    X = np.random.default_rng(0).uniform(0.5, 3.0, size=(2, 9, 3)).astype(np.float32)
    uv, z = project(X, intr)  # fields of shape (2,) broadcast over (2, N)
    for b in range(2):
        single = Intrinsics.from_array(a[b])
        np.testing.assert_allclose(uv[b], project(X[b], single)[0], rtol=1e-6)
    uv_v, _ = jax.vmap(project)(X, intr)
    np.testing.assert_allclose(uv_v, uv, rtol=1e-6)
    np.testing.assert_allclose(back_project(uv, z, intr), X, rtol=1e-5)
    assert len(jax.tree_util.tree_leaves(intr)) == 4


def test_crop_and_mirror():
    X = np.array([[0.3, 0.2, 2.0], [-0.4, 0.1, 3.0]], np.float32)
    uv, _ = project(X, INTR)
    uv_c, _ = project(X, crop(INTR, top=60, left=160))
    np.testing.assert_allclose(uv_c, uv - np.array([160, 60]), rtol=1e-6)
    W = 1280
    uv_m, _ = project(X * np.array([-1, 1, 1], np.float32), mirror(INTR, W))
    np.testing.assert_allclose(uv_m[:, 0], W - uv[:, 0], rtol=1e-6)
    np.testing.assert_allclose(uv_m[:, 1], uv[:, 1], rtol=1e-6)


def test_check_intrinsics():
    check_intrinsics(INTR)
    with pytest.raises(ValueError, match="fx must be > 0"):
        check_intrinsics(Intrinsics(0.0, 1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="fy must be > 0"):
        check_intrinsics(Intrinsics(1.0, -5.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="not finite"):
        check_intrinsics(Intrinsics(1.0, 1.0, np.nan, 3.0))
    with pytest.raises(ValueError, match="Intrinsics"):
        check_intrinsics((1.0, 1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        Intrinsics.from_array(np.ones(3))


def _distort_radtan(xy, k1, k2, p1, p2):
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], 1)


def _distort_equidistant(xy, k1, k2, k3, k4):
    r = np.linalg.norm(xy, axis=1)
    th = np.arctan(r)
    thd = th * (1 + k1 * th**2 + k2 * th**4 + k3 * th**6 + k4 * th**8)
    return xy * (thd / np.where(r > 0, r, 1))[:, None]


@pytest.mark.parametrize("model", ["radtan", "equidistant"])
def test_undistort_inverts_the_distortion_model(model):
    rng = np.random.default_rng(0)
    if model == "radtan":  # M3ED-like
        intr, D, dist = Intrinsics(1030.0, 1030.0, 635.0, 365.0), [-0.36, 0.14, 0.001, -0.0005], _distort_radtan
        xy = rng.uniform([-0.5, -0.3], [0.5, 0.3], size=(200, 2))
    else:  # MVSEC indoor_flying left (method.md §13)
        intr = Intrinsics(226.38018519795807, 226.15002947047415, 173.6470807871759, 133.73271487507847)
        D = [-0.048031442223833355, 0.011330957517194437, -0.055378166304281135, 0.021500973881459395]
        dist = _distort_equidistant
        xy = rng.uniform([-0.7, -0.55], [0.7, 0.55], size=(200, 2))
    ideal = xy * [intr.fx, intr.fy] + [intr.cx, intr.cy]
    raw = dist(xy, *D) * [intr.fx, intr.fy] + [intr.cx, intr.cy]
    out = undistort_pixels(raw, intr, D, model=model)
    assert isinstance(out, np.ndarray) and out.shape == (200, 2)
    np.testing.assert_allclose(out, ideal, atol=2e-3)
    assert np.abs(raw - ideal).max() > 5  # the distortion is not negligible


def test_undistort_bad_input():
    with pytest.raises(ValueError, match="model"):
        undistort_pixels(np.zeros((1, 2)), INTR, [0, 0, 0, 0], model="kb8")
    with pytest.raises(ValueError, match="equidistant needs 4"):
        undistort_pixels(np.zeros((1, 2)), INTR, [0, 0, 0], model="equidistant")
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        undistort_pixels(np.zeros((3,)), INTR, [0, 0, 0, 0])
    assert undistort_pixels(np.zeros((0, 2)), INTR, [0, 0, 0, 0]).shape == (0, 2)
