"""The tracker: localise every window of a flight from the previous estimates (docs/tracking.md).

    from evloc_jax.pose.localize import network_predictor
    from evloc_jax.tracking import track
    result = track(network_predictor(model, variables, cfg.localize.iters), sequence, cfg,
                   init_perturbation=(0.3, -0.2, 0.05, 0.05, -0.03, 0.04))
    result.T_est       # (N, 4, 4) camera -> map, one pose per window

For every window of the sequence (the events of ``data.window_us`` before each pose time, from
the first whole window on), in time order:
1. the pose is predicted by the motion model, a robust fit of a smooth motion to the accepted
   estimates of the last ``track.fit_span_s`` (``motion.fit``: constant velocity on SE(3) by
   default), also while lost (the fit's motion goes on for ``track.coast_s`` past the newest
   estimate in the fit, then the pose it reached holds); before the first acquisition the
   initial pose;
2. the local map at the predicted pose (docs/method.md §2, from the global map, cropped with
   ``data.local_map_x/_y`` in the predicted LiDAR frame), less the points more than
   ``track.view_margin_px`` outside the image, goes into the one pipeline,
   ``pose.localize.localize_batch``, with the window's event frame (batch 1: the network
   compiles once); where the probe runs (``track.max_probe_ratio`` / ``search_max_probe_ratio``
   finite) the window is localised from the prediction and from the probe's start
   (``gate.probe_offset``) in one batch of 2 (a second compilation), and the agreement of the
   two estimates (``gate.probe_ratio``) is gated;
3. the gate (``gate.gate``) passes the estimate or not; a passed estimate joins the fit, which is
   fitted again (the first one starts it), and is accepted unless the fit gives it no weight (an
   outlier of the fit: reason "fit"); the pose is the fit's at the window (held after
   ``coast_s`` like the prediction).

States: "search" until the first accepted window, "track" after it, "lost" after
``track.lost_after`` windows in a row without an accepted estimate (a rejection, an outlier of
the fit, a window with no event or no map point in view). While searching or lost the window is
localised with the wider search (``track.search_passes`` flow + PnP passes and
``track.search_iters`` RAFT iterations, the predictor ``predict_search``) and gated with the
wider jump limits; the next accepted estimate ends a loss, and the loss is reported
(``TrackResult.losses``). The fit is never restarted: estimates older than ``fit_span_s`` leave
it, so after a real loss the estimates of the recovered track take it over within that time.

The pose convention is docs/method.md §5: the pipeline's S maps points of the predicted camera
into the estimated camera, so the estimated camera pose is ``T_map_pred @ inv(S)``. Errors are
computed against the sequence's ground truth, ``T_map_cam = inv(T_cam_lidar @ Ln_T_L0[i])``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from evloc_jax.errors import UserError
from evloc_jax.tracking import gate as gating
from evloc_jax.tracking import motion

# per-window record fields, in the CSV's column order
FIELDS = ("frame", "pose_index", "t_s", "state", "status", "accepted", "reason", "reject", "lost",
          "events", "map_points", "matches", "inliers", "residual_px", "jump_cm", "jump_deg",
          "probe_ratio", "fit_weight", "fit_order", "t_err_cm", "r_err_deg", "pred_t_err_cm",
          "pred_r_err_deg", "est_t_err_cm", "est_r_err_deg", "seconds")
SEARCH, TRACK, LOST = "search", "track", "lost"


@dataclasses.dataclass
class TrackResult:
    """frames: FIELDS -> (N,) arrays, one row per window; times_s (N,) window ends, seconds from
    the sequence's first pose; T_est, T_gt (N, 4, 4) camera -> map (T_gt None without ground
    truth); losses: one dict per loss (start, lost, recovered times in s; None while still lost at
    the end); overlays: what the overlay figures need for a few windows; seconds: the loop's wall
    time (reading, localising, gating; the compilations of the first windows included);
    sequence, camera: what was tracked."""

    frames: dict
    times_s: np.ndarray
    T_est: np.ndarray
    T_gt: np.ndarray | None
    losses: list
    overlays: list
    seconds: float
    sequence: str
    camera: str
    T_init: np.ndarray
    stamps_us: np.ndarray


def ground_truth(sequence, camera: str = "left") -> np.ndarray:
    """(N, 4, 4) camera -> map poses of every pose of an M3ED-layout sequence."""
    T_cam_lidar = sequence.calib(camera).T_cam_lidar
    return np.linalg.inv(T_cam_lidar[None] @ np.asarray(sequence.Ln_T_L0, np.float64))


def window_indices(sequence, window_us: int, *, t_start_s: float | None = None,
                   t_end_s: float | None = None, max_frames: int | None = None) -> np.ndarray:
    """The pose indices whose window ``(t_i - window_us, t_i]`` lies inside the sequence (from
    its first pose on) and within ``[t_start_s, t_end_s]`` (seconds from the first pose),
    at most ``max_frames`` of them; ValueError naming the sequence when none is left."""
    ts = np.asarray(sequence.ts, np.int64)
    name = getattr(sequence, "name", "the sequence")
    if len(ts) == 0:
        raise UserError(f"sequence {name!r} has no pose")
    rel = (ts - ts[0]) / 1e6
    keep = ts - int(window_us) >= ts[0]
    if t_start_s is not None:
        keep &= rel >= float(t_start_s) - 1e-9
    if t_end_s is not None:
        keep &= rel <= float(t_end_s) + 1e-9
    idx = np.flatnonzero(keep)
    if max_frames is not None:
        if max_frames < 1:
            raise UserError(f"max_frames = {max_frames}: give at least 1 window")
        idx = idx[:int(max_frames)]
    if len(idx) == 0:
        span = (ts[-1] - ts[0]) / 1e3
        raise UserError(
            f"sequence {name!r}: no whole {window_us / 1e3:g} ms event window to track (its poses "
            f"span {span:g} ms" + (f", the selection [{t_start_s}, {t_end_s}] s" if
                                   t_start_s is not None or t_end_s is not None else "")
            + "); give a sequence longer than one window (data.window_us) or widen --t-start/--t-end")
    return idx


def in_view(points: np.ndarray, intrinsics, height: int, width: int, margin_px: float) -> np.ndarray:
    """The points (N, 3) of a camera frame in front of it (z > 0) that project at most
    ``margin_px`` outside the (height, width) image."""
    points = np.asarray(points, np.float32)
    fx, fy, cx, cy = (float(v) for v in np.asarray(intrinsics, np.float64).reshape(4))
    z = points[:, 2]
    front = z > 1e-3
    zs = np.where(front, z, 1.0)
    u = fx * points[:, 0] / zs + cx
    v = fy * points[:, 1] / zs + cy
    keep = front & (u >= -margin_px) & (u < width + margin_px) & (v >= -margin_px) & (v < height + margin_px)
    return np.ascontiguousarray(points[keep])


class EventFrames:
    """Event frames of a sequence's windows (cropped), with some event intervals removed."""

    def __init__(self, sequence, camera, data, drop_us):
        from evloc_jax.data import augment
        from evloc_jax.geometry.camera import Intrinsics
        from evloc_jax.geometry.camera import crop as crop_intrinsics

        if data.representation == "grayscale":
            raise UserError("data.representation = 'grayscale': the tracker follows event windows; "
                             "use an event representation")
        self.sequence, self.camera, self.data = sequence, camera, data
        calib = sequence.calib(camera)
        self.height, self.width = int(calib.height), int(calib.width)
        self.crop = tuple(int(v) for v in data.crop)
        self.top, self.left = augment.crop_offset(self.height, self.width, self.crop, None)
        self.intrinsics = np.asarray(crop_intrinsics(Intrinsics(*calib.intrinsics), self.top,
                                                     self.left), np.float64)
        self.drop = [(int(a), int(b)) for a, b in drop_us]
        for a, b in self.drop:
            if not b > a:
                raise UserError(f"drop interval ({a}, {b}) us must end after it starts")

    def __call__(self, t_end_us: int):
        from evloc_jax.data.samples import event_frame
        from evloc_jax.data.types import EventWindow

        w = self.sequence.events_between(t_end_us - self.data.window_us, t_end_us, self.camera)
        if self.drop:
            keep = np.ones(len(w.t), bool)
            for a, b in self.drop:
                keep &= ~((w.t >= a) & (w.t < b))
            w = EventWindow(w.x[keep], w.y[keep], w.t[keep], w.p[keep], w.t_start, w.t_end)
        frame, _ = event_frame(w, self.data.representation, self.height, self.width)
        ch, cw = self.crop
        return np.ascontiguousarray(frame[self.top:self.top + ch, self.left:self.left + cw]), len(w.t)


