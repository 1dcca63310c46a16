"""Reference trajectories (circle, lemniscate and their speed profile) with full state and input references
from differential flatness (:func:`flat_reference`).  The flatness map, the shapes and the speed profile:
docs/lab.md.
"""

from __future__ import annotations

import functools
import math
from abc import ABC, abstractmethod
from typing import Sequence

import numpy as np
from numpy.polynomial import polynomial as P

from ..config import Airframe
from .sim import _airframe

__all__ = [
    "Trajectory",
    "AngleProfile",
    "AngleTrajectory",
    "Circle",
    "Lemniscate",
    "Hover",
    "RandomWaypoints",
    "circle",
    "lemniscate",
    "hover",
    "random_waypoints",
    "CtbrReference",
    "flat_reference",
    "tilt_yaw_rate",
    "HEADINGS",
    "VELOCITY_HEADING_SPEEDS",
    "yaw_reference",
    "parse_heading",
    "RAMP_TIME",
    "TRANSITION_TIME",
    "ACCEL_FACTOR",
]

RAMP_TIME = 2.0  #: duration of the sin² ramps at start and end [s]
TRANSITION_TIME = 4.0  #: duration of the cosine transition from +alpha to -alpha [s]
ACCEL_FACTOR = 0.25  #: tangential acceleration a = ACCEL_FACTOR * v_max [1/s]

_GRID_DT = 1e-3  # time grid used to measure speeds and path lengths [s]


# --------------------------------------------------------------------------------------------
# Validation helpers


