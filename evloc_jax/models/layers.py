"""Small NHWC building blocks with PyTorch semantics, so released weights load 1:1.

* ``Conv2d``: symmetric zero padding and stride as ``torch.nn.Conv2d``; kernel (kh, kw, in, out)
  (= PyTorch's (out, in, kh, kw) transposed by (2, 3, 1, 0)), bias (out,).
* ``Linear``: kernel (in, out) (= PyTorch's weight transposed), bias (out,).
* ``instance_norm``: ``torch.nn.InstanceNorm2d`` without affine and without running statistics:
  per sample and channel over H and W, biased variance, eps 1e-5.
* ``BatchNorm``: ``torch.nn.BatchNorm2d`` (eps 1e-5, momentum 0.1 in PyTorch's sense, i.e.
  running = 0.9 * running + 0.1 * batch; flax's ``momentum`` would be 0.9). The running variance is
  updated with the unbiased batch variance as PyTorch does; normalisation in training uses the
  biased one. Running statistics live in the ``batch_stats`` collection as ``mean`` and ``var``.

Initialisers follow PyTorch: ``"torch"`` is the default of nn.Conv2d / nn.Linear (weights and bias
uniform in +-1/sqrt(fan_in)); ``"kaiming_out"`` is kaiming_normal(mode='fan_out', relu) for the
weights, which RAFT's encoders use (bias keeps the default).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

EPS = 1e-5


def _uniform(bound: float):
    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def _normal(std: float):
    def init(key, shape, dtype=jnp.float32):
        return std * jax.random.normal(key, shape, dtype)

    return init


def _pair(v: int | Sequence[int]) -> tuple[int, int]:
    return (int(v), int(v)) if isinstance(v, int) else (int(v[0]), int(v[1]))


def _conv(x: jax.Array, kernel: jax.Array, stride: int, padding: tuple[int, int]) -> jax.Array:
    ph, pw = padding
    return lax.conv_general_dilated(x, kernel, window_strides=(stride, stride),
                                    padding=((ph, ph), (pw, pw)),
                                    dimension_numbers=("NHWC", "HWIO", "NHWC"))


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


class Linear(nn.Module):
    """Fully connected layer. x (..., in) -> (..., features)."""

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        bound = 1.0 / math.sqrt(x.shape[-1])
        kernel = self.param("kernel", _uniform(bound), (x.shape[-1], self.features))
        bias = self.param("bias", _uniform(bound), (self.features,))
        return x @ kernel + bias


def instance_norm(x: jax.Array) -> jax.Array:
    """Instance norm without affine: x (B, H, W, C), normalised over H, W per sample and channel."""
    mean = jnp.mean(x, axis=(1, 2), keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=(1, 2), keepdims=True)
    return (x - mean) * lax.rsqrt(var + EPS)


class BatchNorm(nn.Module):
    """Batch norm over (B, H, W) per channel, PyTorch semantics (see module docstring)."""

    momentum: float = 0.1  # PyTorch convention: weight of the new batch statistic

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        c = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,))
        bias = self.param("bias", nn.initializers.zeros, (c,))
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
        ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
        if train:
            mean = jnp.mean(x, axis=(0, 1, 2))
            var = jnp.mean(jnp.square(x - mean), axis=(0, 1, 2))
            if not self.is_initializing():
                n = x.shape[0] * x.shape[1] * x.shape[2]
                unbiased = var * (n / max(n - 1, 1))
                m = self.momentum
                ra_mean.value = (1.0 - m) * ra_mean.value + m * lax.stop_gradient(mean)
                ra_var.value = (1.0 - m) * ra_var.value + m * lax.stop_gradient(unbiased)
        else:
            mean, var = ra_mean.value, ra_var.value
        return (x - mean) * (lax.rsqrt(var + EPS) * scale) + bias
