"""The paper's simplified quadrotor simulator (:class:`SimplifiedSim`: drag, force and torque noise, motor
noise, RK4 substeps) and the nominal model in plain numpy.  The equations and the disturbances: docs/lab.md.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..config import Airframe
from .plant import NU, NX, check_input, check_state, finite_array

__all__ = [
    "SimplifiedSim",
    "Disturbances",
    "nominal_dynamics",
    "ctbr_dynamics",
    "CtbrSim",
    "rk4_step",
    "rotation_matrix",
    "DEFAULT_SUBSTEP",
    "DRAG_QUADRATIC",
    "DRAG_LINEAR",
    "FORCE_NOISE_STD",
    "TORQUE_NOISE_STD",
]

DEFAULT_SUBSTEP = 5e-4  #: integration substep of the simulator [s]
DRAG_QUADRATIC = 0.08  #: body-frame quadratic drag coefficient c_q [kg/m]
DRAG_LINEAR = (0.3, 0.3, 0.0)  #: body-frame linear (rotor) drag coefficients c_l [kg/s]
FORCE_NOISE_STD = 0.005  #: std of the body-frame force noise per axis and substep [N]
TORQUE_NOISE_STD = 0.005  #: std of the body torque noise per axis and substep [N m]


# --------------------------------------------------------------------------------------------
# Airframe constants and the component-wise derivative


@dataclass(frozen=True)
class _Consts:
    mass: float
    gravity: float
    max_thrust: float
    inertia: np.ndarray  # (3,) diagonal of J [kg m²]
    torque_map: np.ndarray  # (3, n_rotors): tau = torque_map @ T  [m]
    gyro: tuple  # (kx, ky, kz): w'_i += -k_i * w_j * w_k
    nu: int = NU  # number of rotors


@functools.lru_cache(maxsize=32)
def _consts(airframe: Airframe) -> _Consts:
    jx, jy, jz = (float(j) for j in airframe.inertia)
    torque_map = np.array([airframe.rotor_y, [-r for r in airframe.rotor_x], airframe.yaw_coeff], dtype=float)
    torque_map.setflags(write=False)
    inertia = np.array([jx, jy, jz])
    inertia.setflags(write=False)
    return _Consts(
        mass=float(airframe.mass),
        gravity=float(airframe.gravity),
        max_thrust=float(airframe.max_thrust),
        inertia=inertia,
        torque_map=torque_map,
        gyro=((jz - jy) / jx, (jx - jz) / jy, (jy - jx) / jz),
        nu=len(airframe.rotor_x),
    )


def _airframe(airframe) -> Airframe:
    if airframe is None:
        return Airframe()
    if not isinstance(airframe, Airframe):
        raise ValueError(f"airframe: expected an nmpcgen.config.Airframe, got {type(airframe).__name__} {airframe!r}")
    return airframe


def _xdot(s, thrust, ax, ay, az, fx, fy, fz, drag, gyro, g):
    """State derivative, component by component; works on Python floats and on numpy arrays.

    ``s``: the 13 state components; ``thrust``: collective thrust per mass [m/s²]; ``ax, ay, az``:
    ``J^-1 tau`` [rad/s²]; ``fx, fy, fz``: extra body-frame force per mass [m/s²]; ``drag``: None
    or ``(cqx, cqy, cqz, clx, cly, clz)`` divided by the mass; ``gyro``: see :class:`_Consts`;
    ``g``: gravity [m/s²].  Returns a tuple of the 13 derivative components.
    """
    _, _, _, qw, qx, qy, qz, vx, vy, vz, wx, wy, wz = s
    xx, yy, zz = qx * qx, qy * qy, qz * qz
    xy, xz, yz = qx * qy, qx * qz, qy * qz
    wx_, wy_, wz_ = qw * qx, qw * qy, qw * qz
    r00, r01, r02 = 1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz_), 2.0 * (xz + wy_)
    r10, r11, r12 = 2.0 * (xy + wz_), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx_)
    r20, r21, r22 = 2.0 * (xz - wy_), 2.0 * (yz + wx_), 1.0 - 2.0 * (xx + yy)
    bx, by, bz = fx, fy, fz + thrust
    if drag is not None:
        cqx, cqy, cqz, clx, cly, clz = drag
        vbx = r00 * vx + r10 * vy + r20 * vz
        vby = r01 * vx + r11 * vy + r21 * vz
        vbz = r02 * vx + r12 * vy + r22 * vz
        bx = bx - (cqx * abs(vbx) + clx) * vbx
        by = by - (cqy * abs(vby) + cly) * vby
        bz = bz - (cqz * abs(vbz) + clz) * vbz
    kx, ky, kz = gyro
    return (
        vx,
        vy,
        vz,
        -0.5 * (wx * qx + wy * qy + wz * qz),
        0.5 * (wx * qw + wz * qy - wy * qz),
        0.5 * (wy * qw - wz * qx + wx * qz),
        0.5 * (wz * qw + wy * qx - wx * qy),
        r00 * bx + r01 * by + r02 * bz,
        r10 * bx + r11 * by + r12 * bz,
        r20 * bx + r21 * by + r22 * bz - g,
        ax - kx * wy * wz,
        ay - ky * wz * wx,
        az - kz * wx * wy,
    )


def _batch(value, name: str, n: int, what: str) -> np.ndarray:
    return finite_array(value, name, n, what, batch=True)


def _batched_xdot(x: np.ndarray, u: np.ndarray, c: _Consts, drag) -> np.ndarray:
    try:
        shape = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    except ValueError:
        raise ValueError(
            f"x and u: batch shapes {x.shape[:-1]} and {u.shape[:-1]} do not "
            f"broadcast; expected x (..., {NX}) and u (..., {c.nu}) with matching "
            f"leading dimensions"
        ) from None
    thrusts = c.max_thrust * u
    alpha = (thrusts @ c.torque_map.T) / c.inertia
    comps = _xdot(
        tuple(np.broadcast_to(x[..., i], shape) for i in range(NX)),
        thrusts.sum(axis=-1) / c.mass,
        alpha[..., 0],
        alpha[..., 1],
        alpha[..., 2],
        0.0,
        0.0,
        0.0,
        drag,
        c.gyro,
        c.gravity,
    )
    return np.stack(np.broadcast_arrays(*comps), axis=-1)


# --------------------------------------------------------------------------------------------
# Public numpy helpers


def nominal_dynamics(x, u, airframe: Airframe | None = None) -> np.ndarray:
    """State derivative ``x'`` of the nominal model (docs/design.md, "The nominal models").

    Parameters
    ----------
    x: array (..., 13) of states ``[p (m), q (unit, w-x-y-z), v (m/s, world), w (rad/s, body)]``.
    u: array (..., n_rotors) of normalised rotor thrusts (used as given, not saturated).
    airframe: the vehicle; default ``Airframe()`` (the paper's).

    Returns
    -------
    array of the broadcast batch shape plus (13,): ``[p', q', v' (m/s²), w' (rad/s²)]``.
    """
    x = _batch(x, "x", NX, "states")
    c = _consts(_airframe(airframe))
    u = _batch(u, "u", c.nu, "normalised rotor thrusts")
    return _batched_xdot(x, u, c, None)


def ctbr_dynamics(x, u, airframe: Airframe | None = None, rate_time_constant: float = 0.05) -> np.ndarray:
    """State derivative ``x'`` of the nominal collective-thrust + body-rate model
    (``quadrotor_ctbr`` with a rate state), the numpy twin of :func:`nmpcgen.vehicle.ctbr_dynamics`.

    ``x`` (..., 13) ``[p, q, v, w]``; ``u`` (..., 4) ``[c, w_cmd]``: the collective thrust
    normalised to ``n_rotors * max_thrust`` (used as given) and the body-rate commands [rad/s],
    which the rates follow with the first-order ``rate_time_constant`` [s].  ``rate_time_constant = 0``
    is the model without a rate state: the rates are the commands (the state's ``w`` is not read and
    its derivative is zero), so the first 10 entries are the 10-state model's ``[p, q, v]'``."""
    af = _airframe(airframe)
    x = _batch(x, "x", NX, "states")
    u = _batch(u, "u", 4, "CTBR inputs [c, w_cmd]")
    tau = _rate_time_constant(rate_time_constant)
    shape = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    x = np.broadcast_to(x, shape + (NX,))
    u = np.broadcast_to(u, shape + (4,))
    qw, qx, qy, qz = (x[..., i] for i in range(3, 7))
    wx, wy, wz = (u[..., i] for i in range(1, 4)) if tau == 0 else (x[..., i] for i in range(10, 13))
    acc = u[..., 0] * len(af.rotor_x) * af.max_thrust / af.mass
    out = np.empty(shape + (NX,))
    out[..., 0:3] = x[..., 7:10]
    out[..., 3] = 0.5 * (-wx * qx - wy * qy - wz * qz)
    out[..., 4] = 0.5 * (wx * qw + wz * qy - wy * qz)
    out[..., 5] = 0.5 * (wy * qw - wz * qx + wx * qz)
    out[..., 6] = 0.5 * (wz * qw + wy * qx - wx * qy)
    out[..., 7] = acc * 2.0 * (qx * qz + qw * qy)
    out[..., 8] = acc * 2.0 * (qy * qz - qw * qx)
    out[..., 9] = acc * (1.0 - 2.0 * (qx * qx + qy * qy)) - af.gravity
    out[..., 10:13] = 0.0 if tau == 0 else (u[..., 1:4] - x[..., 10:13]) / tau
    return out


def rk4_step(x, u, dt: float, airframe: Airframe | None = None) -> np.ndarray:
    """One classic RK4 step of :func:`nominal_dynamics` over ``dt`` seconds with ``u`` held.

    No quaternion renormalisation (this is the discretisation the OCP uses, docs/design.md, "The optimal control problem").  Accepts
    batches like :func:`nominal_dynamics`.
    """
    x = _batch(x, "x", NX, "states")
    c = _consts(_airframe(airframe))
    u = _batch(u, "u", c.nu, "normalised rotor thrusts")
    dt = _positive(dt, "dt")
    k1 = _batched_xdot(x, u, c, None)
    k2 = _batched_xdot(x + 0.5 * dt * k1, u, c, None)
    k3 = _batched_xdot(x + 0.5 * dt * k2, u, c, None)
    k4 = _batched_xdot(x + dt * k3, u, c, None)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rotation_matrix(q) -> np.ndarray:
    """Body-to-world rotation matrix (..., 3, 3) of quaternions ``q`` (..., 4), w-x-y-z, with the
    polynomial formula of the module docstring (exact rotation for unit quaternions)."""
    q = _batch(q, "q", 4, "quaternions w-x-y-z")
    w, x, y, z = (q[..., i] for i in range(4))
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def _positive(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: expected a positive number of seconds, got {type(value).__name__} {value!r}")
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name}: expected a positive finite number of seconds, got {value!r}")
    return value


def _rate_time_constant(value) -> float:
    """The inner loop's rate time constant [s] as a float: finite and >= 0 (0: the rates follow the
    commands at once, as far as the rotors allow); anything else is a ValueError naming it."""
    what = "a number of seconds >= 0 (the inner loop's rate response; 0: as fast as the rotors allow)"
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"rate_time_constant: expected {what}, got {type(value).__name__} {value!r}")
    value = float(value)
    if not math.isfinite(value) or value < 0.0:
        raise ValueError(f"rate_time_constant: expected {what}, got {value!r}")
    return value


def _flag(value, name: str) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name}: expected True or False, got {type(value).__name__} {value!r}")
    return bool(value)


# --------------------------------------------------------------------------------------------
# The simulator


@dataclass(frozen=True)
class Disturbances:
    """What the simulator injected during its last :meth:`SimplifiedSim.step`, one row per
    substep (zeros, or the saturated command, where a disturbance was switched off)."""

    force: np.ndarray  #: (n, 3) body-frame force noise f_n [N]
    torque: np.ndarray  #: (n, 3) body torque noise tau_n [N m]
    u_applied: np.ndarray  #: (n, n_rotors) normalised thrusts after saturation and motor noise


class SimplifiedSim:
    """The simplified simulator of Salzmann et al. (2023): the nominal model plus drag, force and
    torque noise and motor noise, integrated with RK4 at ``substep`` seconds.  Implements
    :class:`nmpcgen.lab.plant.Plant`.

    Parameters
    ----------
    airframe: the vehicle, default ``Airframe()`` (the paper's).
    substep: integration step [s], default 0.5 ms.
    drag, force_torque_noise, motor_noise: switch each disturbance on or off.  They are plain
        attributes and may be changed between steps.
    seed: seed of :attr:`rng`.
    drag_quadratic: ``c_q`` [kg/m], a number or one per body axis.
    drag_linear: ``c_l`` [kg/s], one per body axis.
    force_noise_std, torque_noise_std: noise standard deviations [N], [N m] per axis and substep.

    :meth:`perfect` builds the disturbance-free simulator (the "Perfect" row of the paper's
    tables): exactly the nominal model, integrated at the fine substep.
    """

    def __init__(
        self,
        airframe: Airframe | None = None,
        *,
        substep: float = DEFAULT_SUBSTEP,
        drag: bool = True,
        force_torque_noise: bool = True,
        motor_noise: bool = True,
        seed: int | None = None,
        drag_quadratic: float | Sequence[float] = DRAG_QUADRATIC,
        drag_linear: Sequence[float] = DRAG_LINEAR,
        force_noise_std: float = FORCE_NOISE_STD,
        torque_noise_std: float = TORQUE_NOISE_STD,
    ):
        self.airframe = _airframe(airframe)
        self.substep = _positive(substep, "substep")
        self.drag = _flag(drag, "drag")
        self.force_torque_noise = _flag(force_torque_noise, "force_torque_noise")
        self.motor_noise = _flag(motor_noise, "motor_noise")
        self.drag_quadratic = _coeffs(drag_quadratic, "drag_quadratic")
        self.drag_linear = _coeffs(drag_linear, "drag_linear")
        self.force_noise_std = _nonnegative(force_noise_std, "force_noise_std")
        self.torque_noise_std = _nonnegative(torque_noise_std, "torque_noise_std")
        self._c = _consts(self.airframe)
        m = self._c.mass
        self._drag = tuple(k / m for k in self.drag_quadratic + self.drag_linear)
        self.rng = np.random.default_rng(seed)
        #: What the last :meth:`step` injected (None before the first step).
        self.last_disturbances: Disturbances | None = None

    @classmethod
    def perfect(
        cls, airframe: Airframe | None = None, *, substep: float = DEFAULT_SUBSTEP, seed: int | None = None
    ) -> "SimplifiedSim":
        """The disturbance-free simulator: no drag, no noise."""
        return cls(airframe, substep=substep, drag=False, force_torque_noise=False, motor_noise=False, seed=seed)

    @property
    def is_perfect(self) -> bool:
        """True when every disturbance is switched off."""
        return not (self.drag or self.force_torque_noise or self.motor_noise)

    def __repr__(self) -> str:
        return (
            f"SimplifiedSim(substep={self.substep!r}, drag={self.drag}, "
            f"force_torque_noise={self.force_torque_noise}, motor_noise={self.motor_noise})"
        )

    # -- Plant protocol ------------------------------------------------------------------------
    def seed(self, seed: int | None) -> None:
        """Restart :attr:`rng` from ``seed``."""
        self.rng = np.random.default_rng(seed)

    def reset(self, x0) -> np.ndarray:
        """Validate ``x0`` (13,) and return it as a new array with its quaternion normalised."""
        self.last_disturbances = None
        return check_state(x0, "x0")

    def step(self, x, u, dt: float) -> np.ndarray:
        """Integrate from state ``x`` (13,) with command ``u`` (n_rotors,) for ``dt`` seconds.

        ``dt`` must be a whole number of substeps (within 1e-9 relative).  ``u`` is saturated to
        ``[0, 1]``; noise is drawn from :attr:`rng` for every substep.  Returns the new state.
        """
        x = check_state(x, "x")
        c = self._c
        u = np.clip(check_input(u, "u", c.nu), 0.0, 1.0)
        n = self._substeps(dt)
        h = self.substep

        if self.force_torque_noise:
            force = self.rng.normal(0.0, self.force_noise_std, size=(n, 3))
            torque = self.rng.normal(0.0, self.torque_noise_std, size=(n, 3))
        else:
            force = np.zeros((n, 3))
            torque = np.zeros((n, 3))
        if self.motor_noise:
            err = self.rng.normal(0.1 * (u / 1.3) ** 2, 0.02 * np.sqrt(u), size=(n, c.nu))
            u_applied = np.clip(u - err, 0.0, 1.0)
        else:
            u_applied = np.broadcast_to(u, (n, c.nu))
        self.last_disturbances = Disturbances(force, torque, u_applied)

        thrusts = c.max_thrust * u_applied
        per_sub = np.empty((n, 7))
        per_sub[:, 0] = thrusts.sum(axis=1) / c.mass
        per_sub[:, 1:4] = (thrusts @ c.torque_map.T + torque) / c.inertia
        per_sub[:, 4:7] = force / c.mass
        return self._integrate(x, per_sub.tolist(), h)

    # -- extras --------------------------------------------------------------------------------
    def derivative(self, x, u) -> np.ndarray:
        """Deterministic part of the simulator's continuous-time model: :func:`nominal_dynamics`
        plus drag if :attr:`drag` is on, with ``u`` saturated to ``[0, 1]`` and no noise.
        Vectorised: ``x`` (..., 13), ``u`` (..., 4)."""
        x = _batch(x, "x", NX, "states")
        u = np.clip(_batch(u, "u", self._c.nu, "normalised rotor thrusts"), 0.0, 1.0)
        return _batched_xdot(x, u, self._c, self._drag if self.drag else None)

    def _substeps(self, dt) -> int:
        dt = _positive(dt, "dt")
        n = round(dt / self.substep)
        if n < 1 or abs(n * self.substep - dt) > 1e-9 * dt:
            raise ValueError(
                f"dt: {dt!r} s is not a whole multiple of the simulator substep "
                f"{self.substep!r} s (within 1e-9 relative)"
            )
        return n

    def _integrate(self, x: np.ndarray, per_sub: list, h: float) -> np.ndarray:
        """RK4 over the substeps on Python floats; ``per_sub`` holds, per substep, thrust/m,
        J^-1 tau (3) and f_n/m (3)."""
        drag = self._drag if self.drag else None
        gyro, g = self._c.gyro, self._c.gravity
        f = _xdot
        hh, h6 = 0.5 * h, h / 6.0
        s = x.tolist()
        for th, ax, ay, az, fx, fy, fz in per_sub:
            k1 = f(s, th, ax, ay, az, fx, fy, fz, drag, gyro, g)
            k2 = f([a + hh * b for a, b in zip(s, k1)], th, ax, ay, az, fx, fy, fz, drag, gyro, g)
            k3 = f([a + hh * b for a, b in zip(s, k2)], th, ax, ay, az, fx, fy, fz, drag, gyro, g)
            k4 = f([a + h * b for a, b in zip(s, k3)], th, ax, ay, az, fx, fy, fz, drag, gyro, g)
            s = [a + h6 * (b1 + 2.0 * (b2 + b3) + b4) for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4)]
            inv = 1.0 / math.sqrt(s[3] * s[3] + s[4] * s[4] + s[5] * s[5] + s[6] * s[6])
            s[3] *= inv
            s[4] *= inv
            s[5] *= inv
            s[6] *= inv
        out = np.array(s)
        if not np.all(np.isfinite(out)):
            raise FloatingPointError(f"simulation diverged: state became {out.tolist()}")
        return out


def _coeffs(value, name: str) -> tuple:
    if isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool):
        value = (value,) * 3
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != (3,) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(
            f"{name}: expected a non-negative number or 3 non-negative numbers (one per body axis), got {value!r}"
        )
    return tuple(arr.tolist())


def _nonnegative(value, name: str) -> float:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float, np.integer, np.floating))
        or not math.isfinite(value)
        or value < 0
    ):
        raise ValueError(f"{name}: expected a non-negative finite number, got {value!r}")
    return float(value)


# --------------------------------------------------------------------------------------------
# Collective thrust + body rates through a flight controller's inner loop


def _fit(base: np.ndarray, extra: np.ndarray) -> float:
    """The largest s in [0, 1] that keeps ``base + s extra`` inside [0, 1] (rotors whose ``base``
    is already outside do not limit it)."""
    s = 1.0
    for b, e in zip(base.tolist(), extra.tolist()):
        if e > 0.0 and b + e > 1.0:
            s = min(s, max(1.0 - b, 0.0) / e)
        elif e < 0.0 and b + e < 0.0:
            s = min(s, max(b, 0.0) / -e)
    return s


class CtbrSim:
    """The simulator in CTBR mode: the same rigid body, drag and noise as :class:`SimplifiedSim`,
    driven through a body-rate controller that runs faster than the MPC (as on a flight
    controller).  Implements :class:`nmpcgen.plant.Plant` for model ``quadrotor_ctbr``.

    Input ``u = [c, wx_cmd, wy_cmd, wz_cmd]``: collective thrust normalised to [0, 1] of
    ``n_rotors * max_thrust``, body-rate commands [rad/s].  Every ``controller_dt`` seconds the
    controller asks for the angular acceleration ``k (w_cmd - w)`` (``k = (1 - exp(-controller_dt /
    rate_time_constant)) / controller_dt``, so that the sampled loop responds as the first order),
    i.e. the torque ``tau = J k (w_cmd - w) + w x J w``, and allocates ``[c n T_max, tau]`` to the
    rotors (matrix inverse for 4 rotors, minimum-norm for more).  Where that leaves [0, 1], the
    mixer keeps attitude control as flight controllers' mixers do: roll and pitch first (scaled
    down only where they alone span more than the rotors' range), the collective thrust shifted
    by what they need to fit (thrust gives way to attitude), then as much of the yaw torque as
    still fits.  The rotor commands then pass through the motor noise.  With ``with_rates`` (the model with a rate state,
    ``ctbr.rate_time_constant > 0``) the plant's state is the 13-state ``[p, q, v, w]``; without it
    the 10-state ``[p, q, v]`` and the body rates stay inside the plant.

    ``perfect=True``: no drag, no noise (the "Perfect" case)."""

    def __init__(
        self,
        airframe: Airframe | None = None,
        rate_time_constant: float = 0.05,
        *,
        with_rates: bool = True,
        controller_dt: float = 1e-3,
        perfect: bool = False,
        seed: int | None = None,
        **sim_kwargs,
    ):
        if perfect:
            sim_kwargs.update(drag=False, force_torque_noise=False, motor_noise=False)
        self.sim = SimplifiedSim(airframe, seed=seed, **sim_kwargs)
        af = self.sim.airframe
        tau = _rate_time_constant(rate_time_constant)
        self.with_rates = _flag(with_rates, "with_rates")
        self.controller_dt = _positive(controller_dt, "controller_dt")
        #: the rate loop's gain: chosen so that the sampled response (torque held over a controller
        #: period) equals the continuous first-order one, w_cmd - w decaying as exp(-t / tau)
        #: (``rate_time_constant = 0``: deadbeat, the whole rate error in one controller period, as far
        #: as the rotors reach)
        self.gain = (-math.expm1(-self.controller_dt / tau) if tau > 0 else 1.0) / self.controller_dt
        self._nsub = self.sim._substeps(self.controller_dt)
        n = len(af.rotor_x)
        m = np.array([[1.0] * n, af.rotor_y, [-x for x in af.rotor_x], af.yaw_coeff], dtype=float)
        self._alloc = np.linalg.inv(m) if n == 4 else np.linalg.pinv(m)
        self._mix = self._alloc / af.max_thrust  # [sum T, tau] -> normalised rotor commands
        self.rate_time_constant = tau
        self._n = n
        self._w = np.zeros(3)
        self.nx = 13 if self.with_rates else 10

    @property
    def rng(self):
        return self.sim.rng

    def seed(self, seed: int | None) -> None:
        self.sim.seed(seed)

    @property
    def is_perfect(self) -> bool:
        return self.sim.is_perfect

    def reset(self, x0) -> np.ndarray:
        x = np.asarray(x0, dtype=float)
        if x.shape != (self.nx,):
            raise ValueError(
                f"x0: expected shape ({self.nx},) ([p, q, v{', w' if self.with_rates else ''}]), got shape {x.shape}"
            )
        full = np.concatenate([x, np.zeros(3)]) if not self.with_rates else x
        full = self.sim.reset(full)
        self._w = full[10:13].copy()
        return full[: self.nx]

    def __repr__(self) -> str:
        return (
            f"CtbrSim(rate_time_constant={self.rate_time_constant!r}, controller_dt={self.controller_dt!r}, "
            f"with_rates={self.with_rates}, drag={self.sim.drag}, force_torque_noise={self.sim.force_torque_noise}, "
            f"motor_noise={self.sim.motor_noise})"
        )

    def rotor_commands(self, x13: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The inner loop's rotor commands in [0, 1] for state ``x13`` and CTBR input ``u`` (yaw,
        then roll and pitch, given up where the rotors saturate; see the class docstring)."""
        c = self.sim._c
        w = x13[10:13]
        alpha = self.gain * (u[1:4] - w)
        J = c.inertia
        tau = J * alpha + np.cross(w, J * w)
        base = self._mix[:, 0] * (np.clip(u[0], 0.0, 1.0) * self._n * c.max_thrust)
        rp = self._mix[:, 1:3] @ tau[0:2]
        yaw = self._mix[:, 3] * tau[2]
        att = base + rp
        lo, hi = float(att.min()), float(att.max())
        if hi - lo > 1.0:  # roll and pitch alone span more than the rotors' range: scale them down
            k = 1.0 / (hi - lo)
            att = base + k * rp
            lo, hi = float(att.min()), float(att.max())
        att = att + (-lo if lo < 0.0 else (1.0 - hi if hi > 1.0 else 0.0))  # thrust gives way to attitude
        return np.clip(att + _fit(att, yaw) * yaw, 0.0, 1.0)

    def step(self, x, u, dt: float) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        u = check_input(u, "u", 4)
        if x.shape != (self.nx,):
            raise ValueError(f"x: expected shape ({self.nx},), got shape {x.shape}")
        n = self.sim._substeps(dt)
        if n % self._nsub:
            raise ValueError(
                f"dt: {dt!r} s is not a whole multiple of the rate controller's period {self.controller_dt!r} s"
            )
        s = np.concatenate([x, self._w]) if not self.with_rates else x.copy()
        for _ in range(n // self._nsub):
            s = self.sim.step(s, self.rotor_commands(s, u), self.controller_dt)
        self._w = s[10:13].copy()
        return s[: self.nx]
