"""RAFT's basic update block (method.md §8): motion encoder, separable ConvGRU, flow and mask heads.

All tensors are at 1/8 resolution, NHWC: net (B, h, w, hidden) GRU state, inp (B, h, w, context)
context features, corr (B, h, w, levels*(2r+1)^2) correlation lookup, flow (B, h, w, 2) pixels.
Names match the release (``encoder.convc1``, ``gru.convz1``, ``flow_head.conv1``, ``mask.0`` ->
``mask_0``) so that weights load 1:1. Initialisation is PyTorch's default.

The GRU's gates see ``[h, inp, motion]``; the context ``inp`` is the same in every iteration, so
its share of the six gate convolutions (``context``: one convolution per GRU half, bias
included) is computed once before the iterations, and each iteration convolves only
``[h, motion]`` (z and r in one convolution) and ``[r * h, motion]`` (q). The values are those of
the single convolution over ``[h, inp, motion]`` up to float rounding (the sum is split), with
about 16 % fewer multiply-adds per iteration at the release's widths.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

from evloc_jax.models.layers import CONV_OUT, Conv2d, ConvWeights, conv2d_same

MOTION_DIM = 128  # channels of the motion features (RAFT's basic encoder: 126 + the flow's 2)


class MotionEncoder(nn.Module):
    """corr, flow -> motion features (B, h, w, 128) = [conv(corr, flow) (126), flow (2)]."""

    @nn.compact
    def __call__(self, flow: jax.Array, corr: jax.Array) -> jax.Array:
        cor = nn.relu(Conv2d(256, 1, 1, 0, name="convc1")(corr))
        cor = nn.relu(Conv2d(192, 3, 1, 1, name="convc2")(cor))
        flo = nn.relu(Conv2d(128, 7, 1, 3, name="convf1")(flow))
        flo = nn.relu(Conv2d(64, 3, 1, 1, name="convf2")(flo))
        out = nn.relu(Conv2d(MOTION_DIM - 2, 3, 1, 1, name="conv")(jnp.concatenate([cor, flo], -1)))
        return jnp.concatenate([out, flow], axis=-1)


_HALVES = ((1, (1, 5), (0, 2)), (2, (5, 1), (2, 0)))  # (suffix, kernel, padding): horizontal, vertical


class SepConvGRU(nn.Module):
    """ConvGRU applied with 1x5 then 5x1 kernels. h (B, h, w, hidden), x = [inp, motion] -> h.

    ``__call__(h, x)`` is the plain GRU; ``context(inp)`` then ``step(h, motion, ctx)`` is the same
    computation with the context's share hoisted out of the iterations."""

    hidden_dim: int = 128

    def setup(self):
        for suffix, kernel, _ in _HALVES:
            for gate in "zrq":
                setattr(self, f"conv{gate}{suffix}",
                        ConvWeights(self.hidden_dim, self._in_features, kernel))

    @property
    def _in_features(self) -> int:
        return self.hidden_dim + self.context_features + MOTION_DIM

    context_features: int = 128  # channels of ``inp``

    def _weights(self, suffix):
        return [getattr(self, f"conv{g}{suffix}")() for g in "zrq"]

    def context(self, inp: jax.Array) -> tuple[jax.Array, ...]:
        """inp (B, h, w, context) -> per half, (B, h, w, 3 * hidden): the z, r, q pre-activations'
        share of inp (bias included)."""
        hd, cd = self.hidden_dim, self.context_features
        if inp.shape[-1] != cd:
            raise ValueError(f"inp has {inp.shape[-1]} channels, the GRU expects {cd}")
        out = []
        for suffix, _, pad in _HALVES:
            w = self._weights(suffix)
            kernel = jnp.concatenate([k[:, :, hd:hd + cd] for k, _ in w], axis=-1)
            bias = jnp.concatenate([b for _, b in w])
            out.append(conv2d_same(inp, kernel, pad) + bias)
        return tuple(out)

    def step(self, h: jax.Array, motion: jax.Array, ctx: tuple[jax.Array, ...]) -> jax.Array:
        """One GRU update from the hoisted context terms ``ctx = context(inp)``."""
        hd, cd = self.hidden_dim, self.context_features
        for (suffix, _, pad), c in zip(_HALVES, ctx):
            (kz, _), (kr, _), (kq, _) = self._weights(suffix)
            own = lambda k: jnp.concatenate([k[:, :, :hd], k[:, :, hd + cd:]], axis=2)
            kzr = jnp.concatenate([own(kz), own(kr)], axis=-1)  # [h, motion] -> [z, r]
            zr = checkpoint_name(conv2d_same(jnp.concatenate([h, motion], -1), kzr, pad), CONV_OUT)
            z = nn.sigmoid(zr[..., :hd] + c[..., :hd])
            r = nn.sigmoid(zr[..., hd:] + c[..., hd:2 * hd])
            q = checkpoint_name(conv2d_same(jnp.concatenate([r * h, motion], -1), own(kq), pad),
                                CONV_OUT)
            q = jnp.tanh(q + c[..., 2 * hd:])
            h = (1.0 - z) * h + z * q
        return h

    def __call__(self, h: jax.Array, x: jax.Array) -> jax.Array:
        cd = self.context_features
        return self.step(h, x[..., cd:], self.context(x[..., :cd]))


