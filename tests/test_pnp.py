"""Tests of evloc_jax.pose.pnp: correspondences from flow and the PoseLib solve (method.md §10).

Synthetic samples are built here with plain numpy (method.md §4-6 without the occlusion filter:
random points need none): project with the initial and the true pose, z-buffer both, keep the
points that win in both, flow = uv_true_int - uv_init_int at the initial-pose pixel.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax.numpy as jnp
import numpy as np
import poselib
import pytest

from evloc_jax.pose import pnp
from evloc_jax.pose.localize import localize
from evloc_jax.pose.pnp import PnPOptions

H, W = 600, 960
INTR = np.array([500.0, 500.0, 480.0, 300.0])


# ---------------------------------------------------------------- plain-numpy references
def euler_rzryrx(rx, ry, rz):
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def sample_perturbation(rng, max_rot=np.deg2rad(5.0), max_t=0.5, max_z=0.1):
    """S = Trans(t) @ Rz Ry Rx (method.md §5)."""
    rx, ry, rz = rng.uniform(-max_rot, max_rot, 3)
    t = np.array([rng.uniform(-max_t, max_t), rng.uniform(-max_t, max_t), rng.uniform(-max_z, max_z)])
    S = np.eye(4)
    S[:3, :3] = euler_rzryrx(rx, ry, rz)
    S[:3, 3] = t
    return S


def zbuffer(X, intr, height, width):
    """Integer pixels (method.md §4) and a bool 'wins its pixel' per point; -1 pixels for invisible."""
    fx, fy, cx, cy = intr
    z = X[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = fx * X[:, 0] / z + cx
        v = fy * X[:, 1] / z + cy
    vis = (z > 0) & (u >= 0.1) & (u < width) & (v >= 0.1) & (v < height)
    ui = np.where(vis, u, -1).astype(np.int64)
    vi = np.where(vis, v, -1).astype(np.int64)
    key = np.where(vis, vi * width + ui, -1)
    idx = np.flatnonzero(vis)
    order = idx[np.lexsort((z[idx], key[idx]))]
    _, first = np.unique(key[order], return_index=True)
    wins = np.zeros(len(X), bool)
    wins[order[first]] = True
    return ui, vi, wins


def synthetic_sample(rng, n_points=40000, intr=INTR, height=H, width=W):
    """(S, depth (H,W) initial pose, gt integer flow (H,W,2)) for random points in view."""
    fx, fy, cx, cy = intr
    S = sample_perturbation(rng)
    z = rng.uniform(1.5, 10.0, n_points)
    u = rng.uniform(-40, width + 40, n_points)
    v = rng.uniform(-40, height + 40, n_points)
    X_true = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1)
    S_inv = np.linalg.inv(S)
    X_init = X_true @ S_inv[:3, :3].T + S_inv[:3, 3]
    ui0, vi0, w0 = zbuffer(X_init, intr, height, width)
    ui1, vi1, w1 = zbuffer(X_true, intr, height, width)
    keep = w0 & w1
    depth = np.zeros((height, width), np.float32)
    flow = np.zeros((height, width, 2), np.float32)
    depth[vi0[keep], ui0[keep]] = X_init[keep, 2]
    flow[vi0[keep], ui0[keep]] = np.stack([ui1[keep] - ui0[keep], vi1[keep] - vi0[keep]], -1)
    return S, depth, flow


def pose_error(S_est, S_true):
    """(cm, deg) of S_est^-1 S_true (method.md §11, exact metric)."""
    D = np.linalg.inv(S_est) @ S_true
    R = D[:3, :3]
    # atan2 of (sin, cos): unlike arccos of the trace, not thrown off at small angles by a
    # rotation that is orthonormal only to float32 precision
    sin = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
    return 100 * np.linalg.norm(D[:3, 3]), np.rad2deg(np.arctan2(sin, (np.trace(R) - 1) / 2))


def reproject(T, X, intr):
    x = X @ T[:3, :3].T + T[:3, 3]
    return np.stack([intr[0] * x[:, 0] / x[:, 2] + intr[2], intr[1] * x[:, 1] / x[:, 2] + intr[3]], -1)


def noisy_correspondences(rng, n=3000, outliers=0.0, noise="t"):
    """Random 3D points, a known pose, pixel observations with heavy-tailed noise and outliers."""
    S = sample_perturbation(rng)
    X = np.stack([rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), rng.uniform(2, 10, n)], -1)
    uv = reproject(S, X, INTR)
    # heavy-tailed but bounded (|noise| <= 6 px per axis: every clean point within 12 px)
    uv += np.clip((rng.standard_t(3, (n, 2)) if noise == "t" else rng.normal(size=(n, 2))) * 1.5, -6, 6)
    k = int(outliers * n)
    uv[:k] += rng.uniform(-80, 80, (k, 2))
    return S, uv, X


# ---------------------------------------------------------------- options
def test_options_are_known_to_the_binding():
    opts = PnPOptions()
    ransac, bundle = opts.ransac_dict(), opts.bundle_dict()
    assert set(ransac) <= set(dict(poselib.RansacOptions()))
    assert set(bundle) <= set(dict(poselib.BundleOptions()))
    assert ransac["max_reproj_error"] == 12.0 and ransac["seed"] == 0
    assert bundle["loss_type"] == "HUBER" and bundle["loss_scale"] == 1.0


def test_unknown_option_key_raises():
    with pytest.raises(ValueError, match="max_reproj_err"):
        pnp.checked_options({"max_reproj_err": 3.0}, dict(poselib.RansacOptions()), "poselib.RansacOptions")


@pytest.mark.parametrize("kwargs", [dict(loss="FOO"), dict(max_reproj_error=0.0), dict(min_matches=3),
                                    dict(camera_model="OPENCV"), dict(loss_scale=-1.0)])
def test_bad_options_raise(kwargs):
    with pytest.raises(ValueError, match="PnPOptions"):
        PnPOptions(**kwargs)


def test_threshold_changes_inliers():
    rng = np.random.default_rng(3)
    S, uv, X = noisy_correspondences(rng, outliers=0.3)
    counts = []
    for thr in (2.0, 4.0, 12.0):
        res = pnp.estimate_pose(uv, X, INTR, W, H, options=PnPOptions(max_reproj_error=thr))
        assert res.success
        # independent count: residuals of the returned pose under the threshold
        r = np.linalg.norm(reproject(res.pose, X, INTR) - uv, axis=1)
        assert abs(res.num_inliers - np.sum(r < thr)) <= 0.01 * len(X)
        counts.append(res.num_inliers)
    assert counts[0] < counts[1] < counts[2]


def _robust_cost(r2, loss):
    if loss == "HUBER":  # scale 1: quadratic inside, linear outside
        return np.sum(np.where(r2 <= 1.0, r2, 2.0 * np.sqrt(r2) - 1.0))
    return np.sum(np.log1p(r2))  # CAUCHY, scale 1


def test_huber_and_cauchy_refine_differently():
    rng = np.random.default_rng(4)
    S, uv, X = noisy_correspondences(rng, outliers=0.0)  # every point within 12 px: same inlier set
    poses = {}
    for loss in ("HUBER", "CAUCHY"):
        res = pnp.estimate_pose(uv, X, INTR, W, H, options=PnPOptions(loss=loss))
        assert res.success and res.num_inliers == len(X)
        poses[loss] = res.pose
    assert np.abs(poses["HUBER"] - poses["CAUCHY"]).max() > 1e-6
    # each refinement minimises its own loss (property), so it beats the other pose on it
    r2 = {k: np.sum((reproject(T, X, INTR) - uv) ** 2, axis=1) for k, T in poses.items()}
    assert _robust_cost(r2["HUBER"], "HUBER") < _robust_cost(r2["CAUCHY"], "HUBER")
    assert _robust_cost(r2["CAUCHY"], "CAUCHY") < _robust_cost(r2["HUBER"], "CAUCHY")


def test_same_seed_same_result():
    rng = np.random.default_rng(5)
    S, uv, X = noisy_correspondences(rng, outliers=0.4)
    a = pnp.estimate_pose(uv, X, INTR, W, H)
    b = pnp.estimate_pose(uv, X, INTR, W, H)
    np.testing.assert_array_equal(a.pose, b.pose)
    assert a.num_inliers == b.num_inliers


# ---------------------------------------------------------------- correspondences
def _loop_reference(flow, depth, intr):
    """Slow reference: pixel by pixel, a dict as the event-image z-buffer."""
    fx, fy, cx, cy = intr
    h, w = depth.shape
    best = {}
    for r in range(h):
        for c in range(w):
            d = float(depth[r, c])
            if d <= 0:
                continue
            mu, mv = int(c + float(flow[r, c, 0])), int(r + float(flow[r, c, 1]))  # int() truncates
            if not (0 <= mu < w and 0 <= mv < h):
                continue
            if (mv, mu) not in best or d < best[(mv, mu)][0]:
                best[(mv, mu)] = (d, r, c)
    keys = sorted(best)
    p2 = np.array([[mu, mv] for mv, mu in keys], float).reshape(-1, 2)
    p3 = np.array([[(best[k][2] - cx) / fx * best[k][0], (best[k][1] - cy) / fy * best[k][0], best[k][0]]
                   for k in keys]).reshape(-1, 3)
    return p2, p3


def test_correspondences_match_loop_reference():
    rng = np.random.default_rng(0)
    h, w = 12, 16
    depth = np.where(rng.random((h, w)) < 0.6, rng.choice([2.0, 3.0, 4.5], (h, w)), 0.0).astype(np.float32)
    flow = rng.uniform(-3.5, 3.5, (h, w, 2)).astype(np.float32)  # many collisions, negatives, out of image
    intr = np.array([20.0, 22.0, 7.5, 6.0])
    p2, p3 = pnp.correspondences(flow, depth, intr)
    r2, r3 = _loop_reference(flow, depth, intr)
    assert len(p2) > 20
    np.testing.assert_array_equal(p2, r2)
    np.testing.assert_allclose(p3, r3, rtol=1e-12)


def test_truncation_towards_zero_at_borders():
    depth = np.zeros((4, 5), np.float32)
    flow = np.zeros((4, 5, 2), np.float32)
    depth[0, 0], flow[0, 0] = 1.0, (-0.5, -0.9)   # trunc(-0.5) = 0: kept at (0, 0)
    depth[1, 0], flow[1, 0] = 1.0, (-1.0, 0.0)    # column -1: dropped
    depth[2, 4], flow[2, 4] = 1.0, (0.99, 0.0)    # trunc(4.99) = 4: kept
    depth[3, 4], flow[3, 4] = 1.0, (1.0, 0.0)     # column 5 = W: dropped
    depth[3, 1], flow[3, 1] = 1.0, (np.nan, 0.0)  # non-finite: dropped
    p2, _ = pnp.correspondences(flow, depth, [1.0, 1.0, 0.0, 0.0])
    np.testing.assert_array_equal(p2, [[0, 0], [4, 2]])


def test_nearest_depth_wins_and_back_projection():
    depth = np.zeros((6, 8), np.float32)
    flow = np.zeros((6, 8, 2), np.float32)
    depth[2, 3], flow[2, 3] = 5.0, (2.0, 1.0)   # -> (5, 3)
    depth[4, 6], flow[4, 6] = 2.0, (-1.0, -1.0)  # -> (5, 3), nearer: wins
    depth[1, 1], flow[1, 1] = 3.0, (0.0, 0.0)
    intr = [10.0, 20.0, 4.0, 3.0]
    p2, p3 = pnp.correspondences(flow, depth, intr)
    np.testing.assert_array_equal(p2, [[1, 1], [5, 3]])
    np.testing.assert_allclose(p3, [[(1 - 4) / 10 * 3, (1 - 3) / 20 * 3, 3], [(6 - 4) / 10 * 2, (4 - 3) / 20 * 2, 2]])


@pytest.mark.parametrize("flow_shape,depth_shape", [((4, 5, 2), (4, 6)), ((4, 5), (4, 5)), ((4, 5, 2), (4, 5, 1))])
def test_bad_shapes_raise(flow_shape, depth_shape):
    with pytest.raises(ValueError, match="flow|depth"):
        pnp.correspondences(np.zeros(flow_shape), np.zeros(depth_shape), INTR)


def test_negative_depth_and_bad_intrinsics_raise():
    with pytest.raises(ValueError, match="depth"):
        pnp.correspondences(np.zeros((4, 5, 2)), -np.ones((4, 5)), INTR)
    with pytest.raises(ValueError, match="intrinsics"):
        pnp.correspondences(np.zeros((4, 5, 2)), np.ones((4, 5)), [0.0, 1.0, 2.0, 2.0])


# ---------------------------------------------------------------- end to end
def test_recovers_perturbation_from_ground_truth_flow():
    rng = np.random.default_rng(7)
    errs = []
    for _ in range(5):
        S, depth, flow = synthetic_sample(rng)
        res = pnp.solve_pnp(flow, depth, INTR)
        assert res.success and res.num_matches > 20000
        assert res.pose.dtype == np.float64 and res.pose.shape == (4, 4)
        errs.append(pose_error(res.pose, S))
        initial = pose_error(np.eye(4), S)
        assert errs[-1][0] < initial[0]
    cm, deg = np.median(errs, axis=0)
    assert cm < 1.0 and deg < 0.1, errs



def test_recovers_perturbation_from_geometry_target_flow():
    """Same check through the geometry package: sampled S, target_flow (z-buffer + occlusion
    filter in both views), pose_error. With the mask: the pixels of the loss; without it: the
    whole filtered depth map, as at test time (zero-flow pixels unseen in the true view are then
    wrong matches that RANSAC must reject)."""
    import jax

    from evloc_jax.geometry.camera import Intrinsics
    from evloc_jax.geometry.flow_target import target_flow
    from evloc_jax.geometry.se3 import sample_perturbation as sample_S
    from evloc_jax.pose.errors import pose_error as geometry_pose_error

    intr = Intrinsics(*INTR)
    rng = np.random.default_rng(12)
    masked, full = [], []
    for i in range(3):
        S = np.asarray(sample_S(jax.random.PRNGKey(i), np.deg2rad(5.0), 0.5, 0.1), np.float64)
        n = 40000
        z, u, v = rng.uniform(1.5, 10.0, n), rng.uniform(-40, W + 40, n), rng.uniform(-40, H + 40, n)
        X = np.stack([(u - INTR[2]) / INTR[0] * z, (v - INTR[3]) / INTR[1] * z, z], -1).astype(np.float32)
        # kernel=1: what is checked is the convention shared by target_flow and PnP, not the
        # filter's size; the default kernel (5) only costs a longer compile (~10 s on CPU)
        tg = target_flow(X, np.ones(n, bool), S.astype(np.float32), intr, H, W, kernel=1)
        flow, mask, depth = np.asarray(tg.flow), np.asarray(tg.mask), np.asarray(tg.depth)
        res = pnp.solve_pnp(flow, np.where(mask, depth, 0.0), intr)
        assert res.success and res.num_matches == mask.sum() > 10000
        cm, deg = (float(e) for e in geometry_pose_error(res.pose, S))
        np.testing.assert_allclose((cm, deg), pose_error(res.pose, S), rtol=1e-3, atol=1e-4)
        masked.append((cm, deg))
        res = pnp.solve_pnp(flow, depth, intr)
        assert res.success and res.num_inliers < res.num_matches
        full.append(pose_error(res.pose, S))
    cm, deg = np.median(masked, axis=0)
    assert cm < 1.0 and deg < 0.1, masked
    cm, deg = np.median(full, axis=0)
    assert cm < 2.0 and deg < 0.2, full

def test_few_matches_and_empty_depth_are_outliers():
    rng = np.random.default_rng(8)
    S, depth, flow = synthetic_sample(rng, n_points=3000)
    rows, cols = np.nonzero(depth)
    few = np.zeros_like(depth)
    few[rows[:3], cols[:3]] = depth[rows[:3], cols[:3]]
    res = pnp.solve_pnp(flow, few, INTR)
    assert not res.success and res.num_matches == 3 and res.num_inliers == 0
    np.testing.assert_array_equal(res.pose, np.eye(4))
    res = pnp.solve_pnp(flow, np.zeros_like(depth), INTR)
    assert not res.success and res.num_matches == 0
    # every match outside the image: no correspondence at all
    res = pnp.solve_pnp(np.full_like(flow, 5000.0), depth, INTR)
    assert not res.success and res.num_matches == 0



def test_degenerate_and_raising_solver_are_outliers(monkeypatch):
    # coincident and collinear points: PoseLib returns a NaN pose with 0 inliers
    same = np.tile([[0.0, 0.0, 5.0]], (10, 1))
    line = np.stack([np.linspace(-1, 1, 10), np.zeros(10), np.full(10, 5.0)], -1)
    for X in (same, line):
        res = pnp.estimate_pose(reproject(np.eye(4), X, INTR), X, INTR, W, H)
        assert not res.success and res.num_matches == 10
        np.testing.assert_array_equal(res.pose, np.eye(4))

    def boom(*args, **kwargs):
        raise RuntimeError("solver failure")

    monkeypatch.setattr(pnp.poselib, "estimate_absolute_pose", boom)
    S, uv, X = noisy_correspondences(np.random.default_rng(1), n=50)
    res = pnp.estimate_pose(uv, X, INTR, W, H)
    assert not res.success and res.num_matches == 50 and res.num_inliers == 0


def test_intrinsics_forms_and_camera_dict():
    class Intr(NamedTuple):  # same fields as geometry.camera.Intrinsics
        fx: object
        fy: object
        cx: object
        cy: object

    np.testing.assert_array_equal(pnp.intrinsics_array(Intr(1.0, 2.0, 3.0, 4.0)), [1, 2, 3, 4])
    batch = pnp.intrinsics_array(Intr(np.array([1.0, 5.0]), 2.0, 3.0, 4.0))
    np.testing.assert_array_equal(batch, [[1, 2, 3, 4], [5, 2, 3, 4]])
    assert pnp.camera_dict([500, 502, 480, 300], W, H) == {
        "model": "PINHOLE", "width": W, "height": H, "params": [500.0, 502.0, 480.0, 300.0]}
    assert pnp.camera_dict([500, 502, 480, 300], W, H, "SIMPLE_PINHOLE")["params"] == [501.0, 480.0, 300.0]
    # SIMPLE_PINHOLE solves the same synthetic sample when fx == fy
    S, depth, flow = synthetic_sample(np.random.default_rng(2), n_points=8000)
    res = pnp.solve_pnp(flow, depth, INTR, options=PnPOptions(camera_model="SIMPLE_PINHOLE"))
    cm, deg = pose_error(res.pose, S)
    assert res.success and cm < 1.0 and deg < 0.1

def test_batch_matches_serial():
    rng = np.random.default_rng(9)
    samples = [synthetic_sample(rng, n_points=4000) for _ in range(3)]
    flows = np.stack([s[2] for s in samples])
    depths = np.stack([s[1] for s in samples])
    depths[1] = 0.0  # an outlier inside the batch
    intr_b = np.stack([INTR] * 3)
    serial = [pnp.solve_pnp(f, d, INTR) for f, d in zip(flows, depths)]
    for intr, workers in ((INTR, 2), (intr_b, 1), (intr_b, None)):
        batch = pnp.solve_pnp_batch(flows, depths, intr, workers=workers)
        assert [r.success for r in batch] == [True, False, True]
        for a, b in zip(batch, serial):
            np.testing.assert_array_equal(a.pose, b.pose)
            assert (a.num_matches, a.num_inliers) == (b.num_matches, b.num_inliers)
    stacked = pnp.stack_results(serial)
    assert stacked["poses"].shape == (3, 4, 4) and stacked["success"].tolist() == [True, False, True]
    with pytest.raises(ValueError, match="intrinsics"):
        pnp.solve_pnp_batch(flows, depths, np.stack([INTR] * 2))


# ---------------------------------------------------------------- localize (stand-in network)
class _Out(NamedTuple):
    flow_up: jnp.ndarray
    flow_low: jnp.ndarray
    aux: None


class _StandIn(nn.Module):
    """Returns a stored flow (param "flow"), ramped over iterations so that only the last is exact."""

    height: int
    width: int
    channels: int

    @nn.compact
    def __call__(self, depth, events, iters, train):
        assert depth.shape[1:] == (self.height, self.width, 1), depth.shape
        assert events.shape[1:] == (self.height, self.width, self.channels), events.shape
        assert not train
        flow = self.param("flow", nn.initializers.zeros, (self.height, self.width, 2))
        ramp = (jnp.arange(1, iters + 1) / iters)[:, None, None, None, None]
        flow_up = ramp * flow[None, None] * (depth > 0)  # (iters, B, H, W, 2)
        return _Out(flow_up, flow_up[-1, :, ::8, ::8] / 8, None)


def points_of(depth, intr=INTR):
    """(N, 3) points that project onto the centres of a depth map's non-empty pixels."""
    fx, fy, cx, cy = intr
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    return np.stack([(u + 0.5 - cx) / fx * z, (v + 0.5 - cy) / fy * z, z], -1).astype(np.float32)


