"""Tracking (evloc_jax.tracking, evloc track): the motion model against hand-worked cases, TUM
files, ATE / RPE against a plain numpy reference (and evo when it is installed), the gate's
decisions, the culled map's depth input, losing and regaining a constructed flight with an
oracle flow, the command end to end, and its bad inputs."""

from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest

from conftest import MODEL, angle_deg, dense_oracle, make_T, random_checkpoint, rot_z, tiny_config, write_toml


def screw(t, w=0.8, v=0.6):
    """The pose at time t of a constant body twist (omega_z = w rad/s, nu_x = v m/s) from the
    identity: a circle of radius v / w, worked by hand: R = Rz(w t), p = (v/w) (sin wt, 1 - cos wt)."""
    r = v / w
    return make_T(rot_z(w * t), [r * np.sin(w * t), r * (1 - np.cos(w * t)), 0.0])


# ----------------------------------------------------------------------------- motion model
def fit(times, poses, t_ref, **kw):
    from evloc_jax.tracking import motion

    args = {"order": 1, "scale_m": 0.15, "scale_deg": 3.0, "loss": "tukey", **kw}
    return motion.fit(times, poses, t_ref, **args)


def test_fit_of_a_screw_is_exact_and_predicts_it():
    times = np.arange(10) * 0.05
    poses = np.stack([screw(t) for t in times])
    for order in (1, 2):
        for loss in ("huber", "tukey"):
            f = fit(times, poses, 0.45, order=order, loss=loss)
            # a screw is a constant body twist: omega_z = 0.8 rad/s, nu_x = 0.6 m/s, no acceleration
            np.testing.assert_allclose(f.xi, [0, 0, 0.8, 0.6, 0, 0], atol=2e-5)
            np.testing.assert_allclose(f.alpha, 0, atol=2e-4)
            np.testing.assert_allclose(f.T, screw(0.45), atol=2e-6)
            np.testing.assert_allclose(f.pose(0.5), screw(0.5), atol=2e-6)
            np.testing.assert_allclose(f.pose(0.0), screw(0.0), atol=2e-6)
            np.testing.assert_allclose(f.weights, 1.0, atol=1e-6)
    # the order is lowered to what the estimates carry: one pose is constant position
    one = fit(times[:1], poses[:1], 0.3, order=2)
    assert one.order == 0 and not one.xi.any()
    np.testing.assert_array_equal(one.pose(1.0), poses[0])


def test_fit_against_a_least_squares_line_worked_by_hand():
    # pure translations: the residual twists are the positions, the fit is a least-squares line.
    # x = 0.5 t + n with n = (1, -1, -1, 1) cm at t = 0, 0.1, 0.2, 0.3 s: n is orthogonal to 1 and
    # to t - 0.15, so the line through them is x = 0.5 t exactly
    times = np.array([0.0, 0.1, 0.2, 0.3])
    noise = 0.01 * np.array([1.0, -1.0, -1.0, 1.0])
    poses = np.stack([make_T(np.eye(3), [0.5 * t + n, 1.0, -2.0]) for t, n in zip(times, noise)])
    f = fit(times, poses, 0.3, order=1, loss="huber")
    np.testing.assert_allclose(f.T[:3, 3], [0.15, 1.0, -2.0], atol=1e-6)
    np.testing.assert_allclose(f.xi, [0, 0, 0, 0.5, 0, 0], atol=1e-5)
    np.testing.assert_allclose(f.pose(0.4)[:3, 3], [0.2, 1.0, -2.0], atol=1e-6)
    # order 0 is their mean, x = 0.075 (each within a scale: Huber weights them all 1)
    np.testing.assert_allclose(fit(times, poses, 0.3, order=0, loss="huber").T[:3, 3],
                               [0.075, 1.0, -2.0], atol=1e-6)
    # a residual of 2 scales has half the weight with Huber, none with Tukey; 0.5 scales: 0.75^2
    from evloc_jax.tracking.motion import robust_weights

    np.testing.assert_allclose(robust_weights(np.array([0.5, 2.0]), "huber"), [1.0, 0.5])
    np.testing.assert_allclose(robust_weights(np.array([0.5, 2.0]), "tukey"), [0.5625, 0.0])


