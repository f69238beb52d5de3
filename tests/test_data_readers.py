"""M3ED / MVSEC / PCD readers against files written here with plain h5py and bytes."""

from __future__ import annotations

import struct

import h5py
import numpy as np
import pytest

from conftest import KALIBR, write_tiny_m3ed, write_tiny_mvsec
from evloc_jax.data.m3ed import M3EDSequence
from evloc_jax.data.mvsec import MVSECSequence, parse_kalibr_yaml, voxel_downsample
from evloc_jax.data.pcd import _lzf_decompress, read_pcd, read_pcd_fields, write_pcd


def test_m3ed_windows_poses_intrinsics(tmp_path):
    d = write_tiny_m3ed(tmp_path)
    seq = M3EDSequence(tmp_path, "tiny")
    assert seq.num_poses == 10
    np.testing.assert_array_equal(seq.ts, d["ts"])
    np.testing.assert_array_equal(seq.Ln_T_L0, d["Ln_T_L0"])
    c = seq.calib("left")
    np.testing.assert_array_equal(c.intrinsics, [50, 51, 32, 24])
    assert (c.width, c.height, c.distortion_model) == (64, 48, "radtan")
    np.testing.assert_array_equal(seq.calib("right").intrinsics, [51, 52, 33, 25])
    for i in (0, 3, 9):
        w = seq.event_window(i, "left")
        sel = (d["t"] > d["ts"][i] - 100_000) & (d["t"] <= d["ts"][i])
        np.testing.assert_array_equal(w.t, d["t"][sel])
        np.testing.assert_array_equal(w.x, d["x"][sel])
        np.testing.assert_array_equal(w.y, d["y"][sel])
        np.testing.assert_array_equal(w.p, d["p"][sel])
    # a window boundary exactly on an event time: (t0, t1] excludes t0, includes t1
    t_a, t_b = int(d["t"][100]), int(d["t"][200])
    w = seq.events_between(t_a, t_b)
    np.testing.assert_array_equal(w.t, d["t"][(d["t"] > t_a) & (d["t"] <= t_b)])


def test_m3ed_local_maps_left_and_right(tmp_path):
    d = write_tiny_m3ed(tmp_path)
    seq = M3EDSequence(tmp_path, "tiny")
    i = 4
    P = d["pts"].astype(np.float64)
    T = d["Ln_T_L0"][i]
    PL = np.array([T[:3, :3] @ q + T[:3, 3] for q in P])  # slow reference, one point at a time
    keep = (PL[:, 0] > -1) & (PL[:, 0] < 10) & (PL[:, 1] > -5) & (PL[:, 1] < 5)
    left = np.array([d["T_left_lidar"][:3, :3] @ q + d["T_left_lidar"][:3, 3] for q in PL[keep]])
    np.testing.assert_allclose(seq.local_map(i, "left"), left, atol=1e-5)
    T_right_left = np.linalg.inv(d["T_left_right"])
    right = left @ T_right_left[:3, :3].T + T_right_left[:3, 3]
    np.testing.assert_allclose(seq.local_map(i, "right"), right, atol=1e-5)
    # a right-camera point taken to the left frame by T_to_prophesee_left gives the left point
    back = right @ d["T_left_right"][:3, :3].T + d["T_left_right"][:3, 3]
    np.testing.assert_allclose(back, left, atol=1e-5)


def test_m3ed_grayscale_nearest(tmp_path):
    write_tiny_m3ed(tmp_path)
    seq = M3EDSequence(tmp_path, "tiny")
    img = seq.grayscale(3)  # pose time 350 ms -> nearest OVC frame 250 ms (index 1)
    ref = np.arange(5 * 8 * 12, dtype=np.uint8).reshape(5, 8, 12)[1]
    np.testing.assert_array_equal(img, ref)
    assert seq.grayscale(6).tolist() == np.arange(480, dtype=np.uint8).reshape(5, 8, 12)[3].tolist()