class LocalMaps:
    """The local map (docs/method.md §2) of the global map at any camera pose, in that camera."""

    def __init__(self, sequence, camera, data):
        self.points = sequence._global_map_cols()  # (3, N) float32, map frame
        self.T_cam_lidar = sequence.calib(camera).T_cam_lidar
        self.box = (tuple(data.local_map_x), tuple(data.local_map_y))

    def __call__(self, T_map_cam: np.ndarray) -> np.ndarray:
        from evloc_jax.data.m3ed import local_map_cols

        T_cam_map = np.linalg.inv(T_map_cam)
        T_lidar_map = np.linalg.inv(self.T_cam_lidar) @ T_cam_map
        return local_map_cols(self.points, T_lidar_map, self.T_cam_lidar, *self.box)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.points.min(axis=1), self.points.max(axis=1)


def initial_pose(sequence, camera: str, index: int, *, T_init=None, init_perturbation=None) -> np.ndarray:
    """The camera -> map pose at the first window: ``T_init`` itself, or the ground truth moved
    by ``init_perturbation`` (tx, ty, tz m, rx, ry, rz rad; docs/method.md §5: the initial camera
    sees ``S^-1 X_true``, so ``T_map_init = T_map_true @ S``), or the ground truth."""
    from evloc_jax.geometry.se3 import check_se3, params_to_transform

    if T_init is not None and init_perturbation is not None:
        raise UserError("give the initial pose (--init) or a perturbation of the ground truth "
                         "(--init-perturbation), not both")
    if T_init is not None:
        T = np.asarray(T_init, np.float64)
        if T.shape != (4, 4):
            raise UserError(f"the initial pose (--init) must be a 4 x 4 camera -> map matrix, got "
                             f"shape {T.shape}")
        if not np.all(np.isfinite(T)):
            raise UserError("the initial pose (--init) holds NaN or inf; give a finite camera -> "
                             "map pose")
        check_se3(T, "the initial pose (--init)", atol=1e-3)
        return T
    T_true = ground_truth(sequence, camera)[index]
    if init_perturbation is None:
        return T_true
    p = np.asarray(init_perturbation, np.float64).reshape(-1)
    if p.shape != (6,):
        raise UserError(f"the initial perturbation (--init-perturbation) needs 6 values tx,ty,tz,"
                         f"rx,ry,rz, got {p.size}")
    if not np.all(np.isfinite(p)):
        raise UserError(f"the initial perturbation (--init-perturbation) holds NaN or inf: "
                         f"{p.tolist()}; give 6 finite numbers")
    S = np.asarray(params_to_transform(p.astype(np.float32)), np.float64)
    S[:3, 3] = p[:3]
    return T_true @ S


