"""The torch side of the residual: loading and checking TorchScript models, batched Taylor linearisation into
parameter slots, and translation into CasADi (docs/design.md, "The residual").

At run time the solver replaces the network ``y = g(z)`` at node ``k`` by its Taylor model around ``zbar_k``.
:func:`make_linearizer` builds a TorchScript module that computes the slots of all N nodes in one batched pass
and packs them as :class:`nmpcgen.layout.SlotLayout` defines; :class:`Linearizer` calls it from numpy, writing
into the solver's slot buffer in place.  Two formulations exist:

``"chain"``
    For a :class:`~nmpcgen.nets.ResidualMLP` or an ``nn.Sequential`` of ``Linear`` layers and the activations
    in :data:`nmpcgen.nets.ACTIVATIONS`: Taylor propagation through the layers without an autograd graph.
    In forward mode the value, the n_in first-order directions and (order 2) the n_in (n_in + 1) / 2
    second-order directions of all nodes are stacked into one matrix, so each layer costs one matrix
    product, and the activations update it in place; in reverse mode (order 1, chosen where n_out < n_in
    saves enough work) the values go forward and the n_out cotangents of all nodes backward.  The
    normalisation is folded into the first and last affine layer.  The module needs no grad mode and is
    fastest under ``torch.inference_mode()`` (in C++ ``c10::InferenceMode``).
``"autograd"``
    For any other TorchScript model: the batch is replicated n_out times (order 1) or n_out * n_in times
    (order 2) and one-hot cotangents are back-propagated with ``torch.autograd.grad`` (a double backward
    for the Hessians).  It needs autograd: do not call it under ``torch.no_grad`` or, in C++, under a
    ``NoGradGuard`` or ``InferenceMode``.

Both treat the rows of a batch as independent (no batch statistics in the model) and snapshot the model's
weights when the linearizer is made.
"""

import contextlib
import copy
import functools
import itertools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final, List, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .errors import ModelError
from . import nets
from .layout import SlotLayout

#: Batch size of the probe in :func:`load_model`.
PROBE_BATCH = 7

_SUPPORTED_DTYPES = (torch.float32, torch.float64)


# ----------------------------------------------------------------------------------------------------------------
# loading and checking


def load_model(path, n_in: int, n_out: int) -> torch.jit.ScriptModule:
    """Load a residual model from a TorchScript file and check it against the expected sizes.

    The file is read with ``torch.jit.load`` only, onto the CPU: TorchScript is a restricted program format,
    whereas ``torch.load`` unpickles and can run arbitrary Python code, so state dicts and eager models saved
    with ``torch.save`` are refused.  The model is switched to eval mode and probed with a random and a zero
    batch of :data:`PROBE_BATCH` rows in its own dtype (float32 or float64, read from its parameters and
    buffers); the call must succeed and return finite floating-point values of shape (B, n_out).

    Raises :class:`ModelError` naming the file for any problem found.
    """
    path = Path(path)
    if not path.exists():
        raise ModelError(f"model file {path} not found")
    if not path.is_file():
        raise ModelError(f"model file {path} is not a regular file")
    try:
        model = torch.jit.load(str(path), map_location="cpu")
    except Exception as err:  # torch raises RuntimeError / ValueError with reader messages
        raise ModelError(
            f"model file {path} is not a TorchScript file: expected a module saved with "
            f"torch.jit.save (a torch.save'd state dict or eager model cannot be loaded safely); "
            f"torch.jit.load said: {_last_line(err)}"
        ) from err
    model.eval()
    dtype = model_dtype(model, f"model file {path}")
    _probe(model, f"model file {path}", n_in, n_out, dtype)
    return model


def model_dtype(model: nn.Module, what: str = "model") -> torch.dtype:
    """The floating-point dtype of ``model``'s parameters and buffers: float32 or float64 (float32 for a model
    without tensors).  Integer buffers beside floating-point ones (e.g. counters) are ignored.  Raises
    :class:`ModelError` for other dtypes or a mix."""
    dtypes = {t.dtype for t in itertools.chain(model.parameters(), model.buffers())}
    floating = {d for d in dtypes if d.is_floating_point or d.is_complex}
    if not floating:
        if dtypes:
            raise ModelError(
                f"{what} has tensors of dtype {_names(dtypes)}; a residual model must be float32 or float64"
            )
        return torch.float32
    if len(floating) > 1:
        raise ModelError(f"{what} mixes dtypes {_names(floating)}; convert it to one of float32, float64")
    (dtype,) = floating
    if dtype not in _SUPPORTED_DTYPES:
        raise ModelError(f"{what} has dtype {_names([dtype])}; supported are float32 and float64")
    return dtype


def model_device(model: nn.Module) -> torch.device:
    """The device of ``model``'s first parameter or buffer (CPU for a model without tensors)."""
    for t in itertools.chain(model.parameters(), model.buffers()):
        return t.device
    return torch.device("cpu")


def _probe(
    model,
    what: str,
    n_in: int,
    n_out: int,
    dtype: torch.dtype,
    device: torch.device = torch.device("cpu"),
    rows: int = PROBE_BATCH,
) -> None:
    gen = torch.Generator().manual_seed(0)
    batches = {
        "random": torch.randn(rows, n_in, generator=gen, dtype=dtype).to(device),
        "zero": torch.zeros(rows, n_in, dtype=dtype, device=device),
    }
    expected = (rows, n_out)
    for kind, z in batches.items():
        try:
            with torch.no_grad():
                y = model(z)
        except Exception as err:
            hint = _input_size_hint(model, n_in)
            raise ModelError(
                f"{what}: expected input size n_in={n_in}, the model fails on a {kind} "
                f"({rows}, {n_in}) {_names([dtype])} batch{hint}: {_last_line(err)}"
            ) from err
        if not isinstance(y, Tensor):
            raise ModelError(f"{what}: expected output of shape {expected}, got {type(y).__name__}")
        if tuple(y.shape) != expected:
            raise ModelError(
                f"{what}: expected output of shape {expected}, got {tuple(y.shape)} for input shape ({rows}, {n_in})"
            )
        if not y.is_floating_point():
            raise ModelError(f"{what}: output dtype {_names([y.dtype])} is not floating point")
        if not bool(torch.isfinite(y).all()):
            raise ModelError(
                f"{what}: the model returns non-finite values (NaN or Inf) on a {kind} ({rows}, {n_in}) batch"
            )


def probe_batches(model, what: str, n_in: int, n_out: int, rows) -> None:
    """:func:`load_model`'s probe at every batch size in ``rows`` (those the runtime and the C++ runner
    will use: N nodes at once, one row for the runner's plant)."""
    dtype, device = model_dtype(model, what), model_device(model)
    for r in sorted(set(int(r) for r in rows)):
        _probe(model, what, n_in, n_out, dtype, device, rows=r)


