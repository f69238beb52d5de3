"""The command line's one error handler: every bad input is one line on stderr and exit status 2,
checked before the work; Ctrl-C is status 130; an internal error is one line and status 1 with
the traceback behind --debug; a full disk is one line and leaves nothing half-written; an empty
event window is a counted failure, never "localised"."""

from __future__ import annotations

import errno
import json

import h5py
import numpy as np
import pytest

from conftest import TINY_H, TINY_NAME, TINY_W
from evloc_jax.cli import main


def one_error_line(capsys, *words) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("evloc ") and "Traceback" not in err, err
    for w in words:
        assert w in err, (w, err)
    return err


@pytest.fixture
def inputs(tiny_set, tiny_ckpt, tmp_path):
    """A valid frame, map, pose and intrinsics for `evloc localize`, and the checkpoint."""
    from evloc_jax.data.m3ed import M3EDSequence

    seq = M3EDSequence(tiny_set["data"]["root"], TINY_NAME)
    np.save(tmp_path / "frame.npy", np.random.default_rng(0).random((TINY_H, TINY_W, 2)).astype(np.float32))
    np.save(tmp_path / "map.npy", seq.local_map(4, "left"))
    np.savetxt(tmp_path / "pose.txt", np.eye(4))
    intr = ",".join(str(v) for v in seq.calib("left").intrinsics)
    return {"seq": seq, "intr": intr, "ckpt": str(tiny_ckpt[0]), "dir": tmp_path}


def localize_args(inp, **replace):
    args = {"--frame": str(inp["dir"] / "frame.npy"), "--map": str(inp["dir"] / "map.npy"),
            "--intrinsics": inp["intr"], "--ckpt": inp["ckpt"], "--out": str(inp["dir"] / "o.json")}
    args.update(replace)
    return ["localize"] + [x for k, v in args.items() if v is not None for x in (k, v)]


def test_outputs_are_checked_before_the_work(inputs, tiny_set, tmp_path, capsys):
    (tmp_path / "a_dir").mkdir()
    assert main(localize_args(inputs, **{"--out": str(tmp_path / "a_dir")})) == 2
    one_error_line(capsys, "--out", "is a folder")
    (tmp_path / "a_file").write_text("x")
    assert main(["simulate", "--out", str(tmp_path / "a_file"), "--set", "duration=0.2"]) == 2
    one_error_line(capsys, "--out", "is a file")
    assert main(["evaluate", "--config", str(tiny_set["toml"]), "--ckpt", inputs["ckpt"],
                 "--out", str(tmp_path / "a_file")]) == 2
    one_error_line(capsys, "--out", "is a file")
    assert (tmp_path / "a_file").read_text() == "x"


@pytest.mark.parametrize("what, content, words", [
    ("--map", "dir", ["--map", "is a folder"]),
    ("--map", "text", ["--map", "is not a point map"]),
    ("--map", "nan", ["--map", "NaN or infinite"]),
    ("--map", "missing", ["--map", "does not exist"]),
    ("--pose", "zeros", ["--pose", "last row must be [0, 0, 0, 1]"]),
    ("--pose", "text", ["--pose", "is not a 4 x 4 matrix"]),
    ("--pose", "scaled", ["--pose", "not orthonormal"]),
    ("--pose", "nan", ["--pose", "NaN or inf"]),
    ("--frame", "big", ["--frame", "in [0, 1]"]),
    ("--intrinsics", "1,2,3", ["--intrinsics must be 4 comma-separated finite numbers"]),
    ("--intrinsics", "0,0,3,4", ["focal lengths fx, fy must be > 0"]),
])
def test_bad_inputs_are_one_line(inputs, capsys, what, content, words):
    d = inputs["dir"]
    value = content
    if what == "--map":
        value = str(d / f"map_{content}")
        if content == "dir":
            (d / value).mkdir()
        elif content == "text":
            (d / "map_text").write_text("not a map\n")
        elif content == "nan":
            value = str(d / "map_nan.npy")
            np.save(value, np.array([[1.0, 2.0, np.nan], [0.0, 0.0, 3.0]]))
    elif what == "--pose":
        value = str(d / f"pose_{content}.txt")
        pose = {"zeros": np.zeros((4, 4)), "scaled": np.diag([2.0, 2.0, 2.0, 1.0]),
                "nan": np.where(np.eye(4) > 0, np.nan, 0.0)}.get(content)
        if pose is None:
            (d / f"pose_{content}.txt").write_text("one two three\n")
        else:
            np.savetxt(value, pose)
    elif what == "--frame":
        value = str(d / "frame_big.npy")
        np.save(value, np.full((TINY_H, TINY_W, 2), 3.0, np.float32))
    assert main(localize_args(inputs, **{what: value})) == 2
    one_error_line(capsys, *words)
    assert not (d / "o.json").exists()


