"""``evloc simulate``: write synthetic sequences in the M3ED layout (docs/synthetic.md).

The settings are a named preset (``--preset``, ``data.synthetic.presets.PRESETS``) with any
``SimulationConfig`` field changed by ``--set field=value``; ``--list-presets`` prints the
presets and every field's default. Everything (the settings, the names, every sequence's flight)
is checked before the first file is written.
"""

from __future__ import annotations

import argparse

HELP = "simulate synthetic event-camera + LiDAR-map sequences in the M3ED layout"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", metavar="DIR",
                        help="output directory, created if needed (required unless --list-presets)")
    parser.add_argument("--preset", default="default", metavar="NAME",
                        help="named settings (default: SimulationConfig's defaults; small: the shipped "
                             "checkpoint's 160 x 128 camera and flight); see --list-presets")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                        help="change one SimulationConfig field of the preset, e.g. --set width=640 "
                             "--set right_camera=false --set room_size=8,7,3 (repeatable; a later one wins)")
    parser.add_argument("--sequences", type=int, default=1, metavar="N", help="number of sequences (default 1)")
    parser.add_argument("--seed", type=int, default=0, metavar="S",
                        help="seed of the first sequence; sequence k uses seed + k (default 0)")
    parser.add_argument("--prefix", default="synthetic", metavar="P",
                        help="sequence k is named P_k (default synthetic)")
    parser.add_argument("--list-presets", action="store_true",
                        help="print the presets and every field's default, then exit")


def describe_presets() -> str:
    """The presets with the fields each one changes, then every field with its default."""
    import dataclasses
    import textwrap

    from evloc_jax.data.synthetic import SimulationConfig
    from evloc_jax.data.synthetic.presets import DESCRIPTIONS, PRESETS, format_value

    def fields(items) -> list[str]:
        text = " ".join(f"{k}={format_value(v)}" for k, v in items)
        return textwrap.wrap(text, 96, initial_indent="    ", subsequent_indent="    ") or ["    (none)"]

    width = max(len(n) for n in PRESETS)
    lines = ["presets (--preset NAME; --set FIELD=VALUE changes any field):"]
    for name, values in PRESETS.items():
        lines.append(f"  {name:<{width}}  {DESCRIPTIONS[name]}")
        if values:
            lines += fields(values.items())
    defaults = SimulationConfig()
    lines.append("fields and their defaults:")
    lines += fields((f.name, getattr(defaults, f.name)) for f in dataclasses.fields(defaults))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    if args.list_presets:
        print(describe_presets())
        return 0

    from tqdm import tqdm

    from evloc_jax.commands.inputs import output_dir
    from evloc_jax.data.synthetic import build_world, simulate_sequence
    from evloc_jax.data.synthetic.presets import simulation_config
    from evloc_jax.data.synthetic.sequence import check_name

    if not args.out:
        raise ValueError("give --out DIR, the folder the sequences are written to")
    output_dir(args.out)
    if args.sequences < 1:
        raise ValueError(f"--sequences {args.sequences}: give at least 1")
    config = simulation_config(args.preset, args.overrides)
    names = [f"{args.prefix}_{k}" for k in range(args.sequences)]
    seeds = [args.seed + k for k in range(args.sequences)]
    for name in names:
        check_name(name)
    for s in seeds:  # every flight is checked before the first file is written
        build_world(config, s)
    n_cams = 2 if config.right_camera else 1
    cams = "left + right cameras" if config.right_camera else "left camera"
    print(f"{args.out}: {len(names)} sequence(s), preset {args.preset}"
          + (f" with {' '.join(args.overrides)}" if args.overrides else "")
          + f": {config.width} x {config.height} px, {cams}, {config.duration:g} s each")
    total_us = int(round(config.duration * 1e6)) * n_cams * len(seeds)  # integer steps: exact total
    with tqdm(total=total_us, unit_scale=1e-6, desc="simulate",
              bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} sim-s [{elapsed}<{remaining}]") as bar:
        for name, s in zip(names, seeds):
            report: dict = {}
            paths = simulate_sequence(args.out, name, config, s, report=report,
                                      progress=lambda ds: bar.update(int(round(ds * 1e6))))
            counts = ", ".join(f"{cam} {r['events']} events / {r['renders']} renders"
                               + (f" + {r['tile_renders']} tile renders" if "tile_renders" in r else "")
                               for cam, r in report.items())
            bar.write(f"{name} (seed {s}): {paths.data.name}, {paths.pose_gt.name}, "
                      f"{paths.global_pcd.name} ({counts})")
    return 0
