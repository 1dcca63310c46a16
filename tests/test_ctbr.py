"""Model quadrotor_ctbr: collective thrust + body rates, as flight controllers take them."""

import re

import casadi as ca
import numpy as np
import pytest

import nmpcgen
from nmpcgen.lab import trajectories as tr
from nmpcgen.config import Config, CtbrConfig, from_dict, load_config
from nmpcgen.errors import ConfigError
from nmpcgen.lab.experiment import fly, solver_state
from nmpcgen.ocp import continuous_dynamics, rk4, solve_ipopt
from nmpcgen.lab.sim import CtbrSim

from conftest import ROOT

import models
from helpers import rti_converge


def _cfg(tau, name):
    return Config(name=name, model="quadrotor_ctbr", ctbr=CtbrConfig(rate_time_constant=tau))


def _x(nx, v=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0)):
    x = np.zeros(nx)
    x[3] = 1.0
    x[7:10] = v
    if nx == 13:
        x[10:13] = w
    return x


def _reference(cfg, p):
    y = np.zeros((cfg.ocp.N + 1, cfg.nx + cfg.nu))
    y[:, 0:3] = p
    y[:, 3] = 1.0
    y[:, cfg.nx] = cfg.u_rest[0]
    return y


def test_ctbr_sizes_and_defaults(configs_dir):
    cfg = load_config(configs_dir / "quad_ctbr.toml")
    assert (cfg.nx, cfg.nu, cfg.spec.rate_index) == (13, 4, 10)
    assert np.isclose(cfg.u_rest[0], 9.81 / 80.0) and cfg.u_rest[1:] == (0.0, 0.0, 0.0)
    assert cfg.ocp.u_min[1:] == (-6.0, -6.0, -3.0)
    c10 = _cfg(0.0, "c10")
    assert (c10.nx, c10.spec.rate_index, c10.spec.features) == (10, None, ("v_body", "v_world", "q", "u"))
    with pytest.raises(ConfigError, match=r"residual.outputs\[0\]: block 'alpha_body' is not available"):
        from_dict(
            {
                "name": "b",
                "model": "quadrotor_ctbr",
                "ctbr": {"rate_time_constant": 0.0},
                "residual": {"outputs": ["alpha_body"]},
            }
        )
    with pytest.raises(ConfigError, match=r"^ctbr: the collective-thrust model's table, but model is 'quadrotor'"):
        from_dict({"name": "b", "ctbr": {"rate_time_constant": 0.1}})
    with pytest.raises(ConfigError, match=r"^ctbr.rate_max\[1\]: value -1.0 is out of range"):
        from_dict({"name": "b", "model": "quadrotor_ctbr", "ctbr": {"rate_max": [1.0, -1.0, 1.0]}})


@pytest.mark.parametrize("tau,affine", [(0.05, False), (0.05, True), (0.0, False), (0.0, True)])
def test_ctbr_oracle(tmp_path, tau, affine):
    cfg = _cfg(tau, f"ctbr{int(tau * 100)}{int(affine)}")
    exact, path = None, None
    if affine:
        model, exact = models.affine(3, 3, seed=6)
        path = models.save(model, tmp_path / "a.pt")
    s = nmpcgen.load(nmpcgen.build(cfg, path, out_dir=tmp_path / cfg.name))
    x0 = _x(cfg.nx, v=(1.9, 0.0, 0.0), w=(0.2, -0.1, 0.0))
    yref = _reference(cfg, (1.0, 0.0, 1.0))
    s.reset(x0)
    X, U, its = rti_converge(s, x0, yref)
    Xi, Ui, st = solve_ipopt(cfg, x0, yref, residual=exact)
    dx, du = np.abs(X - Xi).max(), np.abs(U - Ui).max()
    print(f"\n  quadrotor_ctbr nx={cfg.nx}{' + affine' if affine else ''}: RTI {its} its, |dX| {dx:.1e} |dU| {du:.1e}")
    assert st["success"] and dx < 1e-6 and du < 1e-6


