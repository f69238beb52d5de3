"""OAM targets (method.md §6, 8) with the geometry package, and which parameters each variant trains."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import StandIn, tiny_config
from evloc_jax.geometry.camera import Intrinsics
from evloc_jax.geometry.flow_target import target_flow
from evloc_jax.geometry.se3 import invert_transform, params_to_transform, transform_to_params
from evloc_jax.training.state import create_train_state
from evloc_jax.training.steps import make_train_step, select_batch
from evloc_jax.training.targets import oam_targets

H, W = 16, 24
INTR = np.array([20.0, 20.0, 12.0, 8.0], np.float32)


def oam_batch(b=2, n=600, seed=0):
    """A slanted wall 3-5 m ahead, seen by a 16 x 24 camera, and small perturbations."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-3.0, 3.0, (b, n))
    y = rng.uniform(-2.0, 2.0, (b, n))
    points = np.stack([x, y, 4.0 + 0.3 * x], -1).astype(np.float32)
    valid = np.ones((b, n), bool)
    params = np.array([[0.1, -0.05, 0.02, 0.02, -0.03, 0.01], [-0.08, 0.04, -0.02, -0.01, 0.02, 0.03]])
    S = np.asarray(params_to_transform(jnp.asarray(params[:b], jnp.float32)))
    intr = np.tile(INTR, (b, 1))
    flows, masks = [], []
    for i in range(b):
        t = target_flow(points[i], valid[i], S[i], Intrinsics.from_array(intr[i]), H, W)
        flows.append(np.asarray(t.flow))
        masks.append(np.asarray(t.mask))
    depth = rng.uniform(0, 1, (b, H, W, 1)).astype(np.float32)
    events = rng.uniform(0, 1, (b, H, W, 2)).astype(np.float32)
    return {"depth": depth, "events": events, "flow": np.stack(flows), "mask": np.stack(masks),
            "points": points, "valid": valid, "perturbation": S, "intrinsics": intr}


@pytest.fixture(scope="module")
def batch():
    return oam_batch()


def test_zero_aux_reproduces_the_batch_target(batch):
    assert batch["mask"].sum() > 50  # the scene gives a real target
    aux = jnp.zeros((3, 2, 6))
    for mode in ("stop", "through"):
        flow, mask = oam_targets(aux, batch, mode=mode, kernel=5, threshold=3.0)
        assert flow.shape == (3, 2, H, W, 2) and mask.shape == (3, 2, H, W)
        if mode == "stop":
            np.testing.assert_array_equal(np.asarray(mask[1]), batch["mask"])
            np.testing.assert_array_equal(np.asarray(flow[2])[batch["mask"]], batch["flow"][batch["mask"]])
        else:
            # float flows: sub-pixel motion counts too, so the mask only grows; < 1 px apart
            assert np.asarray(mask[1])[batch["mask"]].all()
            assert np.abs(np.asarray(flow[2]) - batch["flow"])[batch["mask"]].max() < 1.0


def test_aux_that_undoes_the_perturbation_gives_zero_flow(batch):
    # S_gt @ T_au = I: the corrected "true" camera is the initial one, so nothing moves
    undo = transform_to_params(invert_transform(jnp.asarray(batch["perturbation"])))
    aux = jnp.stack([jnp.zeros((2, 6)), undo])
    flow, mask = oam_targets(aux, batch, mode="stop", kernel=5, threshold=3.0)
    assert np.asarray(mask[0]).sum() > 50
    assert not np.asarray(mask[1]).any()
    np.testing.assert_allclose(np.asarray(flow[1]), 0.0, atol=1e-6)


def test_missing_batch_keys_are_named(batch):
    small = {k: batch[k] for k in ("flow", "mask")}
    with pytest.raises(ValueError, match="missing: points, valid, perturbation, intrinsics"):
        oam_targets(jnp.zeros((1, 2, 6)), small, mode="stop", kernel=5, threshold=3.0)


def test_stop_trains_no_oam_head_and_through_does(batch):
    model = StandIn(oam=True)
    changed = {}
    for mode in ("stop", "through"):
        cfg = tiny_config(model={"oam": True}, train={"oam_gradient": mode})
        state = create_train_state(model, cfg, jax.random.PRNGKey(0))
        before = jax.tree.map(np.asarray, state.params)
        state, metrics = make_train_step(model, cfg)(state, select_batch(batch))
        assert np.isfinite(float(metrics["loss"]))
        delta = jax.tree.map(lambda a, b: float(np.abs(np.asarray(a) - b).max()), state.params, before)
        changed[mode] = delta
    assert changed["stop"]["aux"]["kernel"] == 0.0  # no gradient reaches the head (release)
    assert changed["through"]["aux"]["kernel"] > 0.0
    assert changed["stop"]["update"]["kernel"] > 0.0  # the flow part trains in both
