import json

import jax
import numpy as np
import pytest

from conftest import ListIterator, StandIn, synthetic_batches, tiny_config
from evloc_jax.training.checkpoint import Checkpointer
from evloc_jax.training.loop import TrainingDiverged, train_and_evaluate
from evloc_jax.training.state import create_train_state, seed_keys
from evloc_jax.training.steps import make_eval_step, make_train_step, select_batch


def same(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb))


def run_steps(model, cfg, batches, n, seed=None):
    keys = seed_keys(cfg.seed if seed is None else seed)
    state = create_train_state(model, cfg, keys["init"], train_rng=keys["train"])
    step = make_train_step(model, cfg)  # cached per (model, cfg): other tests may share it
    traces = step._cache_size()
    losses = []
    for i in range(n):
        state, m = step(state, select_batch(batches[i % len(batches)]))
        losses.append(float(m["loss"]))
    assert step._cache_size() <= traces + 1  # one compilation serves every step
    return state, losses


def test_tiny_model_overfits_two_samples():
    cfg = tiny_config(data={"batch_size": 1})
    batches = synthetic_batches(2, batch_size=1)
    state, losses = run_steps(StandIn(), cfg, batches, 100)
    first, last = np.mean(losses[:2]), np.mean(losses[-2:])
    assert last <= 0.5 * first, (first, last)
    metrics = make_eval_step(StandIn(), cfg)(state, select_batch(batches[0]))
    assert float(metrics["epe"]) < 0.5 * losses[0]


def test_same_seed_gives_bit_identical_parameters():
    cfg = tiny_config(model={"dropout": 0.0})
    batches = synthetic_batches(2)
    a, _ = run_steps(StandIn(), cfg, batches, 5)
    b, _ = run_steps(StandIn(), cfg, batches, 5)
    assert same(a.params, b.params) and same(a.batch_stats, b.batch_stats)
    assert same(a.opt_state, b.opt_state)
    c, _ = run_steps(StandIn(), cfg, batches, 5, seed=1)
    assert not same(a.params, c.params)  # the seed matters (init and dropout)


def loader(batches, seed=0):
    """The project's input pipeline over the samples of ``batches`` (2 per batch, shuffled)."""
    from evloc_jax.data.pipeline import ArrayDataset, Loader

    arrays = {k: np.concatenate([b[k] for b in batches]) for k in batches[0]}
    return Loader(ArrayDataset(arrays), batch_size=2, seed=seed, shuffle=True)


def test_resumed_run_equals_an_uninterrupted_one(tmp_path):
    cfg = tiny_config(train={"epochs": 2, "schedule": "onecycle", "warmup": 0.3})
    batches = synthetic_batches(3)
    n = 3  # steps per epoch (6 samples, 2 per batch)
    full = train_and_evaluate(cfg, tmp_path / "full", model=StandIn(), train_iter=loader(batches),
                              progress=False)
    half = train_and_evaluate(cfg, tmp_path / "split", model=StandIn(), train_iter=loader(batches),
                              max_steps=n, progress=False)
    assert int(half.step) == n
    with pytest.raises(ValueError, match="already holds checkpoints"):
        train_and_evaluate(cfg, tmp_path / "split", model=StandIn(), train_iter=loader(batches),
                           progress=False)
    it = loader(batches)
    rest = train_and_evaluate(cfg, tmp_path / "split", model=StandIn(), train_iter=it,
                              resume=True, progress=False)
    assert it.state()["epoch"] == 2  # the pipeline continued where the checkpoint left it
    assert int(rest.step) == int(full.step) == 2 * n
    assert same(full.params, rest.params) and same(full.opt_state, rest.opt_state)
    assert same(full.batch_stats, rest.batch_stats)
    lines = [json.loads(x) for x in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == list(range(1, 2 * n + 1))
    assert (tmp_path / "full" / "config.json").is_file()


def test_validation_logs_and_keeps_the_best(tmp_path):
    cfg = tiny_config(train={"epochs": 2})
    batches = synthetic_batches(2)
    train_and_evaluate(cfg, tmp_path, model=StandIn(), train_iter=ListIterator(batches),
                       val_iter=lambda: iter(batches), progress=False)
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    val = [x for x in lines if x["split"] == "val"]
    assert [x["step"] for x in val] == [2, 4]
    assert {"epe", "f1", "1px", "valid"} <= set(val[0])
    best = min(val, key=lambda x: x["epe"])
    template = create_train_state(StandIn(), cfg, jax.random.PRNGKey(0))
    restored, extra = Checkpointer(tmp_path / "checkpoints").restore(template, which="best")
    assert int(restored.step) == best["step"] and extra["epe"] == pytest.approx(best["epe"])


def test_nan_loss_stops_with_the_step_and_keeps_the_last_good_checkpoint(tmp_path):
    cfg = tiny_config(train={"epochs": 3})
    batches = synthetic_batches(3)
    batches[2] = dict(batches[2], depth=np.full_like(batches[2]["depth"], np.nan))
    with pytest.raises(TrainingDiverged, match="step 3") as err:
        train_and_evaluate(cfg, tmp_path, model=StandIn(), train_iter=ListIterator(batches),
                           steps_per_epoch=2, progress=False)
    assert err.value.step == 3 and err.value.last_checkpoint == 2
    template = create_train_state(StandIn(), cfg, jax.random.PRNGKey(0))
    restored, _ = Checkpointer(tmp_path / "checkpoints").restore(template)
    assert int(restored.step) == 2
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(restored.params))


def test_fine_tuning_starts_from_another_runs_weights(tmp_path):
    cfg = tiny_config(train={"epochs": 1})
    batches = synthetic_batches(2)
    base = train_and_evaluate(cfg, tmp_path / "base", model=StandIn(), train_iter=ListIterator(batches),
                              progress=False)
    ft_cfg = tiny_config(train={"epochs": 1, "lr": 1e-9,
                                "init_from": str(tmp_path / "base" / "checkpoints")})
    ft = train_and_evaluate(ft_cfg, tmp_path / "ft", model=StandIn(), train_iter=ListIterator(batches),
                            progress=False)
    for a, b in zip(jax.tree.leaves(base.params), jax.tree.leaves(ft.params)):
        np.testing.assert_allclose(a, b, atol=1e-6)  # lr ~0: the loaded weights barely move
    fresh = create_train_state(StandIn(), cfg, seed_keys(cfg.seed)["init"])
    assert not same(fresh.params, ft.params)
    assert int(ft.step) == 2


def test_missing_batch_keys_are_named():
    with pytest.raises(ValueError, match="lacks flow, mask"):
        select_batch({"depth": 0, "events": 0})
