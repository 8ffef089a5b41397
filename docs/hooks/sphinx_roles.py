"""Griffe extension for the API pages: render the docstrings' Sphinx markup as Markdown.

The package's docstrings use Sphinx roles (``:class:`~pkg.mod.Name```, ``:func:`name```,
``:meth:`title <target>```) and reST literal blocks (a paragraph ending in ``::``). This rewrites
each role as a code span wrapped in an *optional* autorefs cross-reference: a link where the
target is documented on the site, plain code where it is not (no warning either way), and turns
``::`` at the end of a paragraph into ``:``. Targets that are not full dotted paths are resolved
in the scope of the object whose docstring names them. The docstrings themselves are unchanged.
"""

from __future__ import annotations

import html
import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|attr|data|exc|obj|const|type):`([^`]+)`")
TOPS = ("hj_envs", "safety_filter", "training", "hjr")


def _target(obj: griffe.Object, name: str) -> str:
    if name.split(".")[0] in TOPS:
        return name
    head, _, rest = name.partition(".")
    scope = obj if obj.is_module or obj.is_class else obj.parent
    while scope is not None:
        try:
            full = scope.resolve(head)
        except Exception:  # noqa: BLE001 (griffe raises NameResolutionError and others)
            scope = scope.parent
            continue
        return f"{full}.{rest}" if rest else full
    return name


def rewrite(text: str, obj: griffe.Object) -> str:
    def sub(m: re.Match) -> str:
        body = m.group(1).strip()
        explicit = re.fullmatch(r"(.+?)\s*<([^>]+)>", body)
        if explicit:
            title, target = explicit.group(1), explicit.group(2)
        else:
            target = body.lstrip("~")
            title = target.rsplit(".", 1)[-1] if body.startswith("~") else target
        target = _target(obj, target.lstrip("~"))
        return (f'<autoref identifier="{html.escape(target)}" optional>'
                f"<code>{html.escape(title)}</code></autoref>")

    text = ROLE.sub(sub, text)
    return re.sub(r"(?<=\S)::[ \t]*$", ":", text, flags=re.M)


class SphinxRoles(griffe.Extension):
    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        seen: set[int] = set()
        stack: list[griffe.Object] = [pkg]
        while stack:
            obj = stack.pop()
            if id(obj) in seen:
                continue
            seen.add(id(obj))
            if obj.docstring is not None:
                obj.docstring.value = rewrite(obj.docstring.value, obj)
            stack.extend(m for m in obj.members.values() if not m.is_alias)
