"""The GPU check: network, training, event-frame and preprocessing speed on one device, one JSON.

    python -m experiments.device_bench                        # every case, sized for 8 minutes on a GPU
    python -m experiments.device_bench --out gpu.json --budget-s 300
    python -m experiments.device_bench --cases tsts-default,tsts-cpu
    python -m experiments.device_bench --tiny                 # every case shrunk: < 1 min on a CPU
    python -m experiments.device_bench --list                 # the cases

Cases (``--list`` prints them in the order they run, the batched TSTS last):

* network (``experiments.bench_model.Case``, the ``new`` implementation): ``fwd-600x960``, the
  forward in test mode (batch 1, 24 iterations) with the release's widths (the default
  ``RAFTConfig``, 6,308,704 parameters); ``train-600x960-b2``, the training step of
  ``evloc_jax.training.steps.train_step_fn`` (batch 2, 12 iterations, sequence loss, clipping,
  AdamW, the state donated); ``train-synthetic_small`` and ``train-demo_small``, the training
  steps of ``evloc_jax/configs/synthetic_small.toml`` and ``evloc_jax/assets/demo_small.toml``
  (batch 4, their crops, networks and ``train.iters``). Per case: compile time
  (``lower().compile()``), median step time, steps per second, the parameter count and peak
  device memory: ``memory_stats()["peak_bytes_in_use"]`` of the device when the backend reports
  it (the process's running peak, read after the case: the cases run from the smallest peak up,
  so each reading is that case's peak plus what earlier cases still hold), else XLA's count of
  the compiled step (``compiled.memory_analysis()``: arguments + outputs + temporaries - aliased).
  Both numbers are in the JSON when both exist.
* event frames: ``tsts-*`` and ``ts-*``, the package's TSTS (``evloc_jax.events.tsts``, a
  ``lax.scan`` over the events) and time surface (``evloc_jax.events.time_surface``, one
  scatter-max) of 1,000,000 events (``experiments.bench_events.synthetic_events``: moving edges
  plus noise, 100 ms) at 1280 x 720, jitted, on the default device (``-default``) and on the
  host CPU (``-cpu``, ``jax.devices("cpu")``): events per second of the device work alone
  (inputs already on the device, no event gate), so that a reader sees whether the scan is
  slower on the GPU than on the CPU.
* preprocessing: ``preprocess-frames-tsts`` / ``-ts``, ``evloc_jax.data.samples.event_frames``
  as ``evloc preprocess`` calls it (one chunk of 8 windows of 125,000 events at 1280 x 720:
  the event gate on the host, padding to one bucket, the vmapped representation, normalisation,
  the frames copied back; its "compile s" is the first call, compilation plus one run), frames
  per second; ``sample-depth-map``, ``geometry.depth.visible_depth_map`` (z-buffered projection
  of a local map of 131,072 points plus the occlusion filter) at the 600 x 960 crop, and
  ``sample-targets``, ``geometry.flow_target.target_flow`` (the two depth maps, initial and true
  pose, and the flow target that ``data.samples.assemble`` computes per sample), samples per
  second.

Timing: after compilation one warm-up call, then up to ``--rounds`` timed calls, stopping once
they have taken ``--case-s`` seconds (at least one); a case whose warm-up call alone takes more
than half of ``--case-s`` reports that call (``warmup_timed`` in the JSON). ``--budget-s``: once
the elapsed time passes it no new case starts, and the rest are recorded as skipped; a case that
fails (out of memory, say) is recorded with its error and the others still run. The JSON (``--out``) is
rewritten (temporary file, then renamed) after every case, so a run that is cut short leaves
the cases it finished. Progress goes to stderr, the markdown table to stdout. Inputs are random
or synthetic (the times do not depend on the values).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from evloc_jax.data.files import write_json
from experiments.bench_events import synthetic_events
from experiments.bench_model import Case, experiment_config

NETWORK_CASES = ("fwd-600x960", "train-600x960-b2", "train-synthetic_small", "train-demo_small")
EVENT_CASES = ("tsts-cpu", "tsts-default", "ts-cpu", "ts-default")
# the batched TSTS last: a sequential scan may be slowest on a GPU
PREPROCESS_CASES = ("sample-depth-map", "sample-targets", "preprocess-frames-ts", "preprocess-frames-tsts")
CASE_NAMES = NETWORK_CASES + EVENT_CASES + PREPROCESS_CASES

# (full, tiny) sizes of the non-network cases
SIZES = {
    "events": (1_000_000, 4096),        # events of the TSTS / TS cases
    "sensor": ((720, 1280), (72, 128)),  # (H, W) pixels of the event cases
    "windows": (8, 2),                   # windows per preprocessing chunk (evloc preprocess --chunk 8)
    "points": (131_072, 2048),           # local map points of the sample cases
    "crop": ((600, 960), (48, 64)),      # (H, W) pixels of the sample cases
}
# the shrunken network of --tiny: every network case at TINY_CROP, TINY_ITERS iterations
TINY_MODEL = {"encoder_widths": [8, 8, 16], "feature_dim": 16, "hidden_dim": 16, "context_dim": 16,
              "corr_levels": 2, "corr_radius": 2}
TINY_CROP = (32, 48)
TINY_ITERS = 2
# pinhole camera of the sample cases: fx = fy = FOCAL_PX * W / 960 (M3ED-like at the 600 x 960
# crop, the same field of view at the tiny crop), principal point at the centre
FOCAL_PX = 1030.0


def log(msg: str, start: float) -> None:
    print(f"[{time.perf_counter() - start:7.1f} s] {msg}", file=sys.stderr, flush=True)


def size_of(key: str, tiny: bool):
    return SIZES[key][1 if tiny else 0]


def tiny_setup(case: str):
    """(Config, kind, (H, W), batch, iters) of a network case shrunk for --tiny: the case's kind,
    the default config with the TINY_MODEL widths, TINY_CROP, TINY_ITERS iterations, batch 1
    (forward) or 2 (training). Every training case gets the same setup, so they share one
    compiled step (``network_case``): compiling a training step takes about a minute on a
    loaded 2-core CPU, whatever the widths."""
    from evloc_jax.config import config_from_dict

    kind = experiment_config(case)[1]
    batch = 1 if kind == "forward" else 2
    raw = {"data": {"crop": list(TINY_CROP), "batch_size": batch}, "train": {"iters": TINY_ITERS},
           "model": dict(TINY_MODEL)}
    return config_from_dict(raw, f"<tiny case {case}>"), kind, TINY_CROP, batch, TINY_ITERS


def timed(run, rounds: int, case_s: float, deadline: float) -> tuple[list[float], bool]:
    """Seconds per call of ``run`` (a function that makes one call and returns its wall time):
    one warm-up call, then up to ``rounds`` timed calls while their total stays under ``case_s``
    and the clock under ``deadline`` (``time.perf_counter()`` value), at least one. Returns
    (times, warmup_timed): a warm-up longer than ``case_s / 2`` is itself the one measurement."""
    warm = run()
    if warm > case_s / 2:
        return [warm], True
    times = []
    while len(times) < rounds:
        times.append(run())
        if sum(times) >= case_s or time.perf_counter() > deadline:
            break
    return times, False


def device_memory(device) -> dict | None:
    """The device's allocator statistics (bytes) when the backend reports them, else None."""
    try:
        stats = device.memory_stats()
    except Exception:  # some backends raise instead of returning None
        return None
    if not stats:
        return None
    return {k: int(stats[k]) for k in ("peak_bytes_in_use", "bytes_in_use", "bytes_limit") if k in stats}


