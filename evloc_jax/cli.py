"""The ``evloc`` command.

Each sub-command lives in its own module, which defines ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``. Command modules keep their top-level imports
light (argparse only) and import JAX and friends inside ``run``, so ``evloc --help`` stays fast.
A sub-command appears here once its module exists in the installed package.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

# name -> module; listed in the order a newcomer meets them
COMMANDS = {
    "demo": "evloc_jax.demo",
    "simulate": "evloc_jax.commands.simulate",
    "preprocess": "evloc_jax.data.preprocess",
    "train": "evloc_jax.training.command",
    "evaluate": "evloc_jax.pose.evaluate_command",
    "localize": "evloc_jax.pose.localize_command",
    "info": "evloc_jax.info",
}


def _available_commands() -> dict[str, object]:
    found = {}
    for name, module_name in COMMANDS.items():
        try:
            spec = importlib.util.find_spec(module_name)
        except ModuleNotFoundError:
            spec = None
        if spec is not None:
            found[name] = importlib.import_module(module_name)
    return found


def build_parser() -> argparse.ArgumentParser:
    from evloc_jax import __version__

    parser = argparse.ArgumentParser(
        prog="evloc",
        description="EVLoc in JAX: localise an event camera inside a LiDAR map.",
    )
    parser.add_argument("--version", action="version", version=f"evloc-jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module in _available_commands().items():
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
