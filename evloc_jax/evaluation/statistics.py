"""Figures over many test scenes: the pooled median ratio refined / initial, and a 95 % bootstrap
interval over scenes.

The samples of one scene are not independent (one room, one flight), so the interval resamples
whole scenes: draw as many scenes as there are, with replacement, pool their samples, and take
the ratio of the pooled medians, ``median(refined) / median(initial)``; the interval is the 2.5 and
97.5 percentiles of that ratio over the draws. Outliers keep their initial pose in "refined", as in
the table (method.md §11).

    ratio_interval([(init_a, ref_a), (init_b, ref_b), ...], draws=10000, seed=0)
        -> {"ratio": 0.41, "low": 0.35, "high": 0.48}
"""

from __future__ import annotations

import numpy as np


def median_ratio(initial: np.ndarray, refined: np.ndarray) -> float:
    """median(refined) / median(initial) of pooled samples."""
    return float(np.median(refined) / np.median(initial))


def resampled_ratios(scenes, draws: int = 10_000, seed: int = 0) -> np.ndarray:
    """``draws`` ratios of the pooled medians, each over scenes drawn with replacement.

    scenes: a list of (initial (n_i,), refined (n_i,)) errors, one pair per scene (n_i >= 1).
    """
    if not scenes:
        raise ValueError("no scene to resample")
    if any(len(i) == 0 or len(i) != len(r) for i, r in scenes):
        raise ValueError("each scene needs as many initial as refined errors, at least one")
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(scenes), size=(int(draws), len(scenes)))
    out = np.empty(int(draws))
    for k, pick in enumerate(picks):
        init = np.concatenate([scenes[j][0] for j in pick])
        ref = np.concatenate([scenes[j][1] for j in pick])
        out[k] = median_ratio(init, ref)
    return out


def ratio_interval(scenes, *, draws: int = 10_000, seed: int = 0, level: float = 0.95) -> dict:
    """The pooled median ratio of all scenes and its bootstrap interval (module docstring):
    {"ratio", "low", "high", "scenes", "samples"}."""
    init = np.concatenate([np.asarray(i, np.float64) for i, _ in scenes])
    ref = np.concatenate([np.asarray(r, np.float64) for _, r in scenes])
    ratios = resampled_ratios([(np.asarray(i, np.float64), np.asarray(r, np.float64))
                               for i, r in scenes], draws, seed)
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(ratios, [tail, 100.0 - tail])
    return {"ratio": median_ratio(init, ref), "low": float(low), "high": float(high),
            "scenes": len(scenes), "samples": int(len(init))}


def scene_table(per_scene: dict, *, draws: int = 10_000, seed: int = 0) -> tuple[list[str], dict]:
    """Lines of a per-scene table (initial and refined medians, ratios, outliers) with the pooled
    row and the 95 % intervals, and the figures as a dict.

    per_scene: {name: records} with the evaluation's record arrays ``view_ok``, ``success``,
    ``init_t_cm``, ``init_r_deg``, ``ref_t_cm``, ``ref_r_deg`` (empty views left out).
    """
    rows, pairs_t, pairs_r = [], [], []
    outliers = samples = 0
    lines = [f"{'scene':16}{'samples':>8}{'t init':>9}{'t ref':>8}{'ratio':>7}{'r init':>9}"
             f"{'r ref':>8}{'ratio':>7}{'outliers':>9}"]
    for name, rec in per_scene.items():
        ok = np.asarray(rec["view_ok"], bool)
        it, rt = np.asarray(rec["init_t_cm"])[ok], np.asarray(rec["ref_t_cm"])[ok]
        ir, rr = np.asarray(rec["init_r_deg"])[ok], np.asarray(rec["ref_r_deg"])[ok]
        n_out = int((ok & ~np.asarray(rec["success"], bool)).sum())
        pairs_t.append((it, rt))
        pairs_r.append((ir, rr))
        outliers += n_out
        samples += int(ok.sum())
        rows.append({"scene": name, "samples": int(ok.sum()), "t_ratio": median_ratio(it, rt),
                     "r_ratio": median_ratio(ir, rr), "outliers": n_out})
        lines.append(f"{name:16}{int(ok.sum()):8d}{np.median(it):9.2f}{np.median(rt):8.2f}"
                     f"{median_ratio(it, rt):7.3f}{np.median(ir):9.2f}{np.median(rr):8.2f}"
                     f"{median_ratio(ir, rr):7.3f}{n_out:9d}")
    t = ratio_interval(pairs_t, draws=draws, seed=seed)
    r = ratio_interval(pairs_r, draws=draws, seed=seed)
    lines.append(f"{'pooled':16}{samples:8d}{'':17}{t['ratio']:7.3f}{'':17}{r['ratio']:7.3f}"
                 f"{outliers:9d}")
    lines.append(f"95 % interval over scenes ({draws} draws): translation {t['low']:.3f} .. "
                 f"{t['high']:.3f}, rotation {r['low']:.3f} .. {r['high']:.3f}; outliers "
                 f"{outliers} of {samples} = {100.0 * outliers / max(samples, 1):.1f} %")
    return lines, {"scenes": rows, "translation": t, "rotation": r, "outliers": outliers,
                   "samples": samples}
