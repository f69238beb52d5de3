"""Pose errors of method.md §11: translation in cm and rotation angle in degrees.

``S`` is the perturbation of method.md §5 (maps initial-camera points into the true camera); the PnP
estimate ``S_est`` estimates it. Two metrics:

- ``"exact"`` (default): E = S_est^-1 @ S_true; error = (|t_E| * 100, angle(R_E) in degrees).
- ``"reference"``: the authors' release. It inverts the estimate approximately, by conjugating its
  quaternion and negating its translation, i.e. ``inv~(S_est) = [R_est^T | -t_est]`` instead of
  ``[R_est^T | -R_est^T t_est]``, and composes ``E = S_true @ inv~(S_est)`` (its err_Pose computes
  ``RT_gt^-1 @ RT_pred`` with the ground truth stored as the inverse perturbation). A perfect
  estimate then scores |t_E| = |(I - R) t| (2.74 cm mean, 2.58 cm median on the authors'
  falcon_indoor_flight_3 test set), not 0. The rotation error is the same as with "exact".
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from evloc_jax.geometry.se3 import check_se3, invert_transform, make_transform

METRICS = ("exact", "reference")


@jax.jit
def rotation_angle(R):
    """Angle in radians of rotations ``(..., 3, 3)``: atan2(|axis part|, cos part), accurate near
    0 and pi (no arccos of a clipped trace)."""
    cos = (jnp.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    vee = jnp.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                     R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    sin = jnp.linalg.norm(vee, axis=-1) / 2.0
    return jnp.arctan2(sin, jnp.clip(cos, -1.0, 1.0))


def pose_error(S_est, S_true, metric: str = "exact"):
    """Errors of estimates ``S_est (..., 4, 4)`` against ``S_true (..., 4, 4)`` (broadcasting).

    Returns (translation_cm ``(...)``, rotation_deg ``(...)``). ``metric`` is "exact" or
    "reference" (see the module docstring). Raises ValueError for a non-rigid input.
    """
    if metric not in METRICS:
        raise ValueError(f"pose_error: metric must be one of {METRICS}, got {metric!r}")
    check_se3(S_est, "pose_error: S_est")
    check_se3(S_true, "pose_error: S_true")
    return _pose_error(jnp.asarray(S_est), jnp.asarray(S_true), metric)


@partial(jax.jit, static_argnames=("metric",))
def _pose_error(S_est, S_true, metric):
    if metric == "exact":
        E = invert_transform(S_est) @ S_true
    else:
        approx_inv = make_transform(jnp.swapaxes(S_est[..., :3, :3], -1, -2), -S_est[..., :3, 3])
        E = S_true @ approx_inv
    t_cm = jnp.linalg.norm(E[..., :3, 3], axis=-1) * 100.0
    r_deg = jnp.degrees(rotation_angle(E[..., :3, :3]))
    return t_cm, r_deg
