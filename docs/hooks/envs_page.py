"""MkDocs hook: fill the environments page from the Gymnasium registry at build time.

``docs/environments.md`` holds the marker ``<!-- env-catalog -->``; this hook replaces it with
:func:`hjr.catalog.render_page`, which describes every registered ``hj_envs/...`` env id (made,
reset and stepped once) with the shipped model certified for its system. A new env id appears on
the page without an edit to it. A page without the marker, or a catalog that fails, is a build
warning (and so fails ``mkdocs build --strict``).
"""

from __future__ import annotations

import logging
import os

MARKER = "<!-- env-catalog -->"
PAGE = "environments.md"
log = logging.getLogger("mkdocs.hooks.envs_page")


def on_page_markdown(markdown: str, page, config, files) -> str:
    if page.file.src_uri != PAGE:
        return markdown
    if MARKER not in markdown:
        log.warning("%s has no %s marker: the env catalog was not inserted", PAGE, MARKER)
        return markdown
    os.environ.setdefault("MPLBACKEND", "Agg")
    try:
        from hjr.catalog import render_page

        table = render_page()
    except Exception as e:  # noqa: BLE001 (any failure is reported as a build warning)
        log.warning("the env catalog failed: %s: %s", type(e).__name__, e)
        return markdown
    return markdown.replace(MARKER, table)
