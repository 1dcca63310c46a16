"""Render a solver's self-contained C artefact (docs/design.md, "The artefact").

The artefact is the list of files in :data:`TEMPLATES` (template -> output, every output named
after the solver) plus the stage functions emitted from CasADi's graph and ``manifest.json``.
Rendering is deterministic (sorted keys, no timestamps, no host paths) and a file is written only
when its content changed, so ``make`` stays incremental.
"""

from __future__ import annotations

import math

import casadi as ca

from . import artefact
from .artefact import STATUSES, c_sources
from .backends import get as get_backend
from .checkflight import template_context as check_flight_context
from .config import Config
from .constraints import layout as constraint_layout
from .emit import _c_const, emit_function, emit_lanes, prototype
from .errors import BuildError
from .layout import SlotLayout
from .ocp import stage_functions
from .templating import environment, render_template
from .version import __version__

#: (template, output name pattern): the declarative list of rendered files.
TEMPLATES = [
    ("nmpc.h.j2", "{name}_nmpc.h"),
    ("nmpc.c.j2", "{name}_nmpc.c"),
    ("qp.h.j2", "{name}_qp.h"),
    ("qp.c.j2", "{name}_qp.c"),
    ("cffi.h.j2", "{name}_cffi.h"),
    ("Makefile.j2", "Makefile"),
    ("main.c.j2", "main_{name}.c"),
    ("README.md.j2", "README.md"),
    # the libtorch C++ runner (nmpcgen.deploy; README "Deploying on the board")
    ("runner/CMakeLists.txt.j2", "runner/CMakeLists.txt"),
    ("runner/{runner}.cpp.j2", "runner/runner_{name}.cpp"),  # one variant of runner/runner.cpp.j2
]
#: The runner's variant by where the network runs: libtorch, the generated C, or none.
RUNNERS = {"torch": "torch", "c": "c_network", "none": "nominal"}
#: The QP solver's templates (``qp.solver``): rendered into the same {name}_qp.h/.c.
QP_TEMPLATES = {"dense": {}, "riccati": {"qp.h.j2": "riccati.h.j2", "qp.c.j2": "riccati.c.j2"}}
#: Changes of the Riccati solver's base working set (released or added input bounds) that it
#: absorbs through its Schur complement before it refactorises the base.  16 made the median step on
#: the recorded 7 m/s circle at N = 80 0.97x of 8's (4: 1.28x), but with a larger Schur complement an
#: infeasible QP with hard constraint rows (tests/test_qp.py, hard rows at N = 10) ended in
#: NONFINITE_RESULT instead of QP_INFEASIBLE: 8 it stays.
RICCATI_REFACTOR = 8


def qp_solver_of(cfg: Config) -> str:
    """The QP solver generated for ``cfg`` (``qp.solver``, "auto" resolved by the horizon and the
    number of constraint rows; see :class:`nmpcgen.config.QpConfig`)."""
    lay = constraint_layout(cfg)
    return cfg.qp.solver_for(cfg.ocp.N, lay.ng, lay.ns)


