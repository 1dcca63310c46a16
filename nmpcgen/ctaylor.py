"""``--backend c-taylor``: the Taylor slots of an MLP residual computed in the generated C.

For a feed-forward network (nmpcgen.nets.ResidualMLP, or an nn.Sequential of Linear layers and
tanh, sigmoid, ReLU, ELU, softplus or SiLU) nmpcgen writes ``<name>_mlp.c``: the weights as
``static const`` arrays in the model's precision (float for a float32 model, double for float64)
and one function that propagates, for all N nodes at once, the value, the n_in first-order
directions and (order 2) the n_in (n_in + 1) / 2 second-order directions through the layers
(forward mode: n_in is small), and writes the slots in the layout of
:class:`nmpcgen.layout.SlotLayout`.  Once per node, not per RK4 stage, and no torch at run time.
Consecutive affine maps (the input/output normalisation next to the first/last Linear) are merged.

The work is arranged for the machine, not per node: the N * (1 + n_in (+ pairs)) rows of all nodes'
directions go through every weight matrix as one matrix product, register-blocked (MR rows by NB
columns of accumulators, chosen per instruction set by the preprocessor: AVX-512, AVX, NEON, or
plain C), so gcc's vectoriser turns it into broadcast + FMA loops near the core's peak.  Widths are
padded to whole 64-byte vectors (zero weights).  The elementwise activations run over whole rows
(vectorised too); in float, tanh, sigmoid and SiLU use :data:`TANH_P` / :data:`TANH_Q`, a rational
approximation of tanh with no branch and no libm call, since a scalar libm call per unit would cost
as much as the products.  Double precision keeps libm's functions.
"""

from __future__ import annotations

import functools
import itertools
import re

import numpy as np

from .errors import ModelError
from .layout import SlotLayout

ACTIVATIONS = ("tanh", "sigmoid", "relu", "elu", "softplus", "silu")


def mlp_layers(model) -> list[tuple]:
    """[("affine", W, b) | (activation, params)] with consecutive affine maps merged, float64."""
    from .residual import _AFFINE_KINDS, _affine, _chain, _compose

    ops = _chain(model)
    layers: list[tuple] = []
    for affine, group in itertools.groupby(ops, key=lambda op: op.kind in _AFFINE_KINDS):
        if affine:
            W, b = functools.reduce(_compose, map(_affine, group))
            layers.append(("affine", W.numpy().copy(), b.numpy().copy()))
        else:
            for op in group:
                if op.kind not in ACTIVATIONS:  # pragma: no cover - _chain rejects others
                    raise ModelError(f"c-taylor backend: unsupported layer {op.kind}")
                layers.append((op.kind, dict(op.params)))
    if not layers or layers[0][0] != "affine":
        layers.insert(0, ("affine", np.eye(_in_size(layers)), np.zeros(_in_size(layers))))
    return layers


def _in_size(layers) -> int:
    for l in layers:
        if l[0] == "affine":
            return l[1].shape[1]
    raise ModelError("c-taylor backend: the network has no Linear layer")


#: tanh(x) ~ x P(x^2) / Q(x^2) on [-TANH_CLAMP, TANH_CLAMP], its result clamped to [-1, 1] (float only).
#: Coefficients (float32-exact) fitted by nmpcgen: weighted least squares on 4000 Chebyshev points of
#: (0, 9] against tanh's relative error, reweighted (Lawson) towards the minimax fit: 6.1e-8 relative
#: in exact arithmetic; evaluated in float32, at most 6.2 ulp (mean 0.8 ulp) from tanh on [-11, 11], which
#: tests/test_backends.py checks in the generated C.  tanh(9) = 1 - 3.0e-8 rounds to 1.0f.
TANH_P = (
    0.9999999403953552,
    0.12919235229492188,
    0.0029207682237029076,
    9.267476343666203e-06,
    -1.278059968967682e-08,
    1.8255641789921562e-11,
)
TANH_Q = (1.0, 0.4625251889228821, 0.023763196542859077, 0.0002281010674778372)
TANH_CLAMP = 9.0

