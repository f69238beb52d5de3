"""A tiny stand-in for EventDepthRAFT with the same call contract, and synthetic batches.

The training code takes the model as an argument; these tests use this small module so they stay
fast and do not depend on the real network. ``RealModelTiny`` in test_training_loop.py covers
the real EventDepthRAFT once evloc_jax.models exists.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from evloc_jax.config import config_from_dict


class Output(NamedTuple):
    flow_up: jax.Array  # (iters, B, H, W, 2)
    flow_low: jax.Array  # (B, H/8, W/8, 2)
    aux: jax.Array | None  # (iters, B, 6)


class StandIn(nn.Module):
    """conv features (with batch norm and dropout) + an iterated residual flow update."""

    features: int = 8
    oam: bool = False

    @nn.compact
    def __call__(self, depth, events, iters: int = 2, train: bool = False):
        x = jnp.concatenate([2 * depth - 1, 2 * events - 1], axis=-1)
        x = nn.Conv(self.features, (3, 3))(x)
        x = nn.BatchNorm(use_running_average=not train, momentum=0.9)(x)
        x = nn.relu(x)
        x = nn.Dropout(0.1, deterministic=not train)(x)
        update = nn.Conv(2, (3, 3), name="update")
        head = nn.Dense(6, name="aux")
        flow = jnp.zeros(x.shape[:-1] + (2,), x.dtype)
        flows, auxs = [], []
        for _ in range(iters):
            flow = jax.lax.stop_gradient(flow)
            flow = flow + update(jnp.concatenate([x, flow], axis=-1))
            flows.append(flow)
            auxs.append(0.01 * jnp.tanh(head(jnp.mean(x, axis=(1, 2)))))
        b, h, w, _ = flow.shape
        low = flow.reshape(b, h // 8, 8, w // 8, 8, 2).mean(axis=(2, 4)) / 8
        aux = jnp.stack(auxs) if self.oam else None
        return Output(jnp.stack(flows), low, aux)


def tiny_config(**sections):
    """A Config for 16x24 inputs, 2 event channels, batch 2."""
    raw = {
        "seed": 0,
        "data": {"crop": [16, 24], "batch_size": 2},
        "train": {"lr": 1e-2, "iters": 3, "epochs": 2, "log_every": 1, "schedule": "constant",
                  "weight_decay": 0.0},
        "eval": {"iters": 3},
    }
    for name, values in sections.items():
        raw.setdefault(name, {}).update(values)
    return config_from_dict(raw, "<tiny test config>")


def synthetic_batches(n: int, batch_size: int = 2, height: int = 16, width: int = 24,
                      channels: int = 2, seed: int = 0) -> list[dict]:
    """Batches whose target flow is a smooth function of the inputs (learnable)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        depth = rng.uniform(0, 1, (batch_size, height, width, 1)).astype(np.float32)
        events = rng.uniform(0, 1, (batch_size, height, width, channels)).astype(np.float32)
        flow = np.concatenate([3 * depth - 1.0, 2 * events[..., :1]], axis=-1).astype(np.float32)
        mask = rng.uniform(0, 1, (batch_size, height, width)) > 0.3
        out.append({"depth": depth, "events": events, "flow": flow, "mask": mask})
    return out


class ListIterator:
    """An endless iterator over a list of batches with a JSON-able state (the protocol of
    evloc_jax.data.pipeline.Loader: state() / restore(dict))."""

    def __init__(self, batches):
        self.batches = batches
        self.position = 0

    def __iter__(self):
        return self

    def __next__(self):
        batch = self.batches[self.position % len(self.batches)]
        self.position += 1
        return batch

    def __len__(self):
        return len(self.batches)

    def state(self) -> dict:
        return {"position": self.position}

    def restore(self, state: dict) -> None:
        self.position = int(state["position"])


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
