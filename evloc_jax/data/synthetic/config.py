"""SimulationConfig: every knob of the synthetic M3ED-layout sequences, validated up front."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields


@dataclass(frozen=True)
class SimulationConfig:
    """Settings of one simulated sequence (metres, seconds, radians unless the name says deg).

    Camera: width x height pixels, focal = ``focal_ratio * width`` (M3ED's Prophesee: ~0.8),
    principal point at the image centre. ``right_camera`` adds a second camera ``baseline`` m to
    the right of the left one.
    Events: contrast threshold ``contrast`` (log intensity) with per-pixel mismatch
    ``contrast_sigma`` (std, absolute), ``refractory_us``, background activity ``noise_rate_hz``
    per pixel, ``hot_pixels`` pixels firing at ``hot_pixel_rate_hz``. Rendering: ``supersample``
    sub-samples per pixel axis, Gaussian lens PSF ``psf_sigma_px``; renders are placed adaptively so
    no pixel's log intensity changes by more than ``max_log_step * contrast`` between renders
    (down to ``min_render_dt_us``; beyond that the crossings are still interpolated exactly).
    Flight: an orbit of radius ``orbit_radius`` (None: 0.6 x the room's smaller half-width) at
    ``speed`` m/s, looking at the middle of the room, with extra rotation wobble ``wobble_deg``.
    ``texture_contrast`` in [0, 1] scales the contrast of the face textures (0: plain faces).
    Map: points every ``map_spacing`` m on all surfaces, Gaussian noise ``map_noise`` m along the
    surface normal, ``map_holes`` empty discs of 0.3-0.8 m radius, a fraction ``map_outliers`` of
    points scattered in the room. Ground truth: labelled poses = rendering poses times a random
    offset per pose of up to ``gt_offset_deg`` / ``gt_offset_m`` (0: exact labels).
    """

    width: int = 320
    height: int = 240
    duration: float = 2.0
    focal_ratio: float = 0.8
    right_camera: bool = True
    baseline: float = 0.12
    contrast: float = 0.2
    contrast_sigma: float = 0.02
    refractory_us: int = 100
    noise_rate_hz: float = 0.1
    hot_pixels: int = 0
    hot_pixel_rate_hz: float = 200.0
    supersample: int = 2
    psf_sigma_px: float = 1.0
    max_log_step: float = 1.0
    min_render_dt_us: int = 100
    max_render_dt_us: int = 20_000
    refine_tile_px: int = 16
    speed: float = 1.0
    orbit_radius: float | None = None
    wobble_deg: float = 4.0
    room_size: tuple[float, float, float] | None = None
    n_objects: int = 5
    n_panels: int = 4
    texture_contrast: float = 1.0
    map_spacing: float = 0.07
    map_noise: float = 0.01
    map_holes: int = 0
    map_outliers: float = 0.0
    gt_offset_deg: float = 0.0
    gt_offset_m: float = 0.0
    grayscale: bool = True
    pose_rate_hz: float = 10.0

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"SimulationConfig.{f.name} = {v} is not finite")

        def need(cond, what, fix):
            if not cond:
                raise ValueError(f"SimulationConfig: {what}; {fix}")

        need(self.width > 0 and self.height > 0, f"resolution {self.width}x{self.height} is not positive",
             "give width and height > 0")
        need(self.width >= 16 and self.height >= 16, f"resolution {self.width}x{self.height} is too small",
             "use at least 16 x 16 pixels")
        need(self.duration > 0, f"duration {self.duration} s is not positive", "give duration > 0")
        need(self.focal_ratio > 0, f"focal_ratio {self.focal_ratio} is not positive", "use e.g. 0.8")
        need(self.baseline > 0 or not self.right_camera, f"baseline {self.baseline} m", "use > 0")
        need(self.contrast > 0, f"contrast threshold {self.contrast} is not positive", "use e.g. 0.2")
        need(0 <= self.contrast_sigma < self.contrast, f"contrast_sigma {self.contrast_sigma}",
             "use 0 <= contrast_sigma < contrast")
        need(self.refractory_us >= 0, f"refractory_us {self.refractory_us} is negative", "use >= 0")
        need(self.noise_rate_hz >= 0, f"noise_rate_hz {self.noise_rate_hz} is negative", "use >= 0")
        need(self.hot_pixels >= 0 and self.hot_pixel_rate_hz >= 0, "hot pixel settings are negative",
             "use >= 0")
        need(self.supersample >= 1, f"supersample {self.supersample}", "use an integer >= 1")
        need(self.psf_sigma_px >= 0, f"psf_sigma_px {self.psf_sigma_px} is negative", "use >= 0")
        need(self.max_log_step > 0, f"max_log_step {self.max_log_step}", "use > 0 (1.0 = one step)")
        need(0 < self.min_render_dt_us <= self.max_render_dt_us, "render interval bounds are wrong",
             "use 0 < min_render_dt_us <= max_render_dt_us")
        need(self.refine_tile_px >= 0, f"refine_tile_px {self.refine_tile_px} is negative",
             "use 0 (whole-frame renders) or a tile size in pixels, e.g. 16")
        need(self.speed >= 0, f"speed {self.speed} m/s is negative", "use >= 0 (0: hovering)")
        need(self.orbit_radius is None or self.orbit_radius > 0, f"orbit_radius {self.orbit_radius}",
             "use > 0 or None")
        need(self.wobble_deg >= 0, f"wobble_deg {self.wobble_deg} is negative", "use >= 0")
        need(self.room_size is None or (len(self.room_size) == 3 and min(self.room_size) >= 2.0),
             f"room_size {self.room_size}", "give (x, y, z) metres, each >= 2")
        need(self.n_objects >= 0 and self.n_panels >= 0, "n_objects / n_panels negative", "use >= 0")
        need(0 <= self.texture_contrast <= 1, f"texture_contrast {self.texture_contrast}",
             "use a value in [0, 1] (0: plain faces)")
        need(self.map_spacing > 0, f"map density: map_spacing {self.map_spacing} m is not positive",
             "use e.g. 0.07 (points every 7 cm)")
        need(self.map_spacing >= 0.005, f"map_spacing {self.map_spacing} m is absurdly dense", "use >= 0.005")
        need(self.map_noise >= 0, f"map_noise {self.map_noise} is negative", "use >= 0")
        need(self.map_holes >= 0, f"map_holes {self.map_holes} is negative", "use >= 0")
        need(0 <= self.map_outliers < 1, f"map_outliers {self.map_outliers}", "use a fraction in [0, 1)")
        need(self.gt_offset_deg >= 0 and self.gt_offset_m >= 0, "gt offsets are negative", "use >= 0")
        need(self.pose_rate_hz > 0, f"pose_rate_hz {self.pose_rate_hz}", "use > 0 (M3ED: 10)")
        need(self.duration * self.pose_rate_hz >= 1, f"duration {self.duration} s holds no second pose",
             "use duration >= 1 / pose_rate_hz")

    @property
    def intrinsics(self) -> tuple[float, float, float, float]:
        """[fx, fy, cx, cy] in pixels (OpenCV convention: pixel centres at integers)."""
        f = self.focal_ratio * self.width
        return (f, f, (self.width - 1) / 2, (self.height - 1) / 2)
