"""Sample assembly: augmentation consistency, crop, splits, perturbation CSVs, bad views."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import data_config
from evloc_jax.data import augment
from evloc_jax.data.samples import EmptyViewError, SampleSource, assemble
from evloc_jax.data.splits import load_test_perturbations, pose_range, train_ids, train_perturbation

H, W = 40, 64
# the method.md §5 perturbation box of _cfg: tx, ty (m), tz (m, |tz| <= 0.1), rx, ry, rz (rad)
BOX = np.array([0.5, 0.5, 0.1, *np.deg2rad([5.0] * 3)])


def _points(n=1500, seed=0):
    rng = np.random.default_rng(seed)
    z = rng.uniform(2.0, 6.0, n)
    x = rng.uniform(-0.6, 0.6, n) * z
    y = rng.uniform(-0.4, 0.4, n) * z
    return np.stack([x, y, z], 1).astype(np.float32)


def _S(params):
    from evloc_jax.geometry.se3 import params_to_transform

    return np.asarray(params_to_transform(np.asarray(params, np.float32)), np.float32)


def _project(P, intr):
    fx, fy, cx, cy = intr
    return fx * P[:, 0] / P[:, 2] + cx, fy * P[:, 1] / P[:, 2] + cy


def _splat(P, intr):
    """1 at the truncated pixel of every point in front (method.md §4 pixel rule), (H, W, 1)."""
    u, v = _project(P, intr)
    ok = (P[:, 2] > 0) & (u >= 0.1) & (u < W) & (v >= 0.1) & (v < H)
    img = np.zeros((H, W, 1), np.float32)
    img[v[ok].astype(int), u[ok].astype(int), 0] = 1.0
    return img


def test_mirrored_rotated_sample_is_consistent():
    from evloc_jax.geometry.camera import Intrinsics
    from evloc_jax.geometry.flow_target import target_flow

    pts = _points()
    intr = np.array([50.0, 45.0, 31.3, 19.7])
    S = _S([0.05, -0.03, 0.02, 0.01, -0.02, 0.015])
    angle, crop, off = 0.06, (32, 48), (3, 5)
    frame = np.random.default_rng(1).uniform(size=(H, W, 2)).astype(np.float32)
    s = assemble(frame, pts, intr, S, crop=crop, offset=off, do_mirror=True, angle=angle)
    # by hand: mirror (x -> -x, cx -> W - cx), then rotate about z; intrinsics then crop
    c, sn = np.cos(angle), np.sin(angle)
    Rz = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
    P = (pts.astype(np.float64) * [-1, 1, 1]) @ Rz.T
    intr_aug = np.array([50.0, 45.0, W - 31.3, 19.7])
    np.testing.assert_allclose(s["intrinsics"], [50, 45, W - 31.3 - 5, 19.7 - 3], rtol=1e-6)
    intr_crop = intr_aug - [0, 0, 5, 3]
    Ppad = np.zeros((2048, 3), np.float32)  # the bucket assemble uses: one compilation for both
    Ppad[:len(P)] = P
    ref = target_flow(Ppad, np.arange(2048) < len(P), S,
                      Intrinsics(*intr_crop.astype(np.float32)), 32, 48)
    np.testing.assert_allclose(s["depth"][..., 0], np.asarray(ref.depth) / 10.0, rtol=1e-6)
    np.testing.assert_allclose(s["flow"], np.asarray(ref.flow), atol=1e-5)
    np.testing.assert_array_equal(s["mask"], np.asarray(ref.mask))
    # the event frame is the augmented frame, cropped
    exp_frame = augment.warp_frame(frame[:, ::-1], augment.rotation_affine(intr_aug, angle))
    np.testing.assert_array_equal(s["events"], exp_frame[3:35, 5:53])
    assert s["mask"].sum() > 50
    # independent of the geometry code: each depth pixel is the nearest point of the hand-
    # transformed map, seen from the initial pose (X_init = S^-1 X), at its truncated pixel
    Si = np.linalg.inv(S.astype(np.float64))
    Pi = P @ Si[:3, :3].T + Si[:3, 3]
    u, v = _project(Pi, intr_crop)
    for r, q in zip(*np.nonzero(s["depth"][..., 0])):
        at = (Pi[:, 2] > 0) & (u.astype(int) == q) & (v.astype(int) == r) & (u >= 0.1) & (v >= 0.1)
        assert at.any()
        np.testing.assert_allclose(s["depth"][r, q, 0] * 10.0, Pi[at, 2].min(), rtol=1e-5)
        # the flow of a masked pixel is where that point lands in the true (augmented) image
        if s["mask"][r, q]:
            k = np.flatnonzero(at)[np.argmin(Pi[at, 2])]
            ut, vt = _project(P[k:k + 1], intr_crop)
            np.testing.assert_allclose(s["flow"][r, q], [int(ut[0]) - q, int(vt[0]) - r], atol=1e-5)
    # with points_size the augmented points come along, padded, for the OAM
    s2 = assemble(frame, pts, intr, S, crop=crop, offset=off, do_mirror=True, angle=angle,
                  points_size=2048)
    assert s2["points"].shape == (2048, 3) and s2["valid"].sum() == len(pts)
    np.testing.assert_allclose(s2["points"][s2["valid"]], P, atol=1e-5)
    with pytest.raises(ValueError, match="raise points_size"):
        assemble(frame, pts, intr, S, crop=crop, offset=off, points_size=100)


@pytest.mark.parametrize("do_mirror, angle, fx, fy", [(True, 0.0, 50.0, 45.0),
                                                       (False, 0.2, 60.0, 30.0),
                                                       (True, -0.15, 40.0, 55.0)])
def test_event_frame_moves_with_the_points(do_mirror, angle, fx, fy):
    """An image of the points, augmented as an image, equals the image of the augmented points
    (exactly for the mirror; within the 1-pixel rounding of nearest-neighbour warping)."""
    pts = _points(60, seed=4)
    intr = np.array([fx, fy, 30.6, 21.2])
    frame = _splat(pts, intr)
    f2, p2, i2 = frame, pts, intr
    if do_mirror:
        f2, p2, i2 = augment.mirror(f2, p2, i2)
    f2, p2, i2 = augment.rotate(f2, p2, i2, angle)
    expect = _splat(p2, i2)[..., 0]
    got = f2[..., 0]
    if angle == 0.0:
        np.testing.assert_array_equal(got, expect)
        return
    # every lit pixel of the warped frame is the image of a point within 1 px (nothing spurious)
    for r, q in zip(*np.nonzero(got)):
        assert expect[max(r - 1, 0):r + 2, max(q - 1, 0):q + 2].any(), (r, q)
    # and most points that were in the source frame are found within 1 px (nearest-neighbour
    # sampling can miss an isolated pixel whose stretched pre-image holds no pixel centre)
    u, v = _project(pts.astype(np.float64), intr)
    u2, v2 = _project(p2.astype(np.float64), i2)
    ok = (u >= 0.1) & (u < W) & (v >= 0.1) & (v < H) & (u2 >= 0.1) & (u2 < W) & (v2 >= 0.1) & (v2 < H)
    found = [got[max(int(b) - 1, 0):int(b) + 2, max(int(a) - 1, 0):int(a) + 2].any()
             for a, b in zip(u2[ok], v2[ok])]
    assert np.mean(found) >= 0.8, np.mean(found)
    # a plain rotation about the principal point (ignoring fx != fy) would be off by pixels
    if fx != fy:
        naive = augment.warp_frame(frame, np.concatenate(
            [augment.rot_z(angle)[:2, :2], np.zeros((2, 1))], 1) @ np.array(
            [[1, 0, -i2[2] + 0.5], [0, 1, -i2[3] + 0.5], [0, 0, 1]]) + np.array(
            [[0, 0, i2[2] - 0.5], [0, 0, i2[3] - 0.5]]))[..., 0]
        hit = [naive[max(int(b) - 1, 0):int(b) + 2, max(int(a) - 1, 0):int(a) + 2].any()
               for a, b in zip(u2[ok], v2[ok])]
        assert np.mean(hit) < 0.6, np.mean(hit)


def test_crop_offsets():
    assert augment.crop_offset(720, 1280, (600, 960), None) == (60, 160)
    rng = np.random.default_rng(0)
    offs = {augment.crop_offset(720, 1280, (600, 960), rng) for _ in range(200)}
    assert all(0 <= t <= 120 and 0 <= le <= 320 for t, le in offs) and len(offs) > 150
    with pytest.raises(ValueError, match="larger than the image"):
        augment.crop_offset(40, 64, (48, 64), None)


def test_empty_view_is_a_clear_skippable_error():
    pts = _points() * np.array([1, 1, -1], np.float32)  # all behind the camera
    with pytest.raises(EmptyViewError, match="no map point is visible"):
        assemble(np.zeros((H, W, 2), np.float32), pts, [50, 50, 32, 20], np.eye(4, dtype=np.float32),
                 crop=(32, 48), offset=(4, 8))
    assert issubclass(EmptyViewError, ValueError)


def test_splits_and_margins():
    assert pose_range(560, 70) == range(70, 490) and len(pose_range(560, 70)) == 420
    ids = train_ids({"a": 150, "b": 145}, ["left", "right"], 70)
    assert len(ids) == 2 * 10 + 2 * 5 and ids[0] == ("a", "left", 70) and ids[-1] == ("b", "right", 74)
    with pytest.raises(ValueError, match="too few for a margin"):
        pose_range(140, 70, "short")


def test_training_perturbations_are_the_uniform_box():
    # method.md §5: each component uniform in its range, exactly what rng.uniform(-1, 1, 6) draws
    plain = np.stack([train_perturbation(np.random.default_rng(s), 5.0, 0.5, 0.1) for s in range(4)])
    expect = np.stack([np.random.default_rng(s).uniform(-1, 1, 6) * BOX for s in range(4)])
    np.testing.assert_array_equal(plain, expect)


def test_validation_share_is_held_out_of_training():
    from evloc_jax.data.splits import held_out, val_share_ids

    kept, out = held_out(range(70, 490), 0.1)
    assert kept == range(70, 448) and out == range(448, 490)  # ceil(0.1 * 420) = 42 poses
    train = train_ids({"a": 150, "b": 145}, ["left", "right"], 70, val_share=0.2)
    val = val_share_ids({"a": 150, "b": 145}, "left", 70, 0.2)
    assert [i.index for i in val if i.sequence == "a"] == [78, 79] and len(val) == 2 + 1
    assert not {(i.sequence, i.index) for i in val} & {(i.sequence, i.index) for i in train}
    assert len(train) == 2 * 8 + 2 * 4
    with pytest.raises(ValueError, match="leaves no training or no validation sample"):
        held_out(range(0, 3), 0.9)


def test_authors_csv_and_generated_file(shared_file, tmp_path):
    path = shared_file("data/init_poses/m3ed_falcon_indoor_flight_3_5.00_0.50.csv")
    params = load_test_perturbations(path, 420, seed=0)
    assert params.shape == (420, 6)
    first = [float(v) for v in path.read_text().splitlines()[1].split(",")[1:]]
    np.testing.assert_array_equal(params[0], first)
    with pytest.raises(ValueError, match="has 420 rows, the split has 421"):
        load_test_perturbations(path, 421, seed=0)
    # round trip through write and read
    from evloc_jax.data.splits import write_perturbations
    from evloc_jax.geometry.se3 import read_perturbations

    write_perturbations(tmp_path / "copy.csv", params)
    np.testing.assert_array_equal(read_perturbations(tmp_path / "copy.csv"), params)
    # a missing file is generated once from the seed, in the method.md §5 ranges, and then kept
    new = tmp_path / "gen.csv"
    a = load_test_perturbations(new, 50, seed=3)
    assert new.exists() and a.shape == (50, 6)
    assert np.abs(a[:, :2]).max() <= 0.5 and np.abs(a[:, 2]).max() <= 0.1
    assert np.abs(a[:, 3:]).max() <= np.deg2rad(5.0) + 1e-6
    np.testing.assert_array_equal(load_test_perturbations(new, 50, seed=99), a)  # not regenerated
    b = load_test_perturbations(tmp_path / "gen2.csv", 50, seed=3)
    np.testing.assert_allclose(b, a)


def test_source_on_a_tiny_m3ed_file(tmp_path):
    from conftest import write_tiny_m3ed

    write_tiny_m3ed(tmp_path)
    test = SampleSource(data_config(tmp_path), "test")
    assert len(test) == 6 and test.perturbations.shape == (6, 6)
    assert (tmp_path / "tiny_left_init_poses_seed0_5.00_0.50.csv").exists()
    s = test.sample(0)
    assert s["events"].shape == (32, 48, 2) and s["depth"].shape == (32, 48, 1)
    assert s["flow"].shape == (32, 48, 2) and s["mask"].shape == (32, 48)
    assert int(s["pose_index"]) == 2 and int(s["n_events"]) > 0 and not s["events_empty"]
    # test samples are centred and unaugmented: intrinsics = calib minus (8, 8)
    np.testing.assert_allclose(s["intrinsics"], [50, 51, 24, 16])
    train = SampleSource(data_config(tmp_path), "train")
    assert len(train) == 12
    a, b = train.sample(3, epoch=1), train.sample(3, epoch=1)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    c = train.sample(3, epoch=2)
    assert not np.array_equal(a["perturbation"], c["perturbation"])
    # validation: a share of the training sequence, held out of training, with its own
    # seeded perturbations (never written to a file), the same on every read
    held = data_config(tmp_path, val_share=0.34)
    val, rest = SampleSource(held, "val"), SampleSource(held, "train")
    assert [i.index for i in val.ids] == [5, 6, 7] and len(rest) == 2 * 3
    assert val.sample(1)["perturbation"].tolist() == SampleSource(held, "val").sample(1)["perturbation"].tolist()
    assert not np.allclose(val.perturbations, test.perturbations[:3])
    with pytest.raises(ValueError, match="no validation split"):
        SampleSource(data_config(tmp_path), "val")


def test_source_through_the_loader_and_empty_windows(tmp_path):
    from conftest import write_tiny_m3ed
    from evloc_jax.data.pipeline import Loader

    write_tiny_m3ed(tmp_path, n_events=3)  # 3 events in 1 s: most windows are empty
    src = SampleSource(data_config(tmp_path, train_cameras=("left",)), "train")
    inline = [next(Loader(src, 2, seed=4))]
    lo = Loader(src, 2, seed=4)
    ref = [next(lo) for _ in range(3)]
    with Loader(src, 2, seed=4, num_workers=2) as threaded:
        got = [next(threaded) for _ in range(3)]
    for a, b in zip(ref, got):
        assert all(np.array_equal(a[k], b[k]) for k in a)
    assert all(np.array_equal(inline[0][k], ref[0][k]) for k in ref[0])
    assert ref[0]["events"].shape == (2, 32, 48, 2) and ref[0]["perturbation"].shape == (2, 4, 4)
    flags = np.concatenate([b["events_empty"] for b in ref])
    counts = np.concatenate([b["n_events"] for b in ref])
    assert flags.any() and np.array_equal(flags, counts == 0)
    for b in ref:
        assert not b["events"][b["events_empty"]].any()
    from evloc_jax.data.samples import make_loader

    test = make_loader(data_config(tmp_path, batch_size=4), "test")
    batches = list(test.epoch_batches())  # 6 test samples -> 2 batches, the last one padded
    assert [b["batch_valid"].tolist() for b in batches] == [[True] * 4, [True, True, False, False]]
    np.testing.assert_array_equal(np.concatenate([b["sample_id"] for b in batches])[:6], np.arange(6))


def test_source_on_a_tiny_mvsec_file(tmp_path):
    from conftest import KALIBR, write_tiny_mvsec

    d = write_tiny_mvsec(tmp_path)
    M = d["T_cam_lidar"]
    rows = "\n".join(f"  - [{', '.join(str(float(v)) for v in r)}]" for r in M)
    (tmp_path / "fly_calib.yaml").write_text(KALIBR.split("  T_cam0_lidar:")[0]
                                             + "  T_cam0_lidar:\n" + rows + "\n")
    cfg = data_config(tmp_path, dataset="mvsec", train_sequences=("fly",), train_cameras=("left",),
               test_sequence="fly", margin=1, crop=(240, 320), representation="count")
    src = SampleSource(cfg, "test")
    assert len(src) == 4
    np.testing.assert_array_equal(src.reader("fly").T_cam_lidar, M)
    s = src.sample(0)
    assert s["events"].shape == (240, 320, 2) and int(s["pose_index"]) == 1
    np.testing.assert_allclose(s["intrinsics"], [226.38, 226.15, 173.64 - 13, 133.73 - 10],
                               rtol=1e-6)
    # a view is flagged exactly when its depth input is empty (here all 5 points are in view)
    for k in range(len(src)):
        s = src.sample(k)
        assert bool(s["view_ok"]) == bool((s["depth"] > 0).any())