def probe_linearizer(module, what: str, rows) -> None:
    """Call a linearizer module from :func:`make_linearizer` through :class:`Linearizer` (the runtime's
    own path: inference mode for a chain, grad mode for autograd) on a random and a zero float64 batch
    of every size in ``rows``; it must return finite slots of shape (rows, nslot).  Raises
    :class:`ModelError` naming ``what`` and the batch."""
    lin = Linearizer(module)
    n_in, nslot = lin.layout.n_in, lin.nslot
    gen = np.random.default_rng(0)
    for r in sorted(set(int(r) for r in rows)):
        for kind, z in (("random", gen.standard_normal((r, n_in))), ("zero", np.zeros((r, n_in)))):
            try:
                slots = lin(z)
            except Exception as err:
                raise ModelError(
                    f"{what}: the model fails inside the linearizer on a {kind} ({r}, {n_in}) batch, "
                    f"a batch size the solver uses: {_last_line(err)}"
                ) from err
            if not isinstance(slots, np.ndarray) or slots.shape != (r, nslot):
                raise ModelError(
                    f"{what}: the linearizer returns shape {getattr(slots, 'shape', None)} on a {kind} "
                    f"({r}, {n_in}) batch; expected {(r, nslot)}"
                )
            if not np.all(np.isfinite(slots)):
                raise ModelError(
                    f"{what}: the model's Taylor slots are not finite (NaN or Inf) on a {kind} "
                    f"({r}, {n_in}) batch, a batch size the solver uses"
                )


def _input_size_hint(model, n_in: int) -> str:
    """' (its first weight matrix takes m inputs)' when that differs from n_in, else ''."""
    for p in model.parameters():
        if p.dim() == 2:
            return f" (its first weight matrix takes {p.shape[1]} inputs)" if p.shape[1] != n_in else ""
    return ""


def _last_line(err: BaseException) -> str:
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    return lines[-1] if lines else type(err).__name__


def _names(dtypes) -> str:
    return ", ".join(sorted(str(d).replace("torch.", "") for d in dtypes))


# ----------------------------------------------------------------------------------------------------------------
# the layer chain of a feed-forward model (shared by to_casadi and the chain linearizer)

#: torch.nn class (module path) -> op kind.
_LAYER_KINDS = {
    "torch.nn.modules.linear.Linear": "linear",
    "torch.nn.modules.linear.Identity": "identity",
    "torch.nn.modules.activation.Tanh": "tanh",
    "torch.nn.modules.activation.ReLU": "relu",
    "torch.nn.modules.activation.Sigmoid": "sigmoid",
    "torch.nn.modules.activation.ELU": "elu",
    "torch.nn.modules.activation.Softplus": "softplus",
    "torch.nn.modules.activation.SiLU": "silu",
}
_SEQUENTIAL = "torch.nn.modules.container.Sequential"
_RESIDUAL_MLP = f"{nets.ResidualMLP.__module__}.{nets.ResidualMLP.__qualname__}"
SUPPORTED_LAYERS = (
    "Linear, Identity, Tanh, ReLU, Sigmoid, ELU, Softplus, SiLU, inside (nested) nn.Sequential, "
    "or a nmpcgen.nets.ResidualMLP"
)


_AFFINE_KINDS = ("linear", "normalise", "denormalise")


@dataclass(frozen=True)
class _Op:
    """One step of a feed-forward chain.  ``kind`` is "linear" (tensors W, b), "normalise" ((z - mean) / std,
    tensors mean, std), "denormalise" (mean + std * y), or an activation name with its ``params``; tensors are
    float64 CPU copies."""

    kind: str
    tensors: tuple = ()
    params: dict = field(default_factory=dict)


def _class_path(module: nn.Module) -> str:
    """'torch.nn.modules.linear.Linear' for eager and scripted (also reloaded) modules alike."""
    if isinstance(module, torch.jit.ScriptModule):
        qualified = module._c._type().qualified_name()
        parts = [p for p in qualified.split(".") if not p.startswith("___torch_mangle")]
        return ".".join(parts[1:] if parts[0] == "__torch__" else parts)
    return f"{type(module).__module__}.{type(module).__qualname__}"


def _f64(t: Tensor) -> Tensor:
    return t.detach().to(device="cpu", dtype=torch.float64).clone()


def _chain(model: nn.Module) -> list[_Op]:
    """The model as a list of ops, or :class:`ModelError` naming the first layer that is not supported."""
    kind = _class_path(model)
    if kind == _RESIDUAL_MLP:
        return (
            [_Op("normalise", (_f64(model.x_mean), _f64(model.x_std)))]
            + _sequential_chain(model.net, "net")
            + [_Op("denormalise", (_f64(model.y_mean), _f64(model.y_std)))]
        )
    if kind == _SEQUENTIAL:
        return _sequential_chain(model, "")
    raise ModelError(f"cannot translate a model of type {kind}; supported are {SUPPORTED_LAYERS}")


def _sequential_chain(seq: nn.Module, prefix: str) -> list[_Op]:
    ops: list[_Op] = []
    # _modules, not named_children(): that skips a module instance used twice, e.g. one shared activation
    for child_name, child in seq._modules.items():
        name = f"{prefix}.{child_name}" if prefix else child_name
        path = _class_path(child)
        if path == _SEQUENTIAL:
            ops += _sequential_chain(child, name)
            continue
        kind = _LAYER_KINDS.get(path)
        if kind is None:
            raise ModelError(f"cannot translate layer '{name}' of type {path}; supported are {SUPPORTED_LAYERS}")
        if kind == "linear":
            W = _f64(child.weight)
            b = _f64(child.bias) if child.bias is not None else torch.zeros(W.shape[0], dtype=torch.float64)
            ops.append(_Op("linear", (W, b)))
        elif kind == "elu":
            ops.append(_Op(kind, params={"alpha": float(child.alpha)}))
        elif kind == "softplus":
            ops.append(_Op(kind, params={"beta": float(child.beta), "threshold": float(child.threshold)}))
        elif kind != "identity":
            ops.append(_Op(kind))
    return ops


def _affine(op: _Op) -> tuple[Tensor, Tensor]:
    """(W, b) of an affine op, in float64."""
    if op.kind == "linear":
        return op.tensors
    mean, std = op.tensors
    if op.kind == "normalise":
        return torch.diag(1.0 / std), -mean / std
    return torch.diag(std), mean.clone()


def _chain_sizes(ops: list[_Op]) -> tuple[int | None, int | None]:
    """(input size, output size) that the chain's affine ops fix, None where no op fixes them."""
    weights = [_affine(op)[0] for op in ops if op.kind in _AFFINE_KINDS]
    return (weights[0].shape[1], weights[-1].shape[0]) if weights else (None, None)


