"""The fast network computes what the plain one computes: values and gradients.

``experiments.baseline_model.BaselineRAFT`` is the network written the obvious way (autodiff
everywhere, the 5-D correlation volume pooled level by level, the GRU gates convolved whole at
every iteration). ``EventDepthRAFT`` replaces its backward passes by hand-written ones, computes
the pyramid from pooled features and the context's share of the gates once (docs/models.md,
"Speed"); on the same variables and batch both must give the same flows and the same gradients.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from evloc_jax.models import EventDepthRAFT, RAFTConfig, init_variables
from evloc_jax.models.layers import conv2d
from experiments.baseline_model import BaselineRAFT


def _sequence_loss(flow_up, flow, mask):
    """The training loss written out: gamma^(n-1-i) weighted mean L1 over the valid pixels."""
    n = flow_up.shape[0]
    weights = 0.8 ** jnp.arange(n - 1, -1, -1, dtype=jnp.float32)
    err = jnp.abs(flow_up - flow[None]).sum(-1)  # (n, B, H, W)
    per_iter = (err * mask[None]).sum((1, 2, 3)) / jnp.maximum(mask.sum(), 1)
    return (weights * per_iter).sum()


@pytest.mark.parametrize("oam", [False, True])
def test_fast_network_equals_plain_network_values_and_gradients(oam):
    cfg = RAFTConfig(feature_dim=32, hidden_dim=16, context_dim=16, corr_levels=2, corr_radius=2,
                     encoder_widths=(16, 24, 32), event_channels=3, image_size=(32, 48),
                     oam=oam, dropout=0.0, oam_dropout=0.0)
    fast, plain = EventDepthRAFT(cfg), BaselineRAFT(cfg)
    variables = init_variables(fast, jax.random.PRNGKey(3))
    rng = np.random.default_rng(0)
    depth = jnp.asarray(rng.uniform(size=(2, 32, 48, 1)), jnp.float32)
    events = jnp.asarray(rng.uniform(size=(2, 32, 48, 3)), jnp.float32)
    flow = jnp.asarray(rng.normal(0, 3, size=(2, 32, 48, 2)), jnp.float32)
    mask = jnp.asarray(rng.uniform(size=(2, 32, 48)) < 0.4, jnp.float32)

    def loss(model):
        def f(params):
            out, _ = model.apply({"params": params, "batch_stats": variables["batch_stats"]},
                                 depth, events, iters=3, train=True, mutable=["batch_stats"])
            total = _sequence_loss(out.flow_up, flow, mask)
            if oam:
                total = total + jnp.sum(out.aux ** 2)
            return total, out
        return jax.jit(jax.value_and_grad(f, has_aux=True))

    (l_fast, out_fast), g_fast = loss(fast)(variables["params"])
    (l_plain, out_plain), g_plain = loss(plain)(variables["params"])
    np.testing.assert_allclose(out_fast.flow_up, out_plain.flow_up, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(l_fast, l_plain, rtol=1e-5)
    flat_fast = jax.tree_util.tree_leaves_with_path(g_fast)
    flat_plain = dict(jax.tree_util.tree_leaves_with_path(g_plain))
    assert len(flat_fast) == len(flat_plain)
    for path, a in flat_fast:
        b = np.asarray(flat_plain[path])
        # 1e-6: biases before an instance norm have a zero gradient, both give float noise
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=2e-4 * float(np.abs(b).max()) + 1e-6,
                                   err_msg=jax.tree_util.keystr(path))


@pytest.mark.parametrize("shape,kernel,stride,padding", [
    ((1, 130, 70, 3), (7, 7), 2, (3, 3)),   # the encoders' first layer, row blocks (> 2048 px)
    ((2, 20, 18, 4), (3, 3), 2, (1, 1)),    # a strided residual block, one product per tap
    ((1, 80, 60, 5), (3, 3), 1, (1, 1)),    # stride 1, row blocks
    ((2, 9, 11, 6), (1, 1), 2, (0, 0)),     # a strided 1x1 downsampling convolution
])
def test_conv2d_gradients_equal_autodiff(shape, kernel, stride, padding):
    """conv2d's hand-written backward against autodiff of lax.conv_general_dilated."""
    kx, kw, kg = jax.random.split(jax.random.PRNGKey(11), 3)
    x = jax.random.normal(kx, shape)
    w = jax.random.normal(kw, (*kernel, shape[-1], 7))
    ph, pw = padding

    def ref(x, w):
        return lax.conv_general_dilated(x, w, (stride, stride), ((ph, ph), (pw, pw)),
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))

    g = jax.random.normal(kg, ref(x, w).shape)
    np.testing.assert_allclose(conv2d(x, w, stride, padding), ref(x, w), rtol=1e-5, atol=1e-4)
    want = jax.grad(lambda a, b: jnp.sum(ref(a, b) * g), argnums=(0, 1))(x, w)
    got = jax.grad(lambda a, b: jnp.sum(conv2d(a, b, stride, padding) * g), argnums=(0, 1))(x, w)
    for a, b in zip(got, want):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * float(jnp.abs(b).max()))


