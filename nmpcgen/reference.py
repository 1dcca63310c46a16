"""Reference pages generated from the code, so the documentation cannot drift from it.

- :func:`config_reference`: every table and key of a TOML config, read from the config dataclasses
  (:mod:`nmpcgen.config`): names, types, defaults (the models' own defaults where a key defaults to
  the model's), and the descriptions written beside each field in the source (a trailing ``#``
  comment or a ``#:`` line above it), or :data:`FIELD_DOCS` where the source has none.
- :func:`cli_reference`: every command and option, from :func:`nmpcgen.cli.make_parser`.
- :func:`c_api_reference`: the generated header's functions and status codes, from the lists in
  :mod:`nmpcgen.codegen` that the header is rendered from.

The documentation build (``mkdocs build``, ``docs/hooks.py``) replaces the markers
of :data:`MARKERS` with these; ``python -m nmpcgen.reference config|cli|c-api`` prints one.
"""

from __future__ import annotations

import dataclasses
import inspect
import io
import sys
import tokenize

__all__ = [
    "FIELD_DOCS",
    "MARKERS",
    "field_comments",
    "config_tables",
    "config_reference",
    "c_api_reference",
    "cli_reference",
    "expand",
]

#: Descriptions of the keys whose source line carries no comment (``table.key``).  A comment in the
#: source wins; a key with neither is listed with "(no description)".
FIELD_DOCS = {
    "name": "solver name: the prefix of every C symbol (`<name>_nmpc_*`) and file; lower case letters, "
    "digits and `_`, at most 32 characters, not a C keyword",
    "model": "nominal model whose dynamics the network corrects: a built-in name, or `file:PATH` (a Python "
    "file relative to the config that describes the model through `nmpcgen.vehicle`)",
    "airframe.mass": "vehicle mass [kg]",
    "airframe.inertia": "diagonal of the inertia matrix [kg m²]",
    "airframe.rotor_x": "body-frame x of each rotor [m]; any number of rotors ≥ 4 (the input size follows)",
    "airframe.rotor_y": "body-frame y of each rotor [m]",
    "airframe.yaw_coeff": "yaw torque per newton of each rotor's thrust [m]",
    "airframe.max_thrust": "thrust of one rotor at u = 1 [N]; n_rotors × max_thrust must exceed mass × gravity",
    "airframe.gravity": "gravitational acceleration [m/s²]",
    "ocp.N": "shooting intervals of the horizon (1 to 200)",
    "ocp.dt": "interval length [s]; the horizon is N dt",
    "ocp.Q": "state weights of the stage cost (one per state, ≥ 0)",
    "ocp.R": "input weights of the stage cost (one per input, > 0)",
    "ocp.Q_terminal": "state weights of the terminal cost (default zeros)",
    "ocp.u_min": "lower input bounds (one per input)",
    "ocp.u_max": "upper input bounds (one per input, each above its u_min)",
    "residual.inputs": "feature blocks the network sees, in order (its input z)",
    "residual.outputs": "output blocks the network returns, in order, and where each enters x'",
    "residual.order": "order of the Taylor model of the network at each node: 1 (value and Jacobian) or 2 "
    "(also the Hessian)",
    "parameters.runtime": "model parameters that stay symbols in the generated C (e.g. `mass`, `f_ext`), set at "
    "run time with `Solver.set_parameters` / `<name>_nmpc_set_parameters`; their nominal values are the start",
    "ctbr.rate_time_constant": "first-order time constant of the inner loop's body-rate response [s] (model "
    "`quadrotor_ctbr`); 0: the rates follow the commands at once and w leaves the state",
    "ctbr.rate_max": "bounds ±rate_max of the three body-rate commands [rad/s] (model `quadrotor_ctbr`)",
    "qp.max_iter": "active-set iterations of one QP solve at most (1 to 100000)",
}


def field_comments(cls) -> dict:
    """``{field: comment}`` of a dataclass, from its source: the trailing ``# ...`` of the field's
    line, else the ``#: ...`` lines right above it."""
    try:
        src = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    names = {f.name for f in dataclasses.fields(cls)}
    out, pending, line_field = {}, [], {}
    lines = src.splitlines()
    for i, line in enumerate(lines):
        s = line.strip()
        head = s.split(":", 1)[0].strip()
        if head in names and ":" in s and not s.startswith("#"):
            line_field[i + 1] = head
            if pending:
                out[head] = " ".join(pending)
            pending = []
        elif s.startswith("#:"):
            pending.append(s[2:].strip())
        elif s:
            pending = []
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT and tok.start[0] in line_field and not tok.string.startswith("#:"):
            out[line_field[tok.start[0]]] = tok.string.lstrip("#").strip()
    return out


def _cell(text: str) -> str:
    """Text for a markdown table cell: ``|`` and, outside code spans, ``<`` ``>`` escaped."""
    parts = str(text).replace("|", "/").split("`")
    for i in range(0, len(parts), 2):
        parts[i] = parts[i].replace("<", "&lt;").replace(">", "&gt;")
    return "`".join(parts)


def _first_line(doc: str | None) -> str:
    text = inspect.cleandoc(doc or "")
    para = text.split("\n\n")[0].replace("\n", " ").strip()
    return para


def config_tables() -> list:
    """``[(table or "", dataclass, [fields])]``: the top-level keys first, then each table, as
    :class:`nmpcgen.config.Config` declares them."""
    from .config import Config

    top, tables = [], []
    for f in dataclasses.fields(Config):
        if f.name == "source" or not f.init:
            continue
        factory = f.default_factory if f.default_factory is not dataclasses.MISSING else None
        if factory is not None and dataclasses.is_dataclass(factory):
            tables.append((f.name, factory, list(dataclasses.fields(factory))))
        else:
            top.append(f)
    return [("", Config, top), *tables]


