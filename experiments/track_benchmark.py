"""Tracking benchmark: whole simulated flights tracked from one rough start, against per-frame
localisation from fixed perturbations (docs/tracking.md).

    python -m experiments.track_benchmark --data data/tracking --out runs/track_benchmark
    python -m experiments.track_benchmark --data data/tracking --validation --set track.fit_span_s=0.5
    python -m experiments.track_benchmark --validation --seconds 6 --only track,per_frame  # short

The flights are simulated once into ``--data`` (kept when their files exist) with the shipped
checkpoint's camera (the ``"small"`` preset, left camera only), from simulator seeds that no
training, validation or test scene of the shipped checkpoint used (those are 0..59, 60, 100, 101,
1000..1239, 2024; experiments/synthetic_data.py): ``VALIDATION`` (every [track] threshold is
chosen there) and ``TEST`` (held out; evaluated once per candidate). Per flight (``--validation``:
the validation flights, the same parts but the 2x speed, which is simulated for the test flights
only):

- *tracking*: ``tracking.track`` over every window from the fixed start perturbation (the first
  row of the flight's perturbation draw, within +-5 deg, +-0.5 m, |z| <= 0.1 m);
- *per frame*: every ``PER_FRAME_STRIDE``-th window localised on its own from its row of the
  fixed perturbations (docs/method.md §5), through the same pipeline and map handling;
- *dropped*: the events of 300 ms in the middle of the flight removed when reading (the files
  stay as they are); tracked from ``DROP_LEAD_S`` before the gap, from the same start
  perturbation, to ``DROP_TAIL_S`` after it;
- *faster*: the same seeds flown at twice the speed (1 m/s), the first ``FAST_SECONDS`` tracked
  and localised per frame.
Errors are the camera position and orientation in the map frame (no alignment), the same for
both methods. Prints the table and writes ``results.json`` (and each run's summary) to ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from evloc_jax.data.synthetic import splits

# the flights and their simulator seeds: data.synthetic.splits (disjoint from every other scene)
VALIDATION = {s.name: s.seed for s in splits.scenes("small", "track_val")}
TEST = {s.name: s.seed for s in splits.scenes("small", "track_test")}
FAST_SECONDS = 5.0  # tracked of each 2x faster flight (1 m/s; data.synthetic.splits)
PER_FRAME_STRIDE = 4  # per-frame localisation of every 4th window (the medians of ~50 windows)
DROP_MS = 300
DROP_LEAD_S = 2.0
DROP_TAIL_S = 2.0
MARGIN = 3  # windows skipped at the start, as the synthetic benchmark's data.margin
PERTURBATION_SEED = 7000  # + the flight's seed: the fixed perturbations of each flight
CKPT = Path(__file__).resolve().parents[1] / "evloc_jax" / "assets" / "demo_small.pth"


def flight_name(name: str, fast: bool) -> str:
    return f"{name}_fast" if fast else name


def simulate(data: Path, flights: dict, fast: bool = False) -> None:
    """Simulate the flights (their ``_fast`` variants) missing from ``data``, as
    ``data.synthetic.splits`` defines them."""
    from evloc_jax.data.synthetic import simulate_sequence

    for name in flights:
        full = flight_name(name, fast)
        if all((data / f"{full}{s}").exists() for s in ("_data.h5", "_pose_gt.h5", "_global.pcd")):
            continue
        scene = splits.scene(full)
        t0 = time.time()
        simulate_sequence(data, full, scene.config(), scene.seed)
        print(f"simulated {full} (seed {scene.seed}{', 2x speed' if fast else ''}) in "
              f"{time.time() - t0:.0f} s", flush=True)


def perturbations(seed: int, n: int) -> np.ndarray:
    """(n, 6) tx, ty, tz (m), rx, ry, rz (rad), in the box of docs/method.md §5."""
    from evloc_jax.data.splits import draw_perturbations

    return np.asarray(draw_perturbations(n, seed=PERTURBATION_SEED + seed, max_rot_deg=5.0,
                                         max_trans=0.5, max_z=0.1), np.float64)


def per_frame(predict, sequence, cfg, indices, params, batch: int = 4) -> dict:
    """Each window of ``indices`` localised from ``T_true @ S(params[k])`` on its own."""
    from evloc_jax.geometry.se3 import params_to_transform
    from evloc_jax.pose.localize import localize_batch
    from evloc_jax.tracking.motion import rotation_deg
    from evloc_jax.tracking.tracker import EventFrames, LocalMaps, ground_truth, in_view

    d = cfg.data
    frames = EventFrames(sequence, "left", d, ())
    maps = LocalMaps(sequence, "left", d)
    gt = ground_truth(sequence, "left")
    h, w = frames.crop
    t_err, r_err, init_t, init_r, ok_all = [], [], [], [], []
    t0 = time.perf_counter()
    for start in range(0, len(indices), batch):
        chunk = list(indices[start:start + batch])
        real = len(chunk)
        chunk += [chunk[-1]] * (batch - real)  # one static batch shape
        S = [np.asarray(params_to_transform(params[min(k, len(params) - 1)].astype(np.float32)),
                        np.float64) for k in range(start, start + batch)]
        T_init = [gt[i] @ s for i, s in zip(chunk, S)]
        ev = [frames(int(sequence.ts[i]))[0] for i in chunk]
        pts = [in_view(maps(T), frames.intrinsics, h, w, cfg.track.view_margin_px) for T in T_init]
        extra = {"perturbation": np.stack([np.linalg.inv(gt[i]) @ T for i, T in zip(chunk, T_init)])}
        out = localize_batch(predict, np.stack(ev), pts, np.tile(frames.intrinsics, (batch, 1)),
                             options=cfg.localize, edge=cfg.edge_align, max_depth=d.max_depth,
                             kernel=d.occlusion_kernel, threshold=d.occlusion_threshold,
                             active=np.arange(batch) < real, extra=extra)
        for j in range(real):
            T_est = T_init[j] @ np.linalg.inv(out.S[j])
            for T, te, re in ((T_est, t_err, r_err), (T_init[j], init_t, init_r)):
                E = np.linalg.inv(gt[chunk[j]]) @ T
                te.append(100 * float(np.linalg.norm(E[:3, 3])))
                re.append(rotation_deg(E[:3, :3]))
            ok_all.append(bool(out.success[j]))
    seconds = time.perf_counter() - t0
    return {"t_cm": t_err, "r_deg": r_err, "init_t_cm": init_t, "init_r_deg": init_r,
            "success": ok_all, "frames": len(indices), "seconds": seconds}


def _print_per_frame(pf: dict) -> None:
    print(f"  per frame: {pf['frames']} windows, median {_median(pf['t_cm']):.2f} cm / "
          f"{_median(pf['r_deg']):.3f} deg (initial {_median(pf['init_t_cm']):.1f} cm / "
          f"{_median(pf['init_r_deg']):.2f} deg), {pf['frames'] / pf['seconds']:.2f} frames/s",
          flush=True)


def _median(v) -> float:
    v = np.asarray(v, np.float64)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if len(v) else float("nan")


def run_track(predict, search, sequence, cfg, params0, out: Path | None, label: str, **kw) -> dict:
    from evloc_jax.tracking import report
    from evloc_jax.tracking.tracker import track

    result = track(predict, sequence, cfg, init_perturbation=params0, predict_search=search,
                   progress=False, log=lambda s: print(f"  {label}: {s}", flush=True), **kw)
    summary = report.summarize(result)
    if out is not None:
        report.write_outputs(result, out / label, cfg, sequence)
    print(f"  {label}: " + report.format_summary(summary).replace("\n", "\n    "), flush=True)
    return {"summary": summary, "t_cm": result.frames["t_err_cm"].tolist(),
            "r_deg": result.frames["r_err_deg"].tolist(), "times_s": result.times_s.tolist(),
            "accepted": result.frames["accepted"].tolist(), "lost": result.frames["lost"].tolist()}


def recovery_s(run: dict, gap_end_s: float, t_cm: float, r_deg: float) -> float | None:
    """Seconds after the gap until the tracker is not lost and its errors are back within
    (t_cm, r_deg) and stay there for 5 windows; None when they never are."""
    t = np.asarray(run["times_s"])
    e_t, e_r = np.asarray(run["t_cm"]), np.asarray(run["r_deg"])
    lost = np.asarray(run["lost"], bool)
    good = (e_t <= t_cm) & (e_r <= r_deg) & ~lost
    for k in np.flatnonzero(t >= gap_end_s):
        if good[k:k + 5].all() and k + 5 <= len(t):
            return float(t[k] - gap_end_s)
    return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="data/tracking", help="folder of the simulated flights")
    p.add_argument("--out", default="runs/track_benchmark", help="results folder")
    p.add_argument("--ckpt", default=str(CKPT), help="checkpoint (default: the shipped one)")
    p.add_argument("--config", default=None, help="experiment TOML (default: the checkpoint's)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   help="config override, e.g. track.fit_span_s=0.5")
    p.add_argument("--validation", action="store_true",
                   help="the validation flights (the choices of the [track] section), not the test flights")
    p.add_argument("--only", default="track,per_frame,dropped,fast",
                   help="parts of the run: track, per_frame, dropped, fast (not with --validation)")
    p.add_argument("--flights", default=None, help="comma-separated flight names (default: all)")
    p.add_argument("--seconds", type=float, default=None,
                   help="track and localise per frame only the first SECONDS of each flight (from "
                        "its first tracked window; the validation runs use 6); the tracking and "
                        "per-frame parts only")
    p.add_argument("--simulate-only", action="store_true",
                   help="only simulate the flights into --data (validation, test, 2x speed)")
    p.add_argument("--combine", default=None, metavar="DIR,DIR",
                   help="only merge the results.json of earlier runs (parts or flights run apart) "
                        "into --out and print the table")
    a = p.parse_args(argv)
    parts = set(a.only.split(","))
    if a.seconds is not None and not a.seconds > 0:
        p.error(f"--seconds {a.seconds}: give a positive number of seconds")
    if a.seconds is not None and parts - {"track", "per_frame"}:
        p.error("--seconds: with --only track,per_frame (the 300 ms gap and the 2x speed flights "
                "have their own spans)")
    unknown_parts = parts - {"track", "per_frame", "dropped", "fast"}
    if unknown_parts:
        p.error(f"--only: unknown part(s) {sorted(unknown_parts)}; choose from track, per_frame, dropped, fast")

    from evloc_jax.data.files import write_text

    if a.combine:
        merged: dict = {"flights": {}, "seconds": 0.0, "combined_from": a.combine.split(",")}
        for folder in a.combine.split(","):
            name = "results.json" if (Path(folder) / "results.json").exists() else "validation.json"
            part = json.loads((Path(folder) / name).read_text())
            merged.setdefault("config", part["config"])
            merged["seconds"] += part["seconds"]
            for name, entry in part["flights"].items():
                merged["flights"].setdefault(name, {}).update(entry)
        merged["flights"] = dict(sorted(merged["flights"].items()))
        table = make_table(merged, False)
        print(table)
        write_text(Path(a.out) / "results.json", json.dumps(merged, indent=1) + "\n")
        write_text(Path(a.out) / "results.md", table + "\n")
        return 0

    from evloc_jax.data.m3ed import M3EDSequence
    from evloc_jax.pose.localize import network_predictor
    from evloc_jax.weights import load_model, resolve_config

    start = time.time()
    data, out = Path(a.data), Path(a.out)
    if a.simulate_only:
        for group in (VALIDATION, TEST):
            simulate(Path(a.data), group)
        simulate(Path(a.data), TEST, fast=True)
        return 0
    flights = VALIDATION if a.validation else TEST
    if a.flights:
        unknown = [f for f in a.flights.split(",") if f not in flights]
        if unknown:
            p.error(f"--flights: unknown {unknown}; known: {', '.join(flights)}")
        flights = {f: flights[f] for f in a.flights.split(",")}
    simulate(data, flights)
    if not a.validation and "fast" in parts:
        simulate(data, flights, fast=True)
    cfg = resolve_config(a.ckpt, a.config, a.overrides)
    cfg = dataclasses.replace(cfg, track=dataclasses.replace(cfg.track, overlays=2))
    model, variables = load_model(a.ckpt, cfg)
    predict = network_predictor(model, variables, cfg.localize.iters, cfg.localize.input_scale)
    search = network_predictor(model, variables, cfg.track.search_iters, cfg.localize.input_scale)
    results = {"config": {"track": dataclasses.asdict(cfg.track), "localize":
                          dataclasses.asdict(cfg.localize), "overrides": a.overrides},
               "flights": {}}
    open_seq = lambda name: M3EDSequence(data, name, window_us=cfg.data.window_us,
                                         local_map_x=cfg.data.local_map_x,
                                         local_map_y=cfg.data.local_map_y)
    for name, seed in flights.items():
        seq = open_seq(name)
        n = seq.num_poses
        params = perturbations(seed, n)
        t0 = (seq.ts[MARGIN] - seq.ts[0]) / 1e6
        entry = {"seed": seed, "start_perturbation": params[0].tolist()}
        print(f"{name} (seed {seed}): start {np.round(params[0][:3], 3).tolist()} m, "
              f"{np.round(np.degrees(params[0][3:]), 2).tolist()} deg", flush=True)
        t_end = None if a.seconds is None else t0 + a.seconds
        if "track" in parts:
            entry["track"] = run_track(predict, search, seq, cfg, params[0], out, name, t_start_s=t0,
                                       t_end_s=t_end)
        if "per_frame" in parts:
            idx = np.arange(MARGIN, n)
            if t_end is not None:
                idx = idx[(seq.ts[idx] - seq.ts[0]) / 1e6 <= t_end + 1e-9]
            idx = idx[::PER_FRAME_STRIDE]
            entry["per_frame"] = per_frame(predict, seq, cfg, idx, params[:len(idx)])
            _print_per_frame(entry["per_frame"])
        if "dropped" in parts:
            mid = (seq.ts[0] + seq.ts[-1]) / 2
            gap = (int(mid - DROP_MS * 500), int(mid + DROP_MS * 500))
            gap_s = [(g - seq.ts[0]) / 1e6 for g in gap]
            entry["dropped"] = run_track(predict, search, seq, cfg, params[0], out,
                                         f"{name}_dropped", t_start_s=gap_s[0] - DROP_LEAD_S,
                                         t_end_s=gap_s[1] + DROP_TAIL_S, drop_us=[gap])
            entry["dropped"]["gap_s"] = gap_s
        if "fast" in parts and not a.validation:
            fast = open_seq(flight_name(name, True))
            fp = perturbations(seed, fast.num_poses)
            entry["fast_track"] = run_track(predict, search, fast, cfg, fp[0], out,
                                            flight_name(name, True), t_start_s=t0,
                                            t_end_s=t0 + FAST_SECONDS)
            idx = np.flatnonzero((fast.ts - fast.ts[0]) / 1e6 <= t0 + FAST_SECONDS)[MARGIN:]
            idx = idx[::PER_FRAME_STRIDE]
            entry["fast_per_frame"] = per_frame(predict, fast, cfg, idx, fp[:len(idx)])
            _print_per_frame(entry["fast_per_frame"])
        results["flights"][name] = entry
    results["seconds"] = time.time() - start
    table = make_table(results, a.validation)
    print(table)
    write_text(out / ("validation.json" if a.validation else "results.json"),
               json.dumps(results, indent=1) + "\n")
    write_text(out / ("validation.md" if a.validation else "results.md"), table + "\n")
    print(f"wrote {out} ({time.time() - start:.0f} s)")
    return 0


def make_table(results: dict, validation: bool) -> str:
    rows = ["| flight | method | windows | median t [cm] | median r [deg] | 0.5-1 s t / r | "
            "ATE rmse [cm] | RPE 1 s rmse [cm / deg] | accepted | lost (recovered) | frames/s |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    agg: dict = {}

    def add(flight, method, run):
        s = run["summary"]
        e = s["errors"]
        losses = s["losses"]
        rec = sum(x["recovered_s"] is not None for x in losses)
        conv = e["converging"]
        rows.append(f"| {flight} | {method} | {s['frames']} | {e['t_cm']['median']:.2f} | "
                    f"{e['r_deg']['median']:.3f} | {_fmt(conv['t_cm']['median'])} / "
                    f"{_fmt(conv['r_deg']['median'], 2)} | {100 * s['ate']['trans_m']['rmse']:.2f} | "
                    f"{_fmt(100 * s['rpe']['trans_m']['rmse'] if s['rpe']['pairs'] else None)} / "
                    f"{_fmt(s['rpe']['rot_deg']['rmse'], 3)} | {s['accepted']}/{s['frames']} | "
                    f"{len(losses)} ({rec}) | {s['frames_per_second']:.2f} |")
        agg.setdefault(method, {"t": [], "r": []})
        agg[method]["t"] += run["t_cm"]
        agg[method]["r"] += run["r_deg"]

    def add_pf(flight, method, pf):
        rows.append(f"| {flight} | {method} | {pf['frames']} | {_median(pf['t_cm']):.2f} | "
                    f"{_median(pf['r_deg']):.3f} | | | | {sum(pf['success'])}/{pf['frames']} | | "
                    f"{pf['frames'] / pf['seconds']:.2f} |")
        agg.setdefault(method, {"t": [], "r": []})
        agg[method]["t"] += pf["t_cm"]
        agg[method]["r"] += pf["r_deg"]
        agg.setdefault(method.replace("per frame", "initial"), {"t": [], "r": []})
        agg[method.replace("per frame", "initial")]["t"] += pf["init_t_cm"]
        agg[method.replace("per frame", "initial")]["r"] += pf["init_r_deg"]

    for name, entry in results["flights"].items():
        if "track" in entry:
            add(name, "tracking", entry["track"])
        if "per_frame" in entry:
            add_pf(name, "per frame", entry["per_frame"])
        if "dropped" in entry:
            add(name, "tracking, 300 ms dropped", entry["dropped"])
        if "fast_track" in entry:
            add(name, "tracking, 2x speed", entry["fast_track"])
        if "fast_per_frame" in entry:
            add_pf(name, "per frame, 2x speed", entry["fast_per_frame"])
    lines = rows + ["", "| all flights | windows | median t [cm] | median r [deg] |", "|---|---|---|---|"]
    for method, v in agg.items():
        lines.append(f"| {method} | {len(v['t'])} | {_median(v['t']):.2f} | {_median(v['r']):.3f} |")
    drops = [(n, e["dropped"]) for n, e in results["flights"].items() if "dropped" in e]
    if drops and "per frame" in agg:
        lim_t, lim_r = _median(agg["per frame"]["t"]), _median(agg["per frame"]["r"])
        lines.append("")
        lines.append(f"recovery after the 300 ms without events (errors back within the per-frame "
                     f"medians {lim_t:.1f} cm / {lim_r:.2f} deg for 5 windows, not lost):")
        for n, run in drops:
            r = recovery_s(run, run["gap_s"][1], lim_t, lim_r)
            lines.append(f"- {n}: " + ("never" if r is None else f"{r:.2f} s after the gap"))
    return "\n".join(lines)


def _fmt(v, digits: int = 2) -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{digits}f}"


if __name__ == "__main__":
    raise SystemExit(main())
