"""The benchmark's scenes (experiments.synthetic_data): a network must never have trained on
the scene it is validated, tested or demonstrated on. A seed fixes the whole scene (room,
objects, textures, flight), so the seeds of training sequences must be disjoint from the others'."""

from experiments import synthetic_data as sd


def test_training_seeds_are_disjoint_from_validation_test_and_demo():
    from evloc_jax.cli import build_parser

    demo_seed = build_parser().parse_args(["demo"]).seed
    seed = {name: sd.SEQUENCES[name][0] for name in sd.SEQUENCES}
    train = {seed[n] for n in sd.GROUPS["train"] + sd.GROUPS["more"]}
    held_out = {seed[n] for n in sd.GROUPS["val"] + sd.GROUPS["test"]} | {demo_seed}
    assert len(sd.GROUPS["train"] + sd.GROUPS["more"]) == 300
    assert len(train) == 300, "two training sequences share a scene"
    assert not train & held_out, sorted(train & held_out)
    # the biased-label sequences are training scenes with offset labels, by design
    assert {seed[n] for n in sd.GROUPS["biased"]} <= train


def test_sensor_flags_reach_the_simulator_and_bad_groups_fail(tmp_path, monkeypatch, capsys):
    import pytest

    from evloc_jax.data import synthetic as sim_module

    seen = []
    monkeypatch.setattr(sim_module, "simulate_sequence",
                        lambda out, name, cfg, seed, report=None: seen.append((name, cfg, seed)))
    assert sd.main(["--out", str(tmp_path), "--only", "val", "--focal-ratio", "1.25",
                    "--map-spacing", "0.05"]) == 0
    (name, cfg, seed), = seen
    assert name == "synth_val_0" and seed == sd.SEQUENCES["synth_val_0"][0]
    assert cfg.focal_ratio == 1.25 and cfg.map_spacing == 0.05
    assert cfg.intrinsics[0] == 1.25 * cfg.width
    assert cfg.width == sd.SENSOR.width and cfg.texture_contrast == sd.SENSOR.texture_contrast
    seen.clear()
    assert sd.main(["--out", str(tmp_path), "--only", "val", "--texture-contrast", "0.3"]) == 0
    assert seen[0][1].texture_contrast == 0.3 and seen[0][1].focal_ratio == sd.SENSOR.focal_ratio
    with pytest.raises(SystemExit) as exc:
        sd.main(["--out", str(tmp_path), "--only", "vall"])
    assert exc.value.code == 2 and "unknown group(s) vall" in capsys.readouterr().err


def test_simulate_names_a_sequence_it_has_no_settings_for(tmp_path):
    import pytest

    with pytest.raises(SystemExit, match="no simulator settings for synth_train_9999"):
        sd.simulate(str(tmp_path), ["synth_val_0", "synth_train_9999"])
    assert not any(tmp_path.iterdir())  # checked before anything is written