def _real(value, name: str, *, positive: bool = False, nonnegative: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: expected a number, got {type(value).__name__} {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    if positive and value <= 0.0:
        raise ValueError(f"{name}: expected a positive number, got {value!r}")
    if nonnegative and value < 0.0:
        raise ValueError(f"{name}: expected a non-negative number, got {value!r}")
    return value


def _point(value, name: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected 3 finite coordinates [m], got {value!r}")
    return arr


def _root(f, a: float, b: float, rtol: float = 1e-12) -> float:
    """Root of ``f`` in the bracket [a, b] (f(a), f(b) of opposite signs) by the Illinois
    variant of regula falsi, falling back to bisection when the bracket stops shrinking.  Needs
    only continuity (numpy-only, so scipy stays a test dependency)."""
    fa, fb = f(a), f(b)
    if fa == 0.0:
        return a
    if fb == 0.0:
        return b
    if fa * fb > 0.0:
        raise ValueError(f"_root: f({a!r}) = {fa!r} and f({b!r}) = {fb!r} do not bracket a root")
    side = 0
    for it in range(200):
        width = abs(b - a)
        c = 0.5 * (a + b) if it % 4 == 3 else (a * fb - b * fa) / (fb - fa)
        fc = f(c)
        if fc == 0.0:
            return c
        if fc * fb > 0.0:
            b, fb = c, fc
            if side == -1:
                fa *= 0.5
            side = -1
        else:
            a, fa = c, fc
            if side == 1:
                fb *= 0.5
            side = 1
        if abs(b - a) <= rtol * max(abs(a), abs(b)) or abs(b - a) == width:
            break
    return a if abs(fa) < abs(fb) else b


# --------------------------------------------------------------------------------------------
# Differential flatness


def _normalise(v0, v1, v2):
    """Unit vector u = v / |v| and its first two time derivatives, from v and its derivatives.
    Arrays (n, k).  From v = n u: v' = n' u + n u', v'' = n'' u + 2 n' u' + n u''."""
    n0 = np.linalg.norm(v0, axis=-1, keepdims=True)
    u0 = v0 / n0
    n1 = np.sum(u0 * v1, axis=-1, keepdims=True)
    n2 = (np.sum(v1 * v1, axis=-1, keepdims=True) + np.sum(v0 * v2, axis=-1, keepdims=True) - n1 * n1) / n0
    u1 = (v1 - u0 * n1) / n0
    u2 = (v2 - 2.0 * u1 * n1 - u0 * n2) / n0
    return n0[..., 0], (u0, u1, u2)


def _vee(m: np.ndarray) -> np.ndarray:
    """Vector of the antisymmetric part of (n, 3, 3) matrices."""
    return 0.5 * np.stack([m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], axis=-1)


def _quaternion(r: np.ndarray) -> np.ndarray:
    """Unit quaternions (n, 4), w-x-y-z with w >= 0, of rotation matrices (n, 3, 3)."""
    n = r.shape[0]
    q = np.empty((n, 4))
    tr = r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2]
    diag = np.stack([r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]], axis=-1)
    case = np.where(tr > diag.max(axis=-1), 3, diag.argmax(axis=-1))
    m = case == 3
    s = 2.0 * np.sqrt(1.0 + tr[m])
    q[m] = np.stack(
        [0.25 * s, (r[m, 2, 1] - r[m, 1, 2]) / s, (r[m, 0, 2] - r[m, 2, 0]) / s, (r[m, 1, 0] - r[m, 0, 1]) / s], axis=-1
    )
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        m = case == i
        s = 2.0 * np.sqrt(1.0 + r[m, i, i] - r[m, j, j] - r[m, k, k])
        qi = np.empty((int(m.sum()), 4))
        qi[:, 0] = (r[m, k, j] - r[m, j, k]) / s
        qi[:, 1 + i] = 0.25 * s
        qi[:, 1 + j] = (r[m, j, i] + r[m, i, j]) / s
        qi[:, 1 + k] = (r[m, k, i] + r[m, i, k]) / s
        q[m] = qi
    q *= np.where(q[:, :1] < 0.0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


@functools.lru_cache(maxsize=32)
def _allocation_inverse(airframe: Airframe) -> np.ndarray:
    """Inverse of the map from rotor thrusts T (n,) [N] to [sum T, tau] (4,): the matrix inverse for
    4 rotors, the minimum-norm right inverse (pseudo-inverse) for more."""
    n = len(airframe.rotor_x)
    m = np.array([[1.0] * n, airframe.rotor_y, [-x for x in airframe.rotor_x], airframe.yaw_coeff], dtype=float)
    if np.linalg.cond(m) > 1e12:
        raise ValueError(
            f"airframe: the rotor allocation matrix {m.tolist()} is singular; "
            f"collective thrust and torques cannot be assigned to the rotors"
        )
    inv = np.linalg.inv(m) if n == 4 else np.linalg.pinv(m)
    inv.setflags(write=False)
    return inv


HEADINGS = ("yaw0", "zero_rate", "velocity")  #: the named heading rules (besides a number or a function)
#: horizontal speeds [m/s] between which the "velocity" heading blends from the held heading
#: (below the first) into the direction of travel (above the second)
VELOCITY_HEADING_SPEEDS = (0.2, 1.0)
_YAW_FD = 1e-4  # central-difference step of a user yaw function without derivatives [s]


def _check_heading(heading):
    """``heading`` if it is a heading rule: a name of :data:`HEADINGS`, a finite number (constant
    yaw [rad]) or a callable yaw profile; else ValueError naming what is allowed."""
    if isinstance(heading, str):
        if heading in HEADINGS:
            return heading
    elif callable(heading):
        return heading
    elif isinstance(heading, (int, float, np.integer, np.floating)) and not isinstance(heading, bool):
        if math.isfinite(heading):
            return float(heading)
    raise ValueError(
        f"heading: expected one of {HEADINGS}, a constant yaw [rad] or a function of t returning the yaw, "
        f"got {heading!r}"
    )


def parse_heading(text: str):
    """The heading rule of a command-line value: ``zero_rate``, ``yaw0``, ``velocity``, a constant
    yaw in degrees (``90``), or a yaw function ``FILE.py:FUNC`` / ``package.module:FUNC`` of the
    time [s] returning the yaw [rad].  Raises :class:`~nmpcgen.errors.ConfigError` naming the value."""
    from ..errors import ConfigError

    text = str(text).strip()
    if text in HEADINGS:
        return text
    try:
        deg = float(text)
    except ValueError:
        deg = None
    if deg is not None:
        if not math.isfinite(deg):
            raise ConfigError(f"heading: expected a finite yaw in degrees, got {text!r}")
        return math.radians(deg)
    if ":" in text:
        from .learn import load_factory

        try:
            return load_factory(text)
        except ConfigError as exc:
            raise ConfigError(f"heading {exc}") from None
    raise ConfigError(
        f"heading: expected one of {', '.join(HEADINGS)}, a constant yaw in degrees or a yaw function "
        f"FILE.py:FUNC, got {text!r}"
    )


def yaw_reference(derivs, psi, airframe: Airframe | None = None, times=None):
    """Reference states (n, 13) and inputs (n, 4) from the flat output: position derivatives
    ``derivs`` (5, n, 3) and the yaw with two derivatives ``psi`` (3, n).  The body x axis is
    ``x_B ∝ y_C × z_B`` with ``y_C = (-sin ψ, cos ψ, 0)`` (ZYX yaw ψ), so ψ = 0 gives
    :func:`flat_reference`'s ``"yaw0"`` attitude.  The quaternion's sign follows ψ (the one
    nearer ``[cos ψ/2, 0, 0, sin ψ/2]``), so that a continuous yaw gives a continuous quaternion,
    also past ±π."""
    airframe = _airframe(airframe)
    d = np.asarray(derivs, dtype=float)
    thrust_acc, (z0, z1, z2) = _thrust_axis(d, airframe.gravity, times)
    p0, p1, p2 = (np.asarray(v, dtype=float) for v in psi)
    zero = np.zeros_like(p0)
    c, s = np.cos(p0), np.sin(p0)
    y0 = np.stack([-s, c, zero], axis=-1)
    y1 = p1[:, None] * np.stack([-c, -s, zero], axis=-1)
    y2 = p2[:, None] * np.stack([-c, -s, zero], axis=-1) + (p1**2)[:, None] * np.stack([s, -c, zero], axis=-1)
    h0 = np.cross(y0, z0)
    h1 = np.cross(y1, z0) + np.cross(y0, z1)
    h2 = np.cross(y2, z0) + 2.0 * np.cross(y1, z1) + np.cross(y0, z2)
    _check_nonzero(
        np.linalg.norm(h0, axis=-1),
        "the thrust axis is horizontal along the yaw's y axis; the heading is undefined",
        times,
    )
    _, xs = _normalise(h0, h1, h2)
    r0, w, w_dot = _frame_rates(xs, (z0, z1, z2))
    q = _quaternion(r0)
    near = q[:, 0] * np.cos(0.5 * p0) + q[:, 3] * np.sin(0.5 * p0)
    q *= np.where(near < 0.0, -1.0, 1.0)[:, None]
    inertia = np.array(airframe.inertia, dtype=float)
    tau = inertia * w_dot + np.cross(w, inertia * w)
    wrench = np.concatenate([(airframe.mass * thrust_acc)[:, None], tau], axis=-1)
    u = wrench @ _allocation_inverse(airframe).T / airframe.max_thrust
    return np.concatenate([d[0], q, d[1], w], axis=-1), u


def _smoothstep(s, lo, hi):
    """C2 blend w(s) from 0 (s <= lo) to 1 (s >= hi) with dw/ds and d²w/ds²."""
    u = np.clip((s - lo) / (hi - lo), 0.0, 1.0)
    w = u**3 * (10.0 - 15.0 * u + 6.0 * u * u)
    w1 = 30.0 * u * u * (1.0 - u) ** 2 / (hi - lo)
    w2 = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u) / (hi - lo) ** 2
    return w, w1, w2


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions (..., 4), w-x-y-z."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def _thrust_axis(derivs: np.ndarray, gravity: float, times):
    """Mass-normalised thrust (n,) and the thrust axis z_B with two derivatives."""
    t0 = derivs[2] + np.array([0.0, 0.0, gravity])
    _check_nonzero(np.linalg.norm(t0, axis=-1), "the thrust vanishes (free fall); attitude undefined", times)
    return _normalise(t0, derivs[3], derivs[4])


def _attitude_yaw0(z0, z1, z2, times):
    """ZYX yaw 0: x_B ∝ e_y × z_B.  Returns q (w >= 0), body rates, angular accelerations."""

    def heading(z):  # e_y × z is linear in z, so it maps derivatives to derivatives
        return np.stack([z[:, 2], np.zeros(len(z)), -z[:, 0]], axis=-1)

    _check_nonzero(
        np.linalg.norm(heading(z0), axis=-1), "the thrust axis points along world y; yaw 0 is undefined", times
    )
    _, xs = _normalise(heading(z0), heading(z1), heading(z2))
    r0, w, w_dot = _frame_rates(xs, (z0, z1, z2))
    return _quaternion(r0), w, w_dot


def _frame_rates(xs, zs):
    """The body frame ``[x_B, y_B = z_B × x_B, z_B]`` (n, 3, 3) from the body x and z axes with two
    time derivatives each, and its body rates and angular accelerations (n, 3):
    ``[w]x = R^T R'`` and ``[w']x = R^T R''`` (R^T R' is skew, and the R'^T R' term of the second
    derivative is symmetric, so the vee of each gives the vector)."""
    (x0, x1, x2), (z0, z1, z2) = xs, zs
    y0 = np.cross(z0, x0)
    y1 = np.cross(z1, x0) + np.cross(z0, x1)
    y2 = np.cross(z2, x0) + 2.0 * np.cross(z1, x1) + np.cross(z0, x2)
    r0 = np.stack([x0, y0, z0], axis=-1)
    rt = np.swapaxes(r0, 1, 2)
    w = _vee(rt @ np.stack([x1, y1, z1], axis=-1))
    w_dot = _vee(rt @ np.stack([x2, y2, z2], axis=-1))
    return r0, w, w_dot


def _attitude_tilt(z0, z1, z2):
    """Shortest-arc rotation from e_z to z_B, q_t = [1 + z_z, -z_y, z_x, 0] / norm: quaternion,
    body rates ``2 vec(q_t* q_t')`` and angular accelerations ``2 vec(q_t* q_t'')``."""

    def raw(z, one):
        return np.stack([z[:, 2] + one, -z[:, 1], z[:, 0], np.zeros(len(z))], axis=-1)

    _check_nonzero(z0[:, 2] + 1.0, "the thrust points straight down; attitude undefined", None)
    _, (q0, q1, q2) = _normalise(raw(z0, 1.0), raw(z1, 0.0), raw(z2, 0.0))
    q0c = q0 * np.array([1.0, -1.0, -1.0, -1.0])
    return q0, 2.0 * _qmul(q0c, q1)[:, 1:], 2.0 * _qmul(q0c, q2)[:, 1:]


def _attitude_zero_rate(z0, z1, z2, twist):
    """q = q_t ⊗ q_z(twist) with twist' = -w_t,z, so that the body never rotates about z_B."""
    qt, wt, wt_dot = _attitude_tilt(z0, z1, z2)
    c, s = np.cos(twist), np.sin(twist)
    ch, sh = np.cos(0.5 * twist), np.sin(0.5 * twist)
    q = np.stack([qt[:, 0] * ch, qt[:, 1] * ch + qt[:, 2] * sh, qt[:, 2] * ch - qt[:, 1] * sh, qt[:, 0] * sh], axis=-1)

    def rz_inv(v):  # Rz(-twist) v
        return np.stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1], v[:, 2]], axis=-1)

    # w = Rz(-psi) w_t + psi' e_z and w' = Rz(-psi) w_t' - psi' e_z × Rz(-psi) w_t + psi'' e_z
    # with psi' = -w_t,z: both z components vanish exactly.
    v = rz_inv(wt)
    psi_dot = -wt[:, 2]
    a = rz_inv(wt_dot)
    w = np.stack([v[:, 0], v[:, 1], np.zeros(len(v))], axis=-1)
    w_dot = np.stack([a[:, 0] + psi_dot * v[:, 1], a[:, 1] - psi_dot * v[:, 0], np.zeros(len(v))], axis=-1)
    return q, w, w_dot


