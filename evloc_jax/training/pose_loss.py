"""A loss on the pose that the flow implies (an extension, not in the paper or the release).

The flow loss of method.md §9 weighs every pixel's end-point error alike, but PnP does not: an error
that looks like a rigid motion (a uniform shift, or a shift that grows with inverse depth) moves
the pose, and on a narrow view a shortfall of inverse-depth parallax reads as rotation
(docs/results.md). This loss measures the pose error a flow error causes, to
first order: a small camera motion xi = (t, omega) moves the pixel of a point at depth Z by

    du = fx (tx / Z - x tz / Z - x y wx + (1 + x^2) wy - y wz)
    dv = fy (ty / Z - y tz / Z - (1 + y^2) wx + x y wy + x wz)

(x, y normalised coordinates; the point moves as X' = X + omega x X + t). The weighted
least-squares fit of xi to the flow error over the supervised pixels,

    d_xi = (J^T J + ridge I)^-1 J^T (pred - target),

is what a least-squares pose solver would get wrong, and the loss is its size with translation in
units of ``T_UNIT`` metres and rotation in units of ``R_UNIT`` radians. It is linear in the flow
error, so it is 0 exactly when the flow is right where it is supervised.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

T_UNIT = 0.1  # metres: one unit of the loss
R_UNIT = float(np.deg2rad(1.0))  # radians: one unit of the loss
MIN_PIXELS = 50  # pixels in the fit a sample needs to be counted
RIDGE = 1.0  # px^2 added to the diagonal of J^T J (parameters in the units above)


def motion_jacobian(inv_depth, intrinsics):
    """Pixel motion per unit of camera motion, in the units of the loss.

    inv_depth: (B, H, W) 1/metres (0 where there is no point); intrinsics: (B, 4) fx, fy, cx, cy
    of the image, pixels. Returns (B, H, W, 2, 6): rows du, dv in pixels; columns tx, ty, tz per
    ``T_UNIT`` metres and wx, wy, wz per ``R_UNIT`` radians.
    """
    _, height, width = inv_depth.shape
    fx, fy, cx, cy = (intrinsics[:, k, None, None] for k in range(4))
    v, u = jnp.meshgrid(jnp.arange(height, dtype=jnp.float32), jnp.arange(width, dtype=jnp.float32),
                        indexing="ij")
    x, y = (u[None] - cx) / fx, (v[None] - cy) / fy
    q, zero = inv_depth, jnp.zeros_like(inv_depth)
    t, r = T_UNIT, R_UNIT
    du = fx[..., None] * jnp.stack([t * q, zero, -t * x * q, -r * x * y, r * (1 + x * x), -r * y], -1)
    dv = fy[..., None] * jnp.stack([zero, t * q, -t * y * q, -r * (1 + y * y), r * x * y, r * x], -1)
    return jnp.stack([du, dv], -2)


def implied_pose_error(flow_error, inv_depth, mask, intrinsics):
    """First-order pose error of a flow error (least squares over the masked pixels).

    flow_error: (..., B, H, W, 2) pixels (leading axes, e.g. iterations, share the geometry);
    inv_depth: (B, H, W) 1/m; mask: (B, H, W) bool, or (..., B, H, W) (one per leading index);
    intrinsics: (B, 4).
    Returns (..., B, 6): tx, ty, tz in ``T_UNIT`` metres, wx, wy, wz in ``R_UNIT`` radians.
    """
    mask = jnp.broadcast_to(mask, flow_error.shape[:-1])
    w = mask.astype(jnp.float32)
    # off the mask the weight is 0, but 0 * inf is NaN: inverse depths there must be finite
    jac = motion_jacobian(jnp.nan_to_num(inv_depth, nan=0.0, posinf=0.0, neginf=0.0), intrinsics)
    normal = jnp.einsum("...bhw,bhwki,bhwkj->...bij", w, jac, jac) + RIDGE * jnp.eye(6)
    err = jnp.where(mask[..., None], flow_error, 0.0)  # NaN outside the mask must not leak
    rhs = jnp.einsum("...bhw,bhwki,...bhwk->...bi", w, jac, err)
    return jnp.linalg.solve(normal, rhs[..., None])[..., 0]


def pose_loss(flow_preds, target, mask, depth, intrinsics, *, max_depth: float,
              gamma: float = 0.8, inlier_px: float = 0.0):
    """The gamma-weighted (like ``sequence_loss``) size of the implied pose error.

    flow_preds: (iters, B, H, W, 2) px; target: (B, H, W, 2) px; mask: (B, H, W) bool;
    depth: (B, H, W, 1) depth input = metres / ``max_depth`` (0: no point); intrinsics: (B, 4).
    ``inlier_px`` > 0: each iteration's fit keeps only the pixels whose end-point error is below
    it (chosen without a gradient), as RANSAC keeps the correspondences within its threshold;
    0: all supervised pixels.
    Per sample and iteration |d_t| + |d_omega| (Euclidean, in the units above); the mean over
    samples with >= ``MIN_PIXELS`` pixels in the fit. Returns (loss, last iteration's mean
    |d_t| in metres, mean |d_omega| in degrees).
    """
    d = depth[..., 0] * max_depth
    mask = mask & (d > 0)
    inv_depth = jnp.where(mask, 1.0 / jnp.maximum(d, 1e-3), 0.0)
    error = flow_preds - target[None]
    fit = jnp.broadcast_to(mask, error.shape[:-1])  # (iters, B, H, W)
    if inlier_px > 0.0:
        size = jnp.sqrt(jnp.sum(jnp.where(mask[..., None], error, 0.0) ** 2, -1))
        fit = fit & (jax.lax.stop_gradient(size) < inlier_px)
    xi = implied_pose_error(error, inv_depth, fit, intrinsics)
    size_t = jnp.sqrt(jnp.sum(xi[..., :3] ** 2, -1) + 1e-8)  # (iters, B)
    size_r = jnp.sqrt(jnp.sum(xi[..., 3:] ** 2, -1) + 1e-8)
    counted = (jnp.sum(fit, axis=(2, 3)) >= MIN_PIXELS).astype(jnp.float32)  # (iters, B)
    n = jnp.maximum(jnp.sum(counted, -1), 1.0)  # (iters,)
    n_iter = flow_preds.shape[0]
    weights = gamma ** jnp.arange(n_iter - 1, -1, -1, dtype=jnp.float32)
    per_iter = jnp.sum((size_t + size_r) * counted, -1) / n
    loss = jnp.sum(weights * per_iter)
    last_t = jnp.sum(size_t[-1] * counted[-1]) / n[-1] * T_UNIT
    last_r = jnp.sum(size_r[-1] * counted[-1]) / n[-1] * float(np.rad2deg(R_UNIT))
    return loss, last_t, last_r