def prototypes(p: str, tunable: bool = True) -> list[tuple[str, str]]:
    """(doc, prototype) of every exported function, in header order (``tunable``: with the run-time
    weights and bounds)."""
    s = f"{p}_nmpc_t"
    tune = (
        [
            (
                "Set the cost weights at run time: the diagonals of Q (NX), R (NU) and Q_terminal (NX); a NULL "
                "pointer keeps that part. Q, Q_terminal >= 0 and R > 0, else BAD_ARGUMENT (nothing changed).",
                f"int {p}_nmpc_set_weights({s} *s, const double *q, const double *r, const double *q_terminal)",
            ),
            (
                "Set the input bounds at run time (NU each; NULL keeps that side); u_min < u_max, else "
                "BAD_ARGUMENT (nothing changed). Clears the warm start.",
                f"int {p}_nmpc_set_bounds({s} *s, const double *u_min, const double *u_max)",
            ),
            (
                "Copy out the current weights and bounds; any pointer may be NULL.",
                f"int {p}_nmpc_get_weights(const {s} *s, double *q, double *r, double *q_terminal, double *u_min, "
                f"double *u_max)",
            ),
        ]
        if tunable
        else []
    )
    return [
        (
            "Allocate and initialise a solver (iterate: at rest at the origin). The only allocation.",
            f"int {p}_nmpc_create({s} **s)",
        ),
        ("Release a solver created by create (NULL is allowed).", f"void {p}_nmpc_free({s} *s)"),
        (
            "Reset the iterate to x0 at every node (NULL: at rest at the origin) and the rest input (hover thrust); "
            "clears the warm start.",
            f"int {p}_nmpc_reset({s} *s, const double *x0)",
        ),
        (
            "Set the iterate: x (N+1) x NX, u N x NU.",
            f"int {p}_nmpc_set_iterate({s} *s, const double *x, const double *u)",
        ),
        (
            "Copy out the iterate (predicted states and inputs); either pointer may be NULL.",
            f"int {p}_nmpc_get_iterate(const {s} *s, double *x, double *u)",
        ),
        (
            "Set the reference: (N+1) x NY, row k = [xref_k, uref_k] (row N: only xref is used).",
            f"int {p}_nmpc_set_reference({s} *s, const double *yref)",
        ),
        (
            "Network inputs z_k = phi(xbar_k, ubar_k) of the current iterate: N x NIN.",
            f"int {p}_nmpc_features(const {s} *s, double *z)",
        ),
        (
            "Copy the network slots of all nodes: N x NSLOT (see the slot macros).",
            f"int {p}_nmpc_set_residual({s} *s, const double *slots)",
        ),
        (
            "Pointer to the N x NSLOT slot buffer, to be filled in place before prepare.",
            f"double *{p}_nmpc_residual_buffer({s} *s)",
        ),
        (
            "Set the run-time parameters of every node: NPAR values (see the NPAR macro for their layout); "
            "NONFINITE_INPUT for a non-finite value, BAD_ARGUMENT for a value <= 0 of a positive parameter "
            "(mass, inertia, ...); either changes nothing.",
            f"int {p}_nmpc_set_parameters({s} *s, const double *par)",
        ),
        (
            "Set the run-time parameters of node k (0 <= k < N): NPAR values, for time-varying ones "
            "(the same checks as set_parameters).",
            f"int {p}_nmpc_set_stage_parameters({s} *s, int k, const double *par)",
        ),
        (
            "Copy out the run-time parameters of all nodes: N x NPAR.",
            f"int {p}_nmpc_get_parameters(const {s} *s, double *par)",
        ),
        *tune,
        (
            "Preparation phase: linearise, condense and factorise at the current iterate (prepare_start, then "
            "prepare_finish).",
            f"int {p}_nmpc_prepare({s} *s)",
        ),
        (
            "First part of prepare, independent of the network: checks the iterate and computes the cost "
            "gradients. It may run while the network phase fills the slot buffer.",
            f"int {p}_nmpc_prepare_start({s} *s)",
        ),
        (
            "Rest of prepare, once the slots are in: linearise, condense and factorise (runs prepare_start's "
            "part itself if the iterate or reference changed since).",
            f"int {p}_nmpc_prepare_finish({s} *s)",
        ),
        (
            "Feedback phase: solve for the measured state x0 (NX), write the command u0 (NU).",
            f"int {p}_nmpc_feedback({s} *s, const double *x0, double *u0)",
        ),
        (
            "Solve to convergence (initialisation, replanning): SQP iterations at x0 (NX), each a prepare and a "
            "feedback with a merit line search on the step (slots held; a taylor artefact's network phase is the "
            "caller's), until the full step is below tol in every component or max_iter iterations; u0 (NU) gets "
            "the first input.  NOT_CONVERGED when max_iter ran out; *iterations (may be NULL) the iterations run.",
            f"int {p}_nmpc_solve({s} *s, const double *x0, int max_iter, double tol, double *u0, int *iterations)",
        ),
        (
            "Shift the iterate (and, with warm_start = shift, the working set) one node ahead.",
            f"int {p}_nmpc_shift({s} *s)",
        ),
        (
            "Status and QP statistics of the last feedback.",
            f"int {p}_nmpc_get_info(const {s} *s, {p}_nmpc_info_t *info)",
        ),
        ("Name of a status code.", f"const char *{p}_nmpc_status_string(int status)"),
        (
            "Set the constraint parameters (NCP values, see the CP_ macros; e.g. an obstacle's centre and radius). "
            "Takes effect at the next prepare; BAD_ARGUMENT (nothing changed) if a value is not finite or out of "
            "its range (a negative radius, a cosine outside [-1, 1]).",
            f"int {p}_nmpc_set_constraint_params({s} *s, const double *cp)",
        ),
        (
            "Copy out the constraint parameters (NCP values).",
            f"int {p}_nmpc_get_constraint_params(const {s} *s, double *cp)",
        ),
        (
            "Slack values of the soft constraint rows (NS values, see the manifest's constraint layout) after the "
            "last successful feedback: 0 where the constraint holds.",
            f"int {p}_nmpc_get_slacks(const {s} *s, double *slack)",
        ),
        (
            "Active constraint rows after the last successful feedback (NG values): -1 at the lower bound, +1 at "
            "the upper bound, 0 inactive.",
            f"int {p}_nmpc_get_active(const {s} *s, int *active)",
        ),
        (
            "Signed multipliers of the constraint rows (NG values: upper side minus lower side, in the units of "
            "half the cost) as the next prepare uses them (after a shift: shifted).",
            f"int {p}_nmpc_get_multipliers(const {s} *s, double *mu)",
        ),
    ]


