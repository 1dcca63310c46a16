"""Tests of nmpcgen.lab.trajectories: the speed profile, the flatness references (checked against the
nominal model of nmpcgen.lab.sim), the v_avg constructor, hover and random waypoints."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from nmpcgen.config import Airframe
from nmpcgen.lab.sim import nominal_dynamics
from nmpcgen.lab.trajectories import (
    HEADINGS,
    AngleProfile,
    Circle,
    Hover,
    Lemniscate,
    RandomWaypoints,
    circle,
    flat_reference,
    hover,
    lemniscate,
    random_waypoints,
)

AF = Airframe()
SPEEDS = (2.0, 4.5, 7.0, 9.5, 12.0)  # the paper's v_avg values [m/s]
SHAPES = {"circle": Circle, "lemniscate": Lemniscate}


@functools.lru_cache(maxsize=None)
def by_v_avg(shape: str, v_avg: float, heading: str = "yaw0"):
    if heading != "yaw0":  # same v_max, other heading
        return SHAPES[shape](by_v_avg(shape, v_avg).v_max, heading=heading)
    return SHAPES[shape].from_v_avg(v_avg)


def rk4_follow(traj, t_start: float, span: float = 0.1, h: float = 1e-3) -> np.ndarray:
    """Integrate nominal_dynamics from the reference state at t_start with the (time-varying)
    reference inputs, sampled at every RK4 stage time; return the state at t_start + span."""
    n = int(round(span / h))
    _, u = traj.sample_grid(t_start, 0.5 * h, 2 * n + 1)  # inputs at every half step
    x, _ = traj.sample(t_start)
    for k in range(n):
        u0, u1, u2 = u[2 * k], u[2 * k + 1], u[2 * k + 2]
        k1 = nominal_dynamics(x, u0)
        k2 = nominal_dynamics(x + 0.5 * h * k1, u1)
        k3 = nominal_dynamics(x + 0.5 * h * k2, u1)
        k4 = nominal_dynamics(x + h * k3, u2)
        x = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def all_trajectories(heading):
    return [
        Circle(12.0, heading=heading),
        Lemniscate(12.0, heading=heading),
        RandomWaypoints(4, seed=7, heading=heading),
        Hover((1.0, -2.0, 3.0), 2.0),
    ]


# --------------------------------------------------------------------------------------------
# speed profile


def test_angle_profile_phases_and_derivatives():
    prof = AngleProfile(alpha=0.6, coast=1.5)
    assert prof.duration == pytest.approx(2 + 1.5 + 4 + 1.5 + 2)
    t = np.linspace(-0.5, prof.duration + 0.5, 20001)
    th = prof.derivatives(t)
    # each derivative is the time derivative of the one before (central differences, away from
    # the phase boundaries, where the fourth derivative jumps)
    dt = t[1] - t[0]
    bounds = np.array([0.0, 2.0, 3.5, 7.5, 9.0, 11.0])
    away = np.abs(t[1:-1, None] - bounds[None, :]).min(axis=1) > 2 * dt
    for k in range(4):
        fd = (th[k, 2:] - th[k, :-2]) / (2 * dt)
        assert np.abs(fd - th[k + 1, 1:-1])[away].max() < 1e-6, k
    # theta and its first three derivatives are continuous across the boundaries
    eps = 1e-9
    jump = prof.derivatives(bounds + eps) - prof.derivatives(bounds - eps)
    assert np.abs(jump[:4]).max() < 1e-7
    assert np.abs(jump[4, 1:-1]).min() > 0.1  # the snap does jump (as in the paper)
    # at rest before and after, never going backwards, accelerating at alpha in the coast phase
    assert np.all(th[1:, t < 0] == 0) and np.all(th[1:, t > prof.duration] == 0)
    assert abs(prof.derivatives(prof.duration)[1, 0]) < 1e-12
    assert th[1].min() >= -1e-12
    np.testing.assert_allclose(prof.derivatives([2.5, 3.4])[2], 0.6)
    np.testing.assert_allclose(prof.derivatives([7.6, 8.9])[2], -0.6)
    assert th[1].max() == pytest.approx(prof.omega_max, rel=1e-6)
    # the paper's shape: sin² ramp, cosine transition
    assert prof.derivatives(1.0)[2, 0] == pytest.approx(0.6 * math.sin(math.pi / 4) ** 2)
    assert prof.derivatives(3.5 + 1.0)[2, 0] == pytest.approx(0.6 * math.cos(math.pi / 4))


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("v_max", [2.0, 7.0, 12.0])
def test_peak_speed_is_v_max(shape, v_max):
    traj = SHAPES[shape](v_max)
    x, _ = traj.sample_grid(0.0, 1e-3, int(traj.duration / 1e-3) + 1)
    assert np.linalg.norm(x[:, 7:10], axis=1).max() == pytest.approx(v_max, rel=1e-5)
    assert traj.peak_speed() == pytest.approx(v_max, rel=1e-8)
    assert traj.profile.alpha == pytest.approx(0.25 * v_max / 5.0)
    if shape == "circle":
        assert traj.duration == pytest.approx(14.0 - 8.0 / math.pi)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("v_avg", SPEEDS)
def test_v_avg_constructor_meets_the_request(shape, v_avg):
    traj = by_v_avg(shape, v_avg)
    assert traj.v_avg == pytest.approx(v_avg, rel=1e-8)
    # independent measurement: polyline length of the sampled positions over the duration
    n = int(traj.duration / 5e-4)
    x, _ = traj.sample_grid(0.0, traj.duration / n, n + 1)
    length = np.linalg.norm(np.diff(x[:, :3], axis=0), axis=1).sum()
    assert length / traj.duration == pytest.approx(v_avg, rel=1e-5)
    assert traj.v_max > v_avg


def test_convenience_constructors():
    assert circle(v_avg=4.5).v_max == pytest.approx(by_v_avg("circle", 4.5).v_max)
    assert lemniscate(7.0).v_max == 7.0
    assert circle(3.0, radius=2.0, z=2.5).sample(0.0)[0][:3] == pytest.approx([0.0, 2.0, 2.5])
    assert lemniscate(3.0).sample(0.0)[0][:3] == pytest.approx([5.0, 0.0, 1.0])
    # the circle's v_avg scales with v_max (the durations do not depend on it)
    assert circle(6.0).v_avg == pytest.approx(2.0 * circle(3.0).v_avg, rel=1e-9)


# --------------------------------------------------------------------------------------------
# flatness references are consistent with the nominal model


@pytest.mark.parametrize("heading", HEADINGS)
@pytest.mark.parametrize("shape", SHAPES)
def test_reference_inputs_reproduce_the_reference_states(shape, heading):
    traj = SHAPES[shape](12.0, heading=heading)
    for t_start in np.linspace(0.0, traj.duration - 0.1, 6):
        x_end = rk4_follow(traj, float(t_start))
        x_ref, _ = traj.sample(float(t_start) + 0.1)
        assert np.abs(x_end[:3] - x_ref[:3]).max() < 1e-6, t_start
        assert np.abs(x_end - x_ref).max() < 1e-5, t_start


@pytest.mark.parametrize("heading", HEADINGS)
def test_reference_derivative_matches_nominal_dynamics(heading):
    h = 1e-5
    for traj in all_trajectories(heading):
        t = np.linspace(0.05, traj.duration - 0.05, 23)
        xp, _ = traj.sample_times(t + h)
        xm, _ = traj.sample_times(t - h)
        x, u = traj.sample_times(t)
        fd = (xp - xm) / (2 * h)
        xdot = nominal_dynamics(x, u)
        scale = 1.0 + np.abs(xdot).max(axis=0)
        assert np.all(np.abs(fd - xdot) < 1e-6 * scale), (type(traj).__name__, np.abs(fd - xdot).max(axis=0))


@pytest.mark.parametrize("heading", HEADINGS)
def test_quaternions_unit_and_continuous(heading):
    for traj in all_trajectories(heading):
        x, _ = traj.sample_grid(-0.5, 2e-3, int((traj.duration + 1.0) / 2e-3))
        np.testing.assert_allclose(np.linalg.norm(x[:, 3:7], axis=1), 1.0, atol=1e-12)
        assert np.abs(np.diff(x[:, 3:7], axis=0)).max() < 0.05


def test_heading_conventions():
    traj = Circle(8.0)
    x, _ = traj.sample_grid(0.0, 0.01, 1100)
    qw, qx, qy, qz = x[:, 3:7].T
    yaw = np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy**2 + qz**2))  # ZYX yaw
    np.testing.assert_allclose(yaw, 0.0, atol=1e-12)
    x, _ = Circle(8.0, heading="zero_rate").sample_grid(0.0, 0.01, 1100)
    np.testing.assert_array_equal(x[:, 12], 0.0)  # no body z rate
    with pytest.raises(ValueError, match="heading: expected one of"):
        Circle(8.0, heading="north")
    with pytest.raises(ValueError, match="twist"):
        flat_reference(traj.flat_outputs([1.0]), AF, heading="zero_rate")


def test_sample_grid_matches_sample_and_end_is_hover():
    traj = Lemniscate(6.0)
    xs, us = traj.sample_grid(1.0, 0.37, 9)
    for k in range(9):
        x, u = traj.sample(1.0 + 0.37 * k)
        np.testing.assert_allclose(xs[k], x, atol=1e-14)
        np.testing.assert_allclose(us[k], u, atol=1e-14)
    x_end, u_end = traj.sample(traj.duration + 3.0)
    np.testing.assert_allclose(x_end[7:], 0.0, atol=1e-12)
    np.testing.assert_allclose(u_end, AF.hover_thrust, atol=1e-12)
    np.testing.assert_allclose(x_end[:3], traj.sample(traj.duration)[0][:3])
    x0, u0 = traj.sample(-1.0)
    np.testing.assert_allclose(x0, [5.0, 0, 1.0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0], atol=1e-12)


# --------------------------------------------------------------------------------------------
# feasibility of the reference inputs for the paper's airframe


@pytest.mark.parametrize("heading", HEADINGS)
@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("v_avg", SPEEDS)
def test_reference_inputs_are_finite(shape, v_avg, heading):
    traj = by_v_avg(shape, v_avg, heading)
    x, u = traj.sample_grid(0.0, 2e-3, int(traj.duration / 2e-3) + 1)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(u))


# Where the reference thrusts stay within [0, 1] (see the module docstring of trajectories: the
# "yaw0" heading needs large yaw torques at speed, and above these speeds even the collective
# thrust exceeds what four 20 N rotors give).
FEASIBLE = [
    ("circle", 2.0, "yaw0"),
    ("lemniscate", 2.0, "yaw0"),
    ("circle", 2.0, "zero_rate"),
    ("circle", 4.5, "zero_rate"),
    ("circle", 7.0, "zero_rate"),
    ("lemniscate", 2.0, "zero_rate"),
]


@pytest.mark.parametrize("shape, v_avg, heading", FEASIBLE)
def test_reference_thrusts_within_limits(shape, v_avg, heading):
    traj = by_v_avg(shape, v_avg, heading)
    _, u = traj.sample_grid(0.0, 2e-3, int(traj.duration / 2e-3) + 1)
    assert 0.0 <= u.min() and u.max() <= 1.0, (u.min(), u.max())


@pytest.mark.parametrize("shape, v_avg", [("circle", 12.0), ("lemniscate", 7.0), ("lemniscate", 12.0)])
def test_fastest_runs_exceed_the_thrust_limit_for_any_attitude(shape, v_avg):
    """Not a defect of the references: the collective thrust alone, m |a + g|, exceeds 4 x 20 N,
    whatever the attitude, so the inputs must leave [0, 1]."""
    traj = by_v_avg(shape, v_avg)
    d = traj.flat_outputs(np.linspace(0.0, traj.duration, 5001))
    collective = AF.mass * np.linalg.norm(d[2] + [0, 0, AF.gravity], axis=1)
    assert collective.max() > 4 * AF.max_thrust
    for heading in HEADINGS:
        traj = by_v_avg(shape, v_avg, heading)
        _, u = traj.sample_grid(0.0, 2e-3, int(traj.duration / 2e-3) + 1)
        assert u.max() > 1.0


# --------------------------------------------------------------------------------------------
# hover and random waypoints


def test_hover():
    traj = hover((1.0, -2.0, 3.0), 4.0)
    for t in (-1.0, 0.0, 2.0, 4.0, 9.0):
        x, u = traj.sample(t)
        np.testing.assert_allclose(x, [1.0, -2.0, 3.0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0], atol=1e-15)
        np.testing.assert_allclose(u, AF.hover_thrust, atol=1e-15)
    assert traj.duration == 4.0 and traj.v_avg == 0.0
    # another airframe: allocation still gives the hover thrusts
    af = Airframe(mass=0.75, max_thrust=8.5, inertia=(0.0025, 0.0021, 0.0043))
    _, u = Hover((0, 0, 1), 1.0, af).sample(0.5)
    np.testing.assert_allclose(u, af.hover_thrust, atol=1e-14)


def test_random_waypoints_are_seeded_and_within_spec():
    a = random_waypoints(12, seed=3)
    b = random_waypoints(12, seed=3)
    c = random_waypoints(12, seed=4)
    np.testing.assert_array_equal(a.waypoints, b.waypoints)
    assert np.abs(a.waypoints - c.waypoints).max() > 0.1
    dist = np.linalg.norm(np.diff(a.waypoints, axis=0), axis=1)
    assert np.all((dist >= 1.5) & (dist <= 4.5)), dist
    assert np.all(a.waypoints >= a.bounds[:, 0]) and np.all(a.waypoints <= a.bounds[:, 1])
    np.testing.assert_array_equal(a.waypoints[0], [0.0, 0.0, 1.0])
    # at rest on each target, peak speed and acceleration as asked
    ends = np.cumsum(a.leg_durations + a.dwell)
    x, _ = a.sample_times(ends)
    np.testing.assert_allclose(x[:, :3], a.waypoints[1:], atol=1e-12)
    np.testing.assert_allclose(x[:, 7:], 0.0, atol=1e-12)
    t = np.linspace(0.0, a.duration, 40001)
    d = a.flat_outputs(t)
    assert np.linalg.norm(d[1], axis=1).max() <= 4.0 + 1e-9
    assert np.linalg.norm(d[2], axis=1).max() <= 3.0 + 1e-6
    _, u = a.sample_times(t[::10])
    assert 0.0 <= u.min() and u.max() <= 1.0


def test_random_waypoints_dwell_and_options():
    traj = RandomWaypoints(3, seed=0, dwell=1.0, peak_speed=2.0, start=(1.0, 1.0, 2.0))
    assert traj.duration == pytest.approx(traj.leg_durations.sum() + 3.0)
    x, _ = traj.sample(traj.leg_durations[0] + 0.5)  # hovering at the first target
    np.testing.assert_allclose(x[:3], traj.waypoints[1], atol=1e-12)
    with pytest.raises(ValueError, match="bounds: found no target"):
        RandomWaypoints(2, seed=0, bounds=((-0.5, 0.5), (-0.5, 0.5), (0.5, 1.5)), start=(0, 0, 1))


# --------------------------------------------------------------------------------------------
# validation


def test_bad_arguments():
    with pytest.raises(ValueError, match="v_max: expected a positive number, got -1.0"):
        Circle(-1.0)
    with pytest.raises(ValueError, match="radius: expected a positive number"):
        Lemniscate(3.0, radius=0.0)
    with pytest.raises(ValueError, match="v_avg: expected a finite number, got nan"):
        Circle.from_v_avg(float("nan"))
    with pytest.raises(ValueError, match="give exactly one of v_max and v_avg"):
        circle(3.0, v_avg=2.0)
    with pytest.raises(ValueError, match="give exactly one of v_max and v_avg"):
        lemniscate()
    traj = Circle(3.0)
    with pytest.raises(ValueError, match="n: expected a positive integer, got 0"):
        traj.sample_grid(0.0, 0.1, 0)
    with pytest.raises(ValueError, match="dt: expected a positive number"):
        traj.sample_grid(0.0, -0.1, 5)
    with pytest.raises(ValueError, match="t: expected a finite number"):
        traj.sample(float("inf"))
    with pytest.raises(ValueError, match="position: expected 3 finite coordinates"):
        hover((0.0, 1.0), 2.0)
    with pytest.raises(ValueError, match="duration: expected a positive number"):
        hover((0.0, 1.0, 1.0), 0.0)
    with pytest.raises(ValueError, match="max_distance: 1.0 is below min_distance = 1.5"):
        RandomWaypoints(3, max_distance=1.0)
    with pytest.raises(ValueError, match=r"derivs: expected shape \(5, n, 3\)"):
        flat_reference(np.zeros((4, 2, 3)))
    with pytest.raises(ValueError, match="free fall"):
        flat_reference(
            np.stack([np.zeros((1, 3))] * 2 + [[[0.0, 0.0, -AF.gravity]]] + [np.zeros((1, 3))] * 2),
            AF,
            times=np.array([1.5]),
        )


# --------------------------------------------------------------------------------------------
# yaw profiles: constant, facing the direction of travel, the user's function


def _zyx_yaw(x):
    qw, qx, qy, qz = x[:, 3:7].T
    return np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy**2 + qz**2))


def _wrapped(a):
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def _consistent(traj, tol=1e-6):
    """The reference's state derivative (central differences) is the nominal model's x'(x, u)."""
    h = 1e-5
    t = np.linspace(0.05, traj.duration - 0.05, 31)
    xp, _ = traj.sample_times(t + h)
    xm, _ = traj.sample_times(t - h)
    x, u = traj.sample_times(t)
    err = np.abs((xp - xm) / (2 * h) - nominal_dynamics(x, u)) / (1.0 + np.abs(nominal_dynamics(x, u)).max(axis=0))
    return err.max()