def describe(device) -> str:
    return f"{device.platform}:{device.device_kind}"


def rate_row(times, warmup_timed, per_call: float, unit: str) -> dict:
    step = statistics.median(times)
    return {"step_s": step, "times_s": times, "warmup_timed": warmup_timed, "rate": per_call / step,
            "unit": unit}


# ----------------------------------------------------------------------------- network cases
def network_case(name: str, ctx) -> dict:
    """Compile, warm up and time one network case of ``NETWORK_CASES`` on the default device."""
    import jax

    from evloc_jax.config import config_to_dict

    setup = tiny_setup(name) if ctx.tiny else experiment_config(name)
    c = Case(name, "new", setup=setup)
    params = int(sum(np.size(a) for a in jax.tree.leaves(c.variables["params"])))
    key = json.dumps([config_to_dict(c.cfg), c.kind, list(c.size), c.batch, c.iters], sort_keys=True)
    shared = ctx.executables.get(key)
    if shared is None:  # a case with the same setup as an earlier one reuses its executable
        compile_s = c.compile()
        tx = c.args[0].tx if c.kind == "train" else None
        ctx.executables[key] = (c.compiled, compile_s, name, tx)
    else:
        c.compiled, compile_s, _, tx = shared
        if c.kind == "train":  # the same optimiser; the executable's pytree holds the first one
            c.args[0] = c.args[0].replace(tx=tx)
    xla = c.xla_bytes()
    times, warm = timed(c.run, ctx.rounds, ctx.case_s, ctx.deadline)
    mem = device_memory(jax.devices()[0])
    unit = "forwards/s" if c.kind == "forward" else "steps/s"
    row = {"device": describe(jax.devices()[0]), "kind": c.kind, "size": list(c.size),
           "batch": c.batch, "iters": c.iters, "params": params, "compile_s": compile_s,
           **rate_row(times, warm, 1.0, unit), "xla_bytes": xla, "device_memory": mem}
    if shared is not None:
        row["compiled_by"] = shared[2]
    if mem and "peak_bytes_in_use" in mem:
        row["peak_bytes"], row["peak_source"] = mem["peak_bytes_in_use"], "device peak_bytes_in_use"
    else:
        row["peak_bytes"], row["peak_source"] = xla["peak"], "XLA memory_analysis"
    return row


