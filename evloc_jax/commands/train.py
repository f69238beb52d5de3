"""``evloc train --config F [--set section.key=value ...] [--workdir DIR] [--resume] [--max-steps N]``.

Trains per the config (``training.loop.train_and_evaluate``): from scratch, resumed from the run
folder's newest readable checkpoint (``--resume``), or fine-tuned from ``train.init_from``.
Validation, which chooses ``checkpoints/best``, runs on the config's validation split
(``data.val_sequence`` or ``data.val_share``) every ``train.val_every`` epochs; without one there
is no best checkpoint and the newest is used.

Several processes (``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``; see
``training.parallel``): start the same command once per process; each reads its share of every
batch (``data.batch_size`` is the global batch), process 0 writes the run folder and prints.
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


def build(cfg, *, points_size: int = 131072, share: tuple[int, int] = (0, 1)):
    """(model, train loader, validation batches callable or None) for ``cfg``; ``share``
    (process_index, process_count): the part of each batch this process reads."""
    from evloc_jax.data.pipeline import Loader
    from evloc_jax.data.samples import SampleSource
    from evloc_jax.models import EventDepthRAFT

    d = cfg.data
    index, count = share
    source = SampleSource(d, "train", points_size=points_size if cfg.model.oam else None)
    train = Loader(source, d.batch_size, seed=d.shuffle_seed, shuffle=True, drop_remainder=True,
                   num_workers=d.num_workers, process_index=index, process_count=count)
    val = None
    if d.has_validation:
        val_source = SampleSource(d, "val")

        def val():
            with Loader(val_source, d.batch_size, shuffle=False, drop_remainder=False,
                        num_workers=d.num_workers, process_index=index,
                        process_count=count) as loader:
                yield from loader.epoch_batches()

    return EventDepthRAFT(cfg.model), train, val


def run(args: argparse.Namespace) -> int:
    from evloc_jax.config import load_config
    from evloc_jax.training.loop import TrainingDiverged, train_and_evaluate
    from evloc_jax.training.parallel import initialize_distributed, is_primary, process_share

    if args.max_steps is not None and args.max_steps < 1:
        raise ValueError(f"--max-steps {args.max_steps}: give a step >= 1")
    initialize_distributed()
    cfg = load_config(args.config, args.overrides)
    workdir = args.workdir or cfg.train.workdir
    model, train, val = build(cfg, points_size=args.points_size, share=process_share())
    try:
        state = train_and_evaluate(cfg, workdir, model=model, train_iter=train, val_iter=val,
                                   resume=args.resume, max_steps=args.max_steps,
                                   progress=not args.no_progress,
                                   log=lambda line: print(f"evloc train: {line}"))
    except TrainingDiverged as err:
        if is_primary():
            print(f"evloc train: {err}")
        return 1
    finally:
        train.close()
    if is_primary():
        print(f"evloc train: step {int(state.step)}; checkpoints in {workdir}/checkpoints, "
              f"metrics in {workdir}/metrics.jsonl")
    return 0
