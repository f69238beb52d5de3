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

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from evloc_jax.data.synthetic.scene import CHECKERS, N_RECTS, N_WAVES, POSTERS, STRIPES, Scene

LIGHT = np.array([0.35, 0.55, 1.0]) / np.linalg.norm([0.35, 0.55, 1.0])
AMBIENT = 0.55
LOG_EPS = 1e-3
_FAR = 1e6
# The slab tests' min / max need no NaN propagation (the reciprocals are guarded, nothing is NaN):
# XLA's plain min / max make them ~25% faster with bit-identical results.
_HIT_JIT = dict(static_argnames=("kinds",), compiler_options={"xla_cpu_enable_fast_min_max": True})


def scene_arrays(scene: Scene) -> dict[str, jnp.ndarray]:
    """The scene as float32 jnp arrays (the dynamic inputs of the jitted functions)."""
    return {
        "center": jnp.asarray(scene.center, jnp.float32),
        "rotation": jnp.asarray(scene.rotation, jnp.float32),
        "half": jnp.asarray(scene.half, jnp.float32),
        "inside": jnp.asarray(scene.inside),
        # per (box, face) tables, flat index 6 * box + face, one row per parameter
        "shade_t": jnp.asarray(shade_table(scene)),
        "face_plane": jnp.asarray(face_planes(scene), jnp.float32),
    }


def face_planes(scene: Scene) -> np.ndarray:
    """(12, 6 B) per-face table, flat index 6 * box + face, rows: the world-frame unit normal n
    (3) and offset n . q of the face's plane (q on the face), and the world-frame face axes e_u, e_v
    (3 each) with their offsets e . c (c the box centre), so that the face coordinates of a world
    point p are u = e_u . p - e_u . c, v = e_v . p - e_v . c (u = box y on the x faces, else box
    x; v = box y on the z faces, else box z; as ``_face_uv``)."""
    out = np.zeros((12, scene.n_boxes * 6))
    for b in range(scene.n_boxes):
        R, c, h = scene.rotation[b], scene.center[b], scene.half[b]
        for f in range(6):
            a, sign = f // 2, (1.0 if f % 2 else -1.0)
            e_u = R[:, 1] if a == 0 else R[:, 0]
            e_v = R[:, 1] if a == 2 else R[:, 2]
            out[:, 6 * b + f] = np.r_[R[:, a], R[:, a] @ c + sign * h[a], e_u, e_u @ c, e_v, e_v @ c]
    return out


SHADE_ROWS = 7 + 5 * N_RECTS  # rows of ``shade_table``


def shade_table(scene: Scene) -> np.ndarray:
    """(SHADE_ROWS, 6 B) float32 per-face shading table, flat index 6 * box + face, rows: kind,
    a0 * lambert, a1 * lambert, scale, cos(angle), sin(angle), phase, then 5 N_RECTS shared slots:
    the poster rectangles (centre u, v, half sizes, albedo * lambert) of a POSTERS face, the
    N_WAVES x 3 blob waves of any other face (one face uses one or the other; ``texture_albedo``
    computes both for every ray and keeps the face's own). Folding the Lambert factor into the
    albedos (float32 products, as the ray would compute them) and sharing the slots takes 27
    gathers per ray instead of 38."""
    tex = scene.texture.reshape(-1, scene.texture.shape[-1])
    lam = face_lambert(scene).astype(np.float32)
    f32 = lambda x: np.asarray(x, np.float32)
    out = np.zeros((SHADE_ROWS, tex.shape[0]), np.float32)
    out[0] = f32(tex[:, 0])
    out[1], out[2] = f32(tex[:, 1]) * lam, f32(tex[:, 2]) * lam
    out[3], out[4], out[5], out[6] = f32(tex[:, 3]), np.cos(tex[:, 4]), np.sin(tex[:, 4]), f32(tex[:, 5])
    rects = f32(tex[:, 6 + 3 * N_WAVES:]).reshape(-1, N_RECTS, 5)
    rects[:, :, 4] *= lam[:, None]
    waves = np.zeros((tex.shape[0], 5 * N_RECTS), np.float32)
    waves[:, :3 * N_WAVES] = tex[:, 6:6 + 3 * N_WAVES]
    poster = tex[:, 0] == POSTERS
    out[7:] = np.where(poster[:, None], rects.reshape(-1, 5 * N_RECTS), waves).T
    return out


