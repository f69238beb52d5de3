"""evloc_jax.data"""
