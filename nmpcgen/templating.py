"""The jinja environment of ``templates/``: every C, C++ and build file nmpcgen writes is rendered here."""

from __future__ import annotations

import functools
from pathlib import Path

import jinja2

from .errors import ArtefactError


def template_dir() -> Path:
    """Templates live in ``templates/`` at the repository top; the wheel maps them into
    ``nmpcgen/templates``."""
    here = Path(__file__).resolve().parent
    for cand in (here / "templates", here.parent / "templates"):
        if (cand / "nmpc.c.j2").is_file():
            return cand
    raise ArtefactError(f"nmpcgen templates not found next to {here}")


@functools.lru_cache(maxsize=None)
def environment() -> jinja2.Environment:
    """Strict (an undefined name is an error), no escaping, block tags on their own lines leave no trace."""
    return jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(template_dir())),
        undefined=jinja2.StrictUndefined,
        autoescape=False,
        keep_trailing_newline=True,
        trim_blocks=True,
        lstrip_blocks=True,
    )


def render_template(template: str, **ctx) -> str:
    """Render one template of ``templates/`` (e.g. a benchmark harness under ``templates/bench/``)."""
    return environment().get_template(template).render(**ctx)
