"""Evaluation over a test split (method.md §10, 11): network flow -> PnP -> pose errors, EPE, F1.

    from evloc_jax.pose.evaluate import evaluate, model_predictor
    from evloc_jax.pose.weights import load_model
    model, variables = load_model("runs/x", cfg)
    result = evaluate(cfg, model_predictor(model, variables, cfg.eval.iters), out_dir="results")
    print(result.table)

The test split is ``data.SampleSource(cfg.data, "test")`` (test sequence, test camera, the
``margin`` poses skipped at both ends, row k of the test perturbation CSV for sample k, centred
crop, or ``eval.crop`` when set) read in order through ``data.pipeline.Loader`` in batches of
``data.batch_size``; the last batch is padded to the same shape so the network compiles once.
``predict(batch) -> (B, H, W, 2)`` is any flow predictor: ``model_predictor`` wraps a network
(jitted, the last of ``iters`` iterations; ``memoised`` reuses its flows across evaluations); a
test passes an oracle that returns the target flow. A predictor may instead return a
``Prediction`` (flow, keep): PnP then uses only the kept depth pixels (``eval.confident_share``).

Per sample: PnP (``pnp.solve_pnp_batch`` on the depth input times ``max_depth``), the error of the
initial pose (identity estimate) and of the refined one (``errors.pose_error``, "exact" or
"reference"), and the flow's EPE and F1 against the target (``training.loss.flow_metrics``). An
outlier (PnP failure) keeps the initial pose: its refined error is its initial error. A view with
no map point inside the crop (``view_ok`` False) is not refined and not in the statistics; it is
counted (``empty_views``) and listed in the CSV. Output files are described in ``report``.

``eval.passes`` > 1 (an extension; method.md §10 and the paper are one pass): the map is projected again
at each successful estimate, the flow predicted again against the same event frame and PnP solved
again, the estimates composed (``_more_passes``). Outliers are the first pass's failures; EPE and
F1 are the first pass's.

``eval.edge_align`` (an extension, not in the method of docs/method.md nor in the paper): after the passes, every successful
estimate is refined by aligning the map's edges with the event pixels (``edge_alignment``,
``_edge_align``). The ``ref_*`` columns are then the aligned errors, ``pnp_*`` the errors before
the alignment (equal to ``ref_*`` without it), ``edge_points`` the edge points in its last step;
the table gets a row for the PnP estimate.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from evloc_jax.pose import report
from evloc_jax.pose.pnp import PnPOptions, solve_pnp_batch, stack_results

# per-sample record fields, in CSV column order (see report.write_csv)
FIELDS = ("id", "sequence", "pose_index", "view_ok", "events_empty", "init_t_cm", "init_r_deg",
          "ref_t_cm", "ref_r_deg", "success", "matches", "inliers", "epe", "f1", "flow_pixels",
          "pnp_t_cm", "pnp_r_deg", "edge_points")


@dataclasses.dataclass
class EvalResult:
    """records: FIELDS -> (N,) arrays (one row per test sample, in id order); summary: the JSON
    summary (``report.summarize``); table: the printed table; files: written paths by kind."""

    records: dict
    summary: dict
    table: str
    files: dict


class _Subset:
    """The first ``n`` samples of a source (``--limit``)."""

    def __init__(self, source, n: int):
        self.source, self.n = source, int(n)

    def __len__(self) -> int:
        return self.n

    def get(self, index, rng):
        return self.source.get(index, rng)


class Prediction(NamedTuple):
    """What a predictor may return instead of a bare flow: flow (B, H, W, 2) px and keep
    (B, H, W) bool, the depth pixels PnP may use (the others are left out of PnP; the flow
    metrics still cover every supervised pixel)."""

    flow: np.ndarray
    keep: np.ndarray


def split_prediction(out) -> tuple[np.ndarray, np.ndarray | None]:
    """(flow float32, keep or None) from a predictor's output (an array or a ``Prediction``)."""
    if isinstance(out, Prediction):
        return np.asarray(out.flow, np.float32), np.asarray(out.keep, bool)
    return np.asarray(out, np.float32), None


