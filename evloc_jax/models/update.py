"""RAFT's basic update block (method.md §8): motion encoder, separable ConvGRU, flow and mask heads.

All tensors are at 1/8 resolution, NHWC: net (B, h, w, hidden) GRU state, inp (B, h, w, context)
context features, corr (B, h, w, levels*(2r+1)^2) correlation lookup, flow (B, h, w, 2) pixels.
Names match the release (``encoder.convc1``, ``gru.convz1``, ``flow_head.conv1``, ``mask.0`` ->
``mask_0``) so that weights load 1:1. Initialisation is PyTorch's default.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from evloc_jax.models.layers import Conv2d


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