def face_lambert(scene: Scene) -> np.ndarray:
    """(6 B,) shading factor ``ambient + (1 - ambient) max(0, n . l)`` of every box face."""
    signs = np.array([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0])
    axes = np.array([0, 0, 1, 1, 2, 2])
    n_local = np.eye(3)[axes] * signs[:, None]  # (6, 3) outward normals
    n_world = np.einsum("bij,fj->bfi", scene.rotation, n_local)
    n_world = np.where(scene.inside[:, None, None], -n_world, n_world)  # the room: inward
    lam = np.maximum(n_world @ LIGHT, 0.0)
    return (AMBIENT + (1.0 - AMBIENT) * lam).reshape(-1)


AXIS_ALIGNED, YAW, GENERAL = 0, 1, 2


def box_kinds(arrays) -> tuple[int, ...]:
    """Static structure of each box's rotation: AXIS_ALIGNED (R = I), YAW (about z only) or
    GENERAL; lets the slab test skip the exact zero / one terms (same result, fewer operations)."""
    R = np.asarray(arrays["rotation"])
    kinds = []
    for r in R:
        if np.array_equal(r, np.eye(3)):
            kinds.append(AXIS_ALIGNED)
        elif np.array_equal(r[2], [0, 0, 1]) and np.array_equal(r[:, 2], [0, 0, 1]):
            kinds.append(YAW)
        else:
            kinds.append(GENERAL)
    return tuple(kinds)


def _nearest_hit_body(arrays, origin, dirs, kinds):
    """Nearest hit distance t (N,) along dirs (N, 3) from origin (3,) and the hit box (N,) int32.

    The loop over boxes is unrolled (B is small) and written per component, so XLA fuses the slab
    test into one elementwise pass over the rays; ``kinds`` (``box_kinds``) drops the rotation
    terms that are exactly 0 or 1 and shares the reciprocals of the world-frame components.
    Misses (impossible inside the room) give _FAR.
    """
    R, c, h, inside = arrays["rotation"], arrays["center"], arrays["half"], arrays["inside"]
    o_l = jnp.einsum("bji,bj->bi", R, origin[None, :] - c)  # (B, 3) = R^T (o - c)
    d = [dirs[:, 0], dirs[:, 1], dirs[:, 2]]
    recip = lambda x: 1.0 / jnp.where(jnp.abs(x) < 1e-9, 1e-9, x)
    inv_world = [recip(x) for x in d]
    best_t = jnp.full(dirs.shape[:1], _FAR, jnp.float32)
    best_b = jnp.zeros(dirs.shape[:1], jnp.int32)
    for b in range(c.shape[0]):
        t_near, t_far = -_FAR, _FAR
        for i in range(3):
            if kinds[b] == AXIS_ALIGNED or (kinds[b] == YAW and i == 2):
                inv = inv_world[i]
            elif kinds[b] == YAW:
                inv = recip(R[b, 0, i] * d[0] + R[b, 1, i] * d[1])
            else:
                inv = recip(R[b, 0, i] * d[0] + R[b, 1, i] * d[1] + R[b, 2, i] * d[2])  # (R^T d)_i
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