# ----------------------------------------------------------------------------------------------------------------
# TorchScript building blocks of the chain linearizer
#
# Forward mode ("forward"): the Taylor rows of all nodes, the values a (N rows), the first derivatives
# T_j = da/dz_j (n_in blocks of N rows) and for order 2 the second derivatives S_(jl) = d2a/dz_j dz_l, j <= l
# (n_pair blocks of N rows), are stacked block by block, values first, into ONE matrix X (rows * N, w), so each
# affine layer is one matrix product.  Its bias goes to the value block only, and the activations update the
# blocks in place through the views V (1, N, w), T (n_in, N, w), S (n_pair, N, w) of X, V broadcast over the
# leading dimension (contiguous operands: faster elementwise kernels than a node-major order).  Up to the first
# activation the derivative rows are the same for every node (the first weight matrix), which the first layer
# uses.  Where the layers have equal widths, two work buffers serve them all in turn, so their block views are
# made once per call.  The slots equal those of the earlier formulation (one product per block) bit for bit.
#
# Reverse mode ("reverse", order 1): the values go forward alone (N rows), then the n_out cotangents of all
# nodes go backward as one (n_out * N, w) matrix: N (1 + n_out) rows through each weight instead of
# N (1 + n_in), at the price of more small ops and of reading every weight twice (see _chain_mode).  It keeps
# each weight in both layouts (twice the memory of forward mode), the product X W^T being slower with a
# transposed view for few rows.
#
# Every op in a call is a TorchScript instruction with a fixed cost of about 0.3-1 µs (more in grad mode), so
# the code keeps their number low: in-place and out= kernels, few views, no cat per layer.


class _TaylorActivation(nn.Module):
    """Elementwise s = f(h): T' = f'(h) T and S'_(jl) = f'(h) S_(jl) + f''(h) T_j T_l.

    Subclasses define ``value(h) = f(h)``, ``scale(g, h, s) = g * f'(h)`` and ``scale_out`` (the same into
    ``out``; torch's fused backward kernels, one op instead of three, matching autograd's derivative conventions,
    e.g. relu'(0) = 0) and ``curvature(h, s) = f''(h)``, where ``s = f(h)``.  The generic updates below keep h
    until the end; tanh, sigmoid and ReLU, whose f' (and f'') follow from s alone, overwrite the value in place
    first.  ``curved`` (a constant every subclass declares, TorchScript does not inherit it): f'' is not
    identically zero, so the second-order update needs the products T_j T_l."""

    curved: Final[bool] = True

    def value(self, h: Tensor) -> Tensor:
        raise NotImplementedError

    def scale(self, g: Tensor, h: Tensor, s: Tensor) -> Tensor:
        raise NotImplementedError

    def scale_out(self, g: Tensor, h: Tensor, s: Tensor, out: Tensor) -> None:
        raise NotImplementedError

    def curvature(self, h: Tensor, s: Tensor) -> Tensor:
        raise NotImplementedError

    def forward1(self, V: Tensor, G: Tensor, T: Tensor) -> None:
        """V <- f(V), T <- f'(V) G (G is T itself or a broadcast constant)."""
        s = self.value(V)
        self.scale_out(G, V, s, T)
        V.copy_(s)

    def forward2(self, V: Tensor, G: Tensor, T: Tensor, TT: Tensor, GS: Tensor, S: Tensor) -> None:
        """As forward1, and S <- f'(V) GS + f''(V) TT, where TT holds the products G_j G_l."""
        s = self.value(V)
        self.scale_out(GS, V, s, S)
        S.addcmul_(self.curvature(V, s), TT)
        self.scale_out(G, V, s, T)
        V.copy_(s)

    def reverse_value(self, h: Tensor) -> Tuple[Tensor, Tensor]:
        """(f(h), what reverse_scale needs: f(h) or h); h may be overwritten."""
        return self.value(h), h

    def reverse_scale(self, g: Tensor, keep: Tensor) -> Tensor:
        return self.scale(g, keep, keep)

    def reverse_scale_out(self, g: Tensor, keep: Tensor, out: Tensor) -> None:
        self.scale_out(g, keep, keep, out)


class _TaylorTanh(_TaylorActivation):
    curved: Final[bool] = True

    def value(self, h: Tensor) -> Tensor:
        return torch.tanh(h)

    def scale(self, g: Tensor, h: Tensor, s: Tensor) -> Tensor:
        return torch.ops.aten.tanh_backward(g, s)  # g (1 - s^2)

    def scale_out(self, g: Tensor, h: Tensor, s: Tensor, out: Tensor) -> None:
        torch.ops.aten.tanh_backward(g, s, grad_input=out)

    def forward1(self, V: Tensor, G: Tensor, T: Tensor) -> None:
        V.tanh_()
        torch.ops.aten.tanh_backward(G, V, grad_input=T)

    def forward2(self, V: Tensor, G: Tensor, T: Tensor, TT: Tensor, GS: Tensor, S: Tensor) -> None:
        # f'' = -2 s f', so f' S + f'' TT = f' (S - 2 s TT): fewer kernels than the generic form
        V.tanh_()
        torch.addcmul(GS, V, TT, value=-2.0, out=S)
        torch.ops.aten.tanh_backward(S, V, grad_input=S)
        torch.ops.aten.tanh_backward(G, V, grad_input=T)

    def reverse_value(self, h: Tensor) -> Tuple[Tensor, Tensor]:
        s = h.tanh_()
        return s, s


class _TaylorSigmoid(_TaylorActivation):
    curved: Final[bool] = True

    def value(self, h: Tensor) -> Tensor:
        return torch.sigmoid(h)

    def scale(self, g: Tensor, h: Tensor, s: Tensor) -> Tensor:
        return torch.ops.aten.sigmoid_backward(g, s)  # g s (1 - s)

    def scale_out(self, g: Tensor, h: Tensor, s: Tensor, out: Tensor) -> None:
        torch.ops.aten.sigmoid_backward(g, s, grad_input=out)

    def forward1(self, V: Tensor, G: Tensor, T: Tensor) -> None:
        V.sigmoid_()
        torch.ops.aten.sigmoid_backward(G, V, grad_input=T)

    def forward2(self, V: Tensor, G: Tensor, T: Tensor, TT: Tensor, GS: Tensor, S: Tensor) -> None:
        # f'' = (1 - 2 s) f', so f' S + f'' TT = f' (S + (1 - 2 s) TT)
        V.sigmoid_()
        torch.addcmul(GS, 1.0 - 2.0 * V, TT, out=S)
        torch.ops.aten.sigmoid_backward(S, V, grad_input=S)
        torch.ops.aten.sigmoid_backward(G, V, grad_input=T)

    def reverse_value(self, h: Tensor) -> Tuple[Tensor, Tensor]:
        s = h.sigmoid_()
        return s, s


