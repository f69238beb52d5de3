import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evloc_jax.training.loss import flow_metrics, sequence_loss


def reference_loss(preds, target, mask, gamma):
    """Slow numpy reference of method.md §9, pixel by pixel."""
    n, b, h, w, _ = preds.shape
    total = 0.0
    for i in range(n):
        s, count = 0.0, 0
        for bi in range(b):
            for y in range(h):
                for x in range(w):
                    if mask[bi, y, x]:
                        d = preds[i, bi, y, x] - target[bi, y, x]
                        s += np.sqrt(d[0] ** 2 + d[1] ** 2)
                        count += 1
        total += gamma ** (n - i - 1) * s / (count + 1e-5)
    last = preds[-1]
    epe, out = [], []
    for bi in range(b):
        for y in range(h):
            for x in range(w):
                if mask[bi, y, x]:
                    e = np.linalg.norm(last[bi, y, x] - target[bi, y, x])
                    m = np.linalg.norm(target[bi, y, x])
                    epe.append(e)
                    out.append(e > 3.0 and e / m > 0.05)
    return total, np.mean(epe), 100.0 * np.mean(out), np.mean(np.array(epe) < 1.0)


def test_sequence_loss_matches_numpy_reference():
    rng = np.random.default_rng(0)
    preds = rng.normal(0, 4, (3, 2, 5, 6, 2)).astype(np.float32)
    target = rng.normal(0, 4, (2, 5, 6, 2)).astype(np.float32)
    mask = rng.uniform(size=(2, 5, 6)) > 0.4
    loss, metrics = sequence_loss(jnp.asarray(preds), jnp.asarray(target), jnp.asarray(mask), 0.8)
    ref_loss, ref_epe, ref_f1, ref_1px = reference_loss(preds, target, mask, 0.8)
    np.testing.assert_allclose(float(loss), ref_loss, rtol=1e-5)
    np.testing.assert_allclose(float(metrics["epe"]), ref_epe, rtol=1e-5)
    np.testing.assert_allclose(float(metrics["f1"]), ref_f1, rtol=1e-5)
    np.testing.assert_allclose(float(metrics["1px"]), ref_1px, rtol=1e-5)
    assert float(metrics["valid"]) == mask.sum()


def test_last_iteration_weighs_one_and_empty_mask_gives_zero():
    target = jnp.zeros((1, 2, 2, 2))
    preds = jnp.stack([jnp.full((1, 2, 2, 2), 3.0), jnp.full((1, 2, 2, 2), 4.0)])  # |err| 3*sqrt2, 4*sqrt2
    mask = jnp.ones((1, 2, 2), bool)
    loss, _ = sequence_loss(preds, target, mask, gamma=0.5)
    np.testing.assert_allclose(float(loss), (0.5 * 3 + 4) * np.sqrt(2), rtol=1e-5)
    loss0, m0 = sequence_loss(preds, target, jnp.zeros((1, 2, 2), bool))
    assert float(loss0) == 0.0 and float(m0["epe"]) == 0.0


def test_per_iteration_targets_and_gradient():
    rng = np.random.default_rng(1)
    preds = jnp.asarray(rng.normal(size=(2, 1, 3, 3, 2)), jnp.float32)
    targets = jnp.asarray(rng.normal(size=(2, 1, 3, 3, 2)), jnp.float32)
    mask = jnp.ones((2, 1, 3, 3), bool)
    loss, _ = sequence_loss(preds, targets, mask, gamma=0.8)
    l0, _ = sequence_loss(preds[:1], targets[0], mask[0])
    l1, _ = sequence_loss(preds[1:], targets[1], mask[1])
    np.testing.assert_allclose(float(loss), 0.8 * float(l0) + float(l1), rtol=1e-5)
    g = jax.grad(lambda p: sequence_loss(p, targets, mask)[0])(preds)
    assert np.isfinite(np.asarray(g)).all()


def test_f1_needs_both_conditions():
    target = jnp.array([[[[100.0, 0.0], [10.0, 0.0]]]])  # (1,1,2,2)
    pred = jnp.array([[[[104.0, 0.0], [14.0, 0.0]]]])  # EPE 4 both; 4/100 < 0.05, 4/10 > 0.05
    m = flow_metrics(pred, target, jnp.ones((1, 1, 2), bool))
    np.testing.assert_allclose(float(m["f1"]), 50.0)
    np.testing.assert_allclose(float(m["epe"]), 4.0)


def test_shape_mismatch_is_a_clear_error():
    with pytest.raises(ValueError, match="do not agree"):
        sequence_loss(jnp.zeros((2, 1, 4, 4, 2)), jnp.zeros((1, 4, 5, 2)), jnp.zeros((1, 4, 4), bool))


def test_nan_outside_the_mask_does_not_leak():
    target = jnp.zeros((1, 2, 2, 2)).at[0, 0, 0].set(jnp.nan)
    preds = jnp.ones((2, 1, 2, 2, 2))
    mask = jnp.ones((1, 2, 2), bool).at[0, 0, 0].set(False)
    loss, m = sequence_loss(preds, target, mask, 0.8)
    np.testing.assert_allclose(float(loss), 1.8 * np.sqrt(2), rtol=1e-5)
    assert np.isfinite(float(m["epe"]))
