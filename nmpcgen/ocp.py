"""The discretised optimal control problem as CasADi functions (docs/design.md, "The optimal control problem").  No I/O here.

* :func:`stage_functions` gives the per-node functions that the C solver calls N times:
  RK4 with the Taylor residual in every stage, and its Jacobians.
* :func:`build_nlp` gives the same discretised problem as an NLP for IPOPT, with either the frozen
  Taylor slots or the exact network in the dynamics: the correctness oracle of the RTI solver.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import casadi as ca
import numpy as np

from . import constraints as cons
from .config import Config
from .layout import SlotLayout
from .model import apply_output, features, nominal, taylor


def layout_of(cfg: Config, with_residual: bool) -> SlotLayout:
    if not with_residual:
        return SlotLayout.none()
    return SlotLayout(cfg.residual.n_in, cfg.residual.n_out, cfg.residual.order)


def parameter_dict(cfg: Config, par=None) -> dict:
    """The model's ``p`` dict: fixed parameters at their nominal values, the run-time ones
    (:attr:`Config.runtime_parameters`) read from ``par`` (a CasADi vector of length ``cfg.npar``;
    None: their nominal values too)."""
    if par is None or not cfg.npar:
        return cfg.vehicle.parameter_values()
    runtime = {name: (par[off] if n == 1 else par[off : off + n]) for name, n, off, _ in cfg.runtime_parameters}
    return cfg.vehicle.parameter_values(runtime)


def nominal_parameters(cfg: Config) -> np.ndarray:
    """The nominal values of the run-time parameter vector (length ``cfg.npar``)."""
    return np.array([v for r in cfg.runtime_parameters for v in r[3]], dtype=float)


def continuous_dynamics(cfg: Config, residual: Callable | None, par=None):
    """x' = f_nominal(x, u) + output_map(g(phi(x, u))); ``residual`` maps z to y (or None);
    ``par``: the run-time parameter vector (see :func:`parameter_dict`)."""
    params = parameter_dict(cfg, par)
    f_nom = nominal(cfg, params)

    def f(x, u):
        xd = f_nom(x, u)
        if residual is not None:
            xd = apply_output(xd, x, residual(features(x, u, cfg.residual, cfg, params)), cfg.residual, cfg)
        return xd

    return f


def rk4(f, x, u, dt):
    k1 = f(x, u)
    k2 = f(x + 0.5 * dt * k1, u)
    k3 = f(x + 0.5 * dt * k2, u)
    k4 = f(x + dt * k3, u)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


#: Taylor orders whose node the generated C evaluates as a stage loop (:class:`StagePieces`).
STAGE_LOOP_ORDERS = (2,)


@dataclass
class StageFunctions:
    dyn: ca.Function  # (x, u, p[, par]) -> x_next
    lin: ca.Function  # (x, u, p[, par]) -> (x_next, A, B)
    feat: ca.Function  # (x, u[, par]) -> z   (only with a residual)
    layout: SlotLayout
    npar: int = 0  # run-time parameters: the functions take them as their last input
    con: ca.Function | None = None  # (x, u, cp) -> (rlo, rhi, Cx, Cu): the constraint rows, if any
    con_hess: ca.Function | None = None  # (x, u, cp, mu) -> M = d2/dx2 sum_r mu_r h_r (convex kinds)
    #: c-exact: (x, u, p1[, p2[, p3]][, par]) -> z_i, the network input at RK4 stage point i = 2, 3, 4; lin then
    #: takes the slots of all four stage points (x, u, p1, p2, p3, p4[, par])
    zstage: tuple[ca.Function, ...] = ()
    stages: "StagePieces | None" = None  # order 2: the pieces of one RK4 stage (see StagePieces)


def rk4_stage_points(fs, x, u, dt):
    """RK4 with its own right-hand side per stage (``fs``: four functions of (x, u)): (x_next, [X_1..X_4]), X_i
    the state at which stage i evaluates (X_1 = x, X_2 = x + dt/2 k_1, X_3 = x + dt/2 k_2, X_4 = x + dt k_3)."""
    X1 = x
    k1 = fs[0](X1, u)
    X2 = x + 0.5 * dt * k1
    k2 = fs[1](X2, u)
    X3 = x + 0.5 * dt * k2
    k3 = fs[2](X3, u)
    X4 = x + dt * k3
    k4 = fs[3](X4, u)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4), [X1, X2, X3, X4]


@dataclass
class StagePieces:
    """One RK4 stage of an order-2 Taylor node without the network, for the generated C's stage
    loop (``templates/casadi_rk4_stages.c.j2``): there the Taylor model's value y and Jacobian
    M = dy/dz are contracted in loops at each stage point, so the Hessian slots never enter an SX
    graph (expanded, they made the straight-line Jacobian of the node about 60k operations).

    The tangents are dense column-major (rows, NX + NU) matrices: d/d(x, u) of the node's inputs.

    * ``z``: (x_s, dx_s, u[, par]) -> (z, dz): the features at the stage point, dz = dphi/d(x, u)
    * ``k``: (x_s, dx_s, u, y, dy[, par]) -> (k, dk): k = f(x_s, u) + output map of y, its tangent
    * ``f``: (x_s, u, y[, par]) -> k, the same without tangents (the node's value)"""

    z: ca.Function
    k: ca.Function
    f: ca.Function


def constraint_functions(cfg: Config, prefix: str):
    """(``<prefix>_con``, ``<prefix>_conhess``) or (None, None) without constraints.

    ``<prefix>_conhess(x, u, cp, mu) -> M``: the curvature the rows' multipliers add to the
    Lagrangian's state Hessian, ``M = d2/dx2 sum_r mu_r h_r`` with ``mu_r`` = (multiplier of the
    upper side) - (multiplier of the lower side), over the rows of the kinds whose term is
    positive semidefinite by construction (tilt: a lower bound on a concave h; speed: an upper
    bound on a convex h).  Keep-out rows (a lower bound on a convex h: a concave term) and linear
    rows add none, so the QP stays convex; their curvature is left to the Gauss-Newton model."""
    con = constraint_function(cfg, prefix)
    if con is None:
        return None, None
    lay = cons.layout(cfg)
    curv = [r for r, (ci, j, _) in enumerate(lay.func_rows) if lay.items[ci].curved_row(j)]
    if not curv:
        return con, None
    x = ca.SX.sym("x", cfg.nx)
    u = ca.SX.sym("u", cfg.nu)
    cp = ca.SX.sym("cp", max(lay.ncp, 1))
    mu = ca.SX.sym("mu", lay.nr)
    hs, _, _ = cons.expressions(cfg, lay, x, u, cp)
    lag = sum(mu[r] * hs[r] for r in curv)
    M, _ = ca.hessian(lag, x)
    hess = ca.Function(f"{prefix}_conhess", [x, u, cp, mu], [M], ["x", "u", "cp", "mu"], ["M"], {"cse": True})
    return con, hess


def constraint_function(cfg: Config, prefix: str) -> ca.Function | None:
    """``<prefix>_con(x, u, cp) -> (rlo, rhi, Cx, Cu)``: the constraint function rows at one node
    (:class:`nmpcgen.constraints.ConstraintLayout`), linearised at (x, u) as
    ``rlo <= Cx dx + Cu du <= rhi`` with ``rlo = lo - h``, ``rhi = hi - h``."""
    lay = cons.layout(cfg)
    if not lay.nr:
        return None
    x = ca.SX.sym("x", cfg.nx)
    u = ca.SX.sym("u", cfg.nu)
    cp = ca.SX.sym("cp", max(lay.ncp, 1))
    hs, los, his = cons.expressions(cfg, lay, x, u, cp)
    h = ca.vertcat(*hs)
    rlo = ca.vertcat(*los) - h
    rhi = ca.vertcat(*his) - h
    return ca.Function(
        f"{prefix}_con",
        [x, u, cp],
        [rlo, rhi, ca.jacobian(h, x), ca.jacobian(h, u)],
        ["x", "u", "cp"],
        ["rlo", "rhi", "Cx", "Cu"],
        {"cse": True},
    )


def stage_functions(
    cfg: Config, layout: SlotLayout, prefix: str, exact: Callable | None = None, stage_points: bool = False
) -> StageFunctions:
    """Per-node CasADi functions, named ``<prefix>_dyn``, ``<prefix>_lin``, ``<prefix>_feat``.

    With ``exact`` (a CasADi-callable network z -> y, the "casadi" backend) the exact network sits
    in every RK4 stage and there are no slots; otherwise the Taylor model of ``layout``.  With
    run-time parameters (``cfg.npar > 0``) every function takes the parameter vector ``par`` last.

    ``stage_points`` (the "c-exact" backend, an order-1 ``layout``): ``lin`` takes one slot vector per RK4 stage,
    each the network's value and Jacobian at that stage's own point (``zstage`` gives the points' network
    inputs, stage by stage); an order-1 Taylor model evaluated at its expansion point is the network's value,
    and its derivative the network's Jacobian, so x_next, A and B are the exact network's.  ``dyn`` keeps one
    slot vector (the test vectors' plant)."""
    NX, NU = cfg.nx, cfg.nu
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    p = ca.SX.sym("p", max(layout.nslot, 1))
    npar = cfg.npar
    par = ca.SX.sym("par", npar) if npar else None
    extra, extra_names = ([par], ["par"]) if npar else ([], [])
    if exact is not None:
        if layout.order:
            raise ValueError("the exact-network backend has no slots")
        residual = exact
    else:
        residual = (lambda z: taylor(z, p, layout)) if layout.order else None
    xn = rk4(continuous_dynamics(cfg, residual, par), x, u, cfg.ocp.dt)
    A = ca.jacobian(xn, x)
    B = ca.jacobian(xn, u)
    dyn = ca.Function(
        f"{prefix}_dyn", [x, u, p, *extra], [xn], ["x", "u", "p", *extra_names], ["x_next"], {"cse": True}
    )
    lin = ca.Function(
        f"{prefix}_lin",
        [x, u, p, *extra],
        [xn, A, B],
        ["x", "u", "p", *extra_names],
        ["x_next", "A", "B"],
        {"cse": True},
    )
    if layout.order:
        z = features(x, u, cfg.residual, cfg, parameter_dict(cfg, par))
        feat = ca.Function(f"{prefix}_feat", [x, u, *extra], [z], ["x", "u", *extra_names], ["z"], {"cse": True})
    else:
        feat = ca.Function(f"{prefix}_feat", [x, u, *extra], [ca.SX.zeros(1, 1)], ["x", "u", *extra_names], ["z"])
    zstage: tuple[ca.Function, ...] = ()
    if stage_points:
        if layout.order != 1:
            raise ValueError("the stage-point backend takes an order-1 slot layout")
        ps = [p] + [ca.SX.sym(f"p{i}", layout.nslot) for i in (2, 3, 4)]
        fs = [continuous_dynamics(cfg, lambda z, q=q: taylor(z, q, layout), par) for q in ps]
        xn, points = rk4_stage_points(fs, x, u, cfg.ocp.dt)
        pnames = ["p", "p2", "p3", "p4"]
        lin = ca.Function(
            f"{prefix}_lin",
            [x, u, *ps, *extra],
            [xn, ca.jacobian(xn, x), ca.jacobian(xn, u)],
            ["x", "u", *pnames, *extra_names],
            ["x_next", "A", "B"],
            {"cse": True},
        )
        params = parameter_dict(cfg, par)
        zstage = tuple(
            ca.Function(
                f"{prefix}_zstage{i + 1}",
                [x, u, *ps[:i], *extra],
                [features(points[i], u, cfg.residual, cfg, params)],
                ["x", "u", *pnames[:i], *extra_names],
                ["z"],
                {"cse": True},
            )
            for i in (1, 2, 3)
        )
    con, con_hess = constraint_functions(cfg, prefix)
    stages = stage_pieces(cfg, layout, prefix) if exact is None and layout.order in STAGE_LOOP_ORDERS else None
    return StageFunctions(dyn, lin, feat, layout, npar=npar, con=con, con_hess=con_hess, stages=stages, zstage=zstage)


def stage_pieces(cfg: Config, layout: SlotLayout, prefix: str) -> StagePieces:
    """The :class:`StagePieces` of ``cfg``'s node, named ``<prefix>_stage_z``, ``_stage_k``, ``_stage_f``
    (run-time parameters, if any, last)."""
    NX, NU = cfg.nx, cfg.nu
    xs = ca.SX.sym("x", NX)
    dxs = ca.SX.sym("dx", NX, NX + NU)
    u = ca.SX.sym("u", NU)
    y = ca.SX.sym("y", layout.n_out)
    dy = ca.SX.sym("dy", layout.n_out, NX + NU)
    par = ca.SX.sym("par", cfg.npar) if cfg.npar else None
    extra, extra_names = ([par], ["par"]) if cfg.npar else ([], [])

    def tangent(e, ins):  # d e / d(x, u) through the stage point: sum of jacobian(e, a) @ da
        d = ca.mtimes(ca.jacobian(e, xs), dxs)
        du = ca.jacobian(e, u)
        d = ca.horzcat(d[:, :NX], d[:, NX:] + du)
        for a, da in ins:
            d = d + ca.mtimes(ca.jacobian(e, a), da)
        return d

    z = features(xs, u, cfg.residual, cfg, parameter_dict(cfg, par))
    k = continuous_dynamics(cfg, lambda _z: y, par)(xs, u)
    opts = {"cse": True}
    fz = ca.Function(
        f"{prefix}_stage_z",
        [xs, dxs, u, *extra],
        [z, tangent(z, [])],
        ["x", "dx", "u", *extra_names],
        ["z", "dz"],
        opts,
    )
    fk = ca.Function(
        f"{prefix}_stage_k",
        [xs, dxs, u, y, dy, *extra],
        [k, tangent(k, [(y, dy)])],
        ["x", "dx", "u", "y", "dy", *extra_names],
        ["k", "dk"],
        opts,
    )
    ff = ca.Function(f"{prefix}_stage_f", [xs, u, y, *extra], [k], ["x", "u", "y", *extra_names], ["k"], opts)
    return StagePieces(fz, fk, ff)


def feature_function(cfg: Config) -> ca.Function:
    """z = phi(x, u) with the run-time parameters at their nominal values."""
    x = ca.SX.sym("x", cfg.nx)
    u = ca.SX.sym("u", cfg.nu)
    return ca.Function("phi", [x, u], [features(x, u, cfg.residual, cfg)])


# ---------------------------------------------------------------------------------------------
def shaped_reference(cfg: Config, x0, yref) -> np.ndarray:
    """The reference the generated C's cost uses at a fixed point (its first node at ``x0``) with
    ``[robust] approach_speed``: the tracking error d = p_ref_0 - p_0 that node k is asked to close
    is limited to ``approach_radius + approach_speed * k dt``, the velocity reference gains
    ``approach_speed`` along d.  Unchanged without it."""
    rb = cfg.robust
    yref = np.array(yref, dtype=float)
    if rb.approach_speed <= 0:
        return yref
    pi, vi = cfg.spec.p_index, cfg.spec.v_index
    d = yref[0, pi : pi + 3] - np.asarray(x0, dtype=float)[pi : pi + 3]
    L = float(np.linalg.norm(d))
    for k in range(yref.shape[0]):
        rk = rb.approach_radius + rb.approach_speed * k * cfg.ocp.dt
        if L > rk:
            yref[k, pi : pi + 3] -= d * (1.0 - rk / L)
            yref[k, vi : vi + 3] += rb.approach_speed * d / L
    return yref


# ---------------------------------------------------------------------------------------------
def node_cost(cfg: Config, x, xref, w):
    """State cost of one node, e^T diag(w) e with the error e of the generated C (``[robust]``):
    the quaternion part against the nearer of q_ref and -q_ref (``attitude_error =
    "double_cover"``), and beyond ``position_clamp`` a position cost that grows linearly with the
    weighted distance d = sqrt(e_p^T W_p e_p) (Huber: d^2 up to c, then 2 c d - c^2)."""
    w = np.asarray(w, dtype=float)
    xref = np.asarray(xref, dtype=float)
    e = x - xref
    rb = cfg.robust
    qi, pi = cfg.spec.quaternion, cfg.spec.p_index
    mask = np.ones(cfg.nx)
    J = 0
    if qi is not None and rb.attitude_error == "double_cover":
        mask[qi : qi + 4] = 0.0
        wq = w[qi : qi + 4]
        em, ep = x[qi : qi + 4] - xref[qi : qi + 4], x[qi : qi + 4] + xref[qi : qi + 4]
        J = J + ca.fmin(ca.sum1(wq * em * em), ca.sum1(wq * ep * ep))
    wp = w[pi : pi + 3]
    c = float(rb.position_clamp * np.sqrt(wp.sum() / 3.0))
    if c > 0:
        mask[pi : pi + 3] = 0.0
        d2 = ca.sum1(wp * e[pi : pi + 3] * e[pi : pi + 3])
        J = J + ca.if_else(d2 <= c * c, d2, 2 * c * ca.sqrt(d2 + 1e-300) - c * c, True)
    if qi is not None and rb.tilt_max > 0:
        s_max = float((1.0 - np.cos(np.radians(rb.tilt_max))) / 2.0)
        r = ca.fmax(0, x[qi + 1] * x[qi + 1] + x[qi + 2] * x[qi + 2] - s_max)
        J = J + rb.tilt_weight * r * r
    return J + ca.sum1(mask * w * e * e)


# ---------------------------------------------------------------------------------------------
def _stage_values(cfg: Config, params) -> np.ndarray:
    """Run-time parameter values per stage, (N, npar): ``params`` None (nominal), a dict name ->
    value (every stage) or an (N, npar) array."""
    N = cfg.ocp.N
    base = nominal_parameters(cfg)
    if params is None:
        return np.tile(base, (N, 1))
    if isinstance(params, dict):
        out = base.copy()
        for name, n, off, _ in cfg.runtime_parameters:
            if name in params:
                out[off : off + n] = np.asarray(params[name], dtype=float).ravel()
        unknown = set(params) - {r[0] for r in cfg.runtime_parameters}
        if unknown:
            raise ValueError(f"params: unknown run-time parameter(s) {sorted(unknown)}")
        return np.tile(out, (N, 1))
    return np.asarray(params, dtype=float).reshape(N, cfg.npar)


def build_nlp(
    cfg: Config,
    x0,
    yref,
    *,
    slots=None,
    layout: SlotLayout | None = None,
    residual: Callable | None = None,
    cp=None,
    params=None,
    weights=None,
    bounds=None,
):
    """The discretised OCP of the C solver as an NLP in w = [x_0, u_0, x_1, u_1, ..., x_N].

    Dynamics residual: none, the Taylor model with frozen ``slots`` (N x nslot, with ``layout``),
    or ``residual`` (a CasADi-callable exact network z -> y).  ``yref`` is (N+1) x (NX+NU); the
    cost is sum_k (y_k - yref_k)^T W (y_k - yref_k) + (x_N - xref_N)^T W_N (x_N - xref_N) with the
    diagonal weights of the config, exactly as in the generated C.  ``params``: the run-time
    parameters (see :func:`_stage_values`); ``weights``: (Q, R, Q_terminal) replacing the config's
    (None entries keep them); ``bounds``: (u_min, u_max) likewise.
    The ``[[constraints]]`` (and ``ocp.rate_bound``) enter as the C solver has them: the rows
    ``lo <= h(x_k, u_k; cp) <= hi`` on their nodes, a soft row with a slack ``s >= 0`` at the end
    of w (``h + s >= lo`` or ``h - s <= hi``) and ``l1 s + l2 s^2`` in the cost; ``cp`` defaults to
    the config's parameter values.
    Returns (solver_dict, lbw, ubw, lbg, ubg, unpack, pack) where unpack(w) -> (X (N+1,NX), U (N,NU));
    the slacks are ``w[-ns:]`` in the order of the layout's slacks.
    """
    N, dt = cfg.ocp.N, cfg.ocp.dt
    NX, NU = cfg.nx, cfg.nu
    Qw, Rw, QNw = weights if weights is not None else (None, None, None)
    W = np.concatenate([cfg.ocp.Q if Qw is None else Qw, cfg.ocp.R if Rw is None else Rw]).astype(float)
    WN = np.asarray(cfg.ocp.Q_terminal if QNw is None else QNw, dtype=float)
    umin, umax = bounds if bounds is not None else (None, None)
    umin = np.asarray(cfg.ocp.u_min if umin is None else umin, dtype=float)
    umax = np.asarray(cfg.ocp.u_max if umax is None else umax, dtype=float)
    npar = cfg.npar
    PV = _stage_values(cfg, params)
    Ps = ca.SX.sym("par", npar) if npar else None
    pin = [Ps] if npar else []
    yref = shaped_reference(cfg, x0, np.asarray(yref, dtype=float).reshape(N + 1, NX + NU))
    xs = [ca.MX.sym(f"x{k}", NX) for k in range(N + 1)]
    us = [ca.MX.sym(f"u{k}", NU) for k in range(N)]
    if slots is not None:
        P = ca.SX.sym("p", layout.nslot)
        xs_ = ca.SX.sym("x", NX)
        us_ = ca.SX.sym("u", NU)
        fk = ca.Function(
            "fk", [xs_, us_, P, *pin], [rk4(continuous_dynamics(cfg, lambda z: taylor(z, P, layout), Ps), xs_, us_, dt)]
        )
        slots = np.asarray(slots, dtype=float).reshape(N, layout.nslot)
        step = lambda k, xk, uk: fk(xk, uk, slots[k], *([PV[k]] if npar else []))  # noqa: E731
    else:
        xs_ = ca.SX.sym("x", NX)
        us_ = ca.SX.sym("u", NU)
        f1 = ca.Function("f1", [xs_, us_, *pin], [rk4(continuous_dynamics(cfg, residual, Ps), xs_, us_, dt)])
        step = lambda k, xk, uk: f1(xk, uk, *([PV[k]] if npar else []))  # noqa: E731
    J = 0
    g = [xs[0] - np.asarray(x0, dtype=float)]
    for k in range(N):
        J = J + node_cost(cfg, xs[k], yref[k, :NX], W[:NX])
        eu = us[k] - yref[k, NX:]
        J = J + ca.sum1(W[NX:] * eu * eu)
        g.append(step(k, xs[k], us[k]) - xs[k + 1])
    J = J + node_cost(cfg, xs[N], yref[N, :NX], WN)
    lbg = [np.zeros(NX * (N + 1))]
    ubg = [np.zeros(NX * (N + 1))]
    lay = cons.layout(cfg)
    slacks = []
    if lay.ng:
        cpv = np.asarray(lay.cp_default() if cp is None else cp, dtype=float).ravel()
        xs_ = ca.SX.sym("x", NX)
        us_ = ca.SX.sym("u", NU)
        cps = ca.SX.sym("cp", max(lay.ncp, 1))
        hs, los, his = cons.expressions(cfg, lay, xs_, us_, cps)
        hf = ca.Function("hf", [xs_, us_, cps], [ca.vertcat(*hs)])
        cpv1 = cpv if lay.ncp else np.zeros(1)
        bf = ca.Function("bf", [cps], [ca.vertcat(*los), ca.vertcat(*his)])
        lo_all, hi_all = (np.asarray(v).ravel() for v in bf(cpv1))
        s_all = ca.MX.sym("s", lay.ns) if lay.ns else None
        sw = lay.slack_weights()
        for k, r, si, side in lay.rows:
            hk = hf(xs[k], us[k] if k < N else np.zeros(NU), cpv1)
            lo, hi = float(lo_all[r]), float(hi_all[r])
            lo = -np.inf if lo <= -cons.BIG else lo
            hi = np.inf if hi >= cons.BIG else hi
            gk = hk[r]
            if si >= 0:
                sk = s_all[si]
                gk = gk + sk if side > 0 else gk - sk
                J = J + sw[si][0] * sk + sw[si][1] * sk * sk
            g.append(gk)
            lbg.append(np.array([lo]))
            ubg.append(np.array([hi]))
        if lay.ns:
            slacks.append(s_all)
    w = []
    lbw, ubw = [], []
    for k in range(N + 1):
        w.append(xs[k])
        lbw.append(-np.inf * np.ones(NX))
        ubw.append(np.inf * np.ones(NX))
        if k < N:
            w.append(us[k])
            lbw.append(umin)
            ubw.append(umax)
    for sv in slacks:
        w.append(sv)
        lbw.append(np.zeros(lay.ns))
        ubw.append(np.full(lay.ns, np.inf))
    wv = ca.vertcat(*w)
    gv = ca.vertcat(*g)
    nlp = {"x": wv, "f": J, "g": gv}

    def unpack(sol):
        sol = np.asarray(sol).ravel()
        X = np.zeros((N + 1, NX))
        U = np.zeros((N, NU))
        i = 0
        for k in range(N + 1):
            X[k] = sol[i : i + NX]
            i += NX
            if k < N:
                U[k] = sol[i : i + NU]
                i += NU
        return X, U

    def pack(X, U, S=None):
        out = []
        for k in range(N + 1):
            out.append(X[k])
            if k < N:
                out.append(U[k])
        if lay.ns:
            out.append(np.zeros(lay.ns) if S is None else np.asarray(S, dtype=float))
        return np.concatenate(out)

    return nlp, np.concatenate(lbw), np.concatenate(ubw), np.concatenate(lbg), np.concatenate(ubg), unpack, pack


def solve_ipopt(cfg: Config, x0, yref, X0=None, U0=None, tol: float = 1e-12, **kw):
    """Solve the discretised NLP with IPOPT; returns (X, U, stats).  With constraints, ``stats``
    also holds ``slacks`` (ns) and ``g`` / ``lam_g`` of the constraint rows (after the
    dynamics rows) as ``con_g``, ``con_lam``."""
    nlp, lbw, ubw, lbg, ubg, unpack, pack = build_nlp(cfg, x0, yref, **kw)
    opts = {
        "ipopt.tol": tol,
        "ipopt.constr_viol_tol": tol,
        "ipopt.acceptable_tol": tol,
        "ipopt.print_level": 0,
        "print_time": False,
        "ipopt.max_iter": 3000,
        "ipopt.bound_relax_factor": 0.0,
        "ipopt.mu_strategy": "adaptive",
    }
    solver = ca.nlpsol("oracle", "ipopt", nlp, opts)
    N = cfg.ocp.N
    if X0 is None:
        X0 = np.tile(np.asarray(x0, dtype=float), (N + 1, 1))
    if U0 is None:
        U0 = np.tile(np.asarray(cfg.u_rest), (N, 1))
    res = solver(x0=pack(X0, U0), lbx=lbw, ubx=ubw, lbg=lbg, ubg=ubg)
    X, U = unpack(res["x"])
    stats = dict(solver.stats())
    lay = cons.layout(cfg)
    nd = cfg.nx * (N + 1)
    stats["slacks"] = np.asarray(res["x"]).ravel()[len(lbw) - lay.ns :] if lay.ns else np.zeros(0)
    stats["con_g"] = np.asarray(res["g"]).ravel()[nd:]
    stats["con_lam"] = np.asarray(res["lam_g"]).ravel()[nd:]
    stats["con_lbg"], stats["con_ubg"] = lbg[nd:], ubg[nd:]
    return X, U, stats
