"""[[constraints]]: config validation, the IPOPT oracle of the constrained NLP, run-time
parameters, slacks, active sets and the status of a hard constraint that cannot be met.

Oracle: RTI iterated at a fixed x0 (prepare/feedback, no shift) converges to the IPOPT optimum of
the same NLP (nmpcgen.ocp.build_nlp: the same rows, slacks and penalties) to 1e-6 in states,
inputs and slacks, and the active rows agree (IPOPT: the row at its bound with a nonzero
multiplier)."""

from pathlib import Path

import numpy as np
import pytest

import nmpcgen
from nmpcgen.config import Config, OcpConfig, ResidualConfig, from_dict, RobustConfig
from nmpcgen.bench.robust import PLAIN as _PLAIN
from nmpcgen.errors import ConfigError, InputError, ModelError, SolverError
from nmpcgen.ocp import solve_ipopt

import models
from conftest import constant_reference, hover_state
from helpers import rti_converge

#: these tests check the QP and the constraint rows against references of the plain cost; the
#: [robust] safeguards' terms have their own oracle (tests/test_robust.py)
PLAIN_ROBUST = RobustConfig(**_PLAIN)

TOL = 1e-6


def _build(tmp_path, cfg, model=None):
    path = models.save(model, tmp_path / f"{cfg.name}.pt") if model is not None else None
    return nmpcgen.load(nmpcgen.build(cfg, path, out_dir=tmp_path / cfg.name))


def _ipopt_active(st, tol=1e-7):
    g, lo, hi, lam = st["con_g"], st["con_lbg"], st["con_ubg"], st["con_lam"]
    act = np.zeros(len(g), dtype=int)
    act[(np.abs(g - lo) < tol) & (np.abs(lam) > 1e-8)] = -1
    act[(np.abs(g - hi) < tol) & (np.abs(lam) > 1e-8)] = 1
    return act


def _rti_active(s):
    a = s.ffi.new("int[]", max(s.ng, 1))
    s._fn("get_active")(s._s, a)
    return np.array([a[i] for i in range(s.ng)])


def oracle(s, cfg, x0, target, exact=None, cp=None):
    """RTI at fixed x0 against IPOPT; returns (|dX|, |dU|, |ds|, active rows RTI, IPOPT)."""
    yref = constant_reference(cfg, target)
    s.reset(x0)
    X, U, its = rti_converge(s, x0, yref, max_iter=600)
    Xi, Ui, st = solve_ipopt(cfg, x0, yref, residual=exact, cp=cp)
    assert st["success"], st["return_status"]
    slack = np.zeros(max(s.ns, 1))
    s._fn("get_slacks")(s._s, s._ptr(slack))
    ds = np.abs(slack[: s.ns] - st["slacks"]).max(initial=0.0)
    ar, ai = _rti_active(s), _ipopt_active(st)
    ex, eu = np.abs(X - Xi).max(), np.abs(U - Ui).max()
    print(
        f"\n  {cfg.name} {target}: RTI {its} its, |dX| {ex:.1e} |dU| {eu:.1e} |ds| {ds:.1e}, active rows "
        f"{int(np.count_nonzero(ar))} (IPOPT {int(np.count_nonzero(ai))}), max slack {slack[: s.ns].max(initial=0):.3g}"
    )
    return ex, eu, ds, ar, ai, X, slack[: s.ns]


# ---------------------------------------------------------------------------------------------
HARD = [{"kind": "tilt", "max_deg": 30}, {"kind": "speed", "max": 2.0}]


@pytest.fixture(scope="module")
def tilt_speed(tmp_path_factory):
    cfg = Config(robust=PLAIN_ROBUST, name="ctilt", constraints=HARD, ocp=OcpConfig(rate_bound=(2.0, 2.0, 2.0)))
    return cfg, _build(tmp_path_factory.mktemp("ct"), cfg)


