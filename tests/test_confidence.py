"""The confidence head (models/confidence.py), its loss, freezing the flow network, the .pth
round trip, and PnP on the confident pixels only (eval.confident_share)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evloc_jax.models import EventDepthRAFT, RAFTConfig, init_variables, release
from evloc_jax.models.confidence import ConfidenceHead, top_share

SMALL = RAFTConfig(feature_dim=32, hidden_dim=16, context_dim=16, corr_levels=2,
                   context_norm="instance", encoder_widths=(16, 24, 32), confidence=True)


def test_head_puts_channel_8i_plus_j_at_pixel_8y_plus_i_8x_plus_j():
    """With a zero kernel and bias = arange(64) in the last conv, pixel (8 y + i, 8 x + j) reads
    8 i + j in every cell: the sub-pixel layout, independent of the inputs."""
    head = ConfidenceHead()
    net, corr, flow = jnp.ones((2, 3, 4, 5)), jnp.ones((2, 3, 4, 7)), jnp.zeros((2, 3, 4, 2))
    params = head.init(jax.random.PRNGKey(0), net, corr, flow)["params"]
    params = jax.tree.map(lambda x: x, params)
    params["conv3"] = {"kernel": jnp.zeros_like(params["conv3"]["kernel"]),
                       "bias": jnp.arange(64, dtype=jnp.float32)}
    out = np.asarray(head.apply({"params": params}, net, corr, flow))
    assert out.shape == (2, 24, 32)
    rows, cols = np.mgrid[0:24, 0:32]
    np.testing.assert_array_equal(out, np.broadcast_to(8 * (rows % 8) + cols % 8, out.shape))


def test_head_inputs_are_detached():
    """No gradient reaches the GRU state, the correlation or the flow through the head."""
    head = ConfidenceHead()
    rng = np.random.default_rng(0)
    net, corr, flow = (jnp.asarray(rng.normal(size=s), jnp.float32)
                       for s in ((1, 2, 3, 4), (1, 2, 3, 6), (1, 2, 3, 2)))
    params = head.init(jax.random.PRNGKey(1), net, corr, flow)
    grads = jax.grad(lambda n, c, f: head.apply(params, n, c, f).sum(), argnums=(0, 1, 2))(net, corr, flow)
    for g in grads:
        assert not np.any(np.asarray(g))
    # while the head's own parameters do get one
    g = jax.grad(lambda p: head.apply(p, net, corr, flow).sum())(params)
    assert np.abs(np.asarray(g["params"]["conv1"]["kernel"])).sum() > 0


def test_top_share_against_a_sort():
    rng = np.random.default_rng(2)
    conf = rng.normal(size=(3, 10, 12)).astype(np.float32)
    valid = rng.uniform(size=(3, 10, 12)) > 0.3
    valid[2] = False  # an empty view keeps nothing
    for share in (0.1, 0.25, 0.5, 1.0):
        keep = top_share(conf, valid, share)
        assert not np.any(keep & ~valid)
        for i in range(2):
            values = np.sort(conf[i][valid[i]])[::-1]
            n = int(np.ceil(share * len(values) - 1e-9))
            want = valid[i] & (conf[i] >= values[n - 1])  # the n most confident (no ties here)
            np.testing.assert_array_equal(keep[i], want)
        assert not keep[2].any()
    np.testing.assert_array_equal(top_share(conf, valid, 1.0), valid)
    with pytest.raises(ValueError, match="confident_share"):
        top_share(conf, valid, 0.0)


def test_confidence_loss_is_the_cross_entropy_of_accurate_pixels():
    """Against the plain formula: label = supervised and EPE < px; mean over the valid pixels."""
    from evloc_jax.training.loss import confidence_loss

    rng = np.random.default_rng(3)
    logits = rng.normal(size=(2, 4, 5)).astype(np.float32)
    flow = rng.normal(scale=4.0, size=(2, 4, 5, 2)).astype(np.float32)
    target = rng.normal(scale=4.0, size=(2, 4, 5, 2)).astype(np.float32)
    mask = rng.uniform(size=(2, 4, 5)) > 0.3
    target[~mask] = np.nan  # undefined targets must not leak
    valid = rng.uniform(size=(2, 4, 5)) > 0.2
    loss, metrics = confidence_loss(jnp.asarray(logits), jnp.asarray(flow), jnp.asarray(target),
                                    jnp.asarray(mask), jnp.asarray(valid), 3.0)
    epe = np.linalg.norm(flow - np.nan_to_num(target), axis=-1)
    label = mask & (epe < 3.0)
    p = 1.0 / (1.0 + np.exp(-logits.astype(np.float64)))
    bce = -(label * np.log(p) + (~label) * np.log(1.0 - p))
    assert float(loss) == pytest.approx(bce[valid].mean(), rel=1e-5)
    assert float(metrics["accurate"]) == pytest.approx((label & valid).sum() / valid.sum(), rel=1e-6)
    assert np.isfinite(float(loss))
    # the per-sample quantile label: below the sample's quartile of the supervised valid errors
    loss_q, metrics_q = confidence_loss(jnp.asarray(logits), jnp.asarray(flow), jnp.asarray(target),
                                        jnp.asarray(mask), jnp.asarray(valid), 3.0, 0.25)
    label = np.zeros_like(mask)
    for i in range(2):
        cut = np.quantile(epe[i][mask[i] & valid[i]], 0.25)
        label[i] = mask[i] & (epe[i] < cut)
    bce = -(label * np.log(p) + (~label) * np.log(1.0 - p))
    assert float(loss_q) == pytest.approx(bce[valid].mean(), rel=1e-5)
    assert float(metrics_q["accurate"]) == pytest.approx((label & valid).sum() / valid.sum(), rel=1e-6)


def tiny_cfg(**train):
    from evloc_jax.config import config_from_dict

    return config_from_dict({
        "seed": 0,
        "data": {"crop": [32, 48], "batch_size": 2},
        "model": {"feature_dim": 32, "hidden_dim": 16, "context_dim": 16, "corr_levels": 2,
                  "corr_radius": 2, "context_norm": "instance", "confidence": True},
        "train": {"lr": 1e-3, "iters": 2, "schedule": "constant", **train},
        "eval": {"iters": 2},
    }, "<tiny confidence config>")


def batch_of_two():
    rng = np.random.default_rng(4)
    depth = rng.uniform(0, 1, (2, 32, 48, 1)).astype(np.float32)
    depth[:, :4] = 0.0  # some empty pixels
    return {"depth": depth, "events": rng.uniform(0, 1, (2, 32, 48, 2)).astype(np.float32),
            "flow": rng.normal(scale=2.0, size=(2, 32, 48, 2)).astype(np.float32),
            "mask": rng.uniform(size=(2, 32, 48)) > 0.4}


@pytest.mark.slow
def test_freeze_flow_trains_only_the_head():
    """train.freeze_flow: after steps every flow parameter is bit-identical and the head's have
    moved, the loss is the head's; without it the head's loss is added and everything moves."""
    from evloc_jax.config import model_config
    from evloc_jax.training.state import create_train_state, seed_keys
    from evloc_jax.training.steps import make_train_step

    batch = batch_of_two()
    for freeze in (True, False):
        cfg = tiny_cfg(freeze_flow=freeze)
        model = EventDepthRAFT(model_config(cfg))
        keys = seed_keys(cfg.seed)
        state = create_train_state(model, cfg, keys["init"], train_rng=keys["train"])
        before = jax.tree.map(np.array, state.params)
        step = make_train_step(model, cfg)
        for _ in range(2):
            state, metrics = step(state, batch)
        assert bool(metrics["finite"])
        after = jax.tree.map(np.array, state.params)
        for name in before:
            moved = any(not np.array_equal(a, b) for a, b in
                        zip(jax.tree.leaves(before[name]), jax.tree.leaves(after[name])))
            assert moved == (name == "confidence_head" or not freeze), (freeze, name)
        if freeze:
            assert float(metrics["loss"]) == pytest.approx(float(metrics["confidence_loss"]))
        else:
            assert float(metrics["loss"]) == pytest.approx(
                float(metrics["flow_loss"]) + float(metrics["confidence_loss"]), rel=1e-5)


def test_pth_round_trip_keeps_the_head(tmp_path):
    """The head's weights travel in the .pth as confidence_head.*; release.load infers the head
    and gives the same flow and confidence; a model without it leaves them out."""
    model = EventDepthRAFT(SMALL)
    v = init_variables(model, jax.random.PRNGKey(8))
    path = tmp_path / "conf.pth"
    release.export(path, v, SMALL)
    sd = release.read_state_dict(path)
    assert "confidence_head.conv1.weight" in sd and "confidence_head.conv3.bias" in sd
    model2, v2 = release.load(path)
    assert model2.config.confidence
    rng = np.random.default_rng(5)
    d = jnp.asarray(rng.uniform(size=(1, 32, 32, 1)), jnp.float32)
    e = jnp.asarray(rng.uniform(size=(1, 32, 32, 2)), jnp.float32)
    a, b = model.apply(v, d, e, iters=2), model2.apply(v2, d, e, iters=2)
    assert a.confidence.shape == (1, 32, 32)
    np.testing.assert_array_equal(np.asarray(a.confidence), np.asarray(b.confidence))
    np.testing.assert_array_equal(np.asarray(a.flow_up), np.asarray(b.flow_up))
    plain = dataclasses.replace(SMALL, confidence=False)
    release.export(tmp_path / "plain.pth", init_variables(EventDepthRAFT(plain), jax.random.PRNGKey(8)), plain)
    assert not any(k.startswith("confidence_head") for k in release.read_state_dict(tmp_path / "plain.pth"))
    model3, v3 = release.load(tmp_path / "plain.pth")
    assert not model3.config.confidence and model3.apply(v3, d, e, iters=2).confidence is None


def test_config_refuses_a_share_without_the_head():
    from evloc_jax.config import config_from_dict

    with pytest.raises(ValueError, match="model.confidence"):
        config_from_dict({"eval": {"confident_share": 0.3}}, "<t>")
    with pytest.raises(ValueError, match="confident_share"):
        config_from_dict({"model": {"confidence": True}, "eval": {"confident_share": 1.5}}, "<t>")
    with pytest.raises(ValueError, match="freeze_flow"):
        config_from_dict({"train": {"freeze_flow": True}}, "<t>")


def test_localize_uses_only_the_confident_share():
    """localize(confident_share=s): PnP gets at most the s most confident depth pixels (matches
    are counted after the z-buffer, so at most that many); a model without the head refuses."""
    from evloc_jax.pose.localize import localize

    model = EventDepthRAFT(SMALL)
    v = init_variables(model, jax.random.PRNGKey(9))
    rng = np.random.default_rng(6)
    depth = rng.uniform(0.2, 0.5, (32, 32)).astype(np.float32)
    depth[:, :5] = 0.0
    events = rng.uniform(size=(32, 32, 2)).astype(np.float32)
    intr = np.float32([30.0, 30.0, 15.5, 15.5])
    _, every = localize(events, depth, intr, model, v, iters=2)
    _, some = localize(events, depth, intr, model, v, iters=2, confident_share=0.25)
    assert some["num_matches"] <= int(np.ceil(0.25 * (depth > 0).sum()))
    assert every["num_matches"] > some["num_matches"] > 0
    plain = dataclasses.replace(SMALL, confidence=False)
    v_plain = init_variables(EventDepthRAFT(plain), jax.random.PRNGKey(9))
    with pytest.raises(ValueError, match="no confidence head"):
        localize(events, depth, intr, EventDepthRAFT(plain), v_plain, iters=2, confident_share=0.5)
