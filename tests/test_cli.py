import subprocess
import sys

import pytest

from evloc_jax import cli


def test_help_lists_available_commands(capsys):
    assert cli.main([]) == 0
    out = capsys.readouterr().out
    assert "usage: evloc" in out
    assert "info" in out


def test_info_prints_versions(capsys):
    assert cli.main(["info"]) == 0
    out = capsys.readouterr().out
    assert "evloc-jax" in out and "jax" in out and "devices" in out


def test_module_entry_point_runs():
    res = subprocess.run([sys.executable, "-m", "evloc_jax", "--help"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "usage: evloc" in res.stdout


# evloc simulate: a preset with field overrides; every error is one line and exit code 2


def _left_calib(data_h5):
    import h5py

    with h5py.File(data_h5) as f:
        cal = f["prophesee/left/calib"]
        return cal["intrinsics"][()], cal["resolution"][()], "prophesee/right" in f, "ovc" in f


def test_simulate_small_preset_writes_the_shipped_camera(tmp_path, capsys):
    import h5py
    import numpy as np

    rc = cli.main(["simulate", "--out", str(tmp_path), "--preset", "small", "--prefix", "s",
                   "--set", "duration=0.1", "--set", "right_camera=false", "--set", "map_spacing=0.3"])
    assert rc == 0
    intr, res, right, gray = _left_calib(tmp_path / "s_0_data.h5")
    np.testing.assert_array_equal(res, [160, 128])
    np.testing.assert_allclose(intr, [128.0, 128.0, 79.5, 63.5])  # focal 0.8 x 160, centre (W-1)/2
    assert not right and not gray  # right camera switched off; the preset has no grayscale frames
    with h5py.File(tmp_path / "s_0_pose_gt.h5") as g:
        np.testing.assert_array_equal(g["ts"][()], [0, 50_000, 100_000])  # the preset's 20 poses/s
    out = capsys.readouterr().out
    assert "preset small with duration=0.1 right_camera=false map_spacing=0.3: 160 x 128 px" in out
    assert "s_0 (seed 0): s_0_data.h5, s_0_pose_gt.h5, s_0_global.pcd (left " in out


def test_simulate_set_fields_and_several_sequences(tmp_path, capsys):
    from evloc_jax.data.synthetic import SimulationConfig, simulate_sequence

    rc = cli.main(["simulate", "--out", str(tmp_path / "cli"), "--sequences", "2", "--seed", "4",
                   "--set", "width=32", "--set", "height=24", "--set", "duration=0.2",
                   "--set", "right_camera=false", "--set", "map_spacing=0.3", "--set", "width=40"])
    assert rc == 0
    names = sorted(p.name for p in (tmp_path / "cli").iterdir())
    assert names == sorted(f"synthetic_{k}{s}" for k in range(2) for s in ("_data.h5", "_global.pcd", "_pose_gt.h5"))
    intr, res, right, gray = _left_calib(tmp_path / "cli" / "synthetic_1_data.h5")
    assert list(res) == [40, 24] and abs(intr[0] - 32.0) < 1e-12 and not right and gray
    # sequence 1 is seed 5 with exactly these settings
    want = simulate_sequence(tmp_path / "api", "synthetic_1", SimulationConfig(
        width=40, height=24, duration=0.2, right_camera=False, map_spacing=0.3), seed=5)
    for p in want:
        assert (tmp_path / "cli" / p.name).read_bytes() == p.read_bytes(), p.name
    out = capsys.readouterr().out
    assert "synthetic_0 (seed 4):" in out and "synthetic_1 (seed 5):" in out


@pytest.mark.parametrize("argv, words", [
    (["--set", "widht=32"], ["unknown SimulationConfig field 'widht'", "known fields: width, height"]),
    (["--set", "width=abc"], ["field 'width' expects an integer, got 'abc'", "known fields: width"]),
    (["--set", "right_camera=maybe"], ["'right_camera' expects true or false, got 'maybe'"]),
    (["--set", "width"], ["'width' is not field=value"]),
    (["--preset", "tiny"], ["unknown simulation preset 'tiny'; known presets: default, small"]),
    (["--set", "duration=0"], ["duration 0.0 s is not positive"]),
    (["--sequences", "0"], ["--sequences 0"]),
    (["--prefix", "a/b"], ["'a/b_0' is not a plain file name"]),
    (["--set", "orbit_radius=6", "--set", "room_size=6,6,3"], ["leaves the free space"]),
])
def test_simulate_bad_settings_give_one_clear_error(tmp_path, capsys, argv, words):
    out = tmp_path / "out"
    rc = cli.main(["simulate", "--out", str(out)] + argv)
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("evloc simulate: error: ") and "\n" not in err, err
    for w in words:
        assert w in err, (w, err)
    assert not out.exists()  # nothing written


def test_simulate_needs_an_output_folder(capsys):
    assert cli.main(["simulate", "--preset", "small"]) == 2
    assert capsys.readouterr().err.strip() == \
        "evloc simulate: error: give --out DIR, the folder the sequences are written to"


def test_simulate_list_presets(capsys):
    import dataclasses

    from evloc_jax.data.synthetic import SimulationConfig

    assert cli.main(["simulate", "--list-presets"]) == 0  # no --out needed
    out = capsys.readouterr().out
    presets, defaults = out.split("fields and their defaults:")
    assert "  default  " in presets and "  small  " in presets
    assert "width=160 height=128 supersample=1" in presets and "width=320" not in presets
    listed = dict(item.split("=") for item in defaults.split())
    assert list(listed) == [f.name for f in dataclasses.fields(SimulationConfig)]
    assert listed["width"] == "320" and listed["orbit_radius"] == "none" and listed["grayscale"] == "true"
