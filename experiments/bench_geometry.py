"""Speed of the depth map + occlusion filter (method.md §4): jitted JAX against plain vectorised numpy.

Run from the repository root (after ``pip install -e .``):
    python -m experiments.bench_geometry [--points 1000000] [--height 600] [--width 960] [--repeats 7]

The scene: ``--points`` map points in view of a 600 x 960 camera, on a smooth surface with
5 mm noise (a LiDAR-like local map). Reported: compile time of the jitted function, then the median
of ``--repeats`` runs after compilation, for the z-buffer, the occlusion filter and both; the
numpy version does the same work (np.minimum.at z-buffer, shifted-array occlusion loop in
float32) and its result is checked against the JAX one.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def make_scene(n, h, w, seed=0):
    rng = np.random.default_rng(seed)
    fx = fy = 0.8 * w
    cx, cy = w / 2, h / 2
    u, v = rng.uniform(0.1, w, n), rng.uniform(0.1, h, n)
    z = 2.0 + 6.0 * (u / w) + 0.5 * np.sin(v / 40.0) + rng.normal(0, 0.005, n)
    pts = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], 1).astype(np.float32)
    return pts, (fx, fy, cx, cy)


def numpy_depth_map(pts, intr, h, w):
    fx, fy, cx, cy = (np.float32(a) for a in intr)
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    front = z > 0
    zs = np.where(front, z, np.float32(1))
    u, v = fx * x / zs + cx, fy * y / zs + cy
    ok = front & (u >= 0.1) & (u < w) & (v >= 0.1) & (v < h)
    pix = v[ok].astype(np.int64) * w + u[ok].astype(np.int64)
    zk, ik = z[ok], np.nonzero(ok)[0]
    zbuf = np.full(h * w, np.inf, np.float32)
    np.minimum.at(zbuf, pix, zk)
    win = zk == zbuf[pix]
    idx = np.full(h * w, len(pts), np.int64)
    np.minimum.at(idx, pix[win], ik[win])
    depth = np.where(np.isinf(zbuf), 0, zbuf).reshape(h, w).astype(np.float32)
    index = np.where(idx == len(pts), -1, idx).reshape(h, w)
    return depth, index


def numpy_occlusion(depth, intr, k=5, threshold=3.0):
    fx, fy, cx, cy = (np.float32(a) for a in intr)
    h, w = depth.shape
    d = depth
    X = (np.arange(w, dtype=np.float32)[None] - cx) * d / fx
    Y = (np.arange(h, dtype=np.float32)[:, None] - cy) * d / fy
    nrm = np.sqrt(X * X + Y * Y + d * d)
    nrm[nrm == 0] = 1
    ax, ay, az = -X / nrm, -Y / nrm, -d / nrm
    Xp, Yp, Zp = (np.pad(a, k) for a in (X, Y, d))
    q = np.full((4, h, w), -1.0, np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        for dy in range(-k, k + 1):
            for dx in range(-k, k + 1):
                if dy == 0 and dx == 0:
                    continue
                sl = (slice(k + dy, k + dy + h), slice(k + dx, k + dx + w))
                ex, ey, ez = Xp[sl] - X, Yp[sl] - Y, Zp[sl] - d
                cos = (ax * ex + ay * ey + az * ez) / np.sqrt(ex * ex + ey * ey + ez * ez)
                cos = np.where(Zp[sl] > 0, cos, np.float32(-1))
                for qi, (sy, sx) in enumerate(((-1, -1), (1, -1), (-1, 1), (1, 1))):
                    if dy * sy >= 0 and dx * sx >= 0:
                        np.maximum(q[qi], cos, out=q[qi])
    occ = (d > 0) & (q.sum(0) >= threshold)
    return np.where(occ, 0, d), occ


def timed(fn, repeats):
    out, ts = None, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return out, (1000 * float(np.median(ts)), 1000 * float(np.min(ts)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--height", type=int, default=600)
    ap.add_argument("--width", type=int, default=960)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from evloc_jax.geometry.camera import Intrinsics
    from evloc_jax.geometry.depth import depth_map, occlusion_filter, visible_depth_map

    h, w = args.height, args.width
    pts_np, intr_t = make_scene(args.points, h, w)
    intr = Intrinsics(*map(float, intr_t))
    pts, valid = jnp.asarray(pts_np), jnp.ones(args.points, bool)
    f_zbuf = jax.jit(lambda p, m: depth_map(p, m, intr, h, w))
    f_occ = jax.jit(lambda d: occlusion_filter(d, intr))
    f_both = jax.jit(lambda p, m: visible_depth_map(p, m, intr, h, w))
    compile_s = {}
    for name, f, a in (("zbuf", f_zbuf, (pts, valid)), ("both", f_both, (pts, valid))):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*a))
        compile_s[name] = time.perf_counter() - t0
    depth0 = f_zbuf(pts, valid)[0]
    t0 = time.perf_counter()
    jax.block_until_ready(f_occ(depth0))
    compile_s["occ"] = time.perf_counter() - t0

    (dj, ij), t_zb = timed(lambda: jax.block_until_ready(f_zbuf(pts, valid)), args.repeats)
    _, t_oc = timed(lambda: jax.block_until_ready(f_occ(dj)), args.repeats)
    (vd, vi), t_both = timed(lambda: jax.block_until_ready(f_both(pts, valid)), args.repeats)
    nrep = max(1, min(3, args.repeats))
    (dn, inn), n_zb = timed(lambda: numpy_depth_map(pts_np, intr_t, h, w), nrep)
    (fn, _), n_oc = timed(lambda: numpy_occlusion(dn, intr_t), nrep)

    same_zb = np.array_equal(np.asarray(ij), inn)
    agree = float(np.mean((np.asarray(vd) > 0) == (fn > 0)))
    print(f"# {args.points} points, {h} x {w}, {os.cpu_count()} CPUs, jax {jax.__version__} "
          f"({jax.devices()[0].platform}); median of {args.repeats} (numpy {nrep}) runs")
    print(f"# compile: depth_map {compile_s['zbuf']:.2f} s, occlusion_filter {compile_s['occ']:.2f} s, "
          f"visible_depth_map {compile_s['both']:.2f} s")
    print(f"# pixels filled {np.mean(np.asarray(dj) > 0):.3f}, kept after filter {np.mean(np.asarray(vd) > 0):.3f}; "
          f"z-buffer identical to numpy: {same_zb}; filter agreement with numpy: {agree:.5f}")
    print("| stage | jax median (ms) | jax best (ms) | numpy median (ms) | numpy / jax |")
    print("|---|---|---|---|---|")
    n_both = (n_zb[0] + n_oc[0], n_zb[1] + n_oc[1])
    for name, tj, tn in (("z-buffer", t_zb, n_zb), ("occlusion filter", t_oc, n_oc),
                         ("both (visible_depth_map)", t_both, n_both)):
        print(f"| {name} | {tj[0]:.1f} | {tj[1]:.1f} | {tn[0]:.1f} | {tn[0] / tj[0]:.1f}x |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
