"""The motion model of the tracker: a robust fit of a smooth motion to the last estimates
(docs/tracking.md).

Poses are ``T_map_cam`` (4, 4) float64, camera -> map (docs/method.md §0). The model is a pose
``T`` at a reference time ``t_ref`` and a polynomial body-frame twist,

    M(t) = T exp(tau xi + tau^2 / 2 alpha),   tau = t - t_ref        (geometry.se3.se3_exp)

of order 0 (constant pose: ``xi = alpha = 0``), 1 (constant velocity: a screw, ``alpha = 0``) or
2 (constant acceleration). It is fitted to the estimates ``P_i`` at times ``t_i`` by robust least
squares on their residual twists ``r_i = log(M(t_i)^-1 P_i)`` (``geometry.se3.se3_log``):
iteratively reweighted least squares, each step solving ``r_i ~ a + tau_i b + tau_i^2 / 2 c``
per component, with weights ``w_i`` from the residual's size ``rho_i = |(r_rot / scale_rad,
r_trans / scale_m)|``, and moving ``T <- T exp(a)``, ``xi <- xi + b``, ``alpha <- alpha + c``
(a Gauss-Newton step that takes the residual's Jacobian as the identity: the fixed point is the
exact fit of a screw, since the residuals vanish there).

- ``huber``: ``w = min(1, 1 / rho)``: an estimate more than one scale off pulls with a constant
  force, not with its distance;
- ``tukey``: ``w = (1 - rho^2)^2`` below one scale, 0 beyond: an estimate farther off than the
  scale has no say at all (started from Huber's fit, which any start reaches).

A fit of N estimates averages their noise: an estimate's own error enters the fit's pose with a
weight of about 1/N (order 0) to 4/N (the newest, order 1), and an estimate far from the others
is an outlier of the fit, not a new pose.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from evloc_jax.geometry.se3 import se3_exp, se3_log
from evloc_jax.tracking.config import LOSSES


def _inv(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, np.float64)
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def _bucketed(fn, x: np.ndarray, fill: np.ndarray) -> np.ndarray:
    """``fn`` (a jitted map over a leading axis) of ``x`` (N, ...) padded with ``fill`` to a
    power of two of at least 8 rows, so that a fit of any length compiles a few times only."""
    x = np.asarray(x, np.float32)
    if x.ndim == fill.ndim:
        return np.asarray(fn(x), np.float64)
    n = len(x)
    size = max(8, 1 << max(0, n - 1).bit_length())
    padded = np.broadcast_to(fill.astype(np.float32), (size, *fill.shape)).copy()
    padded[:n] = x
    return np.asarray(fn(padded), np.float64)[:n]


def _exp(xi: np.ndarray) -> np.ndarray:
    return _bucketed(se3_exp, xi, np.zeros(6))


def _log(T: np.ndarray) -> np.ndarray:
    return _bucketed(se3_log, T, np.eye(4))


def relative(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """``T_a^-1 T_b``: pose b seen from pose a (float64)."""
    return _inv(T_a) @ np.asarray(T_b, np.float64)


class Fit(NamedTuple):
    """The fitted motion: ``T`` (4, 4) at ``t_ref`` (s), the twist ``xi`` (6,) = (omega rad/s,
    nu m/s) and ``alpha`` (6,) (rad/s^2, m/s^2) at it, the order used, and the final robust
    weight of each estimate (N,) in [0, 1]."""

    t_ref: float
    T: np.ndarray
    xi: np.ndarray
    alpha: np.ndarray
    order: int
    weights: np.ndarray

    def pose(self, t_s: float) -> np.ndarray:
        """The model's pose ``M(t_s)`` (4, 4) (module docstring)."""
        tau = float(t_s) - self.t_ref
        step = tau * self.xi + 0.5 * tau * tau * self.alpha
        return self.T.copy() if not np.any(step) else self.T @ _exp(step)


