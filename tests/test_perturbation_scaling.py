"""experiments.diagnostics.perturbation_scaling.affine_residual on fields with a known answer."""

import numpy as np
import pytest

from experiments.diagnostics.perturbation_scaling import affine_residual


def _grid(h, w):
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    return xs - w / 2, ys - h / 2


def test_rotation_scale_and_shift_are_recovered():
    h, w = 24, 32
    x, y = _grid(h, w)
    mask = np.random.default_rng(0).random((h, w)) < 0.3
    theta, s, shift = np.radians(2.0), 0.03, (1.5, -0.5)
    # points rotated by theta (x towards y) and scaled by (1 + s) about the centre, then shifted
    c, si = np.cos(theta), np.sin(theta)
    u = (1 + s) * (c * x - si * y) - x + shift[0]
    v = (1 + s) * (si * x + c * y) - y + shift[1]
    dx, dy, rot, scale = affine_residual(np.stack([u, v], -1), mask)
    # mean over the mask includes the affine part at the masked pixels' mean position
    np.testing.assert_allclose([dx, dy], [u[mask].mean(), v[mask].mean()], atol=1e-9)
    assert rot == pytest.approx(np.degrees(np.arcsin((1 + s) * si)), abs=1e-9)
    assert scale == pytest.approx((1 + s) * c - 1, abs=1e-9)


def test_a_pure_shift_has_no_rotation_or_scale():
    mask = np.zeros((10, 12), bool)
    mask[2:8, 3:9] = True
    field = np.zeros((10, 12, 2))
    field[..., 0], field[..., 1] = 2.0, -3.0
    assert affine_residual(field, mask) == pytest.approx((2.0, -3.0, 0.0, 0.0), abs=1e-9)


def test_too_few_pixels_are_refused():
    mask = np.zeros((4, 4), bool)
    mask[0, 0] = mask[1, 1] = True
    with pytest.raises(ValueError, match=">= 3 masked pixels"):
        affine_residual(np.zeros((4, 4, 2)), mask)