def test_fit_is_robust_to_one_wild_estimate():
    from evloc_jax.tracking import motion

    times = np.arange(12) * 0.05
    truth = np.stack([screw(t) for t in times])
    wild = truth.copy()
    wild[7] = truth[7] @ make_T(rot_z(np.radians(15.0)), [0.8, -0.5, 0.3])  # 1 m and 15 deg off
    start = motion.still(0.55, truth[-1])  # a start without the velocity: the fit finds it
    tukey = fit(times, wild, 0.55, loss="tukey", start=start)
    np.testing.assert_allclose(tukey.T, truth[-1], atol=2e-6)  # no say at all
    assert tukey.weights[7] == 0.0 and np.all(np.delete(tukey.weights, 7) > 0.999)
    huber = fit(times, wild, 0.55, loss="huber", start=start)
    off = np.linalg.norm(huber.T[:3, 3] - truth[-1][:3, 3])
    assert 1e-4 < off < 0.03 and huber.weights[7] < 0.2  # a bounded pull
    # noise around the truth is averaged: the fit is closer than the single estimates
    rng = np.random.default_rng(4)
    noisy = np.stack([T @ make_T(rot_z(rng.normal(scale=0.02)), rng.normal(scale=0.05, size=3))
                      for T in truth])
    single = np.median(np.linalg.norm(noisy[:, :3, 3] - truth[:, :3, 3], axis=1))
    smooth = fit(times, noisy, 0.55, loss="tukey")
    assert np.linalg.norm(smooth.T[:3, 3] - truth[-1][:3, 3]) < 0.5 * single


def test_fit_bad_arguments():
    from evloc_jax.tracking import motion

    times = np.array([0.0, 0.05])
    poses = np.stack([screw(t) for t in times])
    with pytest.raises(ValueError, match="order 3 must be 0, 1 or 2"):
        fit(times, poses, 0.05, order=3)
    with pytest.raises(ValueError, match="as many times as poses"):
        fit(times[:1], poses, 0.05)
    with pytest.raises(ValueError, match="unknown loss 'cauchy'"):
        motion.robust_weights(np.ones(2), "cauchy")


def test_se3_log_inverts_exp():
    from evloc_jax.geometry.se3 import se3_exp, se3_log

    rng = np.random.default_rng(0)
    for scale in (0.0, 1e-6, 1e-3, 0.3, 2.5):
        xi = rng.normal(size=(8, 6)).astype(np.float32)
        xi[:, :3] *= scale / np.maximum(np.linalg.norm(xi[:, :3], axis=1, keepdims=True), 1e-12)
        T = np.asarray(se3_exp(xi), np.float64)
        # against the rotation angle and axis worked directly
        back = np.asarray(se3_log(T.astype(np.float32)), np.float64)
        np.testing.assert_allclose(back[:, :3], xi[:, :3], atol=3e-6)
        np.testing.assert_allclose(np.asarray(se3_exp(back.astype(np.float32))), T, atol=3e-5)


# ----------------------------------------------------------------------------- TUM files
def test_tum_round_trip_and_bad_rows(tmp_path):
    from evloc_jax.tracking.trajectory import read_tum, write_tum

    times = np.array([0.1, 0.15, 0.2])
    poses = np.stack([screw(t) @ make_T(np.eye(3), [0.3, -1.0, 2.0]) for t in times])
    path = write_tum(tmp_path / "a.tum", times, poses, header="a test")
    lines = path.read_text().splitlines()
    assert lines[0] == "# a test" and len(lines) == 2 + 3
    row = [float(v) for v in lines[2].split()]
    assert len(row) == 8 and row[0] == 0.1
    # scalar last: a rotation about z by w t has (qx, qy, qz, qw) = (0, 0, sin, cos) of half of it
    np.testing.assert_allclose(row[4:], [0, 0, np.sin(0.04), np.cos(0.04)], atol=1e-7)
    t2, p2 = read_tum(path)
    np.testing.assert_allclose(t2, times)
    np.testing.assert_allclose(p2, poses, atol=2e-7)
    assert not list(tmp_path.glob(".a.tum*"))  # no temporary file left
    (tmp_path / "bad.tum").write_text("# c\n0.1 1 2 3 0 0 0 1\n0.2 1 2 3 0 0 1\n")
    with pytest.raises(ValueError, match=r"bad.tum:3: a TUM row is 8 finite numbers"):
        read_tum(tmp_path / "bad.tum")
    with pytest.raises(ValueError, match="NaN"):
        write_tum(tmp_path / "n.tum", times, np.where(np.eye(4, dtype=bool), np.nan, poses))
    assert not (tmp_path / "n.tum").exists()


