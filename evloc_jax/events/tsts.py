"""TSTS, the time surface with temporal decay and denoising of EVLoc (method.md §3).

The reference implementation: a ``lax.scan`` over the events in time order. Per event only a
(2P+1)^2 patch (P = max(R, r)) of the event's polarity channel is read and written with
dynamic_slice / dynamic_update_slice (the state is channel-major, (2, H, W), so the patch is one
channel: half the work of a (K, K, 2) patch, ~1.8x faster on CPU), then the (2r+1)^2 x 2 window
of the denoising count is read back. The state is padded by P on every side so that no clipping
logic sits in the hot loop; padding pixels stay at the floor value, so they are never active and never count.

Times reach the device as float32 microseconds relative to the window start t0 plus t0 itself
(see events/_inputs.py). ``timebase="absolute"`` (default with ``clip="release"``) rebuilds
float32 absolute times and does the release's arithmetic, rounding included (bit-equal to the
release's fixture); ``timebase="relative"`` computes relative to t0 (finer rounding), where the
release's clip at absolute zero is a clip at ``-t0``. ``clip="window"`` clips at the window start
itself: the release's algorithm with the time origin moved to t0 (origin-free; it defaults to the
relative timebase, so nothing depends on the origin).

The removal marks (step 4) are not carried: the scan emits each event's decision, and after the
scan every pixel takes the decision of its latest event (a scatter-max of event indices), which
keeps the carry to the state alone.
"""

from __future__ import annotations

from functools import cache, partial

import jax
import jax.numpy as jnp
from jax import lax
from jax.custom_batching import custom_vmap

from evloc_jax.events._inputs import prepare

CLIPS = ("release", "window")
TIMEBASES = ("absolute", "relative")


_STATIC = ("height", "width", "radius", "alpha", "denoise_radius", "beta", "clip", "timebase", "unroll")


@partial(jax.jit, static_argnames=_STATIC)
def tsts_relative(
    x, y, t_rel, p, valid, window_start_abs, *, height, width, radius=6, alpha=15.0, denoise_radius=1,
    beta=0.7, clip="release", timebase="absolute", unroll=1,
):
    """TSTS core on device arrays. Returns the raw frame (H, W, 2) float32 in us since the window start.

    x, y, p: (N,) int32 (column, row, polarity 0/1); t_rel: (N,) float32 us relative to the window
    start (sorted); valid: (N,) bool, False events change nothing; window_start_abs: () float32
    absolute time of the window start (us since the recording start). ``timebase``: "absolute"
    computes in float32 absolute times like the release (bit-equal to it), "relative" in float32
    times relative to the window start (finer rounding). Channel 0 = positive polarity (p = 1).
    Under jax.vmap the windows of the batch run one after the other (lax.map): a vmapped
    dynamic_update_slice would become a scatter that rewrites the whole batched state.
    """
    static = (height, width, radius, float(alpha), denoise_radius, float(beta), clip, timebase, unroll)
    return _batched_core(static)(x, y, t_rel, p, valid, window_start_abs)


@cache
def _batched_core(static):
    kw = dict(zip(_STATIC, static))

    @custom_vmap
    def core(x, y, t_rel, p, valid, start_abs):
        return _tsts_single(x, y, t_rel, p, valid, start_abs, **kw)

    @core.def_vmap
    def _rule(axis_size, in_batched, *args):
        args = tuple(a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a)) for a, b in zip(args, in_batched))
        return lax.map(lambda a: core(*a), args), True

    return core