def test_oracle_tilt_speed_rate_hard(tilt_speed):
    cfg, s = tilt_speed
    names = [it["name"] for it in s.constraints["items"]]
    assert names == ["rate_bound", "tilt", "speed"]
    seen = set()
    # speed and rate bounds active; then (a run-time parameter) no speed limit: the tilt limit active
    for target, vmax in (((2.0, 0.0, 0.5), 2.0), ((1.5, 0.0, 0.5), 50.0)):
        s.set_constraint_params("speed", max=vmax)
        cp = np.zeros(s.ncp)
        s._fn("get_constraint_params")(s._s, s._ptr(cp))
        ex, eu, ds, ar, ai, X, _ = oracle(s, cfg, hover_state(p=(0, 0, 0.5)), target, cp=cp)
        assert ex < TOL and eu < TOL
        np.testing.assert_array_equal(ar, ai)
        act = s.active_constraints()
        seen |= {n for n in act if np.any(act[n]["values"])}
        tilt = np.degrees(np.arccos(np.clip(1 - 2 * (X[1:, 4] ** 2 + X[1:, 5] ** 2), -1, 1)))
        assert tilt.max() <= 30 + 1e-6 and np.linalg.norm(X[1:, 7:10], axis=1).max() <= vmax + 1e-6
    s.set_constraint_params("speed", max=2.0)
    assert seen == {"rate_bound", "tilt", "speed"}, seen  # every kind was active in one of the cases


def test_tilt_between_nodes_settles(tmp_path):
    """A tilt limit alone (no rate bound) at the nodes only: full-step RTI at this x0 2-cycles
    (the body rates swing between iterates; the Gauss-Newton fixed point is unstable, see
    nmpcgen.constraints).  With ``between = 1`` the limit also holds at each interval's midpoint
    (the nominal model's RK4 prediction from x_k, u_k; not after node N): RTI settles on IPOPT's
    optimum, and the midpoints keep the limit."""
    from nmpcgen.constraints import _nominal_rk4
    import casadi as ca

    cfg = Config(robust=PLAIN_ROBUST, name="ctiltb", constraints=[{"kind": "tilt", "max_deg": 30, "between": 1}])
    s = _build(tmp_path, cfg)
    assert s.ng == 2 * cfg.ocp.N - 1 and s.constraints["items"][0]["between"] == 1
    x, u = ca.SX.sym("x", 13), ca.SX.sym("u", 4)
    mid = ca.Function("mid", [x, u], [_nominal_rk4(cfg, x, u, cfg.ocp.dt / 2)])
    for target in ((1.5, 0.0, 0.5), (0.0, 2.0, 0.5)):
        ex, eu, ds, ar, ai, X, _ = oracle(s, cfg, hover_state(p=(0, 0, 0.5)), target)
        assert ex < TOL and eu < TOL
        np.testing.assert_array_equal(ar, ai)
        _, U = s.iterate()
        xm = np.array([np.asarray(mid(X[k], U[k])).ravel() for k in range(1, cfg.ocp.N)])
        act = s.active_constraints()["tilt"]["values"]
        assert np.any(act[:-1, 1] == -1)  # a midpoint row is active
        for Z in (X[1:], xm):
            assert np.degrees(np.arccos(np.clip(1 - 2 * (Z[:, 4] ** 2 + Z[:, 5] ** 2), -1, 1))).max() <= 30 + 1e-6


def test_iterate_step_settles_what_the_full_step_2_cycles(tmp_path):
    """The tilt limit alone at the nodes, at the x0 and target where full-step RTI 2-cycles (the test
    above): with ``[robust] iterate_step = "auto"`` (0.4 with constraint rows: the iterate takes 0.4 of
    each QP step, the command all of it) RTI converges to IPOPT's optimum, the active sets agree; the
    full-step solver of the same NLP does not converge at all."""
    from nmpcgen.config import ITERATE_STEP_ROWS

    cons = [{"kind": "tilt", "max_deg": 30}]
    x0, target = hover_state(p=(0, 0, 0.5)), (1.5, 0.0, 0.5)
    full_cfg = Config(robust=PLAIN_ROBUST, name="ctiltfull", constraints=cons)
    full = _build(tmp_path, full_cfg)
    full.reset(x0)
    with pytest.raises(AssertionError, match="did not converge"):
        rti_converge(full, x0, constant_reference(full_cfg, target), max_iter=600)
    cfg = Config(robust=RobustConfig(**dict(_PLAIN, iterate_step="auto")), name="ctiltdamp", constraints=cons)
    assert cfg.robust.iterate_step_for(True) == ITERATE_STEP_ROWS < 1.0
    s = _build(tmp_path, cfg)
    assert f"#define ITERATE_STEP {ITERATE_STEP_ROWS:g}" in (tmp_path / "ctiltdamp" / "ctiltdamp_nmpc.c").read_text()
    assert s.manifest["iterate_step"] == ITERATE_STEP_ROWS
    ex, eu, ds, ar, ai, X, _ = oracle(s, cfg, x0, target)
    assert ex < TOL and eu < TOL
    np.testing.assert_array_equal(ar, ai)
    assert np.any(ar != 0)  # the limit is active at the optimum
    tilt = np.degrees(np.arccos(np.clip(1 - 2 * (X[1:, 4] ** 2 + X[1:, 5] ** 2), -1, 1)))
    assert tilt.max() <= 30 + 1e-6


