"""Tracking a flight: continuous localisation along a trajectory (docs/tracking.md).

  config      TrackConfig, the [track] section
  motion      the motion model: a robust fit of a constant pose, velocity or acceleration on SE(3)
  gate        accepting or rejecting a window's estimate
  tracker     ``track``: the loop over the windows of one sequence, through pose.localize
  trajectory  TUM files; metrics: ATE and RPE; report: summary and files; plots: its figures
"""

from evloc_jax.tracking.config import TrackConfig

__all__ = ["TrackConfig", "track", "TrackResult"]


def __getattr__(name: str):
    if name in ("track", "TrackResult"):
        from evloc_jax.tracking import tracker

        return getattr(tracker, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
