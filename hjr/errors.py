"""How the command line fails: one line on stderr and a non-zero exit, never a traceback.

A command raises :class:`CLIError` (or a ``ValueError``, ``TypeError``, ``FileNotFoundError``,
``ImportError`` from the libraries, whose messages name the problem); :func:`hjr.main.main`
prints ``hjr COMMAND: error: MESSAGE`` and returns 2. ``HJR_DEBUG=1`` re-raises for a traceback.
"""

from __future__ import annotations

__all__ = ["CLIError", "one_line"]


class CLIError(Exception):
    """A usage or input error the user can fix; its message is printed as it is."""


def one_line(message: object) -> str:
    """``message`` on one line: lines joined with ``"; "``, blank lines dropped."""
    return "; ".join(s.strip() for s in str(message).splitlines() if s.strip())
