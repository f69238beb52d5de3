"""``TrainConfig``: the ``[train]`` section, optimisation and the run folder (docs/method.md §9).

``weight_decay`` defaults to the paper's 1e-4 (the release's command line uses 5e-5).
"""

from __future__ import annotations

from dataclasses import dataclass

from evloc_jax.options import check

SCHEDULES = ("onecycle", "constant")
OAM_GRADIENTS = ("stop", "through")  # "stop": the release (the OAM head gets no gradient)


@dataclass(frozen=True)
class TrainConfig:
    lr: float = 4e-5
    weight_decay: float = 1e-4
    eps: float = 1e-8
    epochs: int = 100
    schedule: str = "onecycle"  # "onecycle" | "constant"
    warmup: float = 0.05  # one-cycle pct_start
    clip_norm: float = 1.0
    iters: int = 12
    gamma: float = 0.8
    oam_gradient: str = "stop"  # "stop" (release) | "through"
    # > 0 (an extension, not in the paper): add this times the size of the pose error the flow
    # error implies (training/pose_loss.py; 1 unit = 0.1 m or 1 degree) to the flow loss
    pose_loss_weight: float = 0.0
    # > 0: the pose loss fits only the pixels whose flow error is below this many pixels (as
    # RANSAC keeps its inliers); 0: every supervised pixel
    pose_loss_inlier_px: float = 0.0
    workdir: str = "runs/default"
    keep: int = 3  # latest checkpoints kept
    val_every: int = 1  # epochs between validations
    log_every: int = 50  # steps between metric lines
    init_from: str = ""  # fine-tuning: a run folder, its checkpoints/ or latest/, or a .pth

    def __post_init__(self):
        check(self.schedule in SCHEDULES,
              f"train.schedule = {self.schedule!r}; choose one of {', '.join(SCHEDULES)}")
        check(self.oam_gradient in OAM_GRADIENTS,
              f"train.oam_gradient = {self.oam_gradient!r}; choose one of {', '.join(OAM_GRADIENTS)}")
        for name in ("lr", "epochs", "iters", "keep", "val_every", "log_every"):
            value = getattr(self, name)
            check(value > 0, f"train.{name} = {value} must be > 0")
        check(0.0 < self.warmup < 1.0, f"train.warmup = {self.warmup} must lie in (0, 1)")
        check(self.pose_loss_weight >= 0.0, f"train.pose_loss_weight = {self.pose_loss_weight} "
              "must be >= 0 (0 turns the pose loss off)")
        check(self.pose_loss_inlier_px >= 0.0, f"train.pose_loss_inlier_px = "
              f"{self.pose_loss_inlier_px} must be >= 0 pixels (0 fits every supervised pixel)")