def _hit_face_body(arrays, origin, dirs, kinds):
    """Flat index k = 6 * box + face (N,) int32 of the face that rays from origin (3,) along
    dirs (N, 3) hit first (faces -x, +x, -y, +y, -z, +z of the box frame).

    The same slab test as ``_nearest_hit_body``, which also keeps the slab axis of the entry
    (the exit for the room) and on which side of it the ray crosses: the face is that axis (the
    face whose coordinate ratio |p_i| / h_i is 1; the old test took the largest ratio of the hit
    point, which differs only within float rounding of a box edge). One output on purpose: XLA's
    CPU backend computes every output of such a fusion with its own copy of the box loop (t and
    the box cost 2x the loop, four outputs 4x), so u, v come from ``_face_uv`` afterwards.
    """
    R, c, h, inside = arrays["rotation"], arrays["center"], arrays["half"], arrays["inside"]
    o_l = jnp.einsum("bji,bj->bi", R, origin[None, :] - c)  # (B, 3) = R^T (o - c)
    d = [dirs[:, 0], dirs[:, 1], dirs[:, 2]]
    recip = lambda x: 1.0 / jnp.where(jnp.abs(x) < 1e-9, 1e-9, x)
    inv_world = [recip(x) for x in d]
    n = dirs.shape[:1]
    best_t = jnp.full(n, _FAR, jnp.float32)
    best_k = jnp.zeros(n, jnp.int32)
    for b in range(c.shape[0]):
        d_l = []
        for i in range(3):
            if kinds[b] == AXIS_ALIGNED or (kinds[b] == YAW and i == 2):
                dl, inv = d[i], inv_world[i]
            else:
                if kinds[b] == YAW:
                    dl = R[b, 0, i] * d[0] + R[b, 1, i] * d[1]
                else:
                    dl = R[b, 0, i] * d[0] + R[b, 1, i] * d[1] + R[b, 2, i] * d[2]  # (R^T d)_i
                inv = recip(dl)
            d_l.append(dl)
            t1 = (-h[b, i] - o_l[b, i]) * inv
            t2 = (h[b, i] - o_l[b, i]) * inv
            lo, hi = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
            if i == 0:
                t_near, t_far, ax_near, ax_far = lo, hi, 0, 0
            else:
                ax_near = jnp.where(lo > t_near, i, ax_near)
                ax_far = jnp.where(hi < t_far, i, ax_far)
                t_near, t_far = jnp.maximum(t_near, lo), jnp.minimum(t_far, hi)
        hit = t_far >= jnp.maximum(t_near, 1e-6)
        t_b = jnp.where(inside[b], t_far, jnp.where(t_near > 1e-6, t_near, _FAR))  # room: exit
        t_b = jnp.where(hit, t_b, _FAR)
        axis = jnp.where(inside[b], ax_far, ax_near)
        d_ax = jnp.where(axis == 0, d_l[0], jnp.where(axis == 1, d_l[1], d_l[2]))
        plus = jnp.where(inside[b], d_ax > 0, d_ax < 0)  # exits through / enters from the + side
        closer = t_b < best_t
        best_t = jnp.where(closer, t_b, best_t)
        best_k = jnp.where(closer, 6 * b + 2 * axis + plus.astype(jnp.int32), best_k)
    return best_k


def _face_uv(arrays, origin, dirs, k):
    """Face coordinates u, v (N,) metres (box frame: u = y on the x faces, else x; v = y on the
    z faces, else z) where rays from origin (3,) along dirs (N, 3) cross the plane of face k (N,)
    (``_hit_face_body``): t = (off - n . o) / (n . d) with the face's world-frame plane, then the
    face axes applied to o + t d (``face_planes``: 12 gathers, no selects; 3x cheaper than
    rotating into the box frame)."""
    g = [jnp.take(row, k, mode="clip") for row in arrays["face_plane"]]
    n_d = g[0] * dirs[:, 0] + g[1] * dirs[:, 1] + g[2] * dirs[:, 2]
    t = (g[3] - (g[0] * origin[0] + g[1] * origin[1] + g[2] * origin[2])) / n_d
    p = [origin[i] + t * dirs[:, i] for i in range(3)]
    u = g[4] * p[0] + g[5] * p[1] + g[6] * p[2] - g[7]
    v = g[8] * p[0] + g[9] * p[1] + g[10] * p[2] - g[11]
    return u, v


@partial(jax.jit, **_HIT_JIT)
def _hit_face_k(arrays, T_W_C, dirs, kinds):
    """``_hit_face_body`` from the camera at T_W_C (4, 4) (the slicing inside the program: an
    op-by-op slice outside costs a dispatch)."""
    return _hit_face_body(arrays, T_W_C[:3, 3], dirs, kinds)


@partial(jax.jit, **_HIT_JIT)
def _hit_face_tiles_k(arrays, T_W_C, dirs, kinds):
    """``_hit_face_body`` per tile: poses T_W_C (K, 4, 4), dirs (K, n, 3) -> k (K, n)."""
    return jax.vmap(lambda o, d: _hit_face_body(arrays, o, d, kinds))(T_W_C[:, :3, 3], dirs)


