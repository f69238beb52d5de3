"""Speed of the event representations (events per second) against plain loops and numpy.

    python -m experiments.bench_events                   # 1 M events, 100 ms, 1280 x 720
    python -m experiments.bench_events --events 100000   # a quick run

The events are synthetic but structured like a real window: straight edges moving across the
sensor (each edge fires one polarity, with some flips) plus 20 % uniform noise, sorted by time,
absolute timestamps near 5 s. Rows: TSTS as a lax.scan (one window, and a vmapped batch of 8
windows of N/8 events), the same algorithm as a plain Python loop (timed on 20 k events and
extrapolated: the authors' release runs at that speed) and as a numba loop (if numba is installed);
time surface and voxel grid against vectorised numpy (np.maximum.at, np.add.at). Compile time is
reported separately; the timed runs are the best of --repeats after one warm-up.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def synthetic_events(n, height=720, width=1280, duration_us=100_000, seed=0, t_origin=5_000_000, noise=0.2):
    """(x, y, t, p) numpy arrays of n events: moving edges plus uniform noise, sorted by t (int64 us)."""
    rng = np.random.default_rng(seed)
    n_noise = int(round(n * noise))
    n_edge = n - n_noise
    n_lines = 16
    diag = float(np.hypot(height, width))
    theta = rng.uniform(0, 2 * np.pi, n_lines)
    speed = rng.uniform(300e-6, 1500e-6, n_lines)  # px per us
    offset = rng.uniform(-0.5, 0.5, n_lines) * diag
    pol = rng.integers(0, 2, n_lines)
    xs, ys, ts, ps, have = [], [], [], [], 0
    while have < n_edge:
        m = 2 * (n_edge - have) + 1024
        k = rng.integers(0, n_lines, m)
        tt = rng.integers(0, duration_us, m)
        along = rng.uniform(-diag / 2, diag / 2, m)
        across = offset[k] + speed[k] * tt + rng.normal(0.0, 0.7, m)
        across = (across + diag / 2) % diag - diag / 2
        xf = width / 2 + across * np.cos(theta[k]) - along * np.sin(theta[k])
        yf = height / 2 + across * np.sin(theta[k]) + along * np.cos(theta[k])
        keep = (xf >= 0) & (xf < width) & (yf >= 0) & (yf < height)
        flip = rng.random(m) < 0.1
        xs.append(xf[keep].astype(np.int64))
        ys.append(yf[keep].astype(np.int64))
        ts.append(tt[keep])
        ps.append(np.where(flip, 1 - pol[k], pol[k])[keep])
        have += int(keep.sum())
    x = np.concatenate(xs + [rng.integers(0, width, n_noise)])
    y = np.concatenate(ys + [rng.integers(0, height, n_noise)])
    t = np.concatenate(ts + [rng.integers(0, duration_us, n_noise)])
    p = np.concatenate(ps + [rng.integers(0, 2, n_noise)])
    sel = np.concatenate([np.arange(n_edge), np.arange(have, have + n_noise)])
    x, y, t, p = x[sel], y[sel], t[sel], p[sel]
    order = np.argsort(t, kind="stable")
    return (x[order].astype(np.uint16), y[order].astype(np.uint16), (t[order] + t_origin).astype(np.int64),
            p[order].astype(np.int8))


def tsts_python(x, y, t, p, height, width, radius=6, alpha=15.0, r=1, beta=0.7):
    """The release-style per-event loop in plain Python/numpy (float32 absolute times)."""
    S = np.zeros((2, height, width), np.float32)
    mark = np.zeros((height, width), bool)
    alpha = np.float32(alpha)
    for i in range(len(t)):
        xi, yi, ti, ci = int(x[i]), int(y[i]), np.float32(t[i]), 0 if p[i] > 0 else 1
        y0, y1 = max(yi - radius, 0), min(yi + radius + 1, height)
        x0, x1 = max(xi - radius, 0), min(xi + radius + 1, width)
        w = S[ci, y0:y1, x0:x1]
        act = w > 0
        w[act] = np.maximum(w[act] - (ti - w[act]) / alpha, np.float32(0))
        S[ci, yi, xi] = ti
        a0, a1, b0, b1 = max(yi - r, 0), min(yi + r + 1, height), max(xi - r, 0), min(xi + r + 1, width)
        win = (S[0, a0:a1, b0:b1] > 0) | (S[1, a0:a1, b0:b1] > 0)
        mark[yi, xi] = win.sum() / win.size < beta
    return S, mark


def _tsts_numba():
    try:
        import numba
    except ImportError:
        return None

    @numba.njit(cache=False)
    def loop(x, y, t, c, height, width, radius, alpha, r, beta):
        S = np.zeros((2, height, width), np.float32)
        mark = np.zeros((height, width), np.bool_)
        for i in range(t.shape[0]):
            xi, yi, ti, ci = x[i], y[i], np.float32(t[i]), c[i]
            for yy in range(max(yi - radius, 0), min(yi + radius + 1, height)):
                for xx in range(max(xi - radius, 0), min(xi + radius + 1, width)):
                    s = S[ci, yy, xx]
                    if s > 0:
                        S[ci, yy, xx] = max(s - (ti - s) / alpha, np.float32(0))
            S[ci, yi, xi] = ti
            cnt, tot = 0, 0
            for yy in range(max(yi - r, 0), min(yi + r + 1, height)):
                for xx in range(max(xi - r, 0), min(xi + r + 1, width)):
                    tot += 1
                    if S[0, yy, xx] > 0 or S[1, yy, xx] > 0:
                        cnt += 1
            mark[yi, xi] = cnt / tot < beta
        return S, mark

    return loop


def _best(fn, repeats):
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--events", type=int, default=1_000_000, help="events in the 100 ms window (default 1e6)")
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--batch", type=int, default=8, help="windows in the vmapped batch")
    ap.add_argument("--python-events", type=int, default=20_000, help="events timed for the Python loop")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--unroll", type=int, default=1, help="lax.scan unroll of TSTS")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from evloc_jax.events import pad_events, stack_windows, time_surface, tsts, voxel_grid

    H, W, N = args.height, args.width, args.events
    x, y, t, p = synthetic_events(N, H, W)
    print(f"{N} events, 100 ms, {W} x {H}, jax {jax.__version__} on {jax.devices()[0].platform}; "
          f"best of {args.repeats}")
    rows, compile_s = [], {}

    # --- TSTS, one window
    pw = pad_events(x, y, t, p, N)
    dev = [jnp.asarray(a) for a in (pw.x, pw.y, pw.t, pw.p, pw.valid)]
    origin = jnp.float32(pw.t_origin)

    def run_tsts():
        return tsts(*dev[:4], height=H, width=W, valid=dev[4], t_origin=origin, unroll=args.unroll).block_until_ready()

    t0 = time.perf_counter()
    run_tsts()
    compile_s["tsts (one window)"] = time.perf_counter() - t0
    rows.append(("TSTS lax.scan, 1 window", N / _best(run_tsts, args.repeats)))

    # --- TSTS, vmapped batch of windows of N / batch events each
    B = args.batch
    per = N // B
    wins = [pad_events(x[i * per:(i + 1) * per], y[i * per:(i + 1) * per], t[i * per:(i + 1) * per],
                       p[i * per:(i + 1) * per], per) for i in range(B)]
    batch = stack_windows(wins)
    bdev = [jnp.asarray(a) for a in (batch.x, batch.y, batch.t, batch.p, batch.valid)]
    borg = jnp.asarray(batch.t_origin, jnp.float32)
    vm = jax.jit(jax.vmap(lambda a, b, c, d, v, o: tsts(a, b, c, d, height=H, width=W, valid=v, t_origin=o,
                                                        unroll=args.unroll)))

    def run_batch():
        return vm(*bdev, borg).block_until_ready()

    t0 = time.perf_counter()
    run_batch()
    compile_s[f"tsts (vmap {B})"] = time.perf_counter() - t0
    rows.append((f"TSTS lax.scan, vmap {B} x {per}", B * per / _best(run_batch, args.repeats)))

    # --- TSTS, plain Python loop (extrapolated) and numba
    npy = min(args.python_events, N)
    t0 = time.perf_counter()
    tsts_python(x[:npy], y[:npy], t[:npy], p[:npy], H, W)
    py_rate = npy / (time.perf_counter() - t0)
    rows.append((f"TSTS Python loop ({npy} ev, extrapolated)", py_rate))
    nb = _tsts_numba()
    if nb is None:
        rows.append(("TSTS numba loop", None))
    else:
        xi, yi, ci = x.astype(np.int64), y.astype(np.int64), np.where(p > 0, 0, 1).astype(np.int64)
        tf = t.astype(np.float32)
        t0 = time.perf_counter()
        nb(xi[:100], yi[:100], tf[:100], ci[:100], H, W, 6, np.float32(15.0), 1, 0.7)
        compile_s["numba"] = time.perf_counter() - t0
        rows.append(("TSTS numba loop", N / _best(lambda: nb(xi, yi, tf, ci, H, W, 6, np.float32(15.0), 1, 0.7),
                                                    args.repeats)))

    # --- time surface and voxel grid, JAX vs numpy
    def run_ts():
        return time_surface(*dev[:4], height=H, width=W, valid=dev[4]).block_until_ready()

    def run_vox():
        return voxel_grid(*dev[:4], height=H, width=W, bins=10, valid=dev[4]).block_until_ready()

    for name, fn in (("ts", run_ts), ("voxel", run_vox)):
        t0 = time.perf_counter()
        fn()
        compile_s[name] = time.perf_counter() - t0
    rows.append(("TS jax", N / _best(run_ts, args.repeats)))

    xi, yi, pi_ = x.astype(np.int64), y.astype(np.int64), p.astype(np.int64)
    trel = (t - t[0]).astype(np.float64)

    def numpy_ts():
        out = np.zeros((H, W, 2), np.float64)
        np.maximum.at(out, (yi, xi, 1 - pi_), trel)
        return out

    rows.append(("TS numpy (np.maximum.at)", N / _best(numpy_ts, args.repeats)))
    rows.append(("voxel(10) jax", N / _best(run_vox, args.repeats)))

    def numpy_vox(bins=10):
        out = np.zeros((H, W, bins), np.float64)
        tn = (bins - 1) * trel / max(trel[-1] - trel[0], 1.0)
        b0 = np.floor(tn).astype(np.int64)
        frac = tn - b0
        pol = 2.0 * pi_ - 1.0
        np.add.at(out, (yi, xi, b0), pol * (1 - frac))
        up = b0 + 1 < bins
        np.add.at(out, (yi[up], xi[up], b0[up] + 1), (pol * frac)[up])
        return out

    rows.append(("voxel(10) numpy (np.add.at)", N / _best(numpy_vox, args.repeats)))

    ref = {"TSTS": rows[2][1], "TS": rows[5][1], "voxel": rows[7][1]}
    print(f"\n| {'method':42s} | {'M events/s':>10s} | {'vs baseline':>12s} |")
    print(f"|{'-' * 44}|{'-' * 12}|{'-' * 14}|")
    for name, rate in rows:
        base = ref["TSTS"] if name.startswith("TSTS") else ref["TS"] if name.startswith("TS") else ref["voxel"]
        if rate is None:
            print(f"| {name:42s} | {'n/a':>10s} | {'n/a':>12s} |")
        else:
            print(f"| {name:42s} | {rate / 1e6:10.3f} | {rate / base:11.1f}x |")
    print("baselines: TSTS rows vs the Python loop, TS and voxel rows vs numpy")
    if rows[3][1]:
        print(f"TSTS scan / numba loop: {rows[0][1] / rows[3][1]:.2f}x (one window), "
              f"{rows[1][1] / rows[3][1]:.2f}x (vmapped batch)")
    print("compile / first-call seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in compile_s.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
