"""evloc_jax.events"""
