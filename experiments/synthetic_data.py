"""The simulated scenes of the synthetic benchmark and the ablations (docs/results.md).

    python -m experiments.synthetic_data --out data/synthetic [--camera small] [--only train,val,test]

The scenes, their seeds and splits are those of ``evloc_jax.data.synthetic.splits`` (one list for
the whole project, disjoint seeds). Every scene is written once (an existing one is kept).
Groups: ``train`` (the small camera: the shipped checkpoint's 300 training scenes, seeds 0..59
and 1000..1239), ``val``, ``test``, ``biased`` (two training scenes with a random label offset per
pose, up to 1 deg / 5 cm), ``legacy`` (the two scenes of the earlier rounds, seeds 100, 101) and
``demo``. Cameras: ``small`` (160 x 128 px, focal 128 px, 20 poses/s) and ``large`` (320 x
256 px, focal 256 px). ``--set field=value`` changes a simulator field for trials (e.g.
``--set map_spacing=0.05``; focal 256 px on the small sensor was tried: from scratch its
validation EPE was 18.65 px, docs/results.md).
"""

from __future__ import annotations

import argparse
import time

from evloc_jax.data.synthetic import splits

GROUPS = ("train", "val", "test", "biased", "legacy", "demo")


def simulate(out: str, names, overrides: dict | None = None) -> None:
    """Write the named scenes of ``splits`` into ``out`` (kept when all three files exist);
    ``overrides`` changes SimulationConfig fields (trials)."""
    from pathlib import Path

    from evloc_jax.data.synthetic import simulate_sequence

    unknown = [n for n in names if n not in {s.name for s in splits.all_scenes()}]
    if unknown:
        raise SystemExit(f"no simulator settings for {', '.join(unknown)}: "
                         "evloc_jax.data.synthetic.splits lists the scenes it can simulate")
    for name in names:
        scene = splits.scene(name)
        files = [Path(out) / f"{name}{s}" for s in ("_data.h5", "_pose_gt.h5", "_global.pcd")]
        if all(f.exists() for f in files):
            print(f"{name}: kept")
            continue
        t0, report = time.time(), {}
        simulate_sequence(out, name, scene.config(**(overrides or {})), scene.seed, report=report)
        events = ", ".join(f"{c} {r['events']} events" for c, r in report.items())
        print(f"{name}: seed {scene.seed}, {scene.duration} s, {events}, {time.time() - t0:.0f} s",
              flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="data/synthetic", help="folder of the sequences")
    p.add_argument("--camera", default="small", choices=tuple(splits.SCENES),
                   help="the camera of the scenes (default small: the shipped checkpoint's)")
    p.add_argument("--only", default="train,val,test",
                   help=f"groups, comma-separated: {', '.join(GROUPS)} (default train,val,test)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                   help="a SimulationConfig field for a trial (repeatable), e.g. map_spacing=0.05")
    a = p.parse_args(argv)
    groups = [g.strip() for g in a.only.split(",") if g.strip()]
    known = splits.SCENES[a.camera]
    unknown = [g for g in groups if g not in known]
    if unknown:
        p.error(f"--only: unknown group(s) {', '.join(unknown)} of camera {a.camera}; choose from "
                f"{', '.join(known)}")
    from evloc_jax.data.synthetic.presets import parse_field

    overrides = {}
    for item in a.overrides:
        name, eq, value = item.partition("=")
        if not eq:
            p.error(f"--set {item!r} is not field=value")
        try:
            overrides[name.strip()] = parse_field(name.strip(), value)
        except ValueError as err:
            p.error(f"--set {item!r}: {err}")
    simulate(a.out, [s.name for g in groups for s in known[g]], overrides)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
