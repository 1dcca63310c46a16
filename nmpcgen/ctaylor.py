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

import numpy as np

from .errors import ModelError
from .layout import SlotLayout
from .templating import render_template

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


def _pad(n: int, q: int) -> int:
    return -(-n // q) * q


#: The padding quantum of a thin layer's columns: one 16-byte register (SSE, NEON), 4 floats or 2 doubles.
THIN_BYTES = 16
#: Rows per register block of a thin layer's product at one 16-byte register of columns (fewer as it widens:
#: the block's accumulators stay at eight 16-byte registers).
THIN_ROWS = 8


def _narrow(n_out: int, pq: int, n_in: int) -> bool:
    """A layer this narrow (the output layer, typically) with inputs this wide gets the dot-product kernel:
    every row's outputs as sums along the inputs in ``pq`` partial sums each, ended by one reduction per
    output and row.  Below four vectors of inputs the reduction costs more than the thin product's padding
    (:func:`_thin`); from there on it is the faster of the two (interleaved prepare + feedback on the circle of
    ``bench scaling``, float, direct C calls: c-taylor 3-128-128-3, dot products 40.9 against thin 41.8 µs;
    c-taylor 3-64-64-64-3, 50.9 against 51.2 µs)."""
    return 2 * n_out <= pq and n_in >= 4 * pq


def _thin(n_out: int, size: int) -> bool:
    """A layer whose outputs pad to at most half a 64-byte vector in 16-byte registers (the output layer,
    typically; unless :func:`_narrow`) gets a product of its own: its columns padded to 16 bytes, not to a
    whole vector, and :data:`THIN_ROWS` rows per register block.  Through the whole-vector blocks most of its
    products would be zeros (13 of every 16 for 3 float outputs).  Same sums in the same order as the
    whole-vector blocks: the same bits.  Measured as in :func:`_narrow`: c-exact 3-16-16-3 9.98 against
    9.57 µs (float), 24.8 against 24.1 µs (double, against the dot products); c-exact 3-32-32-32-3 48.9
    against 47.7 µs (against the dot products)."""
    return _pad(n_out, THIN_BYTES // size) * size <= VECTOR_BYTES // 2


def precision(model) -> str:
    """The C type the MLP's C computes in: ``float`` for a float32 model, ``double`` for float64."""
    import torch
    from .residual import model_dtype

    return "float" if model_dtype(model, "c-taylor model") == torch.float32 else "double"


def render(name: str, model, layout: SlotLayout, N: int) -> tuple[str, str, int]:
    """(header, source, work size in elements of ``<name>_mlp_real``) of ``<name>_mlp``, rendered from
    ``templates/mlp.h.j2`` and ``templates/mlp.c.j2``."""
    ctx = plan(name, model, layout, N)
    return render_template("mlp.h.j2", **ctx), render_template("mlp.c.j2", **ctx), ctx["work"]


def plan(name: str, model, layout: SlotLayout, N: int) -> dict:
    """The template context of ``<name>_mlp``: the network's layers as numbers (weights as C literals of the
    model's precision), the buffer geometry and the sequence of steps of the forward pass."""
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
    P = name.upper()
    lits = lambda values: [r.lit(v) for v in np.asarray(values, dtype=float).ravel()]  # noqa: E731

    # weights: transposed (input-major) and padded with zero columns to whole vectors; a narrow layer as it is
    weights = []
    for li, (_, W, b) in enumerate(affines):
        no, ni = W.shape
        pw = _pad(no, PQ)
        bp = np.zeros(pw)
        bp[:no] = b
        narrow = li > 0 and _narrow(no, PQ, ni)
        thin = li > 0 and not narrow and _thin(no, r.size)
        tw = _pad(no, THIN_BYTES // r.size) if thin else pw  # the columns of W^T
        if not narrow:
            Wt = np.zeros((ni, tw))
            Wt[:, :no] = W.T
        weights.append(
            dict(
                li=li,
                ni=ni,
                no=no,
                pw=pw,
                tw=tw,
                thin=thin,
                tr=THIN_ROWS * (THIN_BYTES // r.size) // tw if thin else 0,
                narrow=narrow,
                full=ni - ni % PQ,
                W=lits(W if narrow else Wt),
                B=lits(bp),
            )
        )

    def prm(kind: str, params: dict) -> dict:
        if kind == "elu":
            return {"alpha": r.lit(params.get("alpha", 1.0))}
        if kind == "softplus":
            return {"beta": r.lit(params.get("beta", 1.0)), "threshold": r.lit(params.get("threshold", 20.0))}
        return {}

    # the forward pass: the first affine map (fused into the first activation, or alone), then layer by layer
    ops = layers[1:]
    width = layers[0][1].shape[0]
    steps: list[dict] = []
    if ops and ops[0][0] != "affine":
        steps.append(dict(kind="head", act=ops[0][0], prm=prm(ops[0][0], ops[0][1]), width=width))
        ops = ops[1:]
    else:
        steps.append(dict(kind="first", width=width))
    steps[0]["pw"] = _pad(width, PQ)
    pending, li = None, 1  # the bias not yet added to the value rows
    for l in ops:
        if l[0] == "affine":
            w = weights[li]
            steps.append(
                dict(kind="affine", li=li, ni=w["ni"], no=w["no"], pw=w["pw"], narrow=w["narrow"], thin=w["thin"])
            )
            pending, width = f"B{li}", w["no"]
            li += 1
        else:
            steps.append(dict(kind="act", act=l[0], prm=prm(l[0], l[1]), bias=pending, width=width))
            pending = None
    vl = 32 // r.size  # lanes of a 32-byte vector
    # the whole-vector (register-blocked) product is used
    wide = any(w["li"] > 0 and not (w["narrow"] or w["thin"]) for w in weights)
    tanh = None
    if r.ctype == "float" and any(l[0] in ("tanh", "sigmoid", "silu") for l in layers):
        tanh = dict(P=[r.lit(c) for c in TANH_P], Q=[r.lit(c) for c in TANH_Q], clamp=r.lit(TANH_CLAMP))
    return dict(
        p=name,
        P=P,
        t=r.ctype,
        # the file's macro names
        REAL=f"{P}_MLP_REAL",
        PQ=f"{P}_MLP_PQ",
        MR=f"{P}_MLP_MR",
        NB=f"{P}_MLP_NB",
        FMA=f"{P}_MLP_FMA",
        PACK=f"{P}_MLP_PACK",
        isfx="ps" if r.ctype == "float" else "pd",  # the x86 vector intrinsics' suffix and vector types'
        vsfx="" if r.ctype == "float" else "d",
        nsfx="f32" if r.ctype == "float" else "f64",  # the NEON intrinsics' suffix and vector type
        ntype="float32x4_t" if r.ctype == "float" else "float64x2_t",
        tl=THIN_BYTES // r.size,  # lanes of a 16-byte vector
        vl=vl,
        # a tanh activation with a whole 32-byte vector of width: its loop has the explicit-vector part (x86 AVX)
        vtanh=r.ctype == "float" and any(st.get("act") == "tanh" and st["width"] >= vl for st in steps),
        fast_fma=r.fast_fma,
        fma=r.fn("fma"),
        exp=r.fn("exp"),
        log1p=r.fn("log1p"),
        fast=r.ctype == "float",  # tanh, sigmoid and SiLU through the rational tanh
        one=r.lit(1.0),
        half=r.lit(0.5),
        two=r.lit(2.0),
        zero=r.lit(0.0),
        N=N,
        nin=nin,
        nout=nout,
        order=order,
        pairs=pairs,
        ndir=ndir,
        rows=rows,
        pq=PQ,
        stride=stride,
        work=2 * rows * stride + PQ,  # two buffers, and room to align them to 64 bytes
        affines=weights,
        wide=wide,
        tanh=tanh,
        steps=steps,
        bias=pending,
        nslot=layout.nslot,
        off_zbar=layout.off_zbar,
        off_gbar=layout.off_gbar,
        off_J=layout.off_J,
        off_H=layout.off_H,
    )
