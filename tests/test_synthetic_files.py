"""Written sequences: determinism, the exact M3ED keys and dtypes, indices, frames, bad input."""

import hashlib

import h5py
import numpy as np
import pytest

from evloc_jax import cli
from evloc_jax.data.pcd import read_pcd
from evloc_jax.data.synthetic import SimulationConfig, build_world, simulate_sequence
from evloc_jax.data.synthetic import sequence as sequence_mod

TINY = SimulationConfig(width=64, height=48, duration=0.3, map_spacing=0.15)


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("seq")
    return simulate_sequence(out, "tiny", TINY, seed=1)


def _md5(p):
    return hashlib.md5(p.read_bytes()).hexdigest()


def test_same_seed_gives_byte_identical_files(seq, tmp_path):
    again = simulate_sequence(tmp_path, "tiny", TINY, seed=1)
    for a, b in zip(seq, again):
        assert _md5(a) == _md5(b), a.name
    other = simulate_sequence(tmp_path / "other", "tiny", TINY, seed=2)
    assert _md5(other.data) != _md5(seq.data)


def _tree(f):
    out = {}
    f.visititems(lambda name, obj: out.__setitem__(name, obj.dtype) if isinstance(obj, h5py.Dataset) else None)
    return out


def test_files_have_exactly_the_m3ed_keys_and_dtypes(seq):
    calib = {"intrinsics": np.float64, "distortion_coeffs": np.float64, "resolution": np.int64,
             "T_to_prophesee_left": np.float64, "distortion_model": str, "camera_model": str}
    expected = {}
    for cam in ("left", "right"):
        expected.update({f"prophesee/{cam}/x": np.uint16, f"prophesee/{cam}/y": np.uint16,
                         f"prophesee/{cam}/t": np.int64, f"prophesee/{cam}/p": np.int8,
                         f"prophesee/{cam}/ms_map_idx": np.uint64})
        expected.update({f"prophesee/{cam}/calib/{k}": v for k, v in calib.items()})
    expected.update({f"ovc/left/calib/{k}": v for k, v in calib.items()})
    expected.update({"ouster/calib/T_to_prophesee_left": np.float64, "ovc/left/data": np.uint8,
                     "ovc/ts": np.int64, "ovc/ts_map_prophesee_left_t": np.uint64})
    with h5py.File(seq.data) as f:
        tree = _tree(f)
        assert set(tree) == set(expected)
        for k, v in expected.items():
            if v is str:
                assert h5py.check_string_dtype(tree[k]) is not None, k
            else:
                assert tree[k] == np.dtype(v), k
        for k in ("x", "y", "t", "p"):
            ds = f[f"prophesee/left/{k}"]
            assert ds.compression == "lzf" and ds.chunks is not None
        assert f["prophesee/left/calib/distortion_model"][()].decode() == "radtan"
        assert f["prophesee/left/calib/camera_model"][()].decode() == "pinhole"
        np.testing.assert_array_equal(f["prophesee/left/calib/resolution"][()], [64, 48])
        np.testing.assert_allclose(f["prophesee/left/calib/intrinsics"][()], TINY.intrinsics)
        assert f["ovc/left/data"].shape == (4, 48, 64, 1)
        p = f["prophesee/left/p"][()]
        assert set(np.unique(p)) <= {0, 1}
        assert f["prophesee/left/x"][()].max() < 64 and f["prophesee/left/y"][()].max() < 48
    with h5py.File(seq.pose_gt) as f:
        assert _tree(f) == {"Ln_T_L0": np.float64, "Cn_T_C0": np.float64, "ts": np.int64,
                            "ts_map_prophesee_left": np.uint64}
        np.testing.assert_array_equal(f["ts"][()], [0, 100_000, 200_000, 300_000])
        assert f["Ln_T_L0"].shape == (4, 4, 4)
    raw = seq.global_pcd.read_bytes()
    assert b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n" in raw and b"DATA binary\n" in raw


