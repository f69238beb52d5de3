"""Localise event windows in a map: the method's one pipeline (docs/method.md §4, §8, §10).

    options = LocalizeOptions(iters=12, edge_align=True)
    predict = network_predictor(model, variables, options.iters, options.input_scale)
    result = localize_batch(predict, event_frames, maps, intrinsics, options=options)
    result.S[i]        # (4, 4): initial camera -> true camera (method.md §5)

For every window of a batch: the map, given in the initial camera frame, is projected to the
occlusion-filtered depth input (method.md §4); the network predicts the flow from it to the
event frame; PnP solves the pose (method.md §10). Then, optionally (extensions, not in the
paper): ``passes`` - 1 more rounds, each projecting the map at the estimate and solving again,
and the edge alignment (``pose.edge_alignment``). ``localize``, ``evloc localize``, ``evloc
evaluate`` and ``evloc demo`` all go through ``localize_batch``.

A window is localised only when its view has a map point and its event frame has at least as
many event pixels as PnP needs matches; else it fails with that reason, like a PnP failure, and
keeps the initial pose (the identity). The
corrected camera pose is ``T_world_init @ inv(S)`` for an initial pose ``T_world_init``.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from evloc_jax.geometry.camera import Intrinsics
from evloc_jax.geometry.depth import MAX_DEPTH, OCCLUSION_KERNEL, OCCLUSION_THRESHOLD, pad_rows, visible_depth_map
from evloc_jax.models.raft import last_flow
from evloc_jax.pose.edge_alignment import EdgeAlignment, refine_poses
from evloc_jax.pose.pnp import PnPOptions, solve_pnp_batch, stack_results

# a window's outcome, besides "ok"
NO_MAP = "no map point in view"
NO_EVENTS = "too few events in the window"
PNP_FAILED = "PnP failed"

FlowPredictor = Callable[[dict], np.ndarray]


@dataclasses.dataclass(frozen=True)
class LocalizeOptions:
    """The ``[localize]`` section. iters: RAFT iterations (24 at test, method.md §8);
    max_reproj_error: PnP's RANSAC threshold, px (method.md §10); passes: 1 = the method (one
    flow + PnP), n > 1 (an extension) re-projects the map at the estimate and runs flow + PnP
    again n - 1 times; edge_align: refine each PnP estimate by aligning the map's edges with the
    events (an extension; its settings are the ``[edge_align]`` section)."""

    iters: int = 24
    max_reproj_error: float = PnPOptions.max_reproj_error
    passes: int = 1
    edge_align: bool = False
    # the network runs on the inputs pooled input_scale x input_scale and its flow is upsampled
    # (pose/input_scale.py): a network trained on a camera with that many times fewer pixels per
    # degree, at its own scale
    input_scale: int = 1

    def __post_init__(self):
        for name in ("iters", "passes", "input_scale"):
            if getattr(self, name) < 1:
                raise ValueError(f"localize.{name} = {getattr(self, name)} must be >= 1")
        if not self.max_reproj_error > 0:
            raise ValueError(f"localize.max_reproj_error = {self.max_reproj_error} must be > 0 px")

    @property
    def pnp(self) -> PnPOptions:
        return PnPOptions(max_reproj_error=float(self.max_reproj_error))


class Localization(NamedTuple):
    """What ``localize_batch`` returns for B windows (numpy).

    S: (B, 4, 4) float64, the estimate of S (initial camera -> true camera); the identity where
        the window failed. S_pnp: the same before the edge alignment (equal to S without it).
    success: (B,) bool; status: B strings, "ok" or why the window failed.
    matches, inliers: (B,) int, of the first PnP solve; edge_points: (B,) int, edge points in the
        alignment's last step (0 without it).
    depth: (B, H, W, 1) float32, the first pass's depth input (depth / max_depth); flow:
        (B, H, W, 2) float32 px, the first pass's flow (depth image towards event image).
    """

    S: np.ndarray
    S_pnp: np.ndarray
    success: np.ndarray
    status: tuple
    matches: np.ndarray
    inliers: np.ndarray
    edge_points: np.ndarray
    depth: np.ndarray
    flow: np.ndarray


_last_flow = jax.jit(last_flow, static_argnames=("model", "iters"))


def network_predictor(model, variables, iters: int, input_scale: int = 1) -> FlowPredictor:
    """``predict(inputs) -> (B, H, W, 2)`` float32 px: the flow of the last of ``iters`` RAFT
    iterations from ``inputs["depth"]`` (B, H, W, 1) and ``inputs["events"]`` (B, H, W, C), both
    in [0, 1]; jitted once per (model, iters, shapes). With ``input_scale`` k > 1
    (``localize.input_scale``) the network sees both pooled k x k and its flow is upsampled
    (``pose.input_scale``). A module that cannot be hashed runs eagerly.
    ``model.apply(variables, depth, events, iters=, train=False)`` must return an object with
    ``flow_up`` (iters, B, H, W, 2), as ``EventDepthRAFT`` does."""
    from evloc_jax.pose.input_scale import pool_depth, pool_events, upsample_flow

    iters, k = int(iters), int(input_scale)
    if iters < 1:
        raise ValueError(f"iters must be >= 1, got {iters}")
    if k < 1:
        raise ValueError(f"input_scale must be >= 1, got {input_scale}")

    def predict(inputs: dict) -> np.ndarray:
        depth, events = inputs["depth"], inputs["events"]
        if k > 1:
            depth, events = pool_depth(depth, k), pool_events(events, k)
        depth = jnp.asarray(depth, jnp.float32)
        events = jnp.asarray(events, jnp.float32)
        try:
            hash(model)
        except TypeError:
            flow = last_flow(model, variables, depth, events, iters)
        else:
            flow = _last_flow(model, variables, depth, events, iters)
        flow = np.asarray(flow)
        return upsample_flow(flow, k).astype(np.float32) if k > 1 else flow

    return predict


@functools.partial(jax.jit, static_argnames=("height", "width", "kernel"))
def _project(points, valid, S, intr, height, width, kernel, threshold):
    """The filtered depth maps (B, H, W) m of the maps (B, N, 3) seen from S (B, 4, 4)."""

    def one(X, ok, T, fx, fy, cx, cy):
        Y = X @ T[:3, :3].T + T[:3, 3]
        return visible_depth_map(Y, ok, Intrinsics(fx, fy, cx, cy), height, width,
                                 kernel=kernel, threshold=threshold)[0]

    return jax.vmap(one)(points, valid, S, intr.fx, intr.fy, intr.cx, intr.cy)


def depth_inputs(maps, S, intrinsics, height: int, width: int, *, max_depth: float = MAX_DEPTH,
                 kernel: int = OCCLUSION_KERNEL, threshold: float = OCCLUSION_THRESHOLD) -> np.ndarray:
    """The network's depth inputs (B, H, W, 1) float32 (filtered depth / max_depth, method.md §4)
    of B maps (N_i, 3), given in the initial camera frame (m), seen from the poses ``S``
    (B, 4, 4) relative to it (the identity: the initial view). ``intrinsics``: (B, 4) of the
    (H, W) image. The maps are padded to one bucket per call (one compilation per bucket)."""
    points, valid = pad_rows(maps)
    intr = Intrinsics(*np.asarray(intrinsics, np.float32).T)
    depth = _project(points, valid, np.asarray(S, np.float32), intr, int(height), int(width),
                     int(kernel), float(threshold))
    return (np.asarray(depth) / np.float32(max_depth)).astype(np.float32)[..., None]


def _check(event_frames, maps, intrinsics) -> tuple[np.ndarray, np.ndarray]:
    frames = np.asarray(event_frames, np.float32)
    if frames.ndim != 4:
        raise ValueError(f"event frames must be (B, H, W, C), got shape {frames.shape}")
    if not np.all(np.isfinite(frames)) or frames.min(initial=0) < 0 or frames.max(initial=0) > 1:
        raise ValueError("event frames must be finite and normalised to [0, 1] (method.md §3)")
    intr = np.asarray(intrinsics, np.float64)
    if intr.shape != (len(frames), 4) or not np.all(np.isfinite(intr)):
        raise ValueError(f"intrinsics must be finite (B, 4) = ({len(frames)}, 4) [fx, fy, cx, cy] "
                         f"of the frames, got shape {intr.shape}")
    if len(maps) != len(frames):
        raise ValueError(f"{len(frames)} event frames but {len(maps)} maps: one map per window")
    for i, m in enumerate(maps):
        m = np.asarray(m)
        if m.ndim != 2 or m.shape[1] != 3 or not np.all(np.isfinite(m)):
            raise ValueError(f"map {i} must be finite (N, 3) points in metres, got shape {m.shape}")
    return frames, intr


def localize_batch(predict: FlowPredictor, event_frames, maps, intrinsics, *,
                   options: LocalizeOptions = LocalizeOptions(),
                   edge: EdgeAlignment = EdgeAlignment(), max_depth: float = MAX_DEPTH,
                   kernel: int = OCCLUSION_KERNEL, threshold: float = OCCLUSION_THRESHOLD,
                   active=None, extra: dict | None = None) -> Localization:
    """Localise B event windows (module docstring).

    Args:
        predict: the flow predictor (``network_predictor``); it receives a dict with ``depth``
            (B, H, W, 1), ``events`` (B, H, W, C), ``intrinsics`` (B, 4), ``S_view`` (B, 4, 4):
            the pose the depth input was projected at, relative to the initial camera (the
            identity in the first pass), and the entries of ``extra``.
        event_frames: (B, H, W, C) in [0, 1] (method.md §3), cropped like the intrinsics.
        maps: B arrays (N_i, 3), each window's map in its initial camera frame, metres.
        intrinsics: (B, 4) [fx, fy, cx, cy] of the (H, W) frames (crop-adjusted).
        options, edge: the ``[localize]`` and ``[edge_align]`` sections.
        max_depth, kernel, threshold: the depth input's scale (m) and occlusion filter (method.md
            §4); the data's settings (``data.max_depth``, ``data.occlusion_*``).
        active: (B,) bool, the windows to localise (e.g. not the padding of a last batch); the
            others are left at the identity with status "not localised".
        extra: more inputs for ``predict`` (e.g. a test's ground truth), passed through.
    Returns:
        ``Localization``.
    """
    frames, intr = _check(event_frames, maps, intrinsics)
    if not max_depth > 0:
        raise ValueError(f"max_depth = {max_depth} must be > 0 metres (data.max_depth)")
    b, h, w = frames.shape[:3]
    maps = [np.asarray(m, np.float32) for m in maps]
    active = np.ones(b, bool) if active is None else np.asarray(active, bool)
    eye = np.tile(np.eye(4), (b, 1, 1))
    depth = depth_inputs(maps, eye, intr, h, w, max_depth=max_depth, kernel=kernel,
                         threshold=threshold)
    view = depth[..., 0].reshape(b, -1).any(axis=1)
    # a window needs at least as many event pixels as PnP needs matches
    event_pixels = frames.any(axis=-1).reshape(b, -1).sum(axis=1)
    events = event_pixels >= options.pnp.min_matches
    status = ["ok" if a and v and e else "not localised" if not a else NO_MAP if not v
              else f"{NO_EVENTS} ({n} event pixels)" for a, v, e, n in zip(active, view, events,
                                                                           event_pixels)]
    todo = np.array([s == "ok" for s in status])

    inputs = {**(extra or {}), "events": frames, "intrinsics": intr.astype(np.float32)}
    flow = _predict(predict, inputs, depth, eye, b, h, w)
    S = eye.copy()
    success = np.zeros(b, bool)
    matches = np.zeros(b, np.int64)
    inliers = np.zeros(b, np.int64)
    if todo.any():
        res = stack_results(solve_pnp_batch(flow[todo], depth[todo, ..., 0].astype(np.float64)
                                            * max_depth, intr[todo], options=options.pnp))
        S[todo], success[todo] = res["poses"], res["success"]
        matches[todo], inliers[todo] = res["num_matches"], res["num_inliers"]
        for i in np.flatnonzero(todo & ~success):
            status[i] = f"{PNP_FAILED} ({matches[i]} matches, {inliers[i]} inliers)"

    refining = success.copy()
    for _ in range(options.passes - 1):  # an extension: project at the estimate, solve again
        if not refining.any():
            break
        depth_p = depth_inputs(maps, S, intr, h, w, max_depth=max_depth, kernel=kernel,
                               threshold=threshold)
        refining &= depth_p[..., 0].reshape(b, -1).any(axis=1)
        if not refining.any():
            break
        flow_p = _predict(predict, inputs, depth_p, S, b, h, w)
        res = stack_results(solve_pnp_batch(flow_p[refining], depth_p[refining, ..., 0]
                                            .astype(np.float64) * max_depth, intr[refining],
                                            options=options.pnp))
        rows = np.flatnonzero(refining)
        good = res["success"]
        S[rows[good]] = res["poses"][good] @ S[rows[good]]
        refining[rows[~good]] = False  # a failed pass keeps the estimate and stops refining it

    S_pnp = S.copy()
    edge_points = np.zeros(b, np.int64)
    if options.edge_align and success.any():
        rows = np.flatnonzero(success)
        fill = np.concatenate([rows, np.full(b - len(rows), rows[0])])  # keep the batch's shape
        S_ref, used = refine_poses(S[fill], [maps[i] for i in fill], frames[fill], intr[fill],
                                   edge, kernel=kernel, threshold=threshold)
        S[rows], edge_points[rows] = S_ref[:len(rows)], used[:len(rows)]
    return Localization(S, S_pnp, success, tuple(status), matches, inliers, edge_points, depth,
                        flow)


def _predict(predict, inputs, depth, S_view, b, h, w) -> np.ndarray:
    flow = np.asarray(predict({**inputs, "depth": depth, "S_view": S_view}), np.float32)
    if flow.shape != (b, h, w, 2):
        raise ValueError(f"the flow predictor returned shape {flow.shape}, expected ({b}, {h}, "
                         f"{w}, 2)")
    return flow


def localize(event_frame, points_init, intrinsics, model, variables, *,
             options: LocalizeOptions = LocalizeOptions(), edge: EdgeAlignment = EdgeAlignment(),
             max_depth: float = MAX_DEPTH, kernel: int = OCCLUSION_KERNEL,
             threshold: float = OCCLUSION_THRESHOLD) -> tuple[np.ndarray, dict]:
    """Pose of one event window relative to its initial pose: ``localize_batch`` for one window.

    Args:
        event_frame: (H, W, C) event representation in [0, 1].
        points_init: (N, 3) map in the initial camera frame, metres.
        intrinsics: [fx, fy, cx, cy] of the (H, W) image (crop-adjusted).
        model, variables: EventDepthRAFT (or a module with its ``apply`` contract) and its
            variables; options, edge, max_depth, kernel, threshold: as ``localize_batch``.
    Returns:
        S: (4, 4) float64, initial camera -> true camera (the identity on failure);
        info: ``success``, ``status``, ``num_matches``, ``num_inliers``, ``edge_points``,
            ``S_pnp`` (4, 4), ``depth`` (H, W, 1) and ``flow`` (H, W, 2) of the first pass.
    """
    frame = np.asarray(event_frame, np.float32)
    if frame.ndim != 3:
        raise ValueError(f"event_frame must be (H, W, C), got shape {frame.shape}")
    intr = np.asarray(intrinsics, np.float64).reshape(1, -1)
    predict = network_predictor(model, variables, options.iters, options.input_scale)
    out = localize_batch(predict, frame[None],
                         [points_init], intr, options=options, edge=edge, max_depth=max_depth,
                         kernel=kernel, threshold=threshold)
    info = {"success": bool(out.success[0]), "status": out.status[0],
            "num_matches": int(out.matches[0]), "num_inliers": int(out.inliers[0]),
            "edge_points": int(out.edge_points[0]), "S_pnp": out.S_pnp[0],
            "depth": out.depth[0], "flow": out.flow[0]}
    return out.S[0], info