class _TaylorReLU(_TaylorActivation):
    # f'(h) = [h > 0] = [relu(h) > 0]: the mask can be read from the output
    curved: Final[bool] = False

    def value(self, h: Tensor) -> Tensor:
        return torch.relu(h)

    def scale(self, g: Tensor, h: Tensor, s: Tensor) -> Tensor:
        return torch.ops.aten.threshold_backward(g, s, 0.0)  # g where h > 0, else 0

    def scale_out(self, g: Tensor, h: Tensor, s: Tensor, out: Tensor) -> None:
        torch.ops.aten.threshold_backward(g, s, 0.0, grad_input=out)

    def forward1(self, V: Tensor, G: Tensor, T: Tensor) -> None:
        V.relu_()
        torch.ops.aten.threshold_backward(G, V, 0.0, grad_input=T)

    def forward2(self, V: Tensor, G: Tensor, T: Tensor, TT: Tensor, GS: Tensor, S: Tensor) -> None:
        V.relu_()  # no curvature term
        torch.ops.aten.threshold_backward(GS, V, 0.0, grad_input=S)
        torch.ops.aten.threshold_backward(G, V, 0.0, grad_input=T)

    def reverse_value(self, h: Tensor) -> Tuple[Tensor, Tensor]:
        s = h.relu_()
        return s, s


class _TaylorELU(_TaylorActivation):
    curved: Final[bool] = True
    alpha: Final[float]

    def __init__(self, alpha: float):
        super().__init__()
        self.alpha = alpha

    def value(self, h: Tensor) -> Tensor:
        return F.elu(h, self.alpha)

    def scale(self, g: Tensor, h: Tensor, s: Tensor) -> Tensor:
        return torch.ops.aten.elu_backward(g, self.alpha, 1.0, 1.0, False, h)

    def scale_out(self, g: Tensor, h: Tensor, s: Tensor, out: Tensor) -> None:
        torch.ops.aten.elu_backward(g, self.alpha, 1.0, 1.0, False, h, grad_input=out)

    def curvature(self, h: Tensor, s: Tensor) -> Tensor:
        return torch.where(h > 0, torch.zeros_like(h), self.alpha * torch.exp(h))


class _TaylorSoftplus(_TaylorActivation):
    # torch's Softplus is the identity where beta * h > threshold: there f' = 1 and f'' = 0
    curved: Final[bool] = True
    beta: Final[float]
    threshold: Final[float]

    def __init__(self, beta: float, threshold: float):
        super().__init__()
        self.beta = beta
        self.threshold = threshold

    def value(self, h: Tensor) -> Tensor:
        return F.softplus(h, self.beta, self.threshold)

    def scale(self, g: Tensor, h: Tensor, s: Tensor) -> Tensor:
        return torch.ops.aten.softplus_backward(g, h, self.beta, self.threshold)

    def scale_out(self, g: Tensor, h: Tensor, s: Tensor, out: Tensor) -> None:
        torch.ops.aten.softplus_backward(g, h, self.beta, self.threshold, grad_input=out)

    def curvature(self, h: Tensor, s: Tensor) -> Tensor:
        bh = self.beta * h
        sig = torch.sigmoid(bh)
        return torch.where(bh > self.threshold, torch.zeros_like(h), self.beta * sig * (1.0 - sig))


class _TaylorSiLU(_TaylorActivation):
    curved: Final[bool] = True

    def value(self, h: Tensor) -> Tensor:
        return F.silu(h)

    def scale(self, g: Tensor, h: Tensor, s: Tensor) -> Tensor:
        return torch.ops.aten.silu_backward(g, h)

    def scale_out(self, g: Tensor, h: Tensor, s: Tensor, out: Tensor) -> None:
        torch.ops.aten.silu_backward(g, h, grad_input=out)

    def curvature(self, h: Tensor, s: Tensor) -> Tensor:
        sig = torch.sigmoid(h)
        return torch.ops.aten.sigmoid_backward(2.0 + h * (1.0 - 2.0 * sig), sig)  # s'(2 + h (1 - 2 sig))


_TAYLOR_ACTIVATIONS = {
    "tanh": _TaylorTanh,
    "sigmoid": _TaylorSigmoid,
    "relu": _TaylorReLU,
    "elu": _TaylorELU,
    "softplus": _TaylorSoftplus,
    "silu": _TaylorSiLU,
}