def network_prototype(p: str) -> list[tuple[str, str]]:
    """(doc, prototype) of the network phase alone, exported by the backends whose network is C (c-taylor,
    c-exact): what prepare_finish runs first, for timing it on its own."""
    return [
        (
            "Network phase alone (c-taylor, c-exact): the MLP in C at the current iterate, into the slot buffer "
            "(c-exact: and the stage points' slots). prepare_finish runs it itself; for timing and inspection.",
            f"int {p}_nmpc_network({p}_nmpc_t *s)",
        )
    ]


def _fmt(v: float) -> str:
    return repr(float(v))


#: ``<name>_casadi_lin2``, the linearisation of two nodes in the lanes of a vector (nmpcgen.emit.emit_lanes),
#: is emitted for a straight-line linearisation of up to this many CasADi instructions (the nominal
#: quadrotor's: 3652) at horizons of at least LANES_MIN_N nodes; the node loop of prepare then takes the
#: nodes in pairs.  It is a second copy of the function (the quadrotor's casadi.c 83 -> 165 KB, and its
#: compile time), so it is left to the long horizons, where the linearisation is a fifth of a step of 50 us
#: and more, and to graphs whose second copy keeps every shipped config under 500 KB of C.
LANES_MAX_INSTRUCTIONS = 8000
LANES_MIN_N = 20

#: From this horizon on the Riccati solver solves several working-set changes' columns in one sweep of its
#: passes, on the lanes of GNU C vectors: a change solves the likely next ones beside it (a drop: the
#: releases of the next most negative multipliers, or the most violated constraints' columns; an addition:
#: the next most violated constraints at other stages; a general row of the refactorisation or of prepare:
#: the next rows) and keeps them until the base is factorised again.  One more change takes the two-lane
#: passes (``backward2``/``forward2``), two or three the COLUMN_LANES-lane ones (``backward4``/``forward4``).
#: Measured on the recorded 7 m/s circle (C profile program, interleaved rounds): four lanes against two,
#: the N = 80 step 0.96x, the N = 20 step 1.00x (see benchmarks/README.md).
COLUMN_LANES_MIN_N = 20
COLUMN_LANES = 4


def column_lanes(N: int) -> int:
    """Most lanes of the Riccati solver's column sweeps at horizon N: 0 (one column a sweep) or COLUMN_LANES."""
    return COLUMN_LANES if N >= COLUMN_LANES_MIN_N else 0


