"""Release checkpoints: restricted unpickling, key/shape checks, OAM keys, export round trip."""

import os
import pickle
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evloc_jax.models import EventDepthRAFT, RAFTConfig, init_variables, release

PTH = "fixtures/reference_raft/evloc_raft_seed0.pth"


def write_zip(path, pkl: bytes, storages=None):
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", pkl)
        zf.writestr("archive/byteorder", "little")
        for k, v in (storages or {}).items():
            zf.writestr(f"archive/data/{k}", v)


class _Evil:
    def __init__(self, cmd):
        self.cmd = cmd

    def __reduce__(self):
        return (os.system, (self.cmd,))


def test_refuses_a_pickle_that_would_run_os_system(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pth"
    write_zip(path, pickle.dumps({"w": _Evil(f"touch {marker}")}, protocol=2))
    with pytest.raises(ValueError, match=r"refusing to load global '(posix|os|nt)\.system'"):
        release.load(path)
    assert not marker.exists()


def test_refuses_builtins_eval(tmp_path):
    path = tmp_path / "eval.pth"
    write_zip(path, b"\x80\x02cbuiltins\neval\nX\x04\x00\x00\x001+1\x85R.")
    with pytest.raises(ValueError, match="builtins.eval"):
        release.read_state_dict(path)


def test_truncated_and_missing_files(tmp_path, shared_file):
    data = shared_file(PTH).read_bytes()
    cut = tmp_path / "cut.pth"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated"):
        release.load(cut)
    with pytest.raises(FileNotFoundError):
        release.load(tmp_path / "nope.pth")


def test_storage_overrun_is_refused(tmp_path):
    """A tensor whose size/stride would read past its storage is a corrupt file, not a crash."""
    w = release._PickleWriter()
    w.global_("collections", "OrderedDict")
    w.buf += b")R("
    w.str_("x")
    w.tensor("0", "FloatStorage", (4, 4), 16)
    w.buf += b"u."
    path = tmp_path / "short.pth"
    write_zip(path, bytes(w.buf), {"0": np.zeros(16, np.float32).tobytes()})
    assert release.read_state_dict(path)["x"].shape == (4, 4)
    write_zip(path, bytes(w.buf), {"0": np.zeros(8, np.float32).tobytes()})
    with pytest.raises(ValueError, match="storage"):
        release.read_state_dict(path)


def test_reader_matches_key_list(shared_file):
    sd = release.read_state_dict(shared_file(PTH))
    listed = {}
    for line in shared_file("fixtures/reference_raft/state_dict_keys.txt").read_text().splitlines():
        key, shape, _dtype = line.split("\t")
        listed[key] = eval(shape)  # "(64, 2, 7, 7)" -> tuple (a file of ours, not a checkpoint)
    assert list(sd) == list(listed)
    assert {k: v.shape for k, v in sd.items()} == listed
    assert sd["cnet.norm1.num_batches_tracked"].dtype == np.int64


def test_module_prefix_wrapper_and_mismatch_errors(tmp_path, shared_file):
    sd = release.read_state_dict(shared_file(PTH))
    wrapped = tmp_path / "wrapped.pth"
    # a DataParallel-style state_dict inside a checkpoint dict: rewrite with the exporter + wrapper
    release.write_state_dict(wrapped, {"module." + k: v for k, v in sd.items()})
    assert set(release.read_state_dict(wrapped)) == set(sd)
    # shape mismatch: the first offending key and both shapes
    bad = dict(sd)
    bad["update_block.gru.convq2.weight"] = np.zeros((128, 384, 1, 5), np.float32)
    p = tmp_path / "bad.pth"
    release.write_state_dict(p, bad)
    with pytest.raises(ValueError, match=r"update_block\.gru\.convq2\.weight.*\(128, 384, 1, 5\)"
                                         r".*\(128, 384, 5, 1\)"):
        release.load(p)
    missing = {k: v for k, v in sd.items() if k != "update_block.mask.2.bias"}
    release.write_state_dict(p, missing)
    with pytest.raises(ValueError, match=r"update_block\.mask\.2\.bias.*missing"):
        release.load(p)
    extra = dict(sd, **{"update_block.extra.weight": np.zeros(3, np.float32)})
    release.write_state_dict(p, extra)
    with pytest.raises(ValueError, match="unexpected key 'update_block.extra.weight'"):
        release.load(p)
    with pytest.raises(ValueError, match="event_channels|fnet_event.conv1.weight"):
        release.load(shared_file(PTH), RAFTConfig(event_channels=10))


def test_checkpoint_dict_wrapper(tmp_path):
    w = release._PickleWriter()
    w.buf += b"}"  # {'epoch': 3, 'state_dict': OrderedDict(x=tensor)}
    w.str_("epoch")
    w.int_(3)
    w.buf += b"s"
    w.str_("state_dict")
    w.global_("collections", "OrderedDict")
    w.buf += b")R("
    w.str_("module.x")
    w.tensor("0", "FloatStorage", (2, 3), 6)
    w.buf += b"us."
    path = tmp_path / "ckpt.pth"
    write_zip(path, bytes(w.buf), {"0": np.arange(6, dtype=np.float32).tobytes()})
    sd = release.read_state_dict(path)
    np.testing.assert_array_equal(sd["x"], np.arange(6).reshape(2, 3))


def test_oam_keys_at_600x960_match_the_release(shared_file):
    listed = {}
    path = shared_file("fixtures/reference_raft/oam_state_dict_keys_600x960.txt")
    for line in path.read_text().splitlines():
        key, shape = line.split("\t")
        listed[key] = eval(shape)
    _, expected = release._expected(RAFTConfig(oam=True, image_size=(600, 960)))  # eval_shape only
    ours = {key: release._torch_shape(shape) for _c, _p, key, shape in expected
            if key.startswith("offset_head.")}
    assert ours == listed


def test_oam_checkpoint_round_trip_small(tmp_path):
    cfg = RAFTConfig(oam=True, image_size=(64, 96))
    model = EventDepthRAFT(cfg)
    v = init_variables(model, jax.random.PRNGKey(3))
    path = tmp_path / "oam.pth"
    release.export(path, v, cfg)
    sd = release.read_state_dict(path)
    assert sd["offset_head.fc1.weight"].shape == (512, (2 * 3) ** 2)
    assert "cnet.layer2.0.downsample.1.running_var" in sd
    with pytest.raises(ValueError, match="image_size"):
        release.load(path)  # 64 x 96 cannot be told from the FC size alone
    model2, v2 = release.load(path, image_size=(64, 96))
    assert model2.config == cfg
    flat = jax.tree_util.tree_leaves_with_path(v)
    flat2 = dict(jax.tree_util.tree_leaves_with_path(v2))
    assert len(flat) == len(flat2)
    for kp, leaf in flat:
        np.testing.assert_array_equal(leaf, flat2[kp])
    rng = np.random.default_rng(0)
    d = jnp.asarray(rng.uniform(size=(2, 64, 96, 1)), jnp.float32)
    e = jnp.asarray(rng.uniform(size=(2, 64, 96, 2)), jnp.float32)
    out = jax.jit(lambda v: model2.apply(v, d, e, iters=2))(v2)
    assert out.aux.shape == (2, 2, 6)
    aux = np.asarray(out.aux)
    assert np.all(np.abs(aux[..., :3]) <= 0.1) and np.all(np.abs(aux[..., 3:]) <= np.pi / 180)
    assert np.abs(aux).max() > 0


def test_garbage_pickle_and_non_state_dict(tmp_path):
    path = tmp_path / "garbage.pth"
    write_zip(path, b"\x80\x02h\x07.")  # BINGET of a memo entry that does not exist
    with pytest.raises(ValueError, match="corrupt data.pkl"):
        release.read_state_dict(path)
    write_zip(path, pickle.dumps({"epoch": 3}, protocol=2))
    with pytest.raises(ValueError, match="no state_dict"):
        release.read_state_dict(path)
    (tmp_path / "plain.pth").write_bytes(b"not a zip at all")
    with pytest.raises(ValueError, match="zip"):
        release.read_state_dict(tmp_path / "plain.pth")


def test_instance_norm_context_encoder_round_trip(tmp_path):
    """context_norm='instance': no batch statistics; the .pth has no cnet norm keys, and loading
    it infers the norm and gives the same network (same flow)."""
    cfg = RAFTConfig(feature_dim=32, hidden_dim=16, context_dim=16, corr_levels=2,
                     context_norm="instance")
    model = EventDepthRAFT(cfg)
    v = init_variables(model, jax.random.PRNGKey(4))
    assert "batch_stats" not in v or not v["batch_stats"]
    path = tmp_path / "inorm.pth"
    release.export(path, v, cfg)
    sd = release.read_state_dict(path)
    assert not [k for k in sd if k.startswith("cnet.norm") or ".norm" in k and k.startswith("cnet.")]
    model2, v2 = release.load(path)
    assert model2.config.context_norm == "instance" and model2.config == inferred_config(cfg)
    rng = np.random.default_rng(1)
    d = jnp.asarray(rng.uniform(size=(1, 32, 32, 1)), jnp.float32)
    e = jnp.asarray(rng.uniform(size=(1, 32, 32, 2)), jnp.float32)
    a = model.apply(v, d, e, iters=2).flow_up
    b = model2.apply(v2, d, e, iters=2).flow_up
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="context_norm"):
        RAFTConfig(context_norm="group")


