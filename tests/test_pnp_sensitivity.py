"""experiments/pnp_sensitivity.parallax_fit and scale_parallax on fields with a known answer."""

import numpy as np
import pytest

from conftest import import_experiment  # tests/ is on sys.path (rootdir)


@pytest.fixture(scope="module")
def exp():
    return import_experiment("pnp_sensitivity")


def _field(h=20, w=28, seed=0):
    rng = np.random.default_rng(seed)
    inv = rng.uniform(0.1, 1.0, (h, w))
    mask = rng.random((h, w)) < 0.5
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    coef = np.array([[1.5, -2.0], [12.0, 7.0], [0.03, -0.01], [0.02, 0.04]])
    design = np.stack([np.ones_like(inv), inv, xs - w / 2, ys - h / 2], -1)
    return design @ coef, inv, mask, coef


def test_the_fit_recovers_the_coefficients(exp):
    flow, inv, mask, coef = _field()
    np.testing.assert_allclose(exp.parallax_fit(flow, inv, mask), coef, atol=1e-9)
    with pytest.raises(ValueError, match=">= 4 masked pixels"):
        exp.parallax_fit(flow, inv, np.zeros_like(mask))


def test_scaling_the_parallax(exp):
    flow, inv, mask, coef = _field(seed=1)
    np.testing.assert_allclose(exp.scale_parallax(flow, inv, mask, 1.0), flow, atol=1e-9)
    half = exp.scale_parallax(flow, inv, mask, 0.5)
    fit = exp.parallax_fit(half, inv, mask)
    np.testing.assert_allclose(fit[1], coef[1] * 0.5, atol=1e-9)  # b halved
    np.testing.assert_allclose(fit[2:], coef[2:], atol=1e-9)  # the affine part kept
    # the mean over the mask is kept: the constant absorbs half of b times the mean 1/d
    np.testing.assert_allclose(half[mask].mean(0), flow[mask].mean(0), atol=1e-9)
    np.testing.assert_array_equal(half[~mask], flow[~mask])  # unmasked pixels untouched
