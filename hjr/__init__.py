"""``hjr``: the project's command line, above the three library packages.

Dependencies point one way: ``hjr -> safety_filter -> training -> hj_envs``; no library package
imports ``hjr``. Each subcommand is a module of :mod:`hjr.commands` with a ``register(subparsers)``.
"""

from hjr.main import build_parser, main

__all__ = ["build_parser", "main"]