def inferred_config(cfg):
    """The config that release.load infers: iters and image_size keep their defaults."""
    import dataclasses

    return dataclasses.replace(cfg, iters=RAFTConfig().iters, image_size=RAFTConfig().image_size)


def test_narrow_encoders_round_trip(tmp_path):
    """encoder_widths: every conv of the three encoders has the stage's channels (counted from
    the exported keys against the stage layout), and release.load infers the widths back and gives
    the same flow."""
    cfg = RAFTConfig(feature_dim=32, hidden_dim=16, context_dim=16, corr_levels=2,
                     context_norm="instance", encoder_widths=(16, 24, 40))
    model = EventDepthRAFT(cfg)
    v = init_variables(model, jax.random.PRNGKey(5))
    path = tmp_path / "narrow.pth"
    release.export(path, v, cfg)
    sd = release.read_state_dict(path)
    for enc in ("fnet_lidar", "fnet_event", "cnet"):
        assert sd[f"{enc}.conv1.weight"].shape[0] == 16
        for layer, width in ((1, 16), (2, 24), (3, 40)):
            for block in (0, 1):
                for conv in ("conv1", "conv2"):
                    assert sd[f"{enc}.layer{layer}.{block}.{conv}.weight"].shape[0] == width
        assert sd[f"{enc}.layer2.0.conv1.weight"].shape[1] == 16  # input: the previous stage
        assert sd[f"{enc}.conv2.weight"].shape[1] == 40
    model2, v2 = release.load(path)
    assert model2.config.encoder_widths == (16, 24, 40) and model2.config == inferred_config(cfg)
    rng = np.random.default_rng(2)
    d = jnp.asarray(rng.uniform(size=(1, 32, 32, 1)), jnp.float32)
    e = jnp.asarray(rng.uniform(size=(1, 32, 32, 2)), jnp.float32)
    np.testing.assert_array_equal(np.asarray(model.apply(v, d, e, iters=2).flow_up),
                                  np.asarray(model2.apply(v2, d, e, iters=2).flow_up))
    with pytest.raises(ValueError, match="encoder_widths"):
        RAFTConfig(encoder_widths=(16, 24))