@pytest.fixture(scope="module")
def obstacles(tmp_path_factory):
    cons = [
        {"kind": "state", "states": ["pz"], "min": 0.4, "name": "floor"},
        {"kind": "sphere", "centre": [1.5, 0.0, 0.6], "radius": 0.5, "soft": True, "l1": 50.0, "l2": 1.0},
        {"kind": "cylinder", "centre": [0.8, 1.2], "radius": 0.4, "nodes": [2, 10]},
    ]
    cfg = Config(robust=PLAIN_ROBUST, name="cobst", constraints=cons)
    return cfg, _build(tmp_path_factory.mktemp("co"), cfg)


def test_oracle_floor_sphere_cylinder(obstacles):
    cfg, s = obstacles
    x0 = hover_state(p=(0, 0, 0.5))
    # the reference dips below the floor and runs through the sphere: both active, the slack 0
    ex, eu, ds, ar, ai, X, slack = oracle(s, cfg, x0, (3.0, 0.0, 0.2))
    assert ex < TOL and eu < TOL and ds < TOL
    np.testing.assert_array_equal(ar, ai)
    act = s.active_constraints()
    assert np.any(act["floor"]["values"] == -1) and np.any(act["sphere"]["values"] == -1)
    assert slack.max() < 1e-9 and X[1:, 2].min() >= 0.4 - 1e-9
    # a cylinder in the way (run-time parameters: no rebuild)
    s.set_constraint_params("cylinder", centre=(1.5, 0.05), radius=0.3)
    s.set_constraint_params("sphere", centre=(5.0, 5.0, 5.0))
    cp = s._cp.copy()
    s._fn("get_constraint_params")(s._s, s._ptr(cp))
    ex, eu, ds, ar, ai, X, slack = oracle(s, cfg, x0, (3.0, 0.0, 0.5), cp=cp[: s.ncp])
    assert ex < TOL and eu < TOL and ds < TOL
    np.testing.assert_array_equal(ar, ai)
    assert np.any(s.active_constraints()["cylinder"]["values"] == -1)
    assert np.linalg.norm(X[2:, 0:2] - (1.5, 0.05), axis=1).min() >= 0.3 - 1e-7


def test_oracle_soft_violated_affine_residual(tmp_path):
    """A soft sphere whose L1 weight is too small to hold it, a soft two-sided altitude band, and
    an affine residual: the slacks are positive and equal IPOPT's."""
    cons = [
        {"kind": "sphere", "centre": [1.2, 0.0, 0.5], "radius": 0.4, "soft": True, "l1": 2.0, "l2": 5.0},
        {
            "kind": "state",
            "states": ["pz"],
            "min": 0.45,
            "max": 0.9,
            "soft": True,
            "l1": 1.0,
            "l2": 20.0,
            "name": "band",
        },
    ]
    res = ResidualConfig(inputs=("v_body",), outputs=("a_body",), order=1)
    cfg = Config(robust=PLAIN_ROBUST, name="csoft", constraints=cons, residual=res)
    model, exact = models.affine(3, 3, seed=3)
    s = _build(tmp_path, cfg, model)
    assert s.ns == 30
    ex, eu, ds, ar, ai, X, slack = oracle(s, cfg, hover_state(p=(0, 0, 0.5)), (2.5, 0.0, 0.2), exact=exact)
    assert ex < TOL and eu < TOL and ds < TOL
    np.testing.assert_array_equal(ar, ai)
    sl = s.slacks()
    assert sl["sphere"]["values"].max() > 1e-3 and sl["band"]["values"].max() > 1e-3, sl


