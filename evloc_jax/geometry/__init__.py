"""evloc_jax.geometry"""