def tilt_yaw_rate(derivs, gravity: float = 9.81) -> np.ndarray:
    """Body z rate (n,) [rad/s] of the shortest-arc (tilt-only) attitude along the flat output
    ``derivs`` (5, n, 3); the ``"zero_rate"`` heading integrates its negative."""
    d = np.asarray(derivs, dtype=float)
    _, (z0, z1, z2) = _thrust_axis(d, gravity, None)
    return _attitude_tilt(z0, z1, z2)[1][:, 2]


def flat_reference(
    derivs, airframe: Airframe | None = None, *, heading: str = "yaw0", twist=None, times=None
) -> tuple[np.ndarray, np.ndarray]:
    """Full reference state and input from the flat output (position and a heading rule).

    Parameters
    ----------
    derivs: array (5, n, 3): position [m], velocity [m/s], acceleration [m/s²], jerk [m/s³] and
        snap [m/s⁴] at n instants (world frame).
    airframe: the vehicle, default ``Airframe()``.
    heading: ``"yaw0"``: ZYX yaw exactly 0, body x axis in the world x-z plane (quaternion with
        ``w >= 0``).  ``"zero_rate"``: no rotation about the body z axis (``w_z = 0``): the
        shortest-arc tilt from vertical followed by a rotation ``twist`` about body z, where the
        caller supplies ``twist`` (n,) [rad] = minus the integral of :func:`tilt_yaw_rate` since
        the start (what :class:`Trajectory` does).  This is how the paper's code builds its
        non-yawing references; the quaternion is then continuous in time but not sign-normalised.
    times: only used to name the instant in error messages.

    Returns
    -------
    X (n, 13): ``[p, q, v, w]`` (see :mod:`nmpcgen.lab.plant`); U (n, 4): normalised rotor thrusts,
    not clipped.  Raises ValueError where the thrust vanishes (free fall) or, for ``"yaw0"``,
    the thrust axis is along world y (yaw undefined).
    """
    airframe = _airframe(airframe)
    d = np.asarray(derivs, dtype=float)
    if d.ndim != 3 or d.shape[0] != 5 or d.shape[2] != 3:
        raise ValueError(f"derivs: expected shape (5, n, 3) (position to snap), got {d.shape}")
    thrust_acc, (z0, z1, z2) = _thrust_axis(d, airframe.gravity, times)
    if heading == "yaw0":
        q, w, w_dot = _attitude_yaw0(z0, z1, z2, times)
    elif heading == "zero_rate":
        if twist is None:
            raise ValueError("twist: the 'zero_rate' heading needs the accumulated twist angle, an array (n,) [rad]")
        twist = np.broadcast_to(np.asarray(twist, dtype=float), thrust_acc.shape)
        q, w, w_dot = _attitude_zero_rate(z0, z1, z2, twist)
    else:
        raise ValueError(f"heading: expected one of {HEADINGS}, got {heading!r}")

    inertia = np.array(airframe.inertia, dtype=float)
    tau = inertia * w_dot + np.cross(w, inertia * w)
    wrench = np.concatenate([(airframe.mass * thrust_acc)[:, None], tau], axis=-1)
    u = wrench @ _allocation_inverse(airframe).T / airframe.max_thrust
    x = np.concatenate([d[0], q, d[1], w], axis=-1)
    return x, u