def _tsts_single(
    x, y, t_rel, p, valid, window_start_abs, *, height, width, radius, alpha, denoise_radius, beta, clip,
    timebase, unroll,
):
    """One window, same arguments as tsts_relative."""
    H, W, R, r = height, width, radius, denoise_radius
    if t_rel.shape[0] == 0:  # an empty window: nothing fired
        return jnp.zeros((H, W, 2), jnp.float32)
    P = max(R, r)
    K = 2 * P + 1
    start_abs = jnp.asarray(window_start_abs, jnp.float32)
    t_rel = t_rel.astype(jnp.float32)
    if timebase == "absolute":  # the release's float32 arithmetic on absolute times
        times, floor, offset = start_abs + t_rel, (0.0 if clip == "release" else start_abs), start_abs
    else:  # float32 relative to the window start: finer rounding
        times, floor, offset = t_rel, (-start_abs if clip == "release" else 0.0), 0.0
    floor = jnp.asarray(floor, jnp.float32)
    alpha = jnp.float32(alpha)
    # static masks over one (K, K) patch of the event's channel
    dy = jnp.arange(K)[:, None] - P
    dx = jnp.arange(K)[None, :] - P
    in_decay = (jnp.abs(dy) <= R) & (jnp.abs(dx) <= R)
    is_centre = (dy == 0) & (dx == 0)

    def step(state, ev):
        code, ti = ev
        # unpack x | y | channel | valid (one int32 per event: fewer slices per step)
        xi, yi = code & 0x7FFF, (code >> 15) & 0x7FFF
        ci, vi = (code >> 30) & 1, code < 0
        # only the event's channel decays: read and write a (1, K, K) patch of it
        patch = lax.dynamic_slice(state, (ci, yi, xi), (1, K, K))[0]
        # 1. decay the active pixels: s - (t - s) / alpha, clipped at the floor
        decayed = jnp.maximum(patch - (ti - patch) / alpha, floor)
        patch = jnp.where(vi & in_decay & (patch > floor), decayed, patch)
        # 2. the centre takes the event's time
        patch = jnp.where(vi & is_centre, ti, patch)
        # the barrier keeps the patch arithmetic out of the update's fusion, so XLA writes the
        # patch in place instead of rewriting the whole state every event
        patch = lax.optimization_barrier(patch)
        state = lax.dynamic_update_slice(state, patch[None], (ci, yi, xi))
        # 3. active rate (either channel) in the (2r+1)^2 window, clipped to the image. Read back
        # from the updated state (reading the patch would make XLA copy the whole state)
        win = lax.dynamic_slice(state, (0, yi + P - r, xi + P - r), (2, 2 * r + 1, 2 * r + 1))
        active = jnp.any(win > floor, axis=0)
        n_in = (jnp.minimum(xi + r, W - 1) - jnp.maximum(xi - r, 0) + 1) * (
            jnp.minimum(yi + r, H - 1) - jnp.maximum(yi - r, 0) + 1
        )
        rate = jnp.sum(active, dtype=jnp.int32).astype(jnp.float32) / n_in.astype(jnp.float32)
        # 4. the decision of this event (applied after the scan to the pixel's latest event)
        return state, rate < beta

    n = t_rel.shape[0]
    # channel index: 0 = positive polarity
    c = jnp.where(p > 0, 0, 1).astype(jnp.int32)
    code = x | (y << 15) | (c << 30) | jnp.where(valid, jnp.int32(-(2**31)), jnp.int32(0))
    # channel-major state (2, H + 2P, W + 2P): an event's patch is one contiguous channel
    state0 = jnp.full((2, H + 2 * P, W + 2 * P), floor, jnp.float32)
    state, remove = lax.scan(step, state0, (code, times), unroll=unroll)
    frame = jnp.moveaxis(state[:, P : P + H, P : P + W], 0, -1)
    # 4./5. the latest event at each pixel decides; marked pixels are zeroed in both channels
    order = jnp.where(valid, jnp.arange(n, dtype=jnp.int32), -1)
    last = jnp.full((H * W,), -1, jnp.int32).at[jnp.clip(y * W + x, 0, H * W - 1)].max(order, mode="promise_in_bounds")
    marked = jnp.where(last >= 0, remove[jnp.maximum(last, 0)], False).reshape(H, W)
    # 5. times relative to the window start; what decayed below it (or never fired) is 0
    return jnp.where(marked[..., None], 0.0, jnp.maximum(frame - offset, 0.0))


def tsts(
    x, y, t, p, *, height, width, radius=6, alpha=15.0, denoise_radius=1, beta=0.7, t_start=None,
    clip="release", timebase=None, valid=None, t_origin=0.0, unroll=1, check=True,
):
    """TSTS frame (H, W, 2) float32, raw: microseconds since the window start, before normalisation.

    x, y: (N,) int pixel column / row; t: (N,) microseconds, sorted; p: (N,) polarity 0/1.
    ``t`` is either a numpy int64 array of absolute times (host call: converted here, exactly)
    or int32/float32 times relative to ``t_origin`` (device call: jit/vmap, e.g. ``pad_events``
    output with ``t_origin=padded.t_origin``). ``t_start``: window start in the units of ``t``,
    default the first valid event. ``valid``: (N,) bool mask, padding events (False) change
    nothing. ``clip``: "release" (clip decays at absolute time zero, method.md §3, default) or "window"
    (clip at the window start: independent of the time origin). ``timebase``: "absolute" (float32
    arithmetic on absolute times, as the release: bit-equal to it) or "relative" (float32 times
    relative to the window start: finer rounding); default "absolute" for clip="release" and
    "relative" for clip="window". R = radius, r = denoise_radius. ``check``: concrete inputs
    pass the event gate first (events/checks.py: pixels inside the sensor, finite values, sorted
    times, polarity 0/1; EventError otherwise); under jit/vmap the caller checks on the host.
    The other representations take the same ``check``.
    """
    if clip not in CLIPS:
        raise ValueError(f"tsts: clip must be one of {CLIPS}, got {clip!r}")
    if timebase is None:  # the release's arithmetic for its clip; the origin-free one for "window"
        timebase = "absolute" if clip == "release" else "relative"
    if timebase not in TIMEBASES:
        raise ValueError(f"tsts: timebase must be one of {TIMEBASES}, got {timebase!r}")
    if not (0 < int(height) < 2**15 and 0 < int(width) < 2**15):
        raise ValueError("tsts: height and width must be in 1..32767 (packed 15-bit coordinates), "
                         f"got {height}x{width}")
    if radius < 0 or denoise_radius < 0 or alpha <= 0:
        raise ValueError("tsts: need radius >= 0, denoise_radius >= 0, alpha > 0 "
                         f"(got {radius}, {denoise_radius}, {alpha})")
    x, y, p, valid, t_f, start_abs = prepare(x, y, t, p, valid, t_start, t_origin, height=height,
                                             width=width, name="tsts", check=check)
    return tsts_relative(
        x, y, t_f, p, valid, start_abs, height=int(height), width=int(width), radius=int(radius),
        alpha=float(alpha), denoise_radius=int(denoise_radius), beta=float(beta), clip=clip,
        timebase=timebase, unroll=int(unroll),
    )
