"""The evaluation report: summary statistics, the method.md §11 table, the per-sample CSV and the JSON.

Statistics are over the evaluated samples (``view_ok``: the initial view has map points in the
crop). An outlier (PnP failure) keeps its initial pose, so its refined error equals its initial
error in the "refined" figures; "successes only" gives the same figures over the samples whose PnP
succeeded. EPE and F1 are weighted by valid target pixels (as in training's validation), over the
evaluated samples.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from evloc_jax.data import files


def _stats(t_cm: np.ndarray, r_deg: np.ndarray) -> dict:
    if len(t_cm) == 0:
        return {"t_mean_cm": None, "t_median_cm": None, "r_mean_deg": None, "r_median_deg": None}
    return {"t_mean_cm": float(np.mean(t_cm)), "t_median_cm": float(np.median(t_cm)),
            "r_mean_deg": float(np.mean(r_deg)), "r_median_deg": float(np.median(r_deg))}


def summarize(records: dict, *, metric: str, edge_align: bool = False) -> dict:
    """JSON-able summary of per-sample ``records`` (``harness.FIELDS``); with ``edge_align``
    (``localize.edge_align``) also "pnp": the refined figures before the alignment. "failures"
    counts the evaluated samples that were not localised, by reason."""
    ok = np.asarray(records["view_ok"], bool)
    success = np.asarray(records["success"], bool) & ok
    pixels = np.asarray(records["flow_pixels"], np.float64) * ok
    total_pixels = float(pixels.sum())

    def weighted(name):
        if total_pixels == 0:
            return None
        return float(np.sum(np.asarray(records[name], np.float64) * pixels) / total_pixels)

    def sel(mask, kind):
        return _stats(np.asarray(records[f"{kind}_t_cm"])[mask], np.asarray(records[f"{kind}_r_deg"])[mask])

    out = {
        "metric": metric,
        "samples": int(len(ok)),
        "evaluated": int(ok.sum()),
        "empty_views": int((~ok).sum()),
        "empty_event_windows": int(np.sum(np.asarray(records["events_empty"], bool))),
        "outliers": int((ok & ~success).sum()),
        "failures": _failures(np.asarray(records["status"])[ok & ~success]),
        "successes": int(success.sum()),
        "initial": sel(ok, "init"),
        "refined": sel(ok, "ref"),
        "successes_only": {"initial": sel(success, "init"), "refined": sel(success, "ref")},
        "epe_px": weighted("epe"),
        "f1_percent": weighted("f1"),
        "median_matches": float(np.median(np.asarray(records["matches"])[ok])) if ok.any() else None,
        "median_inliers": float(np.median(np.asarray(records["inliers"])[ok])) if ok.any() else None,
        "note": "outliers keep their initial pose in 'refined'; empty views are not in the statistics",
    }
    if edge_align:
        out["pnp"] = sel(ok, "pnp")
        out["note"] += "; 'refined' is after the edge alignment, 'pnp' before it"
    return out


def _failures(status: np.ndarray) -> dict:
    """{reason: count}; PnP failures are counted together (their status also gives counts)."""
    out: dict = {}
    for s in status:
        reason = str(s).split(" (")[0]
        out[reason] = out.get(reason, 0) + 1
    return dict(sorted(out.items()))


def _fmt(v, width: int = 8, digits: int = 2) -> str:
    return f"{'-':>{width}}" if v is None or (isinstance(v, float) and math.isnan(v)) \
        else f"{v:>{width}.{digits}f}"


def format_table(summary: dict, title: str = "") -> str:
    """The method.md §11 table: mean / median translation (cm) and rotation (deg), initial and refined,
    outliers, EPE, F1; plus the refined figures over the PnP successes only."""
    rows = [("initial", summary["initial"])]
    if "pnp" in summary:
        rows.append(("PnP alone", summary["pnp"]))
    rows += [("refined" + (", edge-aligned" if "pnp" in summary else ""), summary["refined"]),
             ("refined, successes only", summary["successes_only"]["refined"])]
    lines = [title] if title else []
    lines += [f"{'':24}{'transl. [cm]':>18}{'rot. [deg]':>18}",
              f"{'':24}{'mean':>9}{'median':>9}{'mean':>9}{'median':>9}"]
    for name, s in rows:
        lines.append(f"{name:24}{_fmt(s['t_mean_cm'], 9)}{_fmt(s['t_median_cm'], 9)}"
                     f"{_fmt(s['r_mean_deg'], 9)}{_fmt(s['r_median_deg'], 9)}")
    lines.append(f"samples {summary['samples']}, evaluated {summary['evaluated']}, outliers "
                 f"{summary['outliers']} (they keep their initial pose in 'refined'), "
                 f"empty views {summary['empty_views']}")
    if summary.get("failures"):
        lines.append("not localised: " + ", ".join(f"{n} {reason}" for reason, n in
                                                   summary["failures"].items()))
    lines.append(f"flow EPE {_fmt(summary['epe_px'], 0)} px, F1 {_fmt(summary['f1_percent'], 0)} %, "
                 f"metric {summary['metric']}")
    return "\n".join(lines)


def write_csv(path, records: dict, fields) -> Path:
    """One row per sample, columns ``fields``; booleans as 0/1, floats with 6 significant digits."""
    def cell(v):
        if isinstance(v, (bool, np.bool_)):
            return int(v)
        if isinstance(v, (float, np.floating)):
            return f"{float(v):.6g}"
        return v

    def write(f):
        w = csv.writer(f)
        w.writerow(fields)
        for i in range(len(records[fields[0]])):
            w.writerow([cell(records[k][i]) for k in fields])

    with files.atomic_open(path, "w", newline="") as f:
        write(f)
    return Path(path)


def write_json(path, obj) -> Path:
    """``obj`` as indented JSON, written whole or not at all (``data.files``)."""
    files.write_json(path, obj, indent=2)
    return Path(path)