# ----------------------------------------------------------------------------- metrics
def trajectories(n=40, seed=0):
    rng = np.random.default_rng(seed)
    times = np.arange(n) * 0.05
    gt = np.stack([screw(t) for t in times])
    est = gt.copy()
    for i in range(n):
        a = rng.normal(scale=0.02, size=3)
        c, s = np.cos(a), np.sin(a)
        Rx = np.array([[1, 0, 0], [0, c[0], -s[0]], [0, s[0], c[0]]])
        Ry = np.array([[c[1], 0, s[1]], [0, 1, 0], [-s[1], 0, c[1]]])
        est[i] = gt[i] @ make_T(rot_z(a[2]) @ Ry @ Rx, rng.normal(scale=0.05, size=3))
    return times, gt, est


def angle(R):
    return np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def test_ate_and_rpe_against_a_numpy_reference():
    from evloc_jax.tracking import metrics

    times, gt, est = trajectories()
    # ATE without alignment: camera positions and orientations compared as they are
    dist = [np.linalg.norm(est[i][:3, 3] - gt[i][:3, 3]) for i in range(len(gt))]
    rot = [angle(gt[i][:3, :3].T @ est[i][:3, :3]) for i in range(len(gt))]
    a = metrics.ate(gt, est)
    assert a["trans_m"]["rmse"] == pytest.approx(np.sqrt(np.mean(np.square(dist))), rel=1e-9)
    assert a["trans_m"]["median"] == pytest.approx(np.median(dist), rel=1e-9)
    assert a["rot_deg"]["mean"] == pytest.approx(np.mean(rot), rel=1e-6)
    # RPE over 5 frames: relative motions of the truth and of the estimate compared
    for all_pairs, starts in ((True, range(0, 35)), (False, range(0, 35, 5))):
        t_err, r_err = [], []
        for i in starts:
            j = i + 5
            dq = np.linalg.inv(gt[i]) @ gt[j]
            dp = np.linalg.inv(est[i]) @ est[j]
            E = np.linalg.inv(dq) @ dp
            t_err.append(np.linalg.norm(E[:3, 3]))
            r_err.append(angle(E[:3, :3]))
        r = metrics.rpe(gt, est, 5, all_pairs=all_pairs)
        assert r["pairs"] == len(t_err)
        assert r["trans_m"]["rmse"] == pytest.approx(np.sqrt(np.mean(np.square(t_err))), rel=1e-9)
        assert r["rot_deg"]["median"] == pytest.approx(np.median(r_err), rel=1e-6)
    # a perfect estimate has no error; a constant offset in the map frame has no relative error
    assert metrics.ate(gt, gt)["trans_m"]["max"] < 1e-12
    shifted = gt.copy()
    shifted[:, :3, 3] += [0.3, 0, 0]
    assert metrics.ate(gt, shifted)["trans_m"]["median"] == pytest.approx(0.3)
    assert metrics.rpe(gt, shifted, 5)["trans_m"]["max"] < 1e-12


def test_metrics_match_evo_on_the_same_tum_files(tmp_path):
    try:
        from evo.core import metrics as evo_metrics
    except ImportError:  # part of the dev extra: CI always has it, so there it is a failure
        reason = "evo is not installed (pip install -e '.[dev]')"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(reason)
        pytest.skip(reason)
    from evo.core import sync
    from evo.core.units import Unit
    from evo.tools import file_interface

    from evloc_jax.tracking import metrics
    from evloc_jax.tracking.trajectory import read_tum, write_tum

    times, gt, est = trajectories(seed=3)
    write_tum(tmp_path / "gt.tum", times, gt)
    write_tum(tmp_path / "est.tum", times, est)
    _, Q = read_tum(tmp_path / "gt.tum")
    _, P = read_tum(tmp_path / "est.tum")
    ref = file_interface.read_tum_trajectory_file(str(tmp_path / "gt.tum"))
    hyp = file_interface.read_tum_trajectory_file(str(tmp_path / "est.tum"))
    ref, hyp = sync.associate_trajectories(ref, hyp)
    stat = evo_metrics.StatisticsType
    for relation, key, scale in ((evo_metrics.PoseRelation.translation_part, "trans_m", 1.0),
                                 (evo_metrics.PoseRelation.rotation_angle_deg, "rot_deg", 1.0)):
        ape = evo_metrics.APE(relation)
        ape.process_data((ref, hyp))
        ours = metrics.ate(Q, P)[key]
        assert ape.get_statistic(stat.rmse) == pytest.approx(ours["rmse"] * scale, rel=1e-6)
        assert ape.get_statistic(stat.median) == pytest.approx(ours["median"] * scale, rel=1e-6)
        for all_pairs in (True, False):
            rpe = evo_metrics.RPE(relation, delta=5, delta_unit=Unit.frames, all_pairs=all_pairs)
            rpe.process_data((ref, hyp))
            ours = metrics.rpe(Q, P, 5, all_pairs=all_pairs)[key]
            assert rpe.get_statistic(stat.rmse) == pytest.approx(ours["rmse"], rel=1e-6)
            assert rpe.get_statistic(stat.max) == pytest.approx(ours["max"], rel=1e-6)