def _compose(inner: tuple[Tensor, Tensor], outer: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
    """outer(inner(x)) of two affine maps (W, b)."""
    return outer[0] @ inner[0], outer[0] @ inner[1] + outer[1]


def _chain_layers(ops: list[_Op], n_in: int, n_out: int) -> list[tuple[tuple[Tensor, Tensor], list[_Op]]]:
    """The chain as affine layers, each with the run of activations after it: [((W, b), acts), ...], the last
    with no activations.  Each run of consecutive affine ops (the normalisation next to the first and last
    Linear) is merged into one, in float64; an identity layer is added where the chain starts or ends with an
    activation (or is empty), so there is always a first and a last affine layer."""
    layers: list[tuple[tuple[Tensor, Tensor], list[_Op]]] = []
    for affine, group in itertools.groupby(ops, key=lambda op: op.kind in _AFFINE_KINDS):
        group = list(group)
        if affine:
            layers.append((functools.reduce(_compose, map(_affine, group)), []))
        else:
            if not layers:
                layers.append(((torch.eye(n_in, dtype=torch.float64), torch.zeros(n_in, dtype=torch.float64)), []))
            layers[-1][1].extend(group)
    if not layers or layers[-1][1]:
        layers.append(((torch.eye(n_out, dtype=torch.float64), torch.zeros(n_out, dtype=torch.float64)), []))
    return layers


def _pairs(n_in: int) -> tuple[list[int], list[int], list[int]]:
    """The pairs (j, l), j <= l, as index lists pj, pl, and for every m = j + n_in * l the pair's index."""
    pairs = [(j, l) for j in range(n_in) for l in range(j, n_in)]
    index = {p: k for k, p in enumerate(pairs)}
    full = [index[(min(j, l), max(j, l))] for l in range(n_in) for j in range(n_in)]  # m = j + n_in * l
    return [p[0] for p in pairs], [p[1] for p in pairs], full


#: Cost model of the choice between the modes, measured on one core (benchmarks/linearizer.py): reverse mode
#: saves N (n_in - n_out) rows through every weight matrix (at REVERSE_RATE flop/s in float32), but costs about
#: REVERSE_OP_US more per layer in small ops and, for weights beyond the cache (REVERSE_CACHE_BYTES in all),
#: streams them a second time (REVERSE_STREAM bytes/s).  N is not known when the module is made: REVERSE_N.
REVERSE_N = 10
REVERSE_RATE = 150e9
REVERSE_OP_US = 2.0
REVERSE_CACHE_BYTES = 2 << 20
REVERSE_STREAM = 7e9


def _reverse_possible(layers, order: int) -> bool:
    """Reverse mode is implemented for order 1 and one activation after every hidden affine layer."""
    return order == 1 and len(layers) >= 2 and all(len(acts) == 1 for (_, acts) in layers[:-1])


def _chain_mode(layers, order: int, n_in: int, n_out: int, itemsize: int) -> str:
    """'forward' or 'reverse' for the chain, whichever the cost model above expects to be faster."""
    if not _reverse_possible(layers, order) or n_in <= n_out:
        return "forward"
    params = sum(W.numel() for (W, _), _ in layers)
    saved = 2.0 * REVERSE_N * (n_in - n_out) * params / (REVERSE_RATE * 4 / itemsize)
    extra = REVERSE_OP_US * 1e-6 * len(layers)
    if params * itemsize > REVERSE_CACHE_BYTES:
        extra += params * itemsize / REVERSE_STREAM
    return "reverse" if saved > extra else "forward"


class _StackedHead(nn.Module):
    """The first affine layer and the activations after it, forward mode: from the values a (N, n_in) to the
    stacked rows X (rows * N, w).  Its derivative rows are the weight itself, the same for every node."""

    n_in: Final[int]
    n_pair: Final[int]
    rows: Final[int]
    width: Final[int]
    order: Final[int]

    def __init__(self, W: Tensor, b: Tensor, acts: list[nn.Module], order: int, n_in: int):
        super().__init__()
        self.n_in, self.order = n_in, order
        self.n_pair = n_in * (n_in + 1) // 2 if order == 2 else 0
        self.rows = 1 + n_in + self.n_pair
        self.width = W.shape[0]
        pj, pl, _ = _pairs(n_in)
        Wt = W.t().contiguous()
        self.register_buffer("weight_t", Wt)  # (n_in, w)
        self.register_buffer("bias", b)
        self.register_buffer("t0", Wt.unsqueeze(1))  # (n_in, 1, w)
        tt0 = Wt[pj] * Wt[pl] if order == 2 else Wt[:0]
        self.register_buffer("tt0", tt0.unsqueeze(1))  # (n_pair, 1, w)
        self.register_buffer("s0", torch.zeros(self.n_pair, 1, 1, dtype=W.dtype, device=W.device))
        self.first = acts[0]
        self.acts = nn.ModuleList(acts[1:])

    def stacked(self, a: Tensor, pj: Tensor, pl: Tensor) -> Tuple[Tensor, List[Tensor]]:
        """(X (rows * N, w), its blocks [V, T(, S)])."""
        N = a.shape[0]
        X = torch.empty([self.rows, N, self.width], dtype=a.dtype, device=a.device)
        if self.order == 1:
            blocks = X.split_with_sizes([1, self.n_in])
            V, T = blocks[0], blocks[1]
            torch.mm(a, self.weight_t, out=V.squeeze(0))
            V.add_(self.bias)
            self.first.forward1(V, self.t0, T)
            for act in self.acts:
                act.forward1(V, T, T)
        else:
            blocks = X.split_with_sizes([1, self.n_in, self.n_pair])
            V, T, S = blocks[0], blocks[1], blocks[2]
            torch.mm(a, self.weight_t, out=V.squeeze(0))
            V.add_(self.bias)
            self.first.forward2(V, self.t0, T, self.tt0, self.s0, S)
            for act in self.acts:
                TT = T.index_select(0, pj) * T.index_select(0, pl) if act.curved else T
                act.forward2(V, T, T, TT, S, S)
        return X.view(self.rows * N, self.width), blocks


class _StackedLayer(nn.Module):
    """An affine layer and the activations after it, forward mode, on the stacked rows (rows * N, w)."""

    n_in: Final[int]
    n_pair: Final[int]
    rows: Final[int]
    order: Final[int]

    def __init__(self, W: Tensor, b: Tensor, acts: list[nn.Module], order: int, n_in: int):
        super().__init__()
        self.n_in, self.order = n_in, order
        self.n_pair = n_in * (n_in + 1) // 2 if order == 2 else 0
        self.rows = 1 + n_in + self.n_pair
        self.register_buffer("weight_t", W.t().contiguous())
        self.register_buffer("bias", b)
        self.acts = nn.ModuleList(acts)

    def stacked(self, X: Tensor, N: int, pj: Tensor, pl: Tensor) -> Tensor:
        """The layer of X (rows * N, w_in) -> (rows * N, w)."""
        Y = torch.mm(X, self.weight_t)
        if self.order == 1:
            self.activate(Y.view(self.rows, N, Y.shape[1]).split_with_sizes([1, self.n_in]), pj, pl)
        else:
            self.activate(Y.view(self.rows, N, Y.shape[1]).split_with_sizes([1, self.n_in, self.n_pair]), pj, pl)
        return Y

    def stacked_into(self, X: Tensor, Y: Tensor, blocks: List[Tensor], pj: Tensor, pl: Tensor) -> None:
        """The same written into Y, whose blocks [V, T(, S)] are given (made once per call for all layers:
        making views costs about as much as a small elementwise op)."""
        torch.mm(X, self.weight_t, out=Y)
        self.activate(blocks, pj, pl)

    def activate(self, blocks: List[Tensor], pj: Tensor, pl: Tensor) -> None:
        V, T = blocks[0], blocks[1]
        V.add_(self.bias)
        if self.order == 1:
            for act in self.acts:
                act.forward1(V, T, T)
        else:
            S = blocks[2]
            for act in self.acts:
                TT = T.index_select(0, pj) * T.index_select(0, pl) if act.curved else T
                act.forward2(V, T, T, TT, S, S)


class _ReverseLayer(nn.Module):
    """An affine layer and its activation, reverse mode."""

    def __init__(self, W: Tensor, b: Tensor, act: nn.Module):
        super().__init__()
        self.register_buffer("weight_t", W.t().contiguous())  # for the values
        self.register_buffer("weight", W.contiguous())  # for the cotangents
        self.register_buffer("bias", b)
        self.act = act

    def values(self, a: Tensor) -> Tuple[Tensor, Tensor]:
        h = torch.mm(a, self.weight_t)
        h.add_(self.bias)
        return self.act.reverse_value(h)

    def cotangents(self, G: Tensor, keep: Tensor, first: bool) -> Tensor:
        """G (n_out, N, w_out), the cotangents of the activation's output, -> (n_out, N, w_in), those of the
        layer's input.  ``first``: G is the last weight (n_out, 1, w_out), broadcast; else it is scaled in place."""
        if first:
            G = self.act.reverse_scale(G, keep)
        else:
            self.act.reverse_scale_out(G, keep, G)
        n_out, N, w = G.shape
        return torch.mm(G.view(n_out * N, w), self.weight).view(n_out, N, self.weight.shape[1])


class _ChainLinearizer(nn.Module):
    """Slots of a feed-forward chain by Taylor propagation, forward or reverse mode (see above)."""

    n_in: Final[int]
    n_out: Final[int]
    order: Final[int]
    nslot: Final[int]
    method: Final[str]
    mode: Final[str]
    depth: Final[int]
    rows: Final[int]
    uniform: Final[bool]

    def __init__(self, layers, layout: SlotLayout, dtype: torch.dtype, device: torch.device, mode: str):
        super().__init__()
        self.n_in, self.n_out, self.order, self.nslot = layout.n_in, layout.n_out, layout.order, layout.nslot
        self.method = "chain"
        self.mode = mode
        self.depth = len(layers) - 1  # affine layers followed by activations
        n_in, n_out = layout.n_in, layout.n_out
        n_pair = n_in * (n_in + 1) // 2 if layout.order == 2 else 0
        self.rows = 1 + n_in + n_pair

        def cast(t: Tensor) -> Tensor:
            return t.to(device=device, dtype=dtype)

        def acts_of(ops: list[_Op]) -> list[nn.Module]:
            return [_TAYLOR_ACTIVATIONS[op.kind](**op.params) for op in ops]

        (W_last, b_last), _ = layers[-1]
        W_last, b_last = cast(W_last), cast(b_last)
        self.register_buffer("last_t", W_last.t().contiguous())  # (w, n_out)
        self.register_buffer("last_cot", W_last.unsqueeze(1).contiguous())  # (n_out, 1, w)
        bias_rows = torch.zeros(1, self.rows, n_out, dtype=dtype, device=device)
        bias_rows[0, 0] = b_last
        self.register_buffer("last_bias", b_last)
        self.register_buffer("last_bias_rows", bias_rows)  # on the value block only
        # affine-only chain: J = W_last for every node (column-major), H = 0
        self.register_buffer(
            "affine_rest", torch.cat([W_last.t().reshape(-1), W_last.new_zeros(layout.size_H)]).unsqueeze(0)
        )
        pj, pl, full = _pairs(n_in)
        self.register_buffer("pj", torch.tensor(pj, dtype=torch.long, device=device))
        self.register_buffer("pl", torch.tensor(pl, dtype=torch.long, device=device))
        # order 2: a node's output rows [g | T_j | S_(jl)] (n_out each) -> slot order [g | J | H]
        gather = list(range((1 + n_in) * n_out))
        if layout.order == 2:
            gather += [
                (1 + n_in + full[j + n_in * l]) * n_out + i
                for i in range(n_out)
                for l in range(n_in)
                for j in range(n_in)
            ]
        self.register_buffer("gather", torch.tensor(gather, dtype=torch.long, device=device))

        hidden = [((cast(W), cast(b)), acts_of(ops)) for (W, b), ops in layers[:-1]]
        self.head = nn.ModuleList()
        self.layers = nn.ModuleList()
        self.reverse = nn.ModuleList()
        self.reverse_back = nn.ModuleList()
        if mode == "forward" and hidden:
            (W, b), acts = hidden[0]
            self.head.append(_StackedHead(W, b, acts, layout.order, n_in))
            for (W, b), acts in hidden[1:]:
                self.layers.append(_StackedLayer(W, b, acts, layout.order, n_in))
        elif mode == "reverse":
            rev = [_ReverseLayer(W, b, acts[0]) for (W, b), acts in hidden]
            self.reverse.extend(rev)
            self.reverse_back.extend(rev[::-1])
        # two or more layers after the first, all square and of its width: two work buffers serve them all
        self.uniform = len(hidden) > 2 and all(
            tuple(W.shape) == (hidden[0][0][0].shape[0],) * 2 for (W, _), _ in hidden[1:]
        )

    def _blocks(self, X: Tensor, N: int) -> List[Tensor]:
        if self.order == 1:
            return X.view(self.rows, N, X.shape[1]).split_with_sizes([1, self.n_in])
        return X.view(self.rows, N, X.shape[1]).split_with_sizes([1, self.n_in, self.rows - 1 - self.n_in])

    def forward(self, z: Tensor) -> Tensor:
        if z.requires_grad:
            z = z.detach()
        zd = z.to(device=self.last_t.device, dtype=torch.float64)
        a = zd.to(self.last_t.dtype)
        N = a.shape[0]
        if self.depth == 0:
            # mm + add_, not addmm: TorchScript's optimiser splits addmm into mm + add once the profiling runs
            # are over, which rounds differently from the first calls
            g = torch.mm(a, self.last_t)
            g.add_(self.last_bias)
            slots = torch.cat([g, self.affine_rest.expand(N, -1)], 1)
        elif self.mode == "reverse":
            keeps: List[Tensor] = []
            for layer in self.reverse:
                a, keep = layer.values(a)
                keeps.append(keep)
            g = torch.mm(a, self.last_t)
            g.add_(self.last_bias)
            G = self.last_cot
            k = self.depth
            if self.uniform:
                # equal widths: two buffers for the cotangents, used in turn, with their 2-d views made once
                G = torch.empty([self.n_out, N, self.last_cot.shape[2]], dtype=a.dtype, device=a.device)
                H = torch.empty_like(G)
                G2, H2 = G.view(self.n_out * N, G.shape[2]), H.view(self.n_out * N, G.shape[2])
                for layer in self.reverse_back:
                    k -= 1
                    layer.act.reverse_scale_out(self.last_cot if k == self.depth - 1 else G, keeps[k], G)
                    if k > 0:
                        torch.mm(G2, layer.weight, out=H2)
                        G, H, G2, H2 = H, G, H2, G2
                    else:
                        G = torch.mm(G2, layer.weight)
            else:
                for layer in self.reverse_back:
                    k -= 1
                    G = layer.cotangents(G, keeps[k], k == self.depth - 1)
            J = G.view(self.n_out, N, self.n_in).permute(1, 2, 0)  # (N, n_in, n_out)
            slots = torch.cat([g.unsqueeze(1), J], 1).view(N, (1 + self.n_in) * self.n_out)
        else:
            X = a
            blocks: List[Tensor] = []
            for head in self.head:
                X, blocks = head.stacked(a, self.pj, self.pl)
            if self.uniform:
                # equal widths: two buffers, used in turn, with their block views made once
                Y = torch.empty_like(X)
                yblocks = self._blocks(Y, N)
                for layer in self.layers:
                    layer.stacked_into(X, Y, yblocks, self.pj, self.pl)
                    X, Y, blocks, yblocks = Y, X, yblocks, blocks
            else:
                for layer in self.layers:
                    X = layer.stacked(X, N, self.pj, self.pl)
            Y = torch.mm(X, self.last_t).view(self.rows, N, self.n_out).transpose(0, 1)
            if self.order == 1:
                # node by node [g | T_0 | T_1 ...] = [gbar | J column-major]; one op adds the bias to the values
                # (in the model's dtype), transposes and casts
                slots = torch.empty([N, self.rows, self.n_out], dtype=torch.float64, device=Y.device)
                torch.add(Y, self.last_bias_rows, out=slots)
                return torch.cat([zd, slots.view(N, self.rows * self.n_out)], 1).to(z.device)
            slots = torch.add(Y, self.last_bias_rows).reshape(N, self.rows * self.n_out).index_select(1, self.gather)
        return torch.cat([zd, slots.to(torch.float64)], 1).to(z.device)


@torch.jit.script
def _vjp(y: Tensor, x: Tensor, cotangent: Tensor, create_graph: bool) -> Tensor:
    """cotangent^T dy/dx, zero where y does not depend on x."""
    if not y.requires_grad:
        return torch.zeros_like(x)
    cotangents: List[Optional[Tensor]] = [cotangent]
    g = torch.autograd.grad([y], [x], cotangents, create_graph=create_graph, allow_unused=True)[0]
    if g is None:
        return torch.zeros_like(x)
    return g


class _AutogradLinearizer(nn.Module):
    """Slots of any model by reverse mode on a replicated batch (see the module docstring).

    Order 1: rows of block i (of n_out) carry cotangent e_i, so the gradient's block i holds row i of every J_k.
    Order 2: blocks (i, j) (of n_out * n_in) carry e_i in the first and e_j in the second backward pass, so
    block (i, j) of the double backward holds row j of every H_k,i."""

    n_in: Final[int]
    n_out: Final[int]
    order: Final[int]
    nslot: Final[int]
    method: Final[str]

    def __init__(self, model: nn.Module, layout: SlotLayout, dtype: torch.dtype, device: torch.device):
        super().__init__()
        self.n_in, self.n_out, self.order, self.nslot = layout.n_in, layout.n_out, layout.order, layout.nslot
        self.method = "autograd"
        self.model = model
        self.register_buffer("e_in", torch.eye(layout.n_in, dtype=dtype, device=device))
        self.register_buffer("e_out", torch.eye(layout.n_out, dtype=dtype, device=device))

    def forward(self, z: Tensor) -> Tensor:
        if not torch.is_grad_enabled():
            raise RuntimeError(
                "the autograd linearizer needs grad mode: do not call it under torch.no_grad(), "
                "NoGradGuard or InferenceMode"
            )
        zd = z.to(device=self.e_in.device, dtype=torch.float64)
        x = zd.to(self.e_in.dtype)
        N = x.shape[0]
        if self.order == 1:
            xr = x.repeat(self.n_out, 1).requires_grad_(True)
            y = self.model(xr)
            G = _vjp(y, xr, self.e_out.repeat_interleave(N, 0), False)
            J = G.view(self.n_out, N, self.n_in).permute(1, 2, 0).reshape(N, self.n_in * self.n_out)
            slots = torch.cat([y[:N], J], 1)
        else:
            xr = x.repeat(self.n_out * self.n_in, 1).requires_grad_(True)
            y = self.model(xr)
            G = _vjp(y, xr, self.e_out.repeat_interleave(self.n_in * N, 0), True)
            Hr = _vjp(G, xr, self.e_in.repeat_interleave(N, 0).repeat(self.n_out, 1), False)
            J = G.view(self.n_out, self.n_in, N, self.n_in)[:, 0].permute(1, 2, 0)
            H = Hr.view(self.n_out, self.n_in, N, self.n_in).permute(2, 0, 3, 1)  # [k, i, l, j]
            slots = torch.cat(
                [y[:N], J.reshape(N, self.n_in * self.n_out), H.reshape(N, self.n_out * self.n_in * self.n_in)], 1
            )
        # detach: once the profiling executor has optimised the graph, results can carry requires_grad
        return torch.cat([zd, slots.to(torch.float64)], 1).detach().to(z.device)


# ----------------------------------------------------------------------------------------------------------------
# public linearizer API


def make_linearizer(
    model: nn.Module, order: int, n_in: int, n_out: int, method: str = "auto", *, chain_mode: str = "auto"
) -> torch.jit.ScriptModule:
    """A TorchScript module computing the Taylor slots of ``model`` at N points in one batched pass.

    ``forward(z: Tensor[N, n_in] float64) -> Tensor[N, nslot] float64``, packed as
    ``SlotLayout(n_in, n_out, order)`` with ``zbar = z``.  The computation runs on the model's device and in its
    dtype (float32 or float64); ``z`` may live elsewhere and the result is returned on ``z``'s device.  The module
    can be saved with ``torch.jit.save`` and called from libtorch (``module.forward({z})``); it exposes the
    constants ``n_in``, ``n_out``, ``order``, ``nslot`` and ``method``.

    ``method``: "chain" (a ResidualMLP or Sequential of supported layers, no autograd), "autograd" (any
    model, needs grad mode) or "auto" (chain where the model supports it).  ``model`` (eager or scripted) is
    copied, so later changes to it do not reach the linearizer.

    ``chain_mode`` (chain only): "forward" (derivatives carried forward with the values), "reverse" (order 1:
    values forward, then the n_out cotangents backward) or "auto" (reverse where it saves enough rows, see
    :func:`_chain_mode`); the module's constant ``mode`` tells which.  The chain module does not need grad
    mode; it is fastest under ``torch.inference_mode()`` (C++: ``c10::InferenceMode``), which
    :class:`Linearizer` uses for it.
    """
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order!r}")
    layout = SlotLayout(n_in, n_out, order)
    if method not in ("auto", "chain", "autograd"):
        raise ValueError(f"method must be 'auto', 'chain' or 'autograd', got {method!r}")
    if chain_mode not in ("auto", "forward", "reverse"):
        raise ValueError(f"chain_mode must be 'auto', 'forward' or 'reverse', got {chain_mode!r}")
    dtype = model_dtype(model)
    device = model_device(model)
    ops = None
    if method != "autograd":
        try:
            ops = _chain(model)
        except ModelError:
            if method == "chain":
                raise
    _probe(model, "model", n_in, n_out, dtype, device)
    if ops is not None:
        layers = _chain_layers(ops, n_in, n_out)
        auto = _chain_mode(layers, order, n_in, n_out, dtype.itemsize)
        mode = auto if chain_mode == "auto" else chain_mode
        if mode == "reverse" and not _reverse_possible(layers, order):
            raise ValueError("chain_mode 'reverse' needs order 1 and one activation after every hidden layer")
        with _fresh_script_state():
            return torch.jit.script(_ChainLinearizer(layers, layout, dtype, device, mode))
    with _fresh_script_state():
        return torch.jit.script(_AutogradLinearizer(nets.script(copy.deepcopy(model)).eval(), layout, dtype, device))


