"""experiments.synthetic_data simulates the scenes of data.synthetic.splits: the right seed and
camera for each name, trial fields reaching the simulator, bad groups and names refused before
anything is written. (The splits' disjointness: tests/test_synthetic_splits.py.)"""

import pytest

from evloc_jax.data.synthetic import splits
from experiments import synthetic_data as sd


def test_the_demo_scene_is_the_demo_commands_default():
    from evloc_jax.cli import build_parser

    assert build_parser().parse_args(["demo"]).seed == splits.scenes("small", "demo")[0].seed


def test_groups_and_fields_reach_the_simulator_and_bad_ones_fail(tmp_path, monkeypatch, capsys):
    from evloc_jax.data import synthetic as sim_module

    seen = []
    monkeypatch.setattr(sim_module, "simulate_sequence",
                        lambda out, name, cfg, seed, report=None: seen.append((name, cfg, seed)))
    assert sd.main(["--out", str(tmp_path), "--only", "val", "--set", "map_spacing=0.05"]) == 0
    assert [n for n, _, _ in seen] == [s.name for s in splits.scenes("small", "val")]
    name, cfg, seed = seen[0]
    assert name == "synth_val_0" and seed == 60 and cfg.map_spacing == 0.05 and cfg.width == 160
    seen.clear()
    assert sd.main(["--out", str(tmp_path), "--camera", "large", "--only", "test"]) == 0
    assert len(seen) == 24 and seen[0][1].width == 320 and seen[0][2] == 9000
    with pytest.raises(SystemExit) as exc:
        sd.main(["--out", str(tmp_path), "--only", "vall"])
    assert exc.value.code == 2 and "unknown group(s) vall" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        sd.main(["--out", str(tmp_path), "--only", "val", "--set", "map_spacin=0.05"])
    assert exc.value.code == 2 and "unknown SimulationConfig field" in capsys.readouterr().err


def test_simulate_names_a_sequence_it_has_no_settings_for(tmp_path):
    with pytest.raises(SystemExit, match="no simulator settings for synth_train_9999"):
        sd.simulate(str(tmp_path), ["synth_val_0", "synth_train_9999"])
    assert not any(tmp_path.iterdir())  # checked before anything is written
