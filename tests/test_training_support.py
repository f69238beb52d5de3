"""A tiny stand-in for EventDepthRAFT with the same call contract, and synthetic batches.

The training code takes the model as an argument; these tests use this small module so they stay
fast and do not depend on the real network. ``RealModelTiny`` in test_training_loop.py covers
the real EventDepthRAFT once evloc_jax.models exists.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from conftest import StandIn


def test_stand_in_follows_the_call_contract():
    model = StandIn(oam=True)
    depth = jnp.zeros((2, 16, 24, 1))
    events = jnp.zeros((2, 16, 24, 2))
    variables = model.init({"params": jax.random.PRNGKey(0)}, depth, events, iters=1)
    assert set(variables) == {"params", "batch_stats"}
    out, new = model.apply(variables, depth, events, iters=4, train=True,
                           rngs={"dropout": jax.random.PRNGKey(1)}, mutable=["batch_stats"])
    assert out.flow_up.shape == (4, 2, 16, 24, 2)
    assert out.flow_low.shape == (2, 2, 3, 2)
    assert out.aux.shape == (4, 2, 6)
    assert "batch_stats" in new
