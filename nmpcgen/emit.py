"""Emit C99 source for a CasADi SX function from its expression graph.

CasADi's own code generator emits code that warns under ``-Wextra`` (unused parameters), uses a
``long long`` integer type and a work-array calling convention.  The per-stage functions of the
solver are small, fixed-size SX graphs, so nmpcgen walks CasADi's instruction list itself and
writes one straight-line C function per graph: scalar locals for the work registers, dense
column-major outputs, no heap, no globals, ``-std=c99 -Wall -Wextra -Werror -pedantic`` clean.
The graph (and its common-subexpression elimination) is CasADi's; only the printing is ours.
"""

from __future__ import annotations

import math

import casadi as ca

from .errors import BuildError
from .templating import render_template


def _c_const(v: float) -> str:
    if math.isnan(v):
        return "NAN"
    if math.isinf(v):
        return "INFINITY" if v > 0 else "(-INFINITY)"
    s = repr(float(v))
    if "e" not in s and "." not in s:  # pragma: no cover - repr of a float always has one
        s += ".0"
    return f"({s})" if s.startswith("-") else s


def _unary(fmt):
    return lambda a, b: fmt.format(a=a)


def _binary(fmt):
    return lambda a, b: fmt.format(a=a, b=b)


def _op_table():
    t = {}

    def add(name, fn):
        code = getattr(ca, "OP_" + name, None)
        if code is not None:
            t[code] = (name, fn)

    add("ASSIGN", _unary("{a}"))
    add("ADD", _binary("{a} + {b}"))
    add("SUB", _binary("{a} - {b}"))
    add("MUL", _binary("{a} * {b}"))
    add("DIV", _binary("{a} / {b}"))
    add("NEG", _unary("-{a}"))
    add("TWICE", _unary("2.0 * {a}"))
    add("SQ", _unary("{a} * {a}"))
    add("INV", _unary("1.0 / {a}"))
    add("SQRT", _unary("sqrt({a})"))
    add("EXP", _unary("exp({a})"))
    add("LOG", _unary("log({a})"))
    add("EXPM1", _unary("expm1({a})"))
    add("LOG1P", _unary("log1p({a})"))
    add("POW", _binary("pow({a}, {b})"))
    add("CONSTPOW", _binary("pow({a}, {b})"))
    add("SIN", _unary("sin({a})"))
    add("COS", _unary("cos({a})"))
    add("TAN", _unary("tan({a})"))
    add("ASIN", _unary("asin({a})"))
    add("ACOS", _unary("acos({a})"))
    add("ATAN", _unary("atan({a})"))
    add("ATAN2", _binary("atan2({a}, {b})"))
    add("SINH", _unary("sinh({a})"))
    add("COSH", _unary("cosh({a})"))
    add("TANH", _unary("tanh({a})"))
    add("ASINH", _unary("asinh({a})"))
    add("ACOSH", _unary("acosh({a})"))
    add("ATANH", _unary("atanh({a})"))
    add("ERF", _unary("erf({a})"))
    add("FABS", _unary("fabs({a})"))
    add("FLOOR", _unary("floor({a})"))
    add("CEIL", _unary("ceil({a})"))
    add("FMOD", _binary("fmod({a}, {b})"))
    add("FMIN", _binary("fmin({a}, {b})"))
    add("FMAX", _binary("fmax({a}, {b})"))
    add("HYPOT", _binary("hypot({a}, {b})"))
    add("COPYSIGN", _binary("copysign({a}, {b})"))
    add("SIGN", _unary("(({a}) > 0.0 ? 1.0 : (({a}) < 0.0 ? -1.0 : ({a})))"))
    add("LT", _binary("(double)({a} < {b})"))
    add("LE", _binary("(double)({a} <= {b})"))
    add("EQ", _binary("(double)({a} == {b})"))
    add("NE", _binary("(double)({a} != {b})"))
    add("NOT", _unary("(double)(!({a} != 0.0))"))
    add("AND", _binary("(double)(({a} != 0.0) && ({b} != 0.0))"))
    add("OR", _binary("(double)(({a} != 0.0) || ({b} != 0.0))"))
    add("IF_ELSE_ZERO", _binary("(({a} != 0.0) ? ({b}) : 0.0)"))
    return t


