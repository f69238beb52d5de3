"""Synthetic sequences in the M3ED layout: procedural rooms, flights, an ESIM-style event camera,
a LiDAR map and M3ED-format writers. Entry point: ``simulate_sequence(out_dir, name, config, seed)``.
Modules: config, scene, render (jitted ray caster), trajectory, events, lidar, writer, simulate,
command (``evloc simulate``).
"""

from evloc_jax.data.synthetic.config import SimulationConfig
from evloc_jax.data.synthetic.simulate import SequencePaths, build_world, simulate_sequence

__all__ = ["SimulationConfig", "SequencePaths", "build_world", "simulate_sequence"]
