"""evloc_jax.commands"""
