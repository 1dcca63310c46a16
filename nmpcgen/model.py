"""Nominal dynamics (docs/design.md, "The nominal models"), the residual's input features and output map, and the Taylor
model of the residual, all as CasADi expressions.

The models themselves are described through the public interface of :mod:`nmpcgen.vehicle`
(:class:`nmpcgen.vehicle.Model`; the built-in ``quadrotor`` and ``double_integrator`` are written
with it); this module evaluates a config's model:

* ``quadrotor``: state ``x = [p(3), q(4, w-x-y-z), v(3, world), w(3, body rates)]``, input ``u`` =
  the rotor thrusts normalised to [0, 1] of ``max_thrust`` (paper Eq. 6);
* ``double_integrator``: ``x = [p(3), v(3)]``, ``u`` = commanded acceleration, ``p' = v``,
  ``v' = u`` (the model of the paper's runtime experiment, Table II).

Only the network ``g`` is approximated; the feature map ``phi`` and the output map stay exact and
symbolic.
"""

from __future__ import annotations

import casadi as ca

from .config import Airframe, Config, ResidualConfig
from .layout import SlotLayout
from .vehicle import Model, quat_rate, quat_to_rot  # noqa: F401  (re-exported)
from . import vehicle


def split_state(x):
    return x[0:3], x[3:7], x[7:10], x[10:13]


def nominal_dynamics(x, u, af: Airframe):
    """x' of the nominal quadrotor (paper Eq. 6) with the airframe's parameters."""
    m = vehicle.quadrotor(af)
    return m.dynamics(x, u, m.parameter_values())


def double_integrator_dynamics(x, u):
    """x' = [v, u] of the double integrator."""
    return ca.vertcat(x[3:6], u)


def _vehicle(model) -> Model:
    if isinstance(model, Model):
        return model
    if isinstance(model, Config):
        return model.vehicle
    return vehicle.resolve(model, Airframe())


def nominal(cfg: Config, params: dict | None = None):
    """The config's nominal model as a function (x, u) -> x' (``params``: the ``p`` dict, default the
    nominal values with the run-time ones as given)."""
    m = cfg.vehicle
    p = m.parameter_values() if params is None else params
    return lambda x, u: m.dynamics(x, u, p)


def features(x, u, res: ResidualConfig, model="quadrotor", params: dict | None = None):
    """The network's input z = phi(x, u), the named blocks concatenated in config order.
    ``model``: a Config, a Model or a built-in model's name."""
    m = _vehicle(model)
    return m.feature_expr(x, u, m.parameter_values() if params is None else params, res.inputs)


def apply_output(xdot, x, y, res: ResidualConfig, model="quadrotor"):
    """Add the network output y to x' through the output map of the configured blocks."""
    return _vehicle(model).apply_output(xdot, x, y, res.outputs)


def taylor(z, slots, layout: SlotLayout):
    """The Taylor model of g around zbar, read from one node's slot vector (layout.nslot x 1)."""
    zbar = slots[layout.off_zbar : layout.off_gbar]
    gbar = slots[layout.off_gbar : layout.off_J]
    J = ca.reshape(slots[layout.off_J : layout.off_H], layout.n_out, layout.n_in)  # column-major
    dz = z - zbar
    y = gbar + ca.mtimes(J, dz)
    if layout.order == 2:
        nn = layout.n_in * layout.n_in
        quad = []
        for i in range(layout.n_out):
            Hi = ca.reshape(slots[layout.off_H + i * nn : layout.off_H + (i + 1) * nn], layout.n_in, layout.n_in)
            quad.append(0.5 * ca.mtimes(dz.T, ca.mtimes(Hi, dz)))
        y = y + ca.vertcat(*quad)
    return y


def feature_size(res: ResidualConfig) -> int:
    return res.n_in
