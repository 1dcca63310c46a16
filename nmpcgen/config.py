"""Validated configuration of one solver, read from TOML.

A config has four tables besides the solver's ``name`` and its nominal ``model``::

    name = "quad"
    model = "quadrotor"       # or "double_integrator" (see MODELS)
    [airframe]   mass, inertia, rotor_x, rotor_y, yaw_coeff, max_thrust, gravity  (quadrotor only)
    [ocp]        N, dt, Q, R, Q_terminal, u_min, u_max, rate_bound (optional, quadrotor only)
    [residual]   inputs, outputs, order
    [qp]         max_iter, warm_start, quat_tol, fallback, solver, presolve
    [[constraints]]  kind, its parameters, name, nodes, soft, l1, l2 (see nmpcgen.constraints)
    [parameters] runtime: model parameters kept as symbols in the C, set at run time
    [robust]     attitude_error, position_clamp, lm, iterate_step, jump_iterations, jump_threshold (safeguards)

The state and input sizes, the feature and output blocks a residual may use and the defaults of
``[ocp]`` and ``[residual]`` come from the model (:data:`MODELS`).

Every value is checked when the config is built; an error names the field (``ocp.N``), the value
given and what is allowed.  Unknown keys are errors, never ignored.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from . import vehicle
from .errors import ConfigError

#: State and input sizes of the quadrotor (the default model).
NX = 13
NU = 4

#: Input feature blocks a residual network can see, with their sizes.  Each is a function of the
#: state and input, kept symbolic and exact in CasADi (see :mod:`nmpcgen.model`); which blocks a
#: model offers is in :data:`MODELS`.
FEATURE_BLOCKS = {
    "v_body": 3,  # body-frame linear velocity R(q)^T v
    "v_world": 3,  # world-frame linear velocity v
    "w": 3,  # body rates
    "q": 4,  # attitude quaternion (w, x, y, z)
    "u": 4,  # normalised rotor thrusts
    "p": 3,  # world-frame position (double integrator)
    "a_cmd": 3,  # commanded acceleration (the double integrator's input)
}
#: Output targets of a residual and where they enter x'.
OUTPUT_BLOCKS = {
    "a_body": 3,  # body-frame linear acceleration: v' += R(q) y
    "a_world": 3,  # world-frame linear acceleration: v' += y
    "alpha_body": 3,  # angular acceleration: w' += y
}


@dataclass(frozen=True)
class ModelSpec:
    """A nominal model's fixed facts, derived from its :class:`nmpcgen.vehicle.Model`: sizes, where
    position and world velocity sit in the state, the rest state and input (the iterate after
    ``reset``, the ``hover`` fallback), the blocks a residual may use and their sizes, and the
    model's defaults for ``[ocp]`` and ``[residual]``."""

    nx: int
    nu: int
    doc: str
    p_index: int | None  # x[p_index : p_index + 3] = world position
    v_index: int | None  # x[v_index : v_index + 3] = world velocity
    x_rest: tuple  # state at rest at the origin
    features: tuple  # feature blocks this model offers
    outputs: tuple  # output blocks this model offers
    Q: tuple
    R: tuple
    u_min: tuple
    u_max: tuple
    residual: tuple  # default (inputs, outputs)
    quaternion: int | None = None  # index of q_w of a unit quaternion in x, if any
    rate_index: int | None = None  # x[rate_index : rate_index + 3] = body rates (ocp.rate_bound), if any
    u_rest: tuple = ()
    feature_sizes: tuple = ()  # (name, size) of every offered feature block
    output_sizes: tuple = ()  # (name, size) of every offered output block
    output_targets: tuple = ()  # (name, state block) of every offered output block
    name: str = ""
    rest_input: str = "the rest input"
    parameters: tuple = ()  # (name, size) of the model's parameters, in order

    @classmethod
    def of(cls, m) -> "ModelSpec":
        """The facts of a :class:`nmpcgen.vehicle.Model`."""
        return cls(
            nx=m.nx,
            nu=m.nu,
            doc=m.doc,
            p_index=m.p_index,
            v_index=m.v_index,
            x_rest=tuple(m.x_rest),
            features=tuple(m.features),
            outputs=tuple(m.outputs),
            Q=tuple(m.Q),
            R=tuple(m.R),
            u_min=tuple(m.u_min),
            u_max=tuple(m.u_max),
            residual=(tuple(m.residual[0]), tuple(m.residual[1])),
            quaternion=m.quat_index,
            rate_index=m.rate_index,
            u_rest=tuple(float(v) for v in m.u_rest),
            feature_sizes=tuple((k, f.size) for k, f in m.features.items()),
            output_sizes=tuple((k, o.size) for k, o in m.outputs.items()),
            output_targets=tuple((k, o.state) for k, o in m.outputs.items()),
            name=m.name,
            rest_input=m.rest_input,
            parameters=tuple((k, m.parameter_size(k)) for k in m.parameters),
        )


NAME_RE = re.compile(r"[a-z][a-z0-9_]{0,31}\Z")  # \Z: "$" would accept a trailing newline
C_KEYWORDS = {
    "auto",
    "break",
    "case",
    "char",
    "const",
    "continue",
    "default",
    "do",
    "double",
    "else",
    "enum",
    "extern",
    "float",
    "for",
    "goto",
    "if",
    "inline",
    "int",
    "long",
    "register",
    "restrict",
    "return",
    "short",
    "signed",
    "sizeof",
    "static",
    "struct",
    "switch",
    "typedef",
    "union",
    "unsigned",
    "void",
    "volatile",
    "while",
    "main",
}