_face_uv_j = jax.jit(_face_uv)


@jax.jit
def _shade_rays(arrays, T_W_C, dirs, k):
    """Linear intensity (N,) of rays from the camera at T_W_C (4, 4) along dirs (N, 3) that hit
    faces k (N,): ``_face_uv`` and ``shade_face`` in one program (4-5 ns per ray less than two)."""
    u, v = _face_uv(arrays, T_W_C[:3, 3], dirs, k)
    return shade_face(arrays, k, u, v)


@jax.jit
def _shade_tiles(arrays, T_W_C, dirs, k):
    """``_shade_rays`` per tile: poses T_W_C (K, 4, 4), dirs (K, n*n, 3), k (K, n*n) -> the
    linear intensity (K, n, n) of the grown tiles."""
    u, v = jax.vmap(_face_uv, in_axes=(None, 0, 0, 0))(arrays, T_W_C[:, :3, 3], dirs, k)
    side = math.isqrt(dirs.shape[1])
    return shade_face(arrays, k.reshape(-1), u.reshape(-1), v.reshape(-1)).reshape(-1, side, side)


@partial(jax.jit, **_HIT_JIT)
def _nearest_hit_k(arrays, origin, dirs, kinds):
    return _nearest_hit_body(arrays, origin, dirs, kinds)


def _nearest_hit(arrays, origin, dirs):
    """Nearest hit t (N,) and box (N,) int32 of rays from origin (3,) along dirs (N, 3)."""
    return _nearest_hit_k(arrays, origin, dirs, box_kinds(arrays))


def fast_sin(x):
    """sin(x) of float32 x (any shape, radians): Cody-Waite reduction by 2 pi, folding to
    [-pi/2, pi/2] and the odd Taylor polynomial to x^11 (abs error < 3e-7 for |x| < 100, about the
    float32 rounding of such an argument). XLA's CPU ``sin`` is not vectorised: three of them per
    ray were 20x slower than this and a third of the shading time."""
    n = jnp.round(x * np.float32(0.5 / np.pi))
    r = (x - n * np.float32(6.28125)) - n * np.float32(2 * np.pi - 6.28125)  # 6.28125 is exact
    half_pi = np.float32(0.5 * np.pi)
    r = jnp.where(r > half_pi, np.float32(np.pi) - r, jnp.where(r < -half_pi, np.float32(-np.pi) - r, r))
    r2 = r * r
    p = np.float32(-1 / 39916800)
    for c in (1 / 362880, -1 / 5040, 1 / 120, -1 / 6, 1.0):
        p = p * r2 + np.float32(c)
    return r * p


def texture_albedo(params, u, v):
    """Shaded albedo (N,) of face textures at face coordinates u, v (N,) metres.

    params: SHADE_ROWS arrays (N,), each ray's face's column of ``shade_table`` (see
    ``scene._texture``): two-tone stripes, checkers or blobs (level set of a sum of sinusoids)
    between albedos a0 and a1, or posters (rectangles of their own albedo on a0); albedos carry
    the face's Lambert factor.
    """
    kind, a0, a1, scale, cu, su, ph = params[:7]
    slots = params[7:]
    ur, vr = u * cu + v * su, -u * su + v * cu
    phase = ur / scale + ph * (0.5 / np.pi)  # stripes: sin(2 pi phase) > 0, without the sine
    frac = phase - jnp.floor(phase)
    stripes = (frac > 0) & (frac < 0.5)
    cell = jnp.floor(ur / scale) + jnp.floor(vr / scale)  # an integer: parity without a float mod
    checkers = cell - 2 * jnp.floor(0.5 * cell) == 1
    f = 0.35 / scale
    blob_val = 0.0
    for k in range(N_WAVES):
        kx, ky, kp = slots[3 * k : 3 * k + 3]
        blob_val = blob_val + fast_sin(2 * jnp.pi * f * (kx * u + ky * v) + kp)
    blobs = blob_val > 0.3
    two_tone = jnp.where(kind == STRIPES, stripes, jnp.where(kind == CHECKERS, checkers, blobs))
    albedo = jnp.where(two_tone, a1, a0)
    poster = a0
    for k in range(N_RECTS):  # later rectangles cover earlier ones
        cu_, cv_, hu, hv, alb = slots[5 * k : 5 * k + 5]
        poster = jnp.where((jnp.abs(u - cu_) < hu) & (jnp.abs(v - cv_) < hv), alb, poster)
    return jnp.where(kind == POSTERS, poster, albedo)


