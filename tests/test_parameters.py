"""Run-time parameters, weights and bounds: symbols in the generated C, set without a rebuild."""

import subprocess

import numpy as np
import pytest

import nmpcgen
from nmpcgen.config import Config, OcpConfig, ParametersConfig, ResidualConfig, from_dict
from nmpcgen.errors import ConfigError, InputError
from nmpcgen.ocp import solve_ipopt

import models
from conftest import constant_reference, hover_state
from helpers import rti_converge

G = 9.81


@pytest.fixture(scope="module")
def massquad(gen_dir):
    cfg = Config(name="massquad", parameters=ParametersConfig(runtime=("mass", "f_ext")))
    return cfg, nmpcgen.load(nmpcgen.build(cfg, out_dir=gen_dir / "massquad"))


def _hover_reference(cfg, u):
    y = constant_reference(cfg, (0.0, 0.0, 1.0))
    y[:, 13:] = u
    return y


def test_heavier_vehicle_hovers_at_its_own_thrust_without_rebuilding(massquad):
    cfg, s = massquad
    x0 = hover_state(p=(0.0, 0.0, 1.0))
    for mass in (1.0, 1.3):
        s.set_parameters(mass=mass)
        hover = mass * G / (4 * 20.0)
        s.reset(x0)
        X, U, _ = rti_converge(s, x0, _hover_reference(cfg, hover))
        assert np.abs(U - hover).max() < 1e-9, (mass, np.abs(U - hover).max())
        assert np.abs(X - x0).max() < 1e-9
    assert np.allclose(s.get_parameters()["mass"], 1.3)
    man = s.manifest["parameters"]
    assert man["npar"] == 4 and [r["name"] for r in man["runtime"]] == ["mass", "f_ext"]
    assert man["runtime"][0]["nominal"] == [1.0] and man["runtime"][1]["offset"] == 1


def test_external_force_reaches_the_dynamics(massquad):
    """A world-frame push of 2 N along +x: the plan drifts with it (v_x after one node about
    2 N / 1 kg * 0.1 s, less what the tilting thrust takes back) and leans against it; without the
    push the hover plan stays exactly put."""
    cfg, s = massquad
    x0 = hover_state(p=(0.0, 0.0, 1.0))
    s.set_parameters(mass=1.0, f_ext=(2.0, 0.0, 0.0))
    s.reset(x0)
    X, U, _ = rti_converge(s, x0, _hover_reference(cfg, G / 80.0))
    s.set_parameters(f_ext=np.zeros(3))
    assert 0.1 < X[1, 7] < 0.2, X[1, 7]
    # pitch towards -x: rotors 1 and 4 (x > 0) ... the quaternion's y part turns negative
    assert X[-1, 5] < -1e-3, X[-1, 3:7]
    s.reset(x0)
    X0, _, _ = rti_converge(s, x0, _hover_reference(cfg, G / 80.0))
    assert np.abs(X0[:, 7:10]).max() < 1e-9


def test_stage_parameters(massquad):
    cfg, s = massquad
    s.set_parameters(mass=1.0)
    s.set_parameters(stage=3, mass=2.0)
    m = s.get_parameters()["mass"][:, 0]
    assert m[3] == 2.0 and np.all(np.delete(m, 3) == 1.0)
    s.set_parameters(mass=np.linspace(1.0, 1.9, cfg.ocp.N))  # one value per node
    assert np.allclose(s.get_parameters()["mass"][:, 0], np.linspace(1.0, 1.9, cfg.ocp.N))
    s.set_parameters(mass=1.0)


@pytest.mark.parametrize(
    "kw,needle",
    [
        (dict(masss=1.2), "unknown run-time parameter 'masss'; this solver has ['f_ext', 'mass']"),
        (dict(mass=(1.0, 2.0)), "mass: expected shape"),
        (dict(f_ext=(1.0, 2.0)), "f_ext: expected shape (3,)"),
        (dict(mass=float("nan")), "mass: expected finite values"),
        (dict(mass=0.0), "mass: expected values > 0 (a positive model parameter), got 0.0"),
        (dict(mass=np.array([1.0] * 9 + [-1.3])), "mass: expected values > 0"),
        (dict(f_ext=(0.0, np.inf, 0.0)), "f_ext: expected finite values"),
        (dict(stage=10, mass=1.0), "stage: expected a node index 0 <= stage < 10"),
    ],
)
def test_bad_parameters_change_nothing(massquad, kw, needle):
    cfg, s = massquad
    s.set_parameters(mass=1.0, f_ext=np.zeros(3))
    before = s.get_parameters()
    with pytest.raises(InputError) as err:
        s.set_parameters(**{"mass": 1.7, **kw} if "masss" in kw else kw)
    assert needle in str(err.value), str(err.value)
    assert InputError.exit_code == 2
    after = s.get_parameters()
    assert all(np.array_equal(before[k], after[k]) for k in before)


