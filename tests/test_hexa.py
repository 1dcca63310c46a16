"""Any rotor count: the shipped hexacopter builds, meets the oracle and flies hover and a circle."""

import numpy as np
import pytest

import nmpcgen
from nmpcgen.lab import trajectories as tr
from nmpcgen.config import Airframe, from_dict, load_config
from nmpcgen.errors import ConfigError
from nmpcgen.lab.experiment import fly
from nmpcgen.ocp import solve_ipopt
from nmpcgen.lab.sim import SimplifiedSim, nominal_dynamics

import models
from conftest import hover_state


@pytest.fixture(scope="module")
def hexa(configs_dir, gen_dir):
    cfg = load_config(configs_dir / "hexa.toml")
    return cfg, nmpcgen.load(nmpcgen.build(cfg, out_dir=gen_dir / "hexa"))


def _reference(cfg, p):
    y = np.zeros((cfg.ocp.N + 1, cfg.nx + cfg.nu))
    y[:, 0:3] = p
    y[:, 3] = 1.0
    y[:, cfg.nx :] = cfg.airframe.hover_thrust
    return y


def test_sizes_follow_the_rotor_count(hexa):
    cfg, s = hexa
    assert (cfg.nu, s.nu, s.ny) == (6, 6, 19)
    assert np.isclose(cfg.airframe.hover_thrust, 1.5 * 9.81 / 72.0)
    assert cfg.u_rest == (cfg.airframe.hover_thrust,) * 6
    x = hover_state()
    assert np.allclose(nominal_dynamics(x, np.full(6, cfg.airframe.hover_thrust), cfg.airframe), 0.0, atol=1e-12)


@pytest.mark.parametrize("affine", [False, True])
def test_hexa_oracle(hexa, tmp_path, affine):
    cfg, s = hexa
    exact = None
    if affine:
        model, exact = models.affine(3, 3, seed=5)
        s = nmpcgen.load(nmpcgen.build(cfg, models.save(model, tmp_path / "a.pt"), out_dir=tmp_path / "hexa_aff"))
    x0 = hover_state(v=(1.5, -0.5, 0.0), w=(0.3, 0.0, -0.2))
    yref = _reference(cfg, (1.0, 0.5, 1.0))
    s.reset(x0)
    # Solver.solve: with the shipped [robust] safeguards undamped RTI at a fixed x0 may cycle here
    s.set_reference(yref)
    s.solve(x0, max_iter=3000, tol=1e-10)
    X, U = s.iterate()
    its = s.info()["sqp_iterations"]
    Xi, Ui, st = solve_ipopt(cfg, x0, yref, residual=exact)
    dx, du = np.abs(X - Xi).max(), np.abs(U - Ui).max()
    print(f"\n  hexacopter{' + affine residual' if affine else ''}: solve {its} its, |dX| {dx:.1e} |dU| {du:.1e}")
    assert st["success"] and dx < 1e-6 and du < 1e-6


def test_hexa_closed_loop_hover_and_circle(hexa):
    cfg, s = hexa
    plant = SimplifiedSim.perfect(cfg.airframe)
    traj = tr.hover((0.0, 0.0, 1.0), 3.0, cfg.airframe)
    x0 = traj.sample(0.0)[0].copy()
    x0[0:3] += (0.3, -0.2, -0.3)
    f = fly(s, plant, traj, x0=x0)
    assert f.failures == 0 and f.position_error[-1] < 0.01, f.position_error[-1]
    plant = SimplifiedSim(cfg.airframe, seed=3)  # drag and noise
    f = fly(s, plant, tr.circle(v_avg=2.0, airframe=cfg.airframe), duration=6.0)
    print(f"\n  hexacopter circle v_avg 2 m/s, 6 s, nominal in the simplified sim: {f.summary()}")
    assert f.failures == 0 and f.u.shape[1] == 6
    assert f.position_error.max() < 0.5 and f.mean_error < 0.2


@pytest.mark.parametrize(
    "airframe,field,needle",
    [
        ({"rotor_x": [0.1, -0.1, 0.1]}, "airframe.rotor_x", "at least 4 numbers"),
        ({"rotor_x": [0.1] * 6}, "airframe.rotor_y", "expected 6 numbers (one per rotor, as airframe.rotor_x), got 4"),
        (
            {"rotor_x": [0.1] * 6, "rotor_y": [0.1] * 6, "yaw_coeff": [0.01] * 5},
            "airframe.yaw_coeff",
            "expected 6 numbers",
        ),
    ],
)
def test_bad_rotor_lists(airframe, field, needle):
    with pytest.raises(ConfigError) as err:
        from_dict({"name": "bad", "airframe": airframe})
    assert str(err.value).startswith(field) and needle in str(err.value), str(err.value)


def test_rotor_count_sizes_the_ocp_vectors():
    af = {
        "rotor_x": [0.1, -0.1, -0.1, 0.1, 0.0],
        "rotor_y": [-0.1, -0.1, 0.1, 0.1, 0.0],
        "yaw_coeff": [0.01, -0.01, 0.01, -0.01, 0.0],
    }
    with pytest.raises(ConfigError, match=r"ocp\.R: expected a list of 5 numbers, got 4"):
        from_dict({"name": "bad", "airframe": af, "ocp": {"R": [0.1] * 4}})
    assert from_dict({"name": "penta", "airframe": af}).nu == 5
    assert Airframe(**af).n_rotors == 5
