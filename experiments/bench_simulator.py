"""Simulator speed: a git ref's synthetic package (default ``main``) next to the working tree's,
in the same process, on the same world, with the outputs compared.

The baseline package is taken with ``git show REF:evloc_jax/data/synthetic/*.py`` into a temporary
directory and imported under another name (from that directory, by its file location), so both
code paths run back to back in one process (the machine is shared and noisy: compare ratios, not
absolute numbers). Per variant and camera it
prints CPU seconds (``time.process_time``, all threads), wall seconds, full renders, tile renders,
events, and the fraction of the last 3 ms's events within 2 px of a log-intensity edge at a few
probe times (as ``tests/test_synthetic_events.py``). Run:
    nice -n 19 python -m experiments.bench_simulator --duration 1 [--ref main] [--repeat 1]
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

PKG = "evloc_jax/data/synthetic"


def api(pkg: str) -> SimpleNamespace:
    """build_world, simulate_camera, render_fn and simulate_sequence of the synthetic package
    ``pkg``, in either layout: ``world`` / ``render_loop`` / ``sequence`` modules, or the one
    ``simulate`` module of older refs."""
    if importlib.util.find_spec(f"{pkg}.render_loop") is not None:
        world, loop, seq = (importlib.import_module(f"{pkg}.{m}") for m in ("world", "render_loop", "sequence"))
        return SimpleNamespace(build_world=world.build_world, simulate_camera=loop.simulate_camera,
                               render_fn=loop.render_fn, simulate_sequence=seq.simulate_sequence)
    sim = importlib.import_module(f"{pkg}.simulate")
    return SimpleNamespace(build_world=sim.build_world, simulate_camera=sim.simulate_camera,
                           render_fn=sim._render_fn, simulate_sequence=sim.simulate_sequence)


def load_ref(ref: str, tmp: Path):
    """Import the synthetic package of git ``ref`` as ``_synth_<ref>`` from a copy under ``tmp``:
    its ``api`` and config module."""
    name = "_synth_" + re.sub(r"\W", "_", ref)
    root = Path(subprocess.check_output(["git", "rev-parse", "--show-toplevel"], text=True).strip())
    files = subprocess.check_output(["git", "ls-tree", "--name-only", f"{ref}:{PKG}"], cwd=root, text=True).split()
    dst = tmp / name
    dst.mkdir()
    for f in files:
        if f.endswith(".py"):
            src = subprocess.check_output(["git", "show", f"{ref}:{PKG}/{f}"], cwd=root, text=True)
            (dst / f).write_text(src.replace("evloc_jax.data.synthetic", name))
    # the copy is a package of its own: its submodules are found through its __path__ (dst)
    spec = importlib.util.spec_from_file_location(name, dst / "__init__.py",
                                                  submodule_search_locations=[str(dst)])
    package = importlib.util.module_from_spec(spec)
    sys.modules[name] = package
    spec.loader.exec_module(package)
    return api(name), importlib.import_module(f"{name}.config")


def edge_fraction(S, world, cfg, x, y, t, probes):
    """Mean over probe times of the fraction of the last 3 ms's events within 2 px of an edge."""
    render = S.render_fn(world, cfg, np.eye(4))
    scores = []
    for t_c in probes:
        gy, gx = np.gradient(render(int(t_c)))
        near = np.hypot(gx, gy) > 0.2
        grown = near.copy()
        for dy in range(-2, 3):
            for dx in range(-2, 3):
                grown |= np.roll(np.roll(near, dy, 0), dx, 1)
        sel = (t > t_c - 3000) & (t <= t_c)
        scores.append(grown[y[sel], x[sel]].mean() if sel.any() else np.nan)
    return float(np.nanmean(scores))


def run(S, C, args, cameras):
    cfg = C.SimulationConfig(width=args.width, height=args.height, duration=args.duration, grayscale=False)
    world = S.build_world(cfg, args.seed)
    warm = C.SimulationConfig(width=args.width, height=args.height, duration=min(0.3, args.duration), grayscale=False)
    S.simulate_camera(world, warm, np.eye(4), np.random.default_rng(0), lambda b, t: None)  # compile (most sizes)
    rows = []
    for cam, T_off in cameras(world):
        got = []
        c0, w0 = time.process_time(), time.perf_counter()
        st = S.simulate_camera(world, cfg, T_off, np.random.default_rng(1), lambda b, t, got=got: got.append(b))
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        x, y, t = (np.concatenate([getattr(b, k) for b in got]).astype(np.int64) for k in "xyt")
        probes = np.linspace(0, cfg.duration * 1e6, 5)[1:].astype(int)
        edge = edge_fraction(S, world, cfg, x, y, t, probes) if cam == "left" else np.nan
        rows.append(dict(cam=cam, cpu=cpu, wall=wall, renders=st["renders"], tiles=st["tile_renders"],
                         events=int(t.size), edge=edge, floor=st["floor_intervals"]))
    return rows


