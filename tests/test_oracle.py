"""The correctness oracle of the whole pipeline (docs/design.md, "The optimal control problem"): RTI iterated to convergence at a
fixed x0 against IPOPT on the same discretised NLP.

(a) no residual, or residuals the Taylor model represents exactly: the RTI fixed point is the
    exact NLP optimum (1e-6).
(b) a general tanh MLP: the RTI fixed point equals the fixed point of IPOPT solves with the slots
    frozen at the previous solution (1e-6); its distance to the exact-network optimum is a property
    of the method (RK4's inner stages evaluate the Taylor model away from its expansion point) and
    is measured and printed, not asserted away.
"""

import casadi as ca
import numpy as np
import pytest
import torch

import nmpcgen
from nmpcgen.config import Config, OcpConfig, ResidualConfig
from nmpcgen.layout import SlotLayout
from nmpcgen.model import taylor
from nmpcgen.ocp import feature_function, solve_ipopt
from nmpcgen.residual import to_casadi

import models
from conftest import constant_reference, hover_state
from helpers import rti_converge

TOL = 1e-6
MILD = dict(x0=hover_state(p=(0.03, -0.02, 0.0)), target=(0.0, 0.0, 0.04))
AGGRESSIVE = dict(x0=hover_state(p=(0.0, 0.0, 0.0), v=(1.9, 0.0, 0.0)), target=(1.0, 0.0, 1.0))


def _build(tmp_path, cfg, model=None):
    path = None
    if model is not None:
        path = models.save(model, tmp_path / f"{cfg.name}.pt")
    return nmpcgen.load(nmpcgen.build(cfg, path, out_dir=tmp_path / cfg.name))


def _compare(solver, cfg, case, exact):
    x0 = case["x0"]
    yref = constant_reference(cfg, case["target"])
    solver.reset(x0)
    X, U, its = rti_converge(solver, x0, yref)
    Xi, Ui, st = solve_ipopt(cfg, x0, yref, residual=exact)
    assert st["success"], st["return_status"]
    ex, eu = np.abs(X - Xi).max(), np.abs(U - Ui).max()
    n_bound = int(np.sum((U < cfg.ocp.u_min[0] + 1e-7) | (U > cfg.ocp.u_max[0] - 1e-7)))
    print(f"\n  {cfg.name}: RTI {its} its, |dX| {ex:.1e} |dU| {eu:.1e}, active input bounds {n_bound}")
    return ex, eu, n_bound


CASES_A = [
    ("nominal_mild", None, MILD, False),
    ("nominal_saturating", None, AGGRESSIVE, True),
    ("affine1_mild", 1, MILD, False),
    ("affine1_saturating", 1, AGGRESSIVE, True),
    ("quadratic2_mild", 2, MILD, False),
    ("quadratic2_saturating", 2, AGGRESSIVE, True),
]


# the mild cases repeat the saturating ones without active bounds: make test-all
@pytest.mark.parametrize(
    "label,order,case,saturating",
    [pytest.param(*c, marks=() if c[3] else pytest.mark.slow) for c in CASES_A],
    ids=[c[0] for c in CASES_A],
)
def test_exact_cases_reach_nlp_optimum(tmp_path, label, order, case, saturating):
    res = ResidualConfig(inputs=("v_body",), outputs=("a_body",), order=order or 1)
    cfg = Config(name=label, residual=res)
    if order is None:
        model, exact = None, None
    elif order == 1:
        model, exact = models.affine(3, 3, seed=3)
    else:
        model, exact = models.quadratic(3, 3, seed=4)
    solver = _build(tmp_path, cfg, model)
    ex, eu, n_bound = _compare(solver, cfg, case, exact)
    assert ex < TOL and eu < TOL
    assert (n_bound > 0) == saturating


def test_rate_bounds_reach_nlp_optimum(tmp_path):
    cfg = Config(name="ratebound", ocp=OcpConfig(rate_bound=(0.8, 0.8, 0.5)))
    solver = _build(tmp_path, cfg)
    case = dict(x0=hover_state(v=(1.0, 0.5, 0.0), w=(0.6, -0.4, 0.2)), target=(3.0, -2.0, 2.0))
    ex, eu, _ = _compare(solver, cfg, case, None)
    X = solver.iterate()[0]
    assert np.abs(X[1:, 10:13]).max() <= 0.8 + 1e-9
    assert np.isclose(np.abs(X[1:, 10:12]).max(), 0.8, atol=1e-7), "the rate bounds should be active here"
    assert ex < TOL and eu < TOL


def test_multi_block_exact_order2(tmp_path):
    """Several input and output blocks at once (v_body, w, u -> a_body, alpha_body), order 2."""
    res = ResidualConfig(inputs=("v_body", "w", "u"), outputs=("a_body", "alpha_body"), order=2)
    cfg = Config(name="multiblock", residual=res, ocp=OcpConfig(N=6))
    model, exact = models.quadratic(10, 6, seed=7, scale=0.02)
    solver = _build(tmp_path, cfg, model)
    ex, eu, _ = _compare(solver, cfg, AGGRESSIVE, exact)
    assert ex < TOL and eu < TOL


# --------------------------------------------------------------------------------------------
def _frozen_fixed_point(cfg, solver, x0, yref, max_outer=60, tol=1e-10):
    """Repeated IPOPT solves, each with the slots frozen at the previous solution."""
    phi = feature_function(cfg)
    layout = solver.layout
    X = np.tile(x0, (cfg.ocp.N + 1, 1))
    U = np.full((cfg.ocp.N, 4), cfg.airframe.hover_thrust)
    for it in range(max_outer):
        Z = np.array([np.asarray(phi(X[k], U[k])).ravel() for k in range(cfg.ocp.N)])
        slots = solver.linearizer(Z)
        Xn, Un, st = solve_ipopt(cfg, x0, yref, X0=X, U0=U, slots=slots, layout=layout)
        assert st["success"], st["return_status"]
        step = max(np.abs(Xn - X).max(), np.abs(Un - U).max())
        X, U = Xn, Un
        if step < tol:
            return X, U, it + 1
    raise AssertionError(f"frozen-slot iteration did not converge (last step {step:.1e})")


