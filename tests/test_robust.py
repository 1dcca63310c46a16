"""The [robust] safeguards: their oracle (RTI fixed point = IPOPT on the same cost), their config
errors, and the quick robustness matrix (`nmpcgen bench robust --quick`) with the shipped config."""

import math

import numpy as np
import pytest

import nmpcgen
from nmpcgen import robust
from nmpcgen.config import Config, ConfigError, RobustConfig, from_dict, load_config
from nmpcgen.ocp import solve_ipopt

from conftest import ROOT, constant_reference, hover_state
from helpers import rti_converge

TOL = 1e-6
#: the closed loop of nmpcgen before the [robust] table existed
PLAIN = RobustConfig(
    attitude_error="components",
    position_clamp=0.0,
    jump_iterations=0,
    attitude_first=None,
    tilt_max=0.0,
    approach_speed=0.0,
)


def _solver(tmp_path, cfg, model=None):
    return nmpcgen.load(nmpcgen.build(cfg, model, out_dir=tmp_path / cfg.name))


def _oracle(solver, cfg, x0, yref):
    solver.reset(x0)
    X, U, its = rti_converge(solver, x0, yref)
    Xi, Ui, st = solve_ipopt(cfg, x0, yref, X0=X, U0=U)
    assert st["success"], st["return_status"]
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
    (tilt_max 15 deg): the RTI fixed point is the IPOPT optimum of the same cost."""
    cfg = Config(name="clamp", robust=RobustConfig(tilt_max=15.0, tilt_weight=300.0, attitude_first=None))
    x0 = hover_state(p=(0.0, 0.0, 1.0))
    yref = constant_reference(cfg, (3.0, 0.0, 1.0))
    X, U, ex, eu, its = _oracle(_solver(tmp_path, cfg), cfg, x0, yref)
    tilt = robust.tilt_deg(X).max()
    print(f"\n  clamp + approach + tilt penalty: RTI {its} its, |dX| {ex:.1e} |dU| {eu:.1e}, plan tilt {tilt:.1f} deg")
    assert ex < TOL and eu < TOL
    assert tilt > 15.0  # the penalty is active (soft)
    plain = Config(name="plain", robust=PLAIN)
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
    ],
)
def test_robust_table_errors_name_the_field(table, match):
    with pytest.raises(ConfigError, match=match):
        from_dict({"robust": table})


def test_shipped_config_sets_the_safeguards():
    cfg = load_config(ROOT / "configs" / "quad_paper.toml")
    assert cfg.robust.attitude_error == "double_cover" and cfg.robust.position_clamp > 0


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
