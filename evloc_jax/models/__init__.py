"""evloc_jax.models"""