# ---------------------------------------------------------------------------------------------
QUAD_EXPR = Path(__file__).resolve().parent / "data" / "quad_expr.py"


def _expr_cfg(name, **con):
    c = dict({"kind": "expression", "function": "corridor", "params": {"thrust_max": 22.0}}, **con)
    return from_dict({"name": name, "model": f"file:{QUAD_EXPR}", "robust": _PLAIN, "constraints": [c]})


def test_oracle_expression_hard(tmp_path):
    """The model's own h(x, u, p, c) <= 0 (a wall, a sloped ceiling, a total-thrust limit through the
    model parameter max_thrust): every row active somewhere, RTI = IPOPT, the rows hold."""
    cfg = _expr_cfg("cexprh")
    s = _build(tmp_path, cfg)
    assert (s.ng, s.ns, s.ncp) == (30, 0, 4)
    ex, eu, ds, ar, ai, X, _ = oracle(s, cfg, hover_state(p=(0, 0, 0.5)), (1.0, 0.6, 1.2))
    assert ex < TOL and eu < TOL
    np.testing.assert_array_equal(ar, ai)
    act = s.active_constraints()["expression"]["values"]
    assert np.all(np.any(act == 1, axis=0)), act  # each of the three rows is active at some node
    _, U = s.iterate()
    assert X[1:, 1].max() <= 0.3 + 1e-9 and np.all(X[1:, 2] <= 1.0 - 0.1 * X[1:, 0] + 1e-9)
    assert (U[1:].sum(axis=1) * cfg.airframe.max_thrust).max() <= 22.0 + 1e-9
    # its parameters are run-time constraint parameters: the wall moves without a rebuild
    s.set_constraint_params("expression", y_max=0.1, ceiling=(0.9, 0.0))
    p = s.constraint_params("expression")
    assert np.allclose(p["y_max"], 0.1) and np.allclose(p["ceiling"], (0.9, 0.0))
    cp = np.zeros(s.ncp)
    s._fn("get_constraint_params")(s._s, s._ptr(cp))
    ex, eu, ds, ar, ai, X, _ = oracle(s, cfg, hover_state(p=(0, 0, 0.5)), (1.0, 0.6, 1.2), cp=cp)
    assert ex < TOL and eu < TOL and X[1:, 1].max() <= 0.1 + 1e-9 and X[1:, 2].max() <= 0.9 + 1e-9
    np.testing.assert_array_equal(ar, ai)


def test_oracle_expression_soft_affine_residual(tmp_path):
    """The same rows soft with an L1 weight too small to hold the wall, and an affine residual:
    positive slacks equal to IPOPT's."""
    res = {"inputs": ["v_body"], "outputs": ["a_body"], "order": 1}
    d = _expr_cfg("cexprs", soft=True, l1=0.5, l2=2.0, nodes=[1, 9]).to_dict()
    cfg = from_dict(dict(d, residual=res, model=f"file:{QUAD_EXPR}"))
    model, exact = models.affine(3, 3, seed=5)
    s = _build(tmp_path, cfg, model)
    assert s.ns == 27
    ex, eu, ds, ar, ai, X, slack = oracle(s, cfg, hover_state(p=(0, 0, 0.5)), (1.0, 0.6, 1.2), exact=exact)
    assert ex < TOL and eu < TOL and ds < TOL
    np.testing.assert_array_equal(ar, ai)
    assert s.slacks()["expression"]["values"][:, 0].max() > 1e-2  # the wall gives way


