"""Residual networks ``y = g(z)`` and small analytic stand-ins for tests (docs/design.md, "The residual").

:class:`ResidualMLP` is the network the paper trains: an MLP with ``layers`` hidden layers of ``width`` units
and the input/output normalisation inside the model, so the exported TorchScript maps raw features ``z`` to raw
residuals ``y``.  :func:`mlp` builds an untrained one for timings and tests.  :class:`AffineResidual` and
:class:`QuadraticResidual` are models that a first- and a second-order Taylor model represent exactly; the
solver's Taylor residual must then reproduce them everywhere, not only at the expansion point.

:func:`script` and :func:`save` turn any of them into TorchScript (``torch.jit.script`` / ``torch.jit.save``),
the only format :func:`nmpcgen.residual.load_model` reads.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

#: Activation name -> module class; the names :class:`ResidualMLP` accepts.  :func:`nmpcgen.residual.to_casadi`
#: and the linearizer's fast path support exactly these modules.
ACTIVATIONS: dict[str, type[nn.Module]] = {
    "tanh": nn.Tanh,
    "relu": nn.ReLU,
    "sigmoid": nn.Sigmoid,
    "elu": nn.ELU,
    "softplus": nn.Softplus,
    "silu": nn.SiLU,
}


class NormalisationMixin:
    """Input/output normalisation held in buffers ``x_mean, x_std (n_in)``, ``y_mean, y_std (n_out)``,
    for an ``nn.Module`` whose forward computes ``y_mean + y_std * f((z - x_mean) / x_std)``; the
    identity until :meth:`set_normalisation` sets it.  The buffers travel with the TorchScript file."""

    def _init_normalisation(self, n_in: int, n_out: int) -> None:
        self.n_in = n_in
        self.n_out = n_out
        self.register_buffer("x_mean", torch.zeros(n_in))
        self.register_buffer("x_std", torch.ones(n_in))
        self.register_buffer("y_mean", torch.zeros(n_out))
        self.register_buffer("y_std", torch.ones(n_out))

    def set_normalisation(self, x_mean, x_std, y_mean, y_std) -> None:
        """Set the input and output normalisation (array-likes of length n_in, n_in, n_out, n_out; the
        standard deviations must be positive).  Values are converted to the model's dtype and device."""
        for name, value, size in (
            ("x_mean", x_mean, self.n_in),
            ("x_std", x_std, self.n_in),
            ("y_mean", y_mean, self.n_out),
            ("y_std", y_std, self.n_out),
        ):
            buf = getattr(self, name)
            t = torch.as_tensor(value, dtype=buf.dtype).reshape(-1)
            if t.numel() != size:
                raise ValueError(f"{name} must have {size} entries, got {t.numel()}")
            if name.endswith("std") and not bool(torch.all(t > 0)):
                raise ValueError(f"{name} must be positive, got {t.tolist()}")
            with torch.no_grad():
                buf.copy_(t.to(buf.device))


class ResidualMLP(NormalisationMixin, nn.Module):
    """MLP residual ``y = y_mean + y_std * net((z - x_mean) / x_std)``.

    ``net`` is ``nn.Sequential(Linear, act, ..., Linear, act, Linear)`` with ``layers`` hidden layers of ``width``
    units (``layers = 0`` gives one affine layer).  The normalisation lives in buffers, so it travels with the
    TorchScript file; it is the identity until :meth:`set_normalisation` sets it.  The module is
    TorchScript-scriptable.
    """

    def __init__(self, n_in: int, n_out: int, layers: int, width: int, activation: str = "tanh"):
        super().__init__()
        if n_in < 1 or n_out < 1:
            raise ValueError(f"n_in and n_out must be positive, got n_in={n_in}, n_out={n_out}")
        if layers < 0 or (layers > 0 and width < 1):
            raise ValueError(f"need layers >= 0 and width >= 1, got layers={layers}, width={width}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; supported: {', '.join(ACTIVATIONS)}")
        modules: list[nn.Module] = []
        size = n_in
        for _ in range(layers):
            modules += [nn.Linear(size, width), ACTIVATIONS[activation]()]
            size = width
        modules.append(nn.Linear(size, n_out))
        self.net = nn.Sequential(*modules)
        self.activation = activation
        self._init_normalisation(n_in, n_out)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """``z`` (B, n_in) -> ``y`` (B, n_out)."""
        return self.y_mean + self.y_std * self.net((z - self.x_mean) / self.x_std)


def mlp(
    n_in: int,
    n_out: int,
    layers: int,
    width: int,
    activation: str = "tanh",
    seed: int = 0,
    output_scale: float | None = None,
    dtype: torch.dtype = torch.float32,
) -> ResidualMLP:
    """A random (untrained) :class:`ResidualMLP` with PyTorch's default initialisation drawn from ``seed``
    (the global RNG is left untouched).

    ``output_scale`` multiplies the last layer's weight and bias.  Timing models should use a tiny but
    non-zero scale: a zeroed output layer lets CasADi constant-fold the whole network away (docs/design.md, "The experiments")."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = ResidualMLP(n_in, n_out, layers, width, activation)
    if output_scale is not None:
        last = model.net[-1]
        with torch.no_grad():
            last.weight.mul_(output_scale)
            last.bias.mul_(output_scale)
    return model.to(dtype).eval()


def _seeded(seed: int, *shape: int, dtype: torch.dtype) -> torch.Tensor:
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64).to(dtype)


class AffineResidual(nn.Module):
    """``g(z) = A z + b`` with random ``A`` (n_out, n_in) and ``b`` (n_out): a first-order Taylor model
    reproduces it exactly.  Float64 by default, because it serves exactness tests."""

    def __init__(self, n_in: int, n_out: int, seed: int = 0, dtype: torch.dtype = torch.float64):
        super().__init__()
        self.A = nn.Parameter(_seeded(seed, n_out, n_in, dtype=dtype))
        self.b = nn.Parameter(_seeded(seed + 1, n_out, dtype=dtype))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return z @ self.A.t() + self.b


class QuadraticResidual(nn.Module):
    """``g_i(z) = b_i + a_i . z + z^T M_i z`` with random, non-symmetric ``M_i`` (so the Hessian of output i
    is ``M_i + M_i^T``): a second-order Taylor model reproduces it exactly.  Float64 by default."""

    def __init__(self, n_in: int, n_out: int, seed: int = 0, dtype: torch.dtype = torch.float64):
        super().__init__()
        self.b = nn.Parameter(_seeded(seed, n_out, dtype=dtype))
        self.a = nn.Parameter(_seeded(seed + 1, n_out, n_in, dtype=dtype))
        self.M = nn.Parameter(_seeded(seed + 2, n_out, n_in, n_in, dtype=dtype))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.b + z @ self.a.t() + torch.einsum("bj,ijl,bl->bi", z, self.M, z)


def script(model: nn.Module) -> torch.jit.ScriptModule:
    """``model`` as TorchScript, in eval mode (an already scripted module is returned as is)."""
    if isinstance(model, torch.jit.ScriptModule):
        return model
    return torch.jit.script(model.eval())


def save(model: nn.Module, path) -> Path:
    """Script ``model`` (see :func:`script`) and write it with ``torch.jit.save``; returns the path."""
    path = Path(path)
    torch.jit.save(script(model), str(path))
    return path
