"""``--backend c-taylor``: the Taylor slots of an MLP residual computed in the generated C.

For a feed-forward network (nmpcgen.nets.ResidualMLP, or an nn.Sequential of Linear layers and
tanh, sigmoid, ReLU, ELU, softplus or SiLU) nmpcgen writes ``<name>_mlp.c``: the weights as
``static const double`` arrays and one function that, for every node, propagates the value, the
n_in first-order directions and (order 2) the n_in (n_in + 1) / 2 second-order directions through
the layers in one forward pass (forward mode: n_in is small), and writes the slots in the layout of
:class:`nmpcgen.layout.SlotLayout`.  Once per node, not per RK4 stage, and no torch at run time.
Consecutive affine maps (the input/output normalisation next to the first/last Linear) are merged.
"""
from __future__ import annotations

import functools
import itertools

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


def _fmt(v: float) -> str:
    return repr(float(v))


def _array(name: str, values) -> str:
    vals = [_fmt(v) for v in np.asarray(values, dtype=float).ravel()]
    rows = [", ".join(vals[i:i + 6]) for i in range(0, len(vals), 6)]
    return f"static const double {name}[{len(vals)}] = {{\n    " + ",\n    ".join(rows) + "\n};\n"


def _act_code(kind: str, params: dict, order: int) -> str:
    """C statements computing y (value), d1 (derivative) and d2 (second derivative) from a."""
    if kind == "tanh":
        s = "y = tanh(a); d1 = 1.0 - y * y; d2 = -2.0 * y * d1;"
    elif kind == "sigmoid":
        s = "y = 1.0 / (1.0 + exp(-a)); d1 = y * (1.0 - y); d2 = d1 * (1.0 - 2.0 * y);"
    elif kind == "relu":
        s = "y = a > 0.0 ? a : 0.0; d1 = a > 0.0 ? 1.0 : 0.0; d2 = 0.0;"
    elif kind == "elu":
        al = _fmt(params.get("alpha", 1.0))
        s = (f"if (a > 0.0) {{ y = a; d1 = 1.0; d2 = 0.0; }} else {{ const double e = exp(a); "
             f"y = {al} * (e - 1.0); d1 = {al} * e; d2 = d1; }}")
    elif kind == "softplus":
        be, th = _fmt(params.get("beta", 1.0)), _fmt(params.get("threshold", 20.0))
        s = (f"if ({be} * a > {th}) {{ y = a; d1 = 1.0; d2 = 0.0; }} else {{ const double sg = 1.0 / (1.0 + "
             f"exp(-{be} * a)); y = log1p(exp({be} * a)) / {be}; d1 = sg; d2 = {be} * sg * (1.0 - sg); }}")
    elif kind == "silu":
        s = ("{ const double sg = 1.0 / (1.0 + exp(-a)); y = a * sg; d1 = sg * (1.0 + a * (1.0 - sg)); "
             "d2 = sg * (1.0 - sg) * (2.0 + a * (1.0 - 2.0 * sg)); }")
    else:  # pragma: no cover
        raise ModelError(f"c-taylor backend: unsupported activation {kind}")
    if order < 2:
        s += " (void)d2;"
    return s


