"""An example user plant for ``nmpcgen collect --plant`` and ``nmpcgen eval --plant``.

A quadrotor that nmpcgen's own simulator does not model: the rotors follow their commands with a
first-order lag (time constant ``tau``), which is hidden state outside the 13-state, and the air
drags the body linearly and quadratically with coefficients of its own (body frame).  It is
written against the plant protocol only (:class:`nmpcgen.lab.plant.Plant`): ``rng``, ``seed``,
``reset`` and ``step``; ``name`` is what metadata records.

Use it from the command line as ``examples/plants/rotor_lag.py:make_plant``: nmpcgen calls
``make_plant(config, seed)`` with the loaded :class:`nmpcgen.config.Config` and an integer seed.
"""

from __future__ import annotations

import numpy as np

from nmpcgen.lab.plant import check_input, check_state
from nmpcgen.lab.sim import nominal_dynamics, rotation_matrix


class RotorLagQuad:
    """Nominal rigid body + rotor lag + body drag + small gaussian force noise, RK4 at 1 ms."""

    name = "RotorLagQuad"

    def __init__(
        self,
        airframe,
        seed=None,
        tau=0.02,
        drag_linear=(0.25, 0.25, 0.05),
        drag_quadratic=(0.05, 0.05, 0.02),
        force_noise=0.002,
        substep=1e-3,
    ):
        self.airframe = airframe
        self.tau = float(tau)
        self.drag_linear = np.asarray(drag_linear, dtype=float)
        self.drag_quadratic = np.asarray(drag_quadratic, dtype=float)
        self.force_noise = float(force_noise)
        self.substep = float(substep)
        self.rng = np.random.default_rng(seed)
        self.rotors = None  # hidden state: the normalised thrust each rotor gives now

    def __repr__(self):
        return (
            f"RotorLagQuad(tau={self.tau}, drag_linear={self.drag_linear.tolist()}, "
            f"drag_quadratic={self.drag_quadratic.tolist()}, force_noise={self.force_noise})"
        )

    # -- the plant protocol ----------------------------------------------------------------
    def seed(self, seed):
        self.rng = np.random.default_rng(seed)

    def reset(self, x0):
        """Stand at ``x0`` with the rotors spun up to hover thrust."""
        self.rotors = np.full(4, self.airframe.hover_thrust)
        return check_state(x0, "x0")

    def step(self, x, u, dt):
        if self.rotors is None:
            raise RuntimeError("RotorLagQuad: step before reset (the rotor speeds are unknown)")
        x = check_state(x, "x")
        u = np.clip(check_input(u, "u"), 0.0, 1.0)
        n = max(1, int(round(dt / self.substep)))
        h = dt / n
        a = np.exp(-h / self.tau)
        m = self.airframe.mass
        for _ in range(n):
            rotors = a * self.rotors + (1.0 - a) * u
            applied = 0.5 * (self.rotors + rotors)  # the mean thrust over the substep
            self.rotors = rotors
            noise = self.rng.normal(0.0, self.force_noise, 3)

            def f(s):
                d = nominal_dynamics(s, applied, self.airframe)
                R = rotation_matrix(s[3:7])
                vb = R.T @ s[7:10]
                force = -(self.drag_linear + self.drag_quadratic * np.abs(vb)) * vb + noise
                d[7:10] += R @ force / m
                return d

            k1 = f(x)
            k2 = f(x + 0.5 * h * k1)
            k3 = f(x + 0.5 * h * k2)
            k4 = f(x + h * k3)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
            x[3:7] /= np.linalg.norm(x[3:7])
        if not np.all(np.isfinite(x)):
            raise FloatingPointError(f"RotorLagQuad diverged: {x.tolist()}")
        return x


def make_plant(config, seed):
    """The factory nmpcgen calls: ``config`` is the loaded Config, ``seed`` an int."""
    return RotorLagQuad(config.airframe, seed=seed)