# ----------------------------------------------------------------------------- the gate
def test_gate_decisions_on_constructed_cases():
    from evloc_jax.tracking.config import TrackConfig
    from evloc_jax.tracking.gate import gate, jump

    cfg = TrackConfig(min_inliers=100, max_residual_px=3.0, max_jump_m=0.2, max_jump_deg=3.0,
                      search_jump_m=1.0, search_jump_deg=10.0)
    good = dict(status="ok", inliers=500, residual_px=1.0, jump_m=0.05, jump_deg=0.5)
    assert gate(cfg, **good, searching=False) == (True, "accepted", "")
    d = gate(cfg, **{**good, "status": "too few events in the window (0 event pixels)"},
             searching=False)
    assert not d.accepted and d.kind == "not localised: too few events in the window"
    assert gate(cfg, **{**good, "status": "PnP failed (3 matches, 0 inliers)"},
                searching=True).kind == "not localised: PnP failed"
    assert gate(cfg, **{**good, "inliers": 99}, searching=False).kind == "inliers"
    assert gate(cfg, **{**good, "residual_px": 3.5}, searching=False).kind == "residual"
    assert gate(cfg, **{**good, "residual_px": float("nan")}, searching=False).kind == "residual"
    # a jump that is too far while tracking is fine while searching
    far = {**good, "jump_m": 0.5, "jump_deg": 6.0}
    assert gate(cfg, **far, searching=False).reason == "jump 50.0 cm > 20"
    assert gate(cfg, **far, searching=True).accepted
    assert gate(cfg, **{**good, "jump_deg": 4.0}, searching=False).reason == "jump 4.00 deg > 3"
    assert gate(cfg, **{**far, "jump_deg": 11.0}, searching=True).kind == "jump"
    # the jump of S: the estimated camera's move and turn in the predicted camera
    S = make_T(rot_z(np.radians(2.0)), [0.3, 0.4, 0.0])
    m, deg = jump(S)
    assert m == pytest.approx(0.5) and deg == pytest.approx(2.0)



def test_probe_offset_ratio_and_gate_worked_by_hand():
    from evloc_jax.tracking.config import TrackConfig
    from evloc_jax.tracking.gate import gate, probe_offset, probe_ratio, probing

    cfg = TrackConfig(probe_m=0.2, probe_deg=2.5, max_probe_ratio=0.5, search_max_probe_ratio=0.8)
    D = probe_offset(cfg)
    np.testing.assert_allclose(D[:3, 3], [0.2 / np.sqrt(3)] * 3, atol=1e-12)
    np.testing.assert_allclose(D[:3, :3] @ D[:3, :3].T, np.eye(3), atol=1e-12)
    assert angle_deg(D[:3, :3]) == pytest.approx(2.5)
    axis = np.array([1.0, -1.0, 1.0]) / np.sqrt(3)
    np.testing.assert_allclose(D[:3, :3] @ axis, axis, atol=1e-12)  # a turn about that axis
    T = make_T(rot_z(np.radians(30.0)), [1.0, 2.0, 3.0])
    # the estimate from the probe's start moved with it: ratio 1; the same estimate: ratio 0
    assert probe_ratio(cfg, T, T @ D) == pytest.approx(1.0)
    assert probe_ratio(cfg, T, T) == pytest.approx(0.0, abs=1e-6)
    # half the move and no turn: |(0.5, 0)| / sqrt(2)
    half = make_T(np.eye(3), [0.0, 0.1, 0.0])
    assert probe_ratio(cfg, T, T @ half) == pytest.approx(0.5 / np.sqrt(2))
    good = dict(status="ok", inliers=500, residual_px=1.0, jump_m=0.05, jump_deg=0.5)
    assert gate(cfg, **good, searching=False, probe_ratio=0.3).accepted
    d = gate(cfg, **good, searching=False, probe_ratio=0.6)
    assert not d.accepted and d.kind == "probe" and d.reason == "probe ratio 0.60 > 0.5"
    assert gate(cfg, **good, searching=True, probe_ratio=0.6).accepted  # the search's limit
    assert gate(cfg, **good, searching=True, probe_ratio=0.9).reason == "probe ratio 0.90 > 0.8"
    d = gate(cfg, **good, searching=False, probe_ratio=float("nan"))
    assert d.kind == "probe" and "not localised" in d.reason
    # without a finite limit the probe does not run, and nothing is tested
    only_search = TrackConfig(search_max_probe_ratio=0.8)
    assert not probing(only_search, False) and probing(only_search, True)
    assert gate(only_search, **good, searching=False).accepted
    assert gate(TrackConfig(), **good, searching=True).accepted

