"""experiments.diagnostics.pnp_sensitivity: parallax_fit and scale_parallax on fields with a known
answer; PnP on supervised pixels only."""

import numpy as np
import pytest

from experiments.diagnostics import pnp_sensitivity as exp


def _field(h=20, w=28, seed=0):
    rng = np.random.default_rng(seed)
    inv = rng.uniform(0.1, 1.0, (h, w))
    mask = rng.random((h, w)) < 0.5
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    coef = np.array([[1.5, -2.0], [12.0, 7.0], [0.03, -0.01], [0.02, 0.04]])
    design = np.stack([np.ones_like(inv), inv, xs - w / 2, ys - h / 2], -1)
    return design @ coef, inv, mask, coef


def test_the_fit_recovers_the_coefficients():
    flow, inv, mask, coef = _field()
    np.testing.assert_allclose(exp.parallax_fit(flow, inv, mask), coef, atol=1e-9)
    with pytest.raises(ValueError, match=">= 4 masked pixels"):
        exp.parallax_fit(flow, inv, np.zeros_like(mask))


def test_scaling_the_parallax():
    flow, inv, mask, coef = _field(seed=1)
    np.testing.assert_allclose(exp.scale_parallax(flow, inv, mask, 1.0), flow, atol=1e-9)
    half = exp.scale_parallax(flow, inv, mask, 0.5)
    fit = exp.parallax_fit(half, inv, mask)
    np.testing.assert_allclose(fit[1], coef[1] * 0.5, atol=1e-9)  # b halved
    np.testing.assert_allclose(fit[2:], coef[2:], atol=1e-9)  # the affine part kept
    # the mean over the mask is kept: the constant absorbs half of b times the mean 1/d
    np.testing.assert_allclose(half[mask].mean(0), flow[mask].mean(0), atol=1e-9)
    np.testing.assert_array_equal(half[~mask], flow[~mask])  # unmasked pixels untouched


def test_on_supervised_pixels_gives_pnp_the_supervised_pixels_only():
    """PnP sees what it saw when the depth input was cleared off the target: the same
    correspondences; the depth input itself is left alone."""
    from evloc_jax.pose.pnp import correspondences

    rng = np.random.default_rng(2)
    b, h, w = 2, 12, 16
    depth = np.where(rng.random((b, h, w, 1)) < 0.8, rng.uniform(0.1, 0.9, (b, h, w, 1)), 0)
    depth = depth.astype(np.float32)
    mask = (depth[..., 0] > 0) & (rng.random((b, h, w)) < 0.5)
    flow = rng.normal(0, 2, (b, h, w, 2)).astype(np.float32)
    batch = {"depth": depth.copy(), "mask": mask.astype(np.float32), "flow": flow}
    out = exp.on_supervised_pixels(lambda inputs: inputs["flow"])(batch)
    np.testing.assert_array_equal(np.isfinite(out).all(-1), mask)
    np.testing.assert_array_equal(out[mask], flow[mask])
    np.testing.assert_array_equal(batch["depth"], depth)
    intr = [10.0, 10.0, w / 2, h / 2]
    for j in range(b):
        cleared = np.where(mask[j], depth[j, ..., 0], 0) * 10.0
        got = correspondences(out[j], depth[j, ..., 0] * 10.0, intr)
        want = correspondences(flow[j], cleared, intr)
        assert len(want[0]) > 20
        for g, x in zip(got, want):
            np.testing.assert_array_equal(g, x)
