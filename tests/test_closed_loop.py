"""Closed loop with the nominal solver on the project's own simple plant."""

import numpy as np
import pytest

import nmpcgen
from nmpcgen.config import Config
from nmpcgen.lab.experiment import fly
from nmpcgen.lab.sim import SimplifiedSim
from nmpcgen.lab import trajectories as tr


@pytest.fixture(scope="module")
def nominal(gen_dir):
    return nmpcgen.load(nmpcgen.build(Config(name="loop"), out_dir=gen_dir / "loop"))


def test_hover_holds(nominal):
    plant = SimplifiedSim.perfect()
    traj = tr.hover((0.0, 0.0, 1.0), 4.0)
    x0 = traj.sample(0.0)[0].copy()
    x0[0:3] += (0.3, -0.2, -0.3)  # start off the hover point
    f = fly(nominal, plant, traj, x0=x0)
    err = f.position_error
    assert f.failures == 0
    assert err[-1] < 0.01, err[-1]
    assert np.all(np.isfinite(f.u)) and f.u.min() >= 0 and f.u.max() <= 1


def test_short_circle_tracked(nominal):
    plant = SimplifiedSim(seed=1)  # drag and noise on: the nominal model does not know them
    traj = tr.circle(v_avg=2.0)
    f = fly(nominal, plant, traj, duration=8.0)
    print(f"\n  circle v_avg 2 m/s, 8 s, nominal in the simplified sim: {f.summary()}")
    assert f.failures == 0
    assert f.position_error.max() < 0.5
    assert f.mean_error < 0.2