#: Unrolled Riccati products over the structural nonzeros of A and B up to this many nonzeros (the
#: code grows with them); above it the generic register-blocked loops.
RICCATI_PATTERN_MAX_NNZ = 600


def jacobian_pattern(lin, stage_loop: bool) -> dict:
    """The structural nonzeros of the stage function's A and B (``a_cols[j]``: the rows of column j),
    for the Riccati solver's unrolled products, or ``None`` each where the generic loops serve: a
    larger model, or the order-2 stage loop, whose C computes A and B as dense products (its zeros
    are not written as literals)."""
    out = {"a_cols": None, "b_cols": None, "a_nnz": 0, "b_nnz": 0, "a_spans": None}
    if stage_loop:
        return out
    cols = {}
    for name in ("A", "B"):
        sp = lin.sparsity_out(name)
        ci, row = sp.colind(), sp.row()
        cols[name] = [list(row[ci[j] : ci[j + 1]]) for j in range(sp.size2())]
    a_nnz, b_nnz = (sum(map(len, cols[name])) for name in ("A", "B"))
    if a_nnz + b_nnz > RICCATI_PATTERN_MAX_NNZ:
        return out
    return {
        "a_cols": cols["A"],
        "b_cols": cols["B"],
        "a_nnz": a_nnz,
        "b_nnz": b_nnz,
        "a_spans": [_spans(rows) for rows in cols["A"]],
    }


def _spans(rows: list[int]) -> list[tuple[int, int]]:
    """Sorted row indices as runs [lo, hi) of consecutive rows: [0, 1, 2, 7] -> [(0, 3), (7, 8)]."""
    out: list[tuple[int, int]] = []
    for r in sorted(rows):
        if out and out[-1][1] == r:
            out[-1] = (out[-1][0], r + 1)
        else:
            out.append((r, r + 1))
    return out


def _casadi_source(
    cfg: Config, layout: SlotLayout, exact=None, stage_points: bool = False
) -> tuple[str, str, list[str], dict]:
    p = cfg.name
    sf = stage_functions(cfg, layout, p, exact=exact, stage_points=stage_points)
    lin_doc = (
        "x_next, A = dx_next/dx, B = dx_next/du (column-major); p, p2, p3, p4: the network's value and Jacobian "
        "at the four RK4 stage points"
        if stage_points
        else "x_next, A = dx_next/dx, B = dx_next/du (column-major)"
    )
    funcs = [
        (sf.dyn, f"{p}_casadi_dyn", "x_next = RK4(x, u; slots p)"),
        (sf.lin, f"{p}_casadi_lin", lin_doc),
        (sf.feat, f"{p}_casadi_feat", "z = phi(x, u), the network's input features"),
    ]
    if sf.stages is not None:  # order 2: the node as a stage loop, the Taylor model contracted in C
        st = sf.stages
        funcs[:2] = [
            (st.z, f"{p}_casadi_stage_z", "one RK4 stage point: z = phi(x, u), dz = dz/d(node's x, u) from dx"),
            (st.k, f"{p}_casadi_stage_k", "one RK4 stage: k = f(x, u) + output map of y, dk from dx and dy"),
            (st.f, f"{p}_casadi_stage_f", "one RK4 stage: k = f(x, u) + output map of y"),
        ]
    funcs += [
        (
            f,
            f"{p}_casadi_zstage{i}",
            f"z = phi(X_{i}, u), the network's input at RK4 stage point {i} (slots of the earlier stages)",
        )
        for i, f in zip((2, 3, 4), sf.zstage)
    ]
    if sf.con is not None:
        funcs.append(
            (
                sf.con,
                f"{p}_casadi_con",
                "constraint rows at one node: rlo = lo - h, rhi = hi - h, Cx = dh/dx, Cu = dh/du (column-major)",
            )
        )
    if sf.con_hess is not None:
        funcs.append(
            (
                sf.con_hess,
                f"{p}_casadi_conhess",
                "M = d2/dx2 sum_r mu_r h_r over the rows of convex terms (tilt, speed): the multipliers' curvature",
            )
        )
    protos, defs = (list(v) for v in zip(*(emit_function(f, cname, doc) for f, cname, doc in funcs)))
    lanes = sf.stages is None and sf.lin.n_instructions() <= LANES_MAX_INSTRUCTIONS and cfg.ocp.N >= LANES_MIN_N
    if lanes:
        # node k + 1's arrays after node k's: the iterate's x and u, the slot vectors (stage points' too), par
        nslot = max(layout.nslot, 1)
        store = {"x": cfg.nx, "u": cfg.nu, "par": max(cfg.npar, 1), "p": nslot, "p2": nslot, "p3": nslot, "p4": nslot}
        names = [sf.lin.name_in(i) for i in range(sf.lin.n_in())]
        if any(n not in store for n in names):
            raise BuildError(f"{p}_casadi_lin2: no node stride for the inputs {[n for n in names if n not in store]}")
        in_stride = [store[n] for n in names]
        proto, definition = emit_lanes(
            sf.lin,
            f"{p}_casadi_lin2",
            f"{p}_casadi_lin",
            in_stride,
            [cfg.nx, cfg.nx * cfg.nx, cfg.nx * cfg.nu],
            f"{p}_casadi_lin at nodes k and k + 1 (the arguments: node k's; node k + 1's arrays follow node k's)",
        )
        protos.append(proto)
        defs.append(definition)
    if sf.stages is not None:
        dyn_proto, lin_proto = prototype(sf.dyn, f"{p}_casadi_dyn"), prototype(sf.lin, f"{p}_casadi_lin")
        protos = [dyn_proto + ";", lin_proto + ";", *protos]
        defs.append(_stage_loop(cfg, layout, p, dyn_proto, lin_proto))
    ctx = dict(p=p, P=p.upper(), version=__version__, casadi_version=ca.__version__)
    head = render_template("casadi.h.j2", prototypes=protos, **ctx)
    body = render_template("casadi.c.j2", definitions=defs, **ctx)
    return head, body, list(protos), {**jacobian_pattern(sf.lin, sf.stages is not None), "lin_lanes": lanes}