def _where(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def _check_keys(table: Mapping[str, Any], allowed, prefix: str) -> None:
    if not isinstance(table, Mapping):
        raise ConfigError(f"{prefix or 'config'}: expected a table, got {type(table).__name__} {table!r}")
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ConfigError(
            f"{_where(prefix, unknown[0])}: unknown key (value {table[unknown[0]]!r}); "
            f"allowed keys in [{prefix or 'top level'}] are {', '.join(sorted(allowed))}"
        )


def _number(value, where: str, *, lo=None, hi=None, lo_open=False, hi_open=False, integer=False) -> float:
    """``value`` as a finite float (or int) in the range; ConfigError naming ``where`` otherwise (the config's and
    the ``[[constraints]]`` tables' one check of a number)."""
    kind = "an integer" if integer else "a number"
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not isinstance(value, int)):
        raise ConfigError(f"{where}: expected {kind}, got {type(value).__name__} {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{where}: expected a finite number, got {value!r}")
    bad = (lo is not None and (value <= lo if lo_open else value < lo)) or (
        hi is not None and (value >= hi if hi_open else value > hi)
    )
    if bad:
        rng = (
            f"{'(' if lo_open else '['}{lo if lo is not None else '-inf'}, "
            f"{hi if hi is not None else 'inf'}{')' if hi_open else ']'}"
        )
        raise ConfigError(f"{where}: value {value!r} is out of range; expected {kind} in {rng}")
    return int(value) if integer else float(value)


def _vector(value, where: str, n: int, **kw) -> tuple:
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{where}: expected a list of {n} numbers, got {type(value).__name__} {value!r}")
    if len(value) != n:
        raise ConfigError(f"{where}: expected a list of {n} numbers, got {len(value)}: {list(value)!r}")
    return tuple(_number(v, f"{where}[{i}]", **kw) for i, v in enumerate(value))


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Airframe:
    """Multirotor parameters (docs/design.md, "The nominal models").  Rotor i sits at (rotor_x[i], rotor_y[i]) in the body
    frame and produces ``max_thrust * u[i]`` newtons along body z and ``yaw_coeff[i]`` newton-metres
    of yaw torque per newton.  Any number of rotors >= 4 (the three vectors of equal length); the
    input size follows."""

    mass: float = 1.0
    inertia: tuple = (0.03, 0.03, 0.06)
    rotor_x: tuple = (0.1662, -0.1662, -0.1662, 0.1662)
    rotor_y: tuple = (-0.1662, -0.1662, 0.1662, 0.1662)
    yaw_coeff: tuple = (-0.013, 0.013, -0.013, 0.013)
    max_thrust: float = 20.0
    gravity: float = 9.81

    def __post_init__(self):
        p = "airframe"
        object.__setattr__(self, "mass", _number(self.mass, f"{p}.mass", lo=0, lo_open=True))
        object.__setattr__(self, "inertia", _vector(self.inertia, f"{p}.inertia", 3, lo=0, lo_open=True))
        rx = self.rotor_x
        if not isinstance(rx, (list, tuple)) or len(rx) < 4:
            raise ConfigError(f"{p}.rotor_x: expected a list of at least 4 numbers (one per rotor), got {rx!r}")
        n = len(rx)
        for k in ("rotor_x", "rotor_y", "yaw_coeff"):
            v = getattr(self, k)
            if isinstance(v, (list, tuple)) and len(v) != n:
                raise ConfigError(
                    f"{p}.{k}: expected {n} numbers (one per rotor, as {p}.rotor_x), got {len(v)}: {list(v)!r}"
                )
            object.__setattr__(self, k, _vector(v, f"{p}.{k}", n))
        object.__setattr__(self, "max_thrust", _number(self.max_thrust, f"{p}.max_thrust", lo=0, lo_open=True))
        object.__setattr__(self, "gravity", _number(self.gravity, f"{p}.gravity", lo=0))
        if n * self.max_thrust <= self.mass * self.gravity:
            raise ConfigError(
                f"airframe.max_thrust: value {self.max_thrust!r} cannot lift the vehicle; expected "
                f"{n} * max_thrust > mass * gravity = {self.mass * self.gravity:g} N"
            )

    @property
    def n_rotors(self) -> int:
        """Number of rotors (the length of ``rotor_x``, ``rotor_y`` and ``yaw_coeff``)."""
        return len(self.rotor_x)

    @property
    def hover_thrust(self) -> float:
        """Normalised thrust per rotor that holds hover."""
        return self.mass * self.gravity / (self.n_rotors * self.max_thrust)

    @classmethod
    def paper(cls) -> "Airframe":
        """The simplified-simulation quadrotor of Salzmann et al. (2023)."""
        return cls()


#: The built-in models' facts with their default parameters (the paper's airframe); a config's own
#: model is :attr:`Config.vehicle` (the :class:`nmpcgen.vehicle.Model`) and :attr:`Config.spec`.
#: Built on first use (module ``__getattr__``): building a model needs CasADi, which ``import
#: nmpcgen`` and the runtime (``nmpcgen.load``) do not import.
_MODELS: dict = {}


def _models() -> dict:
    if not _MODELS:
        _MODELS.update(
            {
                "quadrotor": ModelSpec.of(vehicle.quadrotor(Airframe())),
                "double_integrator": ModelSpec.of(vehicle.double_integrator()),
            }
        )
    return _MODELS


def __getattr__(name: str):
    if name == "MODELS":
        return _models()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclass(frozen=True)
