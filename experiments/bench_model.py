"""Speed and memory of EventDepthRAFT against its baseline: one table, both side by side.

    python -m experiments.bench_model                         # every case, baseline and new
    python -m experiments.bench_model --cases fwd-256x320,train-256x320-b2 --rounds 5
    python -m experiments.bench_model --impls new --cases train-600x960-b2
    python -m experiments.bench_model --remat                 # RAFTConfig(remat=True) everywhere
    python -m experiments.bench_model --list                  # the cases

Implementations (``--impls``): ``new`` is ``evloc_jax.models.EventDepthRAFT``; ``baseline`` is
``experiments/baseline_model.py``, a frozen copy of the network before the speed work (docs/
models.md, "Speed"), with the same parameter tree, so both run on the same variables and batch.

Cases: the forward in test mode (``iters`` iterations, the last upsampled flow returned: the new
network, called as inference calls it, upsamples only that one) and the
training step of ``evloc_jax.training.steps`` (sequence loss, gamma 0.8, global-norm clipping,
AdamW, batch-norm statistics, the state donated), at 256 x 320 and 600 x 960 with the release's
network (6,308,704 parameters), and at the synthetic configs' crops and networks
(configs/synthetic_small.toml, evloc_jax/assets/demo_small.toml: batch 4, ``train.iters`` /
``localize.iters``). Inputs are random (the time does not depend on the values).

Per case and implementation: compile time (``lower().compile()``); the median step time over
``--rounds`` rounds that alternate between the implementations (after one warm-up call each), so
that both see the same load on a shared machine; XLA's own memory count of the compiled step
(``compiled.memory_analysis()``: arguments + outputs + temporaries - aliased, "XLA GB"); the
peak resident memory of a fresh subprocess that compiles and runs the case once (its VmHWM,
"RSS GB": includes the Python/JAX runtime, ~0.45 GB, and the compiler), and the same process's
peak while the compiled step runs ("step RSS GB": the heap the compiler freed returned to the
system and VmHWM restarted after compilation; the runtime included, the compiler not: what a
long training run holds); and the convolution and matrix-product work of one call counted from
its jaxpr (experiments.flops, "GFLOP") over the step time ("GFLOP/s"). A case whose XLA
count exceeds ``--max-gb`` is compiled but not run (its memory is reported, its time is not).
Ratios are baseline / new (> 1: new is faster / leaner).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SYNTHETIC = {"synthetic_small": ROOT / "evloc_jax" / "configs" / "synthetic_small.toml",
             "demo_small": ROOT / "evloc_jax" / "assets" / "demo_small.toml"}

# name -> (kind, network, (H, W) or None for the config's crop, batch, iterations or None)
CASES = {
    "fwd-256x320": ("forward", "release", (256, 320), 1, 24),
    "fwd-600x960": ("forward", "release", (600, 960), 1, 24),
    "train-256x320-b2": ("train", "release", (256, 320), 2, 12),
    "train-600x960-b1": ("train", "release", (600, 960), 1, 12),
    "train-600x960-b2": ("train", "release", (600, 960), 2, 12),
    "fwd-synthetic_small": ("forward", "synthetic_small", None, 4, None),
    "train-synthetic_small": ("train", "synthetic_small", None, 4, None),
    "fwd-demo_small": ("forward", "demo_small", None, 4, None),
    "train-demo_small": ("train", "demo_small", None, 4, None),
}
IMPLS = ("baseline", "new")


def experiment_config(case: str, remat: bool = False):
    """(evloc_jax.config.Config, kind, (H, W), batch, iters) of a case; the network is
    ``cfg.model``."""
    from evloc_jax.config import config_from_dict, config_to_dict, load_config

    kind, network, size, batch, iters = CASES[case]
    if network == "release":
        raw = {"data": {"crop": list(size)}, "train": {"iters": iters}}
    else:
        raw = config_to_dict(load_config(SYNTHETIC[network]))
        size = tuple(raw["data"]["crop"])
        iters = raw["train"]["iters"] if kind == "train" else raw["localize"]["iters"]
        for derived in ("event_channels", "image_size", "iters"):
            raw["model"].pop(derived, None)
    raw["data"]["batch_size"] = batch
    raw.setdefault("model", {})["remat"] = remat
    cfg = config_from_dict(raw, f"<bench case {case}>")
    return cfg, kind, tuple(size), batch, iters


def make_model(impl: str, raft_cfg):
    if impl == "new":
        from evloc_jax.models import EventDepthRAFT

        return EventDepthRAFT(raft_cfg)
    if impl == "baseline":
        from experiments.baseline_model import BaselineRAFT

        return BaselineRAFT(raft_cfg)
    raise ValueError(f"implementation {impl!r}; use one of {IMPLS}")


def random_batch(raft_cfg, size, batch, seed=0) -> dict:
    import jax.numpy as jnp
    import numpy as np

    rng = np.random.default_rng(seed)
    h, w = size
    return {"depth": jnp.asarray(rng.uniform(size=(batch, h, w, 1)), jnp.float32),
            "events": jnp.asarray(rng.uniform(size=(batch, h, w, raft_cfg.event_channels)),
                                  jnp.float32),
            "flow": jnp.asarray(rng.normal(0, 5, size=(batch, h, w, 2)), jnp.float32),
            "mask": jnp.asarray(rng.uniform(size=(batch, h, w)) < 0.3)}


class Case:
    """One (case, implementation): ``compile()`` then ``run()`` (one timed call, state threaded).

    ``setup``: (Config, kind, (H, W), batch, iters) in place of ``experiment_config(case,
    remat)``, for a case that is not in ``CASES`` (e.g. a shrunken one)."""

    def __init__(self, case: str, impl: str, remat: bool = False, variables=None, setup=None):
        import jax

        from evloc_jax.models import EventDepthRAFT, init_variables

        self.case, self.impl = case, impl
        self.cfg, self.kind, self.size, self.batch, self.iters = (
            setup if setup is not None else experiment_config(case, remat))
        self.raft_cfg = self.cfg.model
        self.model = make_model(impl, self.raft_cfg)
        if variables is None:
            variables = init_variables(EventDepthRAFT(self.raft_cfg), jax.random.PRNGKey(0))
        self.variables = variables
        data = random_batch(self.raft_cfg, self.size, self.batch)
        if self.kind == "forward":
            model, iters = self.model, self.iters
            # what inference computes: the last upsampled flow (the new network upsamples only
            # that one, the baseline every iteration's, as it always did)
            extra = {"every_iteration": False} if impl == "new" else {}
            self.fn = jax.jit(lambda v, d, e: model.apply(v, d, e, iters=iters, **extra).flow_up[-1])
            self.args = [variables, data["depth"], data["events"]]
        else:
            from evloc_jax.training.optim import make_optimizer
            from evloc_jax.training.state import TrainState
            from evloc_jax.training.steps import train_step_fn

            tx = make_optimizer(self.cfg.train, steps_per_epoch=1000)
            params = variables["params"]
            copy = lambda t: jax.tree.map(lambda x: jax.numpy.array(x, copy=True), t)
            self.state = TrainState(step=jax.numpy.zeros((), jax.numpy.int32), params=copy(params),
                                    batch_stats=copy(variables.get("batch_stats", {})),
                                    opt_state=tx.init(params),
                                    rng=jax.random.PRNGKey(1), tx=tx)
            self.fn = jax.jit(train_step_fn(self.model, self.cfg), donate_argnums=0)
            self.args = [self.state, data]
        self.compiled = None
        self.cpu_times = []

    def flops(self) -> int:
        """Convolution and matrix-product FLOPs of one call (experiments.flops)."""
        from experiments.flops import count_flops

        return count_flops(self.fn, *self.args)

    def compile(self) -> float:
        t0 = time.perf_counter()
        self.compiled = self.fn.lower(*self.args).compile()
        return time.perf_counter() - t0

    def xla_bytes(self) -> dict:
        m = self.compiled.memory_analysis()
        out = {k: int(getattr(m, k + "_size_in_bytes", 0) or 0)
               for k in ("argument", "output", "temp", "alias", "generated_code")}
        out["peak"] = out["argument"] + out["output"] + out["temp"] - out["alias"]
        return out

    def run(self) -> float:
        import jax

        t0, c0 = time.perf_counter(), time.process_time()
        out = self.compiled(*self.args)
        jax.block_until_ready(out)
        dt = time.perf_counter() - t0
        self.cpu_times.append(time.process_time() - c0)
        if self.kind == "train":
            self.args[0], metrics = out
            if not bool(metrics["finite"]):
                raise RuntimeError(f"{self.case} ({self.impl}): non-finite training step")
        return dt


def peak_rss() -> int:
    """This process's peak resident memory in bytes: VmHWM of /proc/self/status, which starts
    afresh at exec (getrusage's ru_maxrss does not: a child forked from a large benchmark process
    inherits its parent's peak), else getrusage."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux


def reset_peak_rss() -> bool:
    """Return the heap's free pages to the system (glibc ``malloc_trim``) and restart VmHWM at
    the present resident size (``/proc/self/clear_refs``); False where either is missing."""
    import ctypes
    import gc

    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
        Path("/proc/self/clear_refs").write_text("5")
    except (OSError, AttributeError):
        return False
    return True


def child(case: str, impl: str, remat: bool, max_gb: float) -> dict:
    """Compile and run one case once in this (fresh) process: its peak RSS over both ("rss"),
    the peak while the compiled step runs ("step_rss": after compilation, the freed heap
    returned and the peak restarted; None where that cannot be done) and XLA's count."""
    c = Case(case, impl, remat)
    compile_s = c.compile()
    xla = c.xla_bytes()
    ran = xla["peak"] <= max_gb * 2**30
    step_rss = None
    if ran:
        rss = peak_rss()
        reset = reset_peak_rss()
        c.run()
        step_rss = peak_rss() if reset else None
        rss = max(rss, peak_rss())
    else:
        rss = peak_rss()
    return {"case": case, "impl": impl, "compile_s": compile_s, "xla": xla, "ran": ran,
            "rss": rss, "step_rss": step_rss}


def measure_memory(case, impl, remat, max_gb) -> dict:
    cmd = [sys.executable, "-m", "experiments.bench_model", "--child", case, impl,
           "--max-gb", str(max_gb)]
    if remat:
        cmd.append("--remat")
    res = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ), cwd=ROOT)
    if res.returncode != 0:
        return {"case": case, "impl": impl, "error": (res.stderr or res.stdout)[-400:]}
    return json.loads(res.stdout.strip().splitlines()[-1])


