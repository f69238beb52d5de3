"""evloc_jax.pose"""
