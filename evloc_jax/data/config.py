"""``DataConfig``: the ``[data]`` section, which sequences are read and how samples are built.

Splits (docs/method.md §1, §5): training reads ``train_sequences`` with every camera of
``train_cameras``; the test split is ``test_sequence`` with ``test_camera`` and the fixed
perturbation CSV ``test_perturbations``; validation, which chooses the ``best`` checkpoint, is
either a sequence of its own (``val_sequence``) or the last ``val_share`` of every training
sequence's poses, held out of training. Validation never reads the test sequence unless
``val_on_test`` says so explicitly (docs/training.md).
Units: metres, degrees where the name says ``_deg``, microseconds (``window_us``), pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

from evloc_jax.events.registry import REPRESENTATIONS
from evloc_jax.geometry.depth import MAX_DEPTH, OCCLUSION_KERNEL, OCCLUSION_THRESHOLD
from evloc_jax.options import check

DATASETS = ("m3ed", "mvsec")
CAMERAS = ("left", "right")
# the event representations, and the conventional-camera baseline (one grey channel)
FRAME_KINDS = (*REPRESENTATIONS, "grayscale")


@dataclass(frozen=True)
class DataConfig:
    dataset: str = "m3ed"  # "m3ed" | "mvsec"; synthetic sequences use the m3ed layout
    root: str = "data"  # folder holding <seq>_data.h5, <seq>_pose_gt.h5, <seq>_global.pcd
    train_sequences: tuple[str, ...] = ()
    train_cameras: tuple[str, ...] = ("left", "right")
    # validation: a sequence of its own, or (val_share > 0) the last share of every training
    # sequence's poses, left out of training; both empty/0: no validation (no best checkpoint)
    val_sequence: str = ""
    val_camera: str = "left"
    val_perturbations: str = ""  # CSV as test_perturbations; "" = drawn from perturbation_seed + 1
    val_share: float = 0.0
    val_on_test: bool = False  # allow val_sequence = test_sequence (selecting on the test set)
    test_sequence: str = ""
    test_camera: str = "left"
    # CSV id,tx,ty,tz,rx,ry,rz (method.md §5); "" = <cache_dir or root>/<name derived from the
    # test sequence and the box>, generated once from perturbation_seed and then kept
    test_perturbations: str = ""
    perturbation_seed: int = 0
    max_rot_deg: float = 5.0
    max_trans: float = 0.5  # metres
    max_z: float = 0.1  # metres, limit of |tz|
    margin: int = 70  # pose indices skipped at each end of a sequence
    window_us: int = 100_000
    crop: tuple[int, int] = (600, 960)  # (H, W) pixels, multiples of 8 (the network's 1/8 grid)
    local_map_x: tuple[float, float] = (-1.0, 10.0)  # metres, LiDAR frame
    local_map_y: tuple[float, float] = (-5.0, 5.0)
    max_depth: float = MAX_DEPTH  # metres; depth input = depth / max_depth
    occlusion_kernel: int = OCCLUSION_KERNEL
    occlusion_threshold: float = OCCLUSION_THRESHOLD
    representation: str = "tsts"
    augment: bool = True
    mirror_p: float = 0.5
    rotate_deg: float = 5.0
    cache_dir: str = ""  # "" = no cache
    batch_size: int = 2
    num_workers: int = 0
    shuffle_seed: int = 0

    def __post_init__(self):
        check(self.dataset in DATASETS,
              f"data.dataset = {self.dataset!r}; choose one of {', '.join(DATASETS)}")
        check(self.representation in FRAME_KINDS, f"data.representation = {self.representation!r}; "
              f"choose one of {', '.join(FRAME_KINDS)}")
        for name in ("test_camera", "val_camera"):
            value = getattr(self, name)
            check(value in CAMERAS, f"data.{name} = {value!r}; use 'left' or 'right'")
        for cam in self.train_cameras:
            check(cam in CAMERAS, f"data.train_cameras holds {cam!r}; use 'left' and/or 'right'")
        check(len(self.crop) == 2 and all(v > 0 and v % 8 == 0 for v in self.crop),
              f"data.crop = {list(self.crop)} must be [H, W], positive multiples of 8")
        check(self.batch_size > 0, f"data.batch_size = {self.batch_size} must be > 0")
        check(self.num_workers >= 0, f"data.num_workers = {self.num_workers} must be >= 0")
        check(self.margin >= 0, f"data.margin = {self.margin} must be >= 0")
        check(self.window_us > 0, f"data.window_us = {self.window_us} must be > 0 microseconds")
        check(self.max_depth > 0, f"data.max_depth = {self.max_depth} must be > 0 metres")
        check(self.occlusion_kernel >= 1,
              f"data.occlusion_kernel = {self.occlusion_kernel} must be >= 1 pixel")
        check(0.0 <= self.val_share < 1.0, f"data.val_share = {self.val_share} must lie in [0, 1) "
              "(the share of each training sequence's poses held out for validation)")
        check(not (self.val_sequence and self.val_share > 0.0),
              "data.val_sequence and data.val_share are both set; validate on one of them")
        check(not self.val_sequence or self.val_sequence not in self.train_sequences,
              f"data.val_sequence = {self.val_sequence!r} is also a training sequence; validate "
              "on another one, or use data.val_share to hold out part of each training sequence")
        check(self.val_on_test or not self.val_sequence or self.val_sequence != self.test_sequence,
              f"data.val_sequence = data.test_sequence = {self.test_sequence!r}: choosing the "
              "checkpoint on the test set inflates its figures; validate on another sequence or "
              "on data.val_share, or set data.val_on_test = true to do it knowingly")

    @property
    def frame_channels(self) -> int:
        """Channels of the network's event input for ``representation`` (grayscale: 1)."""
        if self.representation == "grayscale":
            return 1
        return REPRESENTATIONS[self.representation][1]()

    @property
    def has_validation(self) -> bool:
        return bool(self.val_sequence) or self.val_share > 0.0
