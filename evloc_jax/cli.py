"""The ``evloc`` command.

Each sub-command is a module of ``evloc_jax.commands`` that defines ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``; this file only dispatches to them.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> module; listed in the order a newcomer meets them
COMMANDS = {
    "demo": "evloc_jax.commands.demo",
    "simulate": "evloc_jax.commands.simulate",
    "preprocess": "evloc_jax.commands.preprocess",
    "train": "evloc_jax.commands.train",
    "evaluate": "evloc_jax.commands.evaluate",
    "localize": "evloc_jax.commands.localize",
    "track": "evloc_jax.commands.track",
    "info": "evloc_jax.commands.info",
}


def build_parser() -> argparse.ArgumentParser:
    from evloc_jax import __version__

    parser = argparse.ArgumentParser(
        prog="evloc",
        description="EVLoc in JAX: localise an event camera inside a LiDAR map.",
    )
    parser.add_argument("--version", action="version", version=f"evloc-jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 0
    try:
        return int(args._run(args) or 0)
    except (ValueError, FileNotFoundError, KeyError) as err:
        # one clear line for bad input; tracebacks are for bugs
        print(f"evloc {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
