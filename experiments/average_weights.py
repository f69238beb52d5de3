"""Average the weights of several checkpoints of one network into a release-layout .pth.

    python experiments/average_weights.py --out runs/averaged.pth \
        runs/synthetic_small_more/checkpoints/latest runs/synthetic_small_more2/checkpoints/latest

Each input is a run folder, a run's ``checkpoints/latest`` (where it stopped) or a ``.pth``; all
must be the same network (``--config`` and ``--set`` fix it, as in the other scripts). Writes the
mean (``--weights`` for a weighted one) in float32, or float16 with ``--half``, and copies the
config beside it as ``<stem>.toml`` so that ``evloc evaluate`` and the benchmark read it.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("ckpts", nargs="+", help="two or more run folders, checkpoints/latest or .pth")
    p.add_argument("--out", required=True, help="the .pth to write")
    p.add_argument("--weights", type=float, nargs="+", help="one per checkpoint (default: equal)")
    p.add_argument("--half", action="store_true", help="write float16 (half the size)")
    p.add_argument("--config", default=str(ROOT / "configs" / "synthetic_small.toml"))
    p.add_argument("--set", dest="overrides", action="append", default=[], help="config override")
    a = p.parse_args()
    if len(a.ckpts) < 2:
        p.error("give two or more checkpoints to average")
    if a.weights is not None and len(a.weights) != len(a.ckpts):
        p.error(f"--weights has {len(a.weights)} numbers for {len(a.ckpts)} checkpoints")
    out = Path(a.out)
    if out.suffix != ".pth":
        p.error(f"--out {out} must end in .pth")

    import numpy as np

    from evloc_jax.config import load_config, model_config
    from evloc_jax.models import release
    from evloc_jax.pose.weights import load_model
    from evloc_jax.training.averaging import average_variables

    cfg = load_config(a.config, a.overrides)
    trees = []
    for c in a.ckpts:
        _, variables = load_model(c, cfg)
        trees.append({k: variables.get(k, {}) for k in ("params", "batch_stats")})
        print(f"read {c}", flush=True)
    try:
        mean = average_variables(trees, a.weights)
    except ValueError as e:
        p.error(str(e))
    sd = release.variables_to_state_dict(mean, model_config(cfg))
    if a.half:
        sd = {k: v.astype(np.float16) if v.dtype == np.float32 else v for k, v in sd.items()}
    out.parent.mkdir(parents=True, exist_ok=True)
    release.write_state_dict(out, sd)
    shutil.copyfile(a.config, out.with_suffix(".toml"))
    print(f"averaged {len(trees)} checkpoints -> {out} ({out.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