def run_sequence(pkg_simulate, C, args, tmp: Path, tag: str):
    """Wall and CPU seconds of one ``simulate_sequence`` with the default config (both cameras,
    map, grayscale) at the given size and duration, compile included."""
    cfg = C.SimulationConfig(width=args.width, height=args.height, duration=args.duration)
    report: dict = {}
    c0, w0 = time.process_time(), time.perf_counter()
    pkg_simulate.simulate_sequence(tmp / tag, "m", cfg, seed=args.seed, report=report)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    return dict(cpu=cpu, wall=wall, events=sum(r["events"] for r in report.values()),
                tiles=sum(r["tile_renders"] for r in report.values()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ref", default="main", help="git ref of the baseline")
    ap.add_argument("--duration", type=float, default=1.0)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--left-only", action="store_true")
    ap.add_argument("--skip-baseline", action="store_true")
    ap.add_argument("--sequence", action="store_true",
                    help="time whole simulate_sequence runs (default config, compile included) instead")
    args = ap.parse_args(argv)

    if args.sequence:
        from evloc_jax.data.synthetic import config as C_new

        S_new = api("evloc_jax.data.synthetic")

        res = {}
        with tempfile.TemporaryDirectory() as tmp:
            if not args.skip_baseline:
                S_old, C_old = load_ref(args.ref, Path(tmp))
                res[args.ref] = run_sequence(S_old, C_old, args, Path(tmp), "old")
            res["new"] = run_sequence(S_new, C_new, args, Path(tmp), "new")
        print(f"\nsimulate_sequence {args.width} x {args.height}, {args.duration} s, default config, seed {args.seed}")
        for k, r in res.items():
            print(f"{k:8s} cpu {r['cpu']:7.1f} s  wall {r['wall']:7.1f} s  events {r['events']}  tiles {r['tiles']}")
        if len(res) == 2:
            a, b = res[args.ref], res["new"]
            print(f"ratio: cpu {a['cpu'] / b['cpu']:.2f}x, wall {a['wall'] / b['wall']:.2f}x, events new/old "
                  f"{b['events'] / a['events']:.4f}")
        return 0

    from evloc_jax.data.synthetic import config as C_new

    S_new = api("evloc_jax.data.synthetic")

    def cameras(world):
        out = [("left", np.eye(4))]
        if not args.left_only:
            out.append(("right", world.T_Cl_Cr))
        return out

    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        if not args.skip_baseline:
            S_old, C_old = load_ref(args.ref, Path(tmp))
            results[args.ref] = run(S_old, C_old, args, cameras)
        results["new"] = run(S_new, C_new, args, cameras)
    print(f"\n{args.width} x {args.height}, {args.duration} s, seed {args.seed} (simulate_camera per camera, "
          "compile excluded)")
    print(f"{'variant':8s} {'cam':5s} {'cpu s':>7s} {'wall s':>7s} {'full':>5s} {'tiles':>7s} {'events':>8s} "
          f"{'edge':>5s} {'floor':>5s}")
    for name, rows in results.items():
        for r in rows:
            print(f"{name:8s} {r['cam']:5s} {r['cpu']:7.1f} {r['wall']:7.1f} {r['renders']:5d} {r['tiles']:7d} "
                  f"{r['events']:8d} {r['edge']:5.3f} {r['floor']:5d}")
    if len(results) == 2:
        old, new = results[args.ref], results["new"]
        for a, b in zip(old, new):
            print(f"ratio {a['cam']:5s}: cpu {a['cpu'] / b['cpu']:.2f}x faster, wall {a['wall'] / b['wall']:.2f}x, "
                  f"events new/old {b['events'] / max(a['events'], 1):.4f}")
        tot = lambda rows, k: sum(r[k] for r in rows)
        print(f"ratio all  : cpu {tot(old, 'cpu') / tot(new, 'cpu'):.2f}x, "
              f"wall {tot(old, 'wall') / tot(new, 'wall'):.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