def test_track_section_is_checked_with_one_line_errors():
    from evloc_jax.config import config_from_dict
    from evloc_jax.tracking.config import TrackConfig

    cfg = config_from_dict({"track": {"fit_loss": "huber", "lost_after": 3}}, "t.toml")
    assert cfg.track == TrackConfig(fit_loss="huber", lost_after=3)
    for bad, words in (({"fit_order": 3}, "track.fit_order = 3 must be 0"),
                       ({"fit_loss": "cauchy"}, "track.fit_loss = 'cauchy' must be one of 'huber', 'tukey'"),
                       ({"fit_order": 2, "fit_min_span_s": 0.6, "fit_span_s": 1.0},
                        "times track.fit_order (2), at most track.fit_span_s (1.0 s)"),
                       ({"fit_scale_m": 0.0}, "track.fit_scale_m = 0.0 must be > 0"),
                       ({"fit_span_s": -1.0}, "track.fit_span_s = -1.0 must be > 0"),
                       ({"lost_after": 0}, "track.lost_after = 0 must be >= 1"),
                       ({"search_jump_m": 0.1}, "track.search_jump_m/_deg"),
                       ({"min_inliers": 2}, "track.min_inliers = 2 must be >= 4"),
                       ({"probe_m": 0.0}, "track.probe_m = 0.0 must be > 0"),
                       ({"max_probe_ratio": 0.0}, "track.max_probe_ratio = 0.0 must be > 0 (inf: no probe)"),
                       ({"speed": 1}, "unknown key track.speed")):
        with pytest.raises(ValueError, match=None) as err:
            config_from_dict({"track": bad}, "t.toml")
        assert words in str(err.value) and "\n" not in str(err.value)


def test_in_view_keeps_the_depth_input():
    from evloc_jax.pose.localize import depth_inputs
    from evloc_jax.tracking.tracker import in_view

    rng = np.random.default_rng(1)
    points = rng.uniform([-8, -6, -3], [8, 6, 9], (6000, 3)).astype(np.float32)
    intr = np.array([40.0, 40.0, 31.5, 23.5])
    kept = in_view(points, intr, 48, 64, 0.0)
    assert 0 < len(kept) < len(points) and np.all(kept[:, 2] > 0)
    full = depth_inputs([points], np.eye(4)[None], intr[None], 48, 64)
    culled = depth_inputs([kept], np.eye(4)[None], intr[None], 48, 64)
    np.testing.assert_array_equal(full, culled)
    assert full.any()


# ----------------------------------------------------------------------------- a simulated flight
@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """A tiny simulated flight (64 x 48 px, 1.6 s, 20 poses/s, the small preset otherwise)."""
    from evloc_jax.data.synthetic import simulate_sequence
    from evloc_jax.data.synthetic.presets import simulation_config

    root = tmp_path_factory.mktemp("flight")
    sim = simulation_config("small", {"width": 64, "height": 48, "duration": 1.6,
                                      "right_camera": False})
    simulate_sequence(root, "tiny_flight", sim, seed=5900)
    return root, "tiny_flight"


def flight_config(**track):
    return tiny_config(data={"crop": [48, 64], "representation": "count", "batch_size": 1,
                             "margin": 0},
                       localize={"iters": 2, "max_reproj_error": 3.0},
                       track={"overlays": 2, "search_iters": 2, "search_passes": 1, **track})


