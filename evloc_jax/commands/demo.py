"""``evloc demo``: simulate a held-out sequence, localise its frames, print the before/after table.

On a fresh install: a small synthetic sequence (M3ED layout, ``data.synthetic.simulate_sequence``,
seeded, left camera) is written to ``--out``/data, its test split (perturbation CSV generated
from the seed) is localised with the shipped checkpoint (``DEFAULT_CKPT``, or ``--ckpt``), and
the evaluation (``evaluation.evaluate``, through the one pipeline) writes the table, ``samples.csv``, ``summary.json``,
``errors.png`` and overlays to ``--out`` (default ``./evloc_demo``).

The network and data settings come from the checkpoint's own config (an orbax checkpoint saves
it; a ``.pth`` uses the TOML of the same stem beside it, or ``--config``). The simulated camera
and flight are the ``"small"`` preset (``data.synthetic.presets``), those of the shipped
checkpoint's training data.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from evloc_jax.data.synthetic.presets import simulation_config
from evloc_jax.data.synthetic.splits import scenes

HELP = "simulate a small held-out sequence and localise it with the shipped checkpoint"

# the one place that names the shipped checkpoint: a release-style .pth (one file, so that
# package-data "assets/*" installs it) with its experiment config beside it (demo_small.toml)
DEFAULT_CKPT = Path(__file__).resolve().parents[1] / "assets" / "demo_small.pth"
# the demo's scene (data.synthetic.splits: a seed no training, validation or test scene uses), with
# the camera and flight of the shipped checkpoint's training data; 2 s: 40 poses at 20 Hz
DEMO = scenes("small", "demo")[0]
DEMO_MARGIN = 3  # poses skipped at each end (the windows of the first poses are partial)
DEMO_SEQUENCE = DEMO.name


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ckpt", default=str(DEFAULT_CKPT),
                        help="checkpoint (orbax folder or .pth; default: the shipped one)")
    parser.add_argument("--config", default=None, help="experiment TOML (default: the checkpoint's)")
    parser.add_argument("--out", default="evloc_demo", help="output folder (default ./evloc_demo)")
    parser.add_argument("--seed", type=int, default=DEMO.seed,
                        help="seed of the simulated sequence and its perturbations (held out)")
    parser.add_argument("--width", type=int, default=simulation_config("small").width,
                        help="image width, px (default: the shipped checkpoint's training camera)")
    parser.add_argument("--height", type=int, default=simulation_config("small").height,
                        help="image height, px")
    parser.add_argument("--duration", type=float, default=DEMO.duration,
                        help=f"seconds simulated ({simulation_config('small').pose_rate_hz:.0f} poses "
                             "per second)")
    parser.add_argument("--margin", type=int, default=DEMO_MARGIN, help="poses skipped at each end")
    parser.add_argument("--overlays", type=int, default=4, help="samples drawn as overlays")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def check_checkpoint(path) -> Path:
    """The checkpoint path, or FileNotFoundError saying how to get one."""
    path = Path(path)
    if not path.exists():
        shipped = path == DEFAULT_CKPT
        raise FileNotFoundError(
            f"demo checkpoint {path} does not exist"
            + (" (the shipped checkpoint is missing from this install: reinstall evloc-jax, or "
               "train one (docs/results.md: `python -m experiments.synthetic_chain` writes it) "
               "or pass --ckpt with a run folder or .pth)" if shipped else
               ": pass --ckpt with a training run folder, its checkpoints/ folder or a .pth"))
    return path


def simulate(out_dir: Path, args, representation: str):
    """Simulate the demo sequence into ``out_dir`` (left camera only); returns its name."""
    from tqdm import tqdm

    from evloc_jax.data.synthetic import simulate_sequence

    sim = simulation_config("small", {"width": args.width, "height": args.height, "duration": args.duration,
                                      "grayscale": representation == "grayscale", "right_camera": False})
    with tqdm(total=sim.duration, disable=args.no_progress, desc="simulate",
              unit="s", bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} s [{elapsed}]") as bar:
        def advance(ds):  # float steps can sum past the total: clamp (tqdm warns otherwise)
            bar.update(max(0.0, min(ds, sim.duration - bar.n)))

        simulate_sequence(out_dir, DEMO_SEQUENCE, sim, seed=args.seed, progress=advance)
    return DEMO_SEQUENCE


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import time

    from evloc_jax.commands.inputs import output_dir
    from evloc_jax.data.samples import perturbation_path
    from evloc_jax.evaluation import evaluate
    from evloc_jax.evaluation.report import write_json
    from evloc_jax.pose.localize import network_predictor
    from evloc_jax.weights import load_model_info, resolve_config

    start = time.time()
    ckpt = check_checkpoint(args.ckpt)
    cfg = resolve_config(ckpt, args.config)
    crop = tuple(cfg.data.crop)
    if crop[0] > args.height or crop[1] > args.width:
        raise ValueError(f"the checkpoint's crop {crop[0]}x{crop[1]} does not fit the simulated "
                         f"{args.height}x{args.width} image: raise --height/--width")
    out = output_dir(args.out)
    data_dir = out / "data"
    name = simulate(data_dir, args, cfg.data.representation)
    data = dataclasses.replace(cfg.data, root=str(data_dir), test_sequence=name, test_camera="left",
                               test_perturbations="", perturbation_seed=args.seed,
                               margin=args.margin, cache_dir="", num_workers=0)
    # the perturbations belong to this simulation: generated afresh from the seed with it
    perturbation_path(data).unlink(missing_ok=True)
    cfg = dataclasses.replace(cfg, data=data)
    model, variables, source = load_model_info(ckpt, cfg)
    iters = cfg.localize.iters
    predict = network_predictor(model, variables, iters, cfg.localize.input_scale)
    result = evaluate(cfg, predict, out_dir=out,
                      overlays=args.overlays, progress=not args.no_progress,
                      title=f"evloc demo: simulated held-out sequence (seed {args.seed}), {ckpt.name}, "
                            f"{iters} iterations")
    write_json(result.files["summary"], {**result.summary, "weights": source})
    print(result.table)
    print(f"wrote {result.files['csv']}, {result.files['summary']}, {result.files['errors_plot']} "
          f"and {len(result.files['overlays'])} overlays in {out} ({time.time() - start:.0f} s)")
    return 0