BAD_EXPR = [
    ({"function": "lane"}, None, "constraints[0].function", "has no constraint expression 'lane'"),
    ({"function": "corridor", "params": {"y_min": 1}}, None, "constraints[0].params.y_min", "unknown parameter"),
    ({"function": "corridor", "params": {"ceiling": 1.0}}, None, "constraints[0].params.ceiling", "list of 2"),
    ({"function": "corridor", "params": 3}, None, "constraints[0].params", "expected a table"),
    ({}, None, "constraints[0].function", "missing parameter"),
    ({"function": "corridor", "size": 3}, None, "constraints[0].size", "unknown key"),
    ({"function": "corridor"}, ("Expression(\n            3,", "Expression(\n            4,"), "", "column of 4"),
    ({"function": "corridor"}, ('x[1] - c["y_max"]', 'ca.sqrt(x[1] - 1.0) - c["y_max"]'), "", "h[0] is nan"),
    ({"function": "corridor"}, ('c["y_max"]', 'c["ymax"]'), "", "raised KeyError"),
    ({"function": "corridor"}, ('x[1] - c["y_max"]', 'x[1] - c["y_max"] + ca.SX.sym("t")'), "", "symbols other than"),
]


@pytest.mark.parametrize("con,edit,field,what", BAD_EXPR, ids=[f"{b[3]}#{i}" for i, b in enumerate(BAD_EXPR)])
def test_bad_expression_constraints(tmp_path, con, edit, field, what):
    """The config's mistakes are ConfigErrors naming the field; the model file's (wrong size, not
    finite at rest, raising, unknown symbols) ModelErrors naming the expression."""
    src = QUAD_EXPR.read_text()
    if edit is not None:
        assert edit[0] in src
        src = src.replace(*edit)
    (tmp_path / "m.py").write_text(src)
    with pytest.raises(ConfigError if field else ModelError) as e:
        from_dict({"model": f"file:{tmp_path / 'm.py'}", "constraints": [dict({"kind": "expression"}, **con)]})
    msg = str(e.value)
    assert msg.startswith(field) and what in msg, msg
    if not field:
        assert "constraints.corridor" in msg, msg
    if edit is None:
        with pytest.raises(ConfigError, match="kind: unknown|has no constraint expression"):
            from_dict({"constraints": [{"kind": "expression", "function": "corridor"}]})  # a built-in model: none


# ---------------------------------------------------------------------------------------------
def test_violated_at_x0_hard_status_soft_recovers(tmp_path):
    """x0 1 m below a hard floor: no input reaches it by node 1, so QP_INFEASIBLE (the documented
    status) with the fallback command and the iterate restarted from x0; the same floor soft: OK,
    a positive slack at node 1 and none once the vehicle can be above it."""
    floor = {"kind": "state", "states": ["pz"], "min": 1.0, "name": "floor"}
    hard = _build(tmp_path, Config(robust=PLAIN_ROBUST, name="cfloorh", constraints=[floor]))
    soft = _build(
        tmp_path, Config(robust=PLAIN_ROBUST, name="cfloors", constraints=[dict(floor, soft=True, l1=1e3, l2=10.0)])
    )
    x0 = hover_state(p=(0, 0, 0.0))
    cfg = Config(robust=PLAIN_ROBUST, name="cfloorh", constraints=[floor])
    yref = constant_reference(cfg, (0, 0, 1.5))
    hard.reset(x0)
    hard.set_reference(yref)
    hard.prepare()
    with pytest.raises(SolverError) as e:
        hard.feedback(x0)
    assert e.value.status_name == "QP_INFEASIBLE"
    hard.raise_on_error = False
    hard.prepare()
    u0 = hard.feedback(x0)
    assert hard.status_name(hard.last_status) == "QP_INFEASIBLE"
    assert np.all(np.isfinite(u0)) and np.all((u0 >= 0) & (u0 <= 1))
    soft.reset(x0)
    soft.set_reference(yref)
    soft.prepare()
    soft.feedback(x0)
    sl = soft.slacks()["floor"]["values"].ravel()
    assert sl[0] > 0.5 and sl[-1] < 1e-9, sl