class OcpConfig:
    """Optimal control problem: horizon, weights and bounds (docs/design.md, "The optimal control problem")."""

    N: int = 10
    dt: float = 0.1
    #: The vectors default to None, "the model's default" (:data:`MODELS`): :class:`Config`
    #: fills them in and checks their lengths against the model's sizes.
    Q: tuple | None = None
    R: tuple | None = None
    Q_terminal: tuple | None = None  # default: zeros
    u_min: tuple | None = None
    u_max: tuple | None = None
    rate_bound: tuple | None = None  # quadrotor only: |body rate i| <= rate_bound[i] at nodes 1..N

    def __post_init__(self):
        p = "ocp"
        object.__setattr__(self, "N", _number(self.N, f"{p}.N", lo=1, hi=200, integer=True))
        object.__setattr__(self, "dt", _number(self.dt, f"{p}.dt", lo=0, hi=10.0, lo_open=True))
        if self.rate_bound is not None:
            object.__setattr__(self, "rate_bound", _vector(self.rate_bound, f"{p}.rate_bound", 3, lo=0, lo_open=True))

    def resolved(self, spec: ModelSpec) -> "OcpConfig":
        """This table with the model's defaults filled in, every vector checked against its sizes."""
        p = "ocp"
        nx, nu = spec.nx, spec.nu
        pick = lambda v, d: d if v is None else v  # noqa: E731
        vals = dict(
            Q=_vector(pick(self.Q, spec.Q), f"{p}.Q", nx, lo=0),
            R=_vector(pick(self.R, spec.R), f"{p}.R", nu, lo=0, lo_open=True),
            Q_terminal=_vector(pick(self.Q_terminal, (0.0,) * nx), f"{p}.Q_terminal", nx, lo=0),
            u_min=_vector(pick(self.u_min, spec.u_min), f"{p}.u_min", nu),
            u_max=_vector(pick(self.u_max, spec.u_max), f"{p}.u_max", nu),
        )
        for i, (lo, hi) in enumerate(zip(vals["u_min"], vals["u_max"])):
            if not lo < hi:
                raise ConfigError(f"ocp.u_max[{i}]: value {hi!r} must be greater than ocp.u_min[{i}] = {lo!r}")
        if self.rate_bound is not None and spec.rate_index is None:
            raise ConfigError(
                f"ocp.rate_bound: value {list(self.rate_bound)!r} bounds body rates, which model "
                f"{spec.name!r} does not have in its state; remove it"
            )
        out = dataclasses.replace(self)
        for k, v in vals.items():
            object.__setattr__(out, k, v)
        return out


@dataclass(frozen=True)
class ResidualConfig:
    """What the residual network sees and returns, and the order of its Taylor model.

    ``inputs`` and ``outputs`` left out (None) are the quadrotor's ``v_body -> a_body``; a
    :class:`Config` of another model replaces blocks that were left out by that model's default."""

    inputs: tuple | None = None
    outputs: tuple | None = None
    order: int = 1

    def __post_init__(self):
        p = "residual"
        quad = _models()["quadrotor"].residual
        # which blocks were left out (an attribute, not a field: not compared, not serialised)
        object.__setattr__(self, "_left_out", (self.inputs is None, self.outputs is None))
        if self.inputs is None:
            object.__setattr__(self, "inputs", quad[0])
        if self.outputs is None:
            object.__setattr__(self, "outputs", quad[1])
        for key, blocks in (("inputs", FEATURE_BLOCKS), ("outputs", OUTPUT_BLOCKS)):
            val = getattr(self, key)
            if isinstance(val, str) or not isinstance(val, (list, tuple)) or not val:
                raise ConfigError(f"{p}.{key}: expected a non-empty list of names from {sorted(blocks)}, got {val!r}")
            for i, name in enumerate(val):
                # a model's own blocks are checked by Config, which knows the model
                if not isinstance(name, str) or not name.isidentifier():
                    raise ConfigError(f"{p}.{key}[{i}]: unknown block {name!r}; expected one of {sorted(blocks)}")
            if len(set(val)) != len(val):
                raise ConfigError(f"{p}.{key}: blocks must not repeat, got {list(val)!r}")
            object.__setattr__(self, key, tuple(val))
        # block sizes: the built-in blocks' until a Config sets its model's (not a field)
        object.__setattr__(self, "_sizes", {**FEATURE_BLOCKS, **{f"out:{k}": v for k, v in OUTPUT_BLOCKS.items()}})
        if isinstance(self.order, bool) or self.order not in (1, 2):
            raise ConfigError(f"{p}.order: expected 1 or 2, got {self.order!r}")

    @property
    def n_in(self) -> int:
        """Width of the network input z (the sum of the input blocks' sizes)."""
        return sum(self._sizes[b] for b in self.inputs)

    @property
    def n_out(self) -> int:
        """Width of the network output (the sum of the output blocks' sizes)."""
        return sum(self._sizes[f"out:{b}"] for b in self.outputs)

    def sized(self, spec: ModelSpec) -> "ResidualConfig":
        """This table with the block sizes of ``spec``'s model (checked by :class:`Config`)."""
        out = ResidualConfig(inputs=self.inputs, outputs=self.outputs, order=self.order)
        object.__setattr__(out, "_left_out", getattr(self, "_left_out", (False, False)))
        object.__setattr__(out, "_sizes", {**dict(spec.feature_sizes), **{f"out:{k}": v for k, v in spec.output_sizes}})
        return out


