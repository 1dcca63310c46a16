"""mkdocs hooks: the reference pages' markers are replaced by text generated from the code
(nmpcgen.reference), so the config reference, the CLI options and the C API cannot drift; the
changelog page is the repository's CHANGELOG.md."""

import re
from pathlib import Path

from nmpcgen import reference

ROOT = Path(__file__).resolve().parents[1]


def on_page_markdown(markdown, page, config, files):
    if page.file.src_uri == "changelog.md":
        text = (ROOT / "CHANGELOG.md").read_text(encoding="utf-8")
        return text
    return reference.expand(markdown)


_ROLE = re.compile(r":(?:class|func|meth|data|mod|attr|exc):(?=<code>)")


def on_page_content(html, page, config, files):
    """The docstrings' Sphinx roles (``:class:`Solver```) render as plain code."""
    return _ROLE.sub("", html)