def model_predictor(model, variables, iters: int,
                    confident_share: float = 1.0) -> Callable[[dict], np.ndarray]:
    """``predict(batch) -> (B, H, W, 2)`` float32 flow of the last of ``iters`` RAFT iterations,
    from ``batch["depth"]`` (B, H, W, 1) and ``batch["events"]`` (B, H, W, C); jitted once per
    shape (``localize.predict_flow_keep``). With ``confident_share`` < 1 (``eval.confident_share``,
    a model with the confidence head) it returns a ``Prediction`` whose ``keep`` is that share of
    each sample's depth pixels, the most confident (``models.confidence.top_share``)."""
    from evloc_jax.pose.localize import predict_flow_keep

    if not 0.0 < confident_share <= 1.0:
        raise ValueError(f"confident_share must be in (0, 1], got {confident_share}")

    def predict(batch):
        flow, keep = predict_flow_keep(model, variables, batch["depth"], batch["events"],
                                       iters=int(iters), confident_share=confident_share)
        return flow if keep is None else Prediction(flow, keep)

    return predict


def memoised(predict: Callable[[dict], np.ndarray]) -> Callable[[dict], np.ndarray]:
    """``predict`` computed once per input: a batch whose depth input and event frame equal an
    earlier batch's gets the earlier flow (evaluating one network under several PnP settings)."""
    import hashlib

    memo: dict = {}

    def cached(batch):
        key = hashlib.sha1(np.ascontiguousarray(batch["depth"]).tobytes()
                           + np.ascontiguousarray(batch["events"]).tobytes()).hexdigest()
        if key not in memo:
            memo[key] = predict(batch)
        return memo[key]

    return cached


@functools.lru_cache(maxsize=None)
def _per_sample_metrics():
    import jax

    from evloc_jax.training.loss import flow_metrics

    def one(pred, target, mask):
        m = flow_metrics(pred[None], target[None], mask[None])
        return m["epe"], m["f1"], m["valid"]

    return jax.jit(jax.vmap(one))


def _pose_errors(S_est, S_true, metric):
    from evloc_jax.pose.errors import pose_error

    t, r = pose_error(np.asarray(S_est, np.float32), np.asarray(S_true, np.float32), metric=metric)
    return np.asarray(t, np.float64), np.asarray(r, np.float64)


