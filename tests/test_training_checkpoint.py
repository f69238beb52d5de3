import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import StandIn, tiny_config
from evloc_jax.training.checkpoint import Checkpointer, CheckpointFallbackWarning, load_weights
from evloc_jax.training.state import create_train_state


@pytest.fixture(scope="module")
def state():
    return create_train_state(StandIn(), tiny_config(), jax.random.PRNGKey(0))


def bumped(state, step):
    """A state whose step and params carry the number ``step``."""
    params = jax.tree.map(lambda p: p + step, state.params)
    return state.replace(step=jnp.asarray(step, jnp.int32), params=params)


def leaves_equal(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_save_restore_keeps_n_and_the_best(tmp_path, state):
    cfg = tiny_config()
    ckpt = Checkpointer(tmp_path, keep=2)
    for s in (1, 2, 3):
        ckpt.save(bumped(state, s), config=cfg, data_state={"position": 10 * s}, epoch=s)
    ckpt.save_best(bumped(state, 2), 0.5, config=cfg)
    assert sorted(int(p.name) for p in (tmp_path / "latest").iterdir() if p.name.isdigit()) == [2, 3]
    restored, extra = ckpt.restore(state, config=cfg)
    assert int(restored.step) == 3 and extra["data_state"] == {"position": 30} and extra["epoch"] == 3
    assert leaves_equal(restored.to_dict(), bumped(state, 3).to_dict())
    # the restored optimiser state has the live structure (optax NamedTuples)
    assert jax.tree.structure(restored.opt_state) == jax.tree.structure(state.opt_state)
    best, extra = ckpt.restore(state, which="best")
    assert int(best.step) == 2 and extra["epe"] == 0.5
    params, stats = load_weights(tmp_path, state.params, state.batch_stats)
    assert leaves_equal(params, bumped(state, 2).params)  # best wins over latest
    # naming the latest/ folder itself starts from where the run stopped
    params, _ = load_weights(tmp_path / "latest", state.params, state.batch_stats)
    assert leaves_equal(params, bumped(state, 3).params)


def test_no_checkpoint_gives_none(tmp_path, state):
    assert Checkpointer(tmp_path).restore(state) is None
    with pytest.raises(FileNotFoundError, match="no readable checkpoint"):
        load_weights(tmp_path / "nothing", state.params, state.batch_stats)


def test_corrupt_newest_step_falls_back_and_says_so(tmp_path, state):
    cfg = tiny_config()
    ckpt = Checkpointer(tmp_path, keep=3)
    ckpt.save(bumped(state, 1), config=cfg)
    ckpt.save(bumped(state, 2), config=cfg)
    # corrupt every array file of step 2 (keep the names, garble the bytes)
    files = [p for p in (tmp_path / "latest" / "2" / "state").rglob("*") if p.is_file()]
    assert files
    for p in files:
        p.write_bytes(b"\x00garbage" * 7)
    with pytest.warns(CheckpointFallbackWarning, match=r"latest/2 is unreadable.*falling back to step 1"):
        restored, _ = Checkpointer(tmp_path).restore(state, config=cfg)
    assert int(restored.step) == 1
    assert leaves_equal(restored.params, bumped(state, 1).params)


def test_interrupted_save_leaves_the_previous_checkpoint(tmp_path, state):
    """A save killed half-way leaves orbax's temporary folder: it is ignored, then cleaned up."""
    cfg = tiny_config()
    ckpt = Checkpointer(tmp_path)
    ckpt.save(bumped(state, 1), config=cfg)
    ckpt.save(bumped(state, 2), config=cfg)
    # what a kill during step 2's save leaves: the step under its temporary name, half written
    step2 = tmp_path / "latest" / "2"
    partial = tmp_path / "latest" / "2.orbax-checkpoint-tmp"
    step2.rename(partial)
    for p in partial.rglob("commit_success.txt"):
        p.unlink()
    next(iter(sorted(partial.rglob("*/d/*")))).unlink()
    with warnings.catch_warnings():
        warnings.simplefilter("error", CheckpointFallbackWarning)  # step 2 must not even be listed
        again = Checkpointer(tmp_path)
        restored, _ = again.restore(state, config=cfg)
    assert int(restored.step) == 1
    assert not partial.exists()  # cleaned up when the run reopened its checkpoints
    again.save(bumped(state, 2), config=cfg)
    assert int(again.restore(state, config=cfg)[0].step) == 2


def test_unserialisable_iterator_state_is_refused_before_writing(tmp_path, state):
    ckpt = Checkpointer(tmp_path)
    with pytest.raises(ValueError, match="JSON"):
        ckpt.save(bumped(state, 1), config=tiny_config(), data_state={"bad": object()})
    assert ckpt.latest_step() is None


def test_other_configuration_is_refused_with_the_differences(tmp_path, state):
    cfg = tiny_config()
    Checkpointer(tmp_path).save(bumped(state, 1), config=cfg)
    other = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, lr=0.5, workdir="elsewhere"))
    with pytest.raises(ValueError, match=r"another configuration.*train\.lr: 0\.01 != 0\.5") as err:
        Checkpointer(tmp_path).restore(state, config=other)
    assert "train.workdir" not in str(err.value)  # an allowed change


def test_weights_of_another_model_are_refused(tmp_path, state):
    Checkpointer(tmp_path).save(bumped(state, 1), config=tiny_config())
    wide = create_train_state(StandIn(features=4), tiny_config(), jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="array"):
        load_weights(tmp_path, wide.params, wide.batch_stats)


def test_fine_tuning_keeps_modules_the_checkpoint_lacks(tmp_path, state):
    """Adding a module (the OAM's offset_head on a plain RAFT): shared modules come from the
    checkpoint, the new one keeps its initialisation and is named in a warning; a checkpoint
    module that the model lacks is refused."""
    from evloc_jax.training.checkpoint import FreshModulesWarning

    Checkpointer(tmp_path).save(bumped(state, 5), config=tiny_config())
    fresh = {"kernel": jnp.full((3, 2), 7.0)}
    template = {**state.params, "offset_head": fresh}
    with pytest.warns(FreshModulesWarning, match="offset_head"):
        params, stats = load_weights(tmp_path, template, state.batch_stats)
    assert set(params) == set(template)
    assert np.array_equal(params["offset_head"]["kernel"], fresh["kernel"])
    shared = {k: v for k, v in params.items() if k != "offset_head"}
    assert leaves_equal(shared, bumped(state, 5).params)
    assert leaves_equal(stats, state.batch_stats)
    smaller = {k: v for k, v in state.params.items() if k != "aux"}
    with pytest.raises(ValueError, match="lacks \\(aux\\)"):
        load_weights(tmp_path, smaller, state.batch_stats)
