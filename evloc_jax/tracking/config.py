"""``TrackConfig``: the ``[track]`` section, how ``evloc track`` follows a flight (docs/tracking.md).

Every default is written once, here; the values marked "validation" were chosen on the tracking
validation flights (``experiments/track_benchmark.py``, docs/tracking.md), never on the test
flights. Units: metres, degrees where the name says ``_deg``, seconds where it says ``_s``,
pixels where it says ``_px``.
"""

from __future__ import annotations

from dataclasses import dataclass

from evloc_jax.options import check

LOSSES = ("huber", "tukey")  # the fit's robust losses (motion.robust_weights)


@dataclass(frozen=True)
class TrackConfig:
    # the motion model (motion.py): a robust fit of a smooth motion to the accepted estimates of
    # the last fit_span_s; the output pose is the fit's at the window, the next window starts
    # from the fit's prediction
    fit_span_s: float = 1.0  # validation (0.5 s lost a flight)
    fit_order: int = 1  # 0 constant pose, 1 constant velocity, 2 constant acceleration (not compared)
    # the order is lowered while the fitted estimates span less than order * fit_min_span_s
    # (below fit_min_span_s a moving model gives the newest estimate itself)
    fit_min_span_s: float = 0.3  # not compared
    # the prediction follows the fit's motion for this long past the newest estimate in the fit
    # (a gap of events does not stop the camera), then holds the pose it reached (inf: never)
    coast_s: float = 0.5  # validation (against inf)
    fit_loss: str = "tukey"  # validation (against huber); one of LOSSES
    # the residual of an estimate from the fit is measured in these scales (the Huber corner,
    # the Tukey cut-off): |(rotation / fit_scale_deg, translation / fit_scale_m)|
    fit_scale_m: float = 0.3  # validation (against 0.15 m / 3 deg, and 0.08 m / 1.5 deg with huber)
    fit_scale_deg: float = 6.0  # validation
    # the gate: an estimate is accepted when all hold
    min_inliers: int = 200  # PnP inliers
    max_residual_px: float = 6.0  # median reprojection error of the PnP matches at the estimate
    max_jump_m: float = 0.25  # correction from the prediction while tracking
    max_jump_deg: float = 4.0
    # while searching (the first window, and when lost) the prediction is far off: a wider gate
    search_jump_m: float = 1.0
    search_jump_deg: float = 10.0
    search_max_residual_px: float = 6.0  # the residual limit while searching
    # the probe: a window is localised a second time from the prediction moved by probe_m along
    # (1, 1, 1) / sqrt(3) and turned by probe_deg about (1, -1, 1) / sqrt(3) (predicted camera
    # frame); where the estimator corrects its start the two estimates agree. probe_ratio =
    # |(move / probe_m, turn / probe_deg)| / sqrt(2) between them (0: they agree, 1: the second
    # estimate moved with its start) is tested against max_probe_ratio while tracking and
    # search_max_probe_ratio while searching; the probe runs only where its limit is finite
    # (twice the work in those windows)
    probe_m: float = 0.2
    probe_deg: float = 2.5
    max_probe_ratio: float = float("inf")  # validation (0.7 and 1.0: worse)
    search_max_probe_ratio: float = float("inf")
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
        check(self.fit_span_s > 0, f"track.fit_span_s = {self.fit_span_s} must be > 0 s")
        check(self.fit_order in (0, 1, 2), f"track.fit_order = {self.fit_order} must be 0 (constant "
              "pose), 1 (constant velocity) or 2 (constant acceleration)")
        check(0 <= self.fit_min_span_s and self.fit_order * self.fit_min_span_s <= self.fit_span_s,
              f"track.fit_min_span_s = {self.fit_min_span_s} must be >= 0 s and, times "
              f"track.fit_order ({self.fit_order}), at most track.fit_span_s ({self.fit_span_s} s)")
        check(self.coast_s >= 0, f"track.coast_s = {self.coast_s} must be >= 0 s (inf: the "
              "prediction follows the fit without a bound)")
        check(self.fit_loss in LOSSES, f"track.fit_loss = {self.fit_loss!r} must be one of "
              + ", ".join(repr(x) for x in LOSSES))
        check(self.min_inliers >= 4, f"track.min_inliers = {self.min_inliers} must be >= 4 (PnP)")
        for name in ("fit_scale_m", "fit_scale_deg", "max_residual_px", "max_jump_m",
                     "max_jump_deg", "search_jump_m", "search_jump_deg", "search_max_residual_px"):
            check(getattr(self, name) > 0, f"track.{name} = {getattr(self, name)} must be > 0")
        check(self.search_jump_m >= self.max_jump_m and self.search_jump_deg >= self.max_jump_deg,
              f"track.search_jump_m/_deg ({self.search_jump_m}, {self.search_jump_deg}) must be at "
              f"least track.max_jump_m/_deg ({self.max_jump_m}, {self.max_jump_deg})")
        for name in ("probe_m", "probe_deg", "max_probe_ratio", "search_max_probe_ratio"):
            check(getattr(self, name) > 0, f"track.{name} = {getattr(self, name)} must be > 0"
                  + (" (inf: no probe)" if "ratio" in name else ""))
        check(self.lost_after >= 1, f"track.lost_after = {self.lost_after} must be >= 1 window")
        check(self.search_passes >= 1, f"track.search_passes = {self.search_passes} must be >= 1")
        check(self.search_iters >= 1, f"track.search_iters = {self.search_iters} must be >= 1")
        check(self.view_margin_px >= 0, f"track.view_margin_px = {self.view_margin_px} must be >= 0")
        check(self.overlays >= 0, f"track.overlays = {self.overlays} must be >= 0")