def _mlp_setup(tmp_path, order, dt=0.1, name=None):
    res = ResidualConfig(inputs=("v_body",), outputs=("a_body",), order=order)
    cfg = Config(name=name or f"mlp{order}", residual=res, ocp=OcpConfig(dt=dt))
    model = models.tanh_mlp(3, 3, width=16, layers=1, seed=11, output_scale=2.0)
    solver = _build(tmp_path, cfg, model)
    return cfg, model, solver


def _exact_distance(cfg, model, x0, yref, X, U):
    Xe, Ue, st = solve_ipopt(cfg, x0, yref, X0=X, U0=U, residual=lambda z: to_casadi(model, z))
    assert st["success"]
    return np.abs(X - Xe).max(), np.abs(U - Ue).max()


@pytest.mark.parametrize("order", [1, pytest.param(2, marks=pytest.mark.slow)])  # order 2: make test-all
def test_mlp_rti_equals_frozen_slot_fixed_point(tmp_path, order):
    cfg, model, solver = _mlp_setup(tmp_path, order)
    x0 = AGGRESSIVE["x0"]
    yref = constant_reference(cfg, AGGRESSIVE["target"])
    solver.reset(x0)
    X, U, its = rti_converge(solver, x0, yref)
    Xf, Uf, outer = _frozen_fixed_point(cfg, solver, x0, yref)
    ex, eu = np.abs(X - Xf).max(), np.abs(U - Uf).max()
    dxe, due = _exact_distance(cfg, model, x0, yref, X, U)
    n_bound = int(np.sum((U < 1e-7) | (U > 1 - 1e-7)))
    print(
        f"\n  order {order}: RTI {its} its, frozen-slot IPOPT {outer} solves; RTI vs frozen fixed point "
        f"|dX| {ex:.1e} |dU| {eu:.1e}; distance to the exact-network optimum |dX| {dxe:.2e} |dU| {due:.2e}; "
        f"active input bounds {n_bound}"
    )
    assert ex < TOL and eu < TOL
    assert n_bound > 0
    assert dxe < 0.2  # the approximation is close, though not exact


@pytest.mark.slow  # a study of the distance over manoeuvres and dt; the exactness checks above stay in make test
def test_taylor_distance_depends_on_manoeuvre_and_dt(tmp_path):
    """Measures the distance of the RTI fixed point to the exact-network optimum for a gentle and
    an aggressive manoeuvre at two step sizes; prints the table."""
    rows = []
    for dt in (0.1, 0.05):
        cfg, model, solver = _mlp_setup(tmp_path, 1, dt=dt, name=f"dist{int(dt * 1000)}")
        for label, case in (("mild", MILD), ("aggressive", AGGRESSIVE)):
            yref = constant_reference(cfg, case["target"])
            solver.reset(case["x0"])
            X, U, _ = rti_converge(solver, case["x0"], yref)
            dxe, due = _exact_distance(cfg, model, case["x0"], yref, X, U)
            dz = np.abs(np.diff(solver.features(), axis=0)).max()
            rows.append((dt, label, dz, dxe, due))
    print("\n  dt     manoeuvre   max |dz| between nodes   |X - X_exact|   |U - U_exact|")
    for dt, label, dz, dxe, due in rows:
        print(f"  {dt:<6} {label:<11} {dz:>10.3f} m/s            {dxe:.2e}        {due:.2e}")
    d = {(r[0], r[1]): r[3] for r in rows}
    assert d[(0.1, "mild")] < d[(0.1, "aggressive")]
    assert d[(0.05, "aggressive")] < d[(0.1, "aggressive")]


def test_taylor_away_from_expansion_point_matches_torch(tmp_path):
    """Pins the slot memory order: the CasADi Taylor model (which the C is emitted from) built
    from the artefact's slots, evaluated AWAY from zbar, equals torch's own expansion, for a
    non-square Jacobian (n_in = 4, n_out = 3) and order 1 and 2."""
    for order in (1, 2):
        res = ResidualConfig(inputs=("u",), outputs=("a_body",), order=order)
        cfg = Config(name=f"pin{order}", residual=res)
        model = models.tanh_mlp(4, 3, width=8, layers=2, seed=5, output_scale=1.0)
        solver = _build(tmp_path, cfg, model)
        layout = SlotLayout(4, 3, order)
        rng = np.random.default_rng(0)
        zbar = rng.normal(size=(cfg.ocp.N, 4))
        slots = solver.linearizer(zbar)
        zs = ca.SX.sym("z", 4)
        ps = ca.SX.sym("p", layout.nslot)
        f = ca.Function("t", [zs, ps], [taylor(zs, ps, layout)])
        for k in range(3):
            dz = rng.normal(size=4) * 0.3
            got = np.asarray(f(zbar[k] + dz, slots[k])).ravel()
            zt = torch.tensor(zbar[k], dtype=torch.float64)
            g = lambda v: model(v[None])[0]  # noqa: E731
            J = torch.autograd.functional.jacobian(g, zt).numpy()
            want = g(zt).detach().numpy() + J @ dz
            if order == 2:
                for i in range(3):
                    Hi = torch.autograd.functional.hessian(lambda v: g(v)[i], zt).numpy()
                    want[i] += 0.5 * dz @ Hi @ dz
            assert np.allclose(got, want, rtol=1e-10, atol=1e-10), (order, got, want)
