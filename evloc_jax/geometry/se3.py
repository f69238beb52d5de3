"""Rotations and rigid transforms (method.md §0 and 5), pure jnp, broadcasting over leading axes.

Conventions: metres and radians; Euler angles are ``(rx, ry, rz)`` with ``R = Rz @ Ry @ Rx``
("Euler XYZ"); quaternions are ``(w, x, y, z)``; a transform ``T_a_b`` is a ``(..., 4, 4)`` matrix
mapping points of frame b into frame a (``X_a = R X_b + t``). A perturbation is stored as six
parameters ``(tx, ty, tz, rx, ry, rz)`` and means ``S = Trans(t) @ R(euler)``.

Value checks (``check_se3``) run only on concrete arrays: inside ``jit``/``vmap`` they are skipped.
"""

from __future__ import annotations

import csv
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

CSV_HEADER = ("id", "tx", "ty", "tz", "rx", "ry", "rz")


def is_concrete(*arrays) -> bool:
    """True when none of ``arrays`` is a JAX tracer (value checks are possible)."""
    return not any(isinstance(a, jax.core.Tracer) for a in arrays)


# ----------------------------------------------------------------------------- rotations
@jax.jit
def euler_to_matrix(euler):
    """Euler angles ``(..., 3)`` = (rx, ry, rz) in radians -> rotation ``(..., 3, 3)``, R = Rz Ry Rx."""
    euler = jnp.asarray(euler)
    cx, cy, cz = jnp.cos(euler[..., 0]), jnp.cos(euler[..., 1]), jnp.cos(euler[..., 2])
    sx, sy, sz = jnp.sin(euler[..., 0]), jnp.sin(euler[..., 1]), jnp.sin(euler[..., 2])
    rows = [
        [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
        [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
        [-sy, cy * sx, cy * cx],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


@jax.jit
def matrix_to_euler(R):
    """Rotation ``(..., 3, 3)`` -> Euler ``(..., 3)`` (rx, ry, rz), inverse of ``euler_to_matrix``.

    ry is in [-pi/2, pi/2]; rx, rz in (-pi, pi]. At gimbal lock (|ry| = pi/2) the split between rx
    and rz is not unique; the returned angles still reproduce R.
    """
    R = jnp.asarray(R)
    rx = jnp.arctan2(R[..., 2, 1], R[..., 2, 2])
    ry = jnp.arctan2(-R[..., 2, 0], jnp.sqrt(R[..., 2, 1] ** 2 + R[..., 2, 2] ** 2))
    rz = jnp.arctan2(R[..., 1, 0], R[..., 0, 0])
    return jnp.stack([rx, ry, rz], axis=-1)


@jax.jit
def quaternion_to_matrix(q):
    """Quaternion ``(..., 4)`` (w, x, y, z), any non-zero norm -> rotation ``(..., 3, 3)``."""
    q = jnp.asarray(q)
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


@jax.jit
def matrix_to_quaternion(R):
    """Rotation ``(..., 3, 3)`` -> unit quaternion ``(..., 4)`` (w, x, y, z) with w >= 0.

    Shepperd's method: of the four candidate formulas the one with the largest pivot is used
    (``jnp.where`` selection, so every branch stays finite).
    """
    R = jnp.asarray(R)
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    cands = jnp.stack(
        [
            jnp.stack([1 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                       R[..., 1, 0] - R[..., 0, 1]], -1),
            jnp.stack([R[..., 2, 1] - R[..., 1, 2], 1 + r00 - r11 - r22,
                       R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]], -1),
            jnp.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0],
                       1 - r00 + r11 - r22, R[..., 1, 2] + R[..., 2, 1]], -1),
            jnp.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0],
                       R[..., 1, 2] + R[..., 2, 1], 1 - r00 - r11 + r22], -1),
        ],
        axis=-2,
    )  # (..., 4 candidates, 4); candidate i has 4*q_i*q on row i
    pivots = jnp.stack([1 + tr, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22], -1)
    best = jnp.argmax(pivots, axis=-1)
    q = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return jnp.where(q[..., :1] < 0, -q, q)


# ----------------------------------------------------------------------------- transforms
@jax.jit
def make_transform(R, t):
    """Rotation ``(..., 3, 3)`` and translation ``(..., 3)`` (metres) -> ``(..., 4, 4)``."""
    R, t = jnp.asarray(R), jnp.asarray(t)
    batch = jnp.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    dtype = jnp.result_type(R, t)
    top = jnp.concatenate(
        [jnp.broadcast_to(R, batch + (3, 3)), jnp.broadcast_to(t, batch + (3,))[..., None]], -1
    )
    bottom = jnp.broadcast_to(jnp.array([0, 0, 0, 1], dtype), batch + (1, 4))
    return jnp.concatenate([top.astype(dtype), bottom], axis=-2)