def render(name: str, model, layout: SlotLayout, N: int) -> tuple[str, str, int]:
    """(header, source, work size in doubles) of ``<name>_mlp``."""
    layers = mlp_layers(model)
    nin, nout, order = layout.n_in, layout.n_out, layout.order
    widths = [nin] + [l[1].shape[0] for l in layers if l[0] == "affine"]
    first = next(l for l in layers if l[0] == "affine")
    last_out = [l for l in layers if l[0] == "affine"][-1][1].shape[0]
    if first[1].shape[1] != nin or last_out != nout:
        raise ModelError(f"c-taylor backend: the network maps {first[1].shape[1]} -> {last_out}, "
                         f"expected n_in={nin} -> n_out={nout}")
    npair = nin * (nin + 1) // 2 if order == 2 else 0
    maxw = max(widths)
    ndir = 1 + nin + npair  # value, tangents, second-order directions per unit
    work = 2 * maxw * ndir
    P = name.upper()
    src = [f"/* {name}_mlp.c - Taylor slots of the MLP residual of solver \"{name}\", computed in C\n"
           f" * (nmpcgen c-taylor backend): value, Jacobian{' and Hessians' if order == 2 else ''} in one forward pass"
           f" per node. */\n", f'#include "{name}_mlp.h"\n\n#include <math.h>\n#include <string.h>\n\n']
    li = 0
    for l in layers:
        if l[0] == "affine":
            src.append(_array(f"W{li}", l[1]))
            src.append(_array(f"B{li}", l[2]))
            li += 1
    pairs = [(j, l) for j in range(nin) for l in range(j, nin)] if order == 2 else []
    body = []
    body.append(f"void {name}_mlp_slots(const double *z, double *slots, double *work)\n{{\n")
    body.append(f"    /* unit i of a layer holds [value, d/dz_0..d/dz_{nin - 1}{', second-order pairs' if npair else ''}]"
                f" at cur[i * {ndir} ...] */\n")
    body.append("    int k, i, j, c;\n")
    body.append(f"    for (k = 0; k < {P}_MLP_N; ++k) {{\n")
    body.append(f"        double *cur = work, *nxt = work + {maxw * ndir}, *tmp;\n")
    body.append(f"        const double *zk = z + k * {nin};\n")
    body.append(f"        double *sk = slots + k * {layout.nslot};\n")
    body.append(f"        int width = {nin};\n")
    body.append(f"        memset(cur, 0, sizeof(double) * {nin * ndir});\n")
    body.append(f"        for (i = 0; i < {nin}; ++i) {{\n            cur[i * {ndir}] = zk[i];\n"
                f"            cur[i * {ndir} + 1 + i] = 1.0;\n        }}\n")
    li = 0
    for l in layers:
        if l[0] == "affine":
            W = l[1]
            no, ni = W.shape
            body.append(f"        /* affine {ni} -> {no} */\n")
            body.append(f"        for (i = 0; i < {no}; ++i) {{\n")
            body.append(f"            double *o = nxt + i * {ndir};\n            const double *w = W{li} + i * {ni};\n")
            body.append(f"            for (c = 0; c < {ndir}; ++c)\n                o[c] = 0.0;\n")
            body.append(f"            o[0] = B{li}[i];\n")
            body.append(f"            for (j = 0; j < {ni}; ++j) {{\n                const double wij = w[j];\n"
                        f"                const double *h = cur + j * {ndir};\n"
                        f"                for (c = 0; c < {ndir}; ++c)\n                    o[c] += wij * h[c];\n"
                        f"            }}\n        }}\n")
            body.append(f"        width = {no};\n        tmp = cur;\n        cur = nxt;\n        nxt = tmp;\n")
            li += 1
        else:
            body.append(f"        /* {l[0]} */\n        for (i = 0; i < width; ++i) {{\n")
            body.append(f"            double *h = cur + i * {ndir};\n            const double a = h[0];\n"
                        f"            double y, d1, d2;\n            {_act_code(l[0], l[1], order)}\n")
            if order == 2:
                for p, (j, m) in enumerate(pairs):
                    body.append(f"            h[{1 + nin + p}] = d1 * h[{1 + nin + p}] + d2 * h[{1 + j}] * h[{1 + m}];\n")
            body.append(f"            for (c = 1; c <= {nin}; ++c)\n                h[c] *= d1;\n")
            body.append("            h[0] = y;\n        }\n")
    body.append("        (void)width;\n        (void)nxt;\n")
    body.append(f"        for (i = 0; i < {nin}; ++i)\n            sk[{layout.off_zbar} + i] = zk[i];\n")
    body.append(f"        for (i = 0; i < {nout}; ++i) {{\n            const double *h = cur + i * {ndir};\n"
                f"            sk[{layout.off_gbar} + i] = h[0];\n"
                f"            for (j = 0; j < {nin}; ++j)\n                sk[{layout.off_J} + i + {nout} * j] = h[1 + j];\n")
    if order == 2:
        for p, (j, m) in enumerate(pairs):
            body.append(f"            sk[{layout.off_H} + i * {nin * nin} + {j} + {nin} * {m}] = h[{1 + nin + p}];\n")
            if j != m:
                body.append(f"            sk[{layout.off_H} + i * {nin * nin} + {m} + {nin} * {j}] = h[{1 + nin + p}];\n")
    body.append("        }\n    }\n}\n")
    src.append("\n")
    src.extend(body)
    head = (f"/* {name}_mlp.h - MLP residual slots in C (nmpcgen c-taylor backend). */\n"
            f"#ifndef {P}_MLP_H\n#define {P}_MLP_H\n\n#define {P}_MLP_N {N}\n#define {P}_MLP_WORK {work}\n\n"
            f"/* slots (N x {layout.nslot}) of the Taylor model at z (N x {nin}); work: {P}_MLP_WORK doubles */\n"
            f"void {name}_mlp_slots(const double *z, double *slots, double *work);\n\n#endif\n")
    return head, "".join(src), work
