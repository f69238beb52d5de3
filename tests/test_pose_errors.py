"""pose errors (method.md §11): exact metric and the release's reference metric."""

import jax
import numpy as np
import pytest

from evloc_jax.geometry import se3
from evloc_jax.pose.errors import pose_error, rotation_angle

CSV = "data/init_poses/m3ed_falcon_indoor_flight_3_5.00_0.50.csv"


def test_perfect_estimate_scores_zero_with_exact():
    S = se3.params_to_transform(np.array([[0.3, -0.2, 0.05, 0.05, -0.08, 0.02], [0, 0, 0, 0, 0, 0]], np.float32))
    t, r = pose_error(S, S)
    assert t.shape == (2,) and r.shape == (2,)
    assert np.all(np.asarray(t) < 1e-4) and np.all(np.asarray(r) < 1e-3)


def test_known_errors():
    S_true = np.asarray(se3.params_to_transform(np.array([0.2, 0.1, -0.05, 0.03, 0.02, -0.04])), np.float64)
    # S_true = S_est @ D with D a 7 cm shift and a 3 deg turn about an oblique axis.
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    a = np.deg2rad(3.0)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    Rd = np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K  # Rodrigues
    D = np.eye(4)
    D[:3, :3], D[:3, 3] = Rd, [0.0, 0.07, 0.0]
    S_est = S_true @ np.linalg.inv(D)
    t, r = pose_error(S_est, S_true, metric="exact")
    np.testing.assert_allclose(t, 7.0, rtol=1e-4)
    np.testing.assert_allclose(r, 3.0, rtol=1e-4)
    # Tiny and near-pi angles stay accurate (atan2 form).
    with jax.enable_x64(True):
        for ang in (1e-4, np.pi - 1e-4):
            Rz = se3.euler_to_matrix(np.array([0.0, 0.0, ang]))
            np.testing.assert_allclose(rotation_angle(Rz), ang, rtol=1e-9)


def test_reference_metric_reproduces_the_published_offset(shared_file):
    S = np.asarray(se3.params_to_transform(se3.read_perturbations(shared_file(CSV))), np.float64)
    t, r = pose_error(S, S, metric="reference")
    t, r = np.asarray(t), np.asarray(r)
    assert t.shape == (420,)
    assert abs(t.mean() - 2.74) < 0.005 and abs(np.median(t) - 2.58) < 0.005  # method.md §11
    assert r.max() < 1e-3  # the conjugated quaternion is an exact inverse rotation
    # Independent expectation: |(I - R) t| per sample.
    rotated = np.einsum("nij,nj->ni", S[:, :3, :3], S[:, :3, 3])
    np.testing.assert_allclose(t, 100 * np.linalg.norm(S[:, :3, 3] - rotated, axis=1), rtol=1e-4, atol=1e-4)


def test_initial_errors_of_the_authors_test_set(shared_file):
    S = se3.params_to_transform(se3.read_perturbations(shared_file(CSV)))
    t, r = pose_error(np.eye(4, dtype=np.float32), S)  # the initial pose: no correction at all
    assert abs(float(np.mean(t)) - 40.3) < 0.1  # method.md §11: 40.3 cm / 4.91 deg
    assert abs(float(np.mean(r)) - 4.91) < 0.01


def test_bad_input():
    S = np.eye(4)
    with pytest.raises(ValueError, match="metric"):
        pose_error(S, S, metric="approx")
    bad = np.eye(4)
    bad[:3, :3] *= 2
    with pytest.raises(ValueError, match="S_est"):
        pose_error(bad, S)
    with pytest.raises(ValueError, match="S_true"):
        pose_error(S, np.full((4, 4), np.nan))