@dataclass(frozen=True)
class CtbrConfig:
    """Model ``quadrotor_ctbr`` (collective thrust + body rates): ``rate_time_constant`` [s] of the
    first-order body-rate response of the flight controller's inner loop (0: the rates follow the
    commands at once and w is not in the state; > 0 adds w to the state), ``rate_max`` [rad/s]: the
    default bounds of the three rate commands."""

    rate_time_constant: float = 0.05
    rate_max: tuple = (6.0, 6.0, 3.0)

    def __post_init__(self):
        p = "ctbr"
        object.__setattr__(
            self, "rate_time_constant", _number(self.rate_time_constant, f"{p}.rate_time_constant", lo=0, hi=10.0)
        )
        object.__setattr__(self, "rate_max", _vector(self.rate_max, f"{p}.rate_max", 3, lo=0, lo_open=True))


@dataclass(frozen=True)
class ParametersConfig:
    """Model parameters that stay symbols in the generated C (``runtime``), set at run time with
    ``Solver.set_parameters`` / ``<name>_nmpc_set_parameters``; their nominal values (the
    ``[airframe]`` table's, or the model's) are the solver's initial values."""

    runtime: tuple = ()

    def __post_init__(self):
        p = "parameters.runtime"
        val = self.runtime
        if isinstance(val, str) or not isinstance(val, (list, tuple)):
            raise ConfigError(f"{p}: expected a list of parameter names, got {type(val).__name__} {val!r}")
        seen = set()
        for i, name in enumerate(val):
            if not isinstance(name, str) or not name.isidentifier():
                raise ConfigError(f"{p}[{i}]: expected a parameter name, got {name!r}")
            if name in seen:
                raise ConfigError(f"{p}[{i}]: duplicate parameter name {name!r}; name each parameter once")
            seen.add(name)
        object.__setattr__(self, "runtime", tuple(val))


QP_SOLVERS = ("auto", "dense", "riccati")


@dataclass(frozen=True)
class QpConfig:
    """Options of the generated QP solver."""

    max_iter: int = 1000
    warm_start: str = "shift"  # "shift": shift the iterate and active set in shift(); "keep": keep them
    quat_tol: float = 0.05  # feedback rejects x0 whose quaternion norm differs from 1 by more
    fallback: str = "previous"  # command on a failed step: "previous" plan's input or "hover" thrust
    #: QP solver of the generated C: "dense" (condensing + dense dual active set, O(N^3)),
    #: "riccati" (dual active set on the stage structure, O(N); hard constraint rows only: it has no
    #: slack variables), or "auto": riccati above N = DENSE_MAX_N (the crossover measured on the
    #: quadrotor lies between N = 3 and 5) when the QP has no soft constraint rows; dense otherwise
    #: (README, "The QP solver").
    solver: str = "auto"
    #: Riccati solver: "on" makes prepare solve the QP for the predicted state (dx0 = 0) whenever the
    #: last QP changed its working set, so that feedback starts from that working set and, when the
    #: measurement matches the prediction, only runs the forward pass (working-set changes move from
    #: feedback to prepare); "off" leaves them to feedback; "auto": on from N = PRESOLVE_MIN_N, where
    #: the changes dominate feedback (benchmarks/results/qp.md, "Pre-solve").
    presolve: str = "auto"

    #: The longest horizon for which solver = "auto" takes the dense solver.
    DENSE_MAX_N = 4
    #: The shortest horizon for which presolve = "auto" is on.
    PRESOLVE_MIN_N = 40

    def __post_init__(self):
        if self.solver not in QP_SOLVERS:
            raise ConfigError(f"qp.solver: expected one of {list(QP_SOLVERS)}, got {self.solver!r}")
        object.__setattr__(self, "max_iter", _number(self.max_iter, "qp.max_iter", lo=1, hi=100000, integer=True))
        object.__setattr__(self, "quat_tol", _number(self.quat_tol, "qp.quat_tol", lo=0, hi=1.0, lo_open=True))
        if self.fallback not in ("previous", "hover"):
            raise ConfigError(f"qp.fallback: expected 'previous' or 'hover', got {self.fallback!r}")
        if self.warm_start not in ("shift", "keep"):
            raise ConfigError(f"qp.warm_start: expected 'shift' or 'keep', got {self.warm_start!r}")
        if self.presolve not in ("auto", "on", "off"):
            raise ConfigError(f"qp.presolve: expected 'auto', 'on' or 'off', got {self.presolve!r}")

    def solver_for(self, N: int, general_rows: int = 0, soft_rows: int = 0) -> str:
        """The QP solver generated for horizon N and that many constraint rows (of them soft):
        ``solver`` unless it is "auto"."""
        if self.solver != "auto":
            return self.solver
        # Hard rows too: measured on the 7 m/s circle (benchmarks/results/rows.md, `nmpcgen bench qp
        # --rows-only`), the Riccati solver's step is 0.37x / 0.19x / 0.09x the dense one's at N = 10 /
        # 20 / 40 with a floor that never binds, and 0.94x / 1.11x / 0.91x with a tilt and a speed limit
        # that bind along the horizon; the dense solver is not exact with rows at N = 80.
        if N <= self.DENSE_MAX_N or soft_rows > 0:
            return "dense"
        return "riccati"

    def presolve_for(self, N: int, solver: str) -> bool:
        """Whether the generated prepare solves for the predicted state (the riccati solver only)."""
        if solver != "riccati" or self.presolve == "off":
            return False
        return self.presolve == "on" or N >= self.PRESOLVE_MIN_N


