"""Localise one event window: network flow on the device, PnP on the host (method.md §8, 10).

``localize`` runs the event-depth RAFT on one (event frame, depth input) pair, takes the flow of
the last iteration, turns the depth input back into metres and solves PnP. The pose it returns
estimates S (method.md §5): it maps initial-camera points into the true camera, so the corrected camera
pose is ``T_world_init @ inv(S)`` for an initial pose ``T_world_init`` (camera to world).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from evloc_jax.pose.pnp import PnPOptions, solve_pnp


@functools.partial(jax.jit, static_argnames=("model", "iters"))
def _last_flow_jit(model, variables, depth, events, iters):
    return model.apply(variables, depth, events, iters=iters, train=False).flow_up[-1]


def predict_flow(model, variables, depth_input, event_frame, *, iters: int = 24) -> np.ndarray:
    """Flow of the last RAFT iteration for a batch, as numpy.

    Args:
        model, variables: a Flax module whose ``apply(variables, depth (B,H,W,1), events (B,H,W,C),
            iters=, train=False)`` returns an object with ``flow_up`` (iters, B, H, W, 2).
        depth_input: (B, H, W, 1) in [0, 1]; event_frame: (B, H, W, C) in [0, 1].
    Returns:
        (B, H, W, 2) float32 pixels [du, dv], depth image towards event image.
    The forward pass is jitted once per (model, iters, shapes); a module that cannot be hashed
    runs eagerly.
    """
    depth_input = jnp.asarray(depth_input, jnp.float32)
    event_frame = jnp.asarray(event_frame, jnp.float32)
    try:
        hash(model)
    except TypeError:
        flow = model.apply(variables, depth_input, event_frame, iters=iters, train=False).flow_up[-1]
    else:
        flow = _last_flow_jit(model, variables, depth_input, event_frame, iters)
    flow = np.asarray(flow)
    expected = depth_input.shape[:3] + (2,)
    if flow.shape != expected:
        raise ValueError(f"model flow_up[-1] has shape {flow.shape}, expected {expected} (B, H, W, 2)")
    return flow


@functools.partial(jax.jit, static_argnames=("model", "iters"))
def _flow_confidence_jit(model, variables, depth, events, iters):
    out = model.apply(variables, depth, events, iters=iters, train=False)
    return out.flow_up[-1], out.confidence


def predict_flow_confidence(model, variables, depth_input, event_frame, *,
                            iters: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """``predict_flow`` and the confidence head's logits: ((B, H, W, 2) px, (B, H, W)).

    The model must have the head (``RAFTConfig.confidence``); jitted once per (model, iters,
    shapes)."""
    if not getattr(getattr(model, "config", None), "confidence", False):
        raise ValueError("the model has no confidence head: load weights trained with "
                         "model.confidence = true, or keep eval.confident_share = 1")
    flow, confidence = _flow_confidence_jit(model, variables, jnp.asarray(depth_input, jnp.float32),
                                            jnp.asarray(event_frame, jnp.float32), iters)
    return np.asarray(flow), np.asarray(confidence)


def predict_flow_keep(model, variables, depth_input, event_frame, *, iters: int = 24,
                      confident_share: float = 1.0) -> tuple[np.ndarray, np.ndarray | None]:
    """The flow (B, H, W, 2) px and the depth pixels PnP may use: None (all of them, method.md §10)
    when ``confident_share`` is 1, else (B, H, W) bool, that share of each sample's depth pixels
    that the confidence head trusts most (``models.confidence.top_share``)."""
    if confident_share == 1.0:
        return predict_flow(model, variables, depth_input, event_frame, iters=iters), None
    from evloc_jax.models.confidence import top_share

    flow, confidence = predict_flow_confidence(model, variables, depth_input, event_frame, iters=iters)
    return flow, top_share(confidence, np.asarray(depth_input)[..., 0] > 0, confident_share)


def _check_inputs(event_frame: np.ndarray, depth_input: np.ndarray) -> np.ndarray:
    if event_frame.ndim != 3:
        raise ValueError(f"event_frame must be (H, W, C), got shape {event_frame.shape}")
    if depth_input.ndim == 3 and depth_input.shape[-1] == 1:
        depth_input = depth_input[..., 0]
    if depth_input.shape != event_frame.shape[:2]:
        raise ValueError(
            f"depth_input must be (H, W, 1) or (H, W) with (H, W) = {event_frame.shape[:2]} of the event "
            f"frame, got shape {depth_input.shape}"
        )
    if not np.all(np.isfinite(event_frame)) or event_frame.min() < 0 or event_frame.max() > 1:
        raise ValueError("event_frame must be finite and normalised to [0, 1] (method.md §3: clip at 0, divide by max)")
    if not np.all(np.isfinite(depth_input)) or depth_input.min() < 0:
        raise ValueError("depth_input must be finite and >= 0 (depth in metres / max_depth, 0 = empty)")
    return depth_input


def localize(event_frame, depth_input, intrinsics, model, variables, *, iters: int = 24,
             max_depth: float = 10.0, pnp_options: PnPOptions = PnPOptions(),
             confident_share: float = 1.0) -> tuple[np.ndarray, dict]:
    """Pose of one event window relative to its initial pose.

    Args:
        event_frame: (H, W, C) event representation in [0, 1].
        depth_input: (H, W, 1) or (H, W) initial-pose depth map divided by ``max_depth``, 0 = empty.
        intrinsics: crop-adjusted [fx, fy, cx, cy] of the (H, W) image (or an ``Intrinsics``).
        model, variables: EventDepthRAFT (or any module with its ``apply`` contract) and its variables.
        iters: RAFT iterations (24 at test, method.md §8); max_depth: metres the depth input was divided by.
        pnp_options: PoseLib options (method.md §10 defaults).
        confident_share: 1 = PnP on every depth pixel (method.md §10); < 1 (a model with the confidence
            head, ``eval.confident_share``): on that share of them, the most confident.
    Returns:
        pose: (4, 4) float64 estimate of S (initial camera -> true camera); the identity on failure.
        info: dict with ``success`` (bool; False = outlier), ``num_matches``, ``num_inliers`` (int)
            and ``flow`` ((H, W, 2) float32 pixels, the last iteration).
    """
    if not max_depth > 0:
        raise ValueError(f"max_depth must be > 0 metres, got {max_depth}")
    event_frame = np.asarray(event_frame, np.float32)
    depth_input = _check_inputs(event_frame, np.asarray(depth_input, np.float32))
    flow, keep = predict_flow_keep(model, variables, depth_input[None, ..., None], event_frame[None],
                                   iters=iters, confident_share=confident_share)
    flow = flow[0]
    depth_m = depth_input.astype(np.float64) * max_depth
    if keep is not None:
        depth_m = np.where(keep[0], depth_m, 0.0)
    result = solve_pnp(flow, depth_m, intrinsics, options=pnp_options)
    info = {
        "success": bool(result.success),
        "num_matches": int(result.num_matches),
        "num_inliers": int(result.num_inliers),
        "flow": flow,
    }
    return result.pose, info
