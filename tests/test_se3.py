"""se3: Euler/quaternion/matrix conversions, transforms, perturbations, perturbation CSVs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evloc_jax.data.splits import write_perturbations
from evloc_jax.geometry import se3


def np_euler(rx, ry, rz):
    """Independent reference: R = Rz @ Ry @ Rx built from elementary rotations."""
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


@pytest.mark.parametrize("batch", [(), (1,), (3, 2)])
def test_euler_matrix_quaternion_round_trip(batch):
    rng = np.random.default_rng(0)
    euler = rng.uniform([-3.0, -1.5, -3.0], [3.0, 1.5, 3.0], size=batch + (3,)).astype(np.float32)
    R = se3.euler_to_matrix(euler)
    assert R.shape == batch + (3, 3)
    ref = np.array([np_euler(*e) for e in euler.reshape(-1, 3)]).reshape(batch + (3, 3))
    np.testing.assert_allclose(R, ref, atol=2e-6)
    np.testing.assert_allclose(se3.matrix_to_euler(R), euler, atol=2e-5)
    q = se3.matrix_to_quaternion(R)
    assert q.shape == batch + (4,)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-6)
    assert np.all(np.asarray(q)[..., 0] >= 0)
    np.testing.assert_allclose(se3.quaternion_to_matrix(q), R, atol=3e-6)


def test_quaternion_known_values_and_all_branches():
    theta = 0.7
    q = se3.matrix_to_quaternion(np_euler(0.0, 0.0, theta).astype(np.float32))
    np.testing.assert_allclose(q, [np.cos(theta / 2), 0, 0, np.sin(theta / 2)], atol=1e-6)
    # Rotations by ~pi about each axis exercise the x, y, z pivots of Shepperd's method.
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = np.pi - 1e-3
        R = np_euler(*e)
        qq = np.asarray(se3.matrix_to_quaternion(R))
        expected = np.zeros(4)
        expected[0], expected[1 + axis] = np.cos(e[axis] / 2), np.sin(e[axis] / 2)
        np.testing.assert_allclose(qq, expected, atol=1e-6)
        np.testing.assert_allclose(se3.quaternion_to_matrix(qq), R, atol=1e-6)


def test_transforms_compose_invert_apply():
    rng = np.random.default_rng(1)
    params = rng.uniform(-1, 1, size=(5, 6))
    T = np.asarray(se3.params_to_transform(params.astype(np.float32)), np.float64)
    # S = Trans(t) @ R(euler): the rotation part is R, the translation part is t.
    np.testing.assert_allclose(T[:, :3, 3], params[:, :3], atol=1e-6)
    np.testing.assert_allclose(T[:, :3, :3], [np_euler(*p[3:]) for p in params], atol=1e-6)
    np.testing.assert_allclose(se3.transform_to_params(T), params, atol=1e-5)
    np.testing.assert_allclose(se3.compose(T, se3.invert_transform(T)), np.broadcast_to(np.eye(4), T.shape), atol=1e-5)
    np.testing.assert_allclose(se3.invert_transform(T), np.linalg.inv(T), atol=1e-5)
    X = rng.normal(size=(5, 7, 3))
    Xh = np.concatenate([X, np.ones((5, 7, 1))], -1)
    ref = np.einsum("bij,bnj->bni", T, Xh)[..., :3]
    np.testing.assert_allclose(se3.transform_points(T, X), ref, atol=1e-5)
    assert se3.make_transform(np.eye(3), np.zeros((2, 3))).shape == (2, 4, 4)


def test_sample_perturbation_ranges():
    keys = jax.random.split(jax.random.PRNGKey(0), 2000)
    max_rot = np.deg2rad(5.0)
    S = jax.vmap(lambda k: se3.sample_perturbation(k, max_rot, 0.5))(keys)
    assert S.shape == (2000, 4, 4) and S.dtype == jnp.float32
    p = np.asarray(se3.transform_to_params(S))
    assert np.all(np.abs(p[:, :2]) <= 0.5) and np.abs(p[:, :2]).max() > 0.49
    assert np.all(np.abs(p[:, 2]) <= 0.1) and np.abs(p[:, 2]).max() > 0.098
    assert np.all(np.abs(p[:, 3:]) <= max_rot + 1e-6) and np.abs(p[:, 3:]).max() > 0.98 * max_rot
    assert abs(p[:, 0].mean()) < 0.03  # uniform, centred
    # A small max_trans caps z as well: tz in +-min(max_trans, max_z).
    p2 = np.asarray(se3.transform_to_params(jax.vmap(lambda k: se3.sample_perturbation(k, 0.0, 0.05))(keys)))
    assert np.abs(p2[:, 2]).max() <= 0.05 and np.abs(p2[:, 3:]).max() < 1e-6
    # Same key, same sample; different keys differ.
    np.testing.assert_allclose(se3.sample_perturbation(keys[3], max_rot, 0.5), S[3], atol=1e-7)
    assert not np.allclose(S[3], S[4])
    with pytest.raises(ValueError, match="max_trans"):
        se3.sample_perturbation(keys[0], 0.1, -1.0)


def test_check_se3_rejects_bad_matrices():
    good = np.asarray(se3.params_to_transform(np.array([0.1, 0.2, 0.3, 0.1, -0.2, 0.3])))
    se3.check_se3(good)
    scaled = good.copy()
    scaled[:3, :3] *= 1.1
    with pytest.raises(ValueError, match="orthonormal"):
        se3.invert_transform(scaled)
    reflect = good.copy()
    reflect[:3, 0] *= -1
    with pytest.raises(ValueError, match="det"):
        se3.check_se3(reflect)
    nan = good.copy()
    nan[0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        se3.check_se3(nan)
    with pytest.raises(ValueError, match="last row"):
        se3.check_se3(np.ones((4, 4)))
    with pytest.raises(ValueError, match="shape"):
        se3.check_se3(np.eye(3))
    # Inside jit the value checks are skipped (no error, no host sync).
    jax.jit(se3.invert_transform)(scaled)


def test_authors_csv_loads(shared_file):
    m3ed = se3.read_perturbations(shared_file("data/init_poses/m3ed_falcon_indoor_flight_3_5.00_0.50.csv"))
    mvsec = se3.read_perturbations(shared_file("data/init_poses/mvsec_indoor_flying3_5.00_0.50.csv"))
    assert m3ed.shape == (420, 6) and mvsec.shape == (610, 6) and m3ed.dtype == np.float64
    # First row of the file, read independently.
    lines = shared_file("data/init_poses/m3ed_falcon_indoor_flight_3_5.00_0.50.csv").read_text().splitlines()
    first = np.array(lines[1].split(","), float)
    np.testing.assert_array_equal(m3ed[0], first[1:])
    for p in (m3ed, mvsec):  # the authors' sets: 5 deg, 0.5 m, z within 10 cm
        assert np.abs(p[:, :2]).max() <= 0.5 and np.abs(p[:, 2]).max() <= 0.1
        assert np.abs(p[:, 3:]).max() <= np.deg2rad(5.0) + 1e-9


def test_csv_round_trip_and_errors(tmp_path, shared_file):
    params = se3.read_perturbations(shared_file("data/init_poses/m3ed_falcon_indoor_flight_3_5.00_0.50.csv"))
    out = tmp_path / "sub" / "p.csv"
    write_perturbations(out, params)
    np.testing.assert_array_equal(se3.read_perturbations(out), params)
    assert [p.name for p in out.parent.iterdir()] == ["p.csv"]  # no temporary left behind
    assert out.read_text().splitlines()[0] == "id,tx,ty,tz,rx,ry,rz"
    # Rows out of id order are returned in id order.
    shuffled = tmp_path / "s.csv"
    shuffled.write_text("id,tx,ty,tz,rx,ry,rz\n1,1,1,1,1,1,1\n0,0,0,0,0,0,0\n")
    np.testing.assert_array_equal(se3.read_perturbations(shuffled)[:, 0], [0, 1])
    bad = tmp_path / "bad.csv"
    bad.write_text("id,x,y\n0,1,2\n")
    with pytest.raises(ValueError, match="header"):
        se3.read_perturbations(bad)
    bad.write_text("id,tx,ty,tz,rx,ry,rz\n0,0,0,0,0,0,0\n0,1,1,1,1,1,1\n")
    with pytest.raises(ValueError, match="ids"):
        se3.read_perturbations(bad)
    bad.write_text("id,tx,ty,tz,rx,ry,rz\n0,0,0,0,0,0\n")
    with pytest.raises(ValueError, match="7 numbers"):
        se3.read_perturbations(bad)
    with pytest.raises(FileNotFoundError):
        se3.read_perturbations(tmp_path / "missing.csv")
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        write_perturbations(out, np.zeros((3, 5)))