def check_se3(T, name: str = "transform", atol: float = 1e-4) -> None:
    """Raise ValueError unless ``T`` is a ``(..., 4, 4)`` rigid transform (concrete arrays only).

    Checks: shape, finite entries, last row (0, 0, 0, 1), R^T R = I and det R = 1 within ``atol``.
    Does nothing when ``T`` is traced (inside jit/vmap).
    """
    if not is_concrete(T):
        return
    a = np.asarray(T, dtype=np.float64)
    if a.ndim < 2 or a.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (..., 4, 4), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf; pass a finite rigid transform")
    if not np.allclose(a[..., 3, :], [0.0, 0.0, 0.0, 1.0], atol=atol):
        raise ValueError(f"{name} last row must be [0, 0, 0, 1], got {a[..., 3, :].reshape(-1, 4)[0]}")
    R = a[..., :3, :3]
    ortho = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max()
    if ortho > atol:
        raise ValueError(
            f"{name} rotation part is not orthonormal (max |R^T R - I| = {ortho:.2e} > {atol}); "
            "build it with make_transform/euler_to_matrix or re-orthonormalise it"
        )
    det = np.linalg.det(R)
    if np.abs(det - 1.0).max() > atol:
        raise ValueError(f"{name} rotation has det {det.reshape(-1)[0]:.4f}, expected +1 (a reflection?)")


def invert_transform(T):
    """Exact inverse of a rigid transform ``(..., 4, 4)``: ``[R^T | -R^T t]``."""
    check_se3(T, "invert_transform: T")
    return _invert(T)


@jax.jit
def _invert(T):
    Rt = jnp.swapaxes(T[..., :3, :3], -1, -2)
    t = -jnp.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    return make_transform(Rt, t)


def compose(*Ts):
    """Matrix product ``T1 @ T2 @ ...`` of transforms ``(..., 4, 4)`` (broadcasting)."""
    out = jnp.asarray(Ts[0])
    for T in Ts[1:]:
        out = out @ jnp.asarray(T)
    return out


@jax.jit
def transform_points(T, X):
    """Apply ``T (..., 4, 4)`` to points ``X (..., N, 3)`` -> ``(..., N, 3)``: ``R X + t``."""
    T, X = jnp.asarray(T), jnp.asarray(X)
    return jnp.einsum("...ij,...nj->...ni", T[..., :3, :3], X) + T[..., None, :3, 3]


def _hat(w):
    """``w (..., 3)`` -> the skew-symmetric ``(..., 3, 3)`` with ``_hat(w) @ v = w x v``."""
    zero = jnp.zeros_like(w[..., 0])
    return jnp.stack([jnp.stack([zero, -w[..., 2], w[..., 1]], -1),
                      jnp.stack([w[..., 2], zero, -w[..., 0]], -1),
                      jnp.stack([-w[..., 1], w[..., 0], zero], -1)], -2)


@jax.jit
def se3_exp(xi):
    """Exponential map of a twist ``xi (..., 6)`` = (omega rad, nu m) -> ``(..., 4, 4)``:
    rotation by Rodrigues' formula, translation ``V nu`` with V the left Jacobian of SO(3).
    Series forms below 1e-4 rad keep it smooth (and differentiable) at zero."""
    xi = jnp.asarray(xi)
    w, nu = xi[..., :3], xi[..., 3:]
    theta2 = jnp.sum(w * w, axis=-1)[..., None, None]
    small = theta2 < 1e-8
    t2 = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(t2)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)  # sin(t) / t
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / t2)  # (1 - cos t) / t^2
    c = jnp.where(small, 1.0 / 6.0 - theta2 / 120.0, (theta - jnp.sin(theta)) / (t2 * theta))
    K = _hat(w)
    eye = jnp.eye(3, dtype=xi.dtype)
    KK = K @ K
    R = eye + a * K + b * KK
    V = eye + b * K + c * KK
    return make_transform(R, jnp.einsum("...ij,...j->...i", V, nu))