def test_run_time_params_and_bad_values(obstacles):
    cfg, s = obstacles
    s.set_constraint_params("sphere", centre=(1.5, 0.0, 0.6), radius=0.5)
    p = s.constraint_params()
    assert np.allclose(p["sphere"]["centre"], (1.5, 0.0, 0.6)) and np.isclose(p["floor"]["min"][0], 0.4)
    before = s.constraint_params()
    for name, kw, match in [
        ("sphere", {"radius": -1.0}, "out of range"),
        ("sphere", {"centre": (1, 2)}, "expected 3"),
        ("sphere", {"height": 1.0}, "no parameter 'height'"),
        ("ghost", {"radius": 1.0}, "no such constraint"),
        ("sphere", {"radius": np.nan}, "out of range"),
    ]:
        with pytest.raises(InputError, match=match):
            s.set_constraint_params(name, **kw)
    after = s.constraint_params()
    for n in before:
        for f in before[n]:
            np.testing.assert_array_equal(before[n][f], after[n][f])
    # the C checks on its own too
    cp = np.zeros(s.ncp)
    s._fn("get_constraint_params")(s._s, s._ptr(cp))
    off = next(q["offset"] for q in s.constraints["params"] if q["constraint"] == "sphere" and q["field"] == "radius")
    cp[off] = -0.5
    assert s.status_name(s._fn("set_constraint_params")(s._s, s._ptr(cp))) == "BAD_ARGUMENT"


def test_tilt_param_in_degrees(tilt_speed):
    cfg, s = tilt_speed
    assert np.isclose(s.constraint_params("tilt")["max_deg"][0], 30.0)
    s.set_constraint_params("tilt", max_deg=20)
    assert np.isclose(s.constraint_params("tilt")["cos_max"][0], np.cos(np.radians(20)))
    with pytest.raises(InputError, match="max_deg"):
        s.set_constraint_params("tilt", max_deg=200)
    s.set_constraint_params("tilt", max_deg=30)


# ---------------------------------------------------------------------------------------------
BAD = [
    ([{"kind": "wall"}], "constraints[0].kind", "unknown constraint kind"),
    ([{"max_deg": 3}], "constraints[0].kind", "missing"),
    ([{"kind": "tilt"}], "constraints[0].max_deg", "missing parameter"),
    ([{"kind": "tilt", "max_deg": 30, "radius": 1}], "constraints[0].radius", "unknown key"),
    ([{"kind": "sphere", "centre": [0, 0, 1], "radius": -1}], "constraints[0].radius", "out of range"),
    ([{"kind": "sphere", "centre": [0, 0], "radius": 1}], "constraints[0].centre", "expected a list of 3"),
    ([{"kind": "cylinder", "centre": [0, 0]}], "constraints[0].radius", "missing parameter"),
    ([{"kind": "state", "states": ["altitude"], "min": 0}], "constraints[0].states[0]", "unknown state"),
    ([{"kind": "state", "states": ["pz"], "min": 2, "max": 1}], "constraints[0].max[0]", "inverted"),
    ([{"kind": "state", "states": ["pz"]}], "constraints[0]", "'min' or 'max'"),
    ([{"kind": "state", "states": ["pz", "vz"], "min": [0]}], "constraints[0].min", "expected a list of 2"),
    ([{"kind": "speed", "max": 0}], "constraints[0].max", "out of range"),
    ([{"kind": "tilt", "max_deg": 190}], "constraints[0].max_deg", "out of range"),
    ([{"kind": "tilt", "max_deg": 30, "between": 1.5}], "constraints[0].between", "expected an integer"),
    ([{"kind": "tilt", "max_deg": 30, "between": 10}], "constraints[0].between", "out of range"),
    ([{"kind": "speed", "max": 3, "between": 1}], "constraints[0].between", "unknown key"),
    ([{"kind": "expression", "function": "f"}], "constraints[0].function", "no constraint expression"),
    ([{"kind": "speed", "max": 3, "soft": True}], "constraints[0].l1", "missing"),
    ([{"kind": "speed", "max": 3, "soft": True, "l1": 1, "l2": 0}], "constraints[0].l2", "out of range"),
    ([{"kind": "speed", "max": 3, "l1": 1}], "constraints[0].l1", "hard constraint"),
    ([{"kind": "speed", "max": 3, "nodes": [0, 10]}], "constraints[0].nodes", "out of range"),
    ([{"kind": "speed", "max": 3, "nodes": [3, 11]}], "constraints[0].nodes", "out of range"),
    ([{"kind": "speed", "max": 3, "nodes": [5, 2]}], "constraints[0].nodes", "out of range"),
    (
        [{"kind": "speed", "max": 3, "name": "a"}, {"kind": "tilt", "max_deg": 9, "name": "a"}],
        "constraints[1].name",
        "unique",
    ),
    ({"kind": "speed", "max": 3}, "constraints", "array of tables"),
]


