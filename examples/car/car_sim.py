"""A small simulator of the car for closed loops, implementing the plant protocol
(nmpcgen.lab.plant.Plant: ``step(x, u, dt) -> x``): the bicycle of car.py with saturating tyres
(a Pacejka-like F = D sin(C atan(B alpha)), so grip runs out at large slip where car.py's linear
tyres do not), rolling and air drag, integrated with RK4 at 1 ms; the inputs are clipped to the
car's limits as the actuators would."""

import math

import numpy as np

from car import V0


class CarSim:
    def __init__(
        self, mass=3.0, yaw_inertia=0.06, lf=0.14, lr=0.16, cf=60.0, cr=70.0, mu_g=0.9 * 9.81, drag=0.15, substep=1e-3
    ):
        self.m, self.Iz, self.lf, self.lr = mass, yaw_inertia, lf, lr
        self.cf, self.cr, self.drag, self.substep = cf, cr, drag, substep
        # peak lateral forces: the axle's share of the weight times the friction coefficient
        self.df = mass * mu_g * lr / (lf + lr)
        self.dr = mass * mu_g * lf / (lf + lr)

    def _tyre(self, c, d, alpha):
        b = c / d  # initial slope c (as the linear tyre), peak d
        return d * math.sin(1.4 * math.atan(b / 1.4 * alpha)) / math.sin(1.4 * math.atan(1e9)) if d > 0 else 0.0

    def _f(self, s, u):
        _, _, psi, vx, vy, r = s
        delta, a = u
        ve = math.sqrt(vx * vx + V0 * V0)
        ff = self._tyre(self.cf, self.df, delta - (vy + self.lf * r) / ve)
        fr = self._tyre(self.cr, self.dr, -(vy - self.lr * r) / ve)
        return [
            vx * math.cos(psi) - vy * math.sin(psi),
            vx * math.sin(psi) + vy * math.cos(psi),
            r,
            a - ff * math.sin(delta) / self.m + vy * r - self.drag * vx * abs(vx) / self.m,
            (fr + ff * math.cos(delta)) / self.m - vx * r,
            (self.lf * ff * math.cos(delta) - self.lr * fr) / self.Iz,
        ]

    def reset(self, x0):
        return np.array(x0, dtype=float)

    def step(self, x, u, dt):
        u = (min(max(float(u[0]), -0.4), 0.4), min(max(float(u[1]), -4.0), 4.0))
        s = [float(v) for v in x]
        h = self.substep
        for _ in range(max(1, round(dt / h))):
            k1 = self._f(s, u)
            k2 = self._f([a + 0.5 * h * b for a, b in zip(s, k1)], u)
            k3 = self._f([a + 0.5 * h * b for a, b in zip(s, k2)], u)
            k4 = self._f([a + h * b for a, b in zip(s, k3)], u)
            s = [a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4)]
        return np.array(s)