#: The iterate's step fraction of ``[robust] iterate_step = "auto"`` where the OCP has constraint rows
#: (docs/robust.md, "Binding constraints and the iterate step": measured on the constrained closed loops of
#: the test suite and of ``nmpcgen bench qp``).
ITERATE_STEP_ROWS = 0.4


@dataclass(frozen=True)
class RobustConfig:
    """Safeguards of the closed loop (``[robust]``; README, "Robust closed loop").  Each is optional; the
    defaults are the ones the robustness matrix (``nmpcgen bench robust``) was measured with.

    * ``attitude_error``: ``"double_cover"`` compares the attitude with whichever of ``q_ref`` and
      ``-q_ref`` (the same attitude) is nearer, node by node; ``"components"`` is the plain
      least-squares difference of the quaternion components (treats q and -q as opposite).
    * ``position_clamp`` [m]: beyond this distance from its reference a node's position cost grows
      linearly instead of quadratically (a Huber cost in the position weights' norm), so a far
      waypoint pulls as hard as one ``position_clamp`` away; 0 turns it off.
    * ``lm``: Levenberg-Marquardt regularisation added to the condensed Hessian's diagonal
      (damps every QP step; the fixed point is unchanged); 0 turns it off.
    * ``iterate_step``: the fraction of each real-time iteration's QP step the iterate takes (the next
      step's linearisation point); the command sent is always the full step's first input, so the QP's
      feedback on the measured state is not damped.  Where constraint rows bind, the full-step
      iteration can settle into a period-2 oscillation (the rotor commands alternate between two plans
      at every control step; the Gauss-Newton model misses the curvature the rows' large multipliers
      weight), and a fraction below 1 removes it; a fixed point of the iteration is one of the full
      step too.  ``"auto"`` (default): :data:`ITERATE_STEP_ROWS` where the OCP has constraint rows
      (``[[constraints]]``, ``ocp.rate_bound``), 1 (the full step) otherwise.  ``solve`` and the jump
      iterations always take full steps (the first has its own line search).
    * ``jump_iterations``, ``jump_threshold``: when the measured x0 differs from the iterate's
      first node by more than ``jump_threshold`` in some component (SI units), ``feedback`` runs
      up to ``jump_iterations`` further SQP iterations at that x0 (slots held) before it returns.
    * ``attitude_first`` = [start, end] degrees: a node tilted beyond ``start`` has its position
      and velocity errors scaled down (linearly in the cosine of the tilt) to nothing at ``end``,
      so that a vehicle far from upright turns upright first instead of trading its attitude for
      position (the upside-down trap: thrust would push it further down); None turns it off.
    * ``tilt_max`` [deg], ``tilt_weight``: a soft tilt limit in the cost, ``tilt_weight *
      max(0, s - s_max)^2`` per node with ``s = qx^2 + qy^2 = (1 - cos tilt) / 2``: zero below
      ``tilt_max``, steep beyond it; 0 turns it off.  (A hard limit is a constraint's job.)
    * ``approach_speed`` [m/s], ``approach_radius`` [m]: a far waypoint is approached at a bounded
      speed.  Node k's position reference is pulled to within ``approach_radius + approach_speed
      * k dt`` of the iterate's first position (the waypoint becomes a point moving towards it at
      ``approach_speed``) and its velocity reference gains ``approach_speed`` towards the target;
      a reference closer than that is left alone.  0 turns it off.
    * ``replan_tilt`` = [upright, astray] degrees: when, after ``feedback``, the vehicle is tilted less
      than ``upright`` and the plan tilts some node beyond ``astray`` where the reference at that node
      is tilted less than ``upright``, for ``replan_steps`` feedback calls in a row, the RTI iterate has
      settled in a plan that flips the vehicle (a local minimum left over from a recovery): the iterate
      restarts from the measured state with the rest input, as after a reset.  None (TOML: ``[]``)
      turns it off.
    """

    #: "double_cover": the error against the nearer of q_ref, -q_ref; "components": plain difference
    attitude_error: str = "double_cover"
    position_clamp: float = 1.0  # [m] beyond it the position cost grows linearly (Huber); 0: off
    lm: float = 0.0  # Levenberg-Marquardt term added to the condensed Hessian's diagonal; 0: off
    iterate_step: float | str = "auto"  # fraction of each RTI step the iterate takes; "auto": see the docstring
    jump_iterations: int = 3  # extra SQP iterations in feedback when x0 jumps away from the prediction
    jump_threshold: float = 0.5  # [SI units] a component of x0 this far from the iterate's first node is a jump
    attitude_first: tuple | None = (80.0, 140.0)  # [deg] tilts between which position and velocity errors fade out
    tilt_max: float = 85.0  # [deg] soft tilt limit in the cost; 0: off
    tilt_weight: float = 30000.0  # weight of the soft tilt limit's penalty
    approach_speed: float = 4.0  # [m/s] a far waypoint is approached at this speed; 0: off
    approach_radius: float = 0.5  # [m] the tracking error node 0 is asked to close at most
    replan_tilt: tuple | None = (45.0, 80.0)  # [deg] upright, astray: a plan that flips an upright vehicle restarts
    replan_steps: int = 25  # ... once it has been astray this many feedback calls in a row

    def iterate_step_for(self, has_rows: bool) -> float:
        """The iterate's step fraction of an OCP with (``has_rows``) or without constraint rows."""
        if self.iterate_step == "auto":
            return ITERATE_STEP_ROWS if has_rows else 1.0
        return float(self.iterate_step)

    def __post_init__(self):
        p = "robust"
        object.__setattr__(self, "approach_speed", _number(self.approach_speed, f"{p}.approach_speed", lo=0))
        object.__setattr__(self, "approach_radius", _number(self.approach_radius, f"{p}.approach_radius", lo=0))
        object.__setattr__(self, "tilt_max", _number(self.tilt_max, f"{p}.tilt_max", lo=0, hi=180))
        object.__setattr__(self, "tilt_weight", _number(self.tilt_weight, f"{p}.tilt_weight", lo=0, lo_open=True))
        if self.attitude_first is not None:
            af = _vector(self.attitude_first, f"{p}.attitude_first", 2, lo=0, hi=180)
            if not af[0] < af[1]:
                raise ConfigError(
                    f"{p}.attitude_first: expected [start, end] degrees with start < end, got {list(af)!r}"
                )
            object.__setattr__(self, "attitude_first", af)
        if self.replan_tilt is not None:
            if isinstance(self.replan_tilt, (list, tuple)) and len(self.replan_tilt) == 0:
                object.__setattr__(self, "replan_tilt", None)
            else:
                rt = _vector(self.replan_tilt, f"{p}.replan_tilt", 2, lo=0, hi=180)
                if not 0 < rt[0] < rt[1]:
                    raise ConfigError(
                        f"{p}.replan_tilt: expected [upright, astray] degrees with 0 < upright < astray, "
                        f"or [] (off), got {list(rt)!r}"
                    )
                object.__setattr__(self, "replan_tilt", rt)
        object.__setattr__(
            self, "replan_steps", _number(self.replan_steps, f"{p}.replan_steps", lo=1, hi=100000, integer=True)
        )
        if self.attitude_error not in ("double_cover", "components"):
            raise ConfigError(
                f"{p}.attitude_error: expected 'double_cover' or 'components', got {self.attitude_error!r}"
            )
        object.__setattr__(self, "position_clamp", _number(self.position_clamp, f"{p}.position_clamp", lo=0))
        object.__setattr__(self, "lm", _number(self.lm, f"{p}.lm", lo=0))
        if self.iterate_step != "auto":
            if isinstance(self.iterate_step, str):
                raise ConfigError(f"{p}.iterate_step: expected 'auto' or a number in (0, 1], got {self.iterate_step!r}")
            object.__setattr__(
                self, "iterate_step", _number(self.iterate_step, f"{p}.iterate_step", lo=0, hi=1, lo_open=True)
            )
        object.__setattr__(
            self, "jump_iterations", _number(self.jump_iterations, f"{p}.jump_iterations", lo=0, hi=100, integer=True)
        )
        object.__setattr__(
            self, "jump_threshold", _number(self.jump_threshold, f"{p}.jump_threshold", lo=0, lo_open=True)
        )