#: Padding quantum: every row is a whole number of 64-byte vectors.
VECTOR_BYTES = 64


class _Real:
    """How one precision is written in C."""

    def __init__(self, ctype: str):
        self.ctype = ctype
        self.size = 4 if ctype == "float" else 8
        self.suffix = "f" if ctype == "float" else ""
        self.fn = (lambda f: f + "f") if ctype == "float" else (lambda f: f)
        self.fast_fma = "FP_FAST_FMAF" if ctype == "float" else "FP_FAST_FMA"

    def lit(self, v: float) -> str:
        s = repr(float(np.float32(v)) if self.ctype == "float" else float(v))
        if self.ctype == "float":
            if "." not in s and "e" not in s and "inf" not in s and "nan" not in s:
                s += ".0"
            s += "f"
        return s

    def array(self, name: str, values) -> str:
        vals = [self.lit(v) for v in np.asarray(values, dtype=float).ravel()]
        rows = [", ".join(vals[i : i + 6]) for i in range(0, len(vals), 6)]
        return f"static const {self.ctype} {name}[{len(vals)}] = {{\n    " + ",\n    ".join(rows) + "\n};\n"


def _act_code(kind: str, params: dict, order: int, r: _Real, p: str) -> str:
    """C statements computing y (value), d1 (derivative) and d2 (second derivative) from a."""
    L, fn = r.lit, r.fn
    one, half, two, zero = L(1.0), L(0.5), L(2.0), L(0.0)
    exp, log1p = fn("exp"), fn("log1p")
    fast = r.ctype == "float"
    if kind == "tanh":
        t = f"{p}_mlp_tanh(a)" if fast else "tanh(a)"
        s = f"y = {t}; d1 = {one} - y * y; d2 = -{two} * y * d1;"
    elif kind == "sigmoid":
        y = f"{half} + {half} * {p}_mlp_tanh({half} * a)" if fast else f"{one} / ({one} + exp(-a))"
        s = f"y = {y}; d1 = y * ({one} - y); d2 = d1 * ({one} - {two} * y);"
    elif kind == "relu":
        s = f"y = a > {zero} ? a : {zero}; d1 = a > {zero} ? {one} : {zero}; d2 = {zero};"
    elif kind == "elu":
        al = L(params.get("alpha", 1.0))
        s = (
            f"if (a > {zero}) {{ y = a; d1 = {one}; d2 = {zero}; }} else {{ const {r.ctype} e = {exp}(a); "
            f"y = {al} * (e - {one}); d1 = {al} * e; d2 = d1; }}"
        )
    elif kind == "softplus":
        be, th = L(params.get("beta", 1.0)), L(params.get("threshold", 20.0))
        s = (
            f"if ({be} * a > {th}) {{ y = a; d1 = {one}; d2 = {zero}; }} else {{ const {r.ctype} sg = {one} / ({one} + "
            f"{exp}(-{be} * a)); y = {log1p}({exp}({be} * a)) / {be}; d1 = sg; d2 = {be} * sg * ({one} - sg); }}"
        )
    elif kind == "silu":
        sg = f"{half} + {half} * {p}_mlp_tanh({half} * a)" if fast else f"{one} / ({one} + exp(-a))"
        s = (
            f"{{ const {r.ctype} sg = {sg}; y = a * sg; d1 = sg * ({one} + a * ({one} - sg)); "
            f"d2 = sg * ({one} - sg) * ({two} + a * ({one} - {two} * sg)); }}"
        )
    else:  # pragma: no cover
        raise ModelError(f"c-taylor backend: unsupported activation {kind}")
    if order < 2:
        s += " (void)d2;"
    return s