@pytest.mark.parametrize("tau", [0.05, 0.0])
def test_nominal_matches_the_disturbance_free_simulator(tau):
    """The "perfect" case: one control period of the model (RK4 of the MPC's nominal) against the
    CTBR simulator without drag and noise (inner rate loop at 1 kHz, rotor allocation).  Without a
    rate state (tau = 0) the plant's loop is deadbeat and the model's [p, q, v] is compared."""
    cfg = load_config(Path_configs() / "quad_ctbr.toml")
    if tau == 0:
        cfg = _cfg(0.0, "c10")
    plant = CtbrSim(cfg.airframe, cfg.ctbr.rate_time_constant, perfect=True)
    x, u = ca.SX.sym("x", cfg.nx), ca.SX.sym("u", 4)
    h = 0.02
    f = ca.Function("f", [x, u], [rk4(continuous_dynamics(cfg, None), x, u, h)])
    rng = np.random.default_rng(3)
    worst = 0.0
    for _ in range(20):
        xs = _x(13, v=rng.normal(0, 3, 3), w=rng.normal(0, 1, 3))
        q = rng.normal(0, 0.2, 4) + [1, 0, 0, 0]
        xs[3:7] = q / np.linalg.norm(q)
        # commands the rotors can follow without saturating (yaw authority is small)
        us = np.concatenate([[rng.uniform(0.3, 0.5)], xs[10:13] + rng.normal(0, 1, 3) * (0.4, 0.4, 0.05)])
        if tau == 0:  # the model's rates are its commands: start the plant at them
            us[1:4] = xs[10:13]
        got = plant.step(plant.reset(xs), us, h)[: cfg.nx]
        want = np.asarray(f(xs[: cfg.nx], us)).ravel()
        worst = max(worst, np.abs(got - want).max())
    print(f"\n  one 20 ms step, nx = {cfg.nx} model vs perfect CTBR simulator: max |dx| {worst:.1e}")
    assert worst < 2e-3


def Path_configs():
    from pathlib import Path

    return Path(__file__).resolve().parents[1] / "configs"


@pytest.fixture(scope="module")
def ctbr_solver(gen_dir):
    cfg = load_config(Path_configs() / "quad_ctbr.toml")
    return cfg, nmpcgen.load(nmpcgen.build(cfg, out_dir=gen_dir / "quad_ctbr"))


def test_ctbr_closed_loop_perfect_and_with_drag(ctbr_solver):
    cfg, s = ctbr_solver
    tau = cfg.ctbr.rate_time_constant
    traj = tr.CtbrReference(tr.circle(v_avg=2.0, airframe=cfg.airframe), rate_time_constant=tau)
    f = fly(s, CtbrSim(cfg.airframe, tau, perfect=True), traj, duration=8.0)
    print(f"\n  CTBR circle 2 m/s, 8 s, nominal in the perfect CTBR sim: {f.summary()}")
    assert f.failures == 0 and f.mean_error < 0.01
    fd = fly(s, CtbrSim(cfg.airframe, tau, seed=1), traj, duration=8.0)
    print(f"  ... with drag and noise: {fd.summary()}")
    assert fd.failures == 0 and fd.mean_error > 3 * f.mean_error  # drag is what a residual must learn
    hover = tr.CtbrReference(tr.hover((0.0, 0.0, 1.0), 3.0, cfg.airframe), rate_time_constant=tau)
    x0 = hover.sample(0.0)[0].copy()
    x0[0:3] += (0.3, -0.2, -0.3)
    fh = fly(s, CtbrSim(cfg.airframe, tau, perfect=True), hover, x0=x0)
    assert fh.failures == 0 and fh.position_error[-1] < 0.01, fh.position_error[-1]


def test_ctbr_plant_without_rate_state():
    """The 10-state model flies the 10-state plant (the body rates stay inside the plant)."""
    cfg = _cfg(0.0, "c10")
    plant = CtbrSim(cfg.airframe, 0.02, with_rates=False, perfect=True)
    x = plant.reset(_x(10))
    assert x.shape == (10,)
    xn = plant.step(x, np.array([cfg.u_rest[0], 0.0, 0.0, 0.0]), 0.02)
    assert xn.shape == (10,) and np.abs(xn - x).max() < 1e-9
    with pytest.raises(ValueError, match=r"x0: expected shape \(10,\)"):
        plant.reset(np.zeros(13))