def _check_nonzero(values: np.ndarray, what: str, times) -> None:
    bad = np.flatnonzero(values < 1e-9)
    if bad.size:
        when = f"t = {times[bad[0]]:.6g} s" if times is not None else f"sample {bad[0]}"
        raise ValueError(f"flat_reference: at {when} {what}")


# --------------------------------------------------------------------------------------------
# Trajectory base


class Trajectory(ABC):
    """A reference for the quadrotor: state (13,) and input (4,) as functions of time.

    Subclasses implement :meth:`_flat` (position derivatives up to snap for times inside
    ``[0, duration]``); everything else comes from :func:`flat_reference`.  ``heading`` picks the
    rotation about the thrust axis (see :func:`flat_reference`): ``"yaw0"`` (default) or
    ``"zero_rate"``.
    """

    #: node spacing of the twist-angle table of the "zero_rate" heading [s]
    _TWIST_DT = 2e-3
    _GAUSS = np.polynomial.legendre.leggauss(4)

    def __init__(self, duration: float, airframe: Airframe | None, heading="yaw0"):
        self.duration = _real(duration, "duration", nonnegative=True)
        self.airframe = _airframe(airframe)
        self.heading = _check_heading(heading)
        _allocation_inverse(self.airframe)  # fail early on an airframe that cannot allocate

    @abstractmethod
    def _flat(self, t: np.ndarray) -> np.ndarray:
        """(5, n, 3) position derivatives 0..4 at times ``t`` (n,) inside [0, duration]."""

    def flat_outputs(self, t) -> np.ndarray:
        """Position, velocity, acceleration, jerk and snap (5, n, 3) at times ``t`` (n,) [s];
        hover at the end points outside [0, duration]."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if t.ndim != 1 or not np.all(np.isfinite(t)):
            raise ValueError(f"t: expected finite times in a 1-D array, got shape {t.shape}")
        inside = (t >= 0.0) & (t <= self.duration)
        d = self._flat(np.clip(t, 0.0, self.duration))
        d[1:, ~inside] = 0.0
        return d

    def sample_times(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Reference states (n, 13) and inputs (n, 4) at the times ``t`` (n,) [s]."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if isinstance(self.heading, str) and self.heading != "velocity":
            twist = self.twist(t) if self.heading == "zero_rate" else None
            return flat_reference(self.flat_outputs(t), self.airframe, heading=self.heading, twist=twist, times=t)
        return yaw_reference(self.flat_outputs(t), self.yaw(t), self.airframe, t)

    # -- yaw profiles (a number, a function, "velocity") ----------------------------------------
    def yaw(self, t) -> np.ndarray:
        """The yaw profile ``(psi, psi', psi'')`` (3, n) [rad, rad/s, rad/s²] at times ``t`` of a
        constant, user-function or ``"velocity"`` heading."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        h = self.heading
        if h == "velocity":
            return self._velocity_yaw(t)
        if callable(h):
            return _user_yaw(h, t)
        if isinstance(h, float):
            return np.stack([np.full(t.shape, h), np.zeros(t.shape), np.zeros(t.shape)])
        raise ValueError(f"yaw: the {h!r} heading has no yaw profile of its own")

    @functools.cached_property
    def _velocity_table(self):
        """1 ms grid: times, unwrapped travel direction where the horizontal speed reaches the
        blend's upper end, and for every node the index of the last such node (else the first)."""
        n = max(int(math.ceil(self.duration / _GRID_DT)), 1) + 1
        g = np.linspace(0.0, self.duration, n)
        v = self.flat_outputs(g)[1][:, :2]
        fast = np.hypot(v[:, 0], v[:, 1]) >= VELOCITY_HEADING_SPEEDS[1]
        psi = np.zeros(n)
        idx = np.flatnonzero(fast)
        if idx.size:
            psi[idx] = np.unwrap(np.arctan2(v[idx, 1], v[idx, 0]))
            last = np.maximum.accumulate(np.where(fast, np.arange(n), -1))
            hold = np.where(last < 0, idx[0], last)
        else:
            hold = np.zeros(n, dtype=int)
        return g, psi, hold

    def _velocity_yaw(self, t: np.ndarray) -> np.ndarray:
        g, table, hold = self._velocity_table
        k = np.clip(np.rint(t / _GRID_DT).astype(int), 0, len(g) - 1) if self.duration > 0 else np.zeros(len(t), int)
        held = table[hold[k]]
        d = self.flat_outputs(t)
        v, a, j = d[1][:, :2], d[2][:, :2], d[3][:, :2]
        s2 = np.maximum(np.sum(v * v, axis=1), 1e-12)  # masked below where the blend is 0
        sp = np.sqrt(s2)
        cross = v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]
        dot = np.sum(v * a, axis=1)
        r1 = cross / s2  # psi_v'
        r2 = ((v[:, 0] * j[:, 1] - v[:, 1] * j[:, 0]) * s2 - 2.0 * cross * dot) / (s2 * s2)
        s1 = dot / sp  # speed'
        s_2 = (np.sum(a * a, axis=1) + np.sum(v * j, axis=1) - s1 * s1) / sp
        w, w1, w2 = _smoothstep(sp, *VELOCITY_HEADING_SPEEDS)
        delta = np.arctan2(v[:, 1], v[:, 0]) - held
        delta = (delta + math.pi) % (2.0 * math.pi) - math.pi
        moving = w > 0.0
        delta, r1, r2, s1, s_2 = (np.where(moving, x, 0.0) for x in (delta, r1, r2, s1, s_2))
        psi = held + w * delta
        psi1 = w1 * s1 * delta + w * r1
        psi2 = (w2 * s1 * s1 + w1 * s_2) * delta + 2.0 * w1 * s1 * r1 + w * r2
        return np.stack([psi, psi1, psi2])

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Reference state (13,) and input (4,) at time ``t`` [s]."""
        x, u = self.sample_times([_real(t, "t")])
        return x[0], u[0]

    def sample_grid(self, t0: float, dt: float, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Reference states (n, 13) and inputs (n, 4) at ``t0 + k dt``, k = 0..n-1 [s]."""
        t0 = _real(t0, "t0")
        dt = _real(dt, "dt", positive=True)
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"n: expected a positive integer, got {n!r}")
        return self.sample_times(t0 + dt * np.arange(int(n)))

    # -- the "zero_rate" heading ---------------------------------------------------------------
    def _yaw_rate(self, t: np.ndarray) -> np.ndarray:
        return tilt_yaw_rate(self.flat_outputs(t), self.airframe.gravity)

    def _integral(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """∫_a^b of the tilt yaw rate, 4-point Gauss-Legendre (a, b arrays (n,))."""
        x, wts = self._GAUSS
        half = 0.5 * (b - a)
        s = (0.5 * (a + b))[:, None] + half[:, None] * x[None, :]
        return half * (self._yaw_rate(s.ravel()).reshape(s.shape) @ wts)

    @functools.cached_property
    def _twist_nodes(self) -> np.ndarray:
        n = max(int(math.ceil(self.duration / self._TWIST_DT)), 1)
        edges = np.linspace(0.0, self.duration, n + 1)
        return np.concatenate([[0.0], -np.cumsum(self._integral(edges[:-1], edges[1:]))])

    def twist(self, t) -> np.ndarray:
        """Twist angle psi(t) (n,) [rad] of the ``"zero_rate"`` heading: minus the integral of the
        tilt-only yaw rate from 0 to ``t`` (a node table every 2 ms plus Gauss-Legendre from the
        last node, so that psi' = -w_t,z to ~1e-12)."""
        t = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self.duration)
        nodes = self._twist_nodes
        h = self.duration / (len(nodes) - 1) if self.duration > 0.0 else 1.0
        k = np.clip(np.floor(t / h).astype(int), 0, len(nodes) - 2)
        return nodes[k] - self._integral(k * h, t)

    # -- speeds --------------------------------------------------------------------------------
    def speed(self, t) -> np.ndarray:
        """Path speed |p'(t)| [m/s] at times ``t`` (n,)."""
        return np.linalg.norm(self.flat_outputs(t)[1], axis=-1)

    @functools.cached_property
    def path_length(self) -> float:
        """Length of the path flown over [0, duration] [m] (trapezoidal rule on |p'|, 1 ms grid)."""
        if self.duration == 0.0:
            return 0.0
        n = max(int(math.ceil(self.duration / _GRID_DT)), 2000) + 1
        t = np.linspace(0.0, self.duration, n)
        return float(np.trapezoid(self.speed(t), t))

    @functools.cached_property
    def v_avg(self) -> float:
        """Measured average speed along the run: path length / duration [m/s]."""
        return self.path_length / self.duration if self.duration > 0.0 else 0.0

    def peak_speed(self) -> float:
        """Largest path speed over the run [m/s] (1 ms grid, refined around its maximum)."""
        return _peak(self.speed, self.duration)


