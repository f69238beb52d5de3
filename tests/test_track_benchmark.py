"""experiments.track_benchmark: it simulates the flights as data.synthetic.splits defines them
(10 s, the 2x variants at 1 m/s against the small preset's 0.5 m/s, the same rooms), and keeps a
flight whose three files exist."""

from experiments import track_benchmark


def test_flights_are_simulated_from_the_split_definitions(tmp_path, monkeypatch):
    import evloc_jax.data.synthetic as synthetic

    calls = []
    monkeypatch.setattr(synthetic, "simulate_sequence",
                        lambda out, name, config, seed: calls.append((name, config, seed)))
    track_benchmark.simulate(tmp_path, track_benchmark.TEST)
    track_benchmark.simulate(tmp_path, track_benchmark.TEST, fast=True)
    names = [c[0] for c in calls]
    assert names == [*track_benchmark.TEST, *(f"{n}_fast" for n in track_benchmark.TEST)]
    by_name = {name: (config, seed) for name, config, seed in calls}
    for name, seed in track_benchmark.TEST.items():
        normal, normal_seed = by_name[name]
        fast, fast_seed = by_name[f"{name}_fast"]
        assert normal_seed == fast_seed == seed  # the same room and flight path
        assert normal.duration == fast.duration == 10.0
        assert (normal.speed, fast.speed) == (0.5, 1.0)
        assert not normal.right_camera and (normal.width, normal.height) == (160, 128)
        # nothing else differs between the two
        assert {k: v for k, v in vars(fast).items() if k != "speed"} == \
            {k: v for k, v in vars(normal).items() if k != "speed"}
    assert fast.duration >= track_benchmark.FAST_SECONDS


def test_a_flight_with_its_three_files_is_kept(tmp_path, monkeypatch):
    import evloc_jax.data.synthetic as synthetic

    calls = []
    monkeypatch.setattr(synthetic, "simulate_sequence", lambda *a: calls.append(a[1]))
    first = next(iter(track_benchmark.VALIDATION))
    for suffix in ("_data.h5", "_pose_gt.h5", "_global.pcd"):
        (tmp_path / f"{first}{suffix}").write_bytes(b"")
    track_benchmark.simulate(tmp_path, track_benchmark.VALIDATION)
    assert calls == [n for n in track_benchmark.VALIDATION if n != first]
