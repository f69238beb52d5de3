"""What the experiment scripts share: the synthetic benchmark's config and held-out scenes, the
config rule for a checkpoint, training through ``evloc train``, the float16 export, the evaluation
over several held-out scenes, and the check that a choice is made on validation only.

    from experiments.common import CONFIG, experiment_config, evaluate_sequences
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import time
from pathlib import Path

from evloc_jax.data.synthetic import splits

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "synthetic_small.toml"
# the two scenes of the earlier rounds (seeds 100, 101; settings were chosen looking at them):
# the ablations and the legacy figures use them with their committed perturbation CSVs
TEST_SEQUENCES = tuple(s.name for s in splits.scenes("small", "legacy"))

CONFIG_HELP = ("experiment TOML (default: the .toml beside a --ckpt .pth, else "
               "configs/synthetic_small.toml)")


def experiment_config(ckpt: str | None, config: str | None = None) -> str:
    """``config`` when given; else a ``.pth`` checkpoint's own settings (the TOML exported beside
    it, ``weights.config_beside``); else the experiment's ``configs/synthetic_small.toml``."""
    from evloc_jax.weights import config_beside

    return str(config or (ckpt and config_beside(ckpt)) or CONFIG)


def perturbation_csv(sequence: str) -> Path:
    """The committed perturbation CSV of a legacy scene, left camera (experiments/perturbations/)."""
    return ROOT / "experiments" / "perturbations" / f"{sequence}_left.csv"


def scene_data(cfg, name: str, legacy: bool = False):
    """``cfg``'s data section with scene ``name`` as the test split, left camera: its
    perturbations drawn from the scene's own seed (a file generated once under ``data.cache_dir``
    or ``data.root``), or the committed CSV of a legacy scene."""
    if legacy:
        return dataclasses.replace(cfg.data, test_sequence=name, test_camera="left",
                                   test_perturbations=str(perturbation_csv(name)))
    return dataclasses.replace(cfg.data, test_sequence=name, test_camera="left",
                               test_perturbations="",
                               perturbation_seed=splits.scene(name).perturbation_seed)


def validation_split(cfg, held_out=TEST_SEQUENCES) -> str:
    """A line naming the validation split of ``cfg`` (an ``evloc_jax.config.Config``), after
    checking that choices made on it cannot see a test scene: SystemExit when the config has no
    validation split or its ``data.val_sequence`` is the config's test sequence or one of
    ``held_out``."""
    d = cfg.data
    if not d.has_validation:
        raise SystemExit("the config has no validation split: set data.val_sequence (a scene of "
                         "its own) or data.val_share; choices are made on validation only")
    tests = {d.test_sequence, *held_out} - {""}
    if d.val_sequence in tests or splits.is_test_scene(d.val_sequence):
        raise SystemExit(f"data.val_sequence = {d.val_sequence!r} is a test sequence; choose "
                         "on a validation scene (e.g. synth_val_0) or on data.val_share")
    if d.val_sequence:
        return (f"validation: {d.val_sequence} ({d.val_camera}), perturbations "
                f"{d.val_perturbations or f'drawn from seed {d.perturbation_seed + 1}'}")
    return (f"validation: the last {d.val_share:g} of each training sequence ({d.val_camera}), "
            f"perturbations {d.val_perturbations or f'drawn from seed {d.perturbation_seed + 1}'}")


def train(config: Path, data: str, workdir: str, extra=()) -> None:
    """``evloc train --config config --set data.root=data --workdir workdir *extra`` in a
    subprocess from the repository root (raises CalledProcessError when it fails)."""
    cmd = [sys.executable, "-m", "evloc_jax", "train", "--config", str(config),
           "--set", f"data.root='{data}'", "--workdir", workdir, "--no-progress", *extra]
    print("$", " ".join(cmd), flush=True)
    t0 = time.time()
    subprocess.run(cmd, check=True, cwd=ROOT)
    print(f"training took {time.time() - t0:.0f} s", flush=True)


def export_half(run: str, cfg, path: Path, config: Path) -> Path:
    """The run's weights (best, else latest) as a float16 release-layout .pth at ``path``, and
    the experiment TOML ``config`` copied beside it (``<stem>.toml``: the demo and ``evloc
    evaluate`` read the network and data settings of a .pth from there)."""
    import shutil

    import numpy as np

    from evloc_jax.models import release
    from evloc_jax.weights import load_model

    _, variables = load_model(run, cfg)
    sd = release.variables_to_state_dict(variables, cfg.model)
    sd = {k: v.astype(np.float16) if v.dtype == np.float32 else v for k, v in sd.items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    release.write_state_dict(path, sd)
    shutil.copyfile(config, path.with_suffix(".toml"))
    print(f"exported {run} -> {path} ({path.stat().st_size / 1e6:.1f} MB)", flush=True)
    return path


def evaluate_sequences(cfg, model, variables, sequences, out: Path | None, overlays: int = 2,
                       limit: int | None = None, legacy: bool = True):
    """Each scene as the test split (``scene_data``: the committed CSV of a legacy scene, else
    the scene's own seed), left camera, with ``localize.iters`` iterations: ({scene:
    EvalResult}, the records of all of them concatenated, their summary)."""
    import numpy as np

    from evloc_jax.evaluation import evaluate, report
    from evloc_jax.pose.localize import network_predictor

    predict = network_predictor(model, variables, cfg.localize.iters, cfg.localize.input_scale)
    results = {}
    for seq in sequences:
        c = dataclasses.replace(cfg, data=scene_data(cfg, seq, legacy=legacy))
        results[seq] = evaluate(c, predict, split="test",
                                out_dir=None if out is None else out / seq, overlays=overlays,
                                progress=False, title=f"{seq} (left)", limit=limit)
    records = {k: np.concatenate([r.records[k] for r in results.values()])
               for k in next(iter(results.values())).records}
    summary = report.summarize(records, metric=cfg.eval.metric,
                               edge_align=cfg.localize.edge_align)
    return results, records, summary
