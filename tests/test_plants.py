"""The plant protocol as closed-loop code uses it: reset before a flight, user plants."""
import numpy as np
import pytest

import nmpcgen
from nmpcgen.config import Config
from nmpcgen.experiment import fly
from nmpcgen.sim import SimplifiedSim
from nmpcgen import trajectories as tr


@pytest.fixture(scope="module")
def nominal(gen_dir):
    return nmpcgen.load(nmpcgen.build(Config(name="plants"), out_dir=gen_dir / "plants"))


class MotorLagPlant:
    """A plant with hidden state: first-order rotor lag (time constant ``tau``) in front of the
    simulator.  The rotor thrusts are not part of the 13-state; ``reset`` must settle them at
    hover, and the plant refuses to step before it was reset.  ``reset`` also reports the start
    state as measured: ``offset`` metres off ``x0`` in x (a vehicle never stands exactly where
    it was asked to)."""

    def __init__(self, tau=0.03, offset=0.05, seed=0):
        self.sim = SimplifiedSim.perfect(seed=seed)
        self.rng = self.sim.rng
        self.tau, self.offset = tau, offset
        self.rotors = None          # hidden: the thrusts the rotors spin at now
        self.resets = 0

    def seed(self, seed):
        self.sim.seed(seed)
        self.rng = self.sim.rng

    def reset(self, x0):
        self.resets += 1
        self.rotors = np.full(4, self.sim.airframe.hover_thrust)
        x = self.sim.reset(x0)
        x[0] += self.offset
        return x

    def step(self, x, u, dt):
        if self.rotors is None:
            raise RuntimeError("MotorLagPlant.step before reset: the rotor speeds are unknown")
        a = np.exp(-dt / self.tau)
        applied = 0.5 * (self.rotors + (a * self.rotors + (1 - a) * np.clip(u, 0, 1)))
        self.rotors = a * self.rotors + (1 - a) * np.clip(u, 0, 1)
        return self.sim.step(x, applied, dt)


def test_fly_resets_the_plant_and_starts_from_what_reset_returns(nominal):
    plant = MotorLagPlant()
    traj = tr.hover((0.0, 0.0, 1.0), 1.0)
    f = fly(nominal, plant, traj)                    # a fresh plant: steps only after reset
    assert plant.resets == 1
    x_ref0 = traj.sample(0.0)[0]
    assert f.x[0, 0] == pytest.approx(x_ref0[0] + plant.offset)       # the measured start, not x_ref0
    np.testing.assert_array_equal(f.x[0, 1:], x_ref0[1:])
    assert f.position_error[0] == pytest.approx(plant.offset)
    assert f.position_error[-1] < 0.5 * plant.offset                   # and it flies back to the reference
    assert f.failures == 0


def test_a_second_flight_in_the_same_plant_starts_afresh(nominal):
    """Without the reset the rotor lag would carry the first flight's last thrusts (here: a
    circle's) into the second flight."""
    plant = MotorLagPlant(offset=0.0)
    circle = tr.circle(v_avg=3.0)
    hover = tr.hover((0.0, 5.0, 1.0), 1.0)
    first = fly(nominal, plant, hover)
    fly(nominal, plant, circle, duration=2.0)
    again = fly(nominal, plant, hover)
    assert plant.resets == 3
    np.testing.assert_array_equal(first.x, again.x)
    np.testing.assert_array_equal(first.u, again.u)


def test_fly_rejects_a_reset_that_returns_no_state(nominal):
    class Bad(MotorLagPlant):
        def reset(self, x0):
            return None
    with pytest.raises(ValueError, match="plant.reset"):
        fly(nominal, Bad(), tr.hover((0.0, 0.0, 1.0), 0.2))