def test_oracle_flight_is_lost_in_a_gap_and_recovers(flight):
    from evloc_jax.data.m3ed import M3EDSequence
    from evloc_jax.pose.localize import NO_EVENTS
    from evloc_jax.tracking.report import summarize as result_summary
    from evloc_jax.tracking.tracker import ground_truth, track

    root, name = flight
    cfg = flight_config(lost_after=3, min_inliers=20)
    seq = M3EDSequence(root, name, window_us=cfg.data.window_us)
    predict = dense_oracle(cfg.data.max_depth)
    # no event from 0.55 s to 1.0 s: the windows ending at 0.65 .. 1.0 s are empty
    gap = (550_000, 1_000_000)
    logs = []
    result = track(predict, seq, cfg, init_perturbation=(0.2, -0.15, 0.05, 0.04, -0.03, 0.05),
                   drop_us=[gap], progress=False, log=logs.append)
    f = result.frames
    t = result.times_s
    assert t[0] == pytest.approx(0.1) and len(t) == 31  # every window from the first whole one
    empty = (t > 0.6 + 1e-6) & (t <= 1.0 + 1e-6)
    assert all(str(x).startswith(NO_EVENTS) for x in f["status"][empty])  # flagged, not fatal
    assert result_summary(result)["windows_without_events"] == int(empty.sum())
    assert not f["accepted"][empty].any() and f["accepted"][~empty].all()
    # lost after 3 windows without an accepted estimate, found again by the first window after
    assert len(result.losses) == 1
    loss = result.losses[0]
    assert loss["start_s"] == pytest.approx(0.65) and loss["lost_s"] == pytest.approx(0.75)
    assert loss["recovered_s"] == pytest.approx(1.05)
    assert f["lost"][(t >= 0.75 - 1e-6) & (t < 1.05 - 1e-6)].all() and not f["lost"][t >= 1.05 - 1e-6].any()
    assert any(s.startswith("lost at 0.75 s") for s in logs) and any("recovered" in s for s in logs)
    # the oracle's flow: every accepted pose within a few cm of the truth (1 px at f = 51 px is 2 cm
    # at 1 m; the matches are truncated to whole pixels, docs/method.md §10)
    ok = f["accepted"]
    assert np.max(f["t_err_cm"][ok]) < 4.0 and np.max(f["r_err_deg"][ok]) < 1.0
    assert f["t_err_cm"][0] < 4.0 and f["pred_t_err_cm"][0] > 15.0  # the start converged at once
    np.testing.assert_allclose(result.T_gt, ground_truth(seq)[f["pose_index"]])


def test_oracle_flight_rejects_an_outlier_of_the_fit(flight):
    from evloc_jax.data.m3ed import M3EDSequence
    from evloc_jax.tracking.tracker import track

    root, name = flight
    cfg = flight_config(min_inliers=20, fit_loss="tukey", fit_scale_m=0.15, fit_scale_deg=3.0)
    seq = M3EDSequence(root, name, window_us=cfg.data.window_us)
    oracle = dense_oracle(cfg.data.max_depth)
    # the flow of window 12 (t = 0.7 s) leads to a camera 20 cm off the truth along its x axis:
    # a clean PnP solution 20 cm from a prediction near the truth, inside the gate's 25 cm, but
    # more than the fit's 15 cm scale away from the line of the other estimates (Tukey: weight 0)
    D = make_T(np.eye(3), [0.2, 0.0, 0.0])
    calls = []

    def predict(inputs):
        calls.append(1)
        if len(calls) == 13:  # one pass per window (search_passes = localize.passes = 1)
            inputs = {**inputs, "perturbation": np.linalg.inv(D)[None] @ inputs["perturbation"]}
        return oracle(inputs)

    result = track(predict, seq, cfg, init_perturbation=(0.1, -0.1, 0.02, 0.02, -0.02, 0.03),
                   progress=False, log=lambda s: None)
    f = result.frames
    assert len(calls) == len(f["frame"]) and result.times_s[12] == pytest.approx(0.7)
    assert f["est_t_err_cm"][12] > 18.0 and f["jump_cm"][12] < 25.0  # the gate passes it
    assert not f["accepted"][12] and f["reject"][12] == "fit" and f["fit_weight"][12] == 0.0
    assert str(f["reason"][12]).startswith("an outlier of the fit")
    assert f["t_err_cm"][12] < 4.0  # the pose is the fit's, not the outlier
    assert np.delete(f["accepted"], 12).all() and not result.losses
    assert np.max(f["t_err_cm"]) < 4.0 and np.max(f["r_err_deg"]) < 1.0



