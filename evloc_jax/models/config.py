"""RAFTConfig: the static (hashable) configuration of EventDepthRAFT (method.md §8)."""

from __future__ import annotations

import dataclasses
from typing import Any

WARP_MODES = ("release", "exact")


@dataclasses.dataclass(frozen=True)
class RAFTConfig:
    """Configuration of the event-depth RAFT network.

    event_channels: channels C of the event frame (TSTS/TS/SILC/count 2, voxel grid B, gray 1).
    feature_dim: output channels of the two feature encoders (256).
    hidden_dim, context_dim: GRU hidden state and context channels (128 + 128 = cnet output).
    corr_levels, corr_radius: correlation pyramid levels (4) and lookup radius (4).
    iters: default number of refinement iterations when ``iters`` is not passed (12 = training).
    dropout: Dropout2d rate on the encoder outputs in training (release default 0).
    oam: add the offset alleviation module (auxiliary pose head, method.md §8).
    image_size: (H, W) input size in pixels; fixes the OAM's first FC input size (only used when
        ``oam`` is on; 600 x 960 gives 19*30*19*30).
    oam_dropout: dropout on the OAM's flattened correlation in training (0.1).
    oam_warp: "release" reproduces the release's feature warp (grid_sample with align_corners
        False on a grid normalised by W-1, so a sample lands at x * W/(W-1) - 0.5); "exact"
        samples at x + flow.
    remat: rematerialise each update iteration in the backward pass (nn.remat): less memory,
        about one more forward of the update block per iteration.
    context_norm: "batch" (the release's context encoder) or "instance" (per-sample, no
        parameters: no train/test gap from batch statistics; docs/results.md says why the
        small synthetic model uses it).
    encoder_widths: channels of the three encoder stages (1/2, 1/4, 1/8 resolution), all three
        encoders; (64, 96, 128) is RAFT's and the release's. Narrower stages cut the encoders'
        cost, which dominates a small model's step (an extension for CPU budgets).
    """

    event_channels: int = 2
    feature_dim: int = 256
    hidden_dim: int = 128
    context_dim: int = 128
    corr_levels: int = 4
    corr_radius: int = 4
    iters: int = 12
    dropout: float = 0.0
    oam: bool = False
    image_size: tuple[int, int] = (600, 960)
    oam_dropout: float = 0.1
    oam_warp: str = "release"
    remat: bool = False
    context_norm: str = "batch"
    encoder_widths: tuple[int, int, int] = (64, 96, 128)

    def __post_init__(self):
        ints = ("event_channels", "feature_dim", "hidden_dim", "context_dim", "corr_levels",
                "corr_radius", "iters")
        for name in ints:
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"RAFTConfig.{name} must be a positive int, got {v!r}")
        for name in ("dropout", "oam_dropout"):
            v = getattr(self, name)
            if not 0.0 <= float(v) < 1.0:
                raise ValueError(f"RAFTConfig.{name} must be in [0, 1), got {v!r}")
        size = tuple(int(s) for s in self.image_size)
        if len(size) != 2 or size[0] % 8 or size[1] % 8 or min(size) < 8:
            raise ValueError(
                f"RAFTConfig.image_size must be (H, W), multiples of 8, got {self.image_size!r}")
        object.__setattr__(self, "image_size", size)
        widths = tuple(self.encoder_widths)
        if len(widths) != 3 or any(not isinstance(w, int) or isinstance(w, bool) or w < 1 for w in widths):
            raise ValueError(f"RAFTConfig.encoder_widths must be three positive ints (1/2, 1/4, 1/8 "
                             f"resolution stages), got {self.encoder_widths!r}")
        object.__setattr__(self, "encoder_widths", widths)
        if self.context_norm not in ("batch", "instance"):
            raise ValueError(f"RAFTConfig.context_norm must be 'batch' or 'instance', got "
                             f"{self.context_norm!r}")
        if self.oam_warp not in WARP_MODES:
            raise ValueError(f"RAFTConfig.oam_warp must be one of {WARP_MODES}, got {self.oam_warp!r}")

    @property
    def corr_channels(self) -> int:
        """Channels of one correlation lookup: levels * (2r+1)^2 (324 by default)."""
        return self.corr_levels * (2 * self.corr_radius + 1) ** 2

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RAFTConfig:
        """Build from a mapping (e.g. a TOML [model] table); unknown keys raise ValueError."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown RAFTConfig key(s) {unknown}; known: {sorted(names)}")
        d = dict(d)
        if "image_size" in d:
            d["image_size"] = tuple(d["image_size"])
        return cls(**d)
