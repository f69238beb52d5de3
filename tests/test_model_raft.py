"""EventDepthRAFT: scan vs unrolled loop, no recompiles, training mode, remat, bad inputs."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evloc_jax.models import EventDepthRAFT, RAFTConfig, init_variables
from evloc_jax.models.corr import build_pyramid, correlation_volume
from evloc_jax.models.encoders import BasicEncoder
from evloc_jax.models.raft import RefinementStep, coords_grid, variable_shapes

H, W = 64, 96


def inputs(b=1, c=2, seed=0, h=H, w=W):
    rng = np.random.default_rng(seed)
    return (jnp.asarray(rng.uniform(size=(b, h, w, 1)), jnp.float32),
            jnp.asarray(rng.uniform(size=(b, h, w, c)), jnp.float32))


@pytest.fixture(scope="module")
def small():
    model = EventDepthRAFT(RAFTConfig())
    variables = init_variables(model, jax.random.PRNGKey(0))
    return model, variables


_FORWARD = {}


def small_forward(v, d, e):
    """EventDepthRAFT() with 3 iterations, compiled once for the module."""
    if "f" not in _FORWARD:
        model = EventDepthRAFT(RAFTConfig())
        _FORWARD["f"] = jax.jit(lambda v, d, e: model.apply(v, d, e, iters=3))
    return _FORWARD["f"](v, d, e)


def unrolled(v, depth, events, iters, init=None):
    """The network written as a python loop over separately applied parts: (flow_up, flow_low)
    of each iteration, started at c0 (+ ``init``)."""
    p, bs = v["params"], v["batch_stats"]
    f1 = BasicEncoder().apply({"params": p["fnet_lidar"]}, 2 * depth - 1)
    f2 = BasicEncoder().apply({"params": p["fnet_event"]}, 2 * events - 1)
    ctx = BasicEncoder(256, "batch").apply({"params": p["cnet"], "batch_stats": bs["cnet"]},
                                           2 * depth - 1)
    pyr = build_pyramid(correlation_volume(f1, f2), 4)
    c0 = coords_grid(1, H // 8, W // 8)
    carry = (c0 if init is None else c0 + init, jnp.tanh(ctx[..., :128]))
    step, flows = RefinementStep(), []
    for _ in range(iters):
        carry, (up, low) = step.apply({"params": p["update_block"]}, carry, pyr,
                                      jax.nn.relu(ctx[..., 128:]), c0)
        flows.append((up, low))
    return flows


def test_scan_equals_unrolled_loop(small):
    model, v = small
    depth, events = inputs()
    out = small_forward(v, depth, events)
    assert out.flow_up.shape == (3, 1, H, W, 2) and out.flow_low.shape == (1, H // 8, W // 8, 2)
    flows = unrolled(v, depth, events, 3)
    for i, (up, _) in enumerate(flows):
        np.testing.assert_allclose(out.flow_up[i], up, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(out.flow_low, flows[-1][1], rtol=1e-4, atol=1e-4)
    assert float(jnp.abs(out.flow_up).mean()) > 1e-3  # a real, non-zero flow


def test_flow_init_is_where_the_iterations_start(small):
    """``flow_init`` (1/8 grid px): the unrolled loop started at c0 + init."""
    model, v = small
    depth, events = inputs(seed=1)
    rng = np.random.default_rng(2)
    init = jnp.asarray(rng.uniform(-1.5, 1.5, size=(1, H // 8, W // 8, 2)), jnp.float32)
    out = model.apply(v, depth, events, iters=2, flow_init=init)
    flows = unrolled(v, depth, events, 2, init)
    for i, (up, _) in enumerate(flows):
        np.testing.assert_allclose(out.flow_up[i], up, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(out.flow_low, flows[-1][1], rtol=1e-4, atol=1e-4)
    zero = model.apply(v, depth, events, iters=2, flow_init=jnp.zeros_like(init))
    np.testing.assert_array_equal(zero.flow_up, model.apply(v, depth, events, iters=2).flow_up)
    assert float(jnp.abs(zero.flow_low - out.flow_low).max()) > 0.1  # the start matters
    with pytest.raises(ValueError, match=r"flow_init must be \(B, H/8, W/8, 2\)"):
        model.apply(v, depth, events, iters=2, flow_init=init[:, :-1])


def test_same_shapes_do_not_recompile(small):
    model, v = small

    @jax.jit
    @chex.assert_max_traces(n=1)
    def fwd(v, d, e):
        return model.apply(v, d, e, iters=2).flow_up

    fwd(v, *inputs(seed=1))
    fwd(v, *inputs(seed=2))  # a second trace would raise AssertionError


def test_iterations_are_one_scan(small):
    """The update block appears once in the jaxpr whatever iters is (a scan, not an unroll)."""
    model, v = small
    d, e = inputs()
    n2 = len(str(jax.make_jaxpr(lambda v: model.apply(v, d, e, iters=2))(v)))
    n8 = len(str(jax.make_jaxpr(lambda v: model.apply(v, d, e, iters=8))(v)))
    assert abs(n8 - n2) < 0.01 * n2


def test_train_mode_updates_batch_stats_and_needs_mutable(small):
    model, v = small
    d, e = inputs(b=2)
    out, upd = jax.jit(lambda v: model.apply(v, d, e, iters=1, train=True,
                                             mutable=["batch_stats"]))(v)
    old = v["batch_stats"]["cnet"]["norm1"]["mean"]
    new = upd["batch_stats"]["cnet"]["norm1"]["mean"]
    assert not np.allclose(old, new)
    assert out.flow_up.shape == (1, 2, H, W, 2)
    with pytest.raises(Exception, match="batch_stats"):
        jax.eval_shape(lambda v: model.apply(v, d, e, iters=1, train=True), v)


def test_remat_same_params_and_outputs_and_checkpoints_the_step(small):
    _, v = small
    d, e = inputs()
    plain, remat = EventDepthRAFT(RAFTConfig()), EventDepthRAFT(RAFTConfig(remat=True))
    shapes = lambda m: jax.tree_util.tree_map(lambda x: x.shape, variable_shapes(m))
    assert shapes(plain) == shapes(remat)  # same names: remat'd checkpoints load unchanged

    def grad_jaxpr(model):
        def loss(p):
            out = model.apply({"params": p, "batch_stats": v["batch_stats"]}, d, e, iters=2)
            return jnp.mean(out.flow_up)
        return str(jax.make_jaxpr(jax.grad(loss))(v["params"]))

    # both rematerialise (the encoders and the scan body keep only convolution outputs for the
    # backward pass); remat=True keeps nothing of an iteration
    assert "SaveOnlyTheseNames" in grad_jaxpr(plain) and "nothing_saveable" not in grad_jaxpr(plain)
    assert "nothing_saveable" in grad_jaxpr(remat)
    a = jax.jit(lambda v: remat.apply(v, d, e, iters=3).flow_up)(v)
    np.testing.assert_allclose(a, small_forward(v, d, e).flow_up, rtol=1e-5, atol=1e-5)


def test_encoder_dropout_is_random_in_training_only():
    model = EventDepthRAFT(RAFTConfig(dropout=0.5))
    v = init_variables(model, jax.random.PRNGKey(0))
    d, e = inputs()

    @jax.jit
    def run(v):
        ev = model.apply(v, d, e, iters=1).flow_up
        tr = [model.apply(v, d, e, iters=1, train=True, mutable=["batch_stats"],
                          rngs={"dropout": jax.random.PRNGKey(k)})[0].flow_up for k in (1, 2)]
        return ev, tr

    ev, (tr1, tr2) = run(v)
    assert not np.allclose(tr1, tr2) and not np.allclose(ev, tr1)
    with pytest.raises(Exception, match="dropout"):  # training without a dropout key
        jax.eval_shape(lambda v: model.apply(v, d, e, iters=1, train=True,
                                             mutable=["batch_stats"]), v)


def test_encoder_init_is_kaiming_fan_out(small):
    _, v = small
    k = np.asarray(v["params"]["fnet_event"]["layer3_0"]["conv2"]["kernel"])  # (3, 3, 128, 128)
    np.testing.assert_allclose(k.std(), np.sqrt(2.0 / (128 * 9)), rtol=0.05)


@pytest.mark.parametrize(
    "shape_d, shape_e, match",
    [((1, 60, 96, 1), (1, 60, 96, 2), "multiples of 8"),
     ((1, 64, 96, 1), (1, 64, 96, 3), "3 channels"),
     ((1, 64, 96, 2), (1, 64, 96, 2), "depth must be"),
     ((1, 64, 96, 1), (1, 64, 88, 2), "events must be"),
     ((1, 32, 96, 1), (1, 32, 96, 2), ">= 64")],
)
def test_bad_inputs_raise_clear_errors(small, shape_d, shape_e, match):
    model, v = small
    with pytest.raises(ValueError, match=match):
        model.apply(v, jnp.zeros(shape_d), jnp.zeros(shape_e), iters=1)


def test_bad_config_and_iters(small):
    model, v = small
    with pytest.raises(ValueError, match="iters"):
        model.apply(v, *inputs(), iters=0)
    with pytest.raises(ValueError, match="image_size"):
        RAFTConfig(image_size=(600, 962))
    with pytest.raises(ValueError, match="event_channels"):
        RAFTConfig(event_channels=0)
    with pytest.raises(ValueError, match="unknown"):
        RAFTConfig.from_dict({"event_chanels": 2})
    assert RAFTConfig.from_dict({"image_size": [64, 96], "oam": True}).image_size == (64, 96)
    oam = EventDepthRAFT(RAFTConfig(oam=True, image_size=(64, 96)))
    with pytest.raises(ValueError, match="image_size"):
        jax.eval_shape(lambda: oam.init(jax.random.PRNGKey(0), *inputs(h=64, w=128), iters=1))
