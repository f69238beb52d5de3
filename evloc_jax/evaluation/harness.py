"""The evaluation harness: localise every sample of a split and report the errors (method.md §11).

    from evloc_jax.evaluation import evaluate
    from evloc_jax.pose.localize import network_predictor
    result = evaluate(cfg, network_predictor(model, variables, cfg.localize.iters,
                                           cfg.localize.input_scale), out_dir="results")
    print(result.table)

The split (``split``: "test", or "val" for choices made on validation) is read in order through
``data.pipeline.Loader`` in batches of ``data.batch_size`` (the last one padded, so that the
network compiles once). Each batch goes through the one pipeline,
``pose.localize.localize_batch``, with each sample's local map moved into its initial camera
frame (``geometry.flow_target.initial_view``, X_init = S^-1 X_true, method.md §5: the depth
input it gives is the sample's). A predictor is any ``inputs -> (B, H, W, 2)`` flow
(``network_predictor``); its inputs also hold the loader's batch (a test's oracle reads the true
perturbation there).

Per sample: the errors of the initial pose (identity estimate) and of the estimate ("exact" or
"reference", ``pose.errors``), the first pass's EPE and F1 against the target flow. A failed
window (PnP failure, too few events in the window) is an outlier: it keeps its initial pose, so its
refined error is its initial error. A view with no map point in the crop (``view_ok`` False) is
not refined and not in the statistics; it is counted (``empty_views``) and listed in the CSV.
With ``localize.edge_align`` the ``pnp_*`` columns hold the errors before the alignment.
Output files are described in ``evaluation.report``.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from evloc_jax.evaluation import report

# per-sample record fields, in CSV column order (report.write_csv)
FIELDS = ("id", "sequence", "pose_index", "view_ok", "events_empty", "status", "init_t_cm",
          "init_r_deg", "ref_t_cm", "ref_r_deg", "success", "matches", "inliers", "epe", "f1",
          "flow_pixels", "pnp_t_cm", "pnp_r_deg", "edge_points", "est_tx", "est_ty", "est_tz",
          "est_rx", "est_ry", "est_rz")


@dataclasses.dataclass
class EvalResult:
    """records: FIELDS -> (N,) arrays (one row per sample, in id order); summary: the JSON summary
    (``report.summarize``); table: the printed table; files: written paths by kind."""

    records: dict
    summary: dict
    table: str
    files: dict


class _First:
    """The first ``n`` samples of a source (``limit``)."""

    def __init__(self, source, n: int):
        self.source, self.n = source, int(n)

    def __len__(self) -> int:
        return self.n

    def get(self, index, rng):
        return self.source.get(index, rng)


def memoised(predict: Callable[[dict], np.ndarray]) -> Callable[[dict], np.ndarray]:
    """``predict`` computed once per input: inputs whose depth input and event frame equal
    earlier ones get the earlier flow (one network evaluated under several PnP settings)."""
    memo: dict = {}

    def cached(inputs):
        key = hashlib.sha1(np.ascontiguousarray(inputs["depth"]).tobytes()
                           + np.ascontiguousarray(inputs["events"]).tobytes()).hexdigest()
        if key not in memo:
            memo[key] = predict(inputs)
        return memo[key]

    return cached


@functools.cache
def _per_sample_metrics():
    import jax

    from evloc_jax.training.loss import flow_metrics

    def one(pred, target, mask):
        m = flow_metrics(pred[None], target[None], mask[None])
        return m["epe"], m["f1"], m["valid"]

    return jax.jit(jax.vmap(one))


def pose_errors(S_est, S_true, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """(translation cm, rotation deg) float64 arrays of estimates against the truth."""
    from evloc_jax.pose.errors import pose_error

    t, r = pose_error(np.asarray(S_est, np.float32), np.asarray(S_true, np.float32), metric=metric)
    return np.asarray(t, np.float64), np.asarray(r, np.float64)


def local_map(source, sid) -> np.ndarray:
    """(N, 3) float32 local map of a sample in its true camera frame (the cache's copy when there
    is one)."""
    from evloc_jax.data import cache

    cache_dir = getattr(source.cfg, "cache_dir", "")
    if cache_dir:
        path = cache.item_path(cache_dir, sid.sequence, sid.camera, "local_map", sid.index)
        if path.exists():
            return cache.load(path).astype(np.float32)
    return np.asarray(source.reader(sid.sequence).local_map(sid.index, sid.camera), np.float32)


def evaluate(cfg, predict: Callable[[dict], np.ndarray], *, split: str = "test",
             metric: str | None = None, limit: int | None = None, out_dir=None,
             overlays: int = 4, progress: bool = True, source=None, title: str = "") -> EvalResult:
    """Evaluate a flow predictor on a split of ``cfg`` (see the module docstring).

    Args:
        cfg: an ``evloc_jax.config.Config``.
        predict: ``inputs -> (B, H, W, 2)`` flow in pixels (``pose.localize.network_predictor``).
        split: "test" or "val" (``data.SampleSource``).
        metric: "exact" | "reference" (default ``eval.metric``).
        limit: evaluate only the first ``limit`` samples.
        out_dir: write ``samples.csv``, ``summary.json``, ``errors.png`` and ``overlays/*.png``
            there (None: nothing is written).
        overlays: samples (evenly spread over the split) drawn as overlays.
        source: a ``SampleSource`` to use instead of ``SampleSource(cfg.data, split)``.
        title: the first line of the printed table.
    """
    from tqdm import tqdm

    from evloc_jax.data.pipeline import Loader
    from evloc_jax.data.samples import SampleSource
    from evloc_jax.geometry.flow_target import initial_view
    from evloc_jax.geometry.se3 import transform_to_params
    from evloc_jax.pose.errors import METRICS
    from evloc_jax.pose.localize import localize_batch

    metric = cfg.eval.metric if metric is None else metric
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")
    source = SampleSource(cfg.data, split) if source is None else source
    n_total = len(source)
    if limit is not None:
        if limit < 1:
            raise ValueError(f"limit must be >= 1, got {limit}")
        n_total = min(n_total, int(limit))
    if n_total == 0:
        raise ValueError(f"the {split} split is empty: check data.{split}_sequence and data.margin")
    picks = set(np.unique(np.linspace(0, n_total - 1, overlays).round().astype(int)).tolist()
                if overlays > 0 else [])
    loader = Loader(_First(source, n_total), min(int(cfg.data.batch_size), n_total), seed=0,
                    shuffle=False, drop_remainder=False, num_workers=int(cfg.data.num_workers))
    metrics_fn = _per_sample_metrics()
    rows = {k: [] for k in FIELDS}
    drawn = {}  # sample id -> what its overlay needs
    d = cfg.data
    with loader, tqdm(total=n_total, disable=not progress, desc="evaluate", unit="sample") as bar:
        for batch in loader.epoch_batches():
            real = np.asarray(batch["batch_valid"], bool)
            view_ok = real & np.asarray(batch["view_ok"], bool)
            S_true = np.asarray(batch["perturbation"], np.float64)
            ids = np.asarray(batch["sample_id"], np.int64)
            maps = [np.asarray(initial_view(local_map(source, source.ids[int(k)]), S_true[j]))
                    for j, k in enumerate(ids)]
            out = localize_batch(predict, batch["events"], maps, batch["intrinsics"],
                                 options=cfg.localize, edge=cfg.edge_align,
                                 max_depth=d.max_depth, kernel=d.occlusion_kernel,
                                 threshold=d.occlusion_threshold, active=real, extra=batch)
            epe, f1, pixels = (np.asarray(a, np.float64)
                               for a in metrics_fn(out.flow, batch["flow"], batch["mask"]))
            init_t, init_r = pose_errors(np.broadcast_to(np.eye(4), S_true.shape), S_true, metric)
            errors = {kind: pose_errors(S, S_true, metric) for kind, S in
                      (("ref", out.S), ("pnp", out.S_pnp))}
            est = np.asarray(transform_to_params(np.asarray(out.S, np.float32)), np.float64)
            for j in np.flatnonzero(real):
                k = int(ids[j])
                ok = bool(out.success[j])
                ref = [errors["ref"][0][j], errors["ref"][1][j]] if ok else [init_t[j], init_r[j]]
                pnp = [errors["pnp"][0][j], errors["pnp"][1][j]] if ok else [init_t[j], init_r[j]]
                values = (k, source.ids[k].sequence, int(batch["pose_index"][j]), bool(view_ok[j]),
                          bool(batch["events_empty"][j]), out.status[j], init_t[j], init_r[j],
                          *ref, ok, int(out.matches[j]), int(out.inliers[j]), epe[j], f1[j],
                          int(pixels[j]), *pnp, int(out.edge_points[j]), *est[j])
                for name, v in zip(FIELDS, values):
                    rows[name].append(v)
                if k in picks and view_ok[j]:
                    drawn[k] = {"events": batch["events"][j], "map": maps[j],
                                "intrinsics": batch["intrinsics"][j], "S_true": S_true[j],
                                "S_est": out.S[j], "success": ok,
                                "errors": (init_t[j], init_r[j], *ref)}
            bar.update(int(real.sum()))
    records = {k: np.asarray(v) for k, v in rows.items()}
    summary = report.summarize(records, metric=metric, edge_align=cfg.localize.edge_align)
    table = report.format_table(summary, title=title)
    files = {} if out_dir is None else write_outputs(out_dir, records, summary, drawn, cfg, source)
    return EvalResult(records, summary, table, files)


def write_outputs(out_dir, records, summary, drawn, cfg, source) -> dict:
    """CSV, JSON, error plot and overlays under ``out_dir``; returns {kind: path(s)}."""
    from evloc_jax.evaluation import plots
    from evloc_jax.pose.localize import depth_inputs

    out = Path(out_dir)
    files = {"csv": out / "samples.csv", "summary": out / "summary.json",
             "errors_plot": out / "errors.png", "overlays": []}
    report.write_csv(files["csv"], records, FIELDS)
    report.write_json(files["summary"], summary)
    ok = records["view_ok"].astype(bool)
    plots.error_distributions(records["init_t_cm"][ok], records["init_r_deg"][ok],
                              records["ref_t_cm"][ok], records["ref_r_deg"][ok], files["errors_plot"],
                              metric=summary["metric"])
    d = cfg.data
    for k, item in sorted(drawn.items()):
        sid = source.ids[k]
        h, w = item["events"].shape[:2]
        # the map seen from the initial, the estimated and the true pose
        poses = np.stack([np.eye(4), item["S_est"], item["S_true"]])
        depth = depth_inputs([item["map"]] * 3, poses, np.tile(item["intrinsics"], (3, 1)), h, w,
                             max_depth=d.max_depth, kernel=d.occlusion_kernel,
                             threshold=d.occlusion_threshold)[..., 0] * d.max_depth
        it, ir, rt, rr = item["errors"]
        path = out / "overlays" / f"overlay_{k:05d}.png"
        plots.overlay(item["events"], path, points=item["map"], poses=poses, depths=depth,
                      intrinsics=item["intrinsics"],
                      title=f"sample {k} ({sid.sequence}, pose {sid.index})",
                      labels=(f"initial pose: {it:.1f} cm, {ir:.2f} deg",
                              f"refined pose: {rt:.1f} cm, {rr:.2f} deg"
                              + ("" if item["success"] else " (not localised)"),
                              "true pose"), variation=cfg.edge_align.variation,
                      cell=cfg.edge_align.cell)
        files["overlays"].append(path)
    return files
