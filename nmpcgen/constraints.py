"""Path constraints of the OCP: the ``[[constraints]]`` tables of a config, their CasADi
expressions and the row layout that the generated C, the Python runtime and the manifest share.

Every constraint is a list of scalar rows ``lo <= h(x, u; cp) <= hi`` on the nodes it applies to
(default 1..N; node 0 is the measured state, which no input can change).  ``cp`` is the solver's
vector of constraint parameters: every number of a constraint (bounds, maxima, centres, radii)
is a run-time parameter, so a planner can move an obstacle without a rebuild.

Kinds (parameters):

``state``    ``states`` (names of state components, e.g. ``["pz"]``), ``min`` and/or ``max``
             (lists of the same length): ``min_i <= x[states_i] <= max_i``.
``tilt``     ``max_deg``: the angle between body z and world z at most ``max_deg`` degrees,
             through the quaternion without trigonometry: ``1 - 2 (qx^2 + qy^2) >= cos(max)``
             (the run-time parameter is ``cos_max``).
``speed``    ``max`` (m/s): ``|v|^2 <= max^2``.
``sphere``   ``centre`` (3), ``radius``: keep out of the ball, ``|p - c|^2 >= r^2``.
``cylinder`` ``centre`` (x, y), ``radius``: keep out of the vertical cylinder,
             ``(px - cx)^2 + (py - cy)^2 >= r^2``.
``expression`` ``function``: the name of one of the model's own constraints
             (:class:`nmpcgen.vehicle.Expression` in ``Model.constraints``, e.g. in a
             ``model = "file:..."`` model file), ``h(x, u, p, c) <= 0`` row by row; ``params``
             (optional table) overrides the defaults of its parameters ``c``, each a run-time
             parameter of the same name.  At node N the input is 0 (``nodes = [1, N - 1]``
             leaves the terminal node out).

``tilt`` also takes ``between`` (default 0): the tilt limit holds at that many evenly spaced
instants inside every interval after a node (k dt, (k + 1) dt) as well, the state there predicted
from ``(x_k, u_k)`` by one RK4 step of the nominal model (nominal parameters, no residual); a
node's limit alone lets the attitude swing past the limit between nodes.  These rows are not
applied at node N (no interval follows it).

Common keys: ``name`` (default: the kind, numbered if it repeats), ``nodes = [first, last]``
(inclusive, within 1..N; ``last = N - 1`` leaves the terminal node out), ``soft`` (default
false) with the slack weights ``l1`` (> 0) and ``l2`` (> 0).  A soft row gets a slack
``s >= 0`` (``h + s >= lo`` or ``h - s <= hi``; a two-sided soft state bound is two one-sided
rows), and the cost gains ``l1 s + l2 s^2`` in the units of the tracking cost
``sum (y - yref)^T W (y - yref)``: an exact penalty, so the constraint holds exactly whenever it
can and ``l1`` exceeds its multiplier.  Input bounds (``ocp.u_min``, ``ocp.u_max``) stay hard.
``ocp.rate_bound`` is an alias of a hard ``state`` constraint on ``wx, wy, wz`` named
``rate_bound``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, Mapping

from .config import _number, _vector
from .errors import ConfigError

#: Stands in for an absent bound in the generated C (finite, so no inf - inf can arise).
BIG = 1.0e300

#: Names of the state components per nominal model (the ``states`` of a ``state`` constraint).
STATE_NAMES = {
    "quadrotor": ("px", "py", "pz", "qw", "qx", "qy", "qz", "vx", "vy", "vz", "wx", "wy", "wz"),
    "double_integrator": ("px", "py", "pz", "vx", "vy", "vz"),
}

#: Parameters of each kind: (key, size or None for a list, required).
KINDS = {
    "state": (("states", None, True), ("min", None, False), ("max", None, False)),
    "tilt": (("max_deg", 1, True),),
    "speed": (("max", 1, True),),
    "sphere": (("centre", 3, True), ("radius", 1, True)),
    "cylinder": (("centre", 2, True), ("radius", 1, True)),
    "expression": (("function", 1, True), ("params", None, False)),
}
#: Keys of a kind that take no run-time parameter (structure: changing them needs a rebuild).
STRUCTURAL = {"tilt": (("between", 1, False),)}
#: Kinds whose multiplier-weighted curvature is positive semidefinite (added to the QP's Hessian).
CURVED_KINDS = ("tilt", "speed")
COMMON_KEYS = ("kind", "name", "soft", "l1", "l2", "nodes")
_NAME_RE = re.compile(r"^[a-z][a-z0-9_]{0,31}$")


def state_names(model: str, spec=None) -> tuple:
    names = getattr(spec, "state_names", None)
    if names:
        return tuple(names)
    return STATE_NAMES.get(model) or tuple(f"x{i}" for i in range(spec.nx))


@dataclass(frozen=True)
class Constraint:
    """One validated ``[[constraints]]`` table (see the module doc)."""

    kind: str
    name: str
    params: tuple  # ((key, value), ...) sorted by key; vectors as tuples
    nodes: tuple | None  # (first, last), inclusive; None: 1..N
    soft: bool = False
    l1: float = 0.0
    l2: float = 0.0

    def param(self, key, default=None):
        return dict(self.params).get(key, default)

    def span(self, N: int) -> tuple:
        """(first, last) node, inclusive."""
        return tuple(self.nodes) if self.nodes is not None else (1, N)

    def to_dict(self) -> dict:
        d = {"kind": self.kind, "name": self.name}
        if self.nodes is not None:
            d["nodes"] = list(self.nodes)
        for k, v in self.params:
            if self.kind == "expression":
                if k == "function":
                    d[k] = v
                elif k == "params" and v:
                    d[k] = {pk: list(pv) for pk, pv in v}
                continue
            d[k] = list(v) if isinstance(v, tuple) else v
        if self.soft:
            d.update(soft=True, l1=self.l1, l2=self.l2)
        return d

    # run-time parameters: (field, default values, (lo, hi) allowed range)
    def cp_fields(self) -> list[tuple[str, tuple, tuple]]:
        k = self.kind
        if k == "state":
            out = []
            for side in ("min", "max"):
                if self.param(side) is not None:
                    out.append((side, self.param(side), (-math.inf, math.inf)))
            return out
        if k == "tilt":
            return [("cos_max", (math.cos(math.radians(self.param("max_deg"))),), (-1.0, 1.0))]
        if k == "speed":
            return [("max", (self.param("max"),), (0.0, math.inf))]
        if k == "expression":
            return [(pk, pv, (-math.inf, math.inf)) for pk, pv in self.param("params")]
        return [
            ("centre", self.param("centre"), (-math.inf, math.inf)),
            ("radius", (self.param("radius"),), (0.0, math.inf)),
        ]

    def n_rows(self) -> int:
        """Rows of the constraint function at one node (a soft two-sided state bound: two)."""
        if self.kind == "state":
            n = len(self.param("states"))
            both = self.param("min") is not None and self.param("max") is not None
            return 2 * n if (self.soft and both) else n
        if self.kind == "tilt":
            return 1 + self.param("between", 0)
        if self.kind == "expression":
            return self.param("size")
        return 1

    def interval_row(self, j: int) -> bool:
        """Row j constrains a point inside the interval after its node (tilt ``between``): not at node N."""
        return self.kind == "tilt" and j >= 1

    def curved_row(self, j: int) -> bool:
        """Row j's multiplier-weighted curvature is positive semidefinite (joins the QP's Hessian)."""
        return self.kind in CURVED_KINDS and not self.interval_row(j)


def parse(value, model: str, spec, N: int, where: str = "constraints", vehicle=None) -> tuple:
    """Validate the ``constraints`` array (tables or :class:`Constraint` objects); ``vehicle``: the
    :class:`nmpcgen.vehicle.Model` (its own constraints, for kind ``expression``)."""
    if value is None:
        return ()
    if isinstance(value, (Mapping, str)) or not isinstance(value, (list, tuple)):
        raise ConfigError(
            f"{where}: expected an array of tables ([[constraints]]), got {type(value).__name__} {value!r}"
        )
    out, names = [], set()
    counts: dict[str, int] = {}
    for c in value:
        kind = c.kind if isinstance(c, Constraint) else (c.get("kind") if isinstance(c, Mapping) else None)
        counts[kind] = counts.get(kind, 0) + 1
    seen: dict[str, int] = {}
    for i, c in enumerate(value):
        w = f"{where}[{i}]"
        if isinstance(c, Constraint):
            c = c.to_dict()
        if not isinstance(c, Mapping):
            raise ConfigError(f"{w}: expected a table, got {type(c).__name__} {c!r}")
        if "kind" not in c:
            raise ConfigError(f"{w}.kind: missing; expected one of {sorted(KINDS)}")
        kind = c["kind"]
        if not isinstance(kind, str) or kind not in KINDS:
            raise ConfigError(f"{w}.kind: unknown constraint kind {kind!r}; expected one of {sorted(KINDS)}")
        allowed = COMMON_KEYS + tuple(k for k, _, _ in KINDS[kind] + STRUCTURAL.get(kind, ()))
        extra = sorted(set(c) - set(allowed))
        if extra:
            raise ConfigError(
                f"{w}.{extra[0]}: unknown key (value {c[extra[0]]!r}) for kind {kind!r}; "
                f"allowed keys are {', '.join(sorted(allowed))}"
            )
        for key, _, req in KINDS[kind]:
            if req and key not in c:
                raise ConfigError(
                    f"{w}.{key}: missing parameter of kind {kind!r}; expected "
                    f"{', '.join(k for k, _, r in KINDS[kind] if r)}"
                )
        seen[kind] = seen.get(kind, 0) + 1
        name = c.get("name", kind if counts[kind] == 1 else f"{kind}{seen[kind]}")
        if not isinstance(name, str) or not _NAME_RE.match(name):
            raise ConfigError(
                f"{w}.name: invalid name {name!r}; expected lower-case letters, digits and '_', "
                f"starting with a letter, at most 32 characters"
            )
        if name in names:
            raise ConfigError(f"{w}.name: {name!r} is used by another constraint; names must be unique")
        names.add(name)
        params = _params(kind, c, w, model, spec, vehicle)
        soft = c.get("soft", False)
        if not isinstance(soft, bool):
            raise ConfigError(f"{w}.soft: expected true or false, got {soft!r}")
        l1 = l2 = 0.0
        if soft:
            for key in ("l1", "l2"):
                if key not in c:
                    raise ConfigError(
                        f"{w}.{key}: missing; a soft constraint needs the slack weights l1 (exact "
                        f"L1 penalty) and l2 (quadratic), both > 0"
                    )
            l1 = _number(c["l1"], f"{w}.l1", lo=0, lo_open=True)
            l2 = _number(c["l2"], f"{w}.l2", lo=0, lo_open=True)
        else:
            for key in ("l1", "l2"):
                if key in c:
                    raise ConfigError(
                        f"{w}.{key}: slack weight (value {c[key]!r}) of a hard constraint; set soft = true or remove it"
                    )
        nodes = c.get("nodes")
        if nodes is None:
            out.append(Constraint(kind, name, params, None, soft, l1, l2))
            continue
        if (
            not isinstance(nodes, (list, tuple))
            or len(nodes) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in nodes)
        ):
            raise ConfigError(f"{w}.nodes: expected [first, last] (integers), got {nodes!r}")
        if not 1 <= nodes[0] <= nodes[1] <= N:
            raise ConfigError(
                f"{w}.nodes: value {list(nodes)!r} is out of range; expected 1 <= first <= last "
                f"<= N = {N} (node 0 is the measured state)"
            )
        out.append(Constraint(kind, name, params, tuple(nodes), soft, l1, l2))
    return tuple(out)


def _params(kind, c, w, model, spec, vehicle=None) -> tuple:
    p: dict[str, Any] = {}
    if kind == "state":
        names = state_names(model, spec)
        st = c["states"]
        if isinstance(st, str):
            st = [st]
        if not isinstance(st, (list, tuple)) or not st:
            raise ConfigError(f"{w}.states: expected a non-empty list of state names from {list(names)}, got {st!r}")
        for j, s in enumerate(st):
            if s not in names:
                raise ConfigError(
                    f"{w}.states[{j}]: unknown state {s!r} of model {model!r}; expected one of {list(names)}"
                )
        if len(set(st)) != len(st):
            raise ConfigError(f"{w}.states: states must not repeat, got {list(st)!r}")
        p["states"] = tuple(st)
        if "min" not in c and "max" not in c:
            raise ConfigError(f"{w}: missing parameter 'min' or 'max' of kind 'state'; expected at least one")
        for side in ("min", "max"):
            if side in c:
                v = c[side]
                if isinstance(v, (int, float)) and not isinstance(v, bool) and len(st) == 1:
                    v = [v]
                p[side] = _vector(v, f"{w}.{side}", len(st))
        if "min" in p and "max" in p:
            for j, (lo, hi) in enumerate(zip(p["min"], p["max"])):
                if not lo < hi:
                    raise ConfigError(
                        f"{w}.max[{j}]: value {hi!r} must be greater than {w}.min[{j}] = {lo!r} (inverted bounds)"
                    )
    elif kind == "tilt":
        if getattr(spec, "quaternion", None) is None:
            raise ConfigError(f"{w}.kind: 'tilt' needs an attitude quaternion, which model {model!r} does not have")
        p["max_deg"] = _number(c["max_deg"], f"{w}.max_deg", lo=0, hi=180, lo_open=True, hi_open=True)
        if "between" in c:
            b = _number(c["between"], f"{w}.between", lo=0, hi=9, integer=True)
            if b:
                p["between"] = int(b)
    elif kind == "speed":
        p["max"] = _number(c["max"], f"{w}.max", lo=0, lo_open=True)
    elif kind == "expression":
        p.update(_expression_params(c, w, model, vehicle))
    else:
        p["centre"] = _vector(c["centre"], f"{w}.centre", 3 if kind == "sphere" else 2)
        p["radius"] = _number(c["radius"], f"{w}.radius", lo=0, lo_open=True)
    return tuple(sorted(p.items()))


def _expression_params(c, w, model, vehicle) -> dict:
    offered = dict(getattr(vehicle, "constraints", None) or {})
    fn = c["function"]
    if not isinstance(fn, str) or fn not in offered:
        raise ConfigError(
            f"{w}.function: model {model!r} has no constraint expression {fn!r}; expected one of "
            f"{sorted(offered) or 'none (a model file defines them in Model.constraints)'}"
        )
    e = offered[fn]
    given = c.get("params", {})
    if not isinstance(given, Mapping):
        raise ConfigError(f"{w}.params: expected a table name -> number or list, got {given!r}")
    for k in given:
        if k not in e.params:
            raise ConfigError(
                f"{w}.params.{k}: unknown parameter (value {given[k]!r}) of expression {fn!r}; expected "
                f"{sorted(e.params) or 'none'}"
            )
    vals = []
    for k, default in e.params.items():
        n = 1 if isinstance(default, (int, float)) else len(default)
        v = given.get(k, default)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and n == 1:
            v = [v]
        vals.append((k, _vector(v, f"{w}.params.{k}", n)))
    return {"function": fn, "params": tuple(vals), "size": e.size}


def rate_bound_alias(rate_bound, names=("wx", "wy", "wz")) -> Constraint:
    """``ocp.rate_bound`` as the hard ``state`` constraint it stands for (nodes 1..N)."""
    rb = tuple(float(v) for v in rate_bound)
    return Constraint(
        "state", "rate_bound", (("max", rb), ("min", tuple(-v for v in rb)), ("states", tuple(names))), None
    )


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ConstraintLayout:
    """Where every constraint's rows, slacks and parameters sit: the one source for the C tables,
    the Python runtime and the manifest.

    * function rows ``0..nr-1``: the outputs of the per-node constraint function (each constraint's
      rows, in config order), evaluated at every node 1..N;
    * QP rows ``0..ng-1``: node-major (node 1 first), within a node the function rows of the
      constraints that cover it; ``rows[g] = (node, function row, slack or -1, side)`` with side
      +1 for ``h (+ s) >= lo``, -1 for ``h (- s) <= hi`` and 0 for a hard two-sided row;
    * slacks ``0..ns-1``: one per soft QP row, in QP-row order, with its weights;
    * parameters ``0..ncp-1``: each constraint's fields in order."""

    items: tuple  # Constraint, config order
    N: int

    @property
    def func_rows(self) -> list[tuple[int, int, int]]:
        """(constraint index, row within it, side) of each function row."""
        out = []
        for ci, c in enumerate(self.items):
            n = c.n_rows()
            if c.kind == "state":
                ncomp = len(c.param("states"))
                has_lo, has_hi = c.param("min") is not None, c.param("max") is not None
                for j in range(n):
                    if c.soft and has_lo and has_hi:
                        out.append((ci, j, +1 if j < ncomp else -1))
                    elif c.soft:
                        out.append((ci, j, +1 if has_lo else -1))
                    else:
                        out.append((ci, j, 0))
            else:
                side = -1 if c.kind in ("speed", "expression") else +1
                for j in range(n):
                    out.append((ci, j, side))
        return out

    @property
    def nr(self) -> int:
        return len(self.func_rows)

    @property
    def rows(self) -> list[tuple[int, int, int, int]]:
        out, ns = [], 0
        fr = self.func_rows
        for k in range(1, self.N + 1):
            for r, (ci, j, side) in enumerate(fr):
                c = self.items[ci]
                first, last = c.span(self.N)
                if first <= k <= last and not (k == self.N and c.interval_row(j)):
                    if c.soft:
                        out.append((k, r, ns, side))
                        ns += 1
                    else:
                        out.append((k, r, -1, 0 if c.kind == "state" else side))
        return out

    @property
    def ng(self) -> int:
        return len(self.rows)

    @property
    def ns(self) -> int:
        return sum(1 for r in self.rows if r[2] >= 0)

    @property
    def params(self) -> list[tuple[int, str, int, int, tuple, tuple]]:
        """(constraint index, field, offset, size, defaults, range) of every parameter field."""
        out, off = [], 0
        for ci, c in enumerate(self.items):
            for fld, vals, rng in c.cp_fields():
                out.append((ci, fld, off, len(vals), tuple(vals), rng))
                off += len(vals)
        return out

    @property
    def ncp(self) -> int:
        return sum(p[3] for p in self.params)

    def cp_default(self) -> list[float]:
        return [v for p in self.params for v in p[4]]

    def slack_weights(self) -> list[tuple[float, float]]:
        return [
            (self.items[self.func_rows[r][0]].l1, self.items[self.func_rows[r][0]].l2)
            for (_, r, s, _) in self.rows
            if s >= 0
        ]

    @property
    def curved(self) -> bool:
        return any(c.kind in CURVED_KINDS for c in self.items)

    def shift_tables(self) -> tuple[list[int], list[int]]:
        """Per QP row: the same row one node earlier (-1 if none) and whether it belongs to node N
        (the last node keeps the constraints it had, as the input bounds do)."""
        index = {(k, r): g for g, (k, r, _, _) in enumerate(self.rows)}
        to = [index.get((k - 1, r), -1) for (k, r, _, _) in self.rows]
        last = [int(k == self.N) for (k, _, _, _) in self.rows]
        return to, last

    def to_dict(self) -> dict:
        return {
            "ng": self.ng,
            "ns": self.ns,
            "ncp": self.ncp,
            "nr": self.nr,
            "items": [dict(c.to_dict(), soft=c.soft, nodes=list(c.span(self.N))) for c in self.items],
            "func_rows": [list(r) for r in self.func_rows],
            "rows": [list(r) for r in self.rows],
            "params": [
                {
                    "constraint": self.items[ci].name,
                    "field": f,
                    "offset": o,
                    "size": n,
                    "default": list(d),
                    "range": [_json_number(rng[0]), _json_number(rng[1])],
                }
                for ci, f, o, n, d, rng in self.params
            ],
        }