def fit_motion(tc, times_s, poses, t_s: float, previous: motion.Fit) -> motion.Fit:
    """The ``[track]`` section's fit (``motion.fit``) of the accepted estimates at ``t_s``,
    started from the previous fit's prediction; its order lowered while the estimates span less
    than ``order * track.fit_min_span_s``, and, for a moving model (order 1 or 2), the newest
    estimate itself while they span less than ``fit_min_span_s`` (a constant pose fitted to a
    moving camera would lag behind it by half the span)."""
    span = times_s[-1] - times_s[0]
    order = tc.fit_order
    if tc.fit_min_span_s > 0:
        order = min(order, int(span / tc.fit_min_span_s + 1e-9))
    if order == 0 and tc.fit_order > 0:
        return motion.still(t_s, poses[-1])
    return motion.fit(times_s, np.stack(poses), t_s, order=order, scale_m=tc.fit_scale_m,
                      scale_deg=tc.fit_scale_deg, loss=tc.fit_loss, start=previous)


def held_pose(model: motion.Fit, fit_times_s, t_s: float, coast_s: float) -> np.ndarray:
    """The fit's pose (4, 4) at ``t_s``, or at ``coast_s`` past the newest fitted estimate
    (``fit_times_s[-1]``, s) when ``t_s`` is later: the prediction holds after that."""
    return model.pose(min(t_s, fit_times_s[-1] + coast_s))


def _errors(T_est, T_gt) -> tuple[float, float]:
    if T_gt is None:
        return float("nan"), float("nan")
    E = np.linalg.inv(T_gt) @ T_est
    return 100.0 * float(np.linalg.norm(E[:3, 3])), motion.rotation_deg(E[:3, :3])