# ----------------------------------------------------------------------------- event frames
class Context:
    """Settings of a run and the synthetic inputs its cases share (made once, on first use)."""

    def __init__(self, tiny: bool, rounds: int, case_s: float, deadline: float):
        self.tiny, self.rounds, self.case_s, self.deadline = tiny, rounds, case_s, deadline
        self._events = None
        # setup key -> (compiled, compile seconds, case that compiled it, its optimiser or None)
        self.executables = {}

    def events(self):
        """(x, y, t, p) numpy arrays of ``SIZES["events"]`` synthetic events on the sensor:
        x, y uint16 pixels, t int64 us (absolute, sorted, 100 ms), p int8 0/1."""
        if self._events is None:
            h, w = size_of("sensor", self.tiny)
            self._events = synthetic_events(size_of("events", self.tiny), height=h, width=w)
        return self._events


def events_case(name: str, ctx) -> dict:
    """TSTS or TS (``name`` = "<rep>-<where>", where "default" or "cpu") of one window of
    ``SIZES["events"]`` events: compile, warm up, time the device work; events per second."""
    import jax

    from evloc_jax.events import get_representation, pad_events

    rep, where = name.split("-")
    device = jax.devices()[0] if where == "default" else jax.devices("cpu")[0]
    h, w = size_of("sensor", ctx.tiny)
    x, y, t, p = ctx.events()
    n = len(t)
    pw = pad_events(x, y, t, p, n)  # exactly n slots: every event valid
    args = jax.device_put((pw.x, pw.y, pw.t, pw.p, pw.valid, np.float32(pw.t_origin)), device)
    fn = get_representation(rep).fn
    jitted = jax.jit(lambda x, y, t, p, v, o: fn(x, y, t, p, height=h, width=w, valid=v, t_origin=o,
                                                 check=False))
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    frame = compiled(*args)
    if frame.devices() != {device}:
        raise RuntimeError(f"{name}: the frame landed on {frame.devices()}, not on {device}")
    frame = np.asarray(frame)
    if frame.shape != (h, w, 2) or not np.isfinite(frame).all() or not frame.any():
        raise RuntimeError(f"{name}: bad frame (shape {frame.shape}, finite {np.isfinite(frame).all()}, "
                           f"nonzero {frame.any()})")

    def run():
        t0 = time.perf_counter()
        compiled(*args).block_until_ready()
        return time.perf_counter() - t0

    times, warm = timed(run, ctx.rounds, ctx.case_s, ctx.deadline)
    return {"device": describe(device), "events": n, "size": [h, w], "compile_s": compile_s,
            **rate_row(times, warm, n, "events/s")}