def _user_yaw(f, t: np.ndarray) -> np.ndarray:
    """``(psi, psi', psi'')`` (3, n) of a user yaw function ``f(t)``: what it returns when that is
    three arrays, else central differences of its values."""

    def call(tt):
        try:
            out = np.asarray(f(tt), dtype=float)
        except Exception as exc:
            raise ValueError(f"heading: the yaw function {f!r} failed at t = {tt[:3]}...: {exc}") from None
        if out.shape not in ((len(tt),), (3, len(tt))) or not np.all(np.isfinite(out)):
            raise ValueError(
                f"heading: the yaw function {f!r} returned {out.shape} values{'' if np.all(np.isfinite(out)) else ' (not finite)'}"
                f"; expected finite psi (n,) or (psi, psi', psi'') (3, n) for n = {len(tt)} times"
            )
        return out

    out = call(t)
    if out.ndim == 2:
        return out
    h = _YAW_FD
    p, m = call(t + h), call(t - h)
    return np.stack([out, (p - m) / (2 * h), (p - 2 * out + m) / (h * h)])


def _peak(speed, duration: float) -> float:
    """Maximum of ``speed(t)`` over [0, duration]: a 1 ms grid, then a 5 µs grid around the
    largest sample, then the vertex of the parabola through the best three fine samples."""
    if duration == 0.0:
        return float(speed(np.zeros(1))[0])
    n = max(int(math.ceil(duration / _GRID_DT)), 1000) + 1
    t = np.linspace(0.0, duration, n)
    i = int(np.argmax(speed(t)))
    t = np.linspace(t[max(i - 1, 0)], t[min(i + 1, n - 1)], 401)
    s = speed(t)
    j = int(np.argmax(s))
    if 0 < j < len(s) - 1:
        a, b, c = s[j - 1], s[j], s[j + 1]
        den = a - 2.0 * b + c
        if den < 0.0:
            return float(b - 0.125 * (c - a) ** 2 / den)
    return float(s[j])


# --------------------------------------------------------------------------------------------
# Angle profile and the two closed shapes


