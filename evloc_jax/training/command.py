"""``evloc train``: config -> data pipeline -> EventDepthRAFT -> train_and_evaluate.

    evloc train --config configs/m3ed_falcon_indoor_tsts.toml [--set train.lr=1e-4 ...]
                [--workdir DIR] [--resume] [--max-steps N]

Fine-tuning is a config with ``train.init_from`` (another run's checkpoints folder) and
``train.schedule = "constant"``. Validation runs on ``data.test_sequence`` every
``train.val_every`` epochs (skipped when it is empty).
"""

from __future__ import annotations

import argparse

HELP = "train the event-depth RAFT per a config file (from scratch, resumed or fine-tuned)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="experiment TOML (see configs/)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.KEY=VALUE", help="override a config value (repeatable)")
    parser.add_argument("--workdir", help="run folder (default: train.workdir)")
    parser.add_argument("--resume", action="store_true",
                        help="continue from the run folder's newest readable checkpoint")
    parser.add_argument("--max-steps", type=int, help="stop (with a checkpoint) after this step")
    parser.add_argument("--points-size", type=int, default=131072,
                        help="OAM only: local-map points per sample, padded (default 131072)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def build(cfg, *, points_size: int = 131072):
    """(model, train loader, validation callable or None) for ``cfg``."""
    from evloc_jax.config import model_config
    from evloc_jax.data.pipeline import Loader
    from evloc_jax.data.samples import SampleSource
    from evloc_jax.models import EventDepthRAFT

    d = cfg.data
    if not d.train_sequences:
        raise ValueError("data.train_sequences is empty: name the sequences to train on")
    source = SampleSource(d, "train", points_size=points_size if cfg.model.oam else None)
    train = Loader(source, d.batch_size, seed=d.shuffle_seed, shuffle=True, drop_remainder=True,
                   num_workers=d.num_workers)
    val = None
    if d.test_sequence:
        test_source = SampleSource(d, "test")

        def val():
            with Loader(test_source, d.batch_size, shuffle=False, drop_remainder=False,
                        num_workers=d.num_workers) as loader:
                yield from loader.epoch_batches()

    return EventDepthRAFT(model_config(cfg)), train, val


def run(args: argparse.Namespace) -> int:
    from evloc_jax.config import load_config
    from evloc_jax.training.loop import TrainingDiverged, train_and_evaluate
    from evloc_jax.training.parallel import initialize_distributed

    initialize_distributed()
    cfg = load_config(args.config, args.overrides)
    workdir = args.workdir or cfg.train.workdir
    model, train, val = build(cfg, points_size=args.points_size)
    try:
        state = train_and_evaluate(cfg, workdir, model=model, train_iter=train, val_iter=val,
                                   resume=args.resume, max_steps=args.max_steps,
                                   progress=not args.no_progress,
                                   log=lambda line: print(f"evloc train: {line}"))
    except TrainingDiverged as err:
        print(f"evloc train: {err}")
        return 1
    finally:
        train.close()
    print(f"evloc train: step {int(state.step)}; checkpoints in {workdir}/checkpoints, "
          f"metrics in {workdir}/metrics.jsonl")
    return 0
