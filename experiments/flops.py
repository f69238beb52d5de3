"""Multiply-add work of a jitted function, counted from its jaxpr (docs/models.md, "Speed").

    from experiments.flops import count_flops
    gflop = count_flops(fn, *args) / 1e9

Counts the floating-point operations of every convolution (``conv_general_dilated``: 2 x output
elements x kernel taps x input channels per group) and matrix product (``dot_general``: 2 x
output elements x contracted size) in the function's jaxpr, its backward pass included when the
function computes gradients, entering every sub-jaxpr (jit, remat, custom_vjp, cond branches:
every branch of a cond) and multiplying a ``scan`` body by its length. The count is of the
jaxpr, before XLA removes unused results (a hand-written backward's input gradient of an input
that needs none is counted: the encoders' first convolutions, well under 1 % of a training
step). Elementwise work, reductions and gathers are not counted: on these networks they are
memory-bound and small beside the convolutions, so the count over the step's time is the
throughput of its arithmetic. XLA's own ``cost_analysis()`` counts a loop body once, which
undercounts RAFT's iterations.
"""

from __future__ import annotations

import math

import jax
from jax.extend import core as jcore


def _conv(eqn) -> int:
    rhs, out = eqn.invars[1].aval, eqn.outvars[0].aval
    spec = eqn.params["dimension_numbers"].rhs_spec  # (out feature, in feature, spatial...)
    taps = math.prod(rhs.shape[d] for d in spec[2:])
    return 2 * math.prod(out.shape) * taps * rhs.shape[spec[1]]


def _dot(eqn) -> int:
    lhs, out = eqn.invars[0].aval, eqn.outvars[0].aval
    (contract, _), _ = eqn.params["dimension_numbers"]
    return 2 * math.prod(out.shape) * math.prod(lhs.shape[d] for d in contract)


ARITHMETIC = ("conv_general_dilated", "dot_general")


def arithmetic_ops(jaxpr, times: int = 1, found: dict | None = None) -> dict:
    """Every convolution and matrix product of a ``jax.extend.core.Jaxpr`` (sub-jaxprs entered,
    a scan body counted ``length`` times): {(primitive, operand shapes and dtypes, params):
    [count, FLOPs of one]}."""
    found = {} if found is None else found
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name in ARITHMETIC:
            key = (name, tuple((v.aval.shape, str(v.aval.dtype)) for v in eqn.invars),
                   tuple(sorted((k, repr(v)) for k, v in eqn.params.items())))
            entry = found.setdefault(key, [0, _conv(eqn) if name == ARITHMETIC[0] else _dot(eqn),
                                           eqn])
            entry[0] += times
        inner = times * (int(eqn.params["length"]) if name == "scan" else 1)
        for value in eqn.params.values():
            for sub in value if isinstance(value, (list, tuple)) else (value,):
                if isinstance(sub, jcore.ClosedJaxpr):
                    sub = sub.jaxpr
                if isinstance(sub, jcore.Jaxpr):
                    arithmetic_ops(sub, inner, found)
    return found


def jaxpr_flops(jaxpr) -> int:
    """Convolution and matrix-product FLOPs of a ``jax.extend.core.Jaxpr`` (module docstring)."""
    return sum(n * flops for n, flops, _ in arithmetic_ops(jaxpr).values())


def count_flops(fn, *args) -> int:
    """Convolution and matrix-product FLOPs of one call ``fn(*args)`` (module docstring)."""
    return jaxpr_flops(jax.make_jaxpr(fn)(*args).jaxpr)


def standalone_seconds(eqn, rounds: int = 3, repeats: int = 20) -> float:
    """Wall time of one equation's operation run alone on random operands: ``repeats`` runs in
    one jitted loop (each depends on the last, so none is hoisted out of the loop, and the call's
    dispatch is shared), the median over ``rounds`` calls, divided by ``repeats``."""
    import time

    import numpy as np

    rng = np.random.default_rng(0)
    operands = [jax.numpy.asarray(rng.standard_normal(v.aval.shape), v.aval.dtype)
                for v in eqn.invars]

    def body(_, carry):
        first, rest, acc = carry
        out = eqn.primitive.bind(first + acc, *rest, **eqn.params)
        return first, rest, acc + 1e-30 * out.reshape(-1)[0]

    zero = jax.numpy.zeros((), operands[0].dtype)
    fn = jax.jit(lambda first, rest: jax.lax.fori_loop(0, repeats, body, (first, rest, zero))[2])
    jax.block_until_ready(fn(operands[0], operands[1:]))
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(operands[0], operands[1:]))
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) / repeats