def test_oracle_flight_with_the_probe_tells_an_estimator_that_does_not_correct(flight):
    from evloc_jax.data.m3ed import M3EDSequence
    from evloc_jax.tracking.tracker import track

    root, name = flight
    cfg = flight_config(min_inliers=20, max_probe_ratio=0.5, search_max_probe_ratio=0.5)
    seq = M3EDSequence(root, name, window_us=cfg.data.window_us)
    oracle = dense_oracle(cfg.data.max_depth)
    start = (0.2, -0.15, 0.05, 0.04, -0.03, 0.05)
    f = track(oracle, seq, cfg, init_perturbation=start, max_frames=12, progress=False,
              log=lambda s: None).frames
    # from both starts the oracle lands at the truth: the estimates agree
    assert f["accepted"].all() and np.max(f["probe_ratio"]) < 0.2
    assert np.max(f["t_err_cm"]) < 4.0

    def blind(inputs):
        # every start corrected by the prediction's own correction: the estimate moves with its start
        P = inputs["perturbation"]
        return oracle({**inputs, "perturbation": np.broadcast_to(P[:1], P.shape)})

    f = track(blind, seq, cfg, init_perturbation=start, max_frames=12, progress=False,
              log=lambda s: None).frames
    # (never acquired: the prediction stays at the start while the camera flies on, and the last
    # windows' corrections are too far for the search's jump limits too)
    assert not f["accepted"].any() and f["reject"][0] == "probe"
    assert set(f["reject"].tolist()) <= {"probe", "jump"}
    assert np.min(f["probe_ratio"]) > 0.8 and np.max(f["probe_ratio"]) < 1.2

def run_cli(args, capsys):
    from evloc_jax.cli import main

    rc = main(args)
    return rc, capsys.readouterr()


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    from evloc_jax.config import load_config

    folder = tmp_path_factory.mktemp("ckpt")
    path = write_toml(folder / "tiny.toml", {
        "data": {"crop": [48, 64], "representation": "count", "batch_size": 1},
        "model": MODEL, "localize": {"iters": 2},
        "track": {"search_iters": 2, "search_passes": 1, "overlays": 2, "min_inliers": 4}})
    random_checkpoint(load_config(path), folder / "run", seed=2)
    return folder / "run", path


