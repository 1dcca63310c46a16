"""The public model interface (nmpcgen.vehicle): the built-in models are written with it, and a
description that breaks it is a ModelError naming the part, the value and what is allowed."""

import dataclasses

import casadi as ca
import numpy as np
import pytest

from nmpcgen import vehicle
from nmpcgen.lab import sim
from nmpcgen.config import MODELS, Airframe, Config, ModelSpec
from nmpcgen.errors import ModelError


def test_builtin_models_are_described_through_the_interface():
    for m in (vehicle.quadrotor(Airframe()), vehicle.double_integrator()):
        m.check()
        m.check_expressions()
        spec = ModelSpec.of(m)
        assert spec == MODELS[m.name]
        assert Config(name="c", model=m.name).spec == spec
    q = vehicle.quadrotor(Airframe())
    assert (q.nx, q.nu, q.quat_index, q.rate_index, q.p_index, q.v_index) == (13, 4, 3, 10, 0, 7)
    assert vehicle.double_integrator().rate_index is None


def test_quadrotor_interface_matches_the_numpy_model():
    """The CasADi dynamics of the interface and the simulator's numpy model agree at random points."""
    af = Airframe()
    m = vehicle.quadrotor(af)
    x, u = ca.SX.sym("x", 13), ca.SX.sym("u", 4)
    f = ca.Function("f", [x, u], [m.dynamics(x, u, m.parameter_values())])
    rng = np.random.default_rng(1)
    for _ in range(5):
        xs = rng.normal(size=13)
        xs[3:7] /= np.linalg.norm(xs[3:7])
        us = rng.uniform(0, 1, 4)
        assert np.allclose(np.asarray(f(xs, us)).ravel(), sim.nominal_dynamics(xs, us, af), atol=1e-12)


def test_output_blocks_follow_their_frame():
    m = vehicle.quadrotor(Airframe())
    x, y = ca.SX.sym("x", 13), ca.SX.sym("y", 6)
    xd = ca.SX.zeros(13)
    out = ca.Function("o", [x, y], [m.apply_output(xd, x, y, ("a_body", "alpha_body"))])
    xs = np.zeros(13)
    xs[3:7] = [np.cos(0.3), 0, 0, np.sin(0.3)]  # yaw 0.6 rad
    ys = np.arange(1.0, 7.0)
    got = np.asarray(out(xs, ys)).ravel()
    c, s = np.cos(0.6), np.sin(0.6)
    assert np.allclose(got[7:10], [c * 1 - s * 2, s * 1 + c * 2, 3])
    assert np.allclose(got[10:13], [4, 5, 6]) and np.allclose(got[:7], 0)


def _dint(**changes):
    return dataclasses.replace(vehicle.double_integrator(), **changes)


@pytest.mark.parametrize(
    "changes,needle",
    [
        (dict(states=()), "states: expected a non-empty list"),
        (dict(states=(("p", 3), ("p", 3))), "states[1]: block name 'p' repeats"),
        (dict(inputs=(("a", 0),)), "inputs[0]: expected a (name, size >= 1) pair"),
        (dict(Q=(1.0,) * 5), "Q: expected a list of 6 numbers"),
        (dict(u_max=(1.0, float("nan"), 1.0)), "u_max[1]: expected a finite number"),
        (dict(quaternion="p"), "quaternion: expected the name of a state block of size 4"),
        (dict(outputs={"a": vehicle.Output(3, "speed")}), "outputs.a.state: expected a state block of size 3"),
        (dict(outputs={"a": vehicle.Output(3, "v", "sideways")}), "outputs.a.frame: expected one of"),
        (dict(outputs={"a": vehicle.Output(3, "v", "body")}), "frame 'body' needs the model's rotation"),
        (dict(residual=(("speed",), ("a_world",))), "unknown block 'speed'"),
        (dict(parameters={"mass": "heavy"}), "parameters.mass: expected a finite number"),
        (dict(dynamics=None), "dynamics: expected a function"),
    ],
)
def test_bad_model_descriptions_name_the_part(changes, needle):
    with pytest.raises(ModelError) as err:
        _dint(**changes).check("model (test)")
    assert needle in str(err.value) and str(err.value).startswith("model (test): "), str(err.value)


@pytest.mark.parametrize(
    "dyn,needle",
    [
        (lambda x, u, p: x[0:3], "expected a CasADi column of 6 (nx), got (3, 1)"),
        (lambda x, u, p: ca.vertcat(x[3:6], u / x[0:3]), "dynamics at rest (x_rest, u_rest): x'[3] is nan"),
        (lambda x, u, p: p["missing"], "dynamics(x, u, p) raised KeyError"),
    ],
)
def test_bad_dynamics_are_model_errors(dyn, needle):
    with pytest.raises(ModelError) as err:
        _dint(dynamics=dyn).check_expressions()
    assert needle in str(err.value), str(err.value)
    assert ModelError.exit_code == 3


def test_configs_pickle_for_worker_processes():
    """A Config carries its model's functions (lambdas); it still pickles (evaluate trains in
    worker processes) and comes back equal, with its model rebuilt."""
    import pickle
    from pathlib import Path
    from nmpcgen.config import load_config

    root = Path(__file__).resolve().parents[1]
    for cfg in (
        Config(),
        Config(name="d", model="double_integrator"),
        load_config(root / "configs" / "hexa.toml"),
        load_config(root / "configs" / "quad_ctbr.toml"),
        load_config(root / "examples" / "car" / "car.toml"),
    ):
        back = pickle.loads(pickle.dumps(cfg))
        assert back == cfg and back.spec == cfg.spec and back.residual.n_in == cfg.residual.n_in
