"""The real EventDepthRAFT, tiny (32 x 48 input, reduced widths), through the training code.

Marked slow: compiling the full RAFT graph takes a minute on a busy 2-core machine.
"""

import numpy as np
import pytest

from evloc_jax.config import config_from_dict
from evloc_jax.training.state import create_train_state, seed_keys
from evloc_jax.training.steps import make_eval_step, make_train_step

pytestmark = pytest.mark.slow


def tiny_raft_config():
    return config_from_dict({
        "seed": 0,
        "data": {"crop": [32, 48], "batch_size": 2},
        "model": {"feature_dim": 32, "hidden_dim": 16, "context_dim": 16, "corr_levels": 2,
                  "corr_radius": 2},
        # lr 1e-3: at 2e-3 the loss jumped between ~7 and ~23 over the first steps, so float
        # rounding decided the outcome (seeds 0-3, eval EPE 1.0-2.1 px for the same network
        # computed two ways); at 1e-3 it is 0.2-0.8 px for both
        "train": {"lr": 1e-3, "iters": 3, "schedule": "constant", "weight_decay": 0.0},
        "localize": {"iters": 3},
    }, "<tiny RAFT test config>")


def two_samples():
    """Two samples, each with its own uniform flow over a random valid set (batch of 2)."""
    rng = np.random.default_rng(0)
    depth = rng.uniform(0, 1, (2, 32, 48, 1)).astype(np.float32)
    events = rng.uniform(0, 1, (2, 32, 48, 2)).astype(np.float32)
    flow = np.zeros((2, 32, 48, 2), np.float32)
    flow[0] = (3.0, -2.0)
    flow[1] = (-1.5, 2.5)
    mask = rng.uniform(size=(2, 32, 48)) > 0.5
    return {"depth": depth, "events": events, "flow": flow, "mask": mask}


def test_tiny_real_raft_overfits_two_samples():
    from evloc_jax.models import EventDepthRAFT

    cfg = tiny_raft_config()
    model = EventDepthRAFT(cfg.model)
    keys = seed_keys(cfg.seed)
    state = create_train_state(model, cfg, keys["init"], train_rng=keys["train"])
    step = make_train_step(model, cfg)
    batch = two_samples()
    losses = []
    for _ in range(60):
        state, m = step(state, batch)
        losses.append(float(m["loss"]))
    assert np.isfinite(losses).all()
    assert np.mean(losses[-3:]) <= 0.5 * losses[0], losses[::10]
    epe = float(make_eval_step(model, cfg)(state, batch)["epe"])
    assert epe < 0.5 * np.hypot(3.0, 2.0), epe
