"""Where the benchmark scripts write, and that they never overwrite a file silently.

By default every script writes under ``bench-results/`` in the current directory, never into the
repository: ``benchmarks/results/`` and ``docs/figures/`` hold the committed records, which are
regenerated on purpose by naming them (each script's docstring gives the command, ``--out
benchmarks/results/...``). An output file that exists is refused unless ``--force``; the scripts
that keep one entry per label or system in their file (``--merge`` semantics, said in their
docstrings) update it and say so.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["DEFAULT_DIR", "add_force_argument", "add_out_argument", "check_new", "default_out",
           "merge_row", "say_updating"]

#: the default output directory, relative to the current directory
DEFAULT_DIR = Path("bench-results")


def default_out(name: str) -> str:
    """``bench-results/NAME`` (relative: under the current directory)."""
    return str(DEFAULT_DIR / name)


def add_out_argument(parser: argparse.ArgumentParser, name: str, flag: str = "--out",
                     what: str = "results JSON", merges: bool = False) -> None:
    """``flag`` with the default ``bench-results/NAME``."""
    rule = ("entries merge into an existing file" if merges
            else "an existing file is refused unless --force")
    parser.add_argument(flag, default=default_out(name),
                        help=f"{what} (default {default_out(name)}; {rule})")


def add_force_argument(parser: argparse.ArgumentParser) -> None:
    """``--force``: overwrite existing output files."""
    parser.add_argument("--force", action="store_true", help="overwrite existing output files")


def check_new(*paths: str | Path | None, force: bool) -> None:
    """Exit with one line on stderr (status 2) when one of ``paths`` exists, unless ``force``;
    call it before any work, so that a refused run costs nothing."""
    existing = [str(p) for p in paths if p is not None and Path(p).exists()]
    if existing and not force:
        print(f"{Path(sys.argv[0]).name}: {', '.join(existing)} exists; not overwriting (give "
              "another --out, or --force)", file=sys.stderr)
        raise SystemExit(2)


def say_updating(path: str | Path) -> None:
    """Print that ``path`` exists and is being updated (for the scripts that merge entries)."""
    if Path(path).exists():
        print(f"updating {path} (its entries are kept; the ones of this run are replaced)")


def merge_row(path: str | Path, name: str, row: dict) -> None:
    """Set ``rows[name] = row`` in the results JSON at ``path`` (created with ``{"rows": {}}``
    when missing) and write it back atomically, so a crash mid-run keeps the rows already done."""
    import json

    from hj_envs.fileio import atomic_write_json

    path = Path(path)
    out = json.loads(path.read_text()) if path.is_file() else {"rows": {}}
    out.setdefault("rows", {})[name] = row
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, json.loads(json.dumps(out, default=str)))
