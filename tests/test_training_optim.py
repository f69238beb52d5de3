import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from evloc_jax.config import TrainConfig
from evloc_jax.training.optim import make_optimizer, onecycle_linear, total_steps


def torch_onecycle_linear(max_lr, total, pct_start, div=25.0, final_div=1e4):
    """Closed form of torch.optim.lr_scheduler.OneCycleLR(anneal_strategy='linear',
    three_phase=False), written from its documented phases."""
    initial = max_lr / div
    minimum = initial / final_div
    phases = [(float(pct_start * total) - 1, initial, max_lr), (total - 1, max_lr, minimum)]
    out = []
    for step in range(total):
        start = 0.0
        for end, a, b in phases:
            if step <= end:
                pct = (step - start) / (end - start)
                out.append((b - a) * pct + a)
                break
            start = end
    return np.array(out)


@pytest.mark.parametrize("total,pct", [(1000, 0.05), (137, 0.3), (2100, 0.05)])
def test_onecycle_matches_torch_closed_form(total, pct):
    sched = onecycle_linear(4e-5, total, pct)
    got = np.asarray(jax.vmap(sched)(jnp.arange(total)))
    np.testing.assert_allclose(got, torch_onecycle_linear(4e-5, total, pct), rtol=1e-5, atol=1e-13)
    assert got[0] == pytest.approx(4e-5 / 25)
    if float(pct * total).is_integer():  # the peak falls on a step
        assert got.max() == pytest.approx(4e-5, rel=1e-6)
    assert float(sched(total + 50)) == pytest.approx(4e-5 / 25 / 1e4)


def test_total_steps_is_the_release_formula():
    assert total_steps(100, 37) == 3800


def test_constant_schedule_and_adamw_step_match_numpy():
    cfg = TrainConfig(lr=1e-3, weight_decay=1e-4, schedule="constant", clip_norm=1.0)
    tx = make_optimizer(cfg, steps_per_epoch=10)
    p = {"w": jnp.array([1.0, -2.0, 3.0])}
    g = {"w": jnp.array([30.0, 40.0, 0.0])}  # norm 50 -> clipped to 1
    state = tx.init(p)
    upd, state = tx.update(g, state, p)
    # numpy: clip, then Adam's first step is m/sqrt(v) = sign(g) (bias-corrected), plus decay
    gc = np.array([0.6, 0.8, 0.0])
    m, v = 0.1 * gc / (1 - 0.9), 0.001 * gc**2 / (1 - 0.999)
    expect = -1e-3 * (m / (np.sqrt(v) + 1e-8) + 1e-4 * np.array([1.0, -2.0, 3.0]))
    np.testing.assert_allclose(np.asarray(upd["w"]), expect, rtol=1e-5)
    # the second step uses the same lr (constant)
    upd2, _ = tx.update(g, state, optax.apply_updates(p, upd))
    assert np.isfinite(np.asarray(upd2["w"])).all()


def test_onecycle_optimizer_starts_at_max_over_25():
    cfg = TrainConfig(lr=1e-3, weight_decay=0.0, epochs=2, schedule="onecycle")
    tx = make_optimizer(cfg, steps_per_epoch=5)
    p = {"w": jnp.array([1.0])}
    upd, _ = tx.update({"w": jnp.array([0.5])}, tx.init(p), p)
    np.testing.assert_allclose(np.asarray(upd["w"]), [-1e-3 / 25], rtol=1e-4)