def test_fine_tuning_starts_from_a_pth(tmp_path):
    """train.init_from = a .pth (the authors' or an export): load_weights gives the exported
    params (float16 export -> float32), and a model of other widths is refused."""
    from evloc_jax.training.checkpoint import load_weights

    cfg = RAFTConfig(feature_dim=32, hidden_dim=16, context_dim=16, corr_levels=2,
                     context_norm="instance", encoder_widths=(16, 24, 40))
    model = EventDepthRAFT(cfg)
    trained = init_variables(model, jax.random.PRNGKey(6))
    fresh = init_variables(model, jax.random.PRNGKey(7))
    sd = release.variables_to_state_dict(trained, cfg)
    sd = {k: v.astype(np.float16) if v.dtype == np.float32 else v for k, v in sd.items()}
    path = tmp_path / "half.pth"
    release.write_state_dict(path, sd)
    params, _ = load_weights(path, fresh["params"], {})
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(trained["params"])):
        assert a.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-3, atol=1e-4)
    assert not np.allclose(np.asarray(jax.tree.leaves(fresh["params"])[0]),
                           np.asarray(jax.tree.leaves(params)[0]))
    other = init_variables(EventDepthRAFT(RAFTConfig(feature_dim=32, hidden_dim=16, context_dim=16,
                                                     corr_levels=2, context_norm="instance")),
                           jax.random.PRNGKey(8))
    with pytest.raises(ValueError, match="array|fit"):
        load_weights(path, other["params"], {})
    with pytest.raises(FileNotFoundError, match="no such .pth"):
        load_weights(tmp_path / "missing.pth", fresh["params"], {})
