"""The ``evloc`` sub-commands, one module each: ``HELP`` (one line), ``add_arguments(parser)`` and
``run(args) -> int``. Top-level imports stay light (argparse only); the work is imported inside
``run``, so that ``evloc --help`` is fast."""
