"""The training state pytree and its creation.

``TrainState`` holds everything a resumed run needs bit for bit: ``step`` (int32 scalar),
``params`` and ``batch_stats`` (the model's variable collections), ``opt_state`` (optax) and
``rng`` (a raw uint32 (2,) PRNG key, the per-run training key; each step folds the step number
into it). The optimiser ``tx`` is a static field, so the state passes through ``jax.jit``.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from evloc_jax.training.optim import make_optimizer


class TrainState(flax.struct.PyTreeNode):
    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any
    rng: jax.Array
    tx: optax.GradientTransformation = flax.struct.field(pytree_node=False)

    def apply_gradients(self, grads, batch_stats):
        """One optimiser step; returns the new state (step + 1)."""
        updates, opt_state = self.tx.update(grads, self.opt_state, self.params)
        params = optax.apply_updates(self.params, updates)
        return self.replace(step=self.step + 1, params=params, batch_stats=batch_stats,
                            opt_state=opt_state)

    def to_dict(self) -> dict:
        """The saved part (everything but ``tx``), as a plain dict."""
        return {"step": self.step, "params": self.params, "batch_stats": self.batch_stats,
                "opt_state": self.opt_state, "rng": self.rng}

    def from_dict(self, d: dict) -> TrainState:
        return self.replace(step=d["step"], params=d["params"], batch_stats=d["batch_stats"],
                            opt_state=d["opt_state"], rng=d["rng"])


def seed_keys(seed: int) -> dict:
    """One seed split once into named keys: ``init`` (parameters) and ``train`` (dropout, ...)."""
    init, train = jax.random.split(jax.random.PRNGKey(seed))
    return {"init": init, "train": train}


def sample_shapes(cfg) -> dict:
    """Input shapes of one batch for config ``cfg``: depth (B,H,W,1) and events (B,H,W,C)."""
    b, (h, w), c = cfg.data.batch_size, cfg.data.crop, cfg.model.event_channels
    return {"depth": (b, h, w, 1), "events": (b, h, w, c)}


@functools.lru_cache(maxsize=16)
def _jitted_init(model, depth_shape: tuple, events_shape: tuple):
    def init(key):
        depth = jnp.zeros(depth_shape, jnp.float32)
        events = jnp.zeros(events_shape, jnp.float32)
        return model.init({"params": key, "dropout": key}, depth, events, iters=1, train=False)

    return jax.jit(init)


def init_variables(model, rng, shapes: dict) -> dict:
    """Initialise the model's variables for inputs of ``shapes``.

    An ``EventDepthRAFT`` is drawn on the host (``evloc_jax.models.init_variables``: seconds,
    where jit-compiling its ~190 initialisers takes minutes on a small CPU); any other module
    with the same call contract runs its ``init`` from zeros of ``shapes`` (one RAFT iteration
    suffices: the parameters do not depend on the iteration count), compiled once per shapes."""
    from evloc_jax.models import EventDepthRAFT
    from evloc_jax.models import init_variables as draw_raft_variables

    if isinstance(model, EventDepthRAFT):
        return dict(draw_raft_variables(model, rng))
    init = _jitted_init(model, tuple(shapes["depth"]), tuple(shapes["events"]))
    return dict(init(rng))


def create_train_state(model, config, rng, shapes: dict | None = None, *,
                       steps_per_epoch: int = 1, tx: optax.GradientTransformation | None = None,
                       train_rng=None) -> TrainState:
    """A fresh TrainState.

    model: a flax module following the EventDepthRAFT call contract; config: evloc_jax.config.Config;
    rng: the ``init`` key; shapes: {"depth": (B,H,W,1), "events": (B,H,W,C)} (default from config);
    steps_per_epoch: sets the one-cycle length; tx: an optax transformation replacing the config's;
    train_rng: the key for dropout and other training randomness (default: split from ``rng``).
    """
    if train_rng is None:
        rng, train_rng = jax.random.split(rng)
    variables = init_variables(model, rng, shapes or sample_shapes(config))
    params = variables["params"]
    batch_stats = variables.get("batch_stats", {})
    tx = tx or make_optimizer(config.train, steps_per_epoch)
    # the rng is copied: the train step donates the state, and the caller may reuse its key
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, batch_stats=batch_stats,
                      opt_state=tx.init(params), rng=jnp.array(train_rng, copy=True), tx=tx)
