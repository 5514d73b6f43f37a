"""The `bento-lfd` commands, one module each: `add_parser(subparsers)` declares the command's
options, `run(args) -> int` carries it out and returns the exit code. `daemon.app.cli`
assembles them; `common` holds what they share.

Each module imports only the standard library and `common` at import time: the work (and the
daemon, the drivers, numpy) is imported inside `run`, so `bento-lfd --help` stays quick.
"""
