"""``TrackConfig``: the ``[track]`` section, how ``evloc track`` follows a flight (docs/tracking.md).

Every default is written once, here; the values marked "validation" were chosen on the tracking
validation flights (``experiments/track_benchmark.py``, docs/tracking.md), never on the test
flights. Units: metres, degrees where the name says ``_deg``, seconds where it says ``_s``,
pixels where it says ``_px``.
"""

from __future__ import annotations

from dataclasses import dataclass

from evloc_jax.options import check


@dataclass(frozen=True)
class TrackConfig:
    # motion model: constant velocity on SE(3), the body-frame twist between the output poses
    # velocity_span_s apart (0: constant position; constant position too until the trajectory
    # since the last acquisition is that long), applied over the time to the next window
    velocity_span_s: float = 0.5  # validation
    # share of an accepted correction that is applied (1: the estimate as it is; below 1 the
    # output is pulled towards the prediction, a constant-gain filter on SE(3))
    gain: float = 0.5  # validation
    # the gate: an estimate is accepted when all hold
    min_inliers: int = 200  # PnP inliers
    max_residual_px: float = 6.0  # median reprojection error of the PnP matches at the estimate
    max_jump_m: float = 0.25  # correction from the prediction while tracking
    max_jump_deg: float = 4.0
    # while searching (the first window, and when lost) the prediction is far off: a wider gate
    search_jump_m: float = 1.0
    search_jump_deg: float = 10.0
    search_max_residual_px: float = 6.0  # the residual limit while searching
    # after this many windows in a row without an accepted estimate the tracker is lost
    lost_after: int = 5  # validation
    # the wider search while searching: flow + PnP passes (method.md §10's extension) and RAFT
    # iterations (the [localize] section's are used while tracking)
    search_passes: int = 2
    search_iters: int = 12
    # map points farther than this outside the image at the predicted pose are dropped before
    # localisation (the depth input is the same; it bounds the edge alignment's work)
    view_margin_px: float = 8.0
    # the figures of the report: overlays drawn along the flight
    overlays: int = 4

    def __post_init__(self):
        check(self.velocity_span_s >= 0, f"track.velocity_span_s = {self.velocity_span_s} must be "
              ">= 0 s (0: constant position)")
        check(0 < self.gain <= 1, f"track.gain = {self.gain} must lie in (0, 1]")
        check(self.min_inliers >= 4, f"track.min_inliers = {self.min_inliers} must be >= 4 (PnP)")
        for name in ("max_residual_px", "max_jump_m", "max_jump_deg", "search_jump_m",
                     "search_jump_deg", "search_max_residual_px"):
            check(getattr(self, name) > 0, f"track.{name} = {getattr(self, name)} must be > 0")
        check(self.search_jump_m >= self.max_jump_m and self.search_jump_deg >= self.max_jump_deg,
              f"track.search_jump_m/_deg ({self.search_jump_m}, {self.search_jump_deg}) must be at "
              f"least track.max_jump_m/_deg ({self.max_jump_m}, {self.max_jump_deg})")
        check(self.lost_after >= 1, f"track.lost_after = {self.lost_after} must be >= 1 window")
        check(self.search_passes >= 1, f"track.search_passes = {self.search_passes} must be >= 1")
        check(self.search_iters >= 1, f"track.search_iters = {self.search_iters} must be >= 1")
        check(self.view_margin_px >= 0, f"track.view_margin_px = {self.view_margin_px} must be >= 0")
        check(self.overlays >= 0, f"track.overlays = {self.overlays} must be >= 0")
