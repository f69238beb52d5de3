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
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of an internal error (and of a user error)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="show the traceback of an error")
        p.set_defaults(_run=module.run)
    return parser


def is_user_error(err: BaseException) -> bool:
    """Bad input the user can fix (one line, exit 2), as opposed to a bug (a traceback)."""
    from evloc_jax.errors import UserError, is_disk_full

    return (isinstance(err, (UserError, ValueError, FileNotFoundError, NotADirectoryError,
                             IsADirectoryError, PermissionError, KeyError))
            or is_disk_full(err))


def one_line(err: BaseException) -> str:
    from evloc_jax.errors import is_disk_full

    text = " ".join(str(err.args[0] if isinstance(err, KeyError) and err.args else err).split())
    if is_disk_full(err) and "disk" not in text.lower() and "space" not in text.lower():
        text += " (the disk is full: free space or write elsewhere)"
    return text or type(err).__name__


def main(argv: list[str] | None = None) -> int:
    """Run one sub-command: its exit status; a user error is one line on stderr and status 2,
    Ctrl-C status 130, an internal error a short line and status 1 (the traceback with
    ``--debug``)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 0
    name = f"evloc {args.command}"
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print(f"{name}: interrupted; every output is written whole or not at all, so nothing "
              "half-written was left (caches and training runs resume)", file=sys.stderr)
        return 130
    except Exception as err:  # noqa: BLE001 - the one place where every error is reported
        if args.debug:
            raise
        if is_user_error(err):
            print(f"{name}: error: {one_line(err)}", file=sys.stderr)
            return 2
        print(f"{name}: internal error: {type(err).__name__}: {one_line(err)} (rerun with "
              "--debug for the traceback, and please report it)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
