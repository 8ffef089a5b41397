"""MkDocs hook: expand ``<!-- api: PACKAGE -->`` on an API page into one mkdocstrings block per
module of ``PACKAGE`` found on disk (the package's own docstring first, then its modules and
subpackages in dotted order), so a module added to the code appears in the reference without an
edit to the page. ``<!-- api: PACKAGE -hjr.commands -->`` leaves out a prefix.
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MARKER = re.compile(r"<!-- api: (?P<pkg>[\w.]+)(?P<skip>(?: -[\w.]+)*) -->")


def modules(package: str, skip: tuple[str, ...] = ()) -> list[str]:
    """Dotted names of every module and subpackage under ``package`` (itself excluded)."""
    base = ROOT.joinpath(*package.split("."))
    names = []
    for path in base.rglob("*.py"):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__main__":
            continue
        if parts[-1] == "__init__":
            parts = parts[:-1]
        name = ".".join(parts)
        if name != package and not any(name == s or name.startswith(s + ".") for s in skip):
            names.append(name)
    return sorted(names, key=lambda n: n.split("."))


def _expand(m: re.Match) -> str:
    pkg = m.group("pkg")
    skip = tuple(s.lstrip("-") for s in m.group("skip").split())
    blocks = [f"::: {pkg}\n    options:\n      members: false\n      show_submodules: false\n"]
    blocks += [f"::: {name}\n" for name in modules(pkg, skip)]
    return "\n".join(blocks)


def on_page_markdown(markdown: str, page, config, files) -> str:
    if not page.file.src_uri.startswith("api/"):
        return markdown
    return MARKER.sub(_expand, markdown)
