"""Edge alignment (pose.edge_alignment) and its parts: the twist exponential (geometry.se3), the
surface variation of a point cloud (geometry.surface) and the distance transform of the events.

Each part is checked against a plain numpy reference written here; the whole refinement on a
scene whose events come from a numpy ray caster (face boundaries of a room and a box), with a map
sampled on the same faces: from a pose 1.5 deg / 6 cm off it must come back to the true pose.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "synthetic_small.toml"

FX = FY = 128.0
CX, CY = 79.5, 63.5
H, W = 128, 160


def rotation(axis, angle):
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def transform(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def angle_deg(R):
    return np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


# --- the twist exponential ---------------------------------------------------------------------

def expm_series(A, terms=40):
    """exp of a 4 x 4 matrix by its power series (float64): the independent reference."""
    out, term = np.eye(4), np.eye(4)
    for k in range(1, terms):
        term = term @ A / k
        out = out + term
    return out


@pytest.mark.parametrize("scale", [1e-7, 1e-3, 0.3, 2.0])
def test_se3_exp_is_the_matrix_exponential_of_the_twist(scale):
    from evloc_jax.geometry.se3 import se3_exp

    rng = np.random.default_rng(1)
    xi = rng.normal(size=(5, 6)) * scale
    T = np.asarray(se3_exp(xi.astype(np.float32)), np.float64)
    for x, got in zip(xi, T):
        w, v = x[:3], x[3:]
        A = np.zeros((4, 4))
        A[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
        A[:3, 3] = v
        np.testing.assert_allclose(got, expm_series(A), atol=2e-6 * max(1.0, scale))


# --- the distance transform --------------------------------------------------------------------

def test_distance_to_events_is_the_exact_euclidean_distance():
    from evloc_jax.pose.edge_alignment import distance_to_events

    rng = np.random.default_rng(2)
    mask = rng.random((23, 31)) < 0.02
    mask[3, 4] = True
    got = np.asarray(distance_to_events(mask))
    ys, xs = np.nonzero(mask)
    yy, xx = np.mgrid[:23, :31]
    ref = np.sqrt(((yy[..., None] - ys) ** 2 + (xx[..., None] - xs) ** 2).min(-1))
    np.testing.assert_allclose(got, ref, atol=1e-5)
    empty = np.asarray(distance_to_events(np.zeros((5, 7), bool)))
    assert np.all(empty == 12.0)  # H + W where there is no event at all


# --- the surface variation ---------------------------------------------------------------------

def variation_reference(points, cell):
    """Brute force, float64: the covariance of every point within the 3 x 3 x 3 voxels around
    its own (voxels anchored at the minimum corner), its smallest eigenvalue over the trace."""
    ijk = np.floor((points - points.min(0)) / cell).astype(int)
    out = np.zeros(len(points))
    for i in range(len(points)):
        near = np.all(np.abs(ijk - ijk[i]) <= 1, axis=1)
        q = points[near]
        c = np.cov(q.T, bias=True)
        ev = np.linalg.eigvalsh(c)
        out[i] = ev[0] / ev.sum()
    return out


def test_smallest_eigenvalue_in_closed_form():
    from evloc_jax.geometry.surface import smallest_eigenvalue

    rng = np.random.default_rng(3)
    A = rng.normal(size=(200, 3, 3))
    A = A @ np.swapaxes(A, 1, 2)
    A[:3] = np.diag([2.0, 2.0, 2.0])  # a triple eigenvalue (p = 0)
    A[3] = np.diag([1e-4, 1.0, 1.0])  # a plane: one tiny eigenvalue
    got = np.asarray(smallest_eigenvalue(A.astype(np.float32)), np.float64)
    ref = np.linalg.eigvalsh(A)[:, 0]
    np.testing.assert_allclose(got, ref, atol=3e-5 * np.trace(A, axis1=1, axis2=2).max())
    assert abs(got[3] - 1e-4) < 2e-6


def test_surface_variation_matches_a_brute_force_neighbourhood():
    from evloc_jax.geometry.surface import surface_variation

    rng = np.random.default_rng(4)
    # two planes meeting at a right angle (a crease along the x axis), 1 cm noise
    a = np.stack([rng.uniform(0, 0.6, 300), rng.uniform(0, 0.4, 300), rng.normal(0, 0.003, 300)], 1)
    b = np.stack([rng.uniform(0, 0.6, 300), rng.normal(0, 0.003, 300), rng.uniform(0, 0.4, 300)], 1)
    pts = np.concatenate([a, b]) + np.array([3.0, -1.0, 5.0])  # away from the origin
    n = len(pts)
    padded = np.zeros((1024, 3), np.float32)
    padded[:n] = pts
    valid = np.arange(1024) < n
    got = np.asarray(surface_variation(padded, valid, 0.1))
    np.testing.assert_allclose(got[:n], variation_reference(pts, 0.1), atol=2e-3)
    assert np.all(got[n:] == 0)
    # near the crease the variation is large, far from it (a plane) small
    gap = np.maximum(pts[:, 1] + 1.0, pts[:, 2] - 5.0)  # distance from the crease
    near, far = gap < 0.03, gap > 0.25
    assert np.median(got[:n][near]) > 0.08 and np.median(got[:n][far]) < 0.01


# --- the whole refinement on a ray-cast scene --------------------------------------------------

# a room seen from the camera (x right, y down, z forward): back wall z = 5, floor y = 1.2, left
# wall x = -2.2, and four boxes standing on the floor (min corner, max corner), metres
PLANES = [(2, 5.0), (1, 1.2), (0, -2.2)]
BOXES = [((0.2, 0.4, 2.6), (1.0, 1.2, 3.4)), ((-1.5, 0.6, 3.5), (-0.7, 1.2, 4.1)),
         ((1.2, -0.5, 4.2), (2.2, 1.2, 4.8)), ((-0.6, 0.9, 1.8), (-0.2, 1.2, 2.2))]
R_TRUE, T_TRUE = rotation([0.2, 1.0, 0.1], 0.15), np.array([0.3, -0.2, 0.4])  # room -> camera


def face_ids(R, t):
    """Which face every pixel sees, for a camera with X_cam = R X_room + t (numpy ray casting
    through the pixel centres, u = column as in OpenCV and the simulator): 0..2 the planes,
    3 + 6 b + face for box b, -1 nothing."""
    v, u = np.mgrid[:H, :W].astype(np.float64)
    d = np.stack([(u - CX) / FX, (v - CY) / FY, np.ones_like(u)], -1) @ R  # room-frame rays
    o = -R.T @ t  # the camera centre in the room frame
    best = np.full((H, W), np.inf)
    ids = np.full((H, W), -1)
    for k, (axis, value) in enumerate(PLANES):
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (value - o[axis]) / d[..., axis]
        hit = (s > 0) & (s < best)
        best, ids = np.where(hit, s, best), np.where(hit, k, ids)
    for b, (lo, hi) in enumerate(BOXES):
        with np.errstate(divide="ignore", invalid="ignore"):
            s1, s2 = (np.array(lo) - o) / d, (np.array(hi) - o) / d
        near, far = np.minimum(s1, s2), np.maximum(s1, s2)
        enter, leave, axis = near.max(-1), far.min(-1), near.argmax(-1)
        low_face = np.take_along_axis(d, axis[..., None], -1)[..., 0] > 0
        hit = (enter > 0) & (enter < leave) & (enter < best)
        best = np.where(hit, enter, best)
        ids = np.where(hit, 3 + 6 * b + 2 * axis + (~low_face), ids)
    return ids


def scene_events(two_sided: bool = False):
    """(H, W) bool: the pixels at a boundary between two faces (the events of plain faces): the
    left / upper pixel of each boundary, or with ``two_sided`` both."""
    ids = face_ids(R_TRUE, T_TRUE)
    cut_u, cut_v = ids[:, :-1] != ids[:, 1:], ids[:-1, :] != ids[1:, :]
    edge = np.zeros((H, W), bool)
    edge[:, :-1] |= cut_u
    edge[:-1, :] |= cut_v
    if two_sided:
        edge[:, 1:] |= cut_u
        edge[1:, :] |= cut_v
    return edge


def scene_map(rng, spacing=0.035, noise=0.01):
    """Room-frame points every ``spacing`` m on the three planes and on every face of the boxes,
    Gaussian noise ``noise`` m (the synthetic LiDAR maps' values), and which of them lie within
    1.5 cm of a crease (the exact edges, before the noise)."""
    def grid(a, b):
        return np.stack(np.meshgrid(np.arange(a[0], a[1], spacing), np.arange(b[0], b[1], spacing)),
                        -1).reshape(-1, 2)

    def face(axis, value, a_range, b_range):
        a, b = [i for i in range(3) if i != axis]
        g = grid(a_range, b_range)
        p = np.zeros((len(g), 3))
        p[:, axis], p[:, a], p[:, b] = value, g[:, 0], g[:, 1]
        return p

    parts = [face(2, 5.0, (-2.2, 3.5), (-2.5, 1.2)), face(1, 1.2, (-2.2, 3.5), (0.5, 5.0)),
             face(0, -2.2, (-2.5, 1.2), (0.5, 5.0))]
    segments = [((-2.2, 1.2, 0.5), (-2.2, 1.2, 5.0)), ((-2.2, -2.5, 5.0), (-2.2, 1.2, 5.0)),
                ((-2.2, 1.2, 5.0), (3.5, 1.2, 5.0))]
    for lo, hi in BOXES:
        for axis in range(3):
            a, b = [i for i in range(3) if i != axis]
            for value in (lo[axis], hi[axis]):
                parts.append(face(axis, value, (lo[a], hi[a]), (lo[b], hi[b])))
        corners = np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, -1).T
        for i in range(8):
            for j in range(i + 1, 8):
                if np.sum(corners[i] != corners[j]) == 1:
                    segments.append((corners[i], corners[j]))
    pts = np.concatenate(parts)
    exact = np.zeros(len(pts), bool)
    for a, b in segments:
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        s = np.clip((pts - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
        exact |= np.linalg.norm(pts - (a + s[:, None] * (b - a)), axis=1) < 0.015
    return pts + rng.normal(0, noise, pts.shape), exact


STARTS = [(([0, 1, 0], 1.5), (0.05, 0.0, 0.02)), (([1, 0, 0.5], -1.5), (0.0, 0.04, 0.0)),
          (([0.3, 0.3, 1], 2.0), (-0.04, 0.03, 0.05))]


def initial_view(X_true, axis, angle_deg_, shift):
    """The perturbation S (method.md §5) and the map as the initial camera sees it, S^-1 X_true."""
    S = transform(rotation(axis, np.radians(angle_deg_)), shift)
    S_inv = np.linalg.inv(S)
    return S, (X_true @ S_inv[:3, :3].T + S_inv[:3, 3]).astype(np.float32)


def pose_gap(S_est, S):
    E = np.linalg.inv(S_est) @ S
    return angle_deg(E[:3, :3]), np.linalg.norm(E[:3, 3]) * 100


def test_align_edges_on_the_exact_edges_finds_the_true_pose():
    """The Levenberg-Marquardt machinery (projection, visibility, distance transform, steps):
    with the map's exact creases as edges and events on both sides of every face boundary, it
    comes back from 1.5-2 deg / 4-7 cm to within 0.4 deg / 2 cm (the map's 1 cm noise, and the
    z-buffer keeps only some of the crease points)."""
    import jax.numpy as jnp

    from evloc_jax.geometry.camera import Intrinsics
    from evloc_jax.pose.edge_alignment import EdgeAlignment, align_edges

    room, exact = scene_map(np.random.default_rng(5))
    X_true = room @ R_TRUE.T + T_TRUE
    events = scene_events(two_sided=True)
    n = len(X_true)
    size = 1 << (n - 1).bit_length()
    valid = np.arange(size) < n
    edge_index = np.flatnonzero(exact).astype(np.int32)
    intr = Intrinsics(*np.float32([FX, FY, CX, CY]))
    for (axis, angle), shift in STARTS:
        S, X_init = initial_view(X_true, axis, angle, shift)
        points = np.zeros((size, 3), np.float32)
        points[:n] = X_init
        S_ref, used = align_edges(jnp.eye(4), points, valid, edge_index,
                                  np.ones(len(edge_index), bool), events, intr,
                                  EdgeAlignment(cell=0.06))
        r_deg, t_cm = pose_gap(np.asarray(S_ref, np.float64), S)
        assert r_deg < 0.4 and t_cm < 2.0 and int(used) > 100, (angle, r_deg, t_cm, int(used))


def test_refine_poses_on_a_ray_cast_scene():
    """The whole refinement, edges found by their surface variation: from 1.5-2 deg off, every
    start ends within 1.3 deg / 10 cm of the truth and near the others (the edges found are
    bands about 9 cm wide around each crease, one-sided at a silhouette: the cost's minimum sits
    ~1 deg from the truth in this scene; docs/evaluation.md). Without events it leaves the
    estimate alone."""
    from evloc_jax.pose.edge_alignment import EdgeAlignment, refine_poses

    room, _ = scene_map(np.random.default_rng(5))
    X_true = room @ R_TRUE.T + T_TRUE
    frame = np.zeros((H, W, 2), np.float32)
    frame[scene_events(), 0] = 1.0
    intr = np.array([FX, FY, CX, CY])
    ends = []
    for (axis, angle), shift in STARTS:
        S, X_init = initial_view(X_true, axis, angle, shift)
        before = pose_gap(np.eye(4), S)
        S_ref, used = refine_poses(np.eye(4)[None], [X_init], frame[None], intr[None],
                                   EdgeAlignment(cell=0.06))
        after = pose_gap(S_ref[0], S)
        assert after[0] < 1.3 and after[1] < 10.0 and used[0] > 300, (before, after, used)
        ends.append(S_ref[0] @ np.linalg.inv(S))  # the refined camera, seen from the true one
    for E in ends[1:]:  # the estimates of the true camera agree with each other
        assert angle_deg((np.linalg.inv(ends[0]) @ E)[:3, :3]) < 0.5
    S0 = transform(rotation([0, 1, 0], 0.02), [0.05, 0, 0])
    S_same, used = refine_poses(S0[None], [X_true], np.zeros((1, H, W, 2), np.float32), intr[None],
                                EdgeAlignment(cell=0.06))
    np.testing.assert_allclose(S_same[0], S0, atol=1e-6)
    assert used[0] == 0


def test_edge_alignment_options_and_config_errors():
    from evloc_jax.config import load_config
    from evloc_jax.pose.edge_alignment import EdgeAlignment, refine_poses

    with pytest.raises(ValueError, match="px"):
        EdgeAlignment(px=())
    with pytest.raises(ValueError, match="steps"):
        EdgeAlignment(steps=0)
    with pytest.raises(ValueError, match="variation"):
        EdgeAlignment(variation=0.5)
    with pytest.raises(ValueError, match="refine_poses"):
        refine_poses(np.eye(4)[None], [], np.zeros((1, 4, 4, 2)), np.ones((1, 4)), EdgeAlignment())
    for key, value in [("edge_align.px", "[]"), ("edge_align.px", "[8, -1]"),
                       ("edge_align.steps", "0"), ("edge_align.cell", "0.0"),
                       ("edge_align.variation", "0.4"), ("edge_align.min_points", "0")]:
        with pytest.raises(ValueError, match=key) as err:
            load_config(CONFIG, [f"{key}={value}"])
        assert str(CONFIG) in str(err.value)


@pytest.mark.slow
def test_evaluate_with_edge_alignment_on_a_simulated_sequence(tmp_path):
    """``localize.edge_align`` in ``evaluate`` on the simulator's events (the "small" preset, plain faces):
    a flow predictor that moves every depth pixel only 60 % of the way leaves ~40 % of each
    perturbation after PnP (median ~2 deg here); aligning the map's edges with the events lowers
    the median rotation error (to ~1.6 deg in this scene: the gain depends on the scene, see
    docs/results.md). The PnP columns equal a run without the alignment."""
    import dataclasses

    from conftest import dense_oracle, write_toml
    from evloc_jax.config import load_config
    from evloc_jax.data.synthetic import simulate_sequence
    from evloc_jax.data.synthetic.presets import simulation_config
    from evloc_jax.evaluation import evaluate

    sim = simulation_config("small", {"duration": 1.5, "right_camera": False})
    simulate_sequence(tmp_path / "data", "edges", sim, seed=7)
    data = {"root": str(tmp_path / "data"), "train_sequences": ["edges"], "test_sequence": "edges",
            "margin": 3, "crop": [H, W], "representation": "ts", "batch_size": 4,
            "test_perturbations": ""}
    cfg = load_config(write_toml(tmp_path / "c.toml", {"data": data, "localize": {"iters": 1}}))
    oracle = dense_oracle(cfg.data.max_depth)
    predict = lambda batch: 0.6 * oracle(batch)  # noqa: E731
    plain = evaluate(cfg, predict, overlays=0, progress=False)
    aligned_cfg = dataclasses.replace(cfg, localize=dataclasses.replace(cfg.localize, edge_align=True))
    aligned = evaluate(aligned_cfg, predict, overlays=0, progress=False)
    p, a = plain.records, aligned.records
    assert len(a["id"]) >= 20 and aligned.summary["outliers"] == 0
    np.testing.assert_allclose(a["pnp_r_deg"], p["ref_r_deg"], rtol=1e-6)
    np.testing.assert_allclose(a["pnp_t_cm"], p["ref_t_cm"], rtol=1e-6)
    np.testing.assert_array_equal(p["edge_points"], 0)
    assert np.all(a["edge_points"] > 50)
    pnp_r, ref_r = np.median(p["ref_r_deg"]), np.median(a["ref_r_deg"])
    assert pnp_r > 1.0 and ref_r < 0.9 * pnp_r, (pnp_r, ref_r)
    assert aligned.summary["pnp"]["r_median_deg"] == pytest.approx(pnp_r)
    assert "PnP alone" in aligned.table and "edge-aligned" in aligned.table
    assert "PnP alone" not in plain.table
