"""The [robust] safeguards: their oracle (RTI fixed point = IPOPT on the same cost), their config
errors, and the quick robustness matrix (`nmpcgen bench robust --quick`) with the shipped config."""

import dataclasses
import math

import numpy as np
import pytest

import nmpcgen
from nmpcgen.bench import robust
from nmpcgen.config import Config, ConfigError, QpConfig, RobustConfig, from_dict, load_config
from nmpcgen.ocp import solve_ipopt

from conftest import ROOT, constant_reference, hover_state
from helpers import rti_converge

TOL = 1e-6
#: the closed loop of nmpcgen before the [robust] table existed
PLAIN = RobustConfig(**robust.PLAIN)


def _solver(tmp_path, cfg, model=None):
    return nmpcgen.load(nmpcgen.build(cfg, model, out_dir=tmp_path / cfg.name))


def _oracle(solver, cfg, x0, yref, solve=False, tol=1e-9):
    solver.reset(x0)
    if solve:  # Solver.solve: SQP with the merit line search, to a tight step tolerance
        solver.set_reference(yref)
        solver.solve(x0, max_iter=5000, tol=tol)
        X, U = solver.iterate()
        its = solver.info()["sqp_iterations"]
    else:
        X, U, its = rti_converge(solver, x0, yref)
    # IPOPT from our point nudged by 1e-4 (started exactly at a KKT point it may stop at once with
    # Search_Direction_Becomes_Too_Small): it must come back to the same optimum
    X0, U0 = X + 1e-4, np.clip(U + 1e-4, 0.0, 1.0)
    X0[:, 3:7] /= np.linalg.norm(X0[:, 3:7], axis=1, keepdims=True)
    Xi, Ui, st = solve_ipopt(cfg, x0, yref, X0=X0, U0=U0)
    # (IPOPT may end with Search_Direction_Becomes_Too_Small once back at the point: the distance
    # below, against the 1e-4 nudge, says whether it came back)
    assert st["success"] or st["return_status"] == "Search_Direction_Becomes_Too_Small", st["return_status"]
    return X, U, np.abs(X - Xi).max(), np.abs(U - Ui).max(), its


def test_double_cover_attitude_error_reaches_ipopt_and_turns_the_short_way(tmp_path):
    """x0's quaternion is -q for q = 0.6 rad of yaw: the same attitude as a vehicle 0.6 rad off in yaw.
    With the double cover the plan turns 0.6 rad back; component-wise it sees 2 pi - 0.6 rad to go."""
    q = np.array([math.cos(0.3), 0.0, 0.0, math.sin(0.3)])
    x0 = hover_state(p=(0.05, 0.0, 1.0))
    x0[3:7] = -q
    cov = Config(name="dcov", robust=RobustConfig())
    comp = Config(name="dcomp", robust=RobustConfig(attitude_error="components"))
    yref = constant_reference(cov, (0.0, 0.0, 1.0))
    s_cov, s_comp = _solver(tmp_path, cov), _solver(tmp_path, comp)
    X, U, ex, eu, its = _oracle(s_cov, cov, x0, yref)
    print(f"\n  double cover: RTI {its} its, |dX| {ex:.1e} |dU| {eu:.1e} against IPOPT")
    assert ex < TOL and eu < TOL
    Xc, Uc, exc, euc, _ = _oracle(s_comp, comp, x0, yref)
    assert exc < TOL and euc < TOL
    # -q(0.6) is yaw 0.6 + 2 pi: the short way to yaw 0 turns negative (0.6 rad), the component-wise
    # cost heads for +q_ref = yaw 4 pi, positive (2 pi - 0.6 rad)
    assert X[1:, 12].mean() < 0 < Xc[1:, 12].mean()
    assert robust.attitude_error(X[-1, 3:7], np.array([1.0, 0, 0, 0])) < 0.6