@jax.jit
def se3_log(T):
    """Logarithm of a rigid transform ``T (..., 4, 4)`` -> twist ``(..., 6)`` = (omega rad, nu m),
    the inverse of ``se3_exp`` for rotation angles below pi: omega from the rotation's angle and
    axis (``atan2`` of the sine and cosine parts, so it stays accurate at small angles), nu =
    V^-1 t. Series forms below 1e-4 rad, as in ``se3_exp``. At exactly pi the axis is not defined
    by R - R^T and the result is not the inverse (a rotation of 180 degrees between two poses of
    a trajectory is not a motion to predict from)."""
    T = jnp.asarray(T)
    R, t = T[..., :3, :3], T[..., :3, 3]
    vee = jnp.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                     R[..., 1, 0] - R[..., 0, 1]], -1)  # 2 sin(theta) * axis
    s = 0.5 * jnp.linalg.norm(vee, axis=-1)
    c = 0.5 * (jnp.trace(R, axis1=-2, axis2=-1) - 1.0)
    theta = jnp.arctan2(s, c)
    small = theta < 1e-4
    safe = jnp.where(small, 1.0, theta)
    # theta / (2 sin theta), with its series near 0
    k = jnp.where(small, 0.5 + theta ** 2 / 12.0, safe / (2.0 * jnp.where(small, 1.0, jnp.sin(safe))))
    w = k[..., None] * vee
    K = _hat(w)
    # V^-1 = I - K / 2 + (1 / theta^2 - (1 + cos theta) / (2 theta sin theta)) K^2
    d = jnp.where(small, 1.0 / 12.0 + theta ** 2 / 720.0,
                  1.0 / safe ** 2 - (1.0 + jnp.cos(safe)) / (2.0 * safe * jnp.where(small, 1.0, jnp.sin(safe))))
    eye = jnp.eye(3, dtype=T.dtype)
    V_inv = eye - 0.5 * K + d[..., None, None] * (K @ K)
    return jnp.concatenate([w, jnp.einsum("...ij,...j->...i", V_inv, t)], axis=-1)


@jax.jit
def params_to_transform(params):
    """``(..., 6)`` = (tx, ty, tz, rx, ry, rz) -> ``(..., 4, 4)``, ``S = Trans(t) @ R(euler)``."""
    params = jnp.asarray(params)
    return make_transform(euler_to_matrix(params[..., 3:6]), params[..., 0:3])


@jax.jit
def transform_to_params(T):
    """``(..., 4, 4)`` -> ``(..., 6)`` (tx, ty, tz, rx, ry, rz); inverse of ``params_to_transform``."""
    T = jnp.asarray(T)
    return jnp.concatenate([T[..., :3, 3], matrix_to_euler(T[..., :3, :3])], axis=-1)


# ----------------------------------------------------------------------------- perturbations
def sample_perturbation(key, max_rot: float, max_trans: float, max_z: float = 0.1):
    """Random initial-pose perturbation S ``(4, 4)`` float32 (method.md §5).

    rx, ry, rz ~ U(-max_rot, max_rot) (radians), tx, ty ~ U(-max_trans, max_trans) and
    tz ~ U(-min(max_trans, max_z), +) (metres); S = Trans(t) @ Rz Ry Rx. The initial camera sees
    ``S^-1 @ X_true``. Vmap over keys for a batch.
    """
    if is_concrete(max_rot, max_trans, max_z):
        for nm, v in (("max_rot", max_rot), ("max_trans", max_trans), ("max_z", max_z)):
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"sample_perturbation: {nm} must be finite and >= 0, got {v}")
    max_tz = jnp.minimum(max_trans, max_z)
    lo = jnp.array([-max_trans, -max_trans, -max_tz, -max_rot, -max_rot, -max_rot], jnp.float32)
    params = jax.random.uniform(key, (6,), jnp.float32, minval=lo, maxval=-lo)
    return params_to_transform(params)


def read_perturbations(path) -> np.ndarray:
    """Read a perturbation CSV (header ``id,tx,ty,tz,rx,ry,rz``; metres, radians).

    Returns ``(N, 6)`` float64 [tx, ty, tz, rx, ry, rz], rows in id order. The ids must be
    0..N-1 (each once).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"perturbation file {path} does not exist")
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    if not rows or tuple(c.strip() for c in rows[0]) != CSV_HEADER:
        got = rows[0] if rows else "an empty file"
        raise ValueError(f"{path}: header must be {','.join(CSV_HEADER)}, got {got}")
    body = [r for r in rows[1:] if r]
    try:
        data = np.array([[float(c) for c in r] for r in body], dtype=np.float64).reshape(-1, 7)
    except ValueError as e:  # a wrong column count or a non-number
        raise ValueError(f"{path}: every row needs 7 numbers (id,tx,ty,tz,rx,ry,rz): {e}") from None
    ids = data[:, 0]
    if not np.array_equal(np.sort(ids), np.arange(len(ids))):
        raise ValueError(f"{path}: ids must be 0..{len(ids) - 1}, each once")
    params = data[np.argsort(ids, kind="stable"), 1:]
    if not np.all(np.isfinite(params)):
        raise ValueError(f"{path}: contains NaN or inf values")
    return params
