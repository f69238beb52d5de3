"""evloc_jax.models: the event-depth RAFT network (flax.linen, NHWC) and release checkpoints.

    from evloc_jax.models import RAFTConfig, EventDepthRAFT, RAFTOutput, release
    model, variables = release.load("evloc_raft_seed0.pth")
    out = model.apply(variables, depth, events, iters=24, train=False)   # RAFTOutput
"""

from evloc_jax.models import release
from evloc_jax.models.config import RAFTConfig
from evloc_jax.models.raft import EventDepthRAFT, RAFTOutput, count_params, init_variables

__all__ = ["RAFTConfig", "EventDepthRAFT", "RAFTOutput", "init_variables", "count_params",
           "release"]