@pytest.mark.parametrize(
    "call,needle",
    [
        (lambda s: s.set_weights(Q=np.ones(12)), "Q: expected shape (13,)"),
        (lambda s: s.set_weights(R=np.zeros(4)), "R: expected values > 0"),
        (lambda s: s.set_weights(Q_terminal=np.full(13, np.nan)), "Q_terminal: expected finite values"),
        (lambda s: s.set_bounds(u_min=np.full(4, 0.5), u_max=np.full(4, 0.4)), "u_max[0]: value 0.4 must be greater"),
        (lambda s: s.set_bounds(u_max=np.full(4, -1.0)), "must be greater than u_min[0] = 0.0"),
    ],
)
def test_bad_weights_and_bounds(massquad, call, needle):
    _, s = massquad
    before = s.weights()
    with pytest.raises(InputError) as err:
        call(s)
    assert needle in str(err.value), str(err.value)
    after = s.weights()
    assert all(np.array_equal(before[k], after[k]) for k in before)


@pytest.mark.parametrize(
    "data,field,needle",
    [
        ({"parameters": {"runtime": ["mass", "mass"]}}, "parameters.runtime[1]", "duplicate parameter name 'mass'"),
        (
            {"parameters": {"runtime": ["masss"]}},
            "parameters.runtime[0]",
            "unknown parameter 'masss' of model 'quadrotor'",
        ),
        ({"parameters": {"runtime": "mass"}}, "parameters.runtime", "expected a list of parameter names"),
        ({"parameters": {"runtime": [3]}}, "parameters.runtime[0]", "expected a parameter name"),
        ({"parameters": {"runtime": ["mass"], "values": {}}}, "parameters.values", "unknown key"),
        (
            {"model": "double_integrator", "parameters": {"runtime": ["mass"]}},
            "parameters.runtime[0]",
            "of model 'double_integrator'; expected one of []",
        ),
    ],
)
def test_bad_parameter_configs(data, field, needle):
    with pytest.raises(ConfigError) as err:
        from_dict({"name": "bad", **data})
    assert str(err.value).startswith(field) and needle in str(err.value), str(err.value)


def test_config_without_parameters_hashes_as_before():
    assert "parameters" not in Config().to_dict()
    assert list(Config(parameters=ParametersConfig(runtime=("mass",))).to_dict()["parameters"]["runtime"]) == ["mass"]


def test_c_set_parameters_refuses_nan_and_nonpositive_values(massquad):
    """The C twin of set_parameters checks what the Python one does: a NaN is NONFINITE_INPUT, a mass
    <= 0 BAD_ARGUMENT (the model lists mass as positive), for all nodes and for one; either leaves the
    parameters as they were.  f_ext may be negative."""
    _, s = massquad
    s.set_parameters(mass=1.0, f_ext=np.zeros(3))
    lib, ffi = s.lib, s.ffi
    st = s.statuses
    inv = {v: k for k, v in st.items()}

    def par(*v):
        return ffi.new("double[]", list(v))

    def params():
        out = ffi.new("double[]", s.N * s.npar)
        assert lib.massquad_nmpc_get_parameters(s._s, out) == inv["OK"]
        return list(out)

    before = params()
    assert st[lib.massquad_nmpc_set_parameters(s._s, par(float("nan"), 0, 0, 0))] == "NONFINITE_INPUT"
    assert st[lib.massquad_nmpc_set_parameters(s._s, par(-1.3, 0, 0, 0))] == "BAD_ARGUMENT"
    assert st[lib.massquad_nmpc_set_parameters(s._s, par(0.0, 0, 0, 0))] == "BAD_ARGUMENT"
    assert st[lib.massquad_nmpc_set_stage_parameters(s._s, 3, par(-1.0, 0, 0, 0))] == "BAD_ARGUMENT"
    assert st[lib.massquad_nmpc_set_stage_parameters(s._s, 3, par(1.0, 0, float("inf"), 0))] == "NONFINITE_INPUT"
    assert params() == before
    assert st[lib.massquad_nmpc_set_parameters(s._s, par(1.3, -2.0, 0, 0))] == "OK"
    assert params()[: s.npar] == [1.3, -2.0, 0.0, 0.0]
    s.set_parameters(mass=1.0, f_ext=np.zeros(3))
    assert s.positive_parameters == ("mass",) and s.manifest["parameters"]["runtime"][1]["positive"] is False


