"""`evloc preprocess`: cached frames and maps, resumable, atomic, batched."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import data_config, write_tiny_m3ed
from evloc_jax.data import cache
from evloc_jax.data.m3ed import M3EDSequence
from evloc_jax.data.preprocess import preprocess


def _count_frame(w, h, wd):
    """Plain-numpy event count per pixel and polarity (channel 0 = positive, as the release's
    frames), normalised by its max."""
    f = np.zeros((h, wd, 2), np.float32)
    np.add.at(f, (w.y, w.x, 1 - w.p.astype(int)), 1.0)
    return f / f.max() if f.max() > 0 else f


def test_preprocess_writes_resumes_and_matches(tmp_path):
    root = tmp_path / "data"
    root.mkdir()
    write_tiny_m3ed(root)
    cfg = data_config(root, cache_dir=str(tmp_path / "cache"), train_cameras=("left",), margin=2)
    stats = preprocess(cfg, chunk=4, progress=False)
    assert stats["frames"] == 6 and stats["maps"] == 6 and stats["skipped"] == 0
    seq = M3EDSequence(root, "tiny")
    for i in range(2, 8):
        frame = cache.load(cache.item_path(cfg.cache_dir, "tiny", "left", "frames_count", i))
        np.testing.assert_allclose(frame, _count_frame(seq.event_window(i), 48, 64), rtol=1e-6)
        m = cache.load(cache.item_path(cfg.cache_dir, "tiny", "left", "local_map", i))
        np.testing.assert_array_equal(m, seq.local_map(i))
    victim = cache.item_path(cfg.cache_dir, "tiny", "left", "frames_count", 5)
    victim.unlink()
    stats = preprocess(cfg, chunk=4, progress=False)
    assert stats["frames"] == 1 and stats["maps"] == 0 and stats["skipped"] == 5
    assert victim.exists()
    assert not list((tmp_path / "cache").rglob("*.tmp*"))
    # a time surface from the batched cache equals the one-window path (padding changes nothing)
    from evloc_jax.data.samples import event_frame

    ts_cfg = data_config(root, cache_dir=str(tmp_path / "cache"), train_cameras=("left",), margin=4,
                  representation="ts")
    preprocess(ts_cfg, chunk=4, progress=False)
    for i in (4, 5):
        cached = cache.load(cache.item_path(ts_cfg.cache_dir, "tiny", "left", "frames_ts", i))
        single, empty = event_frame(seq.event_window(i), "ts", 48, 64)
        assert not empty and abs(cached.max() - 1.0) < 1e-6
        np.testing.assert_allclose(cached, single, rtol=1e-6, atol=1e-7)
    # the cache records its event window and local-map box: other settings are refused, clearly
    import json

    from evloc_jax.data.samples import SampleSource

    recorded = json.loads((tmp_path / "cache" / cache.SETTINGS_FILE).read_text())
    assert recorded == {"window_us": 100_000, "local_map_x": [-1.0, 10.0], "local_map_y": [-5.0, 5.0],
                        "map_dtype": "float32"}
    SampleSource(ts_cfg, "test")  # the same settings read the cache
    short = data_config(root, cache_dir=str(tmp_path / "cache"), train_cameras=("left",), margin=4,
                 representation="ts", window_us=50_000)
    with pytest.raises(ValueError, match=r"window_us = 100000 there, 50000 here.*another data.cache_dir"):
        SampleSource(short, "train")
    with pytest.raises(ValueError, match="window_us"):
        preprocess(short, chunk=4, progress=False)
    SampleSource(data_config(root, cache_dir="", window_us=50_000), "test")  # no cache: no check


def test_evloc_preprocess_command(tmp_path, capsys):
    from evloc_jax.cli import main

    root = tmp_path / "data"
    root.mkdir()
    write_tiny_m3ed(root)
    toml = tmp_path / "exp.toml"
    toml.write_text(f'''[data]
dataset = "m3ed"
root = "{root}"
train_sequences = ["tiny"]
train_cameras = ["left", "right"]
test_sequence = "tiny"
margin = 3
crop = [32, 48]
representation = "count"
''')
    assert main(["preprocess", "--config", str(toml), "--no-progress"]) == 2
    assert "data.cache_dir is empty" in capsys.readouterr().err
    cache_dir = tmp_path / "c"
    assert main(["preprocess", "--config", str(toml), "--no-progress",
                 "--set", f'data.cache_dir="{cache_dir}"', "--map-dtype", "float16"]) == 0
    assert "8 frames and 8 local maps written" in capsys.readouterr().out  # 4 poses x 2 cameras
    m = np.load(cache_dir / "tiny" / "right" / "local_map" / "000004.npy")
    assert m.dtype == np.float16
    np.testing.assert_allclose(m, M3EDSequence(root, "tiny").local_map(4, "right"), atol=0.01)
    assert main(["preprocess", "--config", str(toml), "--no-progress",
                 "--set", f'data.cache_dir="{cache_dir}"']) == 0
    assert "0 frames and 0 local maps written, 8 poses already cached" in capsys.readouterr().out
