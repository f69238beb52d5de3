"""Offset alleviation module (OAM, method.md §8): an auxiliary pose head on top of RAFT.

After each iteration the depth features are warped by the current 1/8 flow; the warped depth
features (branch a) and the event features (branch b) each go through conv 3x3 s2 (pad 1) -> 512,
instance norm, ReLU, conv 3x3 s2 (pad 1) -> 1024, so (h, w) = (75, 120) becomes (38, 60) then
(19, 30). Their all-pairs correlation (dot products / sqrt(1024), as RAFT's CorrBlock.corr),
flattened in (h1, w1, h2, w2) order, feeds dropout, FC -> 512, LeakyReLU(0.1), and two branches
FC 512 -> 256, LeakyReLU, FC 256 -> 3: translation 0.1 tanh (metres), rotation (pi/180) tanh
(radians, Euler XYZ). Output [tx, ty, tz, rx, ry, rz] per sample: the raw head output. (The
release converts it into its inverse with mathutils before using it to correct the target.)
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from evloc_jax.models.layers import Conv2d, Linear, instance_norm


def oam_feature_size(height: int, width: int) -> tuple[int, int]:
    """Input image (H, W) -> spatial size of the OAM's 1024-channel maps (19, 30 at 600 x 960)."""
    h, w = height // 8, width // 8
    for _ in range(2):  # conv 3x3, stride 2, padding 1: n -> ceil(n / 2)
        h, w = (h - 1) // 2 + 1, (w - 1) // 2 + 1
    return h, w


def oam_fc_inputs(height: int, width: int) -> int:
    """First FC input size: (h4 * w4)^2 (19*30*19*30 = 324900 at 600 x 960)."""
    h, w = oam_feature_size(height, width)
    return (h * w) ** 2


def warp_features(fmap: jax.Array, flow: jax.Array, mode: str = "release") -> jax.Array:
    """Warp features by a flow, bilinear, zero where the sample is not fully inside.

    fmap (B, h, w, C); flow (T, B, h, w, 2) [du, dv] pixels -> (T, B, h, w, C).
    The output at (x, y) is fmap sampled at (x + du, y + dv) ("exact"), or, as the release
    (grid_sample, align_corners False, on a grid normalised by W-1), at
    ((x + du) * w / (w-1) - 0.5, (y + dv) * h / (h-1) - 0.5). A pixel whose four bilinear corners
    carry less than 0.9999 of in-image weight is set to 0 (the release's mask).
    """
    b, h, w, c = fmap.shape
    px = jnp.arange(w, dtype=flow.dtype)[None, None, None, :] + flow[..., 0]
    py = jnp.arange(h, dtype=flow.dtype)[None, None, :, None] + flow[..., 1]
    if mode == "release":
        px = px * (w / max(w - 1, 1)) - 0.5
        py = py * (h / max(h - 1, 1)) - 0.5
    elif mode != "exact":
        raise ValueError(f"warp mode must be 'release' or 'exact', got {mode!r}")
    x0, y0 = jnp.floor(px), jnp.floor(py)
    flat = fmap.reshape(b, h * w, c)
    bidx = jnp.arange(b)[None, :, None, None]
    out = 0.0
    inside = 0.0
    for dy in (0, 1):
        for dx in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            wgt = (1.0 - jnp.abs(px - xi)) * (1.0 - jnp.abs(py - yi))
            ok = (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
            wgt = jnp.where(ok, wgt, 0.0)
            idx = jnp.clip(yi, 0, h - 1).astype(jnp.int32) * w + jnp.clip(xi, 0, w - 1).astype(
                jnp.int32
            )
            out = out + wgt[..., None] * flat[bidx, idx]
            inside = inside + wgt
    return jnp.where((inside >= 0.9999)[..., None], out, 0.0)


class OffsetHead(nn.Module):
    """OAM head. warped (T, B, h, w, C) warped depth features, fmap2 (B, h, w, C) event features
    -> (T, B, 6) [tx, ty, tz (m), rx, ry, rz (rad)]."""

    dropout: float = 0.1

    @nn.compact
    def __call__(self, warped: jax.Array, fmap2: jax.Array, train: bool = False) -> jax.Array:
        t, b = warped.shape[:2]
        a = warped.reshape(t * b, *warped.shape[2:])
        a = Conv2d(512, 3, 2, 1, name="conva1")(a)
        a = Conv2d(1024, 3, 2, 1, name="conva2")(nn.relu(instance_norm(a)))
        # the event branch does not depend on the iteration: computed once
        e = Conv2d(512, 3, 2, 1, name="convb1")(fmap2)
        e = Conv2d(1024, 3, 2, 1, name="convb2")(nn.relu(instance_norm(e)))
        a = a.reshape(t, b, *a.shape[1:])
        corr = jnp.einsum("tbhwc,bijc->tbhwij", a, e) / math.sqrt(a.shape[-1])
        x = corr.reshape(t, b, -1)
        x = nn.Dropout(self.dropout)(x, deterministic=not train)
        x = nn.leaky_relu(Linear(512, name="fc1")(x), 0.1)
        tr = nn.leaky_relu(Linear(256, name="fc1_trasl")(x), 0.1)
        rot = nn.leaky_relu(Linear(256, name="fc1_rot")(x), 0.1)
        tr = 0.1 * jnp.tanh(Linear(3, name="fc2_trasl")(tr))
        rot = (math.pi / 180.0) * jnp.tanh(Linear(3, name="fc2_rot")(rot))
        return jnp.concatenate([tr, rot], axis=-1)
