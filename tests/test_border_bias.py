"""experiments/border_bias: the border means and the leaving-pixel statistics on known fields."""

import numpy as np
import pytest
from conftest import import_experiment  # tests/ is on sys.path (rootdir)


@pytest.fixture(scope="module")
def border_bias():
    return import_experiment("border_bias")


def test_border_means_of_a_contraction(border_bias):
    # a contraction towards the centre: flow = -0.1 * (position - centre)
    h, w = 20, 30
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    flow = np.stack([-0.1 * (uu - (w - 1) / 2), -0.1 * (vv - (h - 1) / 2)], -1)[None]
    mask = np.ones((1, h, w), bool)
    left, right, top, bottom = border_bias.border_means(flow, mask, 3)
    # columns 0..2 sit 14.5, 13.5, 12.5 px left of the centre: mean du = +1.35
    assert left == pytest.approx(1.35) and right == pytest.approx(-1.35)
    assert top == pytest.approx(0.85) and bottom == pytest.approx(-0.85)
    empty = border_bias.border_means(flow, np.zeros((1, h, w), bool), 3)
    assert all(np.isnan(x) for x in empty)


def test_leaving_pixels(border_bias):
    # every pixel's true flow is +6 px in x; the two rightmost columns leave a 4 x 10 image
    h, w = 4, 10
    kept = np.zeros((1, h, w, 2))
    kept[..., 0] = 6.0
    leaving = np.zeros((1, h, w), bool)
    leaving[:, :, 4:] = True  # u + 6 >= 10 for u >= 4
    pred = kept.copy()
    pred[0, :, 4:6, 0] = 2.0  # columns 4, 5 stop 4 px short: land inside (6, 7)
    share, epe, shortfall = border_bias.leaving_pixels(pred, kept, leaving)
    assert share == pytest.approx(100 * 8 / 24)  # 2 of 6 leaving columns land inside
    assert epe == pytest.approx(4.0)
    assert shortfall == pytest.approx(4.0 * 8 / 24)
