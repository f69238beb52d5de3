"""Synthetic sequences in the M3ED layout: procedural rooms, flights, an ESIM-style event camera,
a LiDAR map and M3ED-format writers. Entry point: ``simulate_sequence(out_dir, name, config, seed)``.

Modules, one job each (imports run downwards only):
  config       SimulationConfig, every setting with its default
  presets      named settings and ``simulation_config(preset, overrides)``
  scene, trajectory, lidar   the room, the flight and the map sampler
  world        ``build_world``: scene + flight + rig; labelled poses; the map in L0
  render       the jitted ray caster; refine: per-tile temporal refinement; events: EventCamera
  render_loop  ``simulate_camera``: one camera's renders and events
  camera_process  one camera in a worker process (its entry point imports render_loop only)
  schedule     ``simulate_cameras``: the cameras in threads or worker processes, in a fixed order
  lzf, writer  deterministic HDF5 writing
  sequence     ``simulate_sequence``: the three files of a sequence, written atomically
``simulate_sequence``, ``build_world`` and ``SequencePaths`` are loaded on first use, so importing
the package (or ``presets``) does not import NumPy, h5py or JAX.
"""

from evloc_jax.data.synthetic.config import SimulationConfig

__all__ = ["SimulationConfig", "SequencePaths", "build_world", "simulate_sequence"]

_LAZY = {"SequencePaths": "sequence", "simulate_sequence": "sequence", "build_world": "world"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
