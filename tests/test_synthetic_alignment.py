"""The map lines up with the events at the labelled pose (and not at a 5 deg wrong one); the ray
caster agrees with a plain-numpy slab test."""

import h5py
import numpy as np
import pytest

from evloc_jax.data.pcd import read_pcd
from evloc_jax.data.synthetic import SimulationConfig, build_world, simulate_sequence
from evloc_jax.data.synthetic.render import render_depth, scene_arrays

CFG = SimulationConfig(width=128, height=96, duration=0.2, right_camera=False, noise_rate_hz=0.0,
                       grayscale=False, map_spacing=0.02, map_noise=0.003,
                       texture_contrast=0.0)  # plain faces: events from geometry only


def _depth_edges(X_C, intr, h, w, spacing):
    """Plain-numpy splatted z-buffer of camera-frame points (each point covers a square of about
    its spacing on the image), see-through gaps closed, then the foreground side of depth jumps of
    more than 30 %."""
    fx, fy, cx, cy = intr
    X_C = X_C[X_C[:, 2] > 0.1]
    z = X_C[:, 2]
    u = np.rint(fx * X_C[:, 0] / z + cx).astype(int)
    v = np.rint(fy * X_C[:, 1] / z + cy).astype(int)
    r_px = np.clip(np.rint(0.8 * spacing * fx / z), 0, 8).astype(int)
    depth = np.full(h * w, np.inf)
    for k in range(int(r_px.max()) + 1):  # ring k of the splat, for the points that big
        m = r_px >= k
        for dy in range(-k, k + 1):
            for dx in range(-k, k + 1):
                if max(abs(dx), abs(dy)) != k:
                    continue
                uu, vv = u[m] + dx, v[m] + dy
                ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
                np.minimum.at(depth, vv[ok] * w + uu[ok], z[m][ok])
    depth = depth.reshape(h, w)
    # close see-through gaps: a pixel with most of its 5x5 neighbours much closer takes their depth
    nbs = np.stack([np.roll(np.roll(depth, dy, 0), dx, 1) for dy in range(-2, 3) for dx in range(-2, 3)])
    closer = nbs < 0.77 * depth
    fill = np.where(closer, nbs, np.inf).min(axis=0)
    depth = np.where(closer.sum(axis=0) >= 13, fill, depth)
    edge = np.zeros((h, w), bool)
    for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        nb = np.roll(np.roll(depth, dy, 0), dx, 1)
        edge |= np.isfinite(depth) & np.isfinite(nb) & (nb > depth * 1.3)  # a farther neighbour
    edge[:3], edge[-3:], edge[:, :3], edge[:, -3:] = False, False, False, False
    return edge


def _rotation(axis, deg):
    """Rodrigues rotation matrix (3, 3) about ``axis`` by ``deg`` degrees."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = np.deg2rad(deg)
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def _score(edge, ev_mask):
    """Fraction of edge pixels with an event pixel within 2 px."""
    near = ev_mask.copy()
    for dy in range(-2, 3):
        for dx in range(-2, 3):
            near |= np.roll(np.roll(ev_mask, dy, 0), dx, 1)
    return near[edge].mean()


@pytest.fixture(scope="module")
def aligned(tmp_path_factory):
    paths = simulate_sequence(tmp_path_factory.mktemp("align"), "al", CFG, seed=5)
    with h5py.File(paths.data) as f, h5py.File(paths.pose_gt) as g:
        ev = {k: f[f"prophesee/left/{k}"][()] for k in ("x", "y", "t")}
        T_C_L = f["ouster/calib/T_to_prophesee_left"][()]
        Ln, ts = g["Ln_T_L0"][()], g["ts"][()]
    return ev, T_C_L, Ln, ts, read_pcd(paths.global_pcd).astype(np.float64)


def test_map_lines_up_with_events_and_not_when_rotated(aligned):
    ev, T_C_L, Ln, ts, pts = aligned
    h, w = CFG.height, CFG.width
    true_scores, wrong_scores = [], []
    for i in (1, 2):
        sel = (ev["t"] > ts[i] - 15_000) & (ev["t"] <= ts[i])  # 15 ms of events before pose i
        mask = np.zeros((h, w), bool)
        mask[ev["y"][sel], ev["x"][sel]] = True
        T = T_C_L @ Ln[i]
        X_C = pts @ T[:3, :3].T + T[:3, 3]
        edge = _depth_edges(X_C, CFG.intrinsics, h, w, CFG.map_spacing)
        assert edge.sum() > 30
        true_scores.append(_score(edge, mask))
        # the same map seen 5 deg off: yaw both ways, and yaw + pitch diagonals (a pure pitch
        # slides this room's mostly vertical silhouettes along themselves)
        for ax in ([0, 1, 0], [0, -1, 0], [1, 1, 0], [-1, -1, 0]):
            wrong_scores.append(_score(_depth_edges(X_C @ _rotation(ax, 5.0).T, CFG.intrinsics, h, w,
                                                    CFG.map_spacing), mask))
    true_scores, wrong_scores = np.array(true_scores), np.array(wrong_scores)
    print("alignment score at the labelled pose", true_scores, "at 5 deg off", wrong_scores)
    wrong_scores = wrong_scores.reshape(2, 4)
    assert np.all(true_scores > 0.4), true_scores
    assert np.all(wrong_scores < true_scores[:, None]), (true_scores, wrong_scores)
    assert wrong_scores.mean() < true_scores.mean() - 0.1, (true_scores, wrong_scores)


def _slab_reference(scene, origin, dirs):
    """Plain-numpy nearest hit distance: solid boxes by entry, the room (box 0) by exit."""
    best = np.full(len(dirs), np.inf)
    for b in range(scene.n_boxes):
        o = scene.rotation[b].T @ (origin - scene.center[b])
        d = dirs @ scene.rotation[b]
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-scene.half[b] - o) / d, (scene.half[b] - o) / d
        near, far = np.nanmax(np.minimum(t1, t2), 1), np.nanmin(np.maximum(t1, t2), 1)
        hit = far >= np.maximum(near, 0)
        t = far if scene.inside[b] else np.where(near > 0, near, np.inf)
        best = np.where(hit & (t < best), t, best)
    return best


def test_ray_caster_matches_numpy_slab_reference():
    cfg = SimulationConfig(width=48, height=36, duration=0.3)
    world = build_world(cfg, 7)
    T_W_C = world.flight.camera_poses(np.array([0.15]))[0]
    depth, _ = render_depth(scene_arrays(world.scene), T_W_C, np.array(cfg.intrinsics),
                            height=36, width=48)
    fx, fy, cx, cy = cfg.intrinsics
    vv, uu = np.mgrid[0:36, 0:48]
    d_c = np.stack([(uu - cx) / fx, (vv - cy) / fy, np.ones_like(uu, float)], -1).reshape(-1, 3)
    ref = _slab_reference(world.scene, T_W_C[:3, 3], d_c @ T_W_C[:3, :3].T).reshape(36, 48)
    assert np.all(np.isfinite(ref))
    np.testing.assert_allclose(np.asarray(depth), ref, rtol=1e-4, atol=1e-4)
    assert ref.max() > 2 * ref.min()  # objects in front of walls: real occlusion in view