def evaluate(cfg, predict: Callable[[dict], np.ndarray], *, metric: str | None = None,
             limit: int | None = None, out_dir=None, overlays: int = 4, progress: bool = True,
             pnp_options: PnPOptions | None = None, source=None, title: str = "") -> EvalResult:
    """Evaluate a flow predictor on the test split of ``cfg`` (see the module docstring).

    Args:
        cfg: an ``evloc_jax.config.Config``.
        predict: ``batch -> (B, H, W, 2)`` flow in pixels (e.g. ``model_predictor``).
        metric: "exact" | "reference" (default ``cfg.eval.metric``).
        limit: evaluate only the first ``limit`` test samples.
        out_dir: write ``samples.csv``, ``summary.json``, ``errors.png`` and ``overlays/*.png``
            there (None: nothing is written).
        overlays: number of samples (evenly spread over the test set) drawn as overlays.
        pnp_options: PoseLib options (default: method.md §10 with ``eval.max_reproj_error``).
        source: a ``SampleSource`` to use instead of ``SampleSource(cfg.data, "test")``.
        title: first line of the printed table.
    Returns:
        EvalResult (records, summary, table, files).
    """
    from tqdm import tqdm

    from evloc_jax.config import evaluation_config
    from evloc_jax.data.pipeline import Loader
    from evloc_jax.data.samples import SampleSource
    from evloc_jax.pose.errors import METRICS

    cfg = evaluation_config(cfg)  # eval.crop, when set, replaces data.crop
    metric = cfg.eval.metric if metric is None else metric
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")
    if pnp_options is None:
        pnp_options = PnPOptions(max_reproj_error=float(cfg.eval.max_reproj_error))
    source = SampleSource(cfg.data, "test") if source is None else source
    n_total = len(source)
    if limit is not None:
        if limit < 1:
            raise ValueError(f"limit must be >= 1, got {limit}")
        n_total = min(n_total, int(limit))
    if n_total == 0:
        raise ValueError("the test split is empty: check data.test_sequence and data.margin")
    picks = set(np.unique(np.linspace(0, n_total - 1, max(overlays, 0)).round().astype(int)).tolist()
                if overlays > 0 else [])

    batch_size = min(int(cfg.data.batch_size), n_total)
    loader = Loader(_Subset(source, n_total), batch_size, seed=0, shuffle=False,
                    drop_remainder=False, num_workers=int(cfg.data.num_workers))
    metrics_fn = _per_sample_metrics()
    rows = {k: [] for k in FIELDS}
    kept = {}  # sample id -> what an overlay needs
    estimates = {}  # sample id -> (S_true, S_est, success) (4, 4), (4, 4), bool
    max_depth = float(cfg.data.max_depth)
    with loader, tqdm(total=n_total, disable=not progress, desc="evaluate", unit="sample") as bar:
        for batch in loader.epoch_batches():
            take = np.asarray(batch["batch_valid"], bool)
            ok = take & np.asarray(batch["view_ok"], bool)
            flow, keep = split_prediction(predict(batch))
            if flow.shape != batch["flow"].shape:
                raise ValueError(f"predict returned flow {flow.shape}, expected {batch['flow'].shape}")
            epe, f1, pixels = (np.asarray(a, np.float64) for a in
                               metrics_fn(flow, batch["flow"], batch["mask"]))
            S_true = np.asarray(batch["perturbation"], np.float64)
            poses = np.tile(np.eye(4), (len(take), 1, 1))
            success = np.zeros(len(take), bool)
            matches = np.zeros(len(take), np.int64)
            inliers = np.zeros(len(take), np.int64)
            if ok.any():
                depth_m = pnp_depth(batch, keep, ok, max_depth)
                res = stack_results(solve_pnp_batch(flow[ok], depth_m, batch["intrinsics"][ok],
                                                    options=pnp_options))
                poses[ok], success[ok] = res["poses"], res["success"]
                matches[ok], inliers[ok] = res["num_matches"], res["num_inliers"]
            init_t, init_r = _pose_errors(np.broadcast_to(np.eye(4), S_true.shape), S_true, metric)
            ref_t, ref_r = _pose_errors(poses, S_true, metric)
            ref_t, ref_r = np.where(success, ref_t, init_t), np.where(success, ref_r, init_r)
            ids = np.asarray(batch["sample_id"], np.int64)
            for j in np.nonzero(take)[0]:
                k = int(ids[j])
                sid = source.ids[k]
                values = (k, sid.sequence, int(batch["pose_index"][j]), bool(ok[j]),
                          bool(batch["events_empty"][j]), init_t[j], init_r[j], ref_t[j], ref_r[j],
                          bool(success[j]), int(matches[j]), int(inliers[j]), epe[j], f1[j],
                          int(pixels[j]), ref_t[j], ref_r[j], 0)
                for name, v in zip(FIELDS, values):
                    rows[name].append(v)
                estimates[k] = (S_true[j], poses[j], bool(success[j]))
                if k in picks and ok[j]:
                    kept[k] = {"events": batch["events"][j], "depth": batch["depth"][j, ..., 0] * max_depth,
                               "intrinsics": batch["intrinsics"][j], "S_true": S_true[j],
                               "S_est": poses[j], "success": bool(success[j]),
                               "errors": (init_t[j], init_r[j], ref_t[j], ref_r[j])}
            bar.update(int(take.sum()))

    records = {k: np.asarray(v) for k, v in rows.items()}
    passes = int(cfg.eval.passes)
    if passes < 1:
        raise ValueError(f"eval.passes = {passes} must be >= 1")
    if passes > 1 and len(records["id"]):
        _more_passes(cfg, predict, source, estimates, passes - 1, pnp_options, batch_size)
    edge_align = bool(cfg.eval.edge_align)
    if passes > 1 or edge_align:
        if passes > 1:
            _update_refined(records, estimates, metric, "ref")
        records["pnp_t_cm"], records["pnp_r_deg"] = records["ref_t_cm"], records["ref_r_deg"]
        if edge_align and len(records["id"]):
            used = _edge_align(cfg, source, estimates, batch_size, progress)
            records["edge_points"] = np.asarray([used.get(int(k), 0) for k in records["id"]])
            _update_refined(records, estimates, metric, "ref")
        for k, item in kept.items():
            item["S_est"] = estimates[k][1]
            i = int(np.flatnonzero(records["id"] == k)[0])
            item["errors"] = item["errors"][:2] + (records["ref_t_cm"][i], records["ref_r_deg"][i])
    summary = report.summarize(records, metric=metric, edge_align=edge_align)
    table = report.format_table(summary, title=title)
    files = {}
    if out_dir is not None:
        files = write_outputs(out_dir, records, summary, kept, cfg, source)
    return EvalResult(records, summary, table, files)


class _ResidualSource:
    """Test samples ``keys[i]`` of ``source`` with the perturbations ``S[i]`` (what is left after
    an estimate: S_true @ inv(S_est)); the sample ids stay the source's."""

    def __init__(self, source, keys, S):
        self.source, self.keys, self.S = source, list(keys), list(S)

    def __len__(self) -> int:
        return len(self.keys)

    def get(self, index, rng):
        return self.source.get_with_perturbation(self.keys[index], self.S[index])