def test_localize_with_stand_in_network_recovers_pose():
    from evloc_jax.pose.localize import NO_EVENTS, NO_MAP, LocalizeOptions

    rng = np.random.default_rng(11)
    S, depth, flow = synthetic_sample(rng)
    model = _StandIn(H, W, 2)
    variables = {"params": {"flow": jnp.asarray(flow)}}
    events = rng.random((H, W, 2)).astype(np.float32)
    options = LocalizeOptions(iters=3)
    # the pipeline projects the map itself; with a 1-pixel occlusion kernel it gives the map back
    pose, info = localize(events, points_of(depth), INTR, model, variables, options=options,
                          kernel=1)
    seen = info["depth"][..., 0] * 10.0
    assert ((seen > 0) == (depth > 0)).mean() > 0.99
    reference = pnp.solve_pnp(flow, seen, INTR)
    assert info["success"] and info["status"] == "ok"
    assert info["num_matches"] == reference.num_matches
    np.testing.assert_array_equal(info["flow"], flow * (seen[..., None] > 0))
    np.testing.assert_allclose(pose, reference.pose, atol=1e-6)
    np.testing.assert_array_equal(info["S_pnp"], pose)  # no edge alignment
    cm, deg = pose_error(pose, S)
    assert cm < 1.0 and deg < 0.1
    # honest outcomes: a map behind the camera, or a window without events, is a failure with
    # its reason and keeps the initial pose, never a "success"
    behind = points_of(depth) * np.float32([1, 1, -1])
    pose, info = localize(events, behind, INTR, model, variables, options=options, kernel=1)
    assert not info["success"] and info["status"] == NO_MAP and info["num_matches"] == 0
    np.testing.assert_array_equal(pose, np.eye(4))
    pose, info = localize(np.zeros_like(events), points_of(depth), INTR, model, variables,
                          options=options, kernel=1)
    assert not info["success"] and info["status"] == f"{NO_EVENTS} (0 event pixels)"
    np.testing.assert_array_equal(pose, np.eye(4))


