"""evloc_jax.training"""
