"""EventDepthRAFT: RAFT with a depth encoder and an event encoder, plus the optional OAM (method.md §8).

Flow is from the depth image towards the event image: the depth pixel (u, v) is seen at
(u, v) + flow in the event frame. The refinement iterations run as one ``nn.scan`` (parameters
broadcast) of ``_iterate`` over the ``UpdateBlock``, so a forward compiles the update block once
whatever the number of iterations; the context's share of the GRU gates is computed once before
it (models/update.py). ``RefinementStep`` is one iteration as a module of its own.

Memory (training): the encoders and the scan body are rematerialised with a policy that keeps
only the convolution outputs (``layers.CONV_OUT``) for the backward pass and recomputes the
normalisations, activations and concatenations between them; ``RAFTConfig.remat`` keeps nothing
of an iteration but its carry.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from evloc_jax.models.config import RAFTConfig
from evloc_jax.models.corr import flat_pyramid, lookup
from evloc_jax.models.encoders import BasicEncoder
from evloc_jax.models.layers import CONV_OUT
from evloc_jax.models.oam import OffsetHead, warp_features
from evloc_jax.models.update import UpdateBlock
from evloc_jax.models.upsample import convex_upsample


class RAFTOutput(NamedTuple):
    """flow_up (iters, B, H, W, 2) px after each iteration (after the last only, (1, B, H, W, 2),
    when called with ``every_iteration=False``); flow_low (B, H/8, W/8, 2) px after the last one;
    aux (iters, B, 6) [tx, ty, tz (m), rx, ry, rz (rad)] from the OAM, or None."""

    flow_up: jax.Array
    flow_low: jax.Array
    aux: jax.Array | None


def coords_grid(b: int, h: int, w: int) -> jax.Array:
    """Pixel coordinates (B, h, w, 2) with [..., 0] = x (column) and [..., 1] = y (row)."""
    ys, xs = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32),
                          indexing="ij")
    return jnp.broadcast_to(jnp.stack([xs, ys], axis=-1), (b, h, w, 2))


class RefinementStep(UpdateBlock):
    """One iteration as a module of its own (the network scans ``_iterate`` over its
    ``UpdateBlock``, the same computation). carry (coords1, net); pyramid, inp (context
    features), coords0. Returns the new carry and (flow_up (B, H, W, 2), flow_low (B, h, w, 2))."""

    corr_radius: int = 4

    def __call__(self, carry, pyramid, inp, coords0):
        return _iterate(self, carry, pyramid, self.context(inp), coords0, radius=self.corr_radius)


def _iterate(block, carry, pyramid, ctx, coords0, *, radius, upsample=True):
    """The scan body: lookup at coords1, update, upsampling -> new carry, (flow_up, flow_low);
    with ``upsample`` False, new carry, flow_low (no mask head, no upsampling)."""
    coords1, net = carry
    coords1 = jax.lax.stop_gradient(coords1)  # detached at the start of each iteration
    with jax.named_scope("corr_lookup"):
        corr = lookup(pyramid, coords1, radius)
    net, mask, delta = block.step(net, ctx, corr, coords1 - coords0, with_mask=upsample)
    coords1 = coords1 + delta  # F(t+1) = F(t) + Delta(t)
    flow_low = coords1 - coords0
    if not upsample:
        return (coords1, net), flow_low
    with jax.named_scope("upsample"):
        flow_up = convex_upsample(flow_low, mask)
    return (coords1, net), (flow_up, flow_low)


def _save_conv_outputs(remat: bool):
    """What a rematerialised part keeps for the backward pass: the convolution outputs, or
    (``remat``) nothing."""
    if remat:
        return jax.checkpoint_policies.nothing_saveable
    return jax.checkpoint_policies.save_only_these_names(CONV_OUT)


class EventDepthRAFT(nn.Module):
    """depth (B, H, W, 1) in [0, 1], events (B, H, W, C) in [0, 1] -> RAFTOutput.

    ``train=True`` uses batch statistics in the context encoder (pass ``mutable=['batch_stats']``
    to ``apply``) and dropout (``rngs={'dropout': key}`` when ``dropout > 0`` or the OAM is on).
    """

    config: RAFTConfig = RAFTConfig()

    def check_inputs(self, depth, events) -> None:
        cfg = self.config
        if depth.ndim != 4 or depth.shape[-1] != 1:
            raise ValueError(f"depth must be (B, H, W, 1), got shape {depth.shape}")
        if events.ndim != 4 or events.shape[:3] != depth.shape[:3]:
            raise ValueError(
                f"events must be (B, H, W, C) with the depth's (B, H, W) = {depth.shape[:3]}, "
                f"got shape {events.shape}")
        if events.shape[-1] != cfg.event_channels:
            raise ValueError(
                f"events have {events.shape[-1]} channels but RAFTConfig.event_channels = "
                f"{cfg.event_channels}: use the matching representation or change the config")
        _, h, w, _ = depth.shape
        if h % 8 or w % 8:
            raise ValueError(f"H and W must be multiples of 8, got {h} x {w}: crop or pad the input")
        need = 8 * 2 ** (cfg.corr_levels - 1)
        if min(h, w) < need:
            raise ValueError(f"H and W must be >= {need} for {cfg.corr_levels} correlation levels, "
                             f"got {h} x {w}")
        if cfg.oam and (h, w) != cfg.image_size:
            raise ValueError(f"the OAM is built for image_size {cfg.image_size} but the input is "
                             f"{h} x {w}: set RAFTConfig.image_size to the input size")

    @nn.compact
    def __call__(self, depth: jax.Array, events: jax.Array, *, iters: int | None = None,
                 train: bool = False, every_iteration: bool = True,
                 flow_init: jax.Array | None = None) -> RAFTOutput:
        """``every_iteration=False`` upsamples only the last iteration's flow (``flow_up`` is then
        (1, B, H, W, 2), the same values as the last of all): what inference needs, ~17 % of
        the update block's work less per iteration (docs/models.md, "Speed"). ``flow_init``
        (B, H/8, W/8, 2), in pixels of the 1/8 grid: the flow the iterations start from (zero
        when None), e.g. a coarser estimate."""
        cfg = self.config
        iters = cfg.iters if iters is None else int(iters)
        if iters < 1:
            raise ValueError(f"iters must be >= 1, got {iters}")
        self.check_inputs(depth, events)
        depth = 2.0 * depth.astype(jnp.float32) - 1.0
        events = 2.0 * events.astype(jnp.float32) - 1.0

        widths = cfg.encoder_widths
        encoder = nn.remat(BasicEncoder, static_argnums=(2,), policy=_save_conv_outputs(False))
        fmap1 = encoder(cfg.feature_dim, "instance", cfg.dropout, widths, name="fnet_lidar")(depth, train)
        fmap2 = encoder(cfg.feature_dim, "instance", cfg.dropout, widths, name="fnet_event")(events, train)
        with jax.named_scope("corr_volume"):
            pyramid = flat_pyramid(fmap1, fmap2, cfg.corr_levels)

        ctx = encoder(cfg.hidden_dim + cfg.context_dim, cfg.context_norm, cfg.dropout, widths,
                      name="cnet")(depth, train)
        net = jnp.tanh(ctx[..., : cfg.hidden_dim])
        inp = nn.relu(ctx[..., cfg.hidden_dim:])

        b, h, w, _ = fmap1.shape
        coords0 = coords_grid(b, h, w)
        coords_start = coords0
        if flow_init is not None:
            if flow_init.shape != coords0.shape:
                raise ValueError(f"flow_init must be (B, H/8, W/8, 2) = {coords0.shape}, got "
                                 f"{flow_init.shape}")
            coords_start = coords0 + flow_init.astype(coords0.dtype)
        block = UpdateBlock(cfg.hidden_dim, cfg.context_dim, name="update_block")
        gru_ctx = block.context(inp)  # the context's share of the GRU gates, once
        body = functools.partial(_iterate, radius=cfg.corr_radius, upsample=every_iteration)
        body = nn.remat(body, prevent_cse=False, policy=_save_conv_outputs(cfg.remat))
        scan = nn.scan(body, variable_broadcast="params", split_rngs={"params": False},
                       in_axes=(nn.broadcast, nn.broadcast, nn.broadcast), length=iters)
        (coords1, net), flows = scan(block, (coords_start, net), pyramid, gru_ctx, coords0)
        if every_iteration:
            flow_up, flow_low = flows
        else:  # the last iteration's mask, from its hidden state, as the scan would have made it
            flow_low = flows
            with jax.named_scope("upsample"):
                flow_up = convex_upsample(flow_low[-1], block.mask(net))[None]

        aux = None
        if cfg.oam:
            warped = warp_features(fmap1, flow_low, cfg.oam_warp)
            aux = OffsetHead(cfg.oam_dropout, name="offset_head")(warped, fmap2, train)
        return RAFTOutput(flow_up=flow_up, flow_low=flow_low[-1], aux=aux)


def last_flow(model, variables, depth: jax.Array, events: jax.Array, iters: int) -> jax.Array:
    """(B, H, W, 2) px: the upsampled flow of the last of ``iters`` test-mode iterations of
    ``model`` (an ``EventDepthRAFT`` upsamples only that one; any other module with the same
    call, e.g. a stand-in in tests, is applied as it is)."""
    extra = {"every_iteration": False} if isinstance(model, EventDepthRAFT) else {}
    return model.apply(variables, depth, events, iters=iters, train=False, **extra).flow_up[-1]


def variable_shapes(model: EventDepthRAFT, batch_size: int = 1) -> dict:
    """Shapes of {'params', 'batch_stats'} (jax.ShapeDtypeStruct leaves), nothing allocated."""
    cfg = model.config
    need = 8 * 2 ** (cfg.corr_levels - 1)
    h, w = cfg.image_size if cfg.oam else (need, need)
    depth = jax.ShapeDtypeStruct((batch_size, h, w, 1), jnp.float32)
    events = jax.ShapeDtypeStruct((batch_size, h, w, cfg.event_channels), jnp.float32)
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)
    return dict(jax.eval_shape(lambda k, d, e: model.init(k, d, e, iters=1), key, depth, events))


def init_variables(model: EventDepthRAFT, key: jax.Array, batch_size: int = 1) -> dict:
    """Fresh {'params', 'batch_stats'} for ``model``, PyTorch's initial distributions.

    Drawn on the host with numpy from a seed taken from ``key`` (deterministic per key), on the
    shapes of ``model.init`` (``jax.eval_shape``, no forward pass): jit-compiling ~190 random
    initialisers costs minutes on a small CPU. Distributions are those of the flax initialisers
    of ``layers`` (``model.init`` gives the same distributions, other draws): kaiming normal
    (fan_out) for encoder conv kernels, uniform +-1/sqrt(fan_in) for other kernels and all
    biases, batch-norm scale 1 / bias 0 / running mean 0 / running var 1.
    """
    import numpy as np

    shapes = variable_shapes(model, batch_size)
    seed = np.asarray(jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
                      else key).astype(np.uint32).ravel().tolist()
    rng = np.random.default_rng(seed)

    def fill(tree, path=()):
        out = {}
        for name, leaf in tree.items():
            if isinstance(leaf, dict) or hasattr(leaf, "items"):
                out[name] = fill(leaf, path + (name,))
                continue
            shape = tuple(leaf.shape)
            if path[0] == "batch_stats":
                arr = np.zeros(shape) if name == "mean" else np.ones(shape)
            elif "scale" in tree:  # a batch norm
                arr = np.ones(shape) if name == "scale" else np.zeros(shape)
            else:
                kshape = tuple(tree["kernel"].shape)
                fan_in = int(np.prod(kshape[:-1]))
                encoder = path[1] in ("fnet_lidar", "fnet_event", "cnet")
                if name == "kernel" and encoder:
                    fan_out = kshape[-1] * kshape[0] * kshape[1]
                    arr = rng.normal(0.0, np.sqrt(2.0 / fan_out), shape)
                else:
                    bound = 1.0 / np.sqrt(fan_in)
                    arr = rng.uniform(-bound, bound, shape)
            out[name] = jnp.asarray(arr, jnp.float32)
        return out

    return {coll: fill(dict(tree), (coll,)) for coll, tree in shapes.items()}


def count_params(variables: dict) -> int:
    """Number of trainable parameters (the 'params' collection)."""
    return int(sum(x.size for x in jax.tree_util.tree_leaves(variables["params"])))