def track(predict: Callable[[dict], np.ndarray], sequence, cfg, *, camera: str = "left",
          T_init=None, init_perturbation=None, t_start_s: float | None = None,
          t_end_s: float | None = None, max_frames: int | None = None, drop_us=(),
          predict_search: Callable[[dict], np.ndarray] | None = None, progress: bool = True,
          log: Callable[[str], None] | None = None) -> TrackResult:
    """Track one sequence (module docstring).

    Args:
        predict: the flow predictor of the [localize] iterations (``network_predictor``); it also
            receives ``perturbation`` (1, 4, 4), the true S of the window (for oracles; a network
            ignores it).
        sequence: an M3ED-layout reader (``data.m3ed.M3EDSequence``).
        cfg: a Config (its ``data``, ``localize``, ``edge_align`` and ``track`` sections).
        T_init / init_perturbation: the initial pose at the first window (``initial_pose``).
        t_start_s, t_end_s, max_frames: the windows tracked (``window_indices``).
        drop_us: event intervals [a, b) in microseconds removed when reading (a test of a window
            without events: the files are not changed).
        predict_search: the predictor of the wider search (default ``predict``).
        progress: a progress bar (frames per second); log: where state changes are reported
            (default: printed above the bar).
    Raises:
        ValueError for a selection without a whole window, a bad initial pose, or an initial pose
        that sees no map point.
    """
    from tqdm import tqdm

    from evloc_jax.pose.localize import localize_batch

    d, tc = cfg.data, cfg.track
    indices = window_indices(sequence, d.window_us, t_start_s=t_start_s, t_end_s=t_end_s,
                             max_frames=max_frames)
    frames = EventFrames(sequence, camera, d, drop_us)
    local_map = LocalMaps(sequence, camera, d)
    ts = np.asarray(sequence.ts, np.int64)
    try:
        gt = ground_truth(sequence, camera)
    except (KeyError, AttributeError):
        gt = None
    T0 = initial_pose(sequence, camera, int(indices[0]), T_init=T_init,
                      init_perturbation=init_perturbation)
    h, w = frames.crop
    first = in_view(local_map(T0), frames.intrinsics, h, w, 0.0)
    if len(first) == 0:
        lo, hi = local_map.bounds()
        raise UserError(
            f"the initial pose sees no map point (camera at {np.round(T0[:3, 3], 2).tolist()} m in "
            f"the map, whose points span {np.round(lo, 1).tolist()} .. {np.round(hi, 1).tolist()} m): "
            "give a camera -> map pose inside the map, looking at it (--init), or a smaller "
            "--init-perturbation")
    predict_search = predict if predict_search is None else predict_search
    probe = gating.probe_offset(tc)
    search = dataclasses.replace(cfg.localize, passes=max(cfg.localize.passes, tc.search_passes))
    picks = set(np.unique(np.linspace(0, len(indices) - 1, tc.overlays).round().astype(int)).tolist()
                if tc.overlays > 0 else [])

    rows = {k: [] for k in FIELDS}
    times, poses = [], []
    losses, overlays = [], []
    state, misses, loss = SEARCH, 0, None
    fit_t, fit_T, model = [], [], None  # the gate's passed estimates of the last fit_span_s, their fit
    start = time.perf_counter()
    bar = tqdm(total=len(indices), disable=not progress, desc=f"track {sequence.name}",
               unit="frame", dynamic_ncols=True)
    say = log or bar.write
    try:
        for k, i in enumerate(indices):
            t0 = time.perf_counter()
            t_s = (ts[i] - ts[0]) / 1e6
            # the fit's prediction, also while lost (the motion goes on for track.coast_s past
            # the newest estimate in the fit, then holds); before the first acquisition the
            # initial pose
            T_pred = T0 if model is None else held_pose(model, fit_t, t_s, tc.coast_s)
            frame, n_events = frames(int(ts[i]))
            searching = state != TRACK
            # the prediction, and where the probe runs the probe's start too: a batch of 1 or 2
            probing = gating.probing(tc, searching)
            starts = [T_pred] + ([T_pred @ probe] if probing else [])
            maps = [in_view(local_map(T), frames.intrinsics, h, w, tc.view_margin_px) for T in starts]
            points = maps[0]
            T_gt = None if gt is None else gt[i]
            extra = {} if T_gt is None else {"perturbation": np.stack([np.linalg.inv(T_gt) @ T
                                                                       for T in starts])}
            out = localize_batch(predict_search if searching else predict,
                                 np.broadcast_to(frame, (len(starts), *frame.shape)), maps,
                                 np.tile(frames.intrinsics, (len(starts), 1)),
                                 options=search if searching else cfg.localize,
                                 edge=cfg.edge_align, max_depth=d.max_depth, kernel=d.occlusion_kernel,
                                 threshold=d.occlusion_threshold, extra=extra)
            S = out.S[0]
            ok = bool(out.success[0])
            res = (gating.residual(out.flow[0], out.depth[0, ..., 0].astype(np.float64) * d.max_depth,
                                   frames.intrinsics, S) if ok else float("nan"))
            jump_m, jump_deg = gating.jump(S) if ok else (float("nan"), float("nan"))
            T_est = T_pred @ np.linalg.inv(S)
            ratio = float("nan")
            if probing and ok and bool(out.success[1]):
                ratio = gating.probe_ratio(tc, T_est, starts[1] @ np.linalg.inv(out.S[1]))
            decision = gating.gate(tc, status=out.status[0], inliers=int(out.inliers[0]),
                                   residual_px=res, jump_m=jump_m, jump_deg=jump_deg,
                                   searching=searching, probe_ratio=ratio)
            weight = float("nan")
            if decision.accepted:  # the estimate joins the fit
                if model is None:  # the first acquisition starts the fit
                    fit_t, fit_T = [t_s], [T_est]
                    model = motion.still(t_s, T_est)
                else:
                    fit_t.append(t_s)
                    fit_T.append(T_est)
                    keep = [j for j, t in enumerate(fit_t) if t > t_s - tc.fit_span_s + 1e-9]
                    fit_t, fit_T = [fit_t[j] for j in keep], [fit_T[j] for j in keep]
                    model = fit_motion(tc, fit_t, fit_T, t_s, model)
                weight = float(model.weights[-1])
                if weight <= 0.0:  # an outlier of the fit: kept in it, but no evidence of the pose
                    r = motion.relative(model.pose(t_s), T_est)
                    decision = gating.Decision(
                        False, f"an outlier of the fit ({100 * np.linalg.norm(r[:3, 3]):.1f} cm, "
                        f"{motion.rotation_deg(r[:3, :3]):.2f} deg from it)", "fit")
            if decision.accepted:
                T = model.pose(t_s)
                if state == LOST and loss is not None:
                    loss["recovered_s"] = t_s
                    say(f"recovered at {t_s:.2f} s, after {t_s - loss['lost_s']:.2f} s lost")
                    loss = None
                state, misses = TRACK, 0
            else:
                # the fit's pose (refitted when the estimate joined it), held after coast_s
                T = T_pred if model is None else held_pose(model, fit_t, t_s, tc.coast_s)
                misses += 1
                if state == TRACK and misses >= tc.lost_after:
                    state = LOST
                    start_s = (ts[indices[k - misses + 1]] - ts[0]) / 1e6
                    loss = {"start_s": float(start_s), "lost_s": float(t_s), "recovered_s": None}
                    losses.append(loss)
                    say(f"lost at {t_s:.2f} s ({misses} windows without an accepted estimate since "
                        f"{start_s:.2f} s, the last: {decision.reason}); re-localising from the "
                        f"prediction with {search.passes} passes and {tc.search_iters} iterations")
            times.append(t_s)
            poses.append(T)
            e_t, e_r = _errors(T, T_gt)
            p_t, p_r = _errors(T_pred, T_gt)
            x_t, x_r = _errors(T_est, T_gt) if ok else (float("nan"), float("nan"))
            values = (k, int(i), t_s, SEARCH if searching else TRACK,
                      out.status[0], decision.accepted, decision.reason, decision.kind, state == LOST, n_events,
                      len(points), int(out.matches[0]), int(out.inliers[0]), res, 100 * jump_m,
                      jump_deg, ratio, weight, -1 if model is None else model.order, e_t, e_r, p_t, p_r, x_t, x_r,
                      time.perf_counter() - t0)
            for name, v in zip(FIELDS, values):
                rows[name].append(v)
            if k in picks:
                overlays.append({"frame": k, "t_s": t_s, "events": frame, "map": points,
                                 "intrinsics": frames.intrinsics, "S_est": S, "success": ok,
                                 "accepted": decision.accepted,
                                 "S_true": None if T_gt is None else extra["perturbation"][0],
                                 "errors": (p_t, p_r, x_t, x_r)})
            bar.update(1)
            if np.isfinite(e_t):
                bar.set_postfix_str(f"{state}, {e_t:.1f} cm {e_r:.2f} deg", refresh=False)
    finally:
        bar.close()
    seconds = time.perf_counter() - start
    # "state": how the window was localised (search or track); "lost": lost after its decision
    records = {k: np.asarray(v) for k, v in rows.items()}
    return TrackResult(records, np.asarray(times), np.stack(poses),
                       None if gt is None else gt[indices], losses, overlays, seconds,
                       sequence.name, camera, T0, ts[indices])