def test_m3ed_bad_input(tmp_path):
    write_tiny_m3ed(tmp_path)
    with pytest.raises(FileNotFoundError, match="nothere_data.h5"):
        M3EDSequence(tmp_path, "nothere")
    seq = M3EDSequence(tmp_path, "tiny")
    with pytest.raises(ValueError, match="pose index 10 is out of range"):
        seq.event_window(10)
    with pytest.raises(ValueError, match="camera must be"):
        seq.calib("middle")
    seq.close()
    with h5py.File(tmp_path / "tiny_data.h5", "a") as f:
        del f["ouster/calib/T_to_prophesee_left"]
    seq = M3EDSequence(tmp_path, "tiny")
    with pytest.raises(KeyError, match=r"tiny_data.h5.*ouster/calib/T_to_prophesee_left"):
        seq.local_map(0)
    seq.close()
    # a truncated file: a clear error naming it
    raw = (tmp_path / "tiny_pose_gt.h5").read_bytes()
    (tmp_path / "tiny_pose_gt.h5").write_bytes(raw[: len(raw) // 3])
    with pytest.raises(ValueError, match="tiny_pose_gt.h5.*truncated"):
        M3EDSequence(tmp_path, "tiny")


def test_m3ed_truncated_data_file_and_missing_map(tmp_path):
    write_tiny_m3ed(tmp_path)
    raw = (tmp_path / "tiny_data.h5").read_bytes()
    (tmp_path / "tiny_data.h5").write_bytes(raw[: len(raw) // 2])
    seq = M3EDSequence(tmp_path, "tiny")  # the data file is opened on first use
    with pytest.raises(ValueError, match="tiny_data.h5.*truncated"):
        seq.event_window(3)
    (tmp_path / "tiny_global.pcd").unlink()
    with pytest.raises(FileNotFoundError, match="tiny_global.pcd"):
        M3EDSequence(tmp_path, "tiny")


def test_pcd_ascii_binary_compressed(tmp_path):
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    inten = rng.uniform(size=50).astype(np.float32)
    for kind in ("ascii", "binary"):
        write_pcd(tmp_path / f"a_{kind}.pcd", pts, intensity=inten, data=kind)
        np.testing.assert_allclose(read_pcd(tmp_path / f"a_{kind}.pcd"), pts, rtol=1e-6)
        np.testing.assert_allclose(read_pcd_fields(tmp_path / f"a_{kind}.pcd")["intensity"], inten,
                                   rtol=1e-6)
    # binary_compressed, column-major, written by hand with an all-literal LZF stream
    raw = b"".join(np.ascontiguousarray(pts[:, k]).tobytes() for k in range(3))
    lzf = b"".join(bytes([len(raw[i:i + 32]) - 1]) + raw[i:i + 32] for i in range(0, len(raw), 32))
    head = (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 50\nHEIGHT 1\n"
            b"POINTS 50\nDATA binary_compressed\n")
    (tmp_path / "c.pcd").write_bytes(head + struct.pack("<II", len(lzf), len(raw)) + lzf)
    np.testing.assert_array_equal(read_pcd(tmp_path / "c.pcd"), pts)
    # a back reference: "abc" then copy 6 bytes from distance 3 -> "abcabcabc"
    assert _lzf_decompress(bytes([2]) + b"abc" + bytes([(4 << 5) | 0, 2]), 9) == b"abcabcabc"
    (tmp_path / "t.pcd").write_bytes((tmp_path / "a_binary.pcd").read_bytes()[:-40])
    with pytest.raises(ValueError, match="truncated"):
        read_pcd(tmp_path / "t.pcd")



def test_binary_pcd_bytes_and_round_trip(tmp_path):
    """The exact bytes of a binary x y z PCD (the simulator's maps are written so): the v0.7
    header, then little-endian float32 rows; float64 input is rounded to float32."""
    pts = np.array([[1.0, -2.5, 3.25], [0.1, 1e-3, -7.0]])
    write_pcd(tmp_path / "m.pcd", pts)
    head = (b"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\n"
            b"TYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\n"
            b"DATA binary\n")
    body = b"".join(struct.pack("<fff", *row) for row in pts)
    assert (tmp_path / "m.pcd").read_bytes() == head + body
    back = read_pcd(tmp_path / "m.pcd")
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back, pts.astype(np.float32))
    write_pcd(tmp_path / "e.pcd", np.zeros((0, 3)))
    assert (tmp_path / "e.pcd").read_bytes() == head.replace(b" 2\n", b" 0\n")
    assert read_pcd(tmp_path / "e.pcd").shape == (0, 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e.pcd", "m.pcd"]


def test_failed_pcd_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    from evloc_jax.data import pcd

    old = np.ones((3, 3))
    write_pcd(tmp_path / "m.pcd", old)
    before = (tmp_path / "m.pcd").read_bytes()
    with pytest.raises(ValueError, match="'bogus'"):
        write_pcd(tmp_path / "m.pcd", np.zeros((5, 3)), data="bogus")

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(pcd.np, "savetxt", boom)
    with pytest.raises(OSError, match="disk full"):
        write_pcd(tmp_path / "m.pcd", np.zeros((5, 3)), data="ascii")
    assert [p.name for p in tmp_path.iterdir()] == ["m.pcd"]
    assert (tmp_path / "m.pcd").read_bytes() == before

def test_voxel_downsample_against_loop():
    rng = np.random.default_rng(2)
    pts = rng.uniform(-1, 1, (400, 3))
    out = voxel_downsample(pts, 0.5)
    groups = {}
    for q in pts:  # slow reference
        groups.setdefault(tuple(np.floor(q / 0.5).astype(int)), []).append(q)
    ref = np.array([np.mean(groups[k], axis=0) for k in sorted(groups)])
    np.testing.assert_allclose(out, ref, atol=1e-6)


def test_kalibr_subset(tmp_path):
    from evloc_jax.data.mvsec import read_kalibr_calib

    (tmp_path / "c.yaml").write_text(KALIBR)
    calib = read_kalibr_calib(tmp_path / "c.yaml")
    np.testing.assert_array_equal(calib["T_cam_lidar"][:3, 3], [0.01, 0.02, 0.03])
    assert calib["resolution"] == (346, 260) and calib["distortion_model"] == "equidistant"
    with pytest.raises(KeyError, match="no key 'distortion_coeffs'"):
        read_kalibr_calib(tmp_path / "c.yaml", "cam1")
    with pytest.raises(KeyError, match="no camera block 'cam2'"):
        read_kalibr_calib(tmp_path / "c.yaml", "cam2")
    assert parse_kalibr_yaml(KALIBR)["cam1"]["intrinsics"] == [1, 2, 3, 4]
    c = parse_kalibr_yaml(KALIBR)["cam0"]
    assert c["intrinsics"] == [226.38, 226.15, 173.64, 133.73]
    assert c["resolution"] == [346, 260] and c["distortion_model"] == "equidistant"
    assert np.asarray(c["T_cam_imu"]).shape == (4, 4) and c["T_cam_imu"][0][3] == 0.1


def test_mvsec_events_poses_map(tmp_path):
    d = write_tiny_mvsec(tmp_path)
    t0, ev, pose_ts, T_world_cam, T_cam_lidar, scans = (
        d[k] for k in ("t0", "ev", "pose_ts", "T_world_cam", "T_cam_lidar", "scans"))
    seq = MVSECSequence(tmp_path / "fly_data.hdf5", tmp_path / "fly_gt.hdf5",
                        T_cam_lidar=T_cam_lidar, voxel=0.0, coarse_step=64)
    assert seq.num_poses == 6
    i = 3
    w = seq.event_window(i)
    t_us = np.round((ev[:, 2] - t0) * 1e6).astype(np.int64)
    end = round((pose_ts[i] - t0) * 1e6)
    sel = (t_us > end - 100_000) & (t_us <= end)
    np.testing.assert_array_equal(w.t, t_us[sel])
    np.testing.assert_array_equal(w.x, ev[sel, 0])
    np.testing.assert_array_equal(w.p, (ev[sel, 3] > 0).astype(np.int8))
    # map: each scan point through the pose of its own time and the extrinsic
    ref = []
    for s, k in ((0, 0), (2, 4)):
        for q in scans[s][np.isfinite(scans[s, :, 0]), :3]:
            ref.append((T_world_cam[k] @ T_cam_lidar @ np.r_[q, 1.0])[:3])
    np.testing.assert_allclose(np.sort(seq.world_map(), 0), np.sort(np.array(ref), 0), atol=1e-5)
    local = seq.local_map(2)
    ref_cam = np.array([(np.linalg.inv(T_world_cam[2]) @ np.r_[q, 1])[:3] for q in ref])
    lidar = ref_cam @ np.linalg.inv(T_cam_lidar)[:3, :3].T + np.linalg.inv(T_cam_lidar)[:3, 3]
    keep = (lidar[:, 0] > -1) & (lidar[:, 0] < 10) & (lidar[:, 1] > -5) & (lidar[:, 1] < 5)
    np.testing.assert_allclose(np.sort(local, 0), np.sort(ref_cam[keep], 0), atol=1e-5)
    seq2 = MVSECSequence(tmp_path / "fly_data.hdf5", tmp_path / "fly_gt.hdf5")
    with pytest.raises(ValueError, match="extrinsic"):
        seq2.world_map()


def test_mvsec_undistortion_round_trip():
    import cv2

    from evloc_jax.data.mvsec import DEFAULT_DISTORTION, DEFAULT_INTRINSICS, undistort_events

    fx, fy, cx, cy = DEFAULT_INTRINSICS
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    rng = np.random.default_rng(5)
    und = rng.uniform([40, 30], [300, 230], (50, 2))
    norm = np.stack([(und[:, 0] - cx) / fx, (und[:, 1] - cy) / fy], 1).reshape(-1, 1, 2)
    dist = cv2.fisheye.distortPoints(norm, K, np.asarray(DEFAULT_DISTORTION)).reshape(-1, 2)
    back = undistort_events(dist, DEFAULT_INTRINSICS, DEFAULT_DISTORTION, "equidistant")
    np.testing.assert_allclose(back, und, atol=1e-3)


def test_m3ed_empty_window(tmp_path):
    write_tiny_m3ed(tmp_path, n_events=20)
    seq = M3EDSequence(tmp_path, "tiny")
    w = seq.events_between(2_000_000, 2_100_000)  # after the last event
    assert len(w.t) == 0 and w.x.dtype == np.int32 and w.t.dtype == np.int64