@pytest.mark.parametrize("oam", [False, True])
def test_last_flow_alone_equals_the_last_of_all(oam):
    """A test-mode forward that upsamples only the last iteration gives that iteration's flow
    (and the same low-resolution flow and OAM output) as the forward that upsamples all."""
    cfg = RAFTConfig(feature_dim=32, hidden_dim=16, context_dim=16, corr_levels=2, corr_radius=2,
                     encoder_widths=(16, 24, 32), event_channels=2, image_size=(32, 40), oam=oam)
    model = EventDepthRAFT(cfg)
    variables = init_variables(model, jax.random.PRNGKey(5))
    rng = np.random.default_rng(1)
    depth = jnp.asarray(rng.uniform(size=(2, 32, 40, 1)), jnp.float32)
    events = jnp.asarray(rng.uniform(size=(2, 32, 40, 2)), jnp.float32)
    every = model.apply(variables, depth, events, iters=4)
    last = model.apply(variables, depth, events, iters=4, every_iteration=False)
    assert every.flow_up.shape == (4, 2, 32, 40, 2) and last.flow_up.shape == (1, 2, 32, 40, 2)
    assert float(jnp.abs(every.flow_up[-1] - every.flow_up[-2]).max()) > 1e-4  # they move
    np.testing.assert_allclose(last.flow_up[0], every.flow_up[-1], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(last.flow_low, every.flow_low, rtol=1e-6, atol=1e-6)
    if oam:
        np.testing.assert_allclose(last.aux, every.aux, rtol=1e-6, atol=1e-7)


def test_flop_count_of_a_convolution_in_a_scan_and_its_gradient():
    """experiments.flops against the count worked by hand: a 3 x 3 convolution 4 -> 5 channels
    at 6 x 7 (stride 1, padded) in a scan of length 3, then a (6 x 7 x 5) . (5 x 2) product."""
    from experiments.flops import count_flops

    def f(x, k, m):
        y, _ = lax.scan(lambda c, _: (conv2d(c, k, 1, (1, 1)), None), x, None, length=3)
        return jnp.sum(y @ m)

    x = jnp.ones((1, 6, 7, 4))
    k, m = jnp.ones((3, 3, 4, 4)) * 0.1, jnp.ones((4, 2))
    conv = 2 * (6 * 7 * 4) * 9 * 4  # output elements x taps x input channels, multiply + add
    dot = 2 * (6 * 7 * 2) * 4
    assert count_flops(f, x, k, m) == 3 * conv + dot
    # the gradient: the forward, then per iteration the input gradient (a convolution with the
    # flipped kernel, the same work) and the kernel gradient (9 taps of a (4 x 42) . (42 x 4)
    # product: the same work again), and the product's two gradients
    grads = jax.grad(f, argnums=(1, 2))
    assert count_flops(grads, x, k, m) == 3 * conv + dot + 3 * 2 * conv + 2 * dot


def test_operations_of_a_step_with_their_counts_and_standalone_times():
    """experiments.flops.arithmetic_ops finds the scan's convolution once per iteration and the
    product once; standalone_seconds times each alone (positive, finite)."""
    from experiments.flops import arithmetic_ops, standalone_seconds

    def f(x, k, m):
        y, _ = lax.scan(lambda c, _: (conv2d(c, k, 1, (1, 1)), None), x, None, length=3)
        return jnp.sum(y @ m)

    args = jnp.ones((1, 6, 7, 4)), jnp.ones((3, 3, 4, 4)), jnp.ones((4, 2))
    ops = arithmetic_ops(jax.make_jaxpr(f)(*args).jaxpr)
    by_kind = sorted((eqn.primitive.name, n, flops) for n, flops, eqn in ops.values())
    assert by_kind == [("conv_general_dilated", 3, 2 * 6 * 7 * 4 * 9 * 4),
                       ("dot_general", 1, 2 * 6 * 7 * 2 * 4)]
    for _, _, eqn in ops.values():
        seconds = standalone_seconds(eqn, rounds=1, repeats=2)
        assert 0 < seconds < 10
