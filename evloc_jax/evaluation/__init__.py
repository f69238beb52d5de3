"""The evaluation harness over a split: errors, tables, per-sample CSV, summary and plots."""

from evloc_jax.evaluation.harness import EvalResult, evaluate, memoised

__all__ = ["EvalResult", "evaluate", "memoised"]