def test_localize_rejects_bad_inputs():
    model = _StandIn(8, 16, 2)
    variables = {"params": {"flow": jnp.zeros((8, 16, 2))}}
    good_e, good_p = np.zeros((8, 16, 2), np.float32), np.ones((5, 3), np.float32)
    with pytest.raises(ValueError, match="must be finite \\(N, 3\\) points"):
        localize(good_e, np.zeros((5, 2)), INTR, model, variables)
    with pytest.raises(ValueError, match="must be finite \\(N, 3\\) points"):
        localize(good_e, good_p * np.nan, INTR, model, variables)
    with pytest.raises(ValueError, match="event frames must be finite and normalised"):
        localize(good_e + 2.0, good_p, INTR, model, variables)
    with pytest.raises(ValueError, match="max_depth"):
        localize(good_e, good_p, INTR, model, variables, max_depth=0.0)
    with pytest.raises(ValueError, match="intrinsics"):
        localize(good_e, good_p, [1.0, 2.0], model, variables)


def test_localize_with_tiny_event_depth_raft():
    """Smoke test with the real network at a tiny size and random weights: the API contract
    between models and localize holds (shapes, last-iteration flow, a rigid float64 pose or the
    identity of an outlier). What localize does with the flow is checked by the stand-in test."""
    import jax

    from evloc_jax.models import EventDepthRAFT, RAFTConfig

    cfg = RAFTConfig(feature_dim=32, hidden_dim=16, context_dim=16, corr_levels=2, corr_radius=2)
    model = EventDepthRAFT(cfg)
    h, w = 32, 48
    rng = np.random.default_rng(13)
    events = rng.random((h, w, 2)).astype(np.float32)
    depth_in = np.where(rng.random((h, w)) < 0.5, rng.uniform(0.2, 0.8, (h, w)), 0.0).astype(np.float32)
    # random weights of the right shapes without compiling an init (an eager init takes over a
    # minute on CPU, a jitted one a second compile of the network)
    shapes = jax.eval_shape(lambda key: model.init({"params": key}, jnp.zeros((1, h, w, 1)),
                                                   jnp.zeros((1, h, w, 2)), iters=1, train=False),
                            jax.random.PRNGKey(0))
    variables = jax.tree_util.tree_map_with_path(
        lambda path, s: (np.ones(s.shape, s.dtype) if "var" in jax.tree_util.keystr(path)
                         else (0.05 * rng.standard_normal(s.shape)).astype(s.dtype)), shapes)
    intr = [40.0, 40.0, w / 2, h / 2]
    from evloc_jax.pose.localize import LocalizeOptions

    pose, info = localize(events, points_of(depth_in * 10.0, intr), intr, model, variables,
                          options=LocalizeOptions(iters=2))
    assert info["flow"].shape == (h, w, 2) and info["flow"].dtype == np.float32
    assert np.all(np.isfinite(info["flow"])) and np.any(info["flow"] != 0)
    assert pose.shape == (4, 4) and pose.dtype == np.float64
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-9)
    np.testing.assert_array_equal(pose[3], [0, 0, 0, 1])
    assert isinstance(info["success"], bool) and info["num_matches"] <= (depth_in > 0).sum()
    if not info["success"]:
        np.testing.assert_array_equal(pose, np.eye(4))