@contextlib.contextmanager
def _fresh_script_state():
    """Script in a compilation unit and type store of its own: TorchScript numbers the variants of a
    class it compiles (``___torch_mangle_N``) per process, so without this the saved linearizer's
    bytes depended on what the process had scripted before (the artefact was not reproducible)."""
    import torch.jit._recursive as rec
    import torch.jit._state as state

    saved = (state._python_cu, rec.concrete_type_store)
    state._python_cu = torch._C.CompilationUnit()
    rec.concrete_type_store = rec.ConcreteTypeStore()
    try:
        yield
    finally:
        state._python_cu, rec.concrete_type_store = saved


def set_threads(n: int) -> None:
    """Set torch's intra-op thread count (1 for single-core timings)."""
    if int(n) < 1:
        raise ValueError(f"thread count must be >= 1, got {n!r}")
    torch.set_num_threads(int(n))


def checked_call(z, out, n_in: int, nslot: int) -> np.ndarray:
    """The arguments of a linearizer call: ``z`` as float64 (N, n_in), ``out`` None or a writeable C-contiguous
    float64 (N, nslot) array; :class:`ValueError` naming the argument otherwise."""
    z = np.asarray(z, dtype=np.float64)
    if z.ndim != 2 or z.shape[1] != n_in:
        raise ValueError(f"z must have shape (N, {n_in}), got {z.shape}")
    if out is not None:
        if not isinstance(out, np.ndarray) or out.dtype != np.float64 or out.shape != (z.shape[0], nslot):
            raise ValueError(
                f"out must be a float64 array of shape {(z.shape[0], nslot)}, got "
                f"{getattr(out, 'dtype', type(out))} {getattr(out, 'shape', '')}"
            )
        if not (out.flags.c_contiguous and out.flags.writeable):
            raise ValueError("out must be C-contiguous and writeable")
    return z