def _stage_loop(cfg: Config, layout: SlotLayout, p: str, dyn_proto: str, lin_proto: str) -> str:
    """``<p>_casadi_dyn`` and ``<p>_casadi_lin`` of an order-2 node as the stage loop of
    ``templates/casadi_rk4_stages.c.j2`` (see :class:`nmpcgen.ocp.StagePieces`)."""
    dt = cfg.ocp.dt
    return render_template(
        "casadi_rk4_stages.c.j2",
        p=p,
        nx=cfg.nx,
        nu=cfg.nu,
        nxu=cfg.nx + cfg.nu,
        nin=layout.n_in,
        nout=layout.n_out,
        order=layout.order,
        off_zbar=layout.off_zbar,
        off_gbar=layout.off_gbar,
        off_j=layout.off_J,
        off_h=layout.off_H,
        h2=_c_const(0.5 * dt),
        dt=_c_const(dt),
        dt6=_c_const(dt / 6.0),
        par=", in_par" if cfg.npar else "",
        dyn_proto=dyn_proto,
        lin_proto=lin_proto,
    )


def _tilt_s(deg: float) -> float:
    """A tilt angle as the generated C's tilt measure qx^2 + qy^2 = (1 - cos tilt) / 2."""
    return (1.0 - math.cos(math.radians(deg))) / 2.0


def robust_context(cfg: Config) -> dict:
    """Template values of the ``[robust]`` safeguards (see :class:`nmpcgen.config.RobustConfig`)."""
    rb = cfg.robust
    pi = cfg.spec.p_index
    return dict(
        double_cover=cfg.spec.quaternion is not None and rb.attitude_error == "double_cover",
        p_index=pi,
        pos_clamp=_fmt(rb.position_clamp) if rb.position_clamp > 0 else None,
        lm=_fmt(rb.lm) if rb.lm > 0 else None,
        iterate_step=_fmt(step) if (step := rb.iterate_step_for(constraint_layout(cfg).ng > 0)) < 1.0 else None,
        jump_iterations=rb.jump_iterations,
        jump_threshold=_fmt(rb.jump_threshold),
        attitude_first=[_fmt(math.cos(math.radians(a))) for a in rb.attitude_first]
        if rb.attitude_first is not None and cfg.spec.quaternion is not None
        else None,
        approach_speed=_fmt(rb.approach_speed) if rb.approach_speed > 0 else None,
        approach_r0=_fmt(rb.approach_radius),
        replan_tilt=[_fmt(_tilt_s(a)) for a in rb.replan_tilt]
        if rb.replan_tilt is not None and cfg.spec.quaternion is not None
        else None,
        replan_steps=rb.replan_steps,
        tilt_penalty=[_fmt(_tilt_s(rb.tilt_max)), _fmt(rb.tilt_weight)]
        if rb.tilt_max > 0 and cfg.spec.quaternion is not None
        else None,
    )


