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
from jax.ad_checkpoint import checkpoint_name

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


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def conv2d(x: jax.Array, kernel: jax.Array, stride: int, padding: tuple[int, int]) -> jax.Array:
    """Convolution x (B, H, W, Cin), kernel (kh, kw, Cin, Cout) -> (B, H', W', Cout).

    The same values as ``lax.conv_general_dilated``; only the backward pass differs. Inside a
    ``lax.scan`` (RAFT's iterations) XLA's CPU backend runs the weight-gradient and input-gradient
    convolutions that autodiff emits ~20-70x slower than outside a loop (measured at 12 x 16 x 256
    -> 192: 47 ms against 2 ms per call), which made a training step ~20x its forward pass; and
    outside loops its weight gradient runs at ~14-35 GFLOP per CPU-second where the forward runs at
    ~80. Here the input gradient of a stride-1 convolution is a plain forward convolution with the
    flipped kernel (as fast as the forward; strided ones keep XLA's), and the kernel gradient is
    formed by matrix products (``_kernel_grad``).
    """
    return _conv(x, kernel, stride, padding)


def _conv2d_fwd(x, kernel, stride, padding):
    return _conv(x, kernel, stride, padding), (x, kernel)


def _conv2d_bwd(stride, padding, res, g):
    x, kernel = res
    kh, kw, _, _ = kernel.shape
    ph, pw = padding
    if stride == 1:  # dL/dx: correlate g with the spatially flipped kernel, in/out swapped
        flipped = jnp.swapaxes(kernel[::-1, ::-1], 2, 3)
        dx = _conv(g, flipped, 1, (kh - 1 - ph, kw - 1 - pw))
    else:
        dx = jax.vjp(lambda v: _conv(v, kernel, stride, padding), x)[1](g)[0]
    dw = _kernel_grad(x, g, kernel.shape, stride, padding)
    return dx.astype(x.dtype), dw.astype(kernel.dtype)


conv2d.defvjp(_conv2d_fwd, _conv2d_bwd)


def conv2d_same(x: jax.Array, kernel: jax.Array, padding: tuple[int, int]) -> jax.Array:
    """Stride-1 ``conv2d``: x (B, H, W, Cin), kernel (kh, kw, Cin, Cout) -> (B, H', W', Cout)."""
    return conv2d(x, kernel, 1, tuple(padding))


_CHUNK_PIXELS = 2048  # kernel gradients over more output pixels than this are formed by blocks


def _kernel_grad(x, g, kshape, stride, padding):
    """dL/dW[i, j] = sum over (b, y, x) of x_pad[b, s y + i, s x + j, :] (outer) g[b, y, x, :].

    Every product is formed as g^T P, (Cout, taps * Cin), then transposed: XLA:CPU runs that
    orientation markedly faster than P^T g (both operands are pixel-major). Up to
    ``_CHUNK_PIXELS`` output pixels: one product per tap (P = the shifted input). Beyond (the
    encoders at 1/2 and 1/4 resolution, or 600 x 960 inputs): a ``lax.scan`` over blocks of rows
    of one sample, each block's shifted inputs stacked (im2col, P of the block) and multiplied in
    cache, the products summed; ~45-60 GFLOP per CPU-second where one product per tap over all
    pixels runs at ~20-30 and XLA's own weight gradient at ~14-35 (docs/models.md, "Speed"), and
    the stacked inputs of one block at a time take little memory."""
    kh, kw, cin, cout = kshape
    ph, pw = padding
    b, ho, wo, _ = g.shape
    s = stride
    if kh == kw == 1 and ph == pw == 0 and s == 1:
        return jnp.einsum("bhwo,bhwc->oc", g, x).T.reshape(kshape)
    xp = jnp.pad(x, ((0, 0), (ph, ph), (pw, pw), (0, 0)))

    def taps(v, rows):  # v (..., rows_in, cols_in, cin) -> the kh * kw shifted, strided views
        return [v[..., i:i + s * (rows - 1) + 1:s, j:j + s * (wo - 1) + 1:s, :]
                for i in range(kh) for j in range(kw)]

    if b * ho * wo <= _CHUNK_PIXELS:
        dw = jnp.stack([jnp.einsum("bhwo,bhwc->oc", g, t) for t in taps(xp, ho)])  # (taps, O, C)
        return jnp.swapaxes(dw, 1, 2).reshape(kshape)
    rows = max(1, min(ho, _CHUNK_PIXELS // wo))
    blocks = -(-ho // rows)
    extra = blocks * rows - ho  # zero rows of g (and of x) pad the last block
    g = jnp.pad(g, ((0, 0), (0, extra), (0, 0), (0, 0)))
    rows_in = s * (rows - 1) + kh
    need = s * (blocks * rows - 1) + kh
    xp = jnp.pad(xp, ((0, 0), (0, max(0, need - xp.shape[1])), (0, 0), (0, 0)))

    def block(acc, k):
        n, r = k // blocks, (k % blocks) * rows
        xs = lax.dynamic_slice(xp, (n, s * r, 0, 0), (1, rows_in, xp.shape[2], cin))[0]
        gs = lax.dynamic_slice(g, (n, r, 0, 0), (1, rows, wo, cout))[0].reshape(-1, cout)
        patches = jnp.concatenate(taps(xs, rows), axis=-1).reshape(-1, kh * kw * cin)
        return acc + gs.T @ patches, None

    acc, _ = lax.scan(block, jnp.zeros((cout, kh * kw * cin), g.dtype), jnp.arange(b * blocks))
    return acc.T.reshape(kshape)


CONV_OUT = "evloc_conv"  # checkpoint name of every Conv2d output (remat policies save these)


def _conv_init(features: int, kh: int, kw: int, cin: int, weight_init: str):
    if weight_init == "kaiming_out":
        kinit = _normal(math.sqrt(2.0 / (features * kh * kw)))
    elif weight_init == "torch":
        kinit = _uniform(1.0 / math.sqrt(cin * kh * kw))
    else:
        raise ValueError(f"Conv2d init must be 'torch' or 'kaiming_out', got {weight_init!r}")
    return kinit, _uniform(1.0 / math.sqrt(cin * kh * kw))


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
        kinit, binit = _conv_init(self.features, kh, kw, cin, self.weight_init)
        kernel = self.param("kernel", kinit, (kh, kw, cin, self.features))
        bias = self.param("bias", binit, (self.features,))
        y = conv2d(x, kernel, self.stride, (ph, pw))
        return checkpoint_name(y + bias, CONV_OUT)


class ConvWeights(nn.Module):
    """The parameters of a ``Conv2d`` (same names, shapes and initialisation) without applying it:
    ``(kernel (kh, kw, in_features, features), bias (features,))``, for layers that combine
    kernels (models/update.py)."""

    features: int
    in_features: int
    kernel_size: int | Sequence[int] = 3
    weight_init: str = "torch"

    @nn.compact
    def __call__(self) -> tuple[jax.Array, jax.Array]:
        kh, kw = _pair(self.kernel_size)
        kinit, binit = _conv_init(self.features, kh, kw, self.in_features, self.weight_init)
        kernel = self.param("kernel", kinit, (kh, kw, self.in_features, self.features))
        return kernel, self.param("bias", binit, (self.features,))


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