def still(t_s: float, T: np.ndarray) -> Fit:
    """A fit of one pose: constant position at ``T``."""
    return Fit(float(t_s), np.asarray(T, np.float64).copy(), np.zeros(6), np.zeros(6), 0, np.ones(1))


def robust_weights(rho: np.ndarray, loss: str) -> np.ndarray:
    """The weight (N,) of residuals of size ``rho`` (N,) in scales (module docstring)."""
    rho = np.asarray(rho, np.float64)
    if loss == "huber":
        return np.minimum(1.0, 1.0 / np.maximum(rho, 1e-12))
    if loss == "tukey":
        return np.where(rho < 1.0, (1.0 - np.minimum(rho, 1.0) ** 2) ** 2, 0.0)
    raise ValueError(f"robust_weights: unknown loss {loss!r}; choose from {', '.join(LOSSES)}")


def fit(times_s, poses, t_ref: float, *, order: int, scale_m: float, scale_deg: float,
        loss: str, start: Fit | None = None, iterations: int = 10) -> Fit:
    """The robust fit (module docstring) of the estimates ``poses`` (N, 4, 4) at ``times_s``
    (N,), its pose at ``t_ref``. ``start``: the model the iterations start from (its pose at
    ``t_ref``, its velocity; default: the newest estimate, still). ``order`` is lowered to what
    the estimates can carry (distinct times - 1). The iterations are Huber's first (convex), then,
    for ``tukey``, Tukey's from there; ``iterations`` of each at most."""
    times = np.asarray(times_s, np.float64).reshape(-1)
    P = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    if len(times) != len(P) or len(times) == 0:
        raise ValueError(f"fit: need as many times as poses, at least one; got {len(times)} times "
                         f"and {len(P)} poses")
    if order not in (0, 1, 2):
        raise ValueError(f"fit: order {order} must be 0, 1 or 2")
    if not (scale_m > 0 and scale_deg > 0):
        raise ValueError(f"fit: the scales ({scale_m} m, {scale_deg} deg) must be > 0")
    order = min(order, len(np.unique(times)) - 1)
    tau = times - float(t_ref)
    if start is None:
        k = int(np.argmax(times))
        T = P[k].copy()
        xi, alpha = np.zeros(6), np.zeros(6)
    else:
        T, xi, alpha = start.pose(t_ref), start.xi.copy(), start.alpha.copy()
        if order < 2:
            alpha = np.zeros(6)
        if order < 1:
            xi = np.zeros(6)
    design = np.stack([np.ones_like(tau), tau, 0.5 * tau * tau], 1)[:, :order + 1]  # (N, order+1)
    scale = np.array([np.radians(scale_deg)] * 3 + [scale_m] * 3)

    def weights_at(T, xi, alpha, kind):
        model = T[None] @ _exp(tau[:, None] * xi + 0.5 * (tau * tau)[:, None] * alpha)
        r = _log(relative(model, P))  # (N, 6) residual twists
        return r, robust_weights(np.linalg.norm(r / scale, axis=1), kind)

    # Huber's iterations first (convex: any start), then the loss's own from there
    for kind in ("huber",) if loss == "huber" else ("huber", loss):
        for _ in range(iterations):
            r, weights = weights_at(T, xi, alpha, kind)
            if weights.sum() <= 1e-9:
                break
            A = design * weights[:, None]
            normal = design.T @ A
            if np.linalg.matrix_rank(normal) < order + 1:
                break
            coef = np.linalg.solve(normal, A.T @ r)  # (order+1, 6)
            T = T @ _exp(coef[0])
            if order >= 1:
                xi = xi + coef[1]
            if order >= 2:
                alpha = alpha + coef[2]
            if np.max(np.abs(coef / scale)) < 1e-6:
                break
    _, weights = weights_at(T, xi, alpha, loss)
    return Fit(float(t_ref), T, xi, alpha, order, weights)


def rotation_deg(R: np.ndarray) -> float:
    """The angle of a rotation (3, 3), degrees."""
    c = (np.trace(np.asarray(R, np.float64)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
