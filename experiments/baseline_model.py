"""The network as it was before the speed work: the baseline of experiments/bench_model.py.

A frozen copy of the parts of evloc_jax.models (convolution, encoders, lookup, update block,
network) that the lookup, GRU, encoder and memory changes of docs/models.md ("Speed") replaced;
the parts those changes left alone (norms, the correlation volume, its pyramid and its lookup
on 5-D volumes, the convex upsampling, input checks) are the package's own, so the benchmark
can measure the old and new implementations side by side in one process, and the tests can check
that the new one gives the old one's values and gradients. ``BaselineRAFT(config)`` has exactly
the parameter tree of ``EventDepthRAFT(config)``; the OAM is the package's own (unchanged by
that work). Not used by the package.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from evloc_jax.models.config import RAFTConfig
from evloc_jax.models.corr import build_pyramid, correlation_volume, lookup  # the 5-D path
from evloc_jax.models.encoders import norm_layer
from evloc_jax.models.layers import _conv, _normal, _pair, _uniform  # unchanged helpers
from evloc_jax.models.oam import OffsetHead, warp_features
from evloc_jax.models.raft import EventDepthRAFT, RAFTOutput, coords_grid
from evloc_jax.models.upsample import convex_upsample

# ---- evloc_jax/models/layers.py as it was (the convolution) ----


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def conv2d_same(x: jax.Array, kernel: jax.Array, padding: tuple[int, int]) -> jax.Array:
    """Stride-1 convolution x (B, H, W, Cin), kernel (kh, kw, Cin, Cout) -> (B, H', W', Cout).

    The same values as ``lax.conv_general_dilated``; only the backward pass differs. Inside a
    ``lax.scan`` (RAFT's iterations) XLA's CPU backend runs the weight-gradient and input-gradient
    convolutions that autodiff emits ~20-70x slower than outside a loop (measured at 12 x 16 x 256
    -> 192: 47 ms against 2 ms per call), which made a training step ~20x its forward pass. Here
    the input gradient is a plain forward convolution with the flipped kernel and the kernel
    gradient is one matrix product per kernel tap, both of which stay fast inside loops.
    """
    return _conv(x, kernel, 1, padding)


def _conv2d_same_fwd(x, kernel, padding):
    return _conv(x, kernel, 1, padding), (x, kernel)


def _conv2d_same_bwd(padding, res, g):
    x, kernel = res
    kh, kw, _, _ = kernel.shape
    ph, pw = padding
    ho, wo = g.shape[1], g.shape[2]
    # dL/dx: correlate g with the spatially flipped kernel, in/out swapped (stride 1).
    flipped = jnp.swapaxes(kernel[::-1, ::-1], 2, 3)
    dx = _conv(g, flipped, 1, (kh - 1 - ph, kw - 1 - pw))
    # dL/dW[i, j] = sum over (b, y, x) of x_pad[b, y + i, x + j, :] (outer) g[b, y, x, :].
    xp = jnp.pad(x, ((0, 0), (ph, ph), (pw, pw), (0, 0)))
    taps = [jnp.einsum("bhwc,bhwo->co", xp[:, i:i + ho, j:j + wo], g)
            for i in range(kh) for j in range(kw)]
    dw = jnp.stack(taps).reshape(kernel.shape)
    return dx.astype(x.dtype), dw.astype(kernel.dtype)


conv2d_same.defvjp(_conv2d_same_fwd, _conv2d_same_bwd)


class Conv2d(nn.Module):
    """2-D convolution, NHWC in and out. x (B, H, W, Cin) -> (B, H', W', features)."""

    features: int
    kernel_size: int | Sequence[int] = 3
    stride: int = 1
    padding: int | Sequence[int] = 0
    weight_init: str = "torch"  # "torch" | "kaiming_out"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kh, kw = _pair(self.kernel_size)
        ph, pw = _pair(self.padding)
        cin = x.shape[-1]
        fan_in = cin * kh * kw
        bound = 1.0 / math.sqrt(fan_in)
        if self.weight_init == "kaiming_out":
            kinit = _normal(math.sqrt(2.0 / (self.features * kh * kw)))
        elif self.weight_init == "torch":
            kinit = _uniform(bound)
        else:
            raise ValueError(f"Conv2d init must be 'torch' or 'kaiming_out', got {self.weight_init!r}")
        kernel = self.param("kernel", kinit, (kh, kw, cin, self.features))
        bias = self.param("bias", _uniform(bound), (self.features,))
        if self.stride == 1:
            y = conv2d_same(x, kernel, (ph, pw))
        else:
            y = _conv(x, kernel, self.stride, (ph, pw))
        return y + bias


# ---- evloc_jax/models/encoders.py as it was ----
class ResidualBlock(nn.Module):
    """conv3x3-norm-ReLU-conv3x3-norm-ReLU + shortcut (1x1 strided conv + norm when stride 2)."""

    features: int
    stride: int = 1
    norm: str = "instance"

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        init = "kaiming_out"
        y = Conv2d(self.features, 3, self.stride, 1, init, name="conv1")(x)
        y = nn.relu(norm_layer(self.norm, "norm1")(y, train))
        y = Conv2d(self.features, 3, 1, 1, init, name="conv2")(y)
        y = nn.relu(norm_layer(self.norm, "norm2")(y, train))
        if self.stride != 1:
            x = Conv2d(self.features, 1, self.stride, 0, init, name="downsample_0")(x)
            x = norm_layer(self.norm, "norm3")(x, train)
        return nn.relu(x + y)


class BasicEncoder(nn.Module):
    """Image (B, H, W, Cin) in [-1, 1] -> features (B, H/8, W/8, out_dim)."""

    out_dim: int = 256
    norm: str = "instance"
    dropout: float = 0.0
    widths: tuple[int, int, int] = (64, 96, 128)  # stage channels at 1/2, 1/4, 1/8 (RAFT's)

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        w2, w4, w8 = self.widths
        x = Conv2d(w2, 7, 2, 3, "kaiming_out", name="conv1")(x)
        x = nn.relu(norm_layer(self.norm, "norm1")(x, train))
        for i, (dim, stride) in enumerate(((w2, 1), (w4, 2), (w8, 2)), start=1):
            x = ResidualBlock(dim, stride, self.norm, name=f"layer{i}_0")(x, train)
            x = ResidualBlock(dim, 1, self.norm, name=f"layer{i}_1")(x, train)
        x = Conv2d(self.out_dim, 1, 1, 0, "kaiming_out", name="conv2")(x)
        if self.dropout > 0.0:
            # nn.Dropout2d: whole channels are dropped (mask broadcast over H and W)
            x = nn.Dropout(self.dropout, broadcast_dims=(1, 2))(x, deterministic=not train)
        return x


# ---- evloc_jax/models/update.py as it was ----
class MotionEncoder(nn.Module):
    """corr, flow -> motion features (B, h, w, 128) = [conv(corr, flow) (126), flow (2)]."""

    @nn.compact
    def __call__(self, flow: jax.Array, corr: jax.Array) -> jax.Array:
        cor = nn.relu(Conv2d(256, 1, 1, 0, name="convc1")(corr))
        cor = nn.relu(Conv2d(192, 3, 1, 1, name="convc2")(cor))
        flo = nn.relu(Conv2d(128, 7, 1, 3, name="convf1")(flow))
        flo = nn.relu(Conv2d(64, 3, 1, 1, name="convf2")(flo))
        out = nn.relu(Conv2d(128 - 2, 3, 1, 1, name="conv")(jnp.concatenate([cor, flo], -1)))
        return jnp.concatenate([out, flow], axis=-1)


class SepConvGRU(nn.Module):
    """ConvGRU applied with 1x5 then 5x1 kernels. h (B, h, w, hidden), x (B, h, w, Cx) -> h."""

    hidden_dim: int = 128

    def _gru(self, h, x, suffix, kernel, pad):
        hx = jnp.concatenate([h, x], axis=-1)
        z = nn.sigmoid(Conv2d(self.hidden_dim, kernel, 1, pad, name=f"convz{suffix}")(hx))
        r = nn.sigmoid(Conv2d(self.hidden_dim, kernel, 1, pad, name=f"convr{suffix}")(hx))
        q = jnp.tanh(
            Conv2d(self.hidden_dim, kernel, 1, pad, name=f"convq{suffix}")(
                jnp.concatenate([r * h, x], axis=-1)
            )
        )
        return (1.0 - z) * h + z * q

    @nn.compact
    def __call__(self, h: jax.Array, x: jax.Array) -> jax.Array:
        h = self._gru(h, x, 1, (1, 5), (0, 2))  # horizontal
        return self._gru(h, x, 2, (5, 1), (2, 0))  # vertical


class FlowHead(nn.Module):
    """net (B, h, w, hidden) -> delta flow (B, h, w, 2) pixels."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.relu(Conv2d(256, 3, 1, 1, name="conv1")(x))
        return Conv2d(2, 3, 1, 1, name="conv2")(x)


class UpdateBlock(nn.Module):
    """One RAFT update: (net, inp, corr, flow) -> (net', upsampling mask (B,h,w,576), delta flow)."""

    hidden_dim: int = 128

    def setup(self):
        self.encoder = MotionEncoder()
        self.gru = SepConvGRU(self.hidden_dim)
        self.flow_head = FlowHead()
        self.mask_0 = Conv2d(256, 3, 1, 1)
        self.mask_2 = Conv2d(64 * 9, 1, 1, 0)

    def update(self, net, inp, corr, flow):
        motion = self.encoder(flow, corr)
        net = self.gru(net, jnp.concatenate([inp, motion], axis=-1))
        delta = self.flow_head(net)
        mask = 0.25 * self.mask_2(nn.relu(self.mask_0(net)))  # scaled to balance gradients
        return net, mask, delta

    def __call__(self, net, inp, corr, flow):
        return self.update(net, inp, corr, flow)


# ---- evloc_jax/models/raft.py as it was (the network; initialisation is shared) ----
class RefinementStep(UpdateBlock):
    """One iteration, the body of the scan. carry (coords1, net); broadcast pyramid, inp, coords0.

    Returns the new carry and (flow_up (B, H, W, 2), flow_low (B, h, w, 2)).
    """

    corr_radius: int = 4

    def __call__(self, carry, pyramid, inp, coords0):
        coords1, net = carry
        coords1 = jax.lax.stop_gradient(coords1)  # detached at the start of each iteration
        with jax.named_scope("corr_lookup"):
            corr = lookup(pyramid, coords1, self.corr_radius)
        net, mask, delta = self.update(net, inp, corr, coords1 - coords0)
        coords1 = coords1 + delta  # F(t+1) = F(t) + Delta(t)
        flow_low = coords1 - coords0
        with jax.named_scope("upsample"):
            flow_up = convex_upsample(flow_low, mask)
        return (coords1, net), (flow_up, flow_low)


class BaselineRAFT(nn.Module):
    """depth (B, H, W, 1) in [0, 1], events (B, H, W, C) in [0, 1] -> RAFTOutput.

    ``train=True`` uses batch statistics in the context encoder (pass ``mutable=['batch_stats']``
    to ``apply``) and dropout (``rngs={'dropout': key}`` when ``dropout > 0`` or the OAM is on).
    """

    config: RAFTConfig = RAFTConfig()

    check_inputs = EventDepthRAFT.check_inputs

    @nn.compact
    def __call__(self, depth: jax.Array, events: jax.Array, *, iters: int | None = None,
                 train: bool = False) -> RAFTOutput:
        cfg = self.config
        iters = cfg.iters if iters is None else int(iters)
        if iters < 1:
            raise ValueError(f"iters must be >= 1, got {iters}")
        self.check_inputs(depth, events)
        depth = 2.0 * depth.astype(jnp.float32) - 1.0
        events = 2.0 * events.astype(jnp.float32) - 1.0

        widths = cfg.encoder_widths
        fmap1 = BasicEncoder(cfg.feature_dim, "instance", cfg.dropout, widths, name="fnet_lidar")(depth, train)
        fmap2 = BasicEncoder(cfg.feature_dim, "instance", cfg.dropout, widths, name="fnet_event")(events, train)
        with jax.named_scope("corr_volume"):
            pyramid = build_pyramid(correlation_volume(fmap1, fmap2), cfg.corr_levels)

        ctx = BasicEncoder(cfg.hidden_dim + cfg.context_dim, cfg.context_norm, cfg.dropout, widths,
                           name="cnet")(depth, train)
        net = jnp.tanh(ctx[..., : cfg.hidden_dim])
        inp = nn.relu(ctx[..., cfg.hidden_dim:])

        b, h, w, _ = fmap1.shape
        coords0 = coords_grid(b, h, w)
        step = nn.remat(RefinementStep, prevent_cse=False) if cfg.remat else RefinementStep
        scan = nn.scan(step, variable_broadcast="params", split_rngs={"params": False},
                       in_axes=(nn.broadcast, nn.broadcast, nn.broadcast), length=iters)
        (coords1, net), (flow_up, flow_low) = scan(
            hidden_dim=cfg.hidden_dim, corr_radius=cfg.corr_radius, name="update_block")(
            (coords0, net), pyramid, inp, coords0)


        aux = None
        if cfg.oam:
            warped = warp_features(fmap1, flow_low, cfg.oam_warp)
            aux = OffsetHead(cfg.oam_dropout, name="offset_head")(warped, fmap2, train)
        return RAFTOutput(flow_up=flow_up, flow_low=flow_low[-1], aux=aux)