def test_numpy_ctbr_dynamics_match_the_model():
    """The labels' numpy CTBR nominal (nmpcgen.lab.sim.ctbr_dynamics) is the compiled model's."""
    from nmpcgen.lab.sim import ctbr_dynamics

    cfg = load_config(Path_configs() / "quad_ctbr.toml")
    x, u = ca.SX.sym("x", 13), ca.SX.sym("u", 4)
    f = ca.Function("f", [x, u], [continuous_dynamics(cfg, None)(x, u)])
    rng = np.random.default_rng(0)
    X, U = rng.normal(size=(40, 13)), rng.normal(size=(40, 4))
    got = ctbr_dynamics(X, U, cfg.airframe, cfg.ctbr.rate_time_constant)
    want = np.array([np.asarray(f(X[i], U[i])).ravel() for i in range(len(X))])
    assert np.abs(got - want).max() < 1e-12


def test_mixer_gives_up_yaw_first():
    """Where the rotors saturate, the rate loop's mixer keeps the roll and pitch torques, then the
    collective thrust, and scales the yaw torque down (as flight controllers do), instead of
    clipping every rotor (which also loses thrust and tilt)."""
    cfg = load_config(Path_configs() / "quad_ctbr.toml")
    plant = CtbrSim(cfg.airframe, cfg.ctbr.rate_time_constant, perfect=True)
    x = _x(13)
    af = cfg.airframe
    m = np.array([[1.0] * 4, af.rotor_y, [-r for r in af.rotor_x], af.yaw_coeff])
    for u in ([0.3, 0.0, 0.0, 3.0], [0.3, 3.0, -2.0, -3.0], [0.5, 0.0, 0.0, 0.5]):
        u = np.array(u)
        r = plant.rotor_commands(x, u)
        assert r.min() >= 0.0 and r.max() <= 1.0
        wrench = m @ (r * af.max_thrust)
        want = plant.sim._c.inertia * plant.gain * (u[1:4] - x[10:13])
        assert np.isclose(wrench[0], u[0] * 4 * af.max_thrust)  # thrust kept
        assert np.allclose(wrench[1:3], want[0:2])  # roll and pitch kept
        assert 0.0 <= wrench[3] / want[2] <= 1.0 + 1e-12  # yaw: what fits, same sign
    # full collective thrust: the thrust gives way so that roll and pitch stay controlled
    u = np.array([1.0, 2.0, 0.0, 0.0])
    wrench = m @ (plant.rotor_commands(x, u) * af.max_thrust)
    want = plant.sim._c.inertia * plant.gain * (u[1:4] - x[10:13])
    assert np.allclose(wrench[1:3], want[0:2]) and 0.8 * 4 * af.max_thrust < wrench[0] < 4 * af.max_thrust
    # 0.5 rad/s of yaw-rate error asks for 0.6 N m; at half thrust the rotors give 4 x 0.5 x 20 N x 0.013 m
    r = plant.rotor_commands(x, np.array([0.5, 0, 0, 0.5]))
    assert np.isclose(m[3] @ (r * af.max_thrust), 4 * 0.5 * 20 * 0.013) and np.allclose(r, [0, 1, 0, 1])


def _nominal_and_gp_flights(cfg, solver, ds, tmp_path):
    """A small GP (10 inducing points per axis) trained on ``ds``, and 6 s of the 7 m/s circle in the
    CTBR plant with drag flown by ``solver`` (nominal) and by the GP's solver: name -> Flight."""
    from nmpcgen.lab import learn
    from nmpcgen.lab.evaluate import reference

    gp, _ = learn.fit_gp(ds, cfg, 10, iters=60, progress=False)
    learned = nmpcgen.load(nmpcgen.build(cfg, learn.save_model(gp, tmp_path / "gp.pt"), out_dir=tmp_path / "gp"))
    traj = learn.lab_reference(reference("circle", 7.0, airframe=cfg.airframe), cfg)
    out = {}
    for name, s in (("nominal", solver), ("gp10", learned)):
        out[name] = fly(s, learn.load_plant("drag", cfg, 1), traj, duration=6.0)
        assert out[name].failures == 0
    return out


