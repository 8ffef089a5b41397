"""``hjr``: scenario-verified HJ reachability from the command line.

Subcommands come from :data:`hjr.commands.COMMANDS`, each defined by a module exposing
``register(subparsers)``; ``hjr --help`` lists them from that table and ``hjr CMD ...`` imports
only CMD's module, so that starting costs no torch import until a command needs it. A command
whose optional extra is not installed still parses its arguments and then says which extra it
needs. Options are never abbreviated (``--step`` is refused, not read as ``--steps``). Every
failure ends in one line on stderr, named by the subcommand (``hjr verify: error: ...``), and a
non-zero exit (``HJR_DEBUG=1`` for a traceback). ``--quiet`` (where a command has it) keeps
stdout empty: only warnings and errors reach stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import difflib
import importlib
import io
import os
import signal
import sys
import threading

from hjr.commands import COMMANDS
from hjr.errors import CLIError, one_line

__all__ = ["COMMAND_MODULES", "build_parser", "main"]

#: modules that add subcommands, in ``hjr --help`` order
COMMAND_MODULES = tuple(dict.fromkeys(module for module, _ in COMMANDS.values()))

#: exceptions whose message is the whole story (exit 2: bad input)
_USER_ERRORS = (CLIError, ValueError, TypeError, FileNotFoundError, FileExistsError,
                NotADirectoryError, IsADirectoryError, PermissionError, ImportError, KeyError)


class Terminated(KeyboardInterrupt):
    """SIGTERM, delivered like Ctrl-C so that every command stops the same clean way."""


def _on_sigterm(signum, frame) -> None:  # noqa: ARG001
    raise Terminated("SIGTERM")


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage block): ``hjr CMD: error: ... (see --help)``;
    an unrecognized option names the closest known one."""

    def error(self, message: str):
        hint = ""
        if message.startswith("unrecognized arguments:"):
            known = [s for a in self._actions for s in a.option_strings if s.startswith("--")]
            for word in message.split(":", 1)[1].split():
                flag = word.split("=")[0]
                if not flag.startswith("--"):
                    continue
                close = ([k for k in known if k.startswith(flag)][:3]  # an abbreviation
                         or difflib.get_close_matches(flag, known, n=1))  # a typo
                if close:
                    hint = f"; did you mean {' or '.join(close)}? (options are never abbreviated)"
                    break
        self.exit(2, f"{self.prog}: error: {one_line(message)}{hint} (see {self.prog} --help)\n")


def _top_parser() -> tuple[_Parser, argparse._SubParsersAction]:
    parser = _Parser(prog="hjr", description=__doc__.splitlines()[0].replace("``", ""),
                     allow_abbrev=False)
    return parser, parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``hjr`` parser with every command's options (``command=None``: every module is
    imported), or with only ``command``'s module registered in full and the other commands as
    named stubs (what :func:`main` builds; a stub is listed by ``hjr --help`` but never parsed).
    ``command=""`` registers stubs only."""
    parser, sub = _top_parser()
    selected = None if command is None else COMMANDS[command][0] if command else ""
    registered: set[str] = set()
    for name, (module, help_text) in COMMANDS.items():
        if selected is None or module == selected:
            if module not in registered:
                importlib.import_module(module).register(sub)
                registered.add(module)
        else:
            sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``hjr`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[0] if argv and argv[0] in COMMANDS else None
    parser = build_parser(command or "")  # --help, no or an unknown command: stubs only
    try:
        if command is None:
            args = parser.parse_args(argv)
        else:  # the command's own parser, so that its errors say `hjr CMD: error: ...`
            sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
            args = sub.choices[command].parse_args(argv[1:])
            args.command = command
    except SystemExit as e:  # --help (0) or a usage error (2, already printed on one line)
        return int(e.code or 0)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    if getattr(args, "quiet", False):
        args.progress = False
    name = f"hjr {args.command}"
    args._argv = argv
    args._stdout = sys.stdout  # what a command prints even with --quiet (verify --json)
    old_term = None
    if threading.current_thread() is threading.main_thread():
        old_term = signal.signal(signal.SIGTERM, _on_sigterm)
    quiet = contextlib.redirect_stdout(io.StringIO()) if getattr(args, "quiet", False) \
        else contextlib.nullcontext()
    try:
        with quiet:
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