def test_c_example_with_parameters_builds_strict(massquad):
    _, s = massquad
    r = subprocess.run(["make", "-s", "-C", str(s.dir), "example"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([str(s.dir / "main_massquad")], capture_output=True, text=True)
    assert r.returncode == 0 and "position" in r.stdout, r.stdout + r.stderr
    h = (s.dir / "massquad_nmpc.h").read_text()
    assert "#define MASSQUAD_NPAR 4" in h and "massquad_nmpc_set_parameters" in h and "massquad_nmpc_set_weights" in h


# ---------------------------------------------------------------------------------------------
# the oracle with changed parameters, weights and bounds
def _weights(cfg, rng):
    return (
        np.asarray(cfg.ocp.Q) * rng.uniform(0.5, 2.0, cfg.nx),
        np.asarray(cfg.ocp.R) * rng.uniform(0.5, 2.0, cfg.nu),
        rng.uniform(0.0, 5.0, cfg.nx),
    )


def test_oracle_with_changed_parameters_weights_and_bounds(tmp_path):
    res = ResidualConfig(inputs=("v_body",), outputs=("a_body",), order=1)
    cfg = Config(name="oraclepar", residual=res, parameters=ParametersConfig(runtime=("mass", "f_ext", "inertia")))
    model, exact = models.affine(3, 3, seed=3)
    s = nmpcgen.load(nmpcgen.build(cfg, models.save(model, tmp_path / "a.pt"), out_dir=tmp_path / "oraclepar"))
    rng = np.random.default_rng(2)
    Q, R, QN = _weights(cfg, rng)
    params = {"mass": 1.25, "f_ext": np.array([0.4, -0.3, 0.5]), "inertia": np.array([0.04, 0.035, 0.07])}
    s.set_parameters(**params)
    s.set_weights(Q=Q, R=R, Q_terminal=QN)
    s.set_bounds(u_max=np.full(4, 0.45))
    x0 = hover_state(v=(1.9, 0.0, 0.0))
    yref = constant_reference(cfg, (1.0, 0.0, 1.0))
    s.reset(x0)
    X, U, its = rti_converge(s, x0, yref)
    Xi, Ui, st = solve_ipopt(
        cfg, x0, yref, residual=exact, params=params, weights=(Q, R, QN), bounds=(None, np.full(4, 0.45))
    )
    assert st["success"], st["return_status"]
    dx, du = np.abs(X - Xi).max(), np.abs(U - Ui).max()
    print(f"\n  quadrotor, changed mass/f_ext/inertia/weights/u_max: RTI {its} its, |dX| {dx:.1e} |dU| {du:.1e}")
    assert dx < 1e-6 and du < 1e-6
    assert np.isclose(U.max(), 0.45), "the changed bound should be active here"
    # and the nominal NLP is a different optimum: the parameters did reach the C
    Xn, _, _ = solve_ipopt(cfg, x0, yref, residual=exact)
    assert np.abs(Xn - X).max() > 1e-3


def test_oracle_double_integrator_changed_weights_and_bounds(tmp_path):
    cfg = Config(name="diw", model="double_integrator", ocp=OcpConfig(N=8))
    s = nmpcgen.load(nmpcgen.build(cfg, out_dir=tmp_path / "diw"))
    rng = np.random.default_rng(4)
    Q, R, QN = _weights(cfg, rng)
    s.set_weights(Q=Q, R=R, Q_terminal=QN)
    s.set_bounds(u_min=np.full(3, -3.0), u_max=np.full(3, 2.5))
    x0 = np.array([0.0, 0.0, 0.0, 1.0, -1.0, 0.0])
    yref = np.zeros((cfg.ocp.N + 1, 9))
    yref[:, 0:3] = (2.0, 1.0, -1.0)
    s.reset(x0)
    X, U, its = rti_converge(s, x0, yref)
    Xi, Ui, st = solve_ipopt(cfg, x0, yref, weights=(Q, R, QN), bounds=(np.full(3, -3.0), np.full(3, 2.5)))
    dx, du = np.abs(X - Xi).max(), np.abs(U - Ui).max()
    print(f"\n  double integrator, changed weights/bounds: RTI {its} its, |dX| {dx:.1e} |dU| {du:.1e}")
    assert st["success"] and dx < 1e-6 and du < 1e-6
    assert np.isclose(U.max(), 2.5) or np.isclose(U.min(), -3.0)