@pytest.mark.parametrize("cons,field,what", BAD, ids=[f"{b[1]}#{i}" for i, b in enumerate(BAD)])
def test_bad_constraints(cons, field, what):
    from matrix import record

    with pytest.raises(ConfigError) as e:
        from_dict({"constraints": cons})
    msg = str(e.value)
    record("bad constraints", field, msg.startswith(field) and what in msg)
    assert msg.startswith(field) and what in msg, msg


def test_model_specific_constraints():
    di = "double_integrator"
    with pytest.raises(ConfigError, match=r"constraints\[0\].kind: 'tilt' needs an attitude quaternion"):
        from_dict({"model": di, "constraints": [{"kind": "tilt", "max_deg": 30}]})
    with pytest.raises(ConfigError, match=r"constraints\[0\].states\[0\]: unknown state 'wx'"):
        from_dict({"model": di, "constraints": [{"kind": "state", "states": ["wx"], "max": 1}]})
    cfg = from_dict(
        {"model": di, "constraints": [{"kind": "speed", "max": 3}, {"kind": "state", "states": ["pz"], "min": 0.2}]}
    )
    assert [c.kind for c in cfg.constraints] == ["speed", "state"]


def test_toml_round_trip_and_rate_bound_alias(tmp_path):
    text = (
        'name = "cfg1"\n[ocp]\nrate_bound = [3.0, 3.0, 2.0]\n'
        '[[constraints]]\nkind = "tilt"\nmax_deg = 30\n'
        '[[constraints]]\nkind = "sphere"\ncentre = [1, 2, 1]\nradius = 0.5\nsoft = true\nl1 = 100\nl2 = 1\n'
    )
    (tmp_path / "c.toml").write_text(text)
    cfg = nmpcgen.config.load_config(tmp_path / "c.toml")
    assert from_dict(cfg.to_dict()) == cfg
    kinds = [(c.name, c.kind) for c in cfg.all_constraints()]
    assert kinds == [("rate_bound", "state"), ("tilt", "tilt"), ("sphere", "sphere")]
    with pytest.raises(ConfigError, match="rate_bound"):
        from_dict(
            {"ocp": {"rate_bound": [1, 1, 1]}, "constraints": [{"kind": "speed", "max": 2, "name": "rate_bound"}]}
        )


def test_strict_c99_and_byte_identical(tmp_path):
    """Every kind, hard and soft, some on part of the horizon: the generated C
    compiles with -std=c99 -Wall -Wextra -Werror -pedantic and regenerates byte for byte."""
    from nmpcgen.build import compile_strict

    cons = [
        {"kind": "tilt", "max_deg": 35, "soft": True, "l1": 1e3, "l2": 1.0},
        {"kind": "speed", "max": 8.0, "nodes": [1, 9]},
        {"kind": "sphere", "centre": [1, 2, 1], "radius": 0.5, "soft": True, "l1": 100, "l2": 1},
        {"kind": "cylinder", "centre": [0, 0], "radius": 0.3},
        {"kind": "state", "states": ["pz", "vz"], "min": [0.2, -3], "max": [5, 3], "soft": True, "l1": 10, "l2": 1},
    ]
    cfg = Config(robust=PLAIN_ROBUST, name="cstrict", constraints=cons, ocp=OcpConfig(rate_bound=(3, 3, 2)))
    a = nmpcgen.generate(cfg, out_dir=tmp_path / "a")
    compile_strict(a, cfg.name)
    b = nmpcgen.generate(cfg, out_dir=tmp_path / "b")
    for f in sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file() and "_build" not in p.parts):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    h = (a / "cstrict_nmpc.h").read_text()
    assert "#define CSTRICT_CP_SPHERE_RADIUS" in h and "#define CSTRICT_NS" in h