def _update_refined(records: dict, estimates: dict, metric: str, kind: str) -> None:
    """Set ``records[kind_t_cm / kind_r_deg]`` from ``estimates`` (outliers keep their initial
    error)."""
    S_est = np.stack([estimates[int(k)][1] for k in records["id"]])
    S_true = np.stack([estimates[int(k)][0] for k in records["id"]])
    t, r = _pose_errors(S_est, S_true, metric)
    good = records["success"].astype(bool)
    records[f"{kind}_t_cm"] = np.where(good, t, records["init_t_cm"])
    records[f"{kind}_r_deg"] = np.where(good, r, records["init_r_deg"])


def _edge_align(cfg, source, estimates: dict, batch_size: int, progress: bool) -> dict:
    """``eval.edge_align``: refine every successful estimate with ``edge_alignment.refine_poses``
    against its event frame, the local map moved into the sample's initial camera frame (the frame
    its depth input was projected in). Updates ``estimates`` in place; returns {sample id: edge
    points used in the last step}."""
    from tqdm import tqdm

    from evloc_jax.data.pipeline import Loader
    from evloc_jax.pose.edge_alignment import options_from_config, refine_poses

    options = options_from_config(cfg.eval, cfg.data)
    keys = sorted(k for k, (_, _, ok) in estimates.items() if ok)
    used: dict = {}
    if not keys:
        return used
    loader = Loader(_ResidualSource(source, keys, [estimates[k][0] for k in keys]),
                    min(batch_size, len(keys)), seed=0, shuffle=False, drop_remainder=False,
                    num_workers=int(cfg.data.num_workers))
    with loader, tqdm(total=len(keys), disable=not progress, desc="edge alignment",
                      unit="sample") as bar:
        for batch in loader.epoch_batches():
            ids = np.asarray(batch["sample_id"], np.int64)
            real = np.asarray(batch["batch_valid"], bool)
            rows = np.flatnonzero(real)
            # padded rows repeat the first sample so that the batch keeps its compiled shape
            fill = [int(ids[j]) if real[j] else int(ids[rows[0]]) for j in range(len(ids))]
            maps = []
            for k in fill:
                S_inv = np.linalg.inv(estimates[k][0])
                X = local_map(source, source.ids[k]).astype(np.float64)
                maps.append((X @ S_inv[:3, :3].T + S_inv[:3, 3]).astype(np.float32))
            S_est = np.stack([estimates[k][1] for k in fill])
            S_ref, n_used = refine_poses(S_est, maps, batch["events"], batch["intrinsics"], options)
            for j in rows:
                k = int(ids[j])
                estimates[k] = (estimates[k][0], S_ref[j], True)
                used[k] = int(n_used[j])
            bar.update(len(rows))
    return used


def pnp_depth(batch: dict, keep, ok, max_depth: float) -> np.ndarray:
    """PnP's depth maps (n_ok, H, W) metres for the samples ``ok``: the depth input times
    ``max_depth``, zero (no correspondence) where ``keep`` (B, H, W) is False, when given."""
    depth = batch["depth"][..., 0].astype(np.float64) * max_depth
    if keep is not None:
        depth = np.where(keep, depth, 0.0)
    return depth[ok]


def _more_passes(cfg, predict, source, estimates: dict, n_more: int, pnp_options, batch_size: int):
    """``eval.passes`` > 1: for every sample whose estimate so far succeeded, project the map at
    the estimate (the depth input of the residual perturbation), predict the flow again against
    the same event frame, solve PnP and compose: S_est <- S_pass @ S_est. A pass that fails (PnP
    failure, or an empty view at the estimate) keeps the previous estimate and stops refining that
    sample. Updates ``estimates`` in place."""
    from evloc_jax.data.pipeline import Loader

    max_depth = float(cfg.data.max_depth)
    active = {k for k, (_, _, ok) in estimates.items() if ok}
    for _ in range(n_more):
        keys = sorted(active)
        if not keys:
            return
        residual = [estimates[k][0] @ np.linalg.inv(estimates[k][1]) for k in keys]
        loader = Loader(_ResidualSource(source, keys, residual), min(batch_size, len(keys)), seed=0,
                        shuffle=False, drop_remainder=False, num_workers=int(cfg.data.num_workers))
        with loader:
            for batch in loader.epoch_batches():
                ok = np.asarray(batch["batch_valid"], bool) & np.asarray(batch["view_ok"], bool)
                ids = np.asarray(batch["sample_id"], np.int64)
                for j in np.flatnonzero(~ok & np.asarray(batch["batch_valid"], bool)):
                    active.discard(int(ids[j]))
                if not ok.any():
                    continue
                flow, keep = split_prediction(predict(batch))
                depth_m = pnp_depth(batch, keep, ok, max_depth)
                res = stack_results(solve_pnp_batch(flow[ok], depth_m, batch["intrinsics"][ok],
                                                    options=pnp_options))
                for j, pose, good in zip(np.flatnonzero(ok), res["poses"], res["success"]):
                    k = int(ids[j])
                    if good:
                        S_true, S_est, _ = estimates[k]
                        estimates[k] = (S_true, np.asarray(pose, np.float64) @ S_est, True)
                    else:
                        active.discard(k)