def render(cfg: Config, layout: SlotLayout, backend: str = "taylor", model=None, tunable: bool = True) -> dict:
    """Render every file of the artefact in memory: returns {relative name: bytes}.

    ``model`` (a loaded TorchScript module) is needed by the ``c-taylor`` and ``casadi`` backends,
    which put the network itself into the C.  ``tunable=False`` compiles the weights and bounds in as
    constants, without set_weights / set_bounds (the code path before they existed, kept for the
    benchmark's comparison)."""
    desc = get_backend(backend)
    p = cfg.name
    mlp_files: dict[str, bytes] = {}
    mlp_work, mlp_real = 0, None
    exact = None
    if desc.slots_in_c:  # c-taylor, c-exact: the MLP's slots in C
        from . import ctaylor

        mh, mc, mlp_work = ctaylor.render(p, model, layout, cfg.ocp.N)
        mlp_real = ctaylor.precision(model)
        mlp_files = {f"{p}_mlp.h": mh.encode(), f"{p}_mlp.c": mc.encode()}
    elif desc.network_in_c:  # casadi: the exact MLP in every RK4 stage
        from .residual import to_casadi

        exact = lambda z: to_casadi(model, z)  # noqa: E731
    ocp = cfg.ocp
    clay = constraint_layout(cfg)
    ng, ns = clay.ng, clay.ns
    shift_to, row_last = clay.shift_tables()
    g_start = [0] * (ocp.N + 2)
    for k, *_ in clay.rows:
        g_start[k + 1] += 1
    for k in range(1, ocp.N + 2):
        g_start[k] += g_start[k - 1]
    cp_defines = []
    for ci, fld, off, n, _, _ in clay.params:
        cname = f"{p.upper()}_CP_{clay.items[ci].name.upper()}_{fld.upper()}"
        cp_defines.append((cname, off, f"{clay.items[ci].kind} {clay.items[ci].name!r}: {fld} ({n})"))
    ctx = dict(
        p=p,
        P=p.upper(),
        version=__version__,
        nx=cfg.nx,
        nu=cfg.nu,
        N=ocp.N,
        dt=_fmt(ocp.dt),
        nv=ocp.N * cfg.nu + constraint_layout(cfg).ns,
        model=cfg.model,
        model_doc=cfg.spec.doc,
        x_rest=[_fmt(v) for v in cfg.x_rest],
        u_rest=[_fmt(v) for v in cfg.u_rest],
        v_index=cfg.spec.v_index,
        quat_index=cfg.spec.quaternion,
        rate_index=cfg.spec.rate_index,
        rest_input=cfg.spec.rest_input,
        ng=ng,
        ns=ns,
        nr=clay.nr,
        curved=clay.curved,
        ncp=clay.ncp,
        nvu=ocp.N * cfg.nu,
        g_node=[r[0] for r in clay.rows],
        g_row=[r[1] for r in clay.rows],
        g_slack=[r[2] for r in clay.rows],
        g_side=[r[3] for r in clay.rows],
        g_start=g_start,
        shift_row=shift_to,
        row_last=row_last,
        slack_row=[g for g, r in enumerate(clay.rows) if r[2] >= 0],
        slack_l1=[_fmt(w[0] / 2.0) for w in clay.slack_weights()],
        slack_l2=[_fmt(w[1]) for w in clay.slack_weights()],
        cp_default=[_fmt(v) for v in clay.cp_default()],
        cp_lo=[_fmt(max(p_[5][0], -1e300)) for p_ in clay.params for _ in range(p_[3])],
        cp_hi=[_fmt(min(p_[5][1], 1e300)) for p_ in clay.params for _ in range(p_[3])],
        cp_defines=cp_defines,
        constraint_items=[(c.name, c.kind, c.soft, c.span(ocp.N)) for c in clay.items],
        order=layout.order,
        nin=layout.n_in,
        nout=layout.n_out,
        nslot=layout.nslot,
        slot_defines=layout.c_defines(p),
        statuses=STATUSES,
        prototypes=prototypes(p, tunable) + (network_prototype(p) if desc.slots_in_c else []),
        tunable=tunable,
        npar=cfg.npar,
        runtime_parameters=cfg.runtime_parameters,
        par_names=[r[0] for r in cfg.runtime_parameters],
        par_nominal=[_fmt(v) for r in cfg.runtime_parameters for v in r[3]],
        par_positive=[int(r[0] in cfg.positive_parameters) for r in cfg.runtime_parameters for _ in r[3]],
        Q=[_fmt(v) for v in ocp.Q],
        R=[_fmt(v) for v in ocp.R],
        QN=[_fmt(v) for v in ocp.Q_terminal],
        u_min=[_fmt(v) for v in ocp.u_min],
        u_max=[_fmt(v) for v in ocp.u_max],
        max_iter=cfg.qp.max_iter,
        qp_solver=qp_solver_of(cfg),
        presolve=cfg.qp.presolve_for(cfg.ocp.N, qp_solver_of(cfg)),
        refactor=RICCATI_REFACTOR,
        column_pairs=column_lanes(cfg.ocp.N) > 0,
        lanes=column_lanes(cfg.ocp.N),
        **robust_context(cfg),
        warm_start=cfg.qp.warm_start,
        quat_tol=_fmt(cfg.qp.quat_tol),
        fallback=cfg.qp.fallback,
        sources=c_sources(p, backend),
        backend=desc,  # the templates read its flags (nmpcgen.backends.Backend), never its name
        mlp_work=mlp_work,
        mlp_real=mlp_real,
        # |u0 - expected| of the vectors' replay (the example's make check, the runner's default --tol): a float
        # network in the C rounds as the target's ARCH_FLAGS allow (FMAs or not), double arithmetic to rounding
        check_tol="1e-6" if mlp_real == "float" else "1e-9",
        residual=cfg.residual,
        layout=layout.to_dict(),
        # the runner: the network in libtorch (taylor), in the C (c-taylor: no libtorch), or none
        torch_net=bool(layout.order) and desc.torch_at_runtime,
        inputs=list(cfg.residual.inputs) if layout.order else [],
        outputs=list(cfg.residual.outputs) if layout.order else [],
        has_model=bool(layout.order),
        deploy=check_flight_context(),  # the runner's reference flight
    )
    h, c, casadi_protos, pattern = _casadi_source(cfg, layout, exact, stage_points=desc.stage_points)
    ctx["casadi_prototypes"] = [pr.replace("restrict ", "") for pr in casadi_protos]
    ctx.update(pattern)
    env = environment()
    files: dict[str, bytes] = {}
    runner = RUNNERS["torch" if ctx["torch_net"] else "c" if desc.slots_in_c else "none"]
    for tmpl, pattern in TEMPLATES:
        tmpl = QP_TEMPLATES[ctx["qp_solver"]].get(tmpl, tmpl)
        files[pattern.format(name=p)] = env.get_template(tmpl.format(runner=runner)).render(**ctx).encode()
    files[f"{p}_casadi.h"] = h.encode()
    files[f"{p}_casadi.c"] = c.encode()
    files.update(mlp_files)
    return files


def model_file_name(cfg: Config) -> str | None:
    """Name of the copy of a user's model file in the artefact (``model = "file:PATH"``); see
    :func:`nmpcgen.artefact.model_file_name`."""
    return artefact.model_file_name(cfg)
