"""Trajectory metrics as the field computes them (docs/tracking.md), on poses ``T_map_cam``
matched one to one (the same timestamps).

- ATE, the absolute trajectory error, *without alignment*: the map frame is known (the tracker
  localises in it), so no rigid or similarity alignment is fitted before comparing. Per pose,
  ``E_i = Q_i^-1 P_i`` (Q: ground truth, P: estimate); the translation error is ``|t(E_i)|`` =
  the distance between the camera positions, the rotation error the angle of ``R(E_i)``. This
  is evo's APE (``evo_ape tum gt est`` without ``-a``, ``--pose_relation trans_part`` and
  ``angle_deg``).
- RPE, the relative pose error over a fixed number of frames ``delta`` (the benchmark: 1 s, 20
  frames at 20 poses/s): for the pairs (i, i + delta), ``E_i = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)``,
  its translation norm and rotation angle; ``all_pairs`` uses every i (evo's ``--all_pairs``),
  else i = 0, delta, 2 delta, ... (evo's default).
Each error set is summarised as rmse, mean, median, max (metres and degrees).
"""

from __future__ import annotations

import numpy as np


def _check(Q, P) -> tuple[np.ndarray, np.ndarray]:
    Q, P = np.asarray(Q, np.float64), np.asarray(P, np.float64)
    if Q.shape != P.shape or Q.ndim != 3 or Q.shape[1:] != (4, 4):
        raise ValueError(f"need two trajectories of the same N poses (N, 4, 4), got {Q.shape} and "
                         f"{P.shape}")
    return Q, P


def _inv(T):
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = R
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def _angles_deg(R) -> np.ndarray:
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def summarize(values) -> dict:
    v = np.asarray(values, np.float64)
    if len(v) == 0:
        return {"rmse": None, "mean": None, "median": None, "max": None, "n": 0}
    return {"rmse": float(np.sqrt(np.mean(v ** 2))), "mean": float(np.mean(v)),
            "median": float(np.median(v)), "max": float(np.max(v)), "n": int(len(v))}


def pose_errors(Q, P) -> tuple[np.ndarray, np.ndarray]:
    """Per-pose (translation m, rotation deg) of ``E_i = Q_i^-1 P_i``."""
    Q, P = _check(Q, P)
    E = _inv(Q) @ P
    return np.linalg.norm(E[:, :3, 3], axis=1), _angles_deg(E[:, :3, :3])


def ate(Q, P) -> dict:
    """{"trans_m": stats, "rot_deg": stats}: the absolute trajectory error without alignment."""
    t, r = pose_errors(Q, P)
    return {"trans_m": summarize(t), "rot_deg": summarize(r), "alignment": "none"}


def pairs(n: int, delta: int, all_pairs: bool = True) -> list[tuple[int, int]]:
    if delta < 1:
        raise ValueError(f"RPE delta = {delta} must be >= 1 frame")
    starts = range(n) if all_pairs else range(0, n, delta)
    return [(i, i + delta) for i in starts if i + delta < n]


def rpe(Q, P, delta: int, all_pairs: bool = True) -> dict:
    """{"trans_m", "rot_deg": stats, "delta_frames", "pairs"}: the relative pose error."""
    Q, P = _check(Q, P)
    ij = pairs(len(Q), int(delta), all_pairs)
    if not ij:
        return {"trans_m": summarize([]), "rot_deg": summarize([]), "delta_frames": int(delta),
                "pairs": 0}
    i, j = np.array(ij).T
    E = _inv(_inv(Q[i]) @ Q[j]) @ (_inv(P[i]) @ P[j])
    return {"trans_m": summarize(np.linalg.norm(E[:, :3, 3], axis=1)),
            "rot_deg": summarize(_angles_deg(E[:, :3, :3])), "delta_frames": int(delta),
            "pairs": len(ij), "all_pairs": bool(all_pairs)}
