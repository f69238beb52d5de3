"""Jitted ray caster: log intensity and depth images of a ``Scene`` from a pinhole camera.

Pixel convention (OpenCV): the centre of pixel column ``i`` is at ``u = i``, so pixel ``i``
integrates ``u`` in ``[i - 0.5, i + 0.5)``. The ``ss x ss`` sub-samples of linear intensity of
each pixel (supersampling, so edges are not jagged) are blurred by a Gaussian lens PSF
(``psf_sigma`` px, applied at sub-sample resolution) and averaged, then the log is taken:
``L = log(I + eps)``.

Shading: ``I = albedo * (ambient + (1 - ambient) * max(0, n . l))`` with a fixed light direction,
so faces of different orientation differ in brightness (edges at box corners too).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from evloc_jax.data.synthetic.scene import CHECKERS, N_RECTS, N_WAVES, POSTERS, STRIPES, Scene

LIGHT = np.array([0.35, 0.55, 1.0]) / np.linalg.norm([0.35, 0.55, 1.0])
AMBIENT = 0.55
LOG_EPS = 1e-3
_FAR = 1e6


def scene_arrays(scene: Scene) -> dict[str, jnp.ndarray]:
    """The scene as float32 jnp arrays (the dynamic inputs of the jitted functions)."""
    return {
        "center": jnp.asarray(scene.center, jnp.float32),
        "rotation": jnp.asarray(scene.rotation, jnp.float32),
        "half": jnp.asarray(scene.half, jnp.float32),
        "inside": jnp.asarray(scene.inside),
        # per (box, face) tables, flat index 6 * box + face, one row per parameter
        "texture_t": jnp.asarray(scene.texture.reshape(-1, scene.texture.shape[-1]).T, jnp.float32),
        "lambert": jnp.asarray(face_lambert(scene), jnp.float32),
    }


def face_lambert(scene: Scene) -> np.ndarray:
    """(6 B,) shading factor ``ambient + (1 - ambient) max(0, n . l)`` of every box face."""
    signs = np.array([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0])
    axes = np.array([0, 0, 1, 1, 2, 2])
    n_local = np.eye(3)[axes] * signs[:, None]  # (6, 3) outward normals
    n_world = np.einsum("bij,fj->bfi", scene.rotation, n_local)
    n_world = np.where(scene.inside[:, None, None], -n_world, n_world)  # the room: inward
    lam = np.maximum(n_world @ LIGHT, 0.0)
    return (AMBIENT + (1.0 - AMBIENT) * lam).reshape(-1)


@jax.jit
def _nearest_hit(arrays, origin, dirs):
    """Nearest hit distance t (N,) along dirs (N, 3) from origin (3,) and the hit box (N,) int32.

    The loop over boxes is unrolled (B is small) and written per component, so XLA fuses the slab
    test into one elementwise pass over the rays. Misses (impossible inside the room) give _FAR.
    """
    R, c, h, inside = arrays["rotation"], arrays["center"], arrays["half"], arrays["inside"]
    o_l = jnp.einsum("bji,bj->bi", R, origin[None, :] - c)  # (B, 3) = R^T (o - c)
    d = [dirs[:, 0], dirs[:, 1], dirs[:, 2]]
    best_t = jnp.full(dirs.shape[:1], _FAR, jnp.float32)
    best_b = jnp.zeros(dirs.shape[:1], jnp.int32)
    for b in range(c.shape[0]):
        t_near, t_far = -_FAR, _FAR
        for i in range(3):
            d_i = R[b, 0, i] * d[0] + R[b, 1, i] * d[1] + R[b, 2, i] * d[2]  # (R^T d)_i
            inv = 1.0 / jnp.where(jnp.abs(d_i) < 1e-9, 1e-9, d_i)
            t1 = (-h[b, i] - o_l[b, i]) * inv
            t2 = (h[b, i] - o_l[b, i]) * inv
            t_near = jnp.maximum(t_near, jnp.minimum(t1, t2))
            t_far = jnp.minimum(t_far, jnp.maximum(t1, t2))
        hit = t_far >= jnp.maximum(t_near, 1e-6)
        t_b = jnp.where(inside[b], t_far, jnp.where(t_near > 1e-6, t_near, _FAR))  # room: exit
        t_b = jnp.where(hit, t_b, _FAR)
        closer = t_b < best_t
        best_t = jnp.where(closer, t_b, best_t)
        best_b = jnp.where(closer, b, best_b)
    return best_t, best_b


@jax.jit
def _hit_local(arrays, origin, dirs, t, box):
    """Hit points in the hit box's frame p_local (N, 3) and that box's half extents (N, 3)."""
    c, R, h = arrays["center"], arrays["rotation"], arrays["half"]
    take = lambda table: jnp.take(table, box, mode="clip")  # scalar gathers are fast on CPU
    rel = [origin[j] + t * dirs[:, j] - take(c[:, j]) for j in range(3)]
    p_local = jnp.stack([sum(take(R[:, j, i]) * rel[j] for j in range(3)) for i in range(3)], axis=1)
    return p_local, jnp.stack([take(h[:, i]) for i in range(3)], axis=1)


def cast_rays(arrays, origin, dirs):
    """Nearest hit of rays ``origin + t * dirs`` (origin (3,), dirs (N, 3), world frame).

    Returns t (N,) metres along dirs, box (N,) int32, the hit point in the box's frame p_local
    (N, 3) and that box's half extents (N, 3). The stages are jitted separately on purpose: fused
    into one program, XLA's CPU backend recomputes the unrolled box loop for every output.
    """
    t, box = _nearest_hit(arrays, origin, dirs)
    p_local, half = _hit_local(arrays, origin, dirs, t, box)
    return t, box, p_local, half


def _face(p_local, half):
    """Face index (N,) in 0..5 (-x, +x, -y, +y, -z, +z) and face coordinates u, v (N,) metres."""
    r = [jnp.abs(p_local[:, i]) / half[:, i] for i in range(3)]
    axis = jnp.where((r[0] >= r[1]) & (r[0] >= r[2]), 0, jnp.where(r[1] >= r[2], 1, 2))
    x, y, z = p_local[:, 0], p_local[:, 1], p_local[:, 2]
    along = jnp.where(axis == 0, x, jnp.where(axis == 1, y, z))
    face = 2 * axis + (along > 0).astype(axis.dtype)
    u = jnp.where(axis == 0, y, x)
    v = jnp.where(axis == 2, y, z)
    return face, u, v


def texture_albedo(params, u, v):
    """Albedo (N,) of face textures at face coordinates u, v (N,) metres.

    params: sequence of N_PARAMS arrays (N,), the texture parameters of each ray's face (see
    ``scene._texture``): two-tone stripes, checkers or blobs (level set of a sum of sinusoids)
    between albedos a0 and a1, or posters (rectangles of their own albedo on a0).
    """
    kind, a0, a1, scale, ang, ph = params[:6]
    cu, su = jnp.cos(ang), jnp.sin(ang)
    ur, vr = u * cu + v * su, -u * su + v * cu
    stripes = jnp.sin(2 * jnp.pi * ur / scale + ph) > 0
    checkers = (jnp.floor(ur / scale) + jnp.floor(vr / scale)) % 2 == 1
    f = 0.35 / scale
    blob_val = 0.0
    for k in range(N_WAVES):
        kx, ky, kp = params[6 + 3 * k : 9 + 3 * k]
        blob_val = blob_val + jnp.sin(2 * jnp.pi * f * (kx * u + ky * v) + kp)
    blobs = blob_val > 0.3
    two_tone = jnp.where(kind == STRIPES, stripes, jnp.where(kind == CHECKERS, checkers, blobs))
    albedo = jnp.where(two_tone, a1, a0)
    poster = a0
    for k in range(N_RECTS):  # later rectangles cover earlier ones
        cu_, cv_, hu, hv, alb = params[6 + 3 * N_WAVES + 5 * k : 11 + 3 * N_WAVES + 5 * k]
        poster = jnp.where((jnp.abs(u - cu_) < hu) & (jnp.abs(v - cv_) < hv), alb, poster)
    return jnp.where(kind == POSTERS, poster, albedo)


@jax.jit
def shade(arrays, box, p_local, half):
    """Linear intensity (N,) in (0, 1] at hit points p_local (N, 3) of boxes ``box`` (N,)."""
    face, u, v = _face(p_local, half)
    k = 6 * box + face
    params = [jnp.take(row, k, mode="clip") for row in arrays["texture_t"]]  # fast scalar gathers
    return texture_albedo(params, u, v) * jnp.take(arrays["lambert"], k, mode="clip")


@partial(jax.jit, static_argnames=("height", "width", "ss"))
def _rays(T_W_C, intr, height, width, ss):
    """World-frame ray directions (H*ss*W*ss, 3) for a camera at pose T_W_C (4, 4)."""
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    offs = (jnp.arange(ss, dtype=jnp.float32) + 0.5) / ss - 0.5
    us = (jnp.arange(width, dtype=jnp.float32)[:, None] + offs[None]).reshape(-1)
    vs = (jnp.arange(height, dtype=jnp.float32)[:, None] + offs[None]).reshape(-1)
    vv, uu = jnp.meshgrid(vs, us, indexing="ij")
    xc, yc = ((uu - cx) / fx).reshape(-1), ((vv - cy) / fy).reshape(-1)
    R = T_W_C[:3, :3]
    return jnp.stack([R[i, 0] * xc + R[i, 1] * yc + R[i, 2] for i in range(3)], axis=1)


def _blur(img, sigma):
    """Separable Gaussian blur (edge-replicated) of an (H, W) image, sigma in pixels (static)."""
    radius = int(np.ceil(3 * sigma))
    x = np.arange(-radius, radius + 1)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    k = jnp.asarray(k / k.sum(), jnp.float32)
    pad = jnp.pad(img, radius, mode="edge")
    rows = sum(k[i] * pad[:, i : i + img.shape[1]] for i in range(2 * radius + 1))
    return sum(k[i] * rows[i : i + img.shape[0], :] for i in range(2 * radius + 1))


@partial(jax.jit, static_argnames=("height", "width", "ss", "psf_sigma"))
def _finish(intensity, *, height, width, ss, psf_sigma):
    """Blur the sub-samples by the PSF (at sub-sample resolution, so one sub-sample flipping as an
    edge crosses it moves a pixel only a little), box-filter ss x ss, take the log: (H, W)."""
    intensity = intensity.reshape(height * ss, width * ss)
    if psf_sigma > 0:
        intensity = _blur(intensity, psf_sigma * ss)
    intensity = intensity.reshape(height, ss, width, ss).mean(axis=(1, 3))
    return jnp.log(intensity + LOG_EPS)


def render_log_intensity(arrays, T_W_C, intr, *, height, width, ss=2, psf_sigma=0.0):
    """Log intensity (H, W) float32 seen by a camera at T_W_C (4, 4: camera to world).

    intr: (4,) [fx, fy, cx, cy] pixels. ss: supersampling factor per axis. psf_sigma: Gaussian
    lens blur in pixels (0 = none), applied to the linear intensity.
    """
    T_W_C = jnp.asarray(T_W_C, jnp.float32)
    dirs = _rays(T_W_C, jnp.asarray(intr, jnp.float32), height, width, ss)
    _, box, p_local, half = cast_rays(arrays, T_W_C[:3, 3], dirs)
    intensity = shade(arrays, box, p_local, half)
    return _finish(intensity, height=height, width=width, ss=ss, psf_sigma=float(psf_sigma))


def render_depth(arrays, T_W_C, intr, *, height, width):
    """Depth z (H, W) float32 metres along the optical axis at pixel centres, and box ids (H, W)."""
    T_W_C = jnp.asarray(T_W_C, jnp.float32)
    dirs = _rays(T_W_C, jnp.asarray(intr, jnp.float32), height, width, 1)
    t, box = _nearest_hit(arrays, T_W_C[:3, 3], dirs)
    return t.reshape(height, width), box.reshape(height, width)  # dirs have unit z: t = depth
