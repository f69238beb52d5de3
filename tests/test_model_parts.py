"""Unit tests of the network's parts against plain-numpy references written here."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evloc_jax.models.corr import build_pyramid, correlation_volume, lookup
from evloc_jax.models.layers import BatchNorm, Conv2d, instance_norm
from evloc_jax.models.oam import oam_fc_inputs, oam_feature_size, warp_features
from evloc_jax.models.upsample import convex_upsample


def bilinear_zero(img, x, y):
    """Slow reference: bilinear sample of img (H, W) at float (x, y), zero outside."""
    h, w = img.shape
    x0, y0 = math.floor(x), math.floor(y)
    val = 0.0
    for yy in (y0, y0 + 1):
        for xx in (x0, x0 + 1):
            if 0 <= xx < w and 0 <= yy < h:
                val += (1 - abs(x - xx)) * (1 - abs(y - yy)) * img[yy, xx]
    return val


def test_lookup_matches_slow_bilinear_sampler():
    rng = np.random.default_rng(0)
    b, h, w, h2, w2, c, r, levels = 2, 3, 4, 8, 10, 5, 2, 3
    f1 = rng.normal(size=(b, h, w, c)).astype(np.float32)
    f2 = rng.normal(size=(b, h2, w2, c)).astype(np.float32)
    coords = rng.uniform(-3, 12, size=(b, h, w, 2)).astype(np.float32)
    coords[0, 0, 0] = [2.0, 3.0]  # an integer position
    pyr = build_pyramid(correlation_volume(jnp.asarray(f1), jnp.asarray(f2)), levels)
    got = np.asarray(lookup(pyr, jnp.asarray(coords), r))
    k = 2 * r + 1
    assert got.shape == (b, h, w, levels * k * k)
    # numpy reference: volume, 2x2 average pooling, then sampling with x offset on the first axis
    vol = np.einsum("bhwc,bijc->bhwij", f1, f2) / np.sqrt(c)
    vols = [vol]
    for _ in range(levels - 1):
        v = vols[-1]
        hh, ww = v.shape[-2] // 2, v.shape[-1] // 2
        vols.append(v[..., : 2 * hh, : 2 * ww].reshape(b, h, w, hh, 2, ww, 2).mean((4, 6)))
    for bi in range(b):
        for yi in range(h):
            for xi in range(w):
                for lvl in range(levels):
                    cx, cy = coords[bi, yi, xi] / 2**lvl
                    for a in range(k):
                        for bb in range(k):
                            ref = bilinear_zero(vols[lvl][bi, yi, xi], cx + a - r, cy + bb - r)
                            ch = lvl * k * k + a * k + bb
                            assert abs(got[bi, yi, xi, ch] - ref) < 1e-4, (bi, yi, xi, lvl, a, bb)


def test_convex_upsample_of_constant_flow_is_8_times_it():
    rng = np.random.default_rng(1)
    flow = np.broadcast_to(np.array([1.5, -0.25], np.float32), (2, 3, 4, 2))
    mask = rng.normal(size=(2, 3, 4, 576)).astype(np.float32)
    up = np.asarray(convex_upsample(jnp.asarray(flow), jnp.asarray(mask)))
    assert up.shape == (2, 24, 32, 2)
    inner = up[:, 8:16, 8:24]  # pixels whose 3x3 neighbourhood is inside the coarse grid
    np.testing.assert_allclose(inner, np.broadcast_to([12.0, -2.0], inner.shape), rtol=1e-5)


def test_convex_upsample_sub_pixel_layout():
    """A one-hot mask picks one neighbour: check the (k, i, j) channel layout explicitly."""
    flow = np.arange(3 * 4 * 2, dtype=np.float32).reshape(1, 3, 4, 2)
    mask = np.full((1, 3, 4, 9, 8, 8), -50.0, np.float32)
    # sub-pixel (i, j) takes neighbour k = 3 * (dy + 1) + (dx + 1) with dy = i % 3 - 1, dx = j % 3 - 1
    for i in range(8):
        for j in range(8):
            mask[..., 3 * (i % 3) + (j % 3), i, j] = 50.0
    up = np.asarray(convex_upsample(jnp.asarray(flow), jnp.asarray(mask.reshape(1, 3, 4, 576))))
    pad = np.pad(8 * flow, ((0, 0), (1, 1), (1, 1), (0, 0)))
    for y in range(3):
        for x in range(4):
            for i in range(8):
                for j in range(8):
                    ref = pad[0, y + 1 + i % 3 - 1, x + 1 + j % 3 - 1]
                    np.testing.assert_allclose(up[0, 8 * y + i, 8 * x + j], ref, atol=1e-4)


def test_instance_norm_matches_numpy():
    x = np.random.default_rng(2).normal(3.0, 2.0, size=(2, 5, 6, 3)).astype(np.float32)
    ref = (x - x.mean((1, 2), keepdims=True)) / np.sqrt(x.var((1, 2), keepdims=True) + 1e-5)
    np.testing.assert_allclose(np.asarray(instance_norm(jnp.asarray(x))), ref, atol=1e-5)


def test_batch_norm_pytorch_semantics():
    rng = np.random.default_rng(3)
    x = rng.normal(1.0, 3.0, size=(2, 4, 5, 3)).astype(np.float32)
    bn = BatchNorm()
    v = bn.init(jax.random.PRNGKey(0), jnp.asarray(x), train=False)
    v = {"params": {"scale": jnp.array([1.0, 2.0, 0.5]), "bias": jnp.array([0.0, 1.0, -1.0])},
         "batch_stats": {"mean": jnp.array([0.1, 0.2, 0.3]), "var": jnp.array([1.0, 2.0, 3.0])}}
    y, upd = bn.apply(v, jnp.asarray(x), train=True, mutable=["batch_stats"])
    m, var = x.mean((0, 1, 2)), x.var((0, 1, 2))
    ref = (x - m) / np.sqrt(var + 1e-5) * [1.0, 2.0, 0.5] + [0.0, 1.0, -1.0]
    np.testing.assert_allclose(np.asarray(y), ref, atol=1e-5)
    n = x.size // 3
    np.testing.assert_allclose(upd["batch_stats"]["mean"], 0.9 * np.array([0.1, 0.2, 0.3]) + 0.1 * m,
                               rtol=1e-5)
    np.testing.assert_allclose(upd["batch_stats"]["var"],
                               0.9 * np.array([1.0, 2.0, 3.0]) + 0.1 * var * n / (n - 1), rtol=1e-5)
    y_eval = bn.apply(v, jnp.asarray(x), train=False)
    ref_eval = (x - [0.1, 0.2, 0.3]) / np.sqrt(np.array([1.0, 2.0, 3.0]) + 1e-5)
    np.testing.assert_allclose(np.asarray(y_eval), ref_eval * [1.0, 2.0, 0.5] + [0.0, 1.0, -1.0],
                               atol=1e-5)


def test_conv2d_matches_numpy_cross_correlation():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(1, 7, 6, 2)).astype(np.float32)
    conv = Conv2d(3, (3, 5), stride=2, padding=(1, 2))
    v = conv.init(jax.random.PRNGKey(0), jnp.asarray(x))
    k, bias = np.asarray(v["params"]["kernel"]), np.asarray(v["params"]["bias"])
    y = np.asarray(conv.apply(v, jnp.asarray(x)))
    xp = np.pad(x, ((0, 0), (1, 1), (2, 2), (0, 0)))
    oh, ow = (7 + 2 - 3) // 2 + 1, (6 + 4 - 5) // 2 + 1
    assert y.shape == (1, oh, ow, 3)
    for i in range(oh):
        for j in range(ow):
            patch = xp[0, 2 * i : 2 * i + 3, 2 * j : 2 * j + 5]
            np.testing.assert_allclose(y[0, i, j], np.einsum("hwc,hwco->o", patch, k) + bias,
                                       atol=1e-5)


@pytest.mark.parametrize("mode", ["exact", "release"])
def test_warp_features_matches_slow_sampler(mode):
    rng = np.random.default_rng(5)
    b, h, w, c = 2, 5, 7, 3
    fmap = rng.normal(size=(b, h, w, c)).astype(np.float32)
    flow = rng.uniform(-2, 2, size=(2, b, h, w, 2)).astype(np.float32)
    flow[0, 0, 1, 1] = [1.0, 2.0]  # integer shift: copies a pixel
    got = np.asarray(warp_features(jnp.asarray(fmap), jnp.asarray(flow), mode))
    for t in range(2):
        for bi in range(b):
            for y in range(h):
                for x in range(w):
                    sx, sy = x + flow[t, bi, y, x, 0], y + flow[t, bi, y, x, 1]
                    if mode == "release":
                        sx, sy = sx * w / (w - 1) - 0.5, sy * h / (h - 1) - 0.5
                    inside = bilinear_zero(np.ones((h, w)), sx, sy)
                    for ch in range(c):
                        ref = bilinear_zero(fmap[bi, ..., ch], sx, sy) if inside >= 0.9999 else 0.0
                        assert abs(got[t, bi, y, x, ch] - ref) < 1e-5
    if mode == "exact":
        np.testing.assert_allclose(got[0, 0, 1, 1], fmap[0, 3, 2], atol=1e-6)


def test_oam_sizes():
    assert oam_feature_size(600, 960) == (19, 30)
    assert oam_fc_inputs(600, 960) == 19 * 30 * 19 * 30
    assert oam_feature_size(64, 96) == (2, 3)


def test_offset_head_matches_numpy_composition():
    """OAM head: convs (checked above) then correlation order (h1, w1, h2, w2), / sqrt(1024),
    FC layers, LeakyReLU(0.1), tanh scaling; recomputed here in numpy from the same params."""
    from evloc_jax.models.oam import OffsetHead

    rng = np.random.default_rng(6)
    t, b, h, w, c = 2, 1, 4, 6, 8
    warped = jnp.asarray(rng.normal(size=(t, b, h, w, c)), jnp.float32)
    f2 = jnp.asarray(rng.normal(size=(b, h, w, c)), jnp.float32)
    head = OffsetHead()
    v = head.init(jax.random.PRNGKey(0), warped, f2)
    p = v["params"]
    out = np.asarray(head.apply(v, warped, f2))
    assert out.shape == (t, b, 6)

    def branch(x, c1, c2):
        y = Conv2d(512, 3, 2, 1).apply({"params": p[c1]}, x)
        y = np.maximum(np.asarray(instance_norm(y)), 0)
        return np.asarray(Conv2d(1024, 3, 2, 1).apply({"params": p[c2]}, jnp.asarray(y)))

    a = branch(warped.reshape(t * b, h, w, c), "conva1", "conva2").reshape(t, b, 1, 2, 1024)
    e = branch(f2, "convb1", "convb2")  # (b, 1, 2, 1024)
    corr = np.zeros((t, b, 2, 2))
    for i in range(2):  # flattened index = pos1 * 2 + pos2, pos = row * 2 + col (1 x 2 maps)
        for j in range(2):
            corr[:, :, i, j] = (a[:, :, 0, i] * e[None, :, 0, j]).sum(-1) / 32.0
    x = corr.reshape(t, b, 4)
    lrelu = lambda z: np.where(z > 0, z, 0.1 * z)
    lin = lambda z, n: z @ np.asarray(p[n]["kernel"]) + np.asarray(p[n]["bias"])
    x = lrelu(lin(x, "fc1"))
    tr = 0.1 * np.tanh(lin(lrelu(lin(x, "fc1_trasl")), "fc2_trasl"))
    rot = np.pi / 180 * np.tanh(lin(lrelu(lin(x, "fc1_rot")), "fc2_rot"))
    np.testing.assert_allclose(out, np.concatenate([tr, rot], -1), rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("kernel,padding", [((3, 3), (1, 1)), ((1, 5), (0, 2)), ((5, 1), (2, 0)),
                                            ((7, 7), (3, 3)), ((1, 1), (0, 0)), ((3, 3), (0, 0))])
def test_conv2d_same_gradients_equal_autodiff_of_lax_conv(kernel, padding):
    """The hand-written backward of the stride-1 convolution (fast inside scans on CPU) gives
    the gradients that autodiff of lax.conv_general_dilated gives, inside a scan as well."""
    from jax import lax

    from evloc_jax.models.layers import conv2d_same

    kx, kw, kg = jax.random.split(jax.random.PRNGKey(7), 3)
    x = jax.random.normal(kx, (2, 9, 11, 5))
    w = jax.random.normal(kw, (*kernel, 5, 4))
    ph, pw = padding

    def ref(x, w):
        return lax.conv_general_dilated(x, w, (1, 1), ((ph, ph), (pw, pw)),
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))

    out_shape = ref(x, w).shape
    g = jax.random.normal(kg, out_shape)

    def scanned(conv):
        def loss(x, w):
            def body(c, _):
                return c, jnp.sum(conv(x + c, w) * g)
            return jax.lax.scan(body, 0.0, None, length=2)[1].sum()
        return loss

    np.testing.assert_allclose(conv2d_same(x, w, padding), ref(x, w), rtol=1e-5, atol=1e-5)
    want = jax.grad(scanned(ref), argnums=(0, 1))(x, w)
    got = jax.grad(scanned(lambda a, b: conv2d_same(a, b, padding)), argnums=(0, 1))(x, w)
    for a, b in zip(got, want):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * float(jnp.abs(b).max()))