def _json_number(v):
    return None if math.isinf(v) else v


def layout(cfg) -> ConstraintLayout:
    items = list(cfg.all_constraints())
    return ConstraintLayout(tuple(items), cfg.ocp.N)


# --------------------------------------------------------------------------------------------
def _nominal_rk4(cfg, x, u, tau):
    """The state ``tau`` after (x, u) by one RK4 step of the nominal model at nominal parameters."""
    m = cfg.vehicle
    p = m.parameter_values()

    def f(xx):
        return m.dynamics(xx, u, p)

    k1 = f(x)
    k2 = f(x + 0.5 * tau * k1)
    k3 = f(x + 0.5 * tau * k2)
    k4 = f(x + tau * k3)
    return x + tau / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def expressions(cfg, lay: ConstraintLayout, x, u, cp):
    """CasADi expressions of the function rows at one node: (h, lo, hi) lists, lo/hi of an absent
    side = -BIG / +BIG.  ``x``, ``u``, ``cp`` are SX vectors."""
    import casadi as ca

    spec = cfg.spec
    names = state_names(cfg.model, spec)
    offs = {(ci, f): (o, n) for ci, f, o, n, _, _ in lay.params}

    def P(ci, f, j=0):
        return cp[offs[(ci, f)][0] + j]

    hs, los, his = [], [], []
    user: dict = {}
    for ci, j, side in lay.func_rows:
        c = lay.items[ci]
        if c.kind == "state":
            st = c.param("states")
            comp = j % len(st)
            h = x[names.index(st[comp])]
            lo = P(ci, "min", comp) if c.param("min") is not None else -BIG
            hi = P(ci, "max", comp) if c.param("max") is not None else BIG
            if side == +1:
                hi = BIG
            elif side == -1:
                lo = -BIG
        elif c.kind == "tilt":
            qi = spec.quaternion
            xt = x if j == 0 else _nominal_rk4(cfg, x, u, j * cfg.ocp.dt / (1 + c.param("between", 0)))
            h = 1 - 2 * (xt[qi + 1] ** 2 + xt[qi + 2] ** 2)
            lo, hi = P(ci, "cos_max"), BIG
        elif c.kind == "expression":
            if ci not in user:
                cd = {}
                for pk, pv in c.param("params"):
                    o = offs[(ci, pk)][0]
                    cd[pk] = cp[o] if len(pv) == 1 else ca.vertcat(*[cp[o + i] for i in range(len(pv))])
                user[ci] = cfg.vehicle.constraint_expr(c.param("function"), x, u, cd, where=f"constraint {c.name!r}")
            h = user[ci][j]
            lo, hi = -BIG, 0.0
        elif c.kind == "speed":
            vi = spec.v_index
            h = x[vi] ** 2 + x[vi + 1] ** 2 + x[vi + 2] ** 2
            lo, hi = -BIG, P(ci, "max") ** 2
        else:
            pi = spec.p_index
            n = 3 if c.kind == "sphere" else 2
            h = sum((x[pi + a] - P(ci, "centre", a)) ** 2 for a in range(n))
            lo, hi = P(ci, "radius") ** 2, BIG
        hs.append(h)
        los.append(lo)
        his.append(hi)
    return hs, los, his
