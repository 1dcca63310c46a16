"""The public model interface: how a vehicle is described to the compiler.

A :class:`Model` is plain data (after acados's ``AcadosModel``): the state and input blocks, the
continuous dynamics as CasADi expressions of ``(x, u, p)``, the named feature blocks a residual
network may read (:class:`Feature`) and the output blocks it may write (:class:`Output`: which
state derivative, in which frame), the rest state and input, default weights and bounds, and
optionally a unit quaternion the solver keeps normalised and the index of the body rates.

The built-in models (``quadrotor``, ``double_integrator``) are written with this class, exactly as
a user's model file is (``model = "file:car.py"`` in the config; see :func:`load_model_file`).

Parameters: ``p`` is a dict from the model's parameter names to their values.  A fixed parameter
arrives as a Python float (a scalar) or a ``casadi.DM`` column (a vector); a run-time parameter
(config ``[parameters] runtime = [...]``) as a ``casadi.SX`` symbol of the same size, which stays a
symbol in the generated C.  Write the dynamics with CasADi arithmetic and element access
(``p["mass"]``, ``p["rotor_x"][i]``) and both work.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from .errors import ConfigError, ModelError


class _LazyCasadi:
    """``casadi``, imported on first use: ``import nmpcgen`` and the runtime import no CasADi."""

    def __getattr__(self, name):
        import casadi

        return getattr(casadi, name)


ca = _LazyCasadi()

FRAMES = ("world", "body")


@dataclass(frozen=True)
class Feature:
    """An input block of the residual network: ``z_block = fn(x, u, p)`` (``size`` values)."""

    size: int
    fn: Callable
    doc: str = ""


@dataclass(frozen=True)
class Output:
    """An output block of the residual network: ``size`` values added to the derivative of the
    state block ``state`` (``x'[state] += y`` in frame ``world``, ``x'[state] += R(x) y`` in frame
    ``body``, with the model's ``rotation``: the body-to-world rotation matrix)."""

    size: int
    state: str
    frame: str = "world"
    doc: str = ""


@dataclass(frozen=True)
class Expression:
    """A path constraint of the model's own, ``fn(x, u, p, c) <= 0`` (``size`` rows), that a config
    switches on with ``[[constraints]] kind = "expression"``, ``function = "<its name>"``.  ``c``
    is a dict of the constraint's parameters (``params``: name -> default number or list; each
    becomes a run-time constraint parameter, so it can move without a rebuild); ``p`` holds the
    model's parameters at their nominal values.  At node N the input is 0."""

    size: int
    fn: Callable
    params: Mapping[str, Any] = field(default_factory=dict)
    doc: str = ""


@dataclass
class Model:
    """A nominal vehicle model (see the module docstring).

    ``states`` and ``inputs``: sequences of ``(name, size)`` blocks in order.  ``dynamics(x, u, p)``
    returns ``x'`` (an ``nx`` column).  ``parameters``: name -> nominal value (a number or a list
    of numbers); ``positive``: the names among them whose values must be > 0 (a mass, an inertia, a
    time constant: checked on the nominal values and on every run-time ``set_parameters``, in Python and
    in the generated C).  ``quaternion``, ``rates``, ``position``, ``velocity``: names of state blocks (sizes
    4, 3, 3, 3) or None.  ``rotation(x)``: the 3 x 3 body-to-world rotation, needed by outputs in
    frame ``body``.  ``residual``: the default ``(inputs, outputs)`` block names.  ``constraints``:
    name -> :class:`Expression`, the model's own path constraints a config may name."""

    name: str
    states: Sequence
    inputs: Sequence
    dynamics: Callable
    x_rest: Sequence
    u_rest: Sequence
    Q: Sequence
    R: Sequence
    u_min: Sequence
    u_max: Sequence
    parameters: Mapping[str, Any] = field(default_factory=dict)
    positive: Sequence[str] = ()
    features: Mapping[str, Feature] = field(default_factory=dict)
    outputs: Mapping[str, Output] = field(default_factory=dict)
    residual: tuple = ((), ())
    quaternion: str | None = None
    rates: str | None = None
    position: str | None = None
    velocity: str | None = None
    rotation: Callable | None = None
    doc: str = ""
    rest_input: str = "the rest input"
    constraints: Mapping[str, Expression] = field(default_factory=dict)

    # sizes and indices ------------------------------------------------------------------------
    @property
    def nx(self) -> int:
        return sum(n for _, n in self.states)

    @property
    def nu(self) -> int:
        return sum(n for _, n in self.inputs)

    def state_slice(self, name: str) -> slice:
        off = 0
        for b, n in self.states:
            if b == name:
                return slice(off, off + n)
            off += n
        raise KeyError(name)

    def _index(self, name):
        return None if name is None else self.state_slice(name).start

    @property
    def quat_index(self) -> int | None:
        return self._index(self.quaternion)

    @property
    def rate_index(self) -> int | None:
        return self._index(self.rates)

    @property
    def p_index(self) -> int | None:
        return self._index(self.position)

    @property
    def v_index(self) -> int | None:
        return self._index(self.velocity)

    def parameter_size(self, name: str) -> int:
        v = self.parameters[name]
        return 1 if isinstance(v, (int, float)) else len(v)

    # expressions ------------------------------------------------------------------------------
    def parameter_values(self, runtime: Mapping[str, Any] | None = None) -> dict:
        """The ``p`` dict: fixed parameters as floats / DM columns, the names in ``runtime`` as the
        given CasADi expressions."""
        out = {}
        for k, v in self.parameters.items():
            if runtime and k in runtime:
                out[k] = runtime[k]
            elif isinstance(v, (int, float)):
                out[k] = float(v)
            else:
                out[k] = ca.DM([float(e) for e in v])
        return out

    def feature_expr(self, x, u, p, names) -> Any:
        """z = phi(x, u, p): the named feature blocks concatenated in the given order."""
        return ca.vertcat(*[self.features[n].fn(x, u, p) for n in names])

    def apply_output(self, xdot, x, y, names):
        """x' plus the network output y through the named output blocks (in order)."""
        parts = {}
        off = 0
        for n in names:
            o = self.outputs[n]
            yb = y[off : off + o.size]
            off += o.size
            add = ca.mtimes(self.rotation(x), yb) if o.frame == "body" else yb
            parts[o.state] = add if o.state not in parts else parts[o.state] + add
        blocks = []
        start = 0
        for b, n in self.states:
            seg = xdot[start : start + n]
            if b in parts:
                seg = seg + parts[b]
            blocks.append(seg)
            start += n
        return ca.vertcat(*blocks)

    def constraint_expr(self, name: str, x, u, c: Mapping[str, Any] | None = None, where: str = "model"):
        """h = constraints[name].fn(x, u, p, c) (p: nominal parameters; c: the expression's parameter
        dict, default its defaults), checked: a CasADi column of the declared size, no run-time
        symbol other than x, u and c, finite at rest (x_rest, u_rest, default c)."""
        e = self.constraints[name]
        c0 = {
            k: ca.DM([float(v)] if isinstance(v, (int, float)) else [float(t) for t in v]) for k, v in e.params.items()
        }
        cc = c0 if c is None else c
        try:
            h = e.fn(x, u, self.parameter_values(), cc)
        except Exception as exc:  # the user's code: report what it raised
            raise ModelError(
                f"{where}: constraints.{name}(x, u, p, c) raised {type(exc).__name__}: {exc} (c has "
                f"{sorted(e.params) or 'no keys'})"
            ) from None
        if isinstance(h, (int, float)) and not isinstance(h, bool):
            h = ca.DM([float(h)])
        if not isinstance(h, (ca.SX, ca.MX, ca.DM)) or h.shape != (e.size, 1):
            raise ModelError(
                f"{where}: constraints.{name}: expected a CasADi column of {e.size} (its size), got "
                f"{getattr(h, 'shape', type(h).__name__)}"
            )
        if isinstance(h, ca.SX):
            allowed = ca.vertcat(*[ca.vec(v) for v in [x, u, *cc.values()] if isinstance(v, ca.SX)])
            free = [str(v) for v in ca.symvar(h) if not ca.depends_on(v, allowed)]
            if free:
                raise ModelError(
                    f"{where}: constraints.{name}: depends on symbols other than x, u and its parameters c: {free}"
                )
        if c is None:
            hf = ca.Function("h0", [x, u], [h])
            rest = hf(ca.DM(list(self.x_rest)), ca.DM(list(self.u_rest))).full().ravel()
            bad = [i for i, v in enumerate(rest) if not math.isfinite(v)]
            if bad:
                raise ModelError(
                    f"{where}: constraints.{name} at rest (x_rest, u_rest, default parameters): h[{bad[0]}] is "
                    f"{float(rest[bad[0]])!r}; expected finite values"
                )
        return h

    # checks -------------------------------------------------------------------------------------
    def check(self, where: str = "model") -> "Model":
        """Validate the description; raises :class:`ModelError` naming the part, the value and what
        is allowed."""

        def err(part, msg):
            raise ModelError(f"{where}: {part}: {msg}")

        for key in ("states", "inputs"):
            blocks = getattr(self, key)
            if isinstance(blocks, (str, bytes)) or not isinstance(blocks, Sequence) or not blocks:
                err(key, f"expected a non-empty list of (name, size) pairs, got {blocks!r}")
            seen = set()
            for i, b in enumerate(blocks):
                if (
                    not isinstance(b, (tuple, list))
                    or len(b) != 2
                    or not isinstance(b[0], str)
                    or isinstance(b[1], bool)
                    or not isinstance(b[1], int)
                    or b[1] < 1
                ):
                    err(f"{key}[{i}]", f"expected a (name, size >= 1) pair, got {b!r}")
                if b[0] in seen:
                    err(f"{key}[{i}]", f"block name {b[0]!r} repeats")
                seen.add(b[0])
        nx, nu = self.nx, self.nu
        for key, n in (("x_rest", nx), ("Q", nx), ("u_rest", nu), ("R", nu), ("u_min", nu), ("u_max", nu)):
            v = getattr(self, key)
            if not isinstance(v, (list, tuple)) or len(v) != n:
                err(key, f"expected a list of {n} numbers, got {v!r}")
            for i, e in enumerate(v):
                if isinstance(e, bool) or not isinstance(e, (int, float)) or not math.isfinite(e):
                    err(f"{key}[{i}]", f"expected a finite number, got {e!r}")
        if not callable(self.dynamics):
            err("dynamics", f"expected a function (x, u, p) -> x', got {self.dynamics!r}")
        names = {b for b, _ in self.states}
        sizes = dict(self.states)
        for key, size in (("quaternion", 4), ("rates", 3), ("position", 3), ("velocity", 3)):
            v = getattr(self, key)
            if v is not None and (v not in names or sizes[v] != size):
                err(
                    key,
                    f"expected the name of a state block of size {size} or None, got {v!r}; "
                    f"state blocks are {list(self.states)!r}",
                )
        if not isinstance(self.parameters, Mapping):
            err("parameters", f"expected a table name -> number or list, got {self.parameters!r}")
        for k, v in self.parameters.items():
            if not isinstance(k, str) or not k.isidentifier() or _finite_numbers(v) is None:
                err(f"parameters.{k}", f"expected a finite number or a non-empty list of them, got {v!r}")
        if isinstance(self.positive, str) or not isinstance(self.positive, (list, tuple)):
            err("positive", f"expected a list of parameter names, got {self.positive!r}")
        for k in self.positive:
            if k not in self.parameters:
                err("positive", f"{k!r} is not a parameter; parameters are {sorted(self.parameters)!r}")
            if any(e <= 0 for e in _finite_numbers(self.parameters[k])):
                err(f"parameters.{k}", f"expected values > 0 (it is listed in positive), got {self.parameters[k]!r}")
        for k, f in self.features.items():
            if (
                not isinstance(f, Feature)
                or isinstance(f.size, bool)
                or not isinstance(f.size, int)
                or f.size < 1
                or not callable(f.fn)
            ):
                err(f"features.{k}", f"expected nmpcgen.vehicle.Feature(size >= 1, fn), got {f!r}")
        for k, o in self.outputs.items():
            if not isinstance(o, Output) or isinstance(o.size, bool) or not isinstance(o.size, int) or o.size < 1:
                err(f"outputs.{k}", f"expected nmpcgen.vehicle.Output(size >= 1, state, frame), got {o!r}")
            if o.state not in names or sizes[o.state] != o.size:
                err(
                    f"outputs.{k}.state",
                    f"expected a state block of size {o.size}, got {o.state!r}; state blocks are {list(self.states)!r}",
                )
            if o.frame not in FRAMES:
                err(f"outputs.{k}.frame", f"expected one of {list(FRAMES)}, got {o.frame!r}")
            if o.frame == "body" and self.rotation is None:
                err(f"outputs.{k}.frame", "frame 'body' needs the model's rotation(x) (body-to-world), which is None")
        if not isinstance(self.constraints, Mapping):
            err("constraints", f"expected a table name -> nmpcgen.vehicle.Expression, got {self.constraints!r}")
        for k, e in self.constraints.items():
            if (
                not isinstance(k, str)
                or not isinstance(e, Expression)
                or isinstance(e.size, bool)
                or not isinstance(e.size, int)
                or e.size < 1
                or not callable(e.fn)
                or not isinstance(e.params, Mapping)
            ):
                err(f"constraints.{k}", f"expected nmpcgen.vehicle.Expression(size >= 1, fn, params), got {e!r}")
            for pk, pv in e.params.items():
                if not isinstance(pk, str) or not pk.isidentifier() or _finite_numbers(pv) is None:
                    err(
                        f"constraints.{k}.params.{pk}",
                        f"expected a finite number or a non-empty list of them, got {pv!r}",
                    )
        ins, outs = self.residual
        for key, blocks, offered in (
            ("residual[0] (inputs)", ins, self.features),
            ("residual[1] (outputs)", outs, self.outputs),
        ):
            for b in blocks:
                if b not in offered:
                    err(key, f"unknown block {b!r}; expected one of {sorted(offered)}")
        return self

    def check_expressions(self, where: str = "model") -> None:
        """Evaluate the dynamics and the features symbolically and at rest: sizes and finiteness."""
        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", self.nu)
        p = self.parameter_values()
        try:
            xd = self.dynamics(x, u, p)
        except Exception as exc:  # the user's code: report what it raised
            raise ModelError(f"{where}: dynamics(x, u, p) raised {type(exc).__name__}: {exc}") from None
        if not isinstance(xd, (ca.SX, ca.MX, ca.DM)) or xd.shape != (self.nx, 1):
            shape = getattr(xd, "shape", type(xd).__name__)
            raise ModelError(f"{where}: dynamics(x, u, p): expected a CasADi column of {self.nx} (nx), got {shape}")
        f = ca.Function("f", [x, u], [xd])
        rest = f(ca.DM(list(self.x_rest)), ca.DM(list(self.u_rest)))
        bad = [i for i, v in enumerate(rest.full().ravel()) if not math.isfinite(v)]
        if bad:
            raise ModelError(
                f"{where}: dynamics at rest (x_rest, u_rest): x'[{bad[0]}] is "
                f"{float(rest[bad[0]])!r}; expected finite values"
            )
        for k, feat in self.features.items():
            try:
                z = feat.fn(x, u, p)
            except Exception as exc:
                raise ModelError(f"{where}: features.{k}(x, u, p) raised {type(exc).__name__}: {exc}") from None
            if not isinstance(z, (ca.SX, ca.MX, ca.DM)) or z.shape != (feat.size, 1):
                raise ModelError(
                    f"{where}: features.{k}: expected a CasADi column of {feat.size}, got "
                    f"{getattr(z, 'shape', type(z).__name__)}"
                )
        for k in self.constraints:
            self.constraint_expr(k, x, u, where=where)
        if self.rotation is not None and any(o.frame == "body" for o in self.outputs.values()):
            Rm = self.rotation(x)
            if getattr(Rm, "shape", None) != (3, 3):
                raise ModelError(
                    f"{where}: rotation(x): expected a 3 x 3 CasADi matrix, got "
                    f"{getattr(Rm, 'shape', type(Rm).__name__)}"
                )


# ---------------------------------------------------------------------------------------------
# The built-in models


def _finite_numbers(v) -> list | None:
    """The values of a parameter (a finite number, or a non-empty list or tuple of them) as a list, or
    None when ``v`` is not one (a bool is not a number here)."""
    vals = [v] if isinstance(v, (int, float)) and not isinstance(v, bool) else v
    if (
        not isinstance(vals, (list, tuple))
        or not vals
        or any(isinstance(e, bool) or not isinstance(e, (int, float)) or not math.isfinite(e) for e in vals)
    ):
        return None
    return list(vals)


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


def _el(v, i):
    """Element i of a parameter: a float for a fixed vector (keeps the graph as before), else SX."""
    return float(v[i]) if isinstance(v, ca.DM) else v[i]


def _is_zero(v) -> bool:
    return isinstance(v, ca.DM) and not any(float(e) for e in v.full().ravel())


def quadrotor_dynamics(x, u, p):
    """x' of the rotor-thrust quadrotor (paper Eq. 6), any number of rotors, with an optional
    external world-frame force ``f_ext``."""
    q, v, w = x[3:7], x[7:10], x[10:13]
    n = u.shape[0]
    T = p["max_thrust"] * u
    R = quat_to_rot(q)
    thrust = ca.sum1(T)
    mass, g = p["mass"], p["gravity"]
    dv = ca.mtimes(R, ca.vertcat(0, 0, thrust / mass)) - ca.vertcat(0, 0, g)
    if not _is_zero(p["f_ext"]):
        dv = dv + p["f_ext"] / mass
    ry, rx, yc = p["rotor_y"], p["rotor_x"], p["yaw_coeff"]
    tau = ca.vertcat(
        sum(T[i] * _el(ry, i) for i in range(n)),
        -sum(T[i] * _el(rx, i) for i in range(n)),
        sum(T[i] * _el(yc, i) for i in range(n)),
    )
    Jd = p["inertia"]
    J0, J1, J2 = _el(Jd, 0), _el(Jd, 1), _el(Jd, 2)
    Jw = ca.vertcat(J0 * w[0], J1 * w[1], J2 * w[2])
    rhs = tau - ca.cross(w, Jw)
    dw = ca.vertcat(rhs[0] / J0, rhs[1] / J1, rhs[2] / J2)
    return ca.vertcat(v, quat_rate(q, w), dv, dw)


def _rot_of_state(x):
    return quat_to_rot(x[3:7])


QUAD_FEATURES_DOC = {
    "v_body": "body-frame linear velocity R(q)^T v",
    "v_world": "world-frame linear velocity v",
    "w": "body rates",
    "q": "attitude quaternion (w, x, y, z)",
    "u": "the inputs",
}


def quadrotor(airframe) -> Model:
    """The rotor-thrust quadrotor (or multirotor) of an :class:`nmpcgen.config.Airframe`."""
    n = len(airframe.rotor_x)
    return Model(
        name="quadrotor",
        doc="x = [p, q (w,x,y,z), v (world), w (body rates)], u = 4 normalised rotor thrusts"
        if n == 4
        else f"x = [p, q (w,x,y,z), v (world), w (body rates)], u = {n} normalised rotor thrusts",
        states=(("p", 3), ("q", 4), ("v", 3), ("w", 3)),
        inputs=(("thrust", n),),
        dynamics=quadrotor_dynamics,
        parameters=dict(
            mass=airframe.mass,
            inertia=list(airframe.inertia),
            rotor_x=list(airframe.rotor_x),
            rotor_y=list(airframe.rotor_y),
            yaw_coeff=list(airframe.yaw_coeff),
            max_thrust=airframe.max_thrust,
            gravity=airframe.gravity,
            f_ext=[0.0, 0.0, 0.0],
        ),
        positive=("mass", "inertia", "max_thrust"),
        features={
            "v_body": Feature(
                3, lambda x, u, p: ca.mtimes(quat_to_rot(x[3:7]).T, x[7:10]), QUAD_FEATURES_DOC["v_body"]
            ),
            "v_world": Feature(3, lambda x, u, p: x[7:10], QUAD_FEATURES_DOC["v_world"]),
            "w": Feature(3, lambda x, u, p: x[10:13], QUAD_FEATURES_DOC["w"]),
            "q": Feature(4, lambda x, u, p: x[3:7], QUAD_FEATURES_DOC["q"]),
            "u": Feature(n, lambda x, u, p: u, "normalised rotor thrusts"),
        },
        outputs={
            "a_body": Output(3, "v", "body", "body-frame linear acceleration: v' += R(q) y"),
            "a_world": Output(3, "v", "world", "world-frame linear acceleration: v' += y"),
            "alpha_body": Output(3, "w", "world", "angular acceleration: w' += y"),
        },
        x_rest=(0.0, 0.0, 0.0, 1.0) + (0.0,) * 9,
        u_rest=(airframe.mass * airframe.gravity / (n * airframe.max_thrust),) * n,
        Q=(10.0, 10.0, 10.0, 0.1, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05),
        R=(0.1,) * n,
        u_min=(0.0,) * n,
        u_max=(1.0,) * n,
        residual=(("v_body",), ("a_body",)),
        quaternion="q",
        rates="w",
        position="p",
        velocity="v",
        rotation=_rot_of_state,
        rest_input="hover thrust",
    )


def double_integrator() -> Model:
    """x = [p, v] (world), u = commanded acceleration: p' = v, v' = u (the paper's Table II model)."""
    return Model(
        name="double_integrator",
        doc="x = [p, v] (world), u = commanded acceleration a_cmd (m/s^2): p' = v, v' = u (the paper's Table II model)",
        states=(("p", 3), ("v", 3)),
        inputs=(("a_cmd", 3),),
        dynamics=lambda x, u, p: ca.vertcat(x[3:6], u),
        features={
            "p": Feature(3, lambda x, u, p: x[0:3], "world-frame position"),
            "v_world": Feature(3, lambda x, u, p: x[3:6], "world-frame velocity"),
            "a_cmd": Feature(3, lambda x, u, p: u, "commanded acceleration (the input)"),
        },
        outputs={"a_world": Output(3, "v", "world", "world-frame acceleration: v' += y")},
        x_rest=(0.0,) * 6,
        u_rest=(0.0,) * 3,
        Q=(10.0, 10.0, 10.0, 0.05, 0.05, 0.05),
        R=(0.1,) * 3,
        u_min=(-20.0,) * 3,
        u_max=(20.0,) * 3,
        residual=(("v_world",), ("a_world",)),
        position="p",
        velocity="v",
        rest_input="zero acceleration",
    )


def ctbr_dynamics(x, u, p):
    """x' of the collective-thrust + body-rate quadrotor: u = [c, w_cmd (3)], c the collective thrust
    normalised to [0, 1] of ``max_collective``; with a rate state (nx = 13) the body rates follow
    the commands with the first-order time constant ``rate_time_constant``, else w = w_cmd."""
    q, v = x[3:7], x[7:10]
    c, wc = u[0], u[1:4]
    mass, g = p["mass"], p["gravity"]
    dv = ca.mtimes(quat_to_rot(q), ca.vertcat(0, 0, p["max_collective"] * c / mass)) - ca.vertcat(0, 0, g)
    if not _is_zero(p["f_ext"]):
        dv = dv + p["f_ext"] / mass
    if x.shape[0] == 13:
        w = x[10:13]
        return ca.vertcat(v, quat_rate(q, w), dv, (wc - w) / p["rate_time_constant"])
    return ca.vertcat(v, quat_rate(q, wc), dv)


def quadrotor_ctbr(airframe, ctbr) -> Model:
    """Collective thrust + body rates (as PX4 / Betaflight take them) of a multirotor airframe;
    ``ctbr``: :class:`nmpcgen.config.CtbrConfig` (rate time constant and rate bounds)."""
    n = len(airframe.rotor_x)
    tau = ctbr.rate_time_constant
    with_w = tau > 0
    states = (("p", 3), ("q", 4), ("v", 3)) + ((("w", 3),) if with_w else ())
    nx = 13 if with_w else 10
    rb = tuple(ctbr.rate_max)
    params = dict(
        mass=airframe.mass, max_collective=n * airframe.max_thrust, gravity=airframe.gravity, f_ext=[0.0, 0.0, 0.0]
    )
    if with_w:
        params["rate_time_constant"] = tau
    feats = {
        "v_body": Feature(3, lambda x, u, p: ca.mtimes(quat_to_rot(x[3:7]).T, x[7:10]), QUAD_FEATURES_DOC["v_body"]),
        "v_world": Feature(3, lambda x, u, p: x[7:10], QUAD_FEATURES_DOC["v_world"]),
        "q": Feature(4, lambda x, u, p: x[3:7], QUAD_FEATURES_DOC["q"]),
        "u": Feature(4, lambda x, u, p: u, "the inputs: normalised collective thrust and body-rate commands"),
    }
    outs = {
        "a_body": Output(3, "v", "body", "body-frame linear acceleration: v' += R(q) y"),
        "a_world": Output(3, "v", "world", "world-frame linear acceleration: v' += y"),
    }
    if with_w:
        feats["w"] = Feature(3, lambda x, u, p: x[10:13], QUAD_FEATURES_DOC["w"])
        outs["alpha_body"] = Output(3, "w", "world", "angular acceleration: w' += y")
    rate_doc = f"w' = (w_cmd - w) / {tau:g} s" if with_w else "w = w_cmd"
    return Model(
        name="quadrotor_ctbr",
        doc=f"x = [p, q (w,x,y,z), v (world){', w (body rates)' if with_w else ''}], u = [collective thrust "
        f"normalised to [0, 1] of {n} x max_thrust, body-rate commands (3, rad/s)], {rate_doc}",
        states=states,
        inputs=(("collective", 1), ("rates", 3)),
        dynamics=ctbr_dynamics,
        parameters=params,
        positive=("mass", "max_collective") + (("rate_time_constant",) if with_w else ()),
        features=feats,
        outputs=outs,
        x_rest=(0.0, 0.0, 0.0, 1.0) + (0.0,) * (nx - 4),
        u_rest=(airframe.mass * airframe.gravity / (n * airframe.max_thrust), 0.0, 0.0, 0.0),
        Q=(10.0, 10.0, 10.0, 0.1, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05) + ((0.05,) * 3 if with_w else ()),
        R=(0.4, 0.2, 0.2, 0.2),
        u_min=(0.0,) + tuple(-r for r in rb),
        u_max=(1.0,) + rb,
        residual=(("v_body",), ("a_body",)),
        quaternion="q",
        rates="w" if with_w else None,
        position="p",
        velocity="v",
        rotation=_rot_of_state,
        rest_input="hover thrust, zero rates",
    )


#: Built-in model names -> does the model read the config's [airframe] table.
BUILTIN = {"quadrotor": True, "quadrotor_ctbr": True, "double_integrator": False}
FILE_PREFIX = "file:"


def load_model_file(path, where: str = "model") -> Model:
    """Import a user's model file: it defines ``model()`` returning a :class:`Model` (or a module
    attribute ``MODEL``).  Errors name the file and what is missing."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(
            f"{where}: model file {str(path)!r} not found; expected a Python file that defines "
            f"model() -> nmpcgen.vehicle.Model"
        )
    mod_name = f"nmpcgen_user_model_{abs(hash(str(path.resolve())))}"
    spec = importlib.util.spec_from_file_location(mod_name, path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except Exception as exc:
        raise ModelError(f"{where}: model file {str(path)!r} failed to import: {type(exc).__name__}: {exc}") from None
    finally:
        sys.modules.pop(mod_name, None)
    if hasattr(module, "model") and callable(module.model):
        try:
            m = module.model()
        except Exception as exc:
            raise ModelError(f"{where}: {path}: model() raised {type(exc).__name__}: {exc}") from None
    elif hasattr(module, "MODEL"):
        m = module.MODEL
    else:
        raise ModelError(
            f"{where}: model file {str(path)!r} defines neither model() nor MODEL; expected "
            f"model() -> nmpcgen.vehicle.Model"
        )
    if not isinstance(m, Model):
        raise ModelError(f"{where}: {path}: model() returned {type(m).__name__}; expected nmpcgen.vehicle.Model")
    m.check(f"{where} ({path})")
    m.check_expressions(f"{where} ({path})")
    return m


def resolve(model: str, airframe, base_dir=None, ctbr=None) -> Model:
    """The Model a config names: a built-in, or ``file:PATH`` (relative to ``base_dir``)."""
    if isinstance(model, str) and model.startswith(FILE_PREFIX):
        rel = model[len(FILE_PREFIX) :]
        if not rel:
            raise ConfigError(f"model: value {model!r} names no file; expected 'file:PATH' (relative to the config)")
        path = Path(rel)
        if not path.is_absolute() and base_dir is not None:
            path = Path(base_dir) / path
        return load_model_file(path, "model")
    if model == "quadrotor":
        return quadrotor(airframe)
    if model == "double_integrator":
        return double_integrator()
    if model == "quadrotor_ctbr":
        if ctbr is None:
            from .config import CtbrConfig

            ctbr = CtbrConfig()
        return quadrotor_ctbr(airframe, ctbr)
    raise ConfigError(
        f"model: unknown nominal model {model!r}; expected one of {sorted(BUILTIN)} or "
        f"'file:PATH' (a Python model file relative to the config)"
    )