def gb(x) -> str:
    return "-" if x is None else f"{x / 2**30:.2f}"


def ratio(a, b) -> str:
    return "-" if not a or not b else f"{a / b:.2f}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default=",".join(CASES), help="comma-separated (see --list)")
    p.add_argument("--impls", default=",".join(IMPLS), help="baseline,new (the first is the ratio's)")
    p.add_argument("--rounds", type=int, default=3, help="timed rounds (alternating) per case")
    p.add_argument("--remat", action="store_true", help="RAFTConfig(remat=True) for every case")
    p.add_argument("--max-gb", type=float, default=12.0,
                   help="do not run a case whose XLA memory count exceeds this (GiB)")
    p.add_argument("--no-rss", action="store_true", help="skip the fresh-process memory runs")
    p.add_argument("--json", default=None, help="also write the rows here")
    p.add_argument("--list", action="store_true")
    p.add_argument("--child", nargs=2, metavar=("CASE", "IMPL"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.list:
        for name, spec in CASES.items():
            print(name, spec)
        return 0
    if args.child:
        print(json.dumps(child(*args.child, args.remat, args.max_gb)))
        return 0
    cases = [c for c in args.cases.split(",") if c]
    impls = [i for i in args.impls.split(",") if i]
    bad = [c for c in cases if c not in CASES] + [i for i in impls if i not in IMPLS]
    if bad:
        p.error(f"unknown case or implementation: {bad} (see --list)")

    import jax

    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__},"
          f" remat={args.remat}, rounds={args.rounds}, {os.cpu_count()} CPUs", flush=True)
    print("| case | impl | compile s | step s | GFLOP | GFLOP/s | RSS GB | step RSS GB | XLA GB |"
          " time ratio | RSS ratio | step RSS ratio | XLA ratio |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|", flush=True)
    rows = []
    for case in cases:
        mem = {}
        if not args.no_rss:
            for impl in impls:
                mem[impl] = measure_memory(case, impl, args.remat, args.max_gb)
        built, times, compile_s, xla, flops = {}, {}, {}, {}, {}
        variables = None
        for impl in impls:
            c = Case(case, impl, args.remat, variables)
            variables = c.variables
            compile_s[impl] = c.compile()
            xla[impl] = c.xla_bytes()
            flops[impl] = c.flops()
            if xla[impl]["peak"] <= args.max_gb * 2**30:
                c.run()  # warm-up
                built[impl], times[impl] = c, []
        for _ in range(args.rounds):
            for impl in built:
                times[impl].append(built[impl].run())
        base = impls[0]
        for impl in impls:
            t = statistics.median(times[impl]) if times.get(impl) else None
            m = mem.get(impl, {})
            rss = m.get("rss") if m.get("ran") else None
            step_rss = m.get("step_rss") if m.get("ran") else None
            row = {"case": case, "impl": impl, "compile_s": compile_s[impl], "step_s": t,
                   "times": times.get(impl), "flops": flops[impl], "rss": rss,
                   "step_rss": step_rss, "xla": xla[impl], "error": m.get("error")}
            rows.append(row)
            tb = statistics.median(times[base]) if times.get(base) else None
            ran = mem.get(base, {}).get("ran")
            rb = mem[base].get("rss") if ran else None
            sb = mem[base].get("step_rss") if ran else None
            rate = "-" if t is None else f"{flops[impl] / 1e9 / t:.0f}"
            print(f"| {case} | {impl} | {compile_s[impl]:.1f} | "
                  f"{'not run' if t is None else f'{t:.3f}'} | {flops[impl] / 1e9:.1f} | {rate} | "
                  f"{gb(rss)} | {gb(step_rss)} | {gb(xla[impl]['peak'])} | {ratio(tb, t)} | "
                  f"{ratio(rb, rss)} | {ratio(sb, step_rss)} | "
                  f"{ratio(xla[base]['peak'], xla[impl]['peak'])} |", flush=True)
        del built
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