@jax.jit
def shade_face(arrays, k, u, v):
    """Linear intensity (N,) in (0, 1] at face coordinates u, v (N,) metres of faces k (N,) int32
    (flat index 6 * box + face, as ``_hit_face_body``)."""
    return texture_albedo([jnp.take(row, k, mode="clip") for row in arrays["shade_t"]], u, v)  # scalar gathers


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


def pixel_weights(ss: int, psf_sigma: float) -> np.ndarray:
    """(2 R + ss,) 1-D weights from sub-samples to a pixel: the Gaussian PSF (sigma ``psf_sigma``
    px, at sub-sample resolution, radius R = ``psf_halo``) followed by the mean of the pixel's ss
    sub-samples. Pixel p of a row then is ``sum_e w[e] * row[ss * p - R + e]`` (sub-sample
    indices, edge-clamped), the same linear map as blurring all sub-samples and box-filtering."""
    radius = psf_halo(ss, psf_sigma)
    if radius:
        x = np.arange(-radius, radius + 1)
        k = np.exp(-0.5 * (x / (psf_sigma * ss)) ** 2)
        k = k / k.sum()
    else:
        k = np.ones(1)
    return np.convolve(k, np.full(ss, 1.0 / ss))


def _pixel_filter(x, w, ss: int, axis: int):
    """Valid strided correlation along ``axis``: out[i] = sum_e w[e] x[ss i + e], i < (n - len(w))
    // ss + 1 (w static numpy). The separable pixel filter costs 2R + ss taps per output pixel
    instead of 2 (2R + 1) taps per blurred sub-sample."""
    n_out = (x.shape[axis] - w.size) // ss + 1
    sl = lambda e: jax.lax.slice_in_dim(x, e, e + ss * (n_out - 1) + 1, stride=ss, axis=axis)
    return sum(float(w[e]) * sl(e) for e in range(w.size))


def _filter_log(intensity, ss: int, psf_sigma: float):
    """(..., n_r, n_c) sub-sample intensities with a halo of ``psf_halo`` sub-samples on every
    side -> (..., (n_r - 2R) / ss, (n_c - 2R) / ss) pixel log intensity."""
    w = pixel_weights(ss, psf_sigma)
    intensity = _pixel_filter(intensity, w, ss, axis=intensity.ndim - 1)
    intensity = _pixel_filter(intensity, w, ss, axis=intensity.ndim - 2)
    return jnp.log(intensity + LOG_EPS)


@partial(jax.jit, static_argnames=("height", "width", "ss", "psf_sigma"))
def _finish(intensity, *, height, width, ss, psf_sigma):
    """Blur the sub-samples by the PSF (at sub-sample resolution, so one sub-sample flipping as an
    edge crosses it moves a pixel only a little; edge-replicated), box-filter ss x ss, take the
    log: (H, W). Blur and box filter are applied as one strided filter (``pixel_weights``)."""
    intensity = intensity.reshape(height * ss, width * ss)
    intensity = jnp.pad(intensity, psf_halo(ss, psf_sigma), mode="edge")
    return _filter_log(intensity, ss, psf_sigma)


def render_log_intensity(arrays, T_W_C, intr, *, height, width, ss=2, psf_sigma=0.0, kinds=None):
    """Log intensity (H, W) float32 seen by a camera at T_W_C (4, 4: camera to world).

    intr: (4,) [fx, fy, cx, cy] pixels. ss: supersampling factor per axis. psf_sigma: Gaussian
    lens blur in pixels (0 = none), applied to the linear intensity. kinds: ``box_kinds(arrays)``
    if the caller has them.
    """
    T_W_C = jnp.asarray(T_W_C, jnp.float32)
    dirs = _rays(T_W_C, jnp.asarray(intr, jnp.float32), height, width, ss)
    kinds = box_kinds(arrays) if kinds is None else kinds
    k = _hit_face_k(arrays, T_W_C, dirs, kinds)
    intensity = _shade_rays(arrays, T_W_C, dirs, k)
    return _finish(intensity, height=height, width=width, ss=ss, psf_sigma=float(psf_sigma))


