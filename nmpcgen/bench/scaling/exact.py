"""The exact dynamics in numpy and torch: the benchmark's plant (the nominal model plus the exact
network) and the check of the naive linearisation.
"""

from __future__ import annotations

import copy

import numpy as np

from ...config import Config
from .spec import NOMINAL_MODELS

# ------------------------------------------------------------------------------------------------
# the exact dynamics in numpy/torch (plant and check of the naive linearisation)


class ExactDynamics:
    """The config's nominal model plus the exact network (a float64 copy of ``model``), the plant of
    the closed loop and the reference of the naive linearisation.  Batched over leading dimensions.

    Nominal models: ``quadrotor`` (:func:`nmpcgen.lab.sim.nominal_dynamics` with the config's airframe)
    and ``double_integrator`` (p' = v, v' = u).  Feature blocks: ``v_world``, ``v_body``
    (quadrotor), ``p``, ``a_cmd`` (the double integrator's input); outputs ``a_world`` (v' += y)
    and ``a_body`` (v' += R(q) y, quadrotor), as :mod:`nmpcgen.model` defines them."""

    _FEATURES = {"double_integrator": ("p", "v_world", "a_cmd"), "quadrotor": ("v_body", "v_world")}
    _OUTPUTS = {"double_integrator": ("a_world",), "quadrotor": ("a_body", "a_world")}

    def __init__(self, cfg: Config, model=None):
        self.cfg = cfg
        self.kind = cfg.model
        if self.kind not in NOMINAL_MODELS:
            raise ValueError(f"unsupported nominal model {self.kind!r}; expected one of {NOMINAL_MODELS}")
        self.nx, self.nu = cfg.nx, cfg.nu
        self.vi = cfg.spec.v_index
        self.pi = cfg.spec.p_index
        self.qi = cfg.spec.quaternion
        self.inputs, self.outputs = tuple(cfg.residual.inputs), tuple(cfg.residual.outputs)
        if model is not None:
            bad = [b for b in self.inputs if b not in self._FEATURES[self.kind]]
            bad += [b for b in self.outputs if b not in self._OUTPUTS[self.kind]]
            if bad:
                raise ValueError(
                    f"the scaling benchmark's plant supports the residual blocks "
                    f"{self._FEATURES[self.kind]} -> {self._OUTPUTS[self.kind]} of model "
                    f"{self.kind!r}, got {cfg.residual.inputs} -> {cfg.residual.outputs}"
                )
        self.model = copy.deepcopy(model).double().eval() if model is not None else None

    def nominal(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        if self.kind == "quadrotor":
            from ...lab import sim

            return sim.nominal_dynamics(x, u, self.cfg.airframe)
        v = x[..., self.vi : self.vi + 3]
        return np.concatenate(np.broadcast_arrays(v, u), axis=-1)

    def _rot(self, x: np.ndarray) -> np.ndarray:
        from ...lab import sim

        return sim.rotation_matrix(x[..., self.qi : self.qi + 4])

    def xdot(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        xd = self.nominal(x, u)
        if self.model is None:
            return xd
        import torch

        R = self._rot(x) if self.qi is not None else None
        v = x[..., self.vi : self.vi + 3]
        parts = []
        for name in self.inputs:
            if name == "v_world":
                parts.append(v)
            elif name == "v_body":
                parts.append(np.einsum("...ji,...j->...i", R, v))
            elif name == "p":
                parts.append(x[..., self.pi : self.pi + 3])
            else:  # a_cmd
                parts.append(np.broadcast_to(u, x.shape[:-1] + (self.nu,)))
        z = np.concatenate(parts, axis=-1)
        with torch.no_grad():
            y = self.model(torch.from_numpy(np.ascontiguousarray(z.reshape(-1, z.shape[-1])))).numpy()
        y = y.reshape(z.shape[:-1] + (y.shape[-1],))
        off = 0
        for name in self.outputs:
            yb = y[..., off : off + 3]
            off += 3
            xd[..., self.vi : self.vi + 3] += yb if name == "a_world" else np.einsum("...ij,...j->...i", R, yb)
        return xd

    def rk4(self, x: np.ndarray, u: np.ndarray, dt: float | None = None) -> np.ndarray:
        h = self.cfg.ocp.dt if dt is None else dt
        k1 = self.xdot(x, u)
        k2 = self.xdot(x + 0.5 * h * k1, u)
        k3 = self.xdot(x + 0.5 * h * k2, u)
        k4 = self.xdot(x + h * k3, u)
        return x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One node step of the plant: :meth:`rk4`, the quaternion (if any) renormalised."""
        xn = self.rk4(x, u)
        if self.qi is not None:
            xn[..., self.qi : self.qi + 4] /= np.linalg.norm(xn[..., self.qi : self.qi + 4], axis=-1, keepdims=True)
        return xn

    def jacobians(self, x: np.ndarray, u: np.ndarray, h: float = 1e-5) -> tuple[np.ndarray, np.ndarray]:
        """Central differences of :meth:`rk4` for one node: (A (nx x nx), B (nx x nu))."""
        nx = self.nx
        xu = np.concatenate([x, u])
        E = np.eye(nx + self.nu) * h
        P = xu + E
        M = xu - E
        D = (self.rk4(P[:, :nx], P[:, nx:]) - self.rk4(M[:, :nx], M[:, nx:])) / (2 * h)  # (nx+nu, nx)
        return D.T[:, :nx], D.T[:, nx:]