def _pad(n: int, q: int) -> int:
    return -(-n // q) * q


def _block(R: str, B: str, indent: str, r: _Real) -> str:
    """One register block of the product: rows c0 .. c0+R, columns i0 .. i0+B (R, B compile-time)."""
    return (
        "\n".join(
            indent + ln
            for ln in [
                "{",
                f"    REAL acc[{R}][{B}];",
                "    int rr, ii, j;",
                f"    for (rr = 0; rr < {R}; ++rr)",
                f"        for (ii = 0; ii < {B}; ++ii)",
                f"            acc[rr][ii] = {r.lit(0.0)};",
                "    for (j = 0; j < n_in; ++j) {",
                "        const REAL *w = Wt + j * sw + i0;",
                f"        for (rr = 0; rr < {R}; ++rr) {{",
                "            const REAL h = X[(c0 + rr) * sx + j];",
                f"            for (ii = 0; ii < {B}; ++ii)",
                "                acc[rr][ii] = FMA(h, w[ii], acc[rr][ii]);",
                "        }",
                "    }",
                f"    for (rr = 0; rr < {R}; ++rr)",
                f"        for (ii = 0; ii < {B}; ++ii)",
                "            Y[(c0 + rr) * sy + i0 + ii] = acc[rr][ii];",
                "}",
            ]
        )
        + "\n"
    )


def _narrow(n_out: int, pq: int) -> bool:
    """A layer this narrow (the output layer, typically) gets a kernel of its own: padded to a whole vector and
    put through the register blocks, most of its products would be zeros."""
    return 2 * n_out <= pq


def _narrow_fn(name: str, li: int, no: int, ni: int, rows: int, stride: int, pq: int, r: _Real) -> str:
    """Y[c][o] = sum_j X[c][j] W[o][j]: along j in PQ partial sums per output, added in a fixed order."""
    full = ni - ni % pq
    lines = [
        f"/* affine {ni} -> {no}: for every row, {no} dot products in {pq} partial sums each */",
        f"static void {name}_mlp_narrow{li}(const REAL *restrict X, REAL *restrict Y)",
        "{",
        "    int c, o, j, l;",
        f"    for (c = 0; c < {rows}; ++c) {{",
        f"        const REAL *x = X + c * {stride};",
        f"        REAL acc[{no}][PQ];",
        f"        for (o = 0; o < {no}; ++o)",
        "            for (l = 0; l < PQ; ++l)",
        f"                acc[o][l] = {r.lit(0.0)};",
    ]
    if full:
        lines += [
            f"        for (j = 0; j < {full}; j += PQ)",
            f"            for (o = 0; o < {no}; ++o)",
            "                for (l = 0; l < PQ; ++l)",
            f"                    acc[o][l] = FMA(x[j + l], WN{li}[o * {ni} + j + l], acc[o][l]);",
        ]
    lines += [
        f"        for (o = 0; o < {no}; ++o) {{",
        f"            REAL s = {r.lit(0.0)};",
        "            for (l = 0; l < PQ; ++l)",
        "                s += acc[o][l];",
    ]
    if ni % pq:
        lines += [
            f"            for (j = {full}; j < {ni}; ++j)",
            f"                s = FMA(x[j], WN{li}[o * {ni} + j], s);",
        ]
    lines += [f"            Y[c * {stride} + o] = s;", "        }", "    }", "}", ""]
    return "\n".join(lines) + "\n"


def precision(model) -> str:
    """The C type the MLP's C computes in: ``float`` for a float32 model, ``double`` for float64."""
    import torch
    from .residual import model_dtype

    return "float" if model_dtype(model, "c-taylor model") == torch.float32 else "double"


def render(name: str, model, layout: SlotLayout, N: int) -> tuple[str, str, int]:
    """(header, source, work size in elements of ``<name>_mlp_real``) of ``<name>_mlp``."""
    r = _Real(precision(model))
    layers = mlp_layers(model)
    nin, nout, order = layout.n_in, layout.n_out, layout.order
    affines = [l for l in layers if l[0] == "affine"]
    if affines[0][1].shape[1] != nin or affines[-1][1].shape[0] != nout:
        raise ModelError(
            f"c-taylor backend: the network maps {affines[0][1].shape[1]} -> {affines[-1][1].shape[0]}, "
            f"expected n_in={nin} -> n_out={nout}"
        )
    npair = nin * (nin + 1) // 2 if order == 2 else 0
    pairs = [(j, l) for j in range(nin) for l in range(j, nin)] if order == 2 else []
    ndir = 1 + nin + npair  # rows per node: value, tangents, second-order directions
    rows = N * ndir
    PQ = VECTOR_BYTES // r.size  # padding quantum in elements
    stride = max(_pad(W.shape[0], PQ) for _, W, _ in affines)
    work = 2 * rows * stride + PQ  # two buffers, and room to align them to 64 bytes
    P, t = name.upper(), r.ctype
    L = r.lit
    order_txt = " and Hessians" if order == 2 else ""
    src = [
        f'/* {name}_mlp.c - Taylor slots of the MLP residual of solver "{name}", computed in C\n'
        f" * (nmpcgen c-taylor backend, {t}): value, Jacobian{order_txt} of all {N} nodes in one forward pass.\n"
        f" * Rows: node k's direction d at row k * {ndir} + d (d = 0 the value, 1..{nin} d/dz_j"
        f"{', then the second-order pairs' if npair else ''}), {stride} {t}s apart. */\n",
        f'#include "{name}_mlp.h"\n\n#include <math.h>\n#include <stdint.h>\n\n',
        "#if defined(__GNUC__) && !defined(__clang__) && defined(__AVX512F__)\n"
        "/* gcc keeps to 256-bit vectors on some AVX-512 targets unless told: the blocks below are sized for 512 */\n"
        '#pragma GCC target("prefer-vector-width=512")\n#endif\n\n',
        f"typedef {t} REAL;\n#define PQ {PQ} /* {t}s per 64-byte vector: rows are padded to whole vectors */\n",
        "/* register block of the products: MR rows by NB columns of accumulators */\n"
        "#if defined(__AVX512F__)\n#define MR 10\n#define NB (2 * PQ)\n"
        "#elif defined(__aarch64__) || defined(__ARM_NEON)\n#define MR 6\n#define NB PQ\n"
        "#elif defined(__AVX__)\n#define MR 6\n#define NB PQ\n"
        "#else\n#define MR 3\n#define NB PQ\n#endif\n",
        f"#if defined({r.fast_fma})\n#define FMA(x, y, z) {r.fn('fma')}(x, y, z)\n#else\n"
        "#define FMA(x, y, z) ((x) * (y) + (z))\n#endif\n\n",
    ]
    # weights: transposed (input-major) and padded with zero columns to whole vectors
    li = 0
    for l in layers:
        if l[0] == "affine":
            W, b = l[1], l[2]
            no, ni = W.shape
            pw = _pad(no, PQ)
            bp = np.zeros(pw)
            bp[:no] = b
            if li > 0 and _narrow(no, PQ):
                src.append(f"/* affine {ni} -> {no}: W ({no} x {ni}, row-major), bias ({pw}) */\n")
                src.append(r.array(f"WN{li}", W))
            else:
                Wt = np.zeros((ni, pw))
                Wt[:, :no] = W.T
                src.append(f"/* affine {ni} -> {no}: W^T ({ni} x {pw}, padded), bias ({pw}) */\n")
                src.append(r.array(f"WT{li}", Wt))
            src.append(r.array(f"B{li}", bp))
            li += 1
    if r.ctype == "float" and any(l[0] in ("tanh", "sigmoid", "silu") for l in layers):
        pc = [L(c) for c in TANH_P]
        qc = [L(c) for c in TANH_Q]
        horner = lambda cs: (
            "(" * (len(cs) - 2) + f"{cs[-1]} * s + {cs[-2]}" + "".join(f") * s + {c}" for c in reversed(cs[:-2]))
        )
        src.append(
            f"\n/* tanh as a rational function (nmpcgen.ctaylor.TANH_P / TANH_Q): at most 7 ulp from tanh,\n"
            f" * no branch and no libm call, so that the activation loops vectorise */\n"
            f"static {t} {name}_mlp_tanh({t} x)\n{{\n"
            f"    const {t} c = x > {L(TANH_CLAMP)} ? {L(TANH_CLAMP)} : (x < -{L(TANH_CLAMP)} ? -{L(TANH_CLAMP)} : x);\n"
            f"    const {t} s = c * c;\n"
            f"    const {t} y = c * ({horner(pc)}) / ({horner(qc)});\n"
            f"    return y > {L(1.0)} ? {L(1.0)} : (y < -{L(1.0)} ? -{L(1.0)} : y);\n}}\n"
        )
    body = [
        f"void {name}_mlp_slots(const double *z, double *slots, {name}_mlp_real *work)\n{{\n",
        "    int k, i;\n",
        "    REAL *cur = work + (PQ - (int)(((uintptr_t)work / sizeof(REAL)) % PQ)) % PQ;\n",
    ]
    if any(l[0] == "affine" for l in layers[1:]):  # a second buffer for the affine layers after the first
        body.append(f"    REAL *nxt = cur + {rows * stride}, *tmp;\n")

    def act_loop(kind, params, bias: str | None, width: int, head: bool) -> list[str]:
        """The activation over node k's rows (or, for the head, the first affine map fused in)."""
        out = [f"    for (k = 0; k < {N}; ++k) {{\n", f"        REAL *h = cur + k * {ndir * stride};\n"]
        if head:
            out.append(f"        const double *zk = z + k * {nin};\n")
            zs = "".join(f"        const REAL z{j} = (REAL)zk[{j}];\n" for j in range(nin))
            out.append(zs)
        out.append(f"        for (i = 0; i < {width}; ++i) {{\n")
        pw = _pad(width, PQ)
        if head:
            a = "B0[i]" + "".join(f" + WT0[{j * pw} + i] * z{j}" for j in range(nin))
            out.append(f"            const REAL a = {a};\n")
        else:
            out.append(f"            const REAL a = h[i]{f' + {bias}[i]' if bias else ''};\n")
        out.append(f"            REAL y, d1, d2;\n            {_act_code(kind, params, order, r, name)}\n")
        tan = (lambda j: f"WT0[{j * pw} + i]") if head else (lambda j: f"h[{(1 + j) * stride} + i]")
        for pi, (j, m) in enumerate(pairs):
            s_old = L(0.0) if head else f"h[{(1 + nin + pi) * stride} + i]"
            out.append(f"            h[{(1 + nin + pi) * stride} + i] = d1 * {s_old} + d2 * {tan(j)} * {tan(m)};\n")
        for j in range(nin):
            out.append(f"            h[{(1 + j) * stride} + i] = d1 * {tan(j)};\n")
        out.append("            h[i] = y;\n        }\n    }\n")
        return out

    ops = layers[1:]
    width = layers[0][1].shape[0]
    pending = None  # the bias not yet added to the value rows
    if ops and ops[0][0] != "affine":
        body.append(f"    /* affine {nin} -> {width} and {ops[0][0]}: the tangents start as the columns of W */\n")
        body += act_loop(ops[0][0], ops[0][1], None, width, head=True)
        ops = ops[1:]
    else:
        # the network is one affine map: its rows, written as the value and constant tangents
        pw = _pad(width, PQ)
        body.append(
            f"    /* one affine map {nin} -> {width} */\n    for (k = 0; k < {N}; ++k) {{\n"
            f"        REAL *h = cur + k * {ndir * stride};\n        const double *zk = z + k * {nin};\n"
            f"        for (i = 0; i < {width}; ++i) {{\n"
            f"            h[i] = B0[i]"
            + "".join(f" + WT0[{j * pw} + i] * (REAL)zk[{j}]" for j in range(nin))
            + ";\n"
            + "".join(f"            h[{(1 + j) * stride} + i] = WT0[{j * pw} + i];\n" for j in range(nin))
            + "".join(f"            h[{(1 + nin + pi) * stride} + i] = {L(0.0)};\n" for pi in range(npair))
            + "        }\n    }\n"
        )
    li = 1
    wide, narrow = False, []  # the register-blocked product is used; the narrow layers' kernels
    for l in ops:
        if l[0] == "affine":
            W = l[1]
            no, ni = W.shape
            if _narrow(no, PQ):
                call = f"{name}_mlp_narrow{li}(cur, nxt);"
                narrow.append(_narrow_fn(name, li, no, ni, rows, stride, PQ, r))
            else:
                call = f"{name}_mlp_product(cur, {stride}, WT{li}, {_pad(no, PQ)}, {ni}, nxt, {stride});"
                wide = True
            body.append(f"    /* affine {ni} -> {no} */\n    {call}\n    tmp = cur;\n    cur = nxt;\n    nxt = tmp;\n")
            pending, width = f"B{li}", no
            li += 1
        else:
            body.append(f"    /* {l[0]} */\n")
            body += act_loop(l[0], l[1], pending, width, head=False)
            pending = None
    # the slots, node by node, in double
    bias = f" + {pending}[i]" if pending else ""
    body.append(
        f"    for (k = 0; k < {N}; ++k) {{\n        const REAL *h = cur + k * {ndir * stride};\n"
        f"        const double *zk = z + k * {nin};\n        double *sk = slots + k * {layout.nslot};\n"
        f"        for (i = 0; i < {nin}; ++i)\n            sk[{layout.off_zbar} + i] = zk[i];\n"
        f"        for (i = 0; i < {nout}; ++i) {{\n"
        f"            sk[{layout.off_gbar} + i] = (double)(h[i]{bias});\n"
    )
    for j in range(nin):
        body.append(f"            sk[{layout.off_J} + i + {nout * j}] = (double)h[{(1 + j) * stride} + i];\n")
    for pi, (j, m) in enumerate(pairs):
        body.append(
            f"            sk[{layout.off_H} + i * {nin * nin} + {j + nin * m}] = (double)h[{(1 + nin + pi) * stride} + i];\n"
        )
        if j != m:
            body.append(
                f"            sk[{layout.off_H} + i * {nin * nin} + {m + nin * j}] = (double)h[{(1 + nin + pi) * stride} + i];\n"
            )
    body.append("        }\n    }\n}\n")
    src.extend(narrow)
    if wide:
        # the product of `rows` rows by W^T: every full MR x NB block, then the column and row remainders
        product: list[str] = []
        product.append(
            f"\n/* Y[c][0..sw) = sum_j X[c][j] WT[j][0..sw) for c < {rows} (sw a multiple of PQ) */\n"
            f"static void {name}_mlp_product(const REAL *restrict X, int sx, const REAL *restrict Wt, int sw, "
            "int n_in, REAL *restrict Y, int sy)\n{\n    int c0 = 0, i0;\n"
        )
        product.append(f"    for (; c0 + MR <= {rows}; c0 += MR) {{\n        for (i0 = 0; i0 + NB <= sw; i0 += NB)\n")
        product.append(_block("MR", "NB", "            ", r))
        product.append("#if NB > PQ\n        for (; i0 < sw; i0 += PQ)\n")
        product.append(_block("MR", "PQ", "            ", r))
        product.append("#endif\n    }\n")
        # the remainder rows, one at a time (in the preprocessor: a loop that never runs draws gcc's warnings)
        product.append(
            f"#if {rows} % MR != 0\n    for (; c0 < {rows}; ++c0) {{\n        for (i0 = 0; i0 < sw; i0 += PQ)\n"
        )
        product.append(_block("1", "PQ", "            ", r))
        product.append("    }\n#endif\n}\n\n")
        src.extend(product)
    src.extend(body)
    text = re.sub(r"\b(MR|NB|PQ|REAL|FMA)\b", lambda m: f"{P}_MLP_{m.group(1)}", "".join(src))
    head = (
        f"/* {name}_mlp.h - MLP residual slots in C (nmpcgen c-taylor backend). */\n"
        f"#ifndef {P}_MLP_H\n#define {P}_MLP_H\n\n#define {P}_MLP_N {N}\n#define {P}_MLP_WORK {work}\n\n"
        f"typedef {t} {name}_mlp_real; /* the model's precision */\n\n"
        f"/* slots (N x {layout.nslot}) of the Taylor model at z (N x {nin}); work: {P}_MLP_WORK elements */\n"
        f"void {name}_mlp_slots(const double *z, double *slots, {name}_mlp_real *work);\n\n#endif\n"
    )
    return head, text, work