def test_clamp_tilt_penalty_and_approach_reach_ipopt(tmp_path):
    """A 3 m step with the position clamp, the approach shaping and a tilt penalty that binds
    (tilt_max 15 deg): Solver.solve reaches the IPOPT optimum of the same cost (undamped RTI cycles
    here: the binding penalty and the input bounds trade places from one iteration to the next)."""
    cfg = Config(name="clamp", robust=RobustConfig(tilt_max=15.0, tilt_weight=300.0, attitude_first=None))
    x0 = hover_state(p=(0.0, 0.0, 1.0))
    yref = constant_reference(cfg, (3.0, 0.0, 1.0))
    solver = _solver(tmp_path, cfg)
    solver.reset(x0)
    with pytest.raises(AssertionError, match="did not converge"):
        rti_converge(solver, x0, yref, max_iter=300)
    # the binding penalty's Hessian jumps where the tilt crosses the limit: the last digits come
    # slowly (linear convergence), so the step tolerance is 1e-6 here
    X, U, ex, eu, its = _oracle(solver, cfg, x0, yref, solve=True, tol=1e-6)
    tilt = robust.tilt_deg(X).max()
    print(
        f"\n  clamp + approach + tilt penalty: solve {its} its, |dX| {ex:.1e} |dU| {eu:.1e}, plan tilt {tilt:.1f} deg"
    )
    assert ex < TOL and eu < TOL
    assert tilt > 15.0  # the penalty is active (soft)
    # undamped plain RTI on this step amplifies round-off about 1.17x per iteration (measured: the dense
    # and the riccati QP solver's iterates agree to 5e-13 after one iteration, 2e-11 after 30), so the
    # stationary point it stops at depends on the QP solver's last digits: with riccati it stops at one
    # 20 m from IPOPT's that IPOPT leaves (no minimum); the dense solver's path is the one checked here
    plain = Config(name="plain", robust=PLAIN, qp=QpConfig(solver="dense"))
    Xp, _, exp_, eup, _ = _oracle(_solver(tmp_path, plain), plain, x0, yref)
    assert exp_ < TOL and eup < TOL
    assert robust.tilt_deg(Xp).max() > tilt + 10.0  # the plain optimum tilts much further


@pytest.mark.parametrize(
    "table,match",
    [
        ({"attitude_error": "euler"}, "robust.attitude_error"),
        ({"position_clamp": -1.0}, "robust.position_clamp"),
        ({"attitude_first": [120, 60]}, "robust.attitude_first"),
        ({"attitude_first": [60]}, "robust.attitude_first"),
        ({"tilt_max": 200}, "robust.tilt_max"),
        ({"jump_iterations": 1.5}, "robust.jump_iterations"),
        ({"approach_sped": 3}, "robust.approach_sped"),
        ({"replan_tilt": [80, 45]}, "robust.replan_tilt"),
        ({"replan_tilt": [45]}, "robust.replan_tilt"),
        ({"replan_steps": 0}, "robust.replan_steps"),
        ({"iterate_step": 0}, r"robust.iterate_step: value 0 is out of range; expected a number in \(0, 1\]"),
        ({"iterate_step": 1.5}, "robust.iterate_step"),
        ({"iterate_step": "half"}, r"robust.iterate_step: expected 'auto' or a number in \(0, 1\], got 'half'"),
    ],
)
def test_robust_table_errors_name_the_field(table, match):
    with pytest.raises(ConfigError, match=match):
        from_dict({"robust": table})


def test_shipped_config_sets_the_safeguards():
    cfg = load_config(ROOT / "configs" / "quad_paper.toml")
    assert cfg.robust.attitude_error == "double_cover" and cfg.robust.position_clamp > 0
    assert cfg.robust.replan_tilt == (45.0, 80.0)
    assert cfg.robust.iterate_step == "auto" and cfg.robust.iterate_step_for(True) < 1.0 == cfg.robust.iterate_step_for(
        False
    )
    assert from_dict({"robust": {"replan_tilt": []}}).robust.replan_tilt is None  # TOML's way to turn it off