class FlowHead(nn.Module):
    """net (B, h, w, hidden) -> delta flow (B, h, w, 2) pixels."""

    hidden_dim: int = 128

    def setup(self):
        self.conv1 = ConvWeights(256, self.hidden_dim, 3)
        self.conv2 = Conv2d(2, 3, 1, 1)

    def __call__(self, x: jax.Array) -> jax.Array:
        kernel, bias = self.conv1()
        return self.conv2(nn.relu(conv2d_same(x, kernel, (1, 1)) + bias))


class UpdateBlock(nn.Module):
    """One RAFT update: (net, inp, corr, flow) -> (net', upsampling mask (B,h,w,576), delta flow).

    The network's iterations use the split form: ``context(inp)`` once, then per iteration
    ``step(net, ctx, corr, flow) -> (net', mask, delta)``, where the flow head's first convolution
    and the mask head's (both 3x3 on net -> 256) run as one convolution -> 512."""

    hidden_dim: int = 128
    context_dim: int = 128

    def setup(self):
        self.encoder = MotionEncoder()
        self.gru = SepConvGRU(self.hidden_dim, context_features=self.context_dim)
        self.flow_head = FlowHead(self.hidden_dim)
        self.mask_0 = ConvWeights(256, self.hidden_dim, 3)
        self.mask_2 = Conv2d(64 * 9, 1, 1, 0)

    def context(self, inp):
        return self.gru.context(inp)

    def heads(self, net):
        """net -> (upsampling mask (B, h, w, 576), delta flow (B, h, w, 2))."""
        kf, bf = self.flow_head.conv1()
        km, bm = self.mask_0()
        both = conv2d_same(net, jnp.concatenate([kf, km], axis=-1), (1, 1))
        both = nn.relu(checkpoint_name(both, CONV_OUT) + jnp.concatenate([bf, bm]))
        delta = self.flow_head.conv2(both[..., :256])
        mask = 0.25 * self.mask_2(both[..., 256:])  # scaled to balance gradients
        return mask, delta

    def mask(self, net):
        """net -> the upsampling mask (B, h, w, 576) alone (the mask head of ``heads``)."""
        km, bm = self.mask_0()
        hidden = nn.relu(conv2d_same(net, km, (1, 1)) + bm)
        return 0.25 * self.mask_2(hidden)

    def step(self, net, ctx, corr, flow, *, with_mask: bool = True):
        """One iteration -> (net', mask, delta), or (net', None, delta) when ``with_mask`` is
        False (the flow head alone: a test-mode forward upsamples only the last flow)."""
        motion = self.encoder(flow, corr)
        net = self.gru.step(net, motion, ctx)
        if not with_mask:
            return net, None, self.flow_head(net)
        mask, delta = self.heads(net)
        return net, mask, delta

    def update(self, net, inp, corr, flow):
        return self.step(net, self.context(inp), corr, flow)

    def __call__(self, net, inp, corr, flow):
        return self.update(net, inp, corr, flow)
