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


class _Graph:
    """The instruction list of an SX function with its C names: input and output arrays, the dense
    (column-major) position of every input and output nonzero, the structural zeros of the outputs,
    the inputs read and the number of work registers."""

    def __init__(self, f: ca.Function):
        if not f.is_a("SXFunction"):
            raise BuildError(f"emit_function: {f.name()} is not an SX function")
        self.f = f
        self.in_names = [f"in_{f.name_in(i)}" for i in range(f.n_in())]
        self.out_names = [f"out_{f.name_out(i)}" for i in range(f.n_out())]
        self.in_pos = [self._positions(f.sparsity_in(i)) for i in range(f.n_in())]
        self.out_pos = [self._positions(f.sparsity_out(i)) for i in range(f.n_out())]
        self.code = []  # (op, inputs, outputs, constant)
        used, nreg = set(), 0
        for k in range(f.n_instructions()):
            op, i_, o_ = f.instruction_id(k), f.instruction_input(k), f.instruction_output(k)
            if op == ca.OP_INPUT:
                used.add(i_[0])
            if op != ca.OP_OUTPUT:
                nreg = max(nreg, o_[0] + 1)
            if op not in (ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST) and op not in _OPS:
                raise BuildError(f"emit_function: CasADi operation {op} in {f.name()} has no C translation")
            self.code.append((op, i_, o_, f.instruction_constant(k) if op == ca.OP_CONST else None))
        self.nreg = nreg
        self.unused = [self.in_names[i] for i in range(f.n_in()) if i not in used]
        self.zeros = []  # (output array, dense index)
        for i in range(f.n_out()):
            nz = set(self.out_pos[i])
            self.zeros += [(self.out_names[i], j) for j in range(f.sparsity_out(i).numel()) if j not in nz]

    @staticmethod
    def _positions(sp: ca.Sparsity) -> list[int]:
        r, c = sp.get_triplet()
        return [rr + cc * sp.size1() for rr, cc in zip(r, c)]


def emit_function(f: ca.Function, c_name: str, doc: str = "") -> tuple[str, str]:
    """Return (prototype, definition) of a C function computing the SX function ``f``
    (``templates/casadi_function.c.j2``; the statements, one per instruction of CasADi's graph, are printed here).

    The C function takes one ``const double *`` per input (dense, column-major) and one
    ``double *`` per output (dense, column-major; structural zeros are written too)."""
    g = _Graph(f)
    proto = prototype(f, c_name)
    body: list[str] = []
    for op, i_, o_, const in g.code:
        if op == ca.OP_INPUT:
            body.append(f"w{o_[0]} = {g.in_names[i_[0]]}[{g.in_pos[i_[0]][i_[1]]}];")
        elif op == ca.OP_OUTPUT:
            body.append(f"{g.out_names[o_[0]]}[{g.out_pos[o_[0]][o_[1]]}] = w{i_[0]};")
        elif op == ca.OP_CONST:
            body.append(f"w{o_[0]} = {_c_const(const)};")
        else:
            a = f"w{i_[0]}" if len(i_) > 0 else ""
            b = f"w{i_[1]}" if len(i_) > 1 else ""
            body.append(f"w{o_[0]} = {_OPS[op][1](a, b)};")
    definition = render_template(
        "casadi_function.c.j2",
        doc=doc,
        prototype=proto,
        registers=[f"w{r}" for r in range(g.nreg)],
        unused=g.unused,
        zeros=g.zeros,
        statements=body,
    )
    return proto + ";", definition


#: The operations a vector of doubles computes lane by lane with IEEE rounding of its own (GNU C's
#: vector extension: +, -, *, / and negation are the scalar operations per lane, so both lanes get
#: the scalar function's bits); every other operation (the libm calls, comparisons, selections) is
#: printed per lane from the scalar translation.
_LANE_OPS = {
    ca.OP_ASSIGN: "{a}",
    ca.OP_ADD: "{a} + {b}",
    ca.OP_SUB: "{a} - {b}",
    ca.OP_MUL: "{a} * {b}",
    ca.OP_DIV: "{a} / {b}",
    ca.OP_NEG: "-{a}",
    ca.OP_TWICE: "{a} + {a}",  # 2 a exactly, as the scalar 2.0 * a
    ca.OP_SQ: "{a} * {a}",
}


def emit_lanes(f: ca.Function, c_name: str, scalar: str, in_stride: list[int], out_stride: list[int], doc: str = ""):
    """Return (prototype, definition) of ``c_name``: the SX function ``f`` (whose scalar C is ``scalar``,
    :func:`emit_function`) at two points at once, in two lanes of a vector of doubles, for two nodes of the
    horizon whose arrays lie ``in_stride[i]`` / ``out_stride[i]`` doubles apart (node k's pointers are the
    arguments, as for ``scalar``; node k + 1's are each at its stride).  Each lane computes the scalar
    function's operations in its order with the same rounding, so the numbers are ``scalar``'s bit for bit;
    measured on the quadrotor's RK4 step and Jacobians (3439 operations): 0.61x the time of two scalar calls
    (gcc 12, 128-bit vectors).  The vector type is GNU C's (gcc, clang); other compilers get the two scalar
    calls."""
    g = _Graph(f)
    proto = prototype(f, c_name)
    t = f"{c_name}_v2"
    body: list[str] = []
    for op, i_, o_, const in g.code:
        if op == ca.OP_INPUT:
            arr, pos, st = g.in_names[i_[0]], g.in_pos[i_[0]][i_[1]], in_stride[i_[0]]
            body.append(f"w{o_[0]} = ({t}){{{arr}[{pos}], {arr}[{pos + st}]}};")
        elif op == ca.OP_OUTPUT:
            arr, pos, st = g.out_names[o_[0]], g.out_pos[o_[0]][o_[1]], out_stride[o_[0]]
            body.append(f"{arr}[{pos}] = w{i_[0]}[0];")
            body.append(f"{arr}[{pos + st}] = w{i_[0]}[1];")
        elif op == ca.OP_CONST:
            c = _c_const(const)
            body.append(f"w{o_[0]} = ({t}){{{c}, {c}}};")
        elif op in _LANE_OPS:
            a = f"w{i_[0]}" if len(i_) > 0 else ""
            b = f"w{i_[1]}" if len(i_) > 1 else ""
            body.append(f"w{o_[0]} = {_LANE_OPS[op].format(a=a, b=b)};")
        else:
            fn = _OPS[op][1]
            per = [fn(f"w{i_[0]}[{ln}]" if i_ else "", f"w{i_[1]}[{ln}]" if len(i_) > 1 else "") for ln in (0, 1)]
            body.append(f"w{o_[0]} = ({t}){{{per[0]}, {per[1]}}};")
    zeros = list(g.zeros)
    zeros += [(arr, j + out_stride[g.out_names.index(arr)]) for arr, j in g.zeros]
    args = [g.in_names, g.out_names]
    second = [f"{n} + {st}" for n, st in zip(args[0] + args[1], list(in_stride) + list(out_stride))]
    definition = render_template(
        "casadi_lanes.c.j2",
        doc=doc,
        prototype=proto,
        vtype=t,
        registers=[f"w{r}" for r in range(g.nreg)],
        unused=g.unused,
        zeros=sorted(zeros),
        statements=body,
        scalar=scalar,
        first=", ".join(args[0] + args[1]),
        second=", ".join(second),
    )
    return proto + ";", definition
