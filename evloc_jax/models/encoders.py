"""RAFT's basic encoder (method.md §8), used as the two feature encoders and the context encoder.

Layout, input (B, H, W, Cin) -> output (B, H/8, W/8, out_dim):
conv 7x7 s2 -> 64, norm, ReLU; residual blocks 64, 64; 96 (s2), 96; 128 (s2), 128; conv 1x1
(the stage widths 64 / 96 / 128 are ``widths``; RAFT's and the release's are these).
Feature encoders use instance norm without affine (no parameters); the context encoder uses
batch norm. Module names follow the release's state_dict (``layer2_0`` = ``layer2.0``,
``downsample_0`` = ``downsample.0``; the shortcut's norm is ``norm3``, which the release also
stores a second time under ``downsample.1``).
"""

from __future__ import annotations

import flax.linen as nn
import jax

from evloc_jax.models.layers import BatchNorm, Conv2d, instance_norm

NORMS = ("instance", "batch")


def norm_layer(kind: str, name: str):
    """A norm applied as ``f(x, train)``: instance norm (no params) or BatchNorm named ``name``."""
    if kind == "instance":
        return lambda x, train: instance_norm(x)
    if kind == "batch":
        return BatchNorm(name=name)
    raise ValueError(f"norm must be one of {NORMS}, got {kind!r}")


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
