"""evloc_jax: EVLoc (event-camera localisation in LiDAR maps) in JAX.

Rooms (see DESIGN.md): ``geometry`` and ``events`` are pure jnp and import nothing of the project;
``models`` is flax; ``training``, ``pose`` and ``data`` build on those; ``cli`` sits on top.
"""

__version__ = "0.1.0"