def test_replan_tilt_drops_a_plan_that_flips_an_upright_vehicle(tmp_path):
    """An upright vehicle asked to hover, its plan tilted 120 deg about x at nodes 4..7: with
    replan_steps = 1, after one feedback the iterate restarts from x0 with the rest input ([robust]
    replan_tilt); with replan_steps = 2 (one astray step is not enough) and with the safeguard off
    the step's plan keeps tilting beyond 80 deg."""
    x0 = hover_state(p=(0.0, 0.0, 1.0))
    on = Config(name="replanon", robust=RobustConfig(replan_steps=1))
    two = on.replace(name="replantwo", robust=RobustConfig(replan_steps=2))
    off = on.replace(name="replanoff", robust=dataclasses.replace(on.robust, replan_tilt=None))
    yref = constant_reference(on, (0.0, 0.0, 1.0))
    out = {}
    for cfg in (on, two, off):
        s = _solver(tmp_path, cfg)
        s.reset(x0)
        X, U = s.iterate()
        for k in range(4, 8):
            X[k, 3:7] = (math.cos(math.radians(60.0)), math.sin(math.radians(60.0)), 0.0, 0.0)
        s.set_iterate(X, U)
        s.set_reference(yref)
        s.prepare()
        u = s.feedback(x0)
        assert s.last_status == 0 and np.all(np.isfinite(u))
        assert s.info()["replans"] == (1 if cfg is on else 0)
        out[cfg.name] = s.iterate()
    Xon, Uon = out["replanon"]
    assert np.array_equal(Xon, np.tile(x0, (on.ocp.N + 1, 1)))  # restarted from x0 ...
    assert np.allclose(Uon, Uon[0]) and np.all(Uon[0] > 0)  # ... with the rest input at every node
    for name in ("replantwo", "replanoff"):
        assert robust.tilt_deg(out[name][0]).max() > 80.0, name  # the plan the first one dropped


def test_upside_down_start_recovers_from_perturbed_starts(tmp_path):
    """tilt_180 (upside down at rest, hover asked for) from starts perturbed by 1e-9: without
    [robust] replan_tilt one of eight (seed 6 on this machine) recovered to upright, then settled
    in a plan that tilts to the 85 deg soft limit with the thrust near zero, and fell 15 m; with it
    all eight recover."""
    cfg = load_config(ROOT / "configs" / "quad_paper.toml")
    solver = _solver(tmp_path, cfg.replace(name="flip8"))
    case = robust.cases(names=["tilt_180"])[0]
    lost = []
    for seed in range(8):
        x0 = case.x0 + 1e-9 * np.random.default_rng(seed).standard_normal(case.x0.size)
        r = robust.fly_case(solver, cfg, dataclasses.replace(case, x0=x0))
        print(f"\n  seed {seed}: " + robust.line(r))
        if not r.success or r.bad_commands:
            lost.append((seed, r.reason))
    assert not lost, lost


# --------------------------------------------------------------------------------------------
# The quick robustness matrix
@pytest.fixture(scope="module")
def quick_solvers(tmp_path_factory):
    work = tmp_path_factory.mktemp("robust")
    out = {}
    for e in robust.default_entries(ROOT):
        if e.label.startswith("quad_paper"):
            out[e.label] = robust.build_entry(e, work)
    return out


@pytest.mark.parametrize("case", robust.QUICK)
@pytest.mark.parametrize("label", ["quad_paper / nominal", "quad_paper / N-3-32"])
def test_quick_matrix(quick_solvers, label, case):
    cfg, solver = quick_solvers[label]
    r = robust.fly_case(solver, cfg, robust.cases(names=[case])[0])
    r.model = label
    print("\n  " + robust.line(r))
    assert r.bad_commands == 0
    assert r.success, r.reason


