"""``evloc info``: versions, devices and the available input representations."""

from __future__ import annotations

import argparse

HELP = "Print the versions of evloc-jax and its numeric stack, and the JAX devices."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    del parser  # no options


def run(args: argparse.Namespace) -> int:
    del args
    import importlib.metadata as md

    import jax

    from evloc_jax import __version__

    print(f"evloc-jax {__version__}")
    for pkg in ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "numpy", "h5py", "poselib"):
        try:
            print(f"  {pkg:18s} {md.version(pkg)}")
        except md.PackageNotFoundError:
            print(f"  {pkg:18s} (not installed)")
    print(f"  devices            {', '.join(str(d) for d in jax.devices())}")
    return 0
