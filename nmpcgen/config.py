"""Validated configuration of one solver, read from TOML.

A config has four tables besides the solver's ``name``::

    name = "quad"
    [airframe]   mass, inertia, rotor_x, rotor_y, yaw_coeff, max_thrust, gravity
    [ocp]        N, dt, Q, R, Q_terminal, u_min, u_max, rate_bound (optional)
    [residual]   inputs, outputs, order
    [qp]         max_iter, warm_start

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

from .errors import ConfigError

NX = 13
NU = 4

#: Input feature blocks a residual network can see, with their sizes.  Each is a function of the
#: state and input, kept symbolic and exact in CasADi (see :mod:`nmpcgen.model`).
FEATURE_BLOCKS = {
    "v_body": 3,   # body-frame linear velocity R(q)^T v
    "v_world": 3,  # world-frame linear velocity v
    "w": 3,        # body rates
    "q": 4,        # attitude quaternion (w, x, y, z)
    "u": 4,        # normalised rotor thrusts
}
#: Output targets of a residual and where they enter x'.
OUTPUT_BLOCKS = {
    "a_body": 3,      # body-frame linear acceleration: v' += R(q) y
    "a_world": 3,     # world-frame linear acceleration: v' += y
    "alpha_body": 3,  # angular acceleration: w' += y
}
NAME_RE = re.compile(r"^[a-z][a-z0-9_]{0,31}$")
C_KEYWORDS = {
    "auto", "break", "case", "char", "const", "continue", "default", "do", "double", "else",
    "enum", "extern", "float", "for", "goto", "if", "inline", "int", "long", "register",
    "restrict", "return", "short", "signed", "sizeof", "static", "struct", "switch", "typedef",
    "union", "unsigned", "void", "volatile", "while", "main",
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
            f"allowed keys in [{prefix or 'top level'}] are {', '.join(sorted(allowed))}")


def _number(value, where: str, *, lo=None, hi=None, lo_open=False, integer=False) -> float:
    kind = "an integer" if integer else "a number"
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not isinstance(value, int)):
        raise ConfigError(f"{where}: expected {kind}, got {type(value).__name__} {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{where}: expected a finite number, got {value!r}")
    bad = (lo is not None and (value <= lo if lo_open else value < lo)) or (hi is not None and value > hi)
    if bad:
        rng = f"{'(' if lo_open else '['}{lo if lo is not None else '-inf'}, {hi if hi is not None else 'inf'}]"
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
    """Quadrotor parameters (DESIGN §2).  Rotor i sits at (rotor_x[i], rotor_y[i]) in the body
    frame and produces ``max_thrust * u[i]`` newtons along body z and ``yaw_coeff[i]`` newton-metres
    of yaw torque per newton."""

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
        for k in ("rotor_x", "rotor_y", "yaw_coeff"):
            object.__setattr__(self, k, _vector(getattr(self, k), f"{p}.{k}", 4))
        object.__setattr__(self, "max_thrust", _number(self.max_thrust, f"{p}.max_thrust", lo=0, lo_open=True))
        object.__setattr__(self, "gravity", _number(self.gravity, f"{p}.gravity", lo=0))
        if 4 * self.max_thrust <= self.mass * self.gravity:
            raise ConfigError(
                f"airframe.max_thrust: value {self.max_thrust!r} cannot lift the vehicle; expected "
                f"4 * max_thrust > mass * gravity = {self.mass * self.gravity:g} N")

    @property
    def hover_thrust(self) -> float:
        """Normalised thrust per rotor that holds hover."""
        return self.mass * self.gravity / (4.0 * self.max_thrust)

    @classmethod
    def paper(cls) -> "Airframe":
        """The simplified-simulation quadrotor of Salzmann et al. (2023)."""
        return cls()


@dataclass(frozen=True)
class OcpConfig:
    """Optimal control problem: horizon, weights and bounds (DESIGN §4)."""

    N: int = 10
    dt: float = 0.1
    Q: tuple = (10.0, 10.0, 10.0, 0.1, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05)
    R: tuple = (0.1, 0.1, 0.1, 0.1)
    Q_terminal: tuple = (0.0,) * NX
    u_min: tuple = (0.0,) * NU
    u_max: tuple = (1.0,) * NU
    rate_bound: tuple | None = None

    def __post_init__(self):
        p = "ocp"
        object.__setattr__(self, "N", _number(self.N, f"{p}.N", lo=1, hi=200, integer=True))
        object.__setattr__(self, "dt", _number(self.dt, f"{p}.dt", lo=0, hi=10.0, lo_open=True))
        object.__setattr__(self, "Q", _vector(self.Q, f"{p}.Q", NX, lo=0))
        object.__setattr__(self, "R", _vector(self.R, f"{p}.R", NU, lo=0, lo_open=True))
        object.__setattr__(self, "Q_terminal", _vector(self.Q_terminal, f"{p}.Q_terminal", NX, lo=0))
        object.__setattr__(self, "u_min", _vector(self.u_min, f"{p}.u_min", NU))
        object.__setattr__(self, "u_max", _vector(self.u_max, f"{p}.u_max", NU))
        for i, (lo, hi) in enumerate(zip(self.u_min, self.u_max)):
            if not lo < hi:
                raise ConfigError(f"ocp.u_max[{i}]: value {hi!r} must be greater than ocp.u_min[{i}] = {lo!r}")
        if self.rate_bound is not None:
            object.__setattr__(self, "rate_bound",
                               _vector(self.rate_bound, f"{p}.rate_bound", 3, lo=0, lo_open=True))


@dataclass(frozen=True)
class ResidualConfig:
    """What the residual network sees and returns, and the order of its Taylor model."""

    inputs: tuple = ("v_body",)
    outputs: tuple = ("a_body",)
    order: int = 1

    def __post_init__(self):
        p = "residual"
        for key, blocks in (("inputs", FEATURE_BLOCKS), ("outputs", OUTPUT_BLOCKS)):
            val = getattr(self, key)
            if isinstance(val, str) or not isinstance(val, (list, tuple)) or not val:
                raise ConfigError(f"{p}.{key}: expected a non-empty list of names from "
                                  f"{sorted(blocks)}, got {val!r}")
            for i, name in enumerate(val):
                if name not in blocks:
                    raise ConfigError(f"{p}.{key}[{i}]: unknown block {name!r}; expected one of {sorted(blocks)}")
            if len(set(val)) != len(val):
                raise ConfigError(f"{p}.{key}: blocks must not repeat, got {list(val)!r}")
            object.__setattr__(self, key, tuple(val))
        if "a_body" in self.outputs and "a_world" in self.outputs:
            raise ConfigError(f"{p}.outputs: 'a_body' and 'a_world' both target v'; choose one, got {list(self.outputs)!r}")
        if isinstance(self.order, bool) or self.order not in (1, 2):
            raise ConfigError(f"{p}.order: expected 1 or 2, got {self.order!r}")

    @property
    def n_in(self) -> int:
        return sum(FEATURE_BLOCKS[b] for b in self.inputs)

    @property
    def n_out(self) -> int:
        return sum(OUTPUT_BLOCKS[b] for b in self.outputs)


@dataclass(frozen=True)
class QpConfig:
    """Options of the generated QP solver."""

    max_iter: int = 1000
    warm_start: str = "shift"   # "shift": shift the iterate and active set in shift(); "keep": keep them
    quat_tol: float = 0.05      # feedback rejects x0 whose quaternion norm differs from 1 by more
    fallback: str = "previous"  # command on a failed step: "previous" plan's input or "hover" thrust

    def __post_init__(self):
        object.__setattr__(self, "max_iter", _number(self.max_iter, "qp.max_iter", lo=1, hi=100000, integer=True))
        object.__setattr__(self, "quat_tol", _number(self.quat_tol, "qp.quat_tol", lo=0, hi=1.0, lo_open=True))
        if self.fallback not in ("previous", "hover"):
            raise ConfigError(f"qp.fallback: expected 'previous' or 'hover', got {self.fallback!r}")
        if self.warm_start not in ("shift", "keep"):
            raise ConfigError(f"qp.warm_start: expected 'shift' or 'keep', got {self.warm_start!r}")


@dataclass(frozen=True)
class Config:
    name: str = "quad"
    airframe: Airframe = field(default_factory=Airframe)
    ocp: OcpConfig = field(default_factory=OcpConfig)
    residual: ResidualConfig = field(default_factory=ResidualConfig)
    qp: QpConfig = field(default_factory=QpConfig)
    source: str | None = field(default=None, compare=False)

    def __post_init__(self):
        check_name(self.name, "name")

    # ---------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("source", None)
        return d

    def canonical_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def sha256(self) -> str:
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()

    def replace(self, **changes) -> "Config":
        return dataclasses.replace(self, **changes)


def check_name(name, where: str = "name") -> str:
    """A solver name becomes C identifiers, file names and a Python module name: only lower-case
    letters, digits and underscores, starting with a letter, at most 32 characters."""
    if not isinstance(name, str) or not NAME_RE.match(name) or name in C_KEYWORDS:
        raise ConfigError(f"{where}: invalid solver name {name!r}; expected lower-case letters, digits and "
                          f"'_', starting with a letter, at most 32 characters, not a C keyword")
    return name


_TABLES = {"airframe": Airframe, "ocp": OcpConfig, "residual": ResidualConfig, "qp": QpConfig}


def from_dict(data: Mapping[str, Any], source: str | None = None) -> Config:
    _check_keys(data, {"name", *_TABLES}, "")
    kwargs: dict[str, Any] = {}
    if "name" in data:
        kwargs["name"] = data["name"]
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