_OPS = _op_table()


def prototype(f: ca.Function, c_name: str) -> str:
    """The C prototype (without ``;``) of :func:`emit_function`'s function for ``f``: ``const double *``
    ``in_<name>`` per input, ``double *out_<name>`` per output, all ``restrict``."""
    ins = [f"const double *restrict in_{f.name_in(i)}" for i in range(f.n_in())]
    outs = [f"double *restrict out_{f.name_out(i)}" for i in range(f.n_out())]
    return f"void {c_name}({', '.join(ins + outs)})"


def emit_function(f: ca.Function, c_name: str, doc: str = "") -> tuple[str, str]:
    """Return (prototype, definition) of a C function computing the SX function ``f``
    (``templates/casadi_function.c.j2``; the statements, one per instruction of CasADi's graph, are printed here).

    The C function takes one ``const double *`` per input (dense, column-major) and one
    ``double *`` per output (dense, column-major; structural zeros are written too)."""
    if not f.is_a("SXFunction"):
        raise BuildError(f"emit_function: {f.name()} is not an SX function")
    proto = prototype(f, c_name)
    in_names = [f"in_{f.name_in(i)}" for i in range(f.n_in())]
    out_names = [f"out_{f.name_out(i)}" for i in range(f.n_out())]
    # dense positions of each input/output nonzero
    in_pos = []
    for i in range(f.n_in()):
        sp = f.sparsity_in(i)
        r, c = sp.get_triplet()
        in_pos.append([rr + cc * sp.size1() for rr, cc in zip(r, c)])
    out_pos, out_size = [], []
    for i in range(f.n_out()):
        sp = f.sparsity_out(i)
        r, c = sp.get_triplet()
        out_pos.append([rr + cc * sp.size1() for rr, cc in zip(r, c)])
        out_size.append(sp.numel())
    body: list[str] = []
    used_in = set()
    nreg = 0
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        i_ = f.instruction_input(k)
        o_ = f.instruction_output(k)
        if op == ca.OP_INPUT:
            nreg = max(nreg, o_[0] + 1)
            used_in.add(i_[0])
            body.append(f"w{o_[0]} = {in_names[i_[0]]}[{in_pos[i_[0]][i_[1]]}];")
        elif op == ca.OP_OUTPUT:
            body.append(f"{out_names[o_[0]]}[{out_pos[o_[0]][o_[1]]}] = w{i_[0]};")
        elif op == ca.OP_CONST:
            nreg = max(nreg, o_[0] + 1)
            body.append(f"w{o_[0]} = {_c_const(f.instruction_constant(k))};")
        elif op in _OPS:
            nreg = max(nreg, o_[0] + 1)
            name, fn = _OPS[op]
            a = f"w{i_[0]}" if len(i_) > 0 else ""
            b = f"w{i_[1]}" if len(i_) > 1 else ""
            body.append(f"w{o_[0]} = {fn(a, b)};")
        else:
            raise BuildError(f"emit_function: CasADi operation {op} in {f.name()} has no C translation")
    zeros = []
    for i in range(f.n_out()):
        nz = set(out_pos[i])
        for j in range(out_size[i]):
            if j not in nz:
                zeros.append((out_names[i], j))
    definition = render_template(
        "casadi_function.c.j2",
        doc=doc,
        prototype=proto,
        registers=[f"w{r}" for r in range(nreg)],
        unused=[in_names[i] for i in range(f.n_in()) if i not in used_in],
        zeros=zeros,
        statements=body,
    )
    return proto + ";", definition