@pytest.mark.slow  # a minute; make test keeps collect + eval of CTBR (test_cli_heading_and_ctbr) and
# collect + train + fly of the quadrotor (test_learn.py::test_learned_model_beats_nominal_on_a_drag_plant)
def test_ctbr_collect_train_fly_small(tmp_path):
    """collect + train + fly for CTBR on the simulator with drag (a small version of the committed
    benchmarks/results/eval_ctbr.md): the labels are the drag the CTBR nominal lacks, and a small
    GP trained on them cuts the nominal's error on the 7 m/s circle."""
    from nmpcgen.lab import learn

    cfg = load_config(Path_configs() / "quad_ctbr.toml").replace(name="ctbr_small")
    plant = learn.load_plant("drag", cfg, 0)
    assert isinstance(plant, CtbrSim) and not plant.is_perfect
    solver = nmpcgen.load(nmpcgen.build(cfg, out_dir=tmp_path / "nominal"))
    ds = learn.collect(cfg, plant, samples=1500, seed=0, solver=solver, progress=False)
    assert ds.provenance["labels"]["model"] == "quadrotor_ctbr" and ds.provenance["plant"]["rigid_body"]["drag"]
    z, y = ds.for_config(cfg)
    vb = z[:, :3]
    drag = -(0.08 * np.abs(vb) + np.array([0.3, 0.3, 0.0])) * vb / cfg.airframe.mass
    err = np.sqrt(np.mean((y - drag)[:, :2] ** 2, axis=0))
    print(f"\n  CTBR labels: {len(ds)} samples, |label - drag| RMS x, y {err} m/s^2")
    assert err.max() < 0.05 and np.sqrt(np.mean(y[:, :2] ** 2)) > 1.0
    with pytest.raises(learn.DatasetError, match=r"flown with model 'quadrotor_ctbr'.*has model 'quadrotor'"):
        ds.for_config(Config(name="q"))
    errs = {k: f.mean_error for k, f in _nominal_and_gp_flights(cfg, solver, ds, tmp_path).items()}
    print(f"  7 m/s circle, 6 s: nominal {1e3 * errs['nominal']:.0f} mm, GP-10 {1e3 * errs['gp10']:.0f} mm")
    assert errs["gp10"] < 0.3 * errs["nominal"]


def test_lab_commands_name_the_models_they_fly(tmp_path):
    from nmpcgen.lab import learn

    with pytest.raises(ConfigError, match=r"^model: collect flies .* model 'double_integrator'"):
        learn.collect(Config(name="di", model="double_integrator"), samples=10)
    learn.check_lab_model(_cfg(0.0, "c10"), "eval")  # the 10-state CTBR model flies too (test below)
    cfg = load_config(Path_configs() / "quad_ctbr.toml")
    from nmpcgen.lab.evaluate import Evaluation

    with pytest.raises(ConfigError, match=r"^model: 'exact' .* has model 'quadrotor_ctbr'"):
        Evaluation(cfg, tmp_path, progress=False).resolve("exact")


