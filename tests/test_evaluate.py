"""Evaluation (evaluation.harness, report, plots; weights) and the `evloc evaluate` / `evloc localize`
commands, on a tiny simulated sequence (64 x 48 pixels, 11 poses, 7 test samples).

Event frames are written to the cache (random frames): the flow predictors used here either
ignore them (oracles) or only need the shapes right (a random tiny network), and the cache path
keeps these tests independent of the events package.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from conftest import angle_deg, dense_oracle, perturbation_matrices

W, H, NAME = 64, 48, "tiny_eval"


def test_oracle_flow_gives_near_zero_errors_and_writes_outputs(tiny_set, tmp_path):
    from evloc_jax.evaluation import evaluate

    cfg = tiny_set["cfg"]
    res = evaluate(cfg, dense_oracle(cfg.data.max_depth), out_dir=tmp_path, overlays=2, progress=False)
    rec, s = res.records, res.summary
    assert len(rec["id"]) == 7 and s["evaluated"] == 7 and s["empty_views"] == 0
    # initial errors: the perturbation itself, |t| of S^-1 = |t| and the angle of R (numpy)
    S = perturbation_matrices(tiny_set["perturbations"])
    np.testing.assert_allclose(rec["init_t_cm"], np.linalg.norm(S[:, :3, 3], axis=1) * 100, rtol=1e-4)
    np.testing.assert_allclose(rec["init_r_deg"], angle_deg(S[:, :3, :3]), atol=2e-3)
    assert s["initial"]["t_mean_cm"] > 20 and s["initial"]["r_mean_deg"] > 2
    # the oracle's pose: near zero against ~40 cm / ~5 deg initial errors
    assert rec["success"].all() and s["outliers"] == 0
    assert rec["ref_t_cm"].max() < 1.0 and rec["ref_r_deg"].max() < 0.3, (rec["ref_t_cm"], rec["ref_r_deg"])
    assert s["refined"]["t_median_cm"] == pytest.approx(np.median(rec["ref_t_cm"]))
    assert s["successes_only"]["refined"] == s["refined"]
    # files: CSV rows = samples, JSON = summary, PNGs readable
    with open(res.files["csv"]) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 7 and [int(r["id"]) for r in rows] == list(range(7))
    assert {int(r["pose_index"]) for r in rows} == set(range(2, 9))
    np.testing.assert_allclose([float(r["ref_t_cm"]) for r in rows], rec["ref_t_cm"], rtol=1e-5)
    assert json.loads(Path(res.files["summary"]).read_text()) == json.loads(json.dumps(s))
    import matplotlib.image as mpimg

    assert len(res.files["overlays"]) == 2
    for png in [res.files["errors_plot"], *res.files["overlays"]]:
        img = mpimg.imread(png)
        assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100 and img.std() > 0.01
    assert "initial" in res.table and "refined" in res.table and "outliers 0" in res.table


def test_more_passes_refine_a_shrunk_flow(tiny_set):
    """localize.passes: a predictor that moves every pixel only half way (0.5 x the oracle's flow)
    leaves about half of the perturbation after one PnP; each further pass (the map projected
    at the estimate, the flow predicted again) removes about half of what is left. With the
    exact oracle a second pass stays exact (a wrong composition would undo the first pass)."""
    import dataclasses

    from evloc_jax.evaluation import evaluate

    cfg = tiny_set["cfg"]
    oracle = dense_oracle(cfg.data.max_depth)
    medians = []
    for passes in (1, 2, 3):
        c = dataclasses.replace(cfg, localize=dataclasses.replace(cfg.localize, passes=passes))
        res = evaluate(c, lambda b: 0.5 * oracle(b), overlays=0, progress=False)
        assert res.summary["outliers"] == 0
        medians.append((res.summary["refined"]["t_median_cm"], res.summary["refined"]["r_median_deg"]))
    init = res.summary["initial"]
    assert medians[0][0] < 0.7 * init["t_median_cm"] and medians[0][1] < 0.7 * init["r_median_deg"]
    for before, after in zip(medians, medians[1:]):
        assert after[0] < 0.7 * before[0] and after[1] < 0.7 * before[1], medians
    c = dataclasses.replace(cfg, localize=dataclasses.replace(cfg.localize, passes=2))
    res = evaluate(c, oracle, overlays=0, progress=False)
    assert res.records["ref_t_cm"].max() < 1.0 and res.records["ref_r_deg"].max() < 0.3
    with pytest.raises(ValueError, match="localize.passes"):
        dataclasses.replace(cfg.localize, passes=0)


def test_target_flow_oracle_epe_f1_and_limit(tiny_set):
    """The target flow itself scores EPE 0 / F1 0; a zero flow scores the mean target magnitude
    over the masked pixels (numpy, pixel-weighted), and F1 = share of pixels with |target| > 3."""
    from evloc_jax.data.samples import SampleSource
    from evloc_jax.evaluation import evaluate

    cfg = tiny_set["cfg"]
    source = SampleSource(cfg.data, "test")
    exact = evaluate(cfg, lambda b: b["flow"], limit=3, overlays=0, progress=False, source=source)
    assert len(exact.records["id"]) == 3
    assert exact.summary["epe_px"] == 0.0 and exact.summary["f1_percent"] == 0.0
    zero = evaluate(cfg, lambda b: np.zeros_like(b["flow"]), limit=3, overlays=0, progress=False,
                    source=source)
    mags = []
    for k in range(3):
        smp = source.sample(k)
        m = np.linalg.norm(smp["flow"].astype(np.float64), axis=-1)[smp["mask"]]
        mags.append(m)
    mags = np.concatenate(mags)
    assert zero.summary["epe_px"] == pytest.approx(mags.mean(), rel=1e-5)
    assert zero.summary["f1_percent"] == pytest.approx(100 * np.mean(mags > 3), rel=1e-5)
    np.testing.assert_array_equal(zero.records["flow_pixels"], exact.records["flow_pixels"])


def test_reference_metric_and_empty_views(tiny_set, tmp_path):
    """metric="reference": a (near) perfect estimate scores |(I - R) t| (method.md §11, numpy), rotation
    as "exact". A perturbation that turns the camera around gives an empty view: counted, listed,
    not in the statistics, no crash."""
    import dataclasses

    from evloc_jax.data.splits import write_perturbations
    from evloc_jax.evaluation import evaluate
    from evloc_jax.geometry.se3 import read_perturbations

    cfg = tiny_set["cfg"]
    params = np.asarray(read_perturbations(tiny_set["perturbations"]))
    params[1, 4] = np.pi  # ry = 180 deg: the initial camera looks away from the room's map
    csv_path = tmp_path / "turned.csv"
    write_perturbations(csv_path, params)
    cfg2 = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, test_perturbations=str(csv_path)))
    oracle = dense_oracle(cfg.data.max_depth)
    ex = evaluate(cfg2, oracle, limit=3, overlays=0, progress=False, metric="exact")
    ref = evaluate(cfg2, oracle, limit=3, overlays=0, progress=False, metric="reference")
    for r in (ex, ref):
        assert r.summary["empty_views"] == 1 and r.summary["evaluated"] == 2
        assert r.records["view_ok"].tolist() == [True, False, True]
        assert "empty views 1" in r.table
    assert ref.summary["metric"] == "reference" and ex.summary["metric"] == "exact"
    S = perturbation_matrices(csv_path)[[0, 2]]
    expected = np.linalg.norm(S[:, :3, 3] - np.einsum("nij,nj->ni", S[:, :3, :3], S[:, :3, 3]), axis=1) * 100
    got = ref.records["ref_t_cm"][[0, 2]]
    np.testing.assert_allclose(got, expected, atol=1.0)
    assert expected.min() > 2.0 and ex.records["ref_t_cm"][[0, 2]].max() < 1.0
    np.testing.assert_allclose(ref.records["ref_r_deg"], ex.records["ref_r_deg"], atol=1e-4)
    np.testing.assert_allclose(ref.records["init_t_cm"], ex.records["init_t_cm"], rtol=1e-5)


def test_the_pipeline_projects_the_samples_depth_input_and_the_true_view(tiny_set):
    """method.md §5 direction: the initial view of the local map, projected by the pipeline, is
    the sample's depth input bit for bit (data and the pipeline agree); seen from S it is the
    true view (the map in the true camera frame, projected directly)."""
    from evloc_jax.data.samples import SampleSource
    from evloc_jax.evaluation.harness import local_map
    from evloc_jax.geometry.flow_target import initial_view
    from evloc_jax.pose.localize import depth_inputs

    cfg = tiny_set["cfg"]
    source = SampleSource(cfg.data, "test")
    for k in range(3):
        smp = source.sample(k)
        points = local_map(source, source.ids[k])
        S = smp["perturbation"].astype(np.float64)
        maps = [np.asarray(initial_view(points, S))] * 2
        intr = np.tile(smp["intrinsics"], (2, 1))
        views = depth_inputs(maps, np.stack([np.eye(4), S]), intr, H, W)
        np.testing.assert_array_equal(views[0], smp["depth"])
        assert (smp["depth"] > 0).sum() > 100
        true_view = depth_inputs([points], np.eye(4)[None], intr[:1], H, W)[0]
        assert np.isclose(views[1], true_view, atol=1e-4).mean() > 0.99
        assert not np.isclose(views[0], views[1], atol=1e-4).mean() > 0.9  # the poses do differ


def test_load_model_orbax_and_pth(tiny_set, tiny_ckpt, tmp_path):
    import jax

    from evloc_jax.models import release
    from evloc_jax.weights import checkpoint_config, load_model

    path, _, variables = tiny_ckpt
    cfg = tiny_set["cfg"]
    latest = path / "checkpoints" / "latest"
    assert checkpoint_config(path) == cfg and checkpoint_config(path / "checkpoints") == cfg
    assert checkpoint_config(latest) == cfg
    same = lambda a, b: jax.tree.all(jax.tree.map(lambda x, y: np.array_equal(np.asarray(x), y), a, b))
    for c in (cfg, None):
        for where in (path, latest):  # a run folder, or its checkpoints/latest itself
            _, v = load_model(where, c)
            assert same(v, variables)
    pth = tmp_path / "tiny.pth"
    release.export(pth, variables, cfg.model)
    model, v = load_model(pth, cfg)
    assert model.config.feature_dim == 32 and model.config.corr_radius == 2 and same(v, variables)
    with pytest.raises(FileNotFoundError, match="no best/ or latest/"):
        load_model(tmp_path, cfg)


def test_the_config_of_a_pth_is_the_toml_beside_it(tmp_path):
    from evloc_jax.config import Config
    from evloc_jax.weights import config_beside, resolve_config

    pth = tmp_path / "net.pth"
    pth.write_bytes(b"weights")
    assert config_beside(pth) is None and resolve_config(pth) == Config()  # no TOML: defaults
    (tmp_path / "net.toml").write_text("[data]\ncrop = [64, 96]\n")
    assert config_beside(pth) == tmp_path / "net.toml"
    assert resolve_config(pth).data.crop == (64, 96)
    other = tmp_path / "other.toml"
    other.write_text("[data]\ncrop = [32, 48]\n")
    assert resolve_config(pth, other).data.crop == (32, 48)  # an explicit config wins
    assert config_beside(tmp_path / "missing.pth") is None  # not a file
    (tmp_path / "run.toml").write_text("")
    (tmp_path / "run").mkdir()
    assert config_beside(tmp_path / "run") is None  # a run folder has its config inside


def test_evaluate_command_with_a_tiny_network(tiny_set, tiny_ckpt, tmp_path, capsys):
    from evloc_jax.cli import main

    path, _, _ = tiny_ckpt
    out = tmp_path / "res"
    rc = main(["evaluate", "--config", str(tiny_set["toml"]), "--ckpt", str(path), "--out", str(out),
               "--limit", "2", "--metric", "reference", "--overlays", "1", "--no-progress"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "refined" in text and "metric reference" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["samples"] == 2 and summary["metric"] == "reference"
    assert summary["outliers"] + summary["successes"] == 2 and summary["epe_px"] > 0
    with open(out / "samples.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 and all(float(r["epe"]) > 0 for r in rows)
    for r in rows:  # an outlier keeps its initial pose
        if r["success"] == "0":
            assert r["ref_t_cm"] == r["init_t_cm"]
    assert (out / "errors.png").stat().st_size > 1000 and len(list((out / "overlays").glob("*.png"))) == 1
    assert main(["evaluate", "--config", str(tiny_set["toml"]), "--ckpt", str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_localize_command(tiny_set, tiny_ckpt, tmp_path, capsys):
    """`evloc localize` from a frame + a world-frame map + the initial camera pose: the JSON's
    refined pose is T_world_init @ inv(S) and S is rigid; the camera-frame map gives the same S."""
    from evloc_jax.cli import main
    from evloc_jax.data.m3ed import M3EDSequence

    path, _, _ = tiny_ckpt
    seq = M3EDSequence(tiny_set["data"]["root"], NAME)
    calib = seq.calib("left")
    points_cam = seq.local_map(4, "left")
    rng = np.random.default_rng(5)
    frame = rng.random((H, W, 2)).astype(np.float32)
    np.save(tmp_path / "frame.npy", frame)
    T_world_init = np.eye(4)
    T_world_init[:3, 3] = [1.0, -2.0, 0.5]
    c, s = np.cos(0.3), np.sin(0.3)
    T_world_init[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    world = points_cam @ T_world_init[:3, :3].T + T_world_init[:3, 3]
    np.save(tmp_path / "map_world.npy", world)
    np.save(tmp_path / "map_cam.npy", points_cam)
    np.savetxt(tmp_path / "pose.txt", T_world_init)
    intr = ",".join(str(v) for v in calib.intrinsics)
    common = ["localize", "--frame", str(tmp_path / "frame.npy"), "--intrinsics", intr,
              "--ckpt", str(path)]
    rc = main(common + ["--map", str(tmp_path / "map_world.npy"), "--pose", str(tmp_path / "pose.txt"),
                        "--out", str(tmp_path / "a.json")])
    assert rc == 0, capsys.readouterr().err
    a = json.loads((tmp_path / "a.json").read_text())
    S = np.asarray(a["S_init_to_refined"])
    np.testing.assert_allclose(S[:3, :3] @ S[:3, :3].T, np.eye(3), atol=1e-6)
    np.testing.assert_allclose(np.asarray(a["T_world_cam_refined"]), T_world_init @ np.linalg.inv(S),
                               atol=1e-9)
    assert a["crop"] == [H, W] and a["num_matches"] > 0 and "T_world_cam_refined" in capsys.readouterr().out
    rc = main(common + ["--map", str(tmp_path / "map_cam.npy"), "--out", str(tmp_path / "b.json")])
    assert rc == 0
    b = json.loads((tmp_path / "b.json").read_text())
    np.testing.assert_allclose(np.asarray(b["S_init_to_refined"]), S, atol=1e-4)
    # events from an npz and from the M3ED file: the same window, the same frame, the same pose
    win = seq.event_window(4, "left")
    t_end = int(seq.ts[4])
    np.savez(tmp_path / "ev.npz", x=win.x, y=win.y, t=win.t, p=win.p, height=H, width=W)
    rc = main(["localize", "--events", str(tmp_path / "ev.npz"), "--t-end", str(t_end), "--intrinsics", intr,
               "--map", str(tmp_path / "map_cam.npy"), "--ckpt", str(path),
               "--out", str(tmp_path / "c.json")])
    assert rc == 0, capsys.readouterr().err
    h5 = Path(tiny_set["data"]["root"]) / f"{NAME}_data.h5"
    rc = main(["localize", "--h5", str(h5), "--t-end", str(t_end), "--map", str(tmp_path / "map_cam.npy"),
               "--ckpt", str(path), "--out", str(tmp_path / "d.json")])
    assert rc == 0, capsys.readouterr().err
    c, d = (json.loads((tmp_path / f).read_text()) for f in ("c.json", "d.json"))
    assert c["window"]["events"] == d["window"]["events"] == len(win.t) > 0
    np.testing.assert_array_equal(c["S_init_to_refined"], d["S_init_to_refined"])
    np.testing.assert_allclose(d["crop_intrinsics"], calib.intrinsics, rtol=1e-6)  # crop = full image
    # bad input: one clear line, exit 2
    assert main(["localize", "--frame", str(tmp_path / "frame.npy"), "--map", str(tmp_path / "map_cam.npy"),
                 "--ckpt", str(path)]) == 2
    assert "--intrinsics" in capsys.readouterr().err
    assert main(common + ["--map", str(tmp_path / "map_cam.npy"), "--crop", "96,64"]) == 2
    assert "that fit the 48x64 image" in capsys.readouterr().err
    # localize.edge_align: the PnP estimate is kept beside the aligned one, both rigid
    toml = Path(tiny_set["toml"]).read_text().replace("[localize]\n", "[localize]\nedge_align = true\n")
    (tmp_path / "edges.toml").write_text(toml)
    rc = main(common + ["--map", str(tmp_path / "map_cam.npy"), "--config", str(tmp_path / "edges.toml"),
                        "--out", str(tmp_path / "e.json")])
    assert rc == 0, capsys.readouterr().err
    e = json.loads((tmp_path / "e.json").read_text())
    assert e["edge_aligned"] and "edge_points" in e and "edge points" in capsys.readouterr().out
    np.testing.assert_allclose(np.asarray(e["S_init_to_pnp"]), S, atol=1e-4)  # the same PnP as b
    R = np.asarray(e["S_init_to_refined"])[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
    assert not b["edge_aligned"] and b["S_init_to_pnp"] == b["S_init_to_refined"]


def test_memoised_predicts_once_per_input_and_tells_inputs_apart():
    from evloc_jax.evaluation import memoised

    calls = []

    def predict(batch):
        calls.append(1)
        return batch["depth"] * 2 + batch["events"][..., :1]

    cached = memoised(predict)
    rng = np.random.default_rng(0)
    a = {"depth": rng.random((2, 8, 8, 1), np.float32), "events": rng.random((2, 8, 8, 2), np.float32)}
    first = cached(a)
    again = cached({k: v.copy() for k, v in a.items()})  # equal content, other arrays
    assert len(calls) == 1 and np.array_equal(first, again)
    other_events = dict(a, events=a["events"] + 1)  # same depth, another event frame
    np.testing.assert_array_equal(cached(other_events), predict(other_events))
    other_depth = dict(a, depth=a["depth"] + 1)
    np.testing.assert_array_equal(cached(other_depth), predict(other_depth))
    assert len(calls) == 5  # the first input once; each new one once cached and once directly
    cached(other_depth)
    assert len(calls) == 5  # remembered


def test_library_localize_evaluate_and_the_command_give_the_same_pose(tiny_set, tiny_ckpt, tmp_path,
                                                                      capsys):
    """One pipeline: ``pose.localize.localize`` on a sample's event frame and initial-view map,
    ``evloc evaluate`` (its CSV, and ``evaluate``'s records) and ``evloc localize`` on the same
    frame and map give the same pose, with two passes and the edge alignment on (so every step
    of the pipeline is in the comparison)."""

    from evloc_jax.cli import main
    from evloc_jax.config import load_config
    from evloc_jax.data import cache
    from evloc_jax.data.samples import SampleSource
    from evloc_jax.evaluation import evaluate
    from evloc_jax.evaluation.harness import local_map
    from evloc_jax.geometry.flow_target import initial_view
    from evloc_jax.geometry.se3 import params_to_transform
    from evloc_jax.pose.localize import localize, network_predictor

    path, model, variables = tiny_ckpt
    # sparse event frames (a tenth of the pixels), so that the edge alignment has edges to move to
    rng = np.random.default_rng(1)
    for i in range(11):
        frame = rng.random((H, W, 2)).astype(np.float32) * (rng.random((H, W, 1)) < 0.1)
        cache.save_atomic(cache.item_path(tmp_path / "cache", NAME, "left", "frames_tsts", i),
                          frame / frame.max())
    settings = ["localize.passes=2", "localize.edge_align=true",
                f"data.cache_dir='{tmp_path / 'cache'}'"]
    cfg = load_config(tiny_set["toml"], settings)
    n = 3
    res = evaluate(cfg, network_predictor(model, variables, cfg.localize.iters), limit=n,
                   overlays=0, progress=False)
    out = tmp_path / "eval"
    assert main(["evaluate", "--config", str(tiny_set["toml"]), "--ckpt", str(path), "--out",
                 str(out), "--limit", str(n), "--overlays", "0", "--no-progress",
                 *[x for s in settings for x in ("--set", s)]]) == 0
    with open(out / "samples.csv") as f:
        rows = list(csv.DictReader(f))
    est_cols = ["est_tx", "est_ty", "est_tz", "est_rx", "est_ry", "est_rz"]
    source = SampleSource(cfg.data, "test")
    moved = aligned = 0
    for k in range(n):
        smp = source.sample(k)
        points = np.asarray(initial_view(local_map(source, source.ids[k]), smp["perturbation"]))
        d = cfg.data
        S_lib, info = localize(smp["events"], points, smp["intrinsics"], model, variables,
                               options=cfg.localize, edge=cfg.edge_align, max_depth=d.max_depth,
                               kernel=d.occlusion_kernel, threshold=d.occlusion_threshold)
        S_eval = np.asarray(params_to_transform(np.asarray(
            [res.records[c][k] for c in est_cols], np.float32)), np.float64)
        S_csv = np.asarray(params_to_transform(np.asarray(
            [float(rows[k][c]) for c in est_cols], np.float32)), np.float64)
        np.save(tmp_path / "frame.npy", smp["events"])
        np.save(tmp_path / "map.npy", points)
        intr = ",".join(str(float(v)) for v in smp["intrinsics"])  # the crop is the full image
        assert main(["localize", "--frame", str(tmp_path / "frame.npy"), "--map",
                     str(tmp_path / "map.npy"), "--intrinsics", intr, "--ckpt", str(path),
                     "--out", str(tmp_path / "one.json"),
                     *[x for s in settings for x in ("--set", s)]]) == 0
        S_cmd = np.asarray(json.loads((tmp_path / "one.json").read_text())["S_init_to_refined"])
        assert info["success"] == bool(res.records["success"][k]) and info["success"]
        np.testing.assert_allclose(S_cmd, S_lib, atol=1e-9)
        np.testing.assert_allclose(S_eval, S_lib, atol=2e-6)
        np.testing.assert_allclose(S_csv, S_lib, atol=2e-5)
        moved += not np.allclose(S_lib, np.eye(4), atol=1e-4)
        aligned += not np.allclose(S_lib, info["S_pnp"], atol=1e-4)
    assert moved > 0 and aligned > 0  # not identities, and the alignment moved some
    capsys.readouterr()
