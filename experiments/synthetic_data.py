"""The simulated sequences of the synthetic benchmark and the ablations (docs/results.md).

    python -m experiments.synthetic_data --out data/synthetic [--only train,test,biased]

Every sequence is written once (an existing one is kept). Scenes come from the simulator's seed:
training seeds 0..59 (0..5: 4 s, 6..59: 2 s); held-out test seeds 100, 101 (different rooms,
objects, textures and flights); 240 more training scenes synth_train_60..299 (seeds 1000..1239,
2 s; group ``more``: the networks of 60 scenes do worse on the test scenes than on validation);
and the biased-label training sequences, which reuse seeds 0, 1 with a random label offset per
pose (up to 1 deg / 5 cm: the simulator's ground-truth offset knob), so their events are those of
train_0/1 and only the labels differ.

Sensor 160 x 128 px, focal 128 px (``--focal-ratio`` / ``--map-spacing`` change the camera and
the map; focal 256 px, ``--focal-ratio 1.6 --map-spacing 0.03``, was tried: from scratch its
validation EPE was 18.65 px, a quarter of its flows beyond the finest level's reach,
docs/results.md), 20 poses/s (windows of 100 ms overlap by half), flight speed 0.5 m/s; renders
are spaced at least 1 ms apart (crossings in between are interpolated linearly by the
simulator), which is about 10x cheaper than the default 0.1 ms floor on textured scenes.
"""

from __future__ import annotations

import argparse
import time

from evloc_jax.data.synthetic.presets import simulation_config

SENSOR = simulation_config("small")  # the shipped checkpoint's camera and flight
BIAS = dict(gt_offset_deg=1.0, gt_offset_m=0.05)

# name -> (seed, duration s, right camera, extra SimulationConfig fields)
SEQUENCES = {
    **{f"synth_train_{k}": (k, 4.0, True, {}) for k in range(6)},
    **{f"synth_train_{k}": (k, 2.0, True, {}) for k in range(6, 60)},
    **{f"synth_train_{k}": (940 + k, 2.0, True, {}) for k in range(60, 300)},
    **{f"synth_test_{k}": (100 + k, 3.0, False, {}) for k in range(2)},
    "synth_val_0": (60, 3.0, False, {}),
    **{f"synth_biased_{k}": (k, 4.0, True, BIAS) for k in range(2)},
}
GROUPS = {"train": [f"synth_train_{k}" for k in range(60)],
          "more": [f"synth_train_{k}" for k in range(60, 300)],
          "test": [f"synth_test_{k}" for k in range(2)],
          "val": ["synth_val_0"],
          "biased": [f"synth_biased_{k}" for k in range(2)]}


def simulate(out: str, names, sensor: dict | None = None) -> None:
    """Write the named sequences into ``out`` (kept when all three files exist); ``sensor``
    replaces fields of the ``"small"`` preset (e.g. ``focal_ratio``)."""
    from pathlib import Path

    from evloc_jax.data.synthetic import simulate_sequence

    unknown = [n for n in names if n not in SEQUENCES]
    if unknown:
        raise SystemExit(f"no simulator settings for {', '.join(unknown)}: "
                         "experiments.synthetic_data.SEQUENCES names the sequences it can simulate")
    for name in names:
        seed, duration, right, extra = SEQUENCES[name]
        files = [Path(out) / f"{name}{s}" for s in ("_data.h5", "_pose_gt.h5", "_global.pcd")]
        if all(f.exists() for f in files):
            print(f"{name}: kept")
            continue
        cfg = simulation_config("small", {**(sensor or {}), "duration": duration, "right_camera": right,
                                          **extra})
        t0, report = time.time(), {}
        simulate_sequence(out, name, cfg, seed, report=report)
        events = ", ".join(f"{c} {r['events']} events" for c, r in report.items())
        print(f"{name}: seed {seed}, {duration} s, {events}, {time.time() - t0:.0f} s", flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="data/synthetic", help="folder of the sequences")
    p.add_argument("--only", default="test,val,train,biased",
                   help="groups: train, test, val, biased, more (not in the default)")
    p.add_argument("--focal-ratio", type=float, default=SENSOR.focal_ratio,
                   help=f"focal length / width (default {SENSOR.focal_ratio}: the shipped "
                        "checkpoint's camera; 1.6: focal 256 px, tried in docs/results.md)")
    p.add_argument("--map-spacing", type=float, default=SENSOR.map_spacing,
                   help=f"LiDAR map point spacing, m (default {SENSOR.map_spacing})")
    p.add_argument("--texture-contrast", type=float, default=SENSOR.texture_contrast,
                   help=f"contrast of the face textures in [0, 1] (default {SENSOR.texture_contrast}: "
                        "plain faces; 0.3: data version 2 of docs/results.md)")
    a = p.parse_args(argv)
    groups = [g.strip() for g in a.only.split(",")]
    unknown = [g for g in groups if g not in GROUPS]
    if unknown:
        p.error(f"--only: unknown group(s) {', '.join(unknown)}; choose from {', '.join(GROUPS)}")
    names = [n for g in groups for n in GROUPS[g]]
    simulate(a.out, names, {"focal_ratio": a.focal_ratio, "map_spacing": a.map_spacing,
                            "texture_contrast": a.texture_contrast})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
