"""The implied-pose loss (training/pose_loss.py) against exact projections written here in numpy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import StandIn, synthetic_batches, tiny_config
from evloc_jax.training.pose_loss import MIN_PIXELS, R_UNIT, T_UNIT, implied_pose_error, pose_loss
from evloc_jax.training.state import create_train_state, seed_keys
from evloc_jax.training.steps import make_train_step, select_batch

H, W = 40, 50
INTRINSICS = np.array([60.0, 62.0, 24.0, 19.0])  # fx, fy, cx, cy


def rotation(omega):
    """Rodrigues: the rotation matrix of the rotation vector ``omega`` (radians)."""
    angle = np.linalg.norm(omega)
    k = omega / angle
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def scene(seed=0):
    """(depth (H, W) metres, mask (H, W)): random depths 1-6 m, about half the pixels valid."""
    rng = np.random.default_rng(seed)
    return rng.uniform(1, 6, (H, W)), rng.uniform(size=(H, W)) < 0.5


def rigid_flow(depth, t, omega):
    """Exact flow (H, W, 2) px of every pixel's point moved by X' = R(omega) X + t."""
    fx, fy, cx, cy = INTRINSICS
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    points = np.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth], -1)
    moved = points @ rotation(omega).T + t
    return np.stack([fx * moved[..., 0] / moved[..., 2] + cx - u,
                     fy * moved[..., 1] / moved[..., 2] + cy - v], -1)


def f32(x):
    return jnp.asarray(x, jnp.float32)


def test_a_small_rigid_motion_is_recovered():
    depth, mask = scene()
    t, omega = np.array([0.004, -0.002, 0.006]), np.deg2rad([0.1, -0.06, 0.08])
    xi = implied_pose_error(f32(rigid_flow(depth, t, omega)[None]), f32(1 / depth[None]),
                            jnp.asarray(mask[None]), f32(INTRINSICS[None]))
    expected = np.r_[t / T_UNIT, omega / R_UNIT]
    np.testing.assert_allclose(np.asarray(xi[0]), expected, rtol=0.03, atol=1e-3)


def test_the_loss_is_the_size_of_the_motion_and_zero_for_the_right_flow():
    depth, mask = scene(1)
    target = rigid_flow(depth, np.array([0.3, 0.1, -0.05]), np.deg2rad([2.0, -3.0, 1.0]))
    t, omega = np.array([0.003, 0.0, -0.004]), np.deg2rad([0.0, 0.05, -0.05])
    error = rigid_flow(depth, t, omega)
    preds = f32(np.stack([target + 2 * error, target + error])[:, None])  # 2 iterations, B = 1
    args = (f32(target[None]), jnp.asarray(mask[None]), f32(depth[None, ..., None] / 10.0),
            f32(INTRINSICS[None]))
    loss, size_t, size_r = pose_loss(preds, *args, max_depth=10.0, gamma=0.5)
    size = np.linalg.norm(t) / T_UNIT + np.linalg.norm(omega) / R_UNIT
    assert float(loss) == pytest.approx(0.5 * 2 * size + size, rel=0.03)
    assert float(size_t) == pytest.approx(np.linalg.norm(t), rel=0.03)
    assert float(size_r) == pytest.approx(np.rad2deg(np.linalg.norm(omega)), rel=0.03)
    exact, _, _ = pose_loss(f32(np.stack([target, target])[:, None]), *args, max_depth=10.0)
    assert float(exact) < 1e-3


def test_the_inlier_fit_ignores_gross_errors():
    depth, mask = scene(3)
    t, omega = np.array([0.003, -0.002, 0.0]), np.deg2rad([0.04, 0.0, 0.05])
    error = rigid_flow(depth, t, omega)
    gross = np.random.default_rng(3).uniform(size=(H, W)) < 0.2
    error[gross] += (40.0, -25.0)  # a fifth of the pixels far off, as RANSAC would reject them
    target = np.zeros((H, W, 2))
    args = (f32(error[None, None]), f32(target[None]), jnp.asarray(mask[None]),
            f32(depth[None, ..., None] / 10.0), f32(INTRINSICS[None]))
    size = np.linalg.norm(t) / T_UNIT + np.linalg.norm(omega) / R_UNIT
    robust = float(pose_loss(*args, max_depth=10.0, inlier_px=8.0)[0])
    plain = float(pose_loss(*args, max_depth=10.0)[0])
    assert robust == pytest.approx(size, rel=0.03)
    assert plain > 10 * size


def test_sparse_samples_do_not_count_and_nan_outside_the_mask_does_not_leak():
    depth, mask = scene(2)
    sparse = np.zeros_like(mask)
    sparse.flat[:MIN_PIXELS - 1] = True
    masks = np.stack([mask, sparse])
    target = np.where(masks[..., None], 0.0, np.nan)  # the target is undefined off the mask
    error = rigid_flow(depth, np.array([0.002, 0.001, 0.0]), np.zeros(3) + 1e-9)
    pred = np.nan_to_num(target) + error  # (B = 2, H, W, 2)
    batch = dict(target=f32(target), mask=jnp.asarray(masks),
                 depth=f32(np.stack([depth, depth])[..., None] / 10.0),
                 intrinsics=f32(np.stack([INTRINSICS] * 2)))

    def loss_of(p):
        return pose_loss(p[None], batch["target"], batch["mask"], batch["depth"],
                         batch["intrinsics"], max_depth=10.0)[0]

    loss, grad = jax.value_and_grad(loss_of)(f32(pred))
    assert np.isfinite(float(loss)) and np.isfinite(np.asarray(grad)).all()
    # only the dense sample counts: the mean over one sample is that sample's size
    assert float(loss) == pytest.approx(np.hypot(0.002, 0.001) / T_UNIT, rel=0.03)
    assert not np.asarray(grad)[1].any() and not np.asarray(grad)[0][~mask].any()


def test_train_step_adds_the_weighted_pose_loss():
    batch = synthetic_batches(1)[0]
    batch["intrinsics"] = np.tile(np.float32([20.0, 20.0, 12.0, 8.0]), (2, 1))
    metrics = {}
    for weight in (0.0, 2.0, 4.0):
        cfg = tiny_config(train={"pose_loss_weight": weight})
        keys = seed_keys(cfg.seed)
        state = create_train_state(StandIn(), cfg, keys["init"], train_rng=keys["train"])
        _, metrics[weight] = make_train_step(StandIn(), cfg)(state, select_batch(batch))
    plain, two, four = (metrics[w] for w in (0.0, 2.0, 4.0))
    assert "pose_t_m" not in plain and float(two["pose_t_m"]) > 0 and float(two["pose_r_deg"]) > 0
    assert float(two["flow_loss"]) == pytest.approx(float(plain["loss"]), rel=1e-5)
    extra = float(two["loss"]) - float(two["flow_loss"])
    assert extra > 0
    assert float(four["loss"]) - float(four["flow_loss"]) == pytest.approx(2 * extra, rel=1e-4)
    del batch["intrinsics"]
    with pytest.raises(ValueError, match="intrinsics"):
        make_train_step(StandIn(), cfg)(state, select_batch(batch))
