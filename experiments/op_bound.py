"""How close a step runs to its own arithmetic: every convolution and matrix product of the step,
run alone at its shapes, against the step (docs/models.md, "Speed").

    python -m experiments.op_bound --case train-256x320-b2
    python -m experiments.op_bound --case train-synthetic_small --impl baseline --top 10

The cases and implementations are experiments.bench_model's. The step's jaxpr gives each
distinct convolution and matrix product with the number of times one step runs it
(experiments.flops, scan bodies counted per iteration); each is jitted alone and timed (median of
``--rounds``), and the sum of count x time is the step's arithmetic at the speed XLA's CPU
kernels give these shapes on their own, without the elementwise work, gathers and loop overhead
between them. Printed: the step time, that sum, their ratio, the work in GFLOP and the rate of
each, and the ``--top`` operations by their share of the sum.
"""

from __future__ import annotations

import argparse
import statistics
import sys

from experiments.bench_model import CASES, IMPLS, Case


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--case", default="train-synthetic_small", choices=sorted(CASES))
    p.add_argument("--impl", default="new", choices=IMPLS)
    p.add_argument("--rounds", type=int, default=3, help="timed calls of the step and of each operation")
    p.add_argument("--top", type=int, default=8, help="operations listed by their share")
    args = p.parse_args(argv)

    import jax

    from experiments.flops import arithmetic_ops, standalone_seconds

    case = Case(args.case, args.impl)
    ops = arithmetic_ops(jax.make_jaxpr(case.fn)(*case.args).jaxpr)
    case.compile()
    case.run()
    step = statistics.median(case.run() for _ in range(args.rounds))
    rows = []
    for n, flops, eqn in ops.values():
        seconds = standalone_seconds(eqn, args.rounds)
        rows.append((n * seconds, n, flops, seconds, eqn))
    alone = sum(r[0] for r in rows)
    work = sum(r[1] * r[2] for r in rows)
    print(f"{args.case} ({args.impl}), {jax.devices()[0].device_kind}: {len(rows)} distinct "
          f"convolutions and matrix products, {sum(r[1] for r in rows)} calls per step")
    print("| | seconds | GFLOP | GFLOP/s |")
    print("|---|---|---|---|")
    print(f"| the step | {step:.3f} | {work / 1e9:.1f} | {work / 1e9 / step:.0f} |")
    print(f"| its convolutions and products, each alone | {alone:.3f} | {work / 1e9:.1f} | "
          f"{work / 1e9 / alone:.0f} |")
    print(f"step / alone: {step / alone:.2f}")
    print(f"\nthe {args.top} largest shares of the sum:")
    for total, n, flops, seconds, eqn in sorted(rows, key=lambda r: -r[0])[:args.top]:
        shapes = " x ".join(str(tuple(v.aval.shape)) for v in eqn.invars)
        print(f"  {100 * total / alone:5.1f} %  {n:4d} x {seconds * 1e3:7.2f} ms  "
              f"{flops / 1e9 / seconds:5.0f} GFLOP/s  {eqn.primitive.name} {shapes}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
