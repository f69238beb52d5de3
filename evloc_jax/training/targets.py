"""Flow targets of a training step, with and without the OAM (method.md §6, 8).

Without the OAM (or when the model returns no auxiliary transform) the target is the batch's
``flow``/``mask``. With the OAM, iteration i's target is recomputed with the true pose replaced by
``S_gt @ T_au[i]`` (T_au = params_to_transform(aux[i]), aux = [tx,ty,tz,rx,ry,rz] metres/radians):
the initial camera is unchanged (X_init = S_gt^-1 X_true), the corrected true camera sees
X_new = S_gt T_au S_gt^-1 X_true.

``oam_gradient = "stop"`` (release): the aux reaches the target through integer projection and a
stop-gradient, so the OAM head gets no gradient. ``"through"``: float projection
(``target_flow_float``), so the loss trains the head.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

OAM_KEYS = ("points", "valid", "perturbation", "intrinsics")


def oam_targets(aux, batch: dict, *, mode: str, kernel: int, threshold: float,
                max_flow: float = 400.0):
    """Per-iteration targets from the auxiliary transforms.

    aux: (iters, B, 6); batch: points (B,N,3) true-camera frame metres, valid (B,N) bool,
    perturbation (B,4,4) S_gt, intrinsics (B,4) fx,fy,cx,cy of the (cropped) image, flow (B,H,W,2).
    Returns (flow (iters,B,H,W,2) px, mask (iters,B,H,W) bool).
    """
    from evloc_jax.geometry import flow_target, se3  # noqa: PLC0415 (lazy: geometry may be absent)
    from evloc_jax.geometry.camera import Intrinsics  # noqa: PLC0415

    missing = [k for k in OAM_KEYS if k not in batch]
    if missing:
        raise ValueError(
            f"the OAM needs batch keys {', '.join(OAM_KEYS)} to recompute the target flow; "
            f"missing: {', '.join(missing)} (set model.oam = false or provide them)"
        )
    if mode not in ("stop", "through"):
        raise ValueError(f"train.oam_gradient = {mode!r}; use 'stop' or 'through'")
    height, width = batch["flow"].shape[1:3]
    if mode == "stop":
        aux = jax.lax.stop_gradient(aux)
    fn = flow_target.target_flow if mode == "stop" else flow_target.target_flow_float

    S = batch["perturbation"]  # (B,4,4)
    S_new = S[None] @ se3.params_to_transform(aux)  # (iters,B,4,4) corrected S_gt @ T_au
    to_new = S_new @ se3.invert_transform(S)[None]  # X_true -> X_new
    points = jnp.broadcast_to(batch["points"], S_new.shape[:2] + batch["points"].shape[1:])
    points_new = se3.transform_points(to_new, points)

    # samples without a view (data: view_ok False) carry zero intrinsics and no valid point
    intrinsics = batch["intrinsics"]
    intrinsics = jnp.where(intrinsics[:, :1] > 0, intrinsics, jnp.array([1.0, 1.0, 0.0, 0.0]))

    def one(points, valid, s, intr):
        out = fn(points, valid, s, Intrinsics.from_array(intr), height, width,
                 kernel=kernel, threshold=threshold, max_flow=max_flow)
        return out.flow, out.mask

    per_batch = jax.vmap(one, in_axes=(0, 0, 0, 0))
    per_iter = jax.vmap(per_batch, in_axes=(0, None, 0, None))
    flow, mask = per_iter(points_new, batch["valid"], S_new, intrinsics)
    if mode == "stop":
        flow = jax.lax.stop_gradient(flow)
    return flow, mask


def step_targets(out, batch: dict, cfg):
    """The (target, mask) a train step's loss compares ``out.flow_up`` with."""
    aux = getattr(out, "aux", None)
    if not cfg.model.oam or aux is None:
        return batch["flow"], batch["mask"]
    return oam_targets(aux, batch, mode=cfg.train.oam_gradient, kernel=cfg.data.occlusion_kernel,
                       threshold=cfg.data.occlusion_threshold)
