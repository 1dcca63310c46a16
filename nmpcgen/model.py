"""Nominal dynamics (DESIGN §2), the residual's input features and output map, and the Taylor
model of the residual, all as CasADi expressions.

Two nominal models (:data:`nmpcgen.config.MODELS`):

* ``quadrotor``: state ``x = [p(3), q(4, w-x-y-z), v(3, world), w(3, body rates)]``, input ``u`` =
  4 rotor thrusts normalised to [0, 1] of ``max_thrust`` (paper Eq. 6);
* ``double_integrator``: ``x = [p(3), v(3)]``, ``u`` = commanded acceleration, ``p' = v``,
  ``v' = u`` (the model of the paper's runtime experiment, Table II).

Only the network ``g`` is approximated; the feature map ``phi`` and the output map stay exact and
symbolic.
"""

from __future__ import annotations

import casadi as ca

from .config import FEATURE_BLOCKS, OUTPUT_BLOCKS, Airframe, Config, ResidualConfig
from .layout import SlotLayout


def quat_to_rot(q):
    """Rotation matrix (body to world) of the unit quaternion q = (w, x, y, z)."""
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)),
        ca.horzcat(2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)),
        ca.horzcat(2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)),
    )


def quat_rate(q, w):
    """q' = 1/2 Lambda(w) q."""
    wx, wy, wz = w[0], w[1], w[2]
    lam = ca.vertcat(
        ca.horzcat(0, -wx, -wy, -wz),
        ca.horzcat(wx, 0, wz, -wy),
        ca.horzcat(wy, -wz, 0, wx),
        ca.horzcat(wz, wy, -wx, 0),
    )
    return 0.5 * ca.mtimes(lam, q)


def split_state(x):
    return x[0:3], x[3:7], x[7:10], x[10:13]


def nominal_dynamics(x, u, af: Airframe):
    """x' of the nominal model (paper Eq. 6)."""
    p, q, v, w = split_state(x)
    T = af.max_thrust * u
    R = quat_to_rot(q)
    thrust = ca.sum1(T)
    dv = ca.mtimes(R, ca.vertcat(0, 0, thrust / af.mass)) - ca.vertcat(0, 0, af.gravity)
    tau = ca.vertcat(
        sum(T[i] * af.rotor_y[i] for i in range(4)),
        -sum(T[i] * af.rotor_x[i] for i in range(4)),
        sum(T[i] * af.yaw_coeff[i] for i in range(4)),
    )
    Jd = af.inertia
    Jw = ca.vertcat(Jd[0] * w[0], Jd[1] * w[1], Jd[2] * w[2])
    rhs = tau - ca.cross(w, Jw)
    dw = ca.vertcat(rhs[0] / Jd[0], rhs[1] / Jd[1], rhs[2] / Jd[2])
    return ca.vertcat(v, quat_rate(q, w), dv, dw)


def double_integrator_dynamics(x, u):
    """x' = [v, u] of the double integrator."""
    return ca.vertcat(x[3:6], u)


def nominal(cfg: Config):
    """The config's nominal model as a function (x, u) -> x'."""
    if cfg.model == "double_integrator":
        return double_integrator_dynamics
    return lambda x, u: nominal_dynamics(x, u, cfg.airframe)


def features(x, u, res: ResidualConfig, model: str = "quadrotor"):
    """The network's input z = phi(x, u), the named blocks concatenated in config order."""
    if model == "double_integrator":
        blocks = {"p": x[0:3], "v_world": x[3:6], "a_cmd": u}
        return ca.vertcat(*[blocks[name] for name in res.inputs])
    p, q, v, w = split_state(x)
    parts = []
    for name in res.inputs:
        if name == "v_body":
            parts.append(ca.mtimes(quat_to_rot(q).T, v))
        elif name == "v_world":
            parts.append(v)
        elif name == "w":
            parts.append(w)
        elif name == "q":
            parts.append(q)
        elif name == "u":
            parts.append(u)
        else:  # pragma: no cover - validated by ResidualConfig
            raise KeyError(name)
    return ca.vertcat(*parts)


def apply_output(xdot, x, y, res: ResidualConfig, model: str = "quadrotor"):
    """Add the network output y to x' through the output map of the configured blocks."""
    if model == "double_integrator":  # the only block is a_world (checked by Config)
        return ca.vertcat(xdot[0:3], xdot[3:6] + y[0:3])
    p, q, v, w = split_state(x)
    dp, dq, dv, dw = split_state(xdot)
    off = 0
    for name in res.outputs:
        n = OUTPUT_BLOCKS[name]
        yb = y[off : off + n]
        off += n
        if name == "a_body":
            dv = dv + ca.mtimes(quat_to_rot(q), yb)
        elif name == "a_world":
            dv = dv + yb
        elif name == "alpha_body":
            dw = dw + yb
    return ca.vertcat(dp, dq, dv, dw)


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
    return sum(FEATURE_BLOCKS[b] for b in res.inputs)
