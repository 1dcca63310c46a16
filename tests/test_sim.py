"""Tests of nmpcgen.lab.sim (the simplified simulator and the numpy nominal model) and of the Plant
protocol it implements."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from nmpcgen.config import Airframe
from nmpcgen.lab.plant import Plant, check_state
from nmpcgen.lab.sim import SimplifiedSim, nominal_dynamics, rk4_step, rotation_matrix

AF = Airframe()
H = 5e-4  # default substep
DT = 0.02  # control period


def make_state(p=(0.0, 0.0, 1.0), q=(1.0, 0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0)):
    x = np.concatenate([p, q, v, w]).astype(float)
    x[3:7] /= np.linalg.norm(x[3:7])
    return x


def random_states(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.concatenate(
        [rng.normal(size=(n, 3)), q, 3.0 * rng.normal(size=(n, 3)), 2.0 * rng.normal(size=(n, 3))], axis=1
    )


def reference_xdot(x, u, af=AF):
    """Independent, matrix-form implementation of docs/design.md, "The nominal models" (scipy's rotation, explicit Lambda,
    np.cross), for one state."""
    q = x[3:7]
    r = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()  # scipy wants x-y-z-w
    wx, wy, wz = x[10:13]
    lam = np.array([[0, -wx, -wy, -wz], [wx, 0, wz, -wy], [wy, -wz, 0, wx], [wz, wy, -wx, 0]])
    thrust = af.max_thrust * u
    tau = np.array([np.dot(thrust, af.rotor_y), -np.dot(thrust, af.rotor_x), np.dot(thrust, af.yaw_coeff)])
    j = np.diag(af.inertia)
    w = x[10:13]
    vdot = r @ np.array([0, 0, thrust.sum() / af.mass]) - np.array([0, 0, af.gravity])
    wdot = np.linalg.solve(j, tau - np.cross(w, j @ w))
    return np.concatenate([x[7:10], 0.5 * lam @ q, vdot, wdot])


def integrate_nominal(x0, inputs, dt, af=AF):
    """Reference solution: solve_ivp (DOP853, tight tolerances) of nominal_dynamics with the
    inputs held piecewise constant for dt each."""
    x = np.array(x0, dtype=float)
    out = []
    for u in inputs:
        sol = solve_ivp(lambda t, y: nominal_dynamics(y, u, af), (0.0, dt), x, method="DOP853", rtol=1e-13, atol=1e-13)
        x = sol.y[:, -1]
        out.append(x)
    return np.array(out)


# --------------------------------------------------------------------------------------------
# nominal model


def test_nominal_dynamics_matches_independent_matrix_form():
    rng = np.random.default_rng(0)
    xs = random_states(rng, 40)
    us = rng.uniform(0.0, 1.0, size=(40, 4))
    batch = nominal_dynamics(xs, us)
    assert batch.shape == (40, 13)
    for x, u, got in zip(xs, us, batch):
        np.testing.assert_allclose(got, reference_xdot(x, u), rtol=0, atol=1e-12)
        np.testing.assert_allclose(nominal_dynamics(x, u), got, rtol=1e-14, atol=1e-14)


def test_nominal_dynamics_other_airframe_and_broadcasting():
    af = Airframe(mass=0.75, inertia=(0.0025, 0.0021, 0.0043), max_thrust=8.5, yaw_coeff=(-0.022, 0.022, -0.022, 0.022))
    rng = np.random.default_rng(1)
    xs = random_states(rng, 5)
    u = np.array([0.3, 0.5, 0.2, 0.9])
    got = nominal_dynamics(xs, u, af)  # one input broadcast over five states
    for x, row in zip(xs, got):
        np.testing.assert_allclose(row, reference_xdot(x, u, af), rtol=0, atol=1e-10)


def test_hover_is_an_equilibrium():
    x = make_state()
    xdot = nominal_dynamics(x, np.full(4, AF.hover_thrust))
    np.testing.assert_allclose(xdot, 0.0, atol=1e-14)
    sim = SimplifiedSim.perfect()
    np.testing.assert_allclose(sim.step(x, np.full(4, AF.hover_thrust), 1.0), x, atol=1e-12)


def test_rotation_matrix_is_body_to_world():
    rng = np.random.default_rng(2)
    q = random_states(rng, 20)[:, 3:7]
    r = rotation_matrix(q)
    expect = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(r, expect, atol=1e-14)


def test_rk4_step_is_fourth_order():
    x0 = make_state(v=(2.0, -1.0, 0.5), w=(1.5, -2.0, 0.8))
    u = np.array([0.3, 0.1, 0.25, 0.2])
    exact = integrate_nominal(x0, [u], 0.2)[-1]
    errs = []
    for n in (5, 10, 20):
        x = x0
        for _ in range(n):
            x = rk4_step(x, u, 0.2 / n)
        errs.append(np.abs(x - exact).max())
    ratios = errs[0] / errs[1], errs[1] / errs[2]
    assert all(12.0 < r < 20.0 for r in ratios), (errs, ratios)


# --------------------------------------------------------------------------------------------
# the perfect simulator equals the nominal model


def test_perfect_sim_equals_nominal_model():
    sim = SimplifiedSim.perfect()
    assert sim.is_perfect
    rng = np.random.default_rng(3)
    x0 = make_state(p=(0.5, -1.0, 2.0), q=(0.9, 0.2, -0.3, 0.25), v=(3.0, -2.0, 1.0), w=(1.0, -0.7, 0.4))
    inputs = rng.uniform(0.05, 0.4, size=(15, 4))
    expect = integrate_nominal(x0, inputs, DT)
    x = sim.reset(x0)
    got = []
    for u in inputs:
        x = sim.step(x, u, DT)
        got.append(x)
    np.testing.assert_allclose(np.array(got), expect, rtol=0, atol=1e-8)


def test_step_over_several_periods_equals_repeated_steps():
    sim = SimplifiedSim.perfect()
    x0 = make_state(v=(1.0, 2.0, 0.0), w=(0.3, 0.2, -0.1))
    u = np.array([0.2, 0.15, 0.12, 0.14])
    once = sim.step(x0, u, 0.1)
    x = x0
    for _ in range(5):
        x = sim.step(x, u, 0.02)
    np.testing.assert_allclose(once, x, atol=1e-13)


# --------------------------------------------------------------------------------------------
# drag


def drag_expected(v_body, mass=AF.mass):
    return (-0.08 * v_body**2 * np.sign(v_body) - np.array([0.3, 0.3, 0.0]) * v_body) / mass


def test_drag_direction_and_magnitude():
    sim = SimplifiedSim(drag=True, force_torque_noise=False, motor_noise=False)
    rot = Rotation.from_euler("ZYX", [40.0, 15.0, -20.0], degrees=True)
    q = rot.as_quat()[[3, 0, 1, 2]]
    r = rot.as_matrix()
    u = np.full(4, 0.2)
    for v_body in ([2.0, 0.0, 0.0], [2.0, -1.0, 0.5], [-3.0, 4.0, -2.5]):
        v_body = np.array(v_body)
        x = make_state(q=q, v=r @ v_body, w=(0.2, -0.1, 0.3))
        a_drag = sim.derivative(x, u) - nominal_dynamics(x, u)
        np.testing.assert_allclose(a_drag[7:10], r @ drag_expected(v_body), atol=1e-13)
        a_body = r.T @ a_drag[7:10]
        assert np.all(a_body * v_body <= 0.0)  # opposes the body velocity, per axis
        np.testing.assert_array_equal(np.delete(a_drag, [7, 8, 9]), 0.0)  # only v' changes
    # known magnitude: v_B = (2, 0, 0) m/s -> 0.08 * 4 + 0.3 * 2 = 0.92 m/s² backwards
    x = make_state(q=q, v=r @ np.array([2.0, 0.0, 0.0]))
    a_body = r.T @ (sim.derivative(x, u) - nominal_dynamics(x, u))[7:10]
    np.testing.assert_allclose(a_body, [-0.92, 0.0, 0.0], atol=1e-13)


def test_drag_enters_the_integration():
    drag = SimplifiedSim(drag=True, force_torque_noise=False, motor_noise=False)
    perfect = SimplifiedSim.perfect()
    rot = Rotation.from_euler("ZYX", [10.0, -25.0, 5.0], degrees=True)
    v_body = np.array([5.0, -3.0, 1.0])
    x = make_state(q=rot.as_quat()[[3, 0, 1, 2]], v=rot.as_matrix() @ v_body)
    u = np.full(4, 0.15)
    dv = drag.step(x, u, H)[7:10] - perfect.step(x, u, H)[7:10]
    expect = rot.as_matrix() @ drag_expected(v_body) * H
    np.testing.assert_allclose(dv, expect, rtol=2e-3)


# --------------------------------------------------------------------------------------------
# noise statistics


def assert_gaussian_stats(samples, mean, std, what):
    """Sample mean and std within 5 standard errors (computed from the sample size)."""
    n = samples.shape[0]
    se_mean = std / math.sqrt(n)
    se_std = std / math.sqrt(2.0 * (n - 1))
    m, s = samples.mean(axis=0), samples.std(axis=0, ddof=1)
    assert np.all(np.abs(m - mean) < 5.0 * se_mean), f"{what}: mean {m} vs {mean} (se {se_mean})"
    assert np.all(np.abs(s - std) < 5.0 * se_std), f"{what}: std {s} vs {std} (se {se_std})"


def test_force_torque_noise_statistics_and_injection():
    sim = SimplifiedSim(drag=False, force_torque_noise=True, motor_noise=False, seed=11)
    # 1) the draws of many control steps
    x = make_state()
    u = np.full(4, AF.hover_thrust)
    forces, torques = [], []
    for _ in range(500):
        sim.step(x, u, DT)
        forces.append(sim.last_disturbances.force)
        torques.append(sim.last_disturbances.torque)
    forces, torques = np.concatenate(forces), np.concatenate(torques)
    assert forces.shape == (500 * 40, 3)
    assert_gaussian_stats(forces, 0.0, 0.005, "force noise [N]")
    assert_gaussian_stats(torques, 0.0, 0.005, "torque noise [N m]")
    corr = np.corrcoef(np.hstack([forces, torques]).T) - np.eye(6)
    assert np.abs(corr).max() < 5.0 / math.sqrt(forces.shape[0])  # axes independent

    # 2) what the state sees: zero thrust, at rest, one substep -> v' = f/m - g, w' = tau/J
    x = make_state()
    seen, drawn = [], []
    for _ in range(2000):
        x1 = sim.step(x, np.zeros(4), H)
        seen.append(np.concatenate([x1[7:10] - x[7:10], x1[10:13] - x[10:13]]))
        drawn.append(np.concatenate([sim.last_disturbances.force[0], sim.last_disturbances.torque[0]]))
    seen = np.array(seen) / H
    f_seen = AF.mass * (seen[:, :3] + [0.0, 0.0, AF.gravity])
    t_seen = np.array(AF.inertia) * seen[:, 3:]
    np.testing.assert_allclose(np.hstack([f_seen, t_seen]), np.array(drawn), atol=1e-9)
    assert_gaussian_stats(f_seen, 0.0, 0.005, "force seen by the state")
    assert_gaussian_stats(t_seen, 0.0, 0.005, "torque seen by the state")


def test_motor_noise_statistics_and_injection():
    sim = SimplifiedSim(drag=False, force_torque_noise=False, motor_noise=True, seed=12)
    u = np.array([0.2, 0.5, 0.8, 0.35])  # no clipping at these levels
    x = make_state()
    errs = []
    for _ in range(500):
        sim.step(x, u, DT)
        errs.append(u - sim.last_disturbances.u_applied)
    errs = np.concatenate(errs)
    mean = 0.1 * (u / 1.3) ** 2
    std = 0.02 * np.sqrt(u)
    n = errs.shape[0]
    m, s = errs.mean(axis=0), errs.std(axis=0, ddof=1)
    assert np.all(np.abs(m - mean) < 5.0 * std / math.sqrt(n)), (m, mean)
    assert np.all(np.abs(s - std) < 5.0 * std / math.sqrt(2.0 * (n - 1))), (s, std)

    # the applied thrusts are what drives the state: recover them from one substep
    alloc = np.array([[1.0] * 4, AF.rotor_y, [-r for r in AF.rotor_x], AF.yaw_coeff])
    for _ in range(50):
        x1 = sim.step(x, u, H)
        collective = AF.mass * ((x1[9] - x[9]) / H + AF.gravity)
        torque = np.array(AF.inertia) * (x1[10:13] - x[10:13]) / H
        thrusts = np.linalg.solve(alloc, np.concatenate([[collective], torque]))
        np.testing.assert_allclose(thrusts / AF.max_thrust, sim.last_disturbances.u_applied[0], atol=1e-8)


def test_motor_noise_is_clipped_and_commands_saturate():
    sim = SimplifiedSim(drag=False, force_torque_noise=False, motor_noise=True, seed=13)
    x = make_state()
    applied = []
    for _ in range(100):
        sim.step(x, np.array([0.0, 1e-4, 1.0, 1.7]), DT)
        applied.append(sim.last_disturbances.u_applied)
    applied = np.concatenate(applied)
    assert applied.min() >= 0.0 and applied.max() <= 1.0
    np.testing.assert_array_equal(applied[:, 0], 0.0)  # u = 0: zero mean and zero std
    assert 0.3 < np.mean(applied[:, 1] == 0.0) < 0.7  # half the draws push it below 0
    # a command above 1 saturates to 1 before the noise: same statistics as u = 1
    assert abs(applied[:, 3].mean() - applied[:, 2].mean()) < 5 * 0.02 * math.sqrt(2 / 4000)


def test_disturbance_switches_are_independent():
    x = make_state(v=(4.0, -2.0, 1.0), w=(0.5, 0.1, -0.2))
    u = np.full(4, 0.2)
    perfect = SimplifiedSim.perfect().step(x, u, DT)
    results = {}
    for name in ("drag", "force_torque_noise", "motor_noise"):
        flags = dict(drag=False, force_torque_noise=False, motor_noise=False)
        flags[name] = True
        a = SimplifiedSim(seed=1, **flags).step(x, u, DT)
        b = SimplifiedSim(seed=2, **flags).step(x, u, DT)
        assert np.abs(a - perfect).max() > 1e-9, name  # the switch does something
        results[name] = (a, b)
    np.testing.assert_array_equal(*results["drag"])  # drag is deterministic
    assert np.abs(np.subtract(*results["force_torque_noise"])).max() > 1e-9
    assert np.abs(np.subtract(*results["motor_noise"])).max() > 1e-9
    sim = SimplifiedSim(seed=1)
    sim.drag = sim.force_torque_noise = sim.motor_noise = False  # switchable at run time
    assert sim.is_perfect
    np.testing.assert_allclose(sim.step(x, u, DT), perfect, atol=0)


# --------------------------------------------------------------------------------------------
# quaternion, seeding, protocol


def test_quaternion_stays_unit():
    sim = SimplifiedSim(seed=5)
    x = sim.reset(make_state(q=(0.7, 0.1, 0.6, -0.2), v=(6.0, 0.0, -1.0), w=(4.0, -6.0, 8.0)))
    u = np.array([0.9, 0.05, 0.7, 0.3])  # strong torques: fast tumbling
    for _ in range(100):
        x = sim.step(x, u, DT)
        assert abs(np.linalg.norm(x[3:7]) - 1.0) < 1e-13
    # with a coarse substep and a fast spin, plain RK4 visibly drifts off the unit sphere; the
    # simulator's renormalisation after every substep removes the drift
    coarse = SimplifiedSim.perfect(substep=0.01)
    x = y = make_state(w=(20.0, -15.0, 10.0))
    u = np.full(4, AF.hover_thrust)
    for _ in range(50):
        x = coarse.step(x, u, 0.01)
        y = rk4_step(y, u, 0.01)
        assert abs(np.linalg.norm(x[3:7]) - 1.0) < 1e-14
    assert abs(np.linalg.norm(y[3:7]) - 1.0) > 1e-6


def test_seeding_is_reproducible():
    def run(sim):
        x = make_state(v=(3.0, 0.0, 0.0))
        out = []
        for k in range(20):
            x = sim.step(x, np.full(4, 0.12 + 0.005 * (k % 3)), DT)
            out.append(x)
        return np.array(out)

    a, b, c = run(SimplifiedSim(seed=42)), run(SimplifiedSim(seed=42)), run(SimplifiedSim(seed=43))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-6
    sim = SimplifiedSim(seed=0)
    run(sim)
    sim.seed(42)
    np.testing.assert_array_equal(run(sim), a)


def test_sim_is_a_plant_and_reset_normalises():
    sim = SimplifiedSim()
    assert isinstance(sim, Plant)
    assert isinstance(sim.rng, np.random.Generator)
    x0 = make_state()
    x0[3:7] = [1.0004, 0.0, 0.0, 0.0]  # slightly off unit: normalised
    x = sim.reset(x0)
    assert x is not x0 and np.linalg.norm(x[3:7]) == pytest.approx(1.0, abs=1e-15)


# --------------------------------------------------------------------------------------------
# validation


@pytest.mark.parametrize(
    "x, match",
    [
        (np.zeros(12), r"x: expected shape \(13,\).*got shape \(12,\)"),
        (np.zeros((1, 13)), r"x: expected shape \(13,\).*got shape \(1, 13\)"),
        ("abc", r"x: expected"),
        (np.r_[0, 0, 1, 1, 0, 0, 0, np.nan, 0, 0, 0, 0, 0], r"x: expected finite values, got nan at index 7"),
        (np.r_[0, 0, 1, 0.5, 0, 0, 0, 0, 0, 0, 0, 0, 0], r"x: quaternion part .* norm 0.5.*unit quaternion"),
    ],
)
def test_step_rejects_bad_states(x, match):
    with pytest.raises(ValueError, match=match):
        SimplifiedSim().step(x, np.zeros(4), DT)


@pytest.mark.parametrize(
    "u, match",
    [
        (np.zeros(3), r"u: expected shape \(4,\).*got shape \(3,\)"),
        (np.array([0.1, np.inf, 0.1, 0.1]), r"u: expected finite values, got inf at index 1"),
        (None, r"u: expected"),
    ],
)
def test_step_rejects_bad_inputs(u, match):
    with pytest.raises(ValueError, match=match):
        SimplifiedSim().step(make_state(), u, DT)


@pytest.mark.parametrize("dt", [0.0203, 0.00025, 1e-3 + 1e-11])
def test_step_rejects_dt_off_the_substep_grid(dt):
    with pytest.raises(
        ValueError,
        match=rf"dt: {dt!r} s is not a whole multiple of the simulator "
        rf"substep 0.0005 s",
    ):
        SimplifiedSim().step(make_state(), np.zeros(4), dt)


def test_step_accepts_dt_within_tolerance():
    sim = SimplifiedSim.perfect()
    x = make_state()
    np.testing.assert_allclose(sim.step(x, np.zeros(4), 0.02 * (1 + 1e-12)), sim.step(x, np.zeros(4), 0.02), atol=0)


@pytest.mark.parametrize("dt", [0.0, -0.02, float("nan"), "0.02", True])
def test_step_rejects_non_positive_dt(dt):
    with pytest.raises(ValueError, match="dt: expected a positive"):
        SimplifiedSim().step(make_state(), np.zeros(4), dt)


def test_other_bad_arguments():
    with pytest.raises(ValueError, match=r"x: expected shape \(\.\.\., 13\).*got shape \(4,\)"):
        nominal_dynamics(np.zeros(4), np.zeros(4))
    with pytest.raises(ValueError, match=r"u: expected finite values"):
        nominal_dynamics(make_state(), [0.1, 0.1, float("nan"), 0.1])
    with pytest.raises(ValueError, match=r"x and u: batch shapes \(3,\) and \(2,\) do not"):
        nominal_dynamics(np.tile(make_state(), (3, 1)), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="dt: expected a positive finite number"):
        rk4_step(make_state(), np.zeros(4), -1.0)
    with pytest.raises(ValueError, match="substep: expected a positive"):
        SimplifiedSim(substep=0.0)
    with pytest.raises(ValueError, match="drag: expected True or False, got str 'yes'"):
        SimplifiedSim(drag="yes")
    with pytest.raises(ValueError, match="drag_linear: expected a non-negative number or 3"):
        SimplifiedSim(drag_linear=(0.3, 0.3))
    with pytest.raises(ValueError, match="airframe: expected an nmpcgen.config.Airframe"):
        SimplifiedSim(airframe={"mass": 1.0})
    with pytest.raises(ValueError, match=r"x0: expected shape \(13,\)"):
        SimplifiedSim().reset(np.zeros(3))
    assert check_state(make_state(), "x").shape == (13,)


def test_configurable_substep():
    fine = SimplifiedSim.perfect(substep=1e-4)
    with pytest.raises(ValueError, match="substep 0.0001 s"):
        fine.step(make_state(), np.zeros(4), 0.00015)
    x0 = make_state(v=(1.0, 0.0, 0.0), w=(1.0, 2.0, -1.0))
    u = np.array([0.3, 0.1, 0.2, 0.15])
    assert fine.step(x0, u, DT) == pytest.approx(integrate_nominal(x0, [u], DT)[-1], abs=1e-10)
