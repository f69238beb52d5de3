"""The synthetic benchmark's splits (data.synthetic.splits): disjoint seeds and names, each scene
its own perturbation seed; and the bootstrap over scenes (evaluation.statistics) against a case
worked by hand."""

from __future__ import annotations

import numpy as np
import pytest

from evloc_jax.data.synthetic import splits
from evloc_jax.evaluation import statistics


def test_the_splits_are_disjoint_and_large_enough():
    splits.check_disjoint()
    seeds = [s.seed for s in splits.all_scenes()
             if s.name.split("_")[1] != "biased" and not s.name.endswith("_fast")]
    assert len(seeds) == len(set(seeds))
    for camera in ("small", "large"):
        assert len(splits.scenes(camera, "val")) >= 4 and len(splits.scenes(camera, "test")) >= 20
        tests = {s.seed for s in splits.scenes(camera, "test")}
        others = {s.seed for c in splits.SCENES for g, group in splits.SCENES[c].items()
                  for s in group if not (c == camera and g == "test")}
        assert not tests & others
        assert not tests & others
    # every evaluated scene draws its perturbations from its own seed: no two share them
    evaluated = [s for c in splits.SCENES for g in ("val", "test", "legacy", "track_val", "track_test")
                 for s in splits.SCENES[c].get(g, [])]
    assert len({s.perturbation_seed for s in evaluated}) == len(evaluated)
    assert splits.split_of("small_test_3") == ("small", "test") and splits.is_test_scene("large_test_0")
    assert not splits.is_test_scene("synth_val_0") and not splits.is_test_scene("unknown")
    assert splits.scene("synth_train_60").seed == 1000  # the shipped checkpoint's data
    big = splits.scene("large_val_0").config()
    assert (big.width, big.height, big.intrinsics[0]) == (320, 256, 256.0)


def test_a_shared_seed_or_name_is_refused(monkeypatch):
    a = splits.Scene("a_0", 7, 1.0, False)
    monkeypatch.setattr(splits, "SCENES", {"small": {"train": [a], "test": [splits.Scene("b_0", 7, 1.0, False)]}})
    with pytest.raises(ValueError, match="'a_0' and 'b_0' share seed 7"):
        splits.check_disjoint()
    monkeypatch.setattr(splits, "SCENES", {"small": {"train": [a], "test": [splits.Scene("a_0", 8, 1.0, False)]}})
    with pytest.raises(ValueError, match="two synthetic scenes are called 'a_0'"):
        splits.check_disjoint()


def test_the_bootstrap_over_scenes_against_a_case_worked_by_hand():
    """Scenes A (initial 2, refined 1) and B (2, 2). Drawing two scenes with replacement: AA
    (probability 1/4) pools refined [1, 1] -> ratio 0.5; AB, BA (1/2) -> median 1.5 -> 0.75;
    BB (1/4) -> 1.0. The pooled ratio of both is 0.75, the 95 % interval 0.5 .. 1.0."""
    scenes = [(np.array([2.0]), np.array([1.0])), (np.array([2.0]), np.array([2.0]))]
    ratios = statistics.resampled_ratios(scenes, draws=4000, seed=1)
    values, counts = np.unique(ratios, return_counts=True)
    np.testing.assert_allclose(values, [0.5, 0.75, 1.0])
    np.testing.assert_allclose(counts / counts.sum(), [0.25, 0.5, 0.25], atol=0.03)
    out = statistics.ratio_interval(scenes, draws=4000, seed=1)
    assert (out["ratio"], out["low"], out["high"], out["scenes"]) == (0.75, 0.5, 1.0, 2)
    # a scene's samples are pooled, not averaged per scene: A has 3 samples, B one
    scenes = [(np.array([2.0, 2.0, 2.0]), np.array([1.0, 1.0, 1.0])), (np.array([4.0]), np.array([4.0]))]
    assert statistics.ratio_interval(scenes, draws=10)["ratio"] == pytest.approx(1.0 / 2.0)
    assert statistics.resampled_ratios(scenes, draws=50, seed=3).tolist() == \
        statistics.resampled_ratios(scenes, draws=50, seed=3).tolist()  # seeded
    with pytest.raises(ValueError, match="no scene"):
        statistics.resampled_ratios([])


def test_the_scene_table_counts_outliers_as_their_initial_pose():
    rec = {"view_ok": np.array([True, True, True, False]), "success": np.array([True, False, True, True]),
           "init_t_cm": np.array([10.0, 20.0, 30.0, 99.0]), "ref_t_cm": np.array([5.0, 20.0, 3.0, 0.0]),
           "init_r_deg": np.array([4.0, 2.0, 6.0, 9.0]), "ref_r_deg": np.array([1.0, 2.0, 3.0, 0.0])}
    lines, figures = statistics.scene_table({"s": rec}, draws=20)
    assert figures["outliers"] == 1 and figures["samples"] == 3
    assert figures["scenes"][0]["t_ratio"] == pytest.approx(5.0 / 20.0)  # medians 5 / 20
    assert figures["rotation"]["ratio"] == pytest.approx(2.0 / 4.0)
    assert any(line.startswith("pooled") for line in lines) and "1 of 3" in lines[-1]
