"""``hjr``: scenario-verified HJ reachability from the command line.

Subcommands come from :data:`COMMAND_MODULES`, each exposing ``register(subparsers)``; a command
whose optional extra is not installed still parses its arguments and then says which extra it
needs. Every failure ends in one line on stderr and a non-zero exit (``HJR_DEBUG=1`` for a
traceback).
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading

from hjr.errors import CLIError, one_line

__all__ = ["COMMAND_MODULES", "build_parser", "main"]

#: modules that add subcommands, in ``hjr --help`` order
COMMAND_MODULES = (
    "hjr.commands.listing",
    "hjr.commands.train",
    "hjr.commands.verify",
    "hjr.commands.refine",
    "hjr.commands.audit",
    "hjr.commands.keys",
    "hjr.commands.ground_truth",
    "hjr.commands.demo",
    "hjr.commands.rl",
)

#: exceptions whose message is the whole story (exit 2: bad input)
_USER_ERRORS = (CLIError, ValueError, TypeError, FileNotFoundError, NotADirectoryError,
                IsADirectoryError, PermissionError, ImportError, KeyError)


class Terminated(KeyboardInterrupt):
    """SIGTERM, delivered like Ctrl-C so that every command stops the same clean way."""


def _on_sigterm(signum, frame) -> None:  # noqa: ARG001
    raise Terminated("SIGTERM")


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage block): ``hjr CMD: error: ... (see --help)``."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {one_line(message)} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="hjr", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``hjr`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help (0) or a usage error (2, already printed on one line)
        return int(e.code or 0)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    name = f"hjr {args.command}"
    args._argv = list(sys.argv[1:] if argv is None else argv)
    old_term = None
    if threading.current_thread() is threading.main_thread():
        old_term = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        if os.environ.get("HJR_DEBUG"):
            return int(args.func(args) or 0)
        return _run(args, name)
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)


def _run(args: argparse.Namespace, name: str) -> int:
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt as e:
        term = isinstance(e, Terminated) or getattr(e, "signal_name", None) == "SIGTERM"
        print(f"{name}: {'terminated (SIGTERM)' if term else 'interrupted'}", file=sys.stderr)
        return 143 if term else 130
    except _USER_ERRORS as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"{name}: error: {one_line(msg)}", file=sys.stderr)
        return 2
    except Exception as e:  # noqa: BLE001 - the last line of defence against a traceback
        print(f"{name}: unexpected {type(e).__name__}: {one_line(e)} "
              "(rerun with HJR_DEBUG=1 for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