def test_quick_matrix_catches_the_plain_solver(tmp_path):
    """The criteria bite: without the safeguards the upside-down start is lost."""
    cfg = load_config(ROOT / "configs" / "quad_paper.toml").replace(robust=PLAIN)
    solver = _solver(tmp_path, cfg.replace(name="plainquad"))
    r = robust.fly_case(solver, cfg, robust.cases(names=["tilt_180"])[0])
    assert not r.success and r.max_error_m > 5.0


# --------------------------------------------------------------------------------------------
# Solver.solve: SQP to convergence with a merit line search
def test_solve_converges_where_undamped_rti_does_not(tmp_path):
    """race_quad (shipped safeguards, attitude_first off: it is a heuristic outside the oracle's
    cost) from 5 m/s sideways with body rates of (3, -2, 1) rad/s, asked to hover at the start
    point: RTI iterated at the fixed x0 has not settled after 300 iterations; solve reaches the
    IPOPT optimum."""
    base = load_config(ROOT / "configs" / "race_quad.toml")
    cfg = base.replace(name="racesolve", robust=dataclasses.replace(base.robust, attitude_first=None))
    x0 = hover_state(p=(0.0, 0.0, 1.0))
    x0[7:10] = (3.0, 4.0, 0.0)
    x0[10:13] = (3.0, -2.0, 1.0)
    yref = constant_reference(cfg, (0.0, 0.0, 1.0))
    solver = _solver(tmp_path, cfg)
    solver.reset(x0)
    with pytest.raises(AssertionError, match="did not converge"):
        rti_converge(solver, x0, yref, max_iter=300)
    X, U, ex, eu, its = _oracle(solver, cfg, x0, yref, solve=True)
    info = solver.info()
    print(f"\n  race_quad sideways start: solve {its} its (step {info['step']:.1e}), |dX| {ex:.1e} |dU| {eu:.1e}")
    assert info["status_name"] == "OK" and info["step"] < 1e-9
    assert ex < TOL and eu < TOL


def test_solve_reports_and_refuses(tmp_path):
    cfg = Config(name="solvebad", robust=PLAIN)
    solver = _solver(tmp_path, cfg)
    x0 = hover_state(p=(0.0, 0.0, 1.0))
    solver.reset(x0)
    solver.set_reference(constant_reference(cfg, (1.0, 0.0, 1.0)))
    for bad in (0, -3, 2.5, True):
        with pytest.raises(nmpcgen.InputError, match="max_iter"):
            solver.solve(x0, max_iter=bad)
    for bad in (0.0, -1e-3, float("nan")):
        with pytest.raises(nmpcgen.InputError, match="tol"):
            solver.solve(x0, tol=bad)
    with pytest.raises(nmpcgen.SolverError) as e:  # two iterations cannot reach 1e-12 from hover
        solver.solve(x0, max_iter=2, tol=1e-12)
    assert e.value.status_name == "NOT_CONVERGED" and solver.info()["sqp_iterations"] == 2
    solver.raise_on_error = False
    u = solver.solve(x0, max_iter=2, tol=1e-12)
    assert solver.status_name(solver.last_status) == "NOT_CONVERGED"
    assert np.all(np.isfinite(u)) and np.all((u >= 0) & (u <= 1))
    u = solver.solve(x0, max_iter=500, tol=1e-9)
    assert solver.last_status == 0 and solver.info()["step"] < 1e-9


def test_the_one_call_step_flies_the_2m_waypoint(quick_solvers):
    """The loop a user writes first, `u = solver.step(x, yref)` with a hover at the target every
    20 ms step: the 2 m waypoint is reached (step used to shift the iterate a whole node, 0.1 s, per
    20 ms step, and this case flipped)."""
    cfg, solver = quick_solvers["quad_paper / nominal"]
    r = robust.fly_case(solver, cfg, robust.cases(names=["step_x_2m"])[0], step=lambda s, x, y: s.step(x, y))
    print("\n  " + robust.line(r))
    assert r.success, r.reason
    assert r.max_tilt_deg < 75.0