def write_outputs(out_dir, records, summary, kept, cfg, source) -> dict:
    """CSV, JSON, error plot and overlays under ``out_dir``; returns {kind: path(s)}."""
    from evloc_jax.pose import plots

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {"csv": out / "samples.csv", "summary": out / "summary.json",
             "errors_plot": out / "errors.png", "overlays": []}
    report.write_csv(files["csv"], records, FIELDS)
    report.write_json(files["summary"], summary)
    ok = records["view_ok"].astype(bool)
    plots.error_distributions(records["init_t_cm"][ok], records["init_r_deg"][ok],
                              records["ref_t_cm"][ok], records["ref_r_deg"][ok], files["errors_plot"],
                              metric=summary["metric"])
    for k, item in sorted(kept.items()):
        sid = source.ids[k]
        points = local_map(source, sid)
        h, w = item["depth"].shape
        d_ref, d_true = refined_and_true_depth(points, item["S_true"], item["S_est"],
                                               item["intrinsics"], h, w, cfg.data)
        path = out / "overlays" / f"overlay_{k:05d}.png"
        it, ir, rt, rr = item["errors"]
        plots.overlay(item["events"], item["depth"], d_ref, d_true, path,
                      title=f"sample {k} ({sid.sequence}, pose {sid.index})",
                      labels=(f"initial pose: {it:.1f} cm, {ir:.2f} deg",
                              f"refined pose: {rt:.1f} cm, {rr:.2f} deg"
                              + ("" if item["success"] else " (PnP failed)"),
                              "true pose"))
        files["overlays"].append(path)
    return files


def local_map(source, sid) -> np.ndarray:
    """(N, 3) local map of a sample in its true camera frame (the cache's copy when present)."""
    from evloc_jax.data import cache

    cache_dir = getattr(source.cfg, "cache_dir", "")
    if cache_dir:
        path = cache.item_path(cache_dir, sid.sequence, sid.camera, "local_map", sid.index)
        if path.exists():
            return cache.load(path).astype(np.float32)
    return np.asarray(source.reader(sid.sequence).local_map(sid.index, sid.camera), np.float32)


@functools.lru_cache(maxsize=None)
def _visible_depth():
    import jax

    from evloc_jax.geometry.depth import visible_depth_map

    def depth(points, valid, intr, height, width, kernel, threshold):
        return visible_depth_map(points, valid, intr, height, width, kernel=kernel,
                                 threshold=threshold)[0]

    return jax.jit(depth, static_argnums=(3, 4, 5, 6))


def refined_and_true_depth(points_true, S_true, S_est, intrinsics, height: int, width: int,
                           data_cfg) -> tuple[np.ndarray, np.ndarray]:
    """Filtered depth maps (H, W) metres of the local map seen from the refined and the true pose.

    The initial camera sees ``X_init = S^-1 X_true`` (method.md §5) and ``S_est`` maps initial-camera
    points into the estimated true camera, so the refined camera sees ``S_est S^-1 X_true``;
    with ``S_est = S`` that is the true view. ``intrinsics`` are the crop's [fx, fy, cx, cy].
    """
    import jax.numpy as jnp

    from evloc_jax.data.samples import points_bucket
    from evloc_jax.geometry.camera import Intrinsics

    n = len(points_true)
    pts = np.zeros((points_bucket(n), 3), np.float64)
    pts[:n] = points_true
    valid = np.arange(len(pts)) < n
    intr = Intrinsics(*np.asarray(intrinsics, np.float32))
    T_ref = np.asarray(S_est, np.float64) @ np.linalg.inv(np.asarray(S_true, np.float64))
    out = []
    for T in (T_ref, np.eye(4)):
        X = (pts @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        depth = _visible_depth()(jnp.asarray(X), jnp.asarray(valid), intr, int(height), int(width),
                                 int(data_cfg.occlusion_kernel), float(data_cfg.occlusion_threshold))
        out.append(np.asarray(depth))
    return out[0], out[1]