def _default(table: str, f) -> str:
    from .config import MODELS

    if f.default is not dataclasses.MISSING:
        value = f.default
    elif f.default_factory is not dataclasses.MISSING:
        value = f.default_factory()
    else:
        return "required"
    if value is None:
        per_model = []
        for name, spec in MODELS.items():
            v = getattr(spec, f.name, None)
            if table == "residual" and f.name in ("inputs", "outputs"):
                v = spec.residual[0 if f.name == "inputs" else 1]
            if v is not None:
                per_model.append(f"{name}: `{_toml(v)}`")
        if table == "ocp" and f.name == "Q_terminal":
            return "zeros"
        return "the model's: " + "; ".join(per_model) if per_model else "none (off)"
    return f"`{_toml(value)}`"


def _toml(v) -> str:
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return repr(v)


def _type(f) -> str:
    t = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    return t.replace("tuple", "list").replace(" | None", "").replace("str", "string").replace("float", "number")


def config_reference() -> str:
    """The config reference as markdown: one table per TOML table, one row per key."""
    from .config import MODELS

    out = []
    for table, cls, fields in config_tables():
        comments = field_comments(cls)
        title = f"[{table}]" if table else "Top level"
        out.append(f"### `{title}`\n" if table else f"### {title}\n")
        doc = _first_line(cls.__doc__) if table else ""
        if doc and not doc.startswith(cls.__name__ + "("):
            out.append(_cell(doc) + "\n")
        out.append("| key | type | default | description |")
        out.append("|---|---|---|---|")
        for f in fields:
            key = f"{table}.{f.name}" if table else f.name
            desc = FIELD_DOCS.get(key) or comments.get(f.name) or "(no description)"
            if key == "model":
                desc += ": " + "; ".join(f"`{m}`: {spec.doc}" for m, spec in MODELS.items())
            out.append(f"| `{f.name}` | {_type(f)} | {_default(table, f)} | {_cell(desc)} |")
        out.append("")
    from .config import FEATURE_BLOCKS, OUTPUT_BLOCKS

    out += [
        "### Residual blocks\n",
        "The blocks `residual.inputs` and `residual.outputs` name, their sizes and the models that offer "
        "them (a block the model lacks is a `ConfigError`).\n",
        "| block | kind | size | models |",
        "|---|---|---|---|",
    ]
    for kind, blocks, attr in (("input", FEATURE_BLOCKS, "features"), ("output", OUTPUT_BLOCKS, "outputs")):
        for b, n in blocks.items():
            models = ", ".join(m for m, spec in MODELS.items() if b in getattr(spec, attr))
            out.append(f"| `{b}` | {kind} | {n} | {models or '-'} |")
    out.append("")
    return "\n".join(out)


def c_api_reference(name: str = "quad") -> str:
    """The exported C functions and status codes of a solver called ``name`` as markdown, from the
    same lists the header ``<name>_nmpc.h`` is rendered from (:mod:`nmpcgen.codegen`)."""
    from .artefact import STATUSES
    from .codegen import prototypes

    out = ["### Functions\n", "| function | what it does |", "|---|---|"]
    for doc, proto in prototypes(name):
        out.append(f"| `{proto}` | {_cell(doc)} |")
    out += [
        "",
        "### Status codes\n",
        f"Every `int` function returns one of these (`{name.upper()}_<STATUS>` macros); "
        f"`{name}_nmpc_status_string` names them.\n",
        "| macro | value | meaning |",
        "|---|---|---|",
    ]
    for st, val, doc in STATUSES:
        out.append(f"| `{name.upper()}_{st}` | {val} | {_cell(doc)} |")
    return "\n".join(out) + "\n"


def cli_reference() -> str:
    """Every command's usage and options as markdown, from the CLI's parser."""
    import argparse
    from .cli import make_parser

    p = make_parser()
    out = []
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    helps = {a.dest: a.help for a in sub._choices_actions}
    for name, sp in sub.choices.items():
        out.append(f"### `nmpcgen {name}`\n")
        out.append(f"{_cell(helps.get(name, ''))}\n")
        out.append("```\n" + sp.format_usage().strip() + "\n```\n")
        out.append("| option | help |")
        out.append("|---|---|")
        for act in sp._actions:
            if isinstance(act, argparse._HelpAction):
                continue
            opt = ", ".join(act.option_strings) or act.dest
            if act.option_strings and act.nargs != 0:
                opt += f" {act.metavar or act.dest.upper()}"
            out.append(f"| `{opt}` | {_cell(act.help or '')} |")
        out.append("")
    return "\n".join(out)


#: Markers of the documentation pages and the generators that replace them.
MARKERS = {
    "<!-- nmpcgen:config-reference -->": config_reference,
    "<!-- nmpcgen:cli-reference -->": cli_reference,
    "<!-- nmpcgen:c-api-reference -->": c_api_reference,
}


def expand(markdown: str) -> str:
    """``markdown`` with every marker of :data:`MARKERS` replaced by its generated text."""
    for marker, gen in MARKERS.items():
        if marker in markdown:
            markdown = markdown.replace(marker, gen())
    return markdown


if __name__ == "__main__":  # pragma: no cover
    what = sys.argv[1] if len(sys.argv) > 1 else "config"
    print({"config": config_reference, "cli": cli_reference, "c-api": c_api_reference}[what]())