def test_a_checkpoint_that_does_not_fit_the_config(tiny_set, tiny_ckpt, tmp_path, capsys):
    from evloc_jax.models import release

    pth = tmp_path / "tiny.pth"
    release.export(pth, tiny_ckpt[2], tiny_set["cfg"].model)
    assert main(["evaluate", "--config", str(tiny_set["toml"]), "--ckpt", str(pth), "--out",
                 str(tmp_path / "r"), "--set", "model.feature_dim=16", "--limit", "1"]) == 2
    one_error_line(capsys, "does not fit the configured network", "model.feature_dim = 16")


def test_bad_settings_and_a_mistyped_perturbation_file(tiny_set, tiny_ckpt, tmp_path, capsys):
    base = ["evaluate", "--config", str(tiny_set["toml"]), "--ckpt", str(tiny_ckpt[0]), "--out",
            str(tmp_path / "r"), "--limit", "1", "--no-progress"]
    assert main(base + ["--set", "localize.itres=3"]) == 2
    one_error_line(capsys, "unknown key localize.itres")
    assert main(base + ["--set", "eval.iters=3"]) == 2
    one_error_line(capsys, "eval.iters is now localize.iters")
    assert main(base + ["--set", f"data.test_perturbations='{tmp_path / 'typo.csv'}'"]) == 2
    one_error_line(capsys, "typo.csv", "does not exist")
    assert not (tmp_path / "typo.csv").exists()  # never generated under a mistyped name


def test_internal_errors_interrupts_and_debug(monkeypatch, capsys):
    from evloc_jax.commands import info

    def boom(args):
        raise RuntimeError("a bug")

    monkeypatch.setattr(info, "run", boom)
    assert main(["info"]) == 1
    one_error_line(capsys, "internal error: RuntimeError: a bug", "--debug")
    with pytest.raises(RuntimeError, match="a bug"):
        main(["--debug", "info"])
    with pytest.raises(RuntimeError, match="a bug"):
        main(["info", "--debug"])

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(info, "run", interrupted)
    assert main(["info"]) == 130
    one_error_line(capsys, "interrupted", "nothing half-written")


def test_a_full_disk_is_one_line_and_leaves_no_partial_file(tiny_set, tiny_ckpt, tmp_path,
                                                            monkeypatch, capsys):
    from evloc_jax.data import files

    real = files.os.replace

    def full(src, dst):
        if str(dst).endswith("samples.csv"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(src, dst)

    monkeypatch.setattr(files.os, "replace", full)
    out = tmp_path / "r"
    assert main(["evaluate", "--config", str(tiny_set["toml"]), "--ckpt", str(tiny_ckpt[0]),
                 "--out", str(out), "--limit", "1", "--overlays", "0", "--no-progress"]) == 2
    err = one_error_line(capsys, "samples.csv")
    assert "space" in err.lower() or "disk" in err.lower()
    assert not out.exists() or not [p for p in out.rglob("*") if p.is_file()]


def test_an_empty_window_is_a_failure_not_a_pose(inputs, capsys):
    """--t-end past the recording: no event in the window, so no localisation: the initial pose
    is kept, the JSON says why, and nothing says "localised"."""
    seq, d = inputs["seq"], inputs["dir"]
    win = seq.event_window(4, "left")
    np.savez(d / "ev.npz", x=win.x, y=win.y, t=win.t, p=win.p, height=TINY_H, width=TINY_W)
    late = str(int(win.t.max()) + 10_000_000)
    assert main(localize_args(inputs, **{"--frame": None, "--events": str(d / "ev.npz"),
                                         "--t-end": late})) == 0
    out = capsys.readouterr().out
    assert "NOT localised (too few events in the window (0 event pixels))" in out
    assert "localised:" not in out
    result = json.loads((d / "o.json").read_text())
    assert not result["success"] and result["status"] == "too few events in the window (0 event pixels)"
    np.testing.assert_array_equal(result["S_init_to_refined"], np.eye(4))


def test_unsorted_events_in_an_hdf5_are_one_line(inputs, tiny_set, tmp_path, capsys):
    import shutil

    root = tmp_path / "bad"
    root.mkdir()
    for suffix in ("_data.h5", "_pose_gt.h5", "_global.pcd"):
        shutil.copy(f"{tiny_set['data']['root']}/{TINY_NAME}{suffix}", root / f"{TINY_NAME}{suffix}")
    with h5py.File(root / f"{TINY_NAME}_data.h5", "r+") as f:
        t = f["prophesee/left/t"][...]
        t[100:200] = t[100:200][::-1]  # a run of events out of order
        f["prophesee/left/t"][...] = t
    t_end = str(int(t[199]) + 1000)
    assert main(localize_args(inputs, **{"--frame": None, "--h5": str(root / f"{TINY_NAME}_data.h5"),
                                         "--t-end": t_end})) == 2
    one_error_line(capsys, f"{TINY_NAME}_data.h5", "prophesee/left/t")
    assert not (inputs["dir"] / "o.json").exists()