def render_depth(arrays, T_W_C, intr, *, height, width):
    """Depth z (H, W) float32 metres along the optical axis at pixel centres, and box ids (H, W)."""
    T_W_C = jnp.asarray(T_W_C, jnp.float32)
    dirs = _rays(T_W_C, jnp.asarray(intr, jnp.float32), height, width, 1)
    t, box = _nearest_hit(arrays, T_W_C[:3, 3], dirs)
    return t.reshape(height, width), box.reshape(height, width)  # dirs have unit z: t = depth


def psf_halo(ss: int, psf_sigma: float) -> int:
    """Blur radius in sub-samples of the PSF applied by ``_finish`` (0 without a PSF)."""
    return int(np.ceil(3 * psf_sigma * ss)) if psf_sigma > 0 else 0


@partial(jax.jit, static_argnames=("height", "width", "ss", "tile", "halo"))
def _tile_rays(T_W_C, intr, corners, *, height, width, ss, tile, halo):
    """World-frame ray directions (K, n*n, 3), n = tile*ss + 2*halo, of the sub-samples of K
    square tiles (top-left pixels ``corners`` (K, 2) int32 [row, col]) grown by ``halo``
    sub-samples; each tile has its own pose T_W_C (K, 4, 4). Sub-samples outside the image are
    clamped to its border (the edge replication of ``_finish``)."""
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    a = jnp.arange(tile * ss + 2 * halo)
    rows = jnp.clip(corners[:, 0:1] * ss - halo + a, 0, height * ss - 1).astype(jnp.float32)
    cols = jnp.clip(corners[:, 1:2] * ss - halo + a, 0, width * ss - 1).astype(jnp.float32)
    yc = (((rows + 0.5) / ss - 0.5 - cy) / fy)[:, :, None]  # (K, n, 1)
    xc = (((cols + 0.5) / ss - 0.5 - cx) / fx)[:, None, :]  # (K, 1, n)
    R = T_W_C[:, :3, :3]
    d = [R[:, i, 0, None, None] * xc + R[:, i, 1, None, None] * yc + R[:, i, 2, None, None] for i in range(3)]
    return jnp.stack(d, axis=-1).reshape(corners.shape[0], -1, 3)


@partial(jax.jit, static_argnames=("tile", "ss", "psf_sigma"))
def _finish_tiles(intensity, *, tile, ss, psf_sigma):
    """(K, n, n) sub-sample intensities of grown tiles -> (K, tile, tile) log intensity: the same
    PSF blur and box filter as ``_finish`` (valid part only, the halo supplies the neighbours)."""
    return _filter_log(intensity, ss, psf_sigma)


def render_tiles(arrays, T_W_C, intr, corners, *, height, width, tile, ss=2, psf_sigma=0.0, kinds=None):
    """Log intensity (K, tile, tile) float32 of K square image tiles, each seen at its own pose.

    T_W_C: (K, 4, 4) camera-to-world poses; corners: (K, 2) int top-left pixel [row, col] of each
    tile; the image is height x width (pixels of a tile beyond it are border-clamped rays, not
    image pixels). Equals the matching pixels of ``render_log_intensity`` (to float rounding):
    each tile's sub-samples are cast with a halo of the PSF radius so the blur sees the same
    neighbours. K is a dynamic size: pad it to a few bucket sizes to bound recompiles. kinds: the
    scene's ``box_kinds`` if the caller has them (saves a device-to-host copy per call).
    """
    halo = psf_halo(ss, psf_sigma)
    T_W_C = jnp.asarray(T_W_C, jnp.float32)
    corners = jnp.asarray(corners, jnp.int32)
    dirs = _tile_rays(T_W_C, jnp.asarray(intr, jnp.float32), corners, height=height, width=width,
                      ss=ss, tile=tile, halo=halo)
    kinds = box_kinds(arrays) if kinds is None else kinds
    k = _hit_face_tiles_k(arrays, T_W_C, dirs, kinds)
    intensity = _shade_tiles(arrays, T_W_C, dirs, k)
    return _finish_tiles(intensity, tile=tile, ss=ss, psf_sigma=float(psf_sigma))
