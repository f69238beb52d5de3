"""Where the time and memory of a forward or training step go (docs/models.md, "Speed").

    python -m experiments.profile_model --case train-256x320-b2 --impl new
    python -m experiments.profile_model --case fwd-256x320 --impl baseline --runs 2
    python -m experiments.profile_model --case train-synthetic_small --residuals

The cases are experiments.bench_model's. Time: the step runs ``--runs`` times under
``jax.profiler.trace`` with XLA:CPU's per-operation trace events on; every event is attributed to
the HLO instruction it executes, and that instruction to a part of the network by the JAX name
stack in its metadata (flax module paths: fnet_lidar/..., update_block/gru/...; named scopes:
corr_volume, corr_lookup, upsample, sequence_loss, optimizer), forward or backward ("transpose"
in the stack). Loops (while) are containers: only the operations inside them count. Times are
summed over the operations' own events; on two cores independent operations may overlap, so the
sum can exceed the wall time.

Memory: XLA's memory analysis of the compiled step, and with ``--residuals`` what the forward
keeps for the backward pass (``jax.ad_checkpoint`` saved residuals of the loss), grouped by the
network part that produced it.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PARTS = (  # (part, name-stack fragments), first match wins
    ("optimizer", ("optimizer",)),
    ("loss", ("sequence_loss",)),
    ("encoders", ("fnet_lidar", "fnet_event", "cnet")),
    ("corr volume + pyramid", ("corr_volume",)),
    ("lookup", ("corr_lookup",)),
    ("mask head", ("/mask_",)),
    ("upsampling", ("upsample",)),
    ("motion encoder", ("/encoder/",)),
    ("GRU", ("/gru",)),
    ("flow head", ("/flow_head/",)),
    ("scan (other)", ("update_block", "/while")),
)


def part_of(op_name: str) -> str:
    for part, keys in PARTS:
        if part in ("motion encoder", "GRU", "flow head", "mask head") and "update_block" not in op_name:
            continue
        if any(k in op_name for k in keys):
            return part
    return "other"


def instructions(hlo_text: str) -> dict:
    """HLO instruction name -> (opcode, op_name of its metadata)."""
    out = {}
    pat = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*[^=]*?\s([a-z][\w\-]*)\(")
    for line in hlo_text.splitlines():
        m = pat.match(line)
        if not m:
            continue
        op = re.search(r'op_name="([^"]*)"', line)
        out[m.group(1)] = (m.group(2), op.group(1) if op else "")
    return out


def fusion_op_names(hlo_text: str) -> dict:
    """fused computation name -> the op_name of its heaviest instruction (conv/dot first)."""
    out, current, best = {}, None, None
    for line in hlo_text.splitlines():
        head = re.match(r"^%?([\w.\-]+)\s.*\{\s*$", line)
        if head and "=" not in line.split("{")[0]:
            current, best = head.group(1), None
            continue
        if current is None:
            continue
        if line.startswith("}"):
            if best:
                out[current] = best[1]
            current = None
            continue
        op = re.search(r'op_name="([^"]*)"', line)
        if not op:
            continue
        rank = 0 if re.search(r"\s(convolution|dot|custom-call)\(", line) else 1
        if best is None or rank < best[0]:
            best = (rank, op.group(1))
    return out


def profile_time(case, runs: int) -> tuple[dict, float]:
    import jax

    hlo = case.compiled.as_text()
    instr = instructions(hlo)
    fused = fusion_op_names(hlo)
    calls = {}
    for line in hlo.splitlines():
        m = re.match(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*calls=%?([\w.\-]+)", line)
        if m:
            calls[m.group(1)] = m.group(2)
    case.run()  # warm-up
    folder = tempfile.mkdtemp(prefix="evloc_profile_")
    t0 = time.perf_counter()
    with jax.profiler.trace(folder, create_perfetto_trace=True):
        for _ in range(runs):
            case.run()
    wall = (time.perf_counter() - t0) / runs
    path = sorted(glob.glob(os.path.join(folder, "**", "perfetto_trace.json.gz"), recursive=True))[-1]
    data = json.load(gzip.open(path))
    events = data["traceEvents"] if isinstance(data, dict) else data
    totals = collections.Counter()
    top = collections.Counter()
    for e in events:
        if e.get("ph") != "X":
            continue
        name = e.get("name", "")
        if name not in instr:
            continue
        opcode, op_name = instr[name]
        if opcode in ("while", "conditional", "call"):
            continue  # containers: their operations have their own events
        if name in calls and calls[name] in fused:
            op_name = fused[calls[name]] or op_name
        direction = "bwd" if "transpose(" in op_name else "fwd"
        totals[(part_of(op_name), direction)] += e.get("dur", 0.0) / 1e3 / runs  # ms per step
        top[(name, opcode, op_name)] += e.get("dur", 0.0) / 1e3 / runs
    return dict(totals), wall, top


def residuals(case) -> dict:
    """Bytes the forward keeps for the backward pass, by network part (training cases)."""
    import jax
    import numpy as np
    from jax._src.ad_checkpoint import saved_residuals

    from evloc_jax.training.loss import sequence_loss

    model, batch = case.model, case.args[1]
    state = case.args[0]

    def loss(params):
        out, _ = model.apply({"params": params, "batch_stats": state.batch_stats},
                             batch["depth"], batch["events"], iters=case.iters, train=True,
                             mutable=["batch_stats"], rngs={"dropout": jax.random.PRNGKey(0)})
        return sequence_loss(out.flow_up, batch["flow"], batch["mask"], 0.8)[0]

    out = collections.Counter()
    for aval, where in saved_residuals(loss, state.params):
        if "from the argument" in where:
            continue  # the parameters themselves
        nbytes = int(np.prod(aval.shape)) * aval.dtype.itemsize
        m = re.search(r"evloc_jax/models/(\w+)\.py|baseline_model\.py:(\d+)|(\w+\.py)", where)
        key = m.group(0) if m else where[:60]
        out[(key, where.split(" from ")[-1][:90])] += nbytes
    return dict(out)


def main(argv=None) -> int:
    from experiments.bench_model import CASES, Case

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--case", default="train-256x320-b2", choices=list(CASES))
    p.add_argument("--impl", default="new", choices=("new", "baseline"))
    p.add_argument("--runs", type=int, default=2)
    p.add_argument("--remat", action="store_true")
    p.add_argument("--residuals", action="store_true", help="also list the saved residuals")
    p.add_argument("--top", type=int, default=0, help="also list the N slowest operations")
    p.add_argument("--detail", default=None,
                   help="a part (e.g. encoders) whose time to split by operation kind")
    args = p.parse_args(argv)
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_cpu_enable_xprof_traceme=true").strip()
    case = Case(args.case, args.impl, args.remat)
    compile_s = case.compile()
    mem = case.xla_bytes()
    print(f"{args.case} ({args.impl}{', remat' if args.remat else ''}): compile {compile_s:.1f} s; "
          f"XLA memory: arguments {mem['argument'] / 2**20:.0f} MiB, outputs "
          f"{mem['output'] / 2**20:.0f} MiB, temporaries {mem['temp'] / 2**20:.0f} MiB, aliased "
          f"{mem['alias'] / 2**20:.0f} MiB")
    totals, wall, top = profile_time(case, args.runs)
    total = sum(totals.values())
    print(f"wall {wall * 1e3:.0f} ms per step; operations {total:.0f} ms")
    print("| part | forward ms | backward ms | share |")
    print("|---|---|---|---|")
    parts = [p for p, _ in PARTS] + ["other"]
    for part in parts:
        f, b = totals.get((part, "fwd"), 0.0), totals.get((part, "bwd"), 0.0)
        if f + b > 0:
            print(f"| {part} | {f:.0f} | {b:.0f} | {100 * (f + b) / total:.1f} % |")
    if args.top:
        print("| operation | opcode | ms | name stack |")
        print("|---|---|---|---|")
        for (name, opcode, op_name), ms in top.most_common(args.top):
            print(f"| {name} | {opcode} | {ms:.1f} | {op_name[-110:]} |")
    for detail in (args.detail.split(",") if args.detail else []):
        kinds = collections.Counter()
        for (name, opcode, op_name), ms in top.items():
            if part_of(op_name) != detail:
                continue
            tail = re.sub(r"\d+", "", "/".join(op_name.split("/")[-2:]))
            kind = "conv/dot" if opcode in ("convolution", "dot") or "ynn" in name else tail
            direction = "bwd" if "transpose(" in op_name else "fwd"
            kinds[(direction, kind, opcode)] += ms
        print(f"| {detail}: direction | kind | opcode | ms |")
        print("|---|---|---|---|")
        for (d, kind, opcode), ms in kinds.most_common(15):
            print(f"| {d} | {kind} | {opcode} | {ms:.1f} |")
    if args.residuals and case.kind == "train":
        res = residuals(case)
        print("| saved for the backward pass | MiB |")
        print("|---|---|")
        for (key, where), n in sorted(res.items(), key=lambda kv: -kv[1])[:40]:
            print(f"| {key}: {where} | {n / 2**20:.1f} |")
        print(f"| total | {sum(res.values()) / 2**20:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
