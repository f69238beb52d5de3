"""``EvalConfig``: the ``[eval]`` section, how the harness reports (docs/method.md §11)."""

from __future__ import annotations

from dataclasses import dataclass

from evloc_jax.options import check
from evloc_jax.pose.errors import METRICS


@dataclass(frozen=True)
class EvalConfig:
    metric: str = "exact"  # "exact" | "reference" (the release's approximate inverse, method.md §11)
    out_dir: str = "results"  # where `evloc evaluate` writes its table, CSV, JSON and plots

    def __post_init__(self):
        check(self.metric in METRICS, f"eval.metric = {self.metric!r}; choose one of "
              f"{', '.join(METRICS)}")