class Linearizer:
    """numpy front end of a linearizer module from :func:`make_linearizer` (or a file it was saved to).

    ``layout`` and ``device`` are read from the module when not given.  Calling it with ``z`` (N, n_in) returns
    the (N, nslot) slots, or writes them into ``out`` (a C-contiguous, writeable float64 array, e.g. a numpy
    view onto the C solver's slot buffer) and returns ``out``.  A chain module runs under
    ``torch.inference_mode()``, an autograd one under ``torch.enable_grad()``.
    """

    def __init__(
        self, module: torch.jit.ScriptModule, layout: SlotLayout | None = None, device: torch.device | str | None = None
    ):
        own = SlotLayout(int(module.n_in), int(module.n_out), int(module.order))
        if layout is not None and layout != own:
            raise ValueError(f"layout {layout} does not match the module's {own}")
        self.module = module
        self.layout = own
        self._chain = getattr(module, "method", None) == "chain"
        self._z_cache = self._out_cache = None  # (array, its shape, torch view) of the last call
        self.device = torch.device(device) if device is not None else model_device(module)
        if self.device != model_device(module):
            self.module = module.to(self.device)

    @classmethod
    def load(cls, path, device: torch.device | str = "cpu") -> "Linearizer":
        """Load a linearizer saved with :meth:`save` onto ``device``."""
        path = Path(path)
        if not path.is_file():
            raise ModelError(f"linearizer file {path} not found")
        try:
            module = torch.jit.load(str(path), map_location=device)
        except Exception as err:
            raise ModelError(f"linearizer file {path} is not a TorchScript file: {_last_line(err)}") from err
        if not all(hasattr(module, a) for a in ("n_in", "n_out", "order")):
            raise ModelError(f"linearizer file {path} is TorchScript but not a linearizer from make_linearizer")
        return cls(module, device=device)

    @property
    def nslot(self) -> int:
        return self.layout.nslot

    def __call__(self, z: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        z = checked_call(z, out, self.layout.n_in, self.nslot)
        # torch views of the arrays of the last call, reused when the caller passes the same arrays again (the
        # solver does, every step): only for a contiguous z, whose view then sees its new contents
        zc = self._z_cache
        if zc is None or zc[0] is not z or zc[1] != z.shape:
            zc = (z, z.shape, torch.from_numpy(np.ascontiguousarray(z)))
            if z.flags.c_contiguous:
                self._z_cache = zc
        # the chain module needs no autograd and runs fastest in inference mode (the dispatcher then skips the
        # autograd and view-tracking layers of every op); the autograd one needs grad mode
        with torch.inference_mode() if self._chain else torch.enable_grad():
            slots = self.module(zc[2])
            if out is None:
                return slots.numpy()
            oc = self._out_cache
            if oc is None or oc[0] is not out or oc[1] != out.shape:
                oc = self._out_cache = (out, out.shape, torch.from_numpy(out))
            oc[2].copy_(slots)
        return out

    def save(self, path) -> Path:
        """Write the module with ``torch.jit.save``; :meth:`load` reads it back."""
        path = Path(path)
        torch.jit.save(self.module, str(path))
        return path


# ----------------------------------------------------------------------------------------------------------------
# CasADi translation


def to_casadi(model: nn.Module, z):
    """The model's forward as a CasADi expression of the column vector ``z`` (SX or MX, n_in x 1).

    Supports a :class:`~nmpcgen.nets.ResidualMLP` (with its normalisation) and ``nn.Sequential`` containers of
    the layers in :data:`SUPPORTED_LAYERS`, eager or scripted; weights become float64 constants.  Activations
    follow torch: ReLU is ``fmax(x, 0)``; ELU uses the module's alpha with ``alpha * expm1(x)`` for x <= 0;
    Softplus is torch's ``log1p(exp(beta x)) / beta``, switching to the identity where ``beta x > threshold``
    (defaults beta = 1, threshold = 20, else the module's); the switch is an ``if_else``, which evaluates both
    branches but masks the one not taken, so an ``exp`` overflowing there reaches neither the value nor its
    derivatives.  Sigmoid and SiLU use ``1 / (1 + exp(-x))``.  Raises :class:`ModelError` naming a layer it
    cannot translate.
    """
    import casadi as ca  # the compiler's side only: the runtime's linearizer never needs CasADi

    ops = _chain(model)
    n_in, _ = _chain_sizes(ops)
    if n_in is not None and tuple(z.shape) != (n_in, 1):
        raise ModelError(f"the model takes {n_in} inputs, but z is {z.shape[0]}x{z.shape[1]}; expected {n_in}x1")

    def const(t: Tensor):
        return ca.DM(t.numpy())

    x = z
    for op in ops:
        if op.kind == "linear":
            x = ca.mtimes(const(op.tensors[0]), x) + const(op.tensors[1])
        elif op.kind == "normalise":
            x = (x - const(op.tensors[0])) / const(op.tensors[1])
        elif op.kind == "denormalise":
            x = const(op.tensors[0]) + const(op.tensors[1]) * x
        elif op.kind == "tanh":
            x = ca.tanh(x)
        elif op.kind == "relu":
            x = ca.fmax(x, 0)
        elif op.kind == "sigmoid":
            x = 1 / (1 + ca.exp(-x))
        elif op.kind == "silu":
            x = x / (1 + ca.exp(-x))
        elif op.kind == "elu":
            x = ca.if_else(x > 0, x, op.params["alpha"] * ca.expm1(x))
        elif op.kind == "softplus":
            beta, threshold = op.params["beta"], op.params["threshold"]
            x = ca.if_else(beta * x > threshold, x, ca.log1p(ca.exp(beta * x)) / beta)
        else:  # pragma: no cover - _chain only yields the kinds above
            raise AssertionError(op.kind)
    return x


def check_translatable(model: nn.Module, what: str) -> None:
    """Raise :class:`ModelError` (prefixed with ``what``) unless ``model`` is a feed-forward chain
    that the C backends (``c-taylor``, ``casadi``) can translate."""
    try:
        _chain(model)
    except ModelError as exc:
        raise ModelError(f"{what}: {exc}") from None