@dataclass(frozen=True)
class Config:
    """One solver's validated configuration: ``name``, the nominal ``model`` and the tables
    ``airframe``, ``ocp``, ``residual`` and ``qp``.  Read one from TOML with :func:`load_config`,
    or build it in Python from the table dataclasses (every value is checked on construction)::

        cfg = Config(name="quad20", ocp=OcpConfig(N=20, dt=0.05), residual=ResidualConfig(order=2))
    """

    name: str = "quad"
    airframe: Airframe = field(default_factory=Airframe)
    ocp: OcpConfig = field(default_factory=OcpConfig)
    residual: ResidualConfig = field(default_factory=ResidualConfig)
    qp: QpConfig = field(default_factory=QpConfig)
    robust: RobustConfig = field(default_factory=RobustConfig)
    source: str | None = field(default=None, compare=False)
    model: str = "quadrotor"
    #: ``[[constraints]]``: state, tilt, speed, keep-out and expression constraints (:mod:`nmpcgen.constraints`)
    constraints: tuple = ()
    parameters: ParametersConfig = field(default_factory=ParametersConfig)
    ctbr: CtbrConfig = field(default_factory=CtbrConfig)

    def __post_init__(self):
        check_name(self.name, "name")
        if not isinstance(self.model, str) or not (
            self.model in vehicle.BUILTIN or self.model.startswith(vehicle.FILE_PREFIX)
        ):
            raise ConfigError(
                f"model: unknown nominal model {self.model!r}; expected one of "
                f"{sorted(vehicle.BUILTIN)} or 'file:PATH' (a Python model file relative to the config)"
            )
        base = Path(self.source).parent if self.source else None
        veh = vehicle.resolve(self.model, self.airframe, base, self.ctbr)
        spec = ModelSpec.of(veh)
        object.__setattr__(self, "_vehicle", veh)
        object.__setattr__(self, "_spec", spec)
        object.__setattr__(self, "ocp", self.ocp.resolved(spec))
        res = self.residual
        left_out = getattr(res, "_left_out", (False, False))
        if any(left_out) and (res.inputs, res.outputs) != spec.residual:  # blocks left out: the model's defaults
            res = ResidualConfig(
                inputs=spec.residual[0] if left_out[0] else res.inputs,
                outputs=spec.residual[1] if left_out[1] else res.outputs,
                order=res.order,
            )
            object.__setattr__(res, "_left_out", left_out)
        for key, offered in (("inputs", spec.features), ("outputs", spec.outputs)):
            for i, name in enumerate(getattr(res, key)):
                if name not in offered:
                    raise ConfigError(
                        f"residual.{key}[{i}]: block {name!r} is not available with model "
                        f"{self.model!r}; expected one of {list(offered)}"
                    )
        targets = dict(spec.output_targets)
        seen: dict = {}
        for name in res.outputs:
            if targets[name] in seen:
                raise ConfigError(
                    f"residual.outputs: {seen[targets[name]]!r} and {name!r} both target "
                    f"{targets[name]}'; choose one, got {list(res.outputs)!r}"
                )
            seen[targets[name]] = name
        object.__setattr__(self, "residual", res.sized(spec))
        known = [k for k, _ in spec.parameters]
        for i, name in enumerate(self.parameters.runtime):
            if name not in known:
                raise ConfigError(
                    f"parameters.runtime[{i}]: unknown parameter {name!r} of model {self.model!r}; "
                    f"expected one of {known}"
                )

        check_physics(self)
        from .constraints import parse

        cons = parse(self.constraints, self.model, spec, self.ocp.N, vehicle=veh)
        if self.ocp.rate_bound is not None:
            for i, c in enumerate(cons):
                if c.name == "rate_bound":
                    raise ConfigError(
                        f"constraints[{i}].name: 'rate_bound' is the name of ocp.rate_bound's "
                        f"constraint; choose another"
                    )
        object.__setattr__(self, "constraints", cons)
        if self.qp.solver == "riccati":
            soft = [c.name for c in self.all_constraints() if c.soft]
            if soft:
                raise ConfigError(
                    f"qp.solver: 'riccati' has no slack variables, so it cannot serve the soft constraints "
                    f"{soft}; expected 'dense' or 'auto' (auto takes the dense solver with soft rows), "
                    f"or make the constraints hard"
                )

    def all_constraints(self) -> tuple:
        """``ocp.rate_bound`` (as the ``state`` constraint it stands for), then ``[[constraints]]``."""
        from .constraints import rate_bound_alias, state_names

        alias = ()
        if self.ocp.rate_bound is not None:
            r = self.spec.rate_index
            alias = (rate_bound_alias(self.ocp.rate_bound, state_names(self.model, self.spec)[r : r + 3]),)
        return alias + tuple(self.constraints)

    @property
    def runtime_parameters(self) -> list:
        """(name, size, offset, nominal values) of every run-time parameter, in config order: the
        layout of the parameter vector of one stage (length :attr:`npar`)."""
        sizes = dict(self.spec.parameters)
        out, off = [], 0
        for name in self.parameters.runtime:
            v = self.vehicle.parameters[name]
            vals = [float(v)] if isinstance(v, (int, float)) else [float(e) for e in v]
            out.append((name, sizes[name], off, vals))
            off += sizes[name]
        return out

    @property
    def positive_parameters(self) -> tuple:
        """The run-time parameters whose values must be > 0 (the model's ``positive``), in config order."""
        pos = set(self.vehicle.positive)
        return tuple(n for n in self.parameters.runtime if n in pos)

    @property
    def npar(self) -> int:
        """Number of run-time parameter values (the sum of the ``[parameters] runtime`` sizes)."""
        return sum(r[1] for r in self.runtime_parameters)

    def __reduce__(self):
        """Pickle the fields only (the model's CasADi functions are rebuilt), so that a Config can go
        to worker processes."""
        return (_config_from_fields, ({f.name: getattr(self, f.name) for f in dataclasses.fields(self)},))

    @property
    def vehicle(self):
        """The nominal model (:class:`nmpcgen.vehicle.Model`): dynamics, features, outputs."""
        return self._vehicle

    @property
    def spec(self) -> ModelSpec:
        """The nominal model's description (sizes, defaults, allowed blocks)."""
        return self._spec

    @property
    def nx(self) -> int:
        """Number of states of the nominal model."""
        return self.spec.nx

    @property
    def nu(self) -> int:
        """Number of inputs of the nominal model."""
        return self.spec.nu

    @property
    def x_rest(self) -> tuple:
        """The state at rest at the origin (level attitude for the quadrotor)."""
        return self.spec.x_rest

    @property
    def u_rest(self) -> tuple:
        """The input that holds ``x_rest``: hover thrust for the quadrotor, zero acceleration for the
        double integrator.  ``reset`` starts from it and ``qp.fallback = "hover"`` commands it."""
        return self.spec.u_rest

    @property
    def model_file(self) -> Path | None:
        """The user's model file of ``model = "file:PATH"`` (resolved against the config's folder)."""
        if not self.model.startswith(vehicle.FILE_PREFIX):
            return None
        path = Path(self.model[len(vehicle.FILE_PREFIX) :])
        return path if path.is_absolute() or not self.source else Path(self.source).parent / path

    @property
    def uses_airframe(self) -> bool:
        """True when the model reads the ``[airframe]`` table (the built-in multirotor models)."""
        return vehicle.BUILTIN.get(self.model, False)

    # ---------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """The config as plain nested dicts and lists (the TOML's tables; without ``source``)."""
        d = dataclasses.asdict(self)
        d.pop("source", None)
        d.pop("constraints")
        if self.constraints:
            d["constraints"] = [c.to_dict() for c in self.constraints]
        if not self.parameters.runtime:  # the table's default: configs without it hash as before
            d.pop("parameters")
        if not self.uses_airframe:
            d.pop("airframe")
        if self.model != "quadrotor_ctbr":
            d.pop("ctbr")
        return d

    def canonical_json(self) -> str:
        """:meth:`to_dict` as compact JSON with sorted keys: the same text for equal configs."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def sha256(self) -> str:
        """sha256 of :meth:`canonical_json` (recorded in the manifest)."""
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()

    def replace(self, **changes) -> "Config":
        """A copy with the given top-level fields replaced (``cfg.replace(name="other")``)."""
        return dataclasses.replace(self, **changes)


#: Every cost weight lies in this range (zeros allowed in Q and Q_terminal), and the largest weight
#: is at most :data:`MAX_WEIGHT_RATIO` times the smallest input weight: beyond that the condensed
#: QP's Hessian is numerically singular in double precision and every step fails.
WEIGHT_RANGE = (1e-6, 1e6)
MAX_WEIGHT_RATIO = 1e9


def check_physics(cfg: "Config") -> None:
    """Refuse what no vehicle can fly: the quadrotor's normalised rotor thrusts lie in [0, 1] (0: off,
    1: ``max_thrust``) and hover thrust strictly inside ``[u_min, u_max]`` for every rotor; cost weights
    in :data:`WEIGHT_RANGE` with a ratio of at most :data:`MAX_WEIGHT_RATIO`.  Messages name the field,
    the number and the allowed range."""
    ocp = cfg.ocp
    if cfg.model == "quadrotor":
        hover = cfg.airframe.hover_thrust
        for i, (lo, hi) in enumerate(zip(ocp.u_min, ocp.u_max)):
            if lo < 0.0:
                raise ConfigError(
                    f"ocp.u_min[{i}]: value {lo!r} is a negative thrust; expected a normalised "
                    f"rotor thrust in [0, 1] (rotors push, they cannot pull)"
                )
            if hi > 1.0:
                raise ConfigError(
                    f"ocp.u_max[{i}]: value {hi!r} is {hi:g} x the rotor's maximum thrust "
                    f"(airframe.max_thrust = {cfg.airframe.max_thrust:g} N); expected a normalised "
                    f"rotor thrust in [0, 1]"
                )
            if not lo < hover < hi:
                raise ConfigError(
                    f"ocp.u_{'max' if hi <= hover else 'min'}[{i}]: value "
                    f"{hi if hi <= hover else lo!r} leaves no room for hover thrust {hover:.6g} "
                    f"(mass * gravity / (n_rotors * max_thrust)); expected u_min[{i}] < {hover:.6g} < "
                    f"u_max[{i}], or the vehicle cannot hover"
                )
    lo_w, hi_w = WEIGHT_RANGE
    weights = []
    for key in ("Q", "Q_terminal", "R"):
        for i, w in enumerate(getattr(ocp, key)):
            if w == 0.0 and key != "R":
                continue
            if not lo_w <= w <= hi_w:
                raise ConfigError(
                    f"ocp.{key}[{i}]: weight {w!r} is out of range; expected a weight in "
                    f"[{lo_w:g}, {hi_w:g}]"
                    + (" or 0" if key != "R" else "")
                    + " (beyond it the QP is numerically singular)"
                )
            weights.append((w, f"ocp.{key}[{i}]"))
    big = max(weights, key=lambda t: t[0])
    small = min((t for t in weights if t[1].startswith("ocp.R")), key=lambda t: t[0])
    if big[0] / small[0] > MAX_WEIGHT_RATIO:
        raise ConfigError(
            f"{big[1]}: weight {big[0]!r} is {big[0] / small[0]:.3g} x {small[1]} = {small[0]!r}; "
            f"expected a ratio of at most {MAX_WEIGHT_RATIO:g} (beyond it the condensed QP is "
            f"numerically singular)"
        )


def _config_from_fields(fields: dict) -> "Config":
    return Config(**fields)


def check_name(name, where: str = "name") -> str:
    """A solver name becomes C identifiers, file names and a Python module name: only lower-case
    letters, digits and underscores, starting with a letter, at most 32 characters."""
    if not isinstance(name, str) or not NAME_RE.match(name) or name in C_KEYWORDS:
        raise ConfigError(
            f"{where}: invalid solver name {name!r}; expected lower-case letters, digits and "
            f"'_', starting with a letter, at most 32 characters, not a C keyword"
        )
    return name


_TABLES = {
    "airframe": Airframe,
    "ocp": OcpConfig,
    "residual": ResidualConfig,
    "qp": QpConfig,
    "parameters": ParametersConfig,
    "ctbr": CtbrConfig,
    "robust": RobustConfig,
}


def from_dict(data: Mapping[str, Any], source: str | None = None) -> Config:
    """Build a validated :class:`Config` from the nested dict of a TOML file (``source`` names it in
    errors); :class:`ConfigError` naming the field on bad input."""
    _check_keys(data, {"name", "model", "constraints", *_TABLES}, "")
    kwargs: dict[str, Any] = {}
    for key in ("name", "model", "constraints"):
        if key in data:
            kwargs[key] = data[key]
    if "ctbr" in data and kwargs.get("model", "quadrotor") != "quadrotor_ctbr":
        raise ConfigError(
            f"ctbr: the collective-thrust model's table, but model is "
            f"{kwargs.get('model', 'quadrotor')!r}; remove [ctbr] or set model = 'quadrotor_ctbr'"
        )
    if "airframe" in data and not vehicle.BUILTIN.get(kwargs.get("model", "quadrotor"), False):
        raise ConfigError(f"airframe: a quadrotor's parameters, but model is {kwargs['model']!r}; remove [airframe]")
    for key, cls in _TABLES.items():
        if key in data:
            table = data[key]
            _check_keys(table, {f.name for f in dataclasses.fields(cls)}, key)
            try:
                kwargs[key] = cls(**table)
            except TypeError as exc:  # pragma: no cover - keys are checked above
                raise ConfigError(f"{key}: {exc}") from None
    return Config(**kwargs, source=source)


def load_config(path) -> Config:
    """Read and validate a TOML config file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: malformed TOML: {exc}") from None
    try:
        return from_dict(data, source=str(path))
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
