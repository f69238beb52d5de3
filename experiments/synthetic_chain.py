"""The training chain behind the shipped checkpoint: five runs of ``evloc train``, each from the last.

    python -m experiments.synthetic_chain --data data/synthetic --cache data/synthetic_cache \
        [--runs runs] [--export evloc_jax/assets/demo_small.pth] [--dry-run]

Every stage is ``evloc train --config configs/synthetic_small.toml`` with the overrides of its row
in ``STAGES`` (scenes, crop, learning rate, seed, pose loss), one one-cycle epoch (5 % warm-up)
starting from the previous stage's weights (``train.init_from``); the first stage is the config
as it is (87 min). The stages are stages 1, 2, 4, 6 and 8 of docs/results.md; on a 2-core CPU
they take 87 + 43 + 57 + 43 + 30 = 260 min. A stage whose run folder (``--runs``/<name>) already
holds ``checkpoints/latest`` is not trained again, so an interrupted chain resumes at its first
missing stage. Then the last stage's weights are exported in float16 (``common.export_half``) to
``--export`` with the config beside it, its crop set to the whole sensor the last stages trained
on. Needs the simulated data and the cache of docs/results.md ("Reproduce"); ``--dry-run``
prints the commands.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

from experiments.common import CONFIG, ROOT, export_half, train

WHOLE_SENSOR = "[128, 160]"  # (H, W) of the "small" simulator preset: the crop of stages 4.. and of the export


def scenes(numbers) -> list[str]:
    return [f"synth_train_{k}" for k in numbers]


@dataclasses.dataclass(frozen=True)
class Stage:
    """One ``evloc train`` run: ``name`` (run folder), ``init`` (the stage it starts from, None:
    from scratch with the config as it is) and the overrides."""

    name: str
    init: str | None = None
    train_sequences: tuple[str, ...] = ()
    crop: str = ""
    lr: float = 0.0
    seed: int = 0
    pose_loss_weight: float = 0.0
    pose_loss_inlier_px: float = 0.0

    def overrides(self, runs: Path) -> list[str]:
        if self.init is None:
            return []
        out = [f"data.train_sequences={list(self.train_sequences)}", "train.epochs=1",
               f"train.lr={self.lr}", "train.warmup=0.05", f"seed={self.seed}",
               f"train.init_from='{runs / self.init / 'checkpoints' / 'latest'}'"]
        if self.crop:
            out.append(f"data.crop={self.crop}")
        if self.pose_loss_weight:
            out.append(f"train.pose_loss_weight={self.pose_loss_weight}")
        if self.pose_loss_inlier_px:
            out.append(f"train.pose_loss_inlier_px={self.pose_loss_inlier_px}")
        return out


STAGES = (
    Stage("geom300"),  # 300 scenes, 96 x 128 crops, lr 4e-4, seed 0 (the config): 87 min
    Stage("geom300_s2", "geom300", tuple(scenes(range(1, 220, 2))), lr=3e-4, seed=1),  # 43 min
    Stage("geom300_full", "geom300_s2", tuple(scenes(range(0, 219, 2))), WHOLE_SENSOR, 3e-4, 3),
    Stage("geom300_pose", "geom300_full", tuple(scenes(range(1, 220, 2))), WHOLE_SENSOR, 2e-4, 5,
          pose_loss_weight=1.0),  # 43 min
    Stage("geom300_pose_in", "geom300_pose", tuple(scenes(range(220, 286))), WHOLE_SENSOR, 2e-4, 7,
          pose_loss_weight=1.0, pose_loss_inlier_px=8.0),  # 30 min
)


def whole_sensor_config(text: str) -> str:
    """The config TOML text with its ``crop`` set to the whole sensor (ValueError if the config
    does not have exactly one ``crop = [..]`` line)."""
    lines = text.splitlines(keepends=True)
    hits = [i for i, line in enumerate(lines) if line.startswith("crop = [")]
    if len(hits) != 1:
        raise ValueError(f"expected one 'crop = [...]' line in the config, found {len(hits)}")
    lines[hits[0]] = f"crop = {WHOLE_SENSOR}  # the whole sensor (experiments/synthetic_chain.py)\n"
    return "".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="data/synthetic", help="folder of the simulated sequences")
    p.add_argument("--cache", default="data/synthetic_cache", help="the cache of `evloc preprocess`")
    p.add_argument("--runs", default="runs", help="folder of the run folders")
    p.add_argument("--export", default=str(ROOT / "evloc_jax" / "assets" / "demo_small.pth"),
                   help="where the last stage's float16 weights go (with <stem>.toml beside)")
    p.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    a = p.parse_args(argv)

    runs = Path(a.runs)
    common = [f"data.cache_dir='{a.cache}'", "data.num_workers=1"]
    for k, stage in enumerate(STAGES, 1):
        done = (runs / stage.name / "checkpoints" / "latest").is_dir()
        extra = [x for o in (*common, *stage.overrides(runs)) for x in ("--set", o)]
        print(f"stage {k}/{len(STAGES)}: {stage.name}" + (" (done, kept)" if done else ""), flush=True)
        if a.dry_run:
            print("  evloc train --config", CONFIG, "--set", f"data.root='{a.data}'", *extra,
                  "--workdir", runs / stage.name)
        elif not done:
            train(CONFIG, a.data, str(runs / stage.name), extra)
    if a.dry_run:
        return 0
    from evloc_jax.config import load_config

    text = whole_sensor_config(CONFIG.read_text())
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / CONFIG.name
        config.write_text(text)
        cfg = load_config(config, [f"data.root='{a.data}'"])
        export_half(str(runs / STAGES[-1].name), cfg, Path(a.export), config)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