# ----------------------------------------------------------------------------- preprocessing
def frames_case(name: str, ctx) -> dict:
    """``data.samples.event_frames`` of one chunk of ``SIZES["windows"]`` windows that split the
    synthetic events evenly, as ``evloc preprocess`` calls it; frames per second (host part
    included)."""
    from evloc_jax.data.samples import event_frames
    from evloc_jax.data.types import EventWindow

    rep = name.removeprefix("preprocess-frames-")
    h, w = size_of("sensor", ctx.tiny)
    x, y, t, p = ctx.events()
    k = size_of("windows", ctx.tiny)
    edges = np.linspace(0, len(t), k + 1).astype(int)
    windows = [EventWindow(x[a:b].astype(np.int32), y[a:b].astype(np.int32), t[a:b], p[a:b],
                           int(t[a]) - 1, int(t[b - 1])) for a, b in zip(edges[:-1], edges[1:])]

    def run():
        t0 = time.perf_counter()
        frames = event_frames(windows, rep, h, w, chunk=k)
        dt = time.perf_counter() - t0
        if frames.shape[:3] != (k, h, w) or not np.isfinite(frames).all():
            raise RuntimeError(f"{name}: bad frames (shape {frames.shape})")
        return dt

    compile_s = run()  # first call: compilation plus one run
    times, warm = timed(run, ctx.rounds, ctx.case_s, ctx.deadline)
    row = {"device": "host + " + describe(_default_device()), "windows": k,
           "events_per_window": int(len(t) // k), "size": [h, w], "compile_s": compile_s,
           **rate_row(times, warm, k, "frames/s")}
    row["events_per_s"] = row["rate"] * len(t) / k
    return row


def _default_device():
    import jax

    return jax.devices()[0]


def synthetic_map(n: int, height: int, width: int, seed: int = 0):
    """(points (n, 3) float32 metres in the camera frame, valid (n,) bool, intrinsics (4,)
    float32 [fx, fy, cx, cy]) of a random local map seen by the FOCAL_PX camera: pixels uniform
    over the crop and 10 % beyond each side, depths uniform in 1-10 m."""
    rng = np.random.default_rng(seed)
    f = FOCAL_PX * width / 960
    intr = np.array([f, f, width / 2, height / 2], np.float32)
    u = rng.uniform(-0.1 * width, 1.1 * width, n)
    v = rng.uniform(-0.1 * height, 1.1 * height, n)
    z = rng.uniform(1.0, 10.0, n)
    pts = np.stack([(u - intr[2]) * z / intr[0], (v - intr[3]) * z / intr[1], z], axis=1)
    return pts.astype(np.float32), np.ones(n, bool), intr


def sample_case(name: str, ctx) -> dict:
    """``visible_depth_map`` (sample-depth-map) or ``target_flow`` (sample-targets) of one
    synthetic local map at the crop, jitted on the default device; samples per second."""
    import jax

    from evloc_jax.geometry.camera import Intrinsics
    from evloc_jax.geometry.depth import visible_depth_map
    from evloc_jax.geometry.flow_target import target_flow
    from evloc_jax.geometry.se3 import params_to_transform

    h, w = size_of("crop", ctx.tiny)
    n = size_of("points", ctx.tiny)
    pts, valid, intr = synthetic_map(n, h, w)
    # 10 / -5 / 8 cm and 3 / 2 / -1 degrees (tx, ty, tz, rx, ry, rz)
    S = np.asarray(params_to_transform(np.array([0.1, -0.05, 0.08, 0.05, 0.03, -0.02], np.float32)))
    if name == "sample-depth-map":
        jitted = jax.jit(lambda pts, valid, intr: visible_depth_map(pts, valid, Intrinsics(*intr), h, w))
        args = (pts, valid, intr)
        filled = lambda out: out[0] > 0
    else:
        jitted = jax.jit(lambda pts, valid, S, intr: target_flow(pts, valid, S, Intrinsics(*intr), h, w))
        args = (pts, valid, S, intr)
        filled = lambda out: out.mask
    args = jax.device_put(args, _default_device())
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    share = float(np.mean(np.asarray(filled(compiled(*args)))))
    if not share > 0:
        raise RuntimeError(f"{name}: no pixel filled from {n} points at {h} x {w}")

    def run():
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        return time.perf_counter() - t0

    times, warm = timed(run, ctx.rounds, ctx.case_s, ctx.deadline)
    return {"device": describe(_default_device()), "points": n, "size": [h, w], "filled_share": share,
            "compile_s": compile_s, **rate_row(times, warm, 1.0, "samples/s")}


RUNNERS = {**dict.fromkeys(NETWORK_CASES, network_case), **dict.fromkeys(EVENT_CASES, events_case),
           "preprocess-frames-tsts": frames_case, "preprocess-frames-ts": frames_case,
           "sample-depth-map": sample_case, "sample-targets": sample_case}


# ----------------------------------------------------------------------------- output
def fmt_rate(rate: float, unit: str) -> str:
    if unit == "events/s":
        return f"{rate / 1e6:.3g} M events/s"
    return f"{rate:.3g} {unit}"


def table(results: dict) -> str:
    """The markdown table of a run's cases."""
    lines = [f"device: {results['device']['kind']} ({results['device']['platform']}), jax "
             f"{results['jax']}, tiny={results['tiny']}, {results['elapsed_s']:.0f} s",
             "",
             "| case | device | size | compile s | median s | rate | memory GB | note |",
             "|---|---|---|---|---|---|---|---|"]
    for row in results["cases"]:
        name = row["case"]
        if row["status"] != "ok":
            lines.append(f"| {name} | | | | | | | {row['status']}: {row.get('error', row.get('reason', ''))} |")
            continue
        size = " x ".join(str(s) for s in row["size"])
        if "batch" in row:
            size += f", b{row['batch']}, it{row['iters']}"
        mem = f"{row['peak_bytes'] / 2**30:.2f}" if "peak_bytes" in row else ""
        notes = []
        if "peak_source" in row:
            notes.append(f"{row['params']:,} params; memory: {row['peak_source']}")
        if "events" in row:
            notes.append(f"{row['events']:,} events")
        if "windows" in row:
            notes.append(f"{row['windows']} x {row['events_per_window']:,} events, "
                         f"{row['events_per_s'] / 1e6:.3g} M events/s; compile s = first call")
        if "points" in row:
            notes.append(f"{row['points']:,} points")
        if "compiled_by" in row:
            notes.append(f"executable of {row['compiled_by']}")
        if row["warmup_timed"]:
            notes.append("warm-up call timed")
        notes.append(f"{len(row['times_s'])} timed")
        lines.append(f"| {name} | {row['device']} | "
                     f"{size} | {row['compile_s']:.2f} | {row['step_s']:.4g} | "
                     f"{fmt_rate(row['rate'], row['unit'])} | {mem} | {'; '.join(notes)} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="device_bench.json", help="the JSON written (default device_bench.json)")
    ap.add_argument("--tiny", action="store_true",
                    help="shrink every case (small images, few events and iterations, a narrow "
                         "network, 2 timed rounds): a check of the script itself, on any CPU")
    ap.add_argument("--budget-s", type=float, default=480.0,
                    help="start no new case once this many seconds have passed (default 480); "
                         "the rest are recorded as skipped")
    ap.add_argument("--rounds", type=int, default=None, help="timed calls per case at most (default 5, --tiny 2)")
    ap.add_argument("--case-s", type=float, default=30.0,
                    help="stop timing a case once its timed calls took this long (default 30 s)")
    ap.add_argument("--cases", default=",".join(CASE_NAMES), help="comma-separated (default all; see --list)")
    ap.add_argument("--list", action="store_true", help="print the cases and exit")
    args = ap.parse_args(argv)
    if args.list:
        print("\n".join(CASE_NAMES))
        return 0
    cases = [c for c in args.cases.split(",") if c]
    bad = [c for c in cases if c not in RUNNERS]
    if bad or not cases:
        ap.error(f"unknown case(s) {bad} (see --list)" if bad else "--cases names no case")
    rounds = args.rounds if args.rounds is not None else (2 if args.tiny else 5)
    if rounds < 1 or not args.case_s > 0 or not args.budget_s >= 0:
        ap.error("--rounds must be >= 1, --case-s > 0 and --budget-s >= 0")

    start = time.perf_counter()
    import jax
    import jaxlib

    dev = jax.devices()[0]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    results = {
        "format": 1, "tiny": args.tiny, "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "device": {"kind": dev.device_kind, "platform": dev.platform, "count": jax.device_count(),
                   "memory": device_memory(dev)},
        "host": {"cpus": os.cpu_count(), "python": platform.python_version(), "machine": platform.machine()},
        "jax": jax.__version__, "jaxlib": jaxlib.__version__, "budget_s": args.budget_s,
        "rounds": rounds, "case_s": args.case_s, "elapsed_s": 0.0, "cases": [],
    }
    log(f"{dev.device_kind} ({dev.platform}), jax {jax.__version__}, {len(cases)} cases, budget "
        f"{args.budget_s:.0f} s, writing {out}", start)
    ctx = Context(args.tiny, rounds, args.case_s, start + args.budget_s)
    failed = 0
    for name in cases:
        elapsed = time.perf_counter() - start
        if elapsed > args.budget_s:
            row = {"case": name, "status": "skipped", "reason": f"budget of {args.budget_s:.0f} s spent"}
            log(f"{name}: skipped (budget spent)", start)
        else:
            log(f"{name}: running", start)
            try:
                row = {"case": name, "status": "ok", **RUNNERS[name](name, ctx)}
                log(f"{name}: compile {row['compile_s']:.2f} s, median {row['step_s']:.4g} s, "
                    f"{fmt_rate(row['rate'], row['unit'])}", start)
            except Exception as err:  # recorded; the other cases still run
                failed += 1
                row = {"case": name, "status": "error", "error": f"{type(err).__name__}: {err}"[:800]}
                log(f"{name}: FAILED {row['error']}", start)
            gc.collect()
        results["cases"].append(row)
        results["elapsed_s"] = time.perf_counter() - start
        write_json(out, results, indent=1)  # atomic: a run cut short keeps the finished cases
    print(table(results), flush=True)
    log(f"done: {out} ({failed} failed)", start)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