def test_event_indices_are_first_event_at_or_after(seq):
    with h5py.File(seq.data) as f, h5py.File(seq.pose_gt) as g:
        t = f["prophesee/left/t"][()]
        assert t.size > 100 and np.all(np.diff(t) >= 0) and t[0] > 0 and t[-1] <= 300_000
        ms = f["prophesee/left/ms_map_idx"][()]
        assert len(ms) == 301
        np.testing.assert_array_equal(ms, np.searchsorted(t, np.arange(301) * 1000, side="left"))
        ts = g["ts"][()]
        np.testing.assert_array_equal(g["ts_map_prophesee_left"][()], np.searchsorted(t, ts, side="left"))
        np.testing.assert_array_equal(f["ovc/ts_map_prophesee_left_t"][()], np.searchsorted(t, f["ovc/ts"][()]))
        tr = f["prophesee/right/t"][()]
        np.testing.assert_array_equal(f["prophesee/right/ms_map_idx"][()],
                                      np.searchsorted(tr, np.arange(301) * 1000))


def test_frames_chain_map_to_the_rendering_camera(seq):
    """camera points = T_to_prophesee_left @ Ln_T_L0[i] @ X_L0 equal the rendering camera's view."""
    world = build_world(TINY, 1)
    with h5py.File(seq.data) as f, h5py.File(seq.pose_gt) as g:
        T_C_L = f["ouster/calib/T_to_prophesee_left"][()]
        T_L_R = f["prophesee/right/calib/T_to_prophesee_left"][()]
        Ln = g["Ln_T_L0"][()]
        Cn = g["Cn_T_C0"][()]
        ts = g["ts"][()]
    assert not np.allclose(T_C_L, np.eye(4))
    # LiDAR x (forward) is the camera's z (forward), LiDAR z (up) is the camera's -y
    assert T_C_L[2, 0] > 0.99 and T_C_L[1, 2] < -0.99
    np.testing.assert_allclose(Ln[0], np.eye(4), atol=1e-12)
    X_W = np.array([[0.3, -0.2, 0.1], [1.0, 0.5, -0.4], [-1.2, 0.7, 0.3]])
    T_W_C = world.flight.camera_poses(ts * 1e-6)
    T_W_L0 = T_W_C[0] @ T_C_L
    X_L0 = (X_W - T_W_L0[:3, 3]) @ T_W_L0[:3, :3]
    for i in range(len(ts)):
        got = (T_C_L @ Ln[i] @ np.c_[X_L0, np.ones(3)].T).T[:, :3]
        want = (np.linalg.inv(T_W_C[i]) @ np.c_[X_W, np.ones(3)].T).T[:, :3]
        np.testing.assert_allclose(got, want, atol=1e-9)
        np.testing.assert_allclose(Cn[i], T_C_L @ Ln[i] @ np.linalg.inv(T_C_L), atol=1e-9)
        right = (np.linalg.inv(T_L_R) @ np.c_[got, np.ones(3)].T).T[:, :3]
        want_r = (np.linalg.inv(T_W_C[i] @ world.T_Cl_Cr) @ np.c_[X_W, np.ones(3)].T).T[:, :3]
        np.testing.assert_allclose(right, want_r, atol=1e-9)
    # the map lies on the scene's surfaces and the method.md §2 crop box keeps what the camera sees
    pts = read_pcd(seq.global_pcd).astype(np.float64)
    assert pts.shape[0] > 1000
    X_Li = (Ln[2][:3, :3] @ pts.T).T + Ln[2][:3, 3]
    crop = (X_Li[:, 0] > -1) & (X_Li[:, 0] < 10) & (X_Li[:, 1] > -5) & (X_Li[:, 1] < 5)
    X_C = (T_C_L[:3, :3] @ X_Li[crop].T).T + T_C_L[:3, 3]
    fx, fy, cx, cy = TINY.intrinsics
    z = X_C[:, 2]
    u, v = fx * X_C[:, 0] / z + cx, fy * X_C[:, 1] / z + cy
    in_view = (z > 0.1) & (u >= 0) & (u < 64) & (v >= 0) & (v < 48)
    assert in_view.sum() > 200