def test_constant_and_user_yaw_profiles():
    x, _ = Circle(8.0, heading=0.7).sample_grid(0.0, 0.01, 1100)
    np.testing.assert_allclose(_zyx_yaw(x), 0.7, atol=1e-12)
    exact = Lemniscate(6.0, heading=lambda t: (0.4 * np.sin(t), 0.4 * np.cos(t), -0.4 * np.sin(t)))
    differenced = Lemniscate(6.0, heading=lambda t: 0.4 * np.sin(t))
    t = np.linspace(0.0, exact.duration, 300)
    xe, ue = exact.sample_times(t)
    xd, ud = differenced.sample_times(t)
    np.testing.assert_allclose(_zyx_yaw(xe), 0.4 * np.sin(t), atol=1e-12)
    assert np.abs(xe - xd).max() < 1e-6 and np.abs(ue - ud).max() < 1e-5
    assert _consistent(exact) < 1e-6 and _consistent(Circle(8.0, heading=-2.5)) < 1e-6
    # a yaw that turns past +-pi: the quaternion stays continuous (no sign flip)
    x, _ = Circle(8.0, heading=lambda t: 0.8 * t).sample_grid(0.0, 2e-3, 5000)
    assert np.abs(np.diff(x[:, 3:7], axis=0)).max() < 0.01
    for bad, msg in (
        ("north", r"heading: expected one of \('yaw0', 'zero_rate', 'velocity'\)"),
        (float("nan"), "heading: expected one of"),
        (True, "heading: expected one of"),
    ):
        with pytest.raises(ValueError, match=msg):
            Circle(8.0, heading=bad)
    with pytest.raises(ValueError, match=r"heading: the yaw function .* returned \(2,\) values; expected"):
        Circle(8.0, heading=lambda t: np.zeros(2)).sample_times([0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match=r"heading: the yaw function .* returned \(3,\) values \(not finite\)"):
        Circle(8.0, heading=lambda t: np.full(len(t), np.nan)).sample_times([0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match=r"heading: the yaw function .* failed at t = .*: boom"):
        Circle(8.0, heading=lambda t: (_ for _ in ()).throw(RuntimeError("boom"))).sample_times([1.0])


@pytest.mark.parametrize("shape", SHAPES)
def test_velocity_heading_faces_the_direction_of_travel(shape):
    traj = SHAPES[shape](8.0, heading="velocity")
    t = np.linspace(-1.0, traj.duration + 1.0, 4000)
    x, u = traj.sample_times(t)
    v = x[:, 7:9]
    fast = np.hypot(v[:, 0], v[:, 1]) >= 1.0
    assert fast.mean() > 0.5
    np.testing.assert_allclose(_wrapped(_zyx_yaw(x[fast]) - np.arctan2(v[fast, 1], v[fast, 0])), 0.0, atol=1e-9)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(u))
    assert _consistent(traj) < 1e-6
    # at rest (before the start, after the end) the heading is the one held, not a jump
    yaw = np.unwrap(_zyx_yaw(x))
    assert np.abs(np.diff(yaw)).max() < 0.05
    # the CTBR form of the reference carries the yaw rate as the body z rate command
    from nmpcgen.lab.trajectories import CtbrReference

    xc, uc = CtbrReference(traj).sample_times(t)
    np.testing.assert_allclose(uc[:, 1:4], x[:, 10:13], atol=1e-12)
    assert np.abs(uc[fast, 3]).max() > 0.5


def test_parse_heading(tmp_path):
    from nmpcgen.errors import ConfigError
    from nmpcgen.lab.trajectories import parse_heading

    assert parse_heading("velocity") == "velocity" and parse_heading("zero_rate") == "zero_rate"
    assert parse_heading("90") == pytest.approx(math.pi / 2) and parse_heading(" -45.5 ") == pytest.approx(
        math.radians(-45.5)
    )
    f = tmp_path / "yaw.py"
    f.write_text("import numpy as np\ndef spin(t):\n    return 0.1 * np.asarray(t)\n")
    fn = parse_heading(f"{f}:spin")
    np.testing.assert_allclose(fn(np.array([1.0, 2.0])), [0.1, 0.2])
    for bad, msg in (
        ("north", r"^heading: expected one of yaw0, zero_rate, velocity, a constant yaw in degrees .* got 'north'"),
        ("inf", r"^heading: expected a finite yaw in degrees, got 'inf'"),
        (f"{tmp_path}/missing.py:f", r"^heading .*missing.py"),
        (f"{f}:nothere", r"^heading .*nothere"),
    ):
        with pytest.raises(ConfigError, match=msg):
            parse_heading(bad)
