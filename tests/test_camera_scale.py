"""pose.input_scale and experiments.diagnostics.camera_scale: the 2 x 2 pooling of the inputs and
the flow's way back to the full image, against loops written out by hand; the network predictor
on pooled inputs (localize.input_scale)."""

from types import SimpleNamespace

import numpy as np
import pytest

from evloc_jax.pose.input_scale import pool_depth, pool_events, upsample_flow
from experiments.diagnostics.camera_scale import grid_init


def test_depth_keeps_the_nearest_point_of_each_block_and_zero_where_none():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.1, 1.0, size=(2, 8, 12, 1)).astype(np.float32)
    depth[rng.uniform(size=depth.shape) < 0.6] = 0.0
    depth[0, 0:2, 0:2, 0] = 0.0  # a block without a point
    got = pool_depth(depth)
    assert got.shape == (2, 4, 6, 1) and got.dtype == np.float32
    for b in range(2):
        for i in range(4):
            for j in range(6):
                block = depth[b, 2 * i:2 * i + 2, 2 * j:2 * j + 2, 0].ravel()
                points = block[block > 0]
                assert got[b, i, j, 0] == (points.min() if points.size else 0.0)
    assert got[0, 0, 0, 0] == 0.0


def test_events_keep_the_newest_value_of_each_block():
    rng = np.random.default_rng(1)
    events = rng.uniform(size=(1, 4, 6, 2)).astype(np.float32)
    got = pool_events(events)
    for i in range(2):
        for j in range(3):
            for c in range(2):
                assert got[0, i, j, c] == events[0, 2 * i:2 * i + 2, 2 * j:2 * j + 2, c].max()


def test_a_uniform_half_image_flow_maps_to_the_same_motion_at_full_resolution():
    # 3 px right and 1 px down on the pooled image: 6 and 2 px on the full one, 0.75 and 0.25 of
    # a full-resolution 1/8 cell
    half = np.broadcast_to(np.array([3.0, 1.0], np.float32), (1, 16, 24, 2))
    full = upsample_flow(half)
    assert full.shape == (1, 32, 48, 2)
    np.testing.assert_array_equal(full[..., 0], 6.0)
    np.testing.assert_array_equal(full[..., 1], 2.0)
    cells = grid_init(half)
    assert cells.shape == (1, 4, 6, 2)
    np.testing.assert_allclose(cells[..., 0], 0.75)
    np.testing.assert_allclose(cells[..., 1], 0.25)
    # a varying flow: each cell is the mean of its 4 x 4 pooled pixels, scaled by 2 / 8
    rng = np.random.default_rng(2)
    half = rng.normal(size=(1, 8, 8, 2)).astype(np.float32)
    cells = grid_init(half)
    np.testing.assert_allclose(cells[0, 1, 0], half[0, 4:8, 0:4].reshape(-1, 2).mean(0) / 4,
                               rtol=1e-5)


class DepthFlow:
    """A stand-in network: the flow at each pixel is (10 x depth, the first event channel), so
    the input that reached it can be read back from its output. Unhashable: runs eagerly."""

    __hash__ = None

    def apply(self, variables, depth, events, iters, train):
        flow = np.concatenate([10.0 * np.asarray(depth), np.asarray(events)[..., :1]], axis=-1)
        return SimpleNamespace(flow_up=np.asarray(flow)[None])


def test_network_predictor_on_pooled_inputs_against_a_loop():
    from evloc_jax.pose.localize import LocalizeOptions, network_predictor

    rng = np.random.default_rng(3)
    depth = rng.uniform(0.1, 1.0, size=(1, 8, 12, 1)).astype(np.float32)
    depth[rng.uniform(size=depth.shape) < 0.5] = 0.0
    events = rng.uniform(size=(1, 8, 12, 2)).astype(np.float32)
    inputs = {"depth": depth, "events": events}
    plain = network_predictor(DepthFlow(), {}, 1)(inputs)
    np.testing.assert_allclose(plain[..., 0], 10.0 * depth[..., 0], rtol=1e-6)
    got = network_predictor(DepthFlow(), {}, 1, input_scale=2)(inputs)
    assert got.shape == (1, 8, 12, 2) and got.dtype == np.float32
    for y in range(8):
        for x in range(12):
            block = np.s_[0, y // 2 * 2:y // 2 * 2 + 2, x // 2 * 2:x // 2 * 2 + 2]
            points = depth[block][..., 0][depth[block][..., 0] > 0]
            nearest = points.min() if points.size else 0.0
            # the pooled image's flow, twice as long in full-resolution pixels
            assert got[0, y, x, 0] == pytest.approx(2 * 10.0 * nearest, rel=1e-6)
            assert got[0, y, x, 1] == pytest.approx(2 * events[block][..., 0].max(), rel=1e-6)
    with pytest.raises(ValueError, match="cannot be pooled 3 x 3"):
        network_predictor(DepthFlow(), {}, 1, input_scale=3)(inputs)
    with pytest.raises(ValueError, match="localize.input_scale = 0 must be >= 1"):
        LocalizeOptions(input_scale=0)