class AngleProfile:
    """The paper's angle profile ``theta(t)`` (module docstring), with ``theta(0) = 0``.

    Parameters
    ----------
    alpha: peak angular acceleration [rad/s²], > 0.
    coast: duration of each constant-acceleration phase [s], >= 0.

    Each phase has ``theta'' = a0 + a1 cos(k tau)`` in its local time ``tau``, so ``theta`` and all
    its derivatives have closed forms.
    """

    def __init__(self, alpha: float, coast: float):
        self.alpha = a = _real(alpha, "alpha", positive=True)
        self.coast = c = _real(coast, "coast", nonnegative=True)
        kr, kt = math.pi / RAMP_TIME, math.pi / TRANSITION_TIME
        phases = [  # duration, a0, a1, k
            (RAMP_TIME, 0.5 * a, -0.5 * a, kr),
            (c, a, 0.0, 0.0),
            (TRANSITION_TIME, 0.0, a, kt),
            (c, -a, 0.0, 0.0),
            (RAMP_TIME, -0.5 * a, -0.5 * a, kr),
        ]
        self._dur, self._a0, self._a1, self._k = (np.array(col) for col in zip(*phases))
        self._start = np.concatenate([[0.0], np.cumsum(self._dur)[:-1]])
        omega, theta = [0.0], [0.0]
        for dur, a0, a1, k in phases:
            w, th = self._integrals(np.array([dur]), a0, a1, k)
            theta.append(theta[-1] + omega[-1] * dur + th[0])
            omega.append(omega[-1] + w[0])
        self._omega0 = np.array(omega[:-1])
        self._theta0 = np.array(theta[:-1])
        self.duration = float(self._dur.sum())
        self.theta_end = theta[-1]
        #: peak angular speed [rad/s], reached halfway through the transition.
        self.omega_max = a * (0.5 * RAMP_TIME + c + TRANSITION_TIME / math.pi)

    @staticmethod
    def _integrals(tau, a0, a1, k):
        """∫ and ∫∫ of a0 + a1 cos(k s) over [0, tau] (a1 = 0 wherever k = 0)."""
        ks = np.where(k > 0.0, k, 1.0)
        s1 = np.where(k > 0.0, np.sin(ks * tau) / ks, tau)
        c2 = np.where(k > 0.0, (1.0 - np.cos(ks * tau)) / ks**2, 0.5 * tau**2)
        return a0 * tau + a1 * s1, 0.5 * a0 * tau**2 + a1 * c2

    def derivatives(self, t) -> np.ndarray:
        """``[theta, theta', theta'', theta''', theta'''']`` (5, n) at times ``t`` (n,) [s];
        at rest at 0 before the start and at :attr:`theta_end` after the end."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        tc = np.clip(t, 0.0, self.duration)
        i = np.clip(np.searchsorted(self._start, tc, side="right") - 1, 0, len(self._start) - 1)
        tau = tc - self._start[i]
        a0, a1, k = self._a0[i], self._a1[i], self._k[i]
        w, th = self._integrals(tau, a0, a1, k)
        cos, sin = np.cos(k * tau), np.sin(k * tau)
        out = np.stack(
            [
                self._theta0[i] + self._omega0[i] * tau + th,
                self._omega0[i] + w,
                a0 + a1 * cos,
                -a1 * k * sin,
                -a1 * k * k * cos,
            ]
        )
        out[1:, (t < 0.0) | (t > self.duration)] = 0.0
        return out


class AngleTrajectory(Trajectory):
    """A closed planar curve ``f(theta)`` at height ``z`` flown with an :class:`AngleProfile`
    chosen so that the peak path speed is ``v_max``.  Subclasses give the shape."""

    def __init__(
        self, v_max: float, radius: float = 5.0, z: float = 1.0, airframe: Airframe | None = None, heading: str = "yaw0"
    ):
        self.v_max = _real(v_max, "v_max", positive=True)
        self.radius = _real(radius, "radius", positive=True)
        self.z = _real(z, "z")
        alpha = ACCEL_FACTOR * self.v_max / self.radius
        self.profile = AngleProfile(alpha, self._coast(alpha))
        super().__init__(self.profile.duration, airframe, heading)

    @classmethod
    def from_v_avg(
        cls, v_avg: float, radius: float = 5.0, z: float = 1.0, airframe: Airframe | None = None, heading: str = "yaw0"
    ) -> "AngleTrajectory":
        """The trajectory whose measured :attr:`v_avg` is ``v_avg`` [m/s] (``v_max`` solved for
        numerically to 1e-9 relative)."""
        target = _real(v_avg, "v_avg", positive=True)

        @functools.lru_cache(maxsize=None)
        def gap(v_max: float) -> float:
            return cls(v_max, radius, z).v_avg - target

        # v_avg / v_max is nearly constant (exactly so on the circle): probe it, then bracket
        probe = 3.0 * target
        guess = target * probe / (gap(probe) + target)
        lo, hi = 0.99 * guess, 1.01 * guess
        while gap(lo) > 0.0:
            lo *= 0.9
        while gap(hi) < 0.0:
            hi *= 1.1
        v_max = _root(gap, lo, hi)
        return cls(v_max, radius, z, airframe, heading)

    # -- shape -----------------------------------------------------------------------------
    @abstractmethod
    def _shape(self, theta: np.ndarray) -> np.ndarray:
        """(5, n, 3): f(theta) and its derivatives 1..4 with respect to theta (z included in
        f itself, zero in the derivatives)."""

    def _speed_factor(self, theta: np.ndarray) -> np.ndarray:
        """|df/dtheta| [m/rad]."""
        return np.linalg.norm(self._shape(theta)[1], axis=-1)

    def _coast(self, alpha: float) -> float:
        """Coasting time for which the peak path speed is v_max."""
        c_circle = 1.0 / ACCEL_FACTOR - 0.5 * RAMP_TIME - TRANSITION_TIME / math.pi

        def gap(coast: float) -> float:
            prof = AngleProfile(alpha, coast)

            def speed(t):
                th = prof.derivatives(t)
                return th[1] * self._speed_factor(th[0])

            return _peak(speed, prof.duration) - self.v_max

        if gap(0.0) >= 0.0:
            raise ValueError(
                f"{type(self).__name__}: the speed profile with a = {ACCEL_FACTOR} "
                f"v_max already exceeds v_max = {self.v_max} without coasting"
            )
        hi = c_circle
        while gap(hi) < 0.0:
            hi *= 2.0
        return _root(gap, 0.0, hi)

    def _flat(self, t: np.ndarray) -> np.ndarray:
        th = self.profile.derivatives(t)
        f = self._shape(th[0])
        t1, t2, t3, t4 = (d[:, None] for d in th[1:])
        return np.stack(
            [
                f[0],
                f[1] * t1,
                f[2] * t1**2 + f[1] * t2,
                f[3] * t1**3 + 3.0 * f[2] * t1 * t2 + f[1] * t3,
                f[4] * t1**4 + 6.0 * f[3] * t1**2 * t2 + f[2] * (3.0 * t2**2 + 4.0 * t1 * t3) + f[1] * t4,
            ]
        )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(v_max={self.v_max:.6g}, radius={self.radius:g}, "
            f"z={self.z:g}; duration={self.duration:.4g} s, v_avg={self.v_avg:.4g} m/s)"
        )


class Circle(AngleTrajectory):
    """Circle ``x = r sin(theta), y = r cos(theta)`` at height ``z`` (clockwise seen from above).
    Peak speed ``v_max`` [m/s]; see the module docstring for the profile."""

    def _shape(self, theta):
        r, s, c = self.radius, np.sin(theta), np.cos(theta)
        zero = np.zeros_like(theta)
        return np.stack(
            [
                np.stack([r * s, r * c, zero + self.z], axis=-1),
                np.stack([r * c, -r * s, zero], axis=-1),
                np.stack([-r * s, -r * c, zero], axis=-1),
                np.stack([-r * c, r * s, zero], axis=-1),
                np.stack([r * s, r * c, zero], axis=-1),
            ]
        )

    def _coast(self, alpha: float) -> float:
        # r theta' peaks at r * omega_max = v_max: closed form.
        return 1.0 / ACCEL_FACTOR - 0.5 * RAMP_TIME - TRANSITION_TIME / math.pi


class Lemniscate(AngleTrajectory):
    """Lemniscate ``x = r cos(theta), y = r sin(theta) cos(theta)`` at height ``z``.  Peak path
    speed ``v_max`` [m/s] (coasting time solved for numerically)."""

    def _shape(self, theta):
        r, s, c = self.radius, np.sin(theta), np.cos(theta)
        s2, c2 = np.sin(2.0 * theta), np.cos(2.0 * theta)
        zero = np.zeros_like(theta)
        return np.stack(
            [
                np.stack([r * c, 0.5 * r * s2, zero + self.z], axis=-1),
                np.stack([-r * s, r * c2, zero], axis=-1),
                np.stack([-r * c, -2.0 * r * s2, zero], axis=-1),
                np.stack([r * s, -4.0 * r * c2, zero], axis=-1),
                np.stack([r * c, 8.0 * r * s2, zero], axis=-1),
            ]
        )


# --------------------------------------------------------------------------------------------
# Hover and random waypoints


class Hover(Trajectory):
    """Hold ``position`` (3,) [m] with yaw 0 for ``duration`` seconds."""

    def __init__(
        self, position: Sequence[float], duration: float, airframe: Airframe | None = None, heading: str = "yaw0"
    ):
        self.position = _point(position, "position")
        super().__init__(_real(duration, "duration", positive=True), airframe, heading)

    def _flat(self, t):
        d = np.zeros((5, len(t), 3))
        d[0] = self.position
        return d

    def __repr__(self) -> str:
        return f"Hover(position={self.position.tolist()}, duration={self.duration:g})"


# C4 "smoothstep": s(0) = 0, s(1) = 1, derivatives 1..4 zero at both ends.
_SMOOTH = np.array([0, 0, 0, 0, 0, 126, -420, 540, -315, 70], dtype=float)
_SMOOTH_D = [_SMOOTH] + [P.polyder(_SMOOTH, k) for k in range(1, 5)]
_SMOOTH_PEAK_D1 = 630.0 / 256.0  # s'(1/2)
_SMOOTH_PEAK_D2 = float(np.max(np.abs(P.polyval(np.linspace(0, 1, 20001), _SMOOTH_D[2]))))


class RandomWaypoints(Trajectory):
    """Rest-to-rest flights between random targets, for data collection (docs/design.md, "The experiments").

    Starting at ``start``, each target lies ``min_distance``..``max_distance`` metres from the
    previous one in a uniformly random direction, inside ``bounds`` (rejection sampling).  Each leg
    follows the straight line with the C4 smoothstep ``s(tau) = 126 tau^5 - 420 tau^6 + 540 tau^7
    - 315 tau^8 + 70 tau^9`` (velocity to snap zero at both ends), timed so that its peak speed is
    at most ``peak_speed`` [m/s] and its peak acceleration at most ``max_acceleration`` [m/s²]
    (which also bounds the snap, to about ``7.1 max_acceleration² / distance`` [m/s⁴]); the
    vehicle then hovers ``dwell`` seconds at the target.  ``seed`` makes it reproducible.
    """

    def __init__(
        self,
        n_waypoints: int = 10,
        seed: int | None = None,
        *,
        start: Sequence[float] = (0.0, 0.0, 1.0),
        min_distance: float = 1.5,
        max_distance: float = 4.5,
        peak_speed: float = 4.0,
        max_acceleration: float = 3.0,
        dwell: float = 0.0,
        bounds: Sequence[Sequence[float]] = ((-5.0, 5.0), (-5.0, 5.0), (0.5, 4.0)),
        airframe: Airframe | None = None,
        heading: str = "yaw0",
    ):
        if isinstance(n_waypoints, bool) or not isinstance(n_waypoints, (int, np.integer)) or n_waypoints < 1:
            raise ValueError(f"n_waypoints: expected a positive integer, got {n_waypoints!r}")
        self.seed = seed
        d_min = _real(min_distance, "min_distance", positive=True)
        d_max = _real(max_distance, "max_distance", positive=True)
        if d_max < d_min:
            raise ValueError(f"max_distance: {d_max!r} is below min_distance = {d_min!r}")
        v_peak = _real(peak_speed, "peak_speed", positive=True)
        a_max = _real(max_acceleration, "max_acceleration", positive=True)
        self.dwell = _real(dwell, "dwell", nonnegative=True)
        try:
            box = np.array(bounds, dtype=float)
        except (TypeError, ValueError):
            box = None
        if box is None or box.shape != (3, 2) or not np.all(np.isfinite(box)) or np.any(box[:, 1] <= box[:, 0]):
            raise ValueError(
                f"bounds: expected ((xmin, xmax), (ymin, ymax), (zmin, zmax)) with min < max, got {bounds!r}"
            )
        self.bounds = box
        start = _point(start, "start")
        if np.any(start < box[:, 0]) or np.any(start > box[:, 1]):
            raise ValueError(f"start: {start.tolist()} lies outside bounds {box.tolist()}")

        rng = np.random.default_rng(seed)
        points = [start]
        for i in range(int(n_waypoints)):
            for _ in range(10000):
                direction = rng.normal(size=3)
                direction /= np.linalg.norm(direction)
                cand = points[-1] + rng.uniform(d_min, d_max) * direction
                if np.all(cand >= box[:, 0]) and np.all(cand <= box[:, 1]):
                    break
            else:
                raise ValueError(
                    f"bounds: found no target {d_min}-{d_max} m from waypoint {i} "
                    f"{points[-1].tolist()} inside {box.tolist()}"
                )
            points.append(cand)
        #: (n_waypoints + 1, 3): the start and the targets [m].
        self.waypoints = np.array(points)
        dist = np.linalg.norm(np.diff(self.waypoints, axis=0), axis=-1)
        #: (n_waypoints,): duration of each leg, without the dwell [s].
        self.leg_durations = np.maximum(dist * _SMOOTH_PEAK_D1 / v_peak, np.sqrt(dist * _SMOOTH_PEAK_D2 / a_max))
        self._start = np.concatenate([[0.0], np.cumsum(self.leg_durations + self.dwell)[:-1]])
        super().__init__(float(np.sum(self.leg_durations + self.dwell)), airframe, heading)

    def _flat(self, t):
        legs = self.leg_durations
        i = np.clip(np.searchsorted(self._start, t, side="right") - 1, 0, len(legs) - 1)
        tau = np.clip((t - self._start[i]) / legs[i], 0.0, 1.0)  # 1 during the dwell
        delta = self.waypoints[i + 1] - self.waypoints[i]
        d = np.empty((5, len(t), 3))
        d[0] = self.waypoints[i] + P.polyval(tau, _SMOOTH)[:, None] * delta
        for k in range(1, 5):
            d[k] = (P.polyval(tau, _SMOOTH_D[k]) / legs[i] ** k)[:, None] * delta
        return d

    def __repr__(self) -> str:
        return (
            f"RandomWaypoints(n_waypoints={len(self.waypoints) - 1}, seed={self.seed!r}; "
            f"duration={self.duration:.4g} s)"
        )


# --------------------------------------------------------------------------------------------
# Convenience constructors


def _angle_trajectory(cls, v_max, v_avg, radius, z, airframe, heading):
    if (v_max is None) == (v_avg is None):
        raise ValueError(
            f"{cls.__name__.lower()}: give exactly one of v_max and v_avg, got v_max={v_max!r}, v_avg={v_avg!r}"
        )
    if v_avg is not None:
        return cls.from_v_avg(v_avg, radius, z, airframe, heading)
    return cls(v_max, radius, z, airframe, heading)


def circle(
    v_max: float | None = None,
    *,
    v_avg: float | None = None,
    radius: float = 5.0,
    z: float = 1.0,
    airframe: Airframe | None = None,
    heading: str = "yaw0",
) -> Circle:
    """A :class:`Circle` by peak speed ``v_max`` or by measured average speed ``v_avg`` [m/s]."""
    return _angle_trajectory(Circle, v_max, v_avg, radius, z, airframe, heading)


def lemniscate(
    v_max: float | None = None,
    *,
    v_avg: float | None = None,
    radius: float = 5.0,
    z: float = 1.0,
    airframe: Airframe | None = None,
    heading: str = "yaw0",
) -> Lemniscate:
    """A :class:`Lemniscate` by peak speed ``v_max`` or by average speed ``v_avg`` [m/s]."""
    return _angle_trajectory(Lemniscate, v_max, v_avg, radius, z, airframe, heading)


def hover(position: Sequence[float], duration: float, airframe: Airframe | None = None, heading: str = "yaw0") -> Hover:
    """Hold ``position`` [m] for ``duration`` [s]."""
    return Hover(position, duration, airframe, heading)


def random_waypoints(n_waypoints: int = 10, seed: int | None = None, **kwargs) -> RandomWaypoints:
    """A :class:`RandomWaypoints` trajectory (keyword arguments as there)."""
    return RandomWaypoints(n_waypoints, seed, **kwargs)


class CtbrReference:
    """A trajectory's reference for model ``quadrotor_ctbr``: the state ``[p, q, v]`` (with
    ``with_rates`` also ``w``) and the input ``[c, w_cmd]``: the collective thrust normalised to
    ``n_rotors * max_thrust`` (the mean of the rotor thrusts) and the rate commands that make the
    first-order rate response (time constant ``rate_time_constant``) follow the flat reference's
    body rates, ``w_cmd = w + tau w'``.  Wraps any :class:`Trajectory`."""

    _H = 1e-3  # finite-difference step of w' [s]

    def __init__(self, traj: Trajectory, with_rates: bool = True, rate_time_constant: float = 0.0):
        self.traj = traj
        self.with_rates = bool(with_rates)
        self.tau = float(rate_time_constant)
        self.duration = traj.duration
        self.airframe = traj.airframe

    def __getattr__(self, name):
        # speeds, path length, heading ...: the wrapped trajectory's (not the private state)
        if name.startswith("_") or name == "traj":
            raise AttributeError(name)
        return getattr(self.traj, name)

    def __repr__(self) -> str:
        return f"CtbrReference({self.traj!r}, rate_time_constant={self.tau!r})"

    def sample_times(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        X, U = self.traj.sample_times(t)
        nx = 13 if self.with_rates else 10
        w = X[:, 10:13]
        if self.tau > 0:
            Xp, _ = self.traj.sample_times(t + self._H)
            Xm, _ = self.traj.sample_times(t - self._H)
            w = w + self.tau * (Xp[:, 10:13] - Xm[:, 10:13]) / (2 * self._H)
        return X[:, :nx], np.concatenate([U.mean(axis=-1, keepdims=True), w], axis=-1)

    def sample(self, t: float):
        X, U = self.sample_times([t])
        return X[0], U[0]

    def sample_grid(self, t0: float, dt: float, n: int):
        return self.sample_times(t0 + dt * np.arange(int(n)))
