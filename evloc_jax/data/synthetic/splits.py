"""Every simulated scene of the synthetic benchmark, by camera and split, with its seed: the one
place that says which scene is for training, validation or testing.

    from evloc_jax.data.synthetic.splits import SCENES, scenes, scene
    scenes("small", "test")     # the held-out test scenes of the small camera
    scene("synth_val_0").config()   # its SimulationConfig

A seed fixes a scene's room, objects and flight, whatever the camera, so seeds are disjoint over
all splits and cameras (``check_disjoint``; the biased-label scenes reuse two training scenes'
seeds on purpose, with offset labels). Each test or validation scene draws its perturbations
from its own seed (``Scene.perturbation_seed``), so no two scenes share a perturbation file.

Cameras (presets of ``presets.py``): "small" (160 x 128 px, focal 128 px: the shipped
checkpoint's) and "large" (320 x 256 px, focal 256 px: the same field of view at twice the
pixels per degree). The "legacy" scenes are the two scenes of the earlier rounds of the
benchmark, on which settings were chosen: kept to reproduce those figures, not a test set.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from evloc_jax.data.synthetic.config import SimulationConfig

# fields of the biased-label scenes (the simulator's ground-truth offset knob)
BIAS = (("gt_offset_deg", 1.0), ("gt_offset_m", 0.05))


@dataclass(frozen=True)
class Scene:
    """One simulated sequence: its name, simulator seed, length (s), cameras, camera preset and
    extra SimulationConfig fields."""

    name: str
    seed: int
    duration: float
    right_camera: bool
    camera: str = "small"
    extra: tuple = field(default=())

    @property
    def perturbation_seed(self) -> int:
        """The seed of this scene's test / validation perturbations: its own."""
        return self.seed

    def config(self, **overrides) -> SimulationConfig:
        from evloc_jax.data.synthetic.presets import simulation_config

        return simulation_config(self.camera, {**dict(self.extra), "duration": self.duration,
                                               "right_camera": self.right_camera, **overrides})


def _many(prefix: str, seeds, duration: float, right: bool, camera: str, start: int = 0,
          extra: tuple = ()) -> list[Scene]:
    return [Scene(f"{prefix}_{start + k}", s, duration, right, camera, extra)
            for k, s in enumerate(seeds)]


# split -> scenes, per camera
SCENES: dict[str, dict[str, list[Scene]]] = {
    "small": {
        # the shipped checkpoint's training scenes (seeds 0..59 and 1000..1239)
        "train": (_many("synth_train", range(6), 4.0, True, "small")
                  + _many("synth_train", range(6, 60), 2.0, True, "small", start=6)
                  + _many("synth_train", range(1000, 1240), 2.0, True, "small", start=60)),
        "biased": _many("synth_biased", range(2), 4.0, True, "small", extra=BIAS),
        "val": _many("synth_val", range(60, 64), 3.0, False, "small"),
        "test": _many("small_test", range(4000, 4024), 3.0, False, "small"),
        "legacy": _many("synth_test", range(100, 102), 3.0, False, "small"),
        "demo": [Scene("demo_heldout", 2024, 2.0, False, "small")],
        # whole flights for the tracker (experiments.track_benchmark): every [track] setting is
        # chosen on track_val, track_test is held out; the 2x faster variants fly the same rooms
        # (10 s simulated, the benchmark tracks their first 5 s)
        "track_val": _many("track_val", range(5000, 5006), 10.0, False, "small"),
        "track_test": _many("track_test", range(5100, 5104), 10.0, False, "small"),
        "track_test_fast": [Scene(f"track_test_{k}_fast", 5100 + k, 10.0, False, "small",
                                  (("speed", 1.0),)) for k in range(4)],
    },
    "large": {
        "train": _many("large_train", range(8000, 8300), 2.0, True, "large"),
        "val": _many("large_val", range(8900, 8904), 3.0, False, "large"),
        "test": _many("large_test", range(9000, 9024), 3.0, False, "large"),
    },
}
SPLITS = ("train", "biased", "val", "test", "legacy", "demo", "track_val", "track_test",
          "track_test_fast")
# scenes that may share a seed: the biased-label copies of two training scenes, and the faster
# flights through the tracker's test rooms
SHARED_SEEDS = ({("synth_biased_0", "synth_train_0"), ("synth_biased_1", "synth_train_1")}
                | {(f"track_test_{k}_fast", f"track_test_{k}") for k in range(4)})


def scenes(camera: str, split: str) -> list[Scene]:
    """The scenes of one split of one camera; ValueError naming the known ones otherwise."""
    if camera not in SCENES:
        raise ValueError(f"unknown synthetic camera {camera!r}; known: {', '.join(SCENES)}")
    if split not in SCENES[camera]:
        raise ValueError(f"camera {camera!r} has no split {split!r}; its splits: "
                         f"{', '.join(SCENES[camera])}")
    return list(SCENES[camera][split])


def all_scenes() -> list[Scene]:
    return [s for splits in SCENES.values() for group in splits.values() for s in group]


def scene(name: str) -> Scene:
    """The scene called ``name``."""
    for s in all_scenes():
        if s.name == name:
            return s
    raise ValueError(f"no synthetic scene {name!r} (evloc_jax.data.synthetic.splits lists them)")


def split_of(name: str) -> tuple[str, str]:
    """(camera, split) of the scene called ``name``."""
    for camera, splits in SCENES.items():
        for split, group in splits.items():
            if any(s.name == name for s in group):
                return camera, split
    raise ValueError(f"no synthetic scene {name!r} (evloc_jax.data.synthetic.splits lists them)")


def is_test_scene(name: str) -> bool:
    """True for a scene of a test split ("test", "track_test", ...), which no choice may look at."""
    try:
        return "test" in split_of(name)[1]
    except ValueError:
        return False


def check_disjoint() -> None:
    """ValueError when two scenes share a name, or a seed (but for ``SHARED_SEEDS``)."""
    seen_names, seen_seeds = {}, {}
    for s in all_scenes():
        if s.name in seen_names:
            raise ValueError(f"two synthetic scenes are called {s.name!r}")
        seen_names[s.name] = s
        other = seen_seeds.get(s.seed)
        if other is not None and (s.name, other.name) not in SHARED_SEEDS:
            raise ValueError(f"scenes {other.name!r} and {s.name!r} share seed {s.seed}: the same "
                             "room and flight in two splits")
        seen_seeds.setdefault(s.seed, s)


check_disjoint()