def test_track_command_end_to_end(flight, tiny_ckpt, tmp_path, capsys):
    import matplotlib.image as mpimg

    from evloc_jax.tracking.trajectory import read_tum

    root, name = flight
    ckpt, config = tiny_ckpt
    out = tmp_path / "out"
    rc, text = run_cli(["track", "--ckpt", str(ckpt), "--config", str(config), "--sequence",
                        str(root / name), "--init-perturbation", "0.1,0,0,1,0,0", "--max-frames", "6",
                        "--out", str(out), "--no-progress"], capsys)
    assert rc == 0, text.err
    assert "tracked tiny_flight (left): 6 windows" in text.out and "frames/s" in text.out
    assert "ATE (no alignment)" in text.out
    t_est, P = read_tum(out / "estimate.tum")
    t_gt, Q = read_tum(out / "groundtruth.tum")
    np.testing.assert_allclose(t_est, t_gt)
    assert len(P) == 6 and t_est[0] == pytest.approx(0.1)
    with open(out / "frames.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 6 and rows[0]["state"] == "search"
    assert {"t_err_cm", "accepted", "lost", "inliers", "residual_px", "jump_cm"} <= set(rows[0])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 6 and summary["accepted"] + summary["rejected"] == 6
    assert summary["frames_per_second"] > 0 and summary["ate"]["alignment"] == "none"
    # the first window's error is the perturbation's when it was rejected, else the estimate's
    assert float(rows[0]["pred_t_err_cm"]) == pytest.approx(10.0, abs=0.05)
    for png in ["trajectory.png", "errors.png"] + [f"overlays/{p.name}" for p in (out / "overlays").iterdir()]:
        assert mpimg.imread(out / png).ndim == 3
    assert len(list((out / "overlays").iterdir())) == 2
    assert not list(out.rglob(".*"))  # no temporary file left


def one_error_line(text) -> str:
    lines = [s for s in text.err.splitlines() if s.strip()]
    assert len(lines) == 1, text.err
    return lines[0]


def test_track_bad_inputs_are_one_line_each_and_write_nothing(flight, tiny_ckpt, tmp_path, capsys):
    import h5py

    from conftest import write_tiny_m3ed

    root, name = flight
    ckpt, config = tiny_ckpt
    base = ["track", "--ckpt", str(ckpt), "--config", str(config), "--no-progress"]
    out = tmp_path / "out"

    # a sequence shorter than one window: two poses 50 ms apart
    short = tmp_path / "short"
    short.mkdir()
    write_tiny_m3ed(short, "short", with_ovc=False)
    with h5py.File(short / "short_pose_gt.h5", "r+") as f:
        for key in ("ts", "Ln_T_L0", "Cn_T_C0", "ts_map_prophesee_left"):
            data = f[key][:2]
            del f[key]
            f[key] = data
        f["ts"][...] = [50_000, 100_000]
    rc, text = run_cli(base + ["--sequence", str(short / "short"), "--out", str(out)], capsys)
    line = one_error_line(text)
    assert rc == 2 and "no whole 100 ms event window" in line and "span 50 ms" in line

    # a NaN in the initial pose: as a perturbation, and in a pose file
    rc, text = run_cli(base + ["--sequence", str(root / name), "--out", str(out),
                               "--init-perturbation", "0.1,nan,0,0,0,0"], capsys)
    assert rc == 2 and "--init-perturbation" in one_error_line(text) and "NaN" in text.err
    pose = tmp_path / "pose.txt"
    pose.write_text("1 0 0 0\n0 1 0 nan\n0 0 1 0\n0 0 0 1\n")
    rc, text = run_cli(base + ["--sequence", str(root / name), "--out", str(out), "--init",
                               str(pose)], capsys)
    assert rc == 2 and "--init" in one_error_line(text) and "NaN" in text.err

    # an initial pose outside the map: 100 m away
    far = tmp_path / "far.npy"
    np.save(far, make_T(np.eye(3), [100.0, 0.0, 0.0]))
    rc, text = run_cli(base + ["--sequence", str(root / name), "--out", str(out), "--init",
                               str(far)], capsys)
    line = one_error_line(text)
    assert rc == 2 and "initial pose sees no map point" in line and "--init" in line
    assert "[100.0, 0.0, 0.0]" in line

    # an output folder that cannot be written: a file stands on its path
    blocker = tmp_path / "blocker"
    blocker.write_text("a file")
    rc, text = run_cli(base + ["--sequence", str(root / name), "--out", str(blocker / "out")], capsys)
    line = one_error_line(text)
    assert rc == 2 and "--out" in line and "is a file" in line
    assert blocker.read_text() == "a file"

    assert not out.exists()  # nothing written by any of them


def test_prediction_holds_after_coast_s_while_lost(flight):
    """The gap flight of the test above: with ``coast_s`` 0.1 s the prediction follows the fit for
    0.1 s past the last accepted window (0.6 s), then holds that pose through the gap; unbounded
    (``inf``) it moves on with the camera. Both find the flight again after the gap."""
    from evloc_jax.data.m3ed import M3EDSequence
    from evloc_jax.tracking.tracker import track

    root, name = flight
    runs = {}
    for coast in (0.1, float("inf")):
        cfg = flight_config(lost_after=3, min_inliers=20, coast_s=coast)
        seq = M3EDSequence(root, name, window_us=cfg.data.window_us)
        runs[coast] = track(dense_oracle(cfg.data.max_depth), seq, cfg,
                            init_perturbation=(0.2, -0.15, 0.05, 0.04, -0.03, 0.05),
                            drop_us=[(550_000, 1_000_000)], progress=False, log=lambda s: None)
    held, moving = runs[0.1], runs[float("inf")]
    t = held.times_s
    gap = (t > 0.7 + 1e-6) & (t <= 1.0 + 1e-6)
    at_coast = int(np.flatnonzero(np.isclose(t, 0.7))[0])
    assert not held.frames["accepted"][gap].any()
    for T in held.T_est[gap]:  # the pose reached at 0.6 + 0.1 s, held
        np.testing.assert_allclose(T, held.T_est[at_coast], atol=1e-9)
    steps = np.linalg.norm(np.diff(moving.T_est[gap][:, :3, 3], axis=0), axis=1)
    assert np.all(steps > 1e-3)  # unbounded: the prediction moves on, window by window
    np.testing.assert_allclose(moving.T_est[t <= 0.7 + 1e-6], held.T_est[t <= 0.7 + 1e-6], atol=1e-9)
    for result in (held, moving):
        assert len(result.losses) == 1 and result.losses[0]["recovered_s"] == pytest.approx(1.05)


def test_a_flight_never_acquired_is_not_reported_as_never_lost():
    from evloc_jax.tracking.report import format_summary

    summary = {"sequence": "s", "camera": "left", "frames": 198, "t_first_s": 0.15,
               "t_last_s": 10.0, "frames_per_second": 1.5, "accepted": 0, "rejected": 198,
               "rejected_by_reason": {"residual": 198}, "losses": []}
    lines = format_summary(summary).splitlines()
    assert lines[1] == "accepted 0, rejected 198 (198 residual)"
    assert lines[2] == "never acquired: still searching after all 198 windows"
    tracked = format_summary({**summary, "accepted": 150, "rejected": 48,
                              "rejected_by_reason": {"jump": 48}}).splitlines()
    assert tracked[2] == "never lost"