def test_gt_offset_knob_moves_labels_but_not_the_first(tmp_path):
    cfg = SimulationConfig(width=32, height=24, duration=0.3, right_camera=False, grayscale=False,
                           gt_offset_deg=2.0, gt_offset_m=0.05, map_spacing=0.3)
    world = build_world(cfg, 1)
    paths = simulate_sequence(tmp_path, "off", cfg, seed=1)
    with h5py.File(paths.pose_gt) as g:
        Cn, ts = g["Cn_T_C0"][()], g["ts"][()]
    T_W_C = world.flight.camera_poses(ts * 1e-6)
    true = np.linalg.inv(T_W_C) @ T_W_C[0]
    D = Cn @ np.linalg.inv(true)  # the label offset, in the current camera frame
    np.testing.assert_allclose(D[0], np.eye(4), atol=1e-9)
    ang = np.degrees(np.arccos(np.clip((np.trace(D[1:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert np.all(ang > 0.01) and np.all(ang < 2.0 * np.sqrt(3) + 1e-6)
    assert np.all(np.abs(D[1:, :3, 3]) <= 0.05 + 1e-12) and np.any(np.abs(D[1:, :3, 3]) > 1e-3)


@pytest.mark.parametrize("kw, word", [
    (dict(duration=0.0), "duration"),
    (dict(map_spacing=-0.05), "map_spacing"),
    (dict(width=0), "resolution"),
    (dict(height=-4), "resolution"),
    (dict(contrast=0.0), "contrast"),
])
def test_impossible_settings_raise(kw, word):
    with pytest.raises(ValueError, match=word):
        SimulationConfig(**kw)


def test_trajectory_leaving_the_room_raises_before_writing(tmp_path):
    out = tmp_path / "never"
    cfg = SimulationConfig(width=32, height=24, duration=1.0, orbit_radius=6.0, room_size=(6.0, 6.0, 3.0))
    with pytest.raises(ValueError, match="leaves the free space"):
        simulate_sequence(out, "x", cfg, seed=0)
    assert not out.exists()
    assert cli.main(["simulate", "--out", str(out), "--set", "duration=0"]) == 2
    assert not out.exists()


def test_interrupted_run_leaves_no_files(tmp_path, monkeypatch):
    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(sequence_mod, "write_pcd", boom)  # dies after both h5 files
    cfg = SimulationConfig(width=32, height=24, duration=0.2, right_camera=False, grayscale=False)
    with pytest.raises(KeyboardInterrupt):
        simulate_sequence(tmp_path, "cut", cfg, seed=0)
    assert list(tmp_path.iterdir()) == []


def test_the_m3ed_reader_reads_a_simulated_sequence(seq):
    """The M3ED reader takes the files unchanged: calib, windows, local maps, frames."""
    from evloc_jax.data import m3ed
    s = m3ed.M3EDSequence(seq.data.parent, "tiny")
    try:
        assert s.num_poses == 4
        cal = s.calib("right")
        np.testing.assert_allclose(cal.intrinsics, TINY.intrinsics)
        win = s.event_window(2, "left")
        with h5py.File(seq.data) as f:
            t = f["prophesee/left/t"][()]
        n_expected = int(((t > 100_000) & (t <= 200_000)).sum())  # method.md §1: (t_i - 100 ms, t_i]
        assert len(win.t) == n_expected
        local = s.local_map(2, "left")
        world = build_world(TINY, 1)
        T_W_C = world.flight.camera_poses(np.array([0.0, 0.2]))
        X_L0 = read_pcd(seq.global_pcd).astype(np.float64)
        X_W = X_L0 @ (T_W_C[0] @ world.T_C_L)[:3, :3].T + (T_W_C[0] @ world.T_C_L)[:3, 3]
        T_L2_W = np.linalg.inv(T_W_C[1] @ world.T_C_L)  # the true LiDAR frame at pose 2
        X_L2 = X_W @ T_L2_W[:3, :3].T + T_L2_W[:3, 3]
        keep = (X_L2[:, 0] > -1) & (X_L2[:, 0] < 10) & (X_L2[:, 1] > -5) & (X_L2[:, 1] < 5)
        want = X_L2[keep] @ world.T_C_L[:3, :3].T + world.T_C_L[:3, 3]
        assert local.shape == want.shape and 0 < len(want) < len(X_L0)
        np.testing.assert_allclose(local, want, atol=1e-4)
        assert s.has_grayscale("left")
        assert s.grayscale(2).size == 48 * 64
    finally:
        s.close()