def test_cli_heading_and_ctbr(tmp_path):
    """collect and eval fly CTBR from the command line with a chosen yaw profile (--heading)."""
    import json
    import subprocess
    import sys

    from nmpcgen.lab.learn import Dataset

    cfg = str(Path_configs() / "quad_ctbr.toml")

    def cli(*args):
        return subprocess.run(
            [sys.executable, "-m", "nmpcgen", *args], cwd=tmp_path, capture_output=True, text=True, timeout=600
        )

    r = cli("collect", "--config", cfg, "--samples", "60", "--heading", "velocity", "-o", "d.npz", "--no-progress")
    assert r.returncode == 0, r.stderr
    p = Dataset.load(tmp_path / "d.npz").provenance
    assert p["targets"]["heading"] == "velocity" and p["labels"]["model"] == "quadrotor_ctbr"
    r = cli(
        "eval", "--config", cfg, "--model", "nominal", "--speed", "4", "--duration", "3", "--heading", "30",
        "--json", "e.json", "--work", "w", "--no-progress",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = json.loads((tmp_path / "e.json").read_text())
    cell = out["cells"][0]
    assert out["meta"]["heading"] == "30" and out["meta"]["model"] == "quadrotor_ctbr"
    assert cell["failures"] == 0 and cell["mean_error_mm"] < 100, cell
    for cmd in ("collect", "eval"):
        r = cli(cmd, "--config", cfg, "--heading", "north", "--no-progress")
        assert r.returncode == 2 and "heading: expected one of yaw0, zero_rate, velocity" in r.stderr, r.stderr


def test_demo_flies_the_ctbr_config(tmp_path, capsys):
    """nmpcgen demo --config configs/quad_ctbr.toml: the CTBR solver in the CTBR plant along the CTBR
    reference (it once flew the rotor-thrust simulator and lost the vehicle: 47 m mean error)."""
    from nmpcgen import cli

    rc = cli.main(
        ["demo", "--config", str(ROOT / "configs" / "quad_ctbr.toml"), "--nominal", "-o", str(tmp_path / "d")]
    )
    out = capsys.readouterr().out
    assert rc == 0, out
    mean_mm = float(out.split("mean Euclidean error ")[1].split(" mm")[0])
    assert mean_mm < 1000.0, out


def test_demo_refuses_a_model_the_lab_cannot_fly(tmp_path, capsys):
    from nmpcgen import cli

    rc = cli.main(
        ["demo", "--config", str(ROOT / "configs" / "double_integrator.toml"), "--nominal", "-o", str(tmp_path / "d")]
    )
    assert rc == 2 and "double_integrator" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def _c10_toml(path):
    """configs/quad_ctbr.toml without the rate state: rate_time_constant = 0, Q of the 10 states."""
    text = (Path_configs() / "quad_ctbr.toml").read_text()
    text = text.replace('name = "quad_ctbr"', 'name = "c10"')
    text = text.replace("rate_time_constant = 0.05", "rate_time_constant = 0.0")
    q13 = load_config(Path_configs() / "quad_ctbr.toml").ocp.Q
    text = re.sub(r"^Q = .*$", f"Q = {list(q13[:10])}", text, flags=re.M)
    path.write_text(text)
    cfg = load_config(path)
    assert (cfg.nx, cfg.ctbr.rate_time_constant) == (10, 0.0)
    return cfg


@pytest.mark.slow  # the 10-state repeat of test_ctbr_collect_train_fly_small's lab pipeline
def test_ctbr_without_rate_state_in_the_lab(tmp_path, capsys):
    """The 10-state CTBR model (no rate state) in collect, train, fly and demo: the plant (its rate
    loop deadbeat) measures and records all 13 states, the solver takes [p, q, v]; a GP trained on
    what collect labels cuts the nominal's error on the 7 m/s circle with drag."""
    from nmpcgen import cli
    from nmpcgen.lab import learn

    cfg = _c10_toml(tmp_path / "c10.toml")
    solver = nmpcgen.load(nmpcgen.build(cfg, out_dir=tmp_path / "nominal"))
    ds = learn.collect(cfg, samples=1500, seed=0, solver=solver, progress=False)
    assert ds.x.shape[1] == 13 and ds.provenance["labels"]["model"] == "quadrotor_ctbr"
    errs = {}
    for name, f in _nominal_and_gp_flights(cfg, solver, ds, tmp_path).items():
        assert f.x.shape == (301, 13) and f.u.shape == (300, 4)
        assert np.all(f.u >= np.array(cfg.ocp.u_min) - 1e-9) and np.all(f.u <= np.array(cfg.ocp.u_max) + 1e-9)
        errs[name] = f.mean_error
    with capsys.disabled():
        print(
            f"\n  10-state CTBR, 7 m/s circle, 6 s: nominal {1e3 * errs['nominal']:.0f} mm, GP-10 {1e3 * errs['gp10']:.0f} mm"
        )
    assert errs["gp10"] < 0.3 * errs["nominal"]
    # a 13-state solver on a 10-state plant: a clear error before the flight
    c13 = nmpcgen.load(nmpcgen.build(load_config(Path_configs() / "quad_ctbr.toml"), out_dir=tmp_path / "c13"))
    ten = tr.CtbrReference(tr.hover((0.0, 0.0, 1.0), 1.0, cfg.airframe), with_rates=False)
    with pytest.raises(ValueError, match=r"plant state: shape \(10,\) does not fit solver 'quad_ctbr' with nx = 13"):
        fly(c13, CtbrSim(cfg.airframe, 0.0, with_rates=False), ten)
    other = type("Other", (), {"nx": 10, "name": "car10", "manifest": {"model": "file:car.py"}})()
    with pytest.raises(ValueError, match=r"shape \(13,\) does not fit solver 'car10' with nx = 10"):
        solver_state(other, np.zeros(13))  # only the CTBR model takes [p, q, v] of a multirotor state
    assert solver_state(solver, np.arange(13.0)).tolist() == list(range(10))
    rc = cli.main(["demo", "--config", str(tmp_path / "c10.toml"), "--nominal", "-o", str(tmp_path / "d")])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert float(out.split("mean Euclidean error ")[1].split(" mm")[0]) < 1000.0, out


@pytest.mark.parametrize("tau", [0.05, 0.0])
def test_ctbr_oracle_with_changed_parameters_and_weights(tmp_path, tau):
    """The CTBR model with run-time mass and f_ext and an affine residual: after set_parameters and
    set_weights (no rebuild), RTI at a fixed x0 converges to IPOPT's optimum of the changed NLP."""
    from nmpcgen.config import ParametersConfig, ResidualConfig

    cfg = _cfg(tau, f"ctbrpar{int(tau * 100)}").replace(
        parameters=ParametersConfig(runtime=("mass", "f_ext")),
        residual=ResidualConfig(inputs=("v_body",), outputs=("a_body",), order=1),
    )
    model, exact = models.affine(3, 3, seed=5)
    s = nmpcgen.load(nmpcgen.build(cfg, models.save(model, tmp_path / "a.pt"), out_dir=tmp_path / cfg.name))
    rng = np.random.default_rng(3)  # (undamped RTI at a fixed x0 cycles for some weights, e.g. seeds 0, 1)
    Q = np.asarray(cfg.ocp.Q) * rng.uniform(0.5, 2.0, cfg.nx)
    R = np.asarray(cfg.ocp.R) * rng.uniform(0.5, 2.0, cfg.nu)
    QN = rng.uniform(0.0, 5.0, cfg.nx)
    params = {"mass": 1.3, "f_ext": np.array([0.5, -0.4, 0.6])}
    s.set_parameters(**params)
    s.set_weights(Q=Q, R=R, Q_terminal=QN)
    x0 = _x(cfg.nx, v=(1.9, 0.0, 0.0), w=(0.2, -0.1, 0.0))
    yref = _reference(cfg, (1.0, 0.0, 1.0))
    s.reset(x0)
    X, U, its = rti_converge(s, x0, yref)
    Xi, Ui, st = solve_ipopt(cfg, x0, yref, residual=exact, params=params, weights=(Q, R, QN))
    dx, du = np.abs(X - Xi).max(), np.abs(U - Ui).max()
    print(
        f"\n  quadrotor_ctbr nx={cfg.nx}, mass 1.3, f_ext, weights changed: RTI {its} its, |dX| {dx:.1e} |dU| {du:.1e}"
    )
    assert st["success"] and dx < 1e-6 and du < 1e-6
    Xn, _, _ = solve_ipopt(cfg, x0, yref, residual=exact)  # the unchanged NLP is another optimum
    assert np.abs(Xn - X).max() > 1e-3
