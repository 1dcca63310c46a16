"""Build the car's solver, load it and drive a 4 m circle at 2 m/s in car_sim.py's simulator.

python examples/car/fly.py          (from the repository root)
"""

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import nmpcgen  # noqa: E402
from car_sim import CarSim  # noqa: E402


def circle_reference(t0, dt, n, radius=4.0, speed=2.0):
    """Rows [x_ref, u_ref]: the pose on a counter-clockwise circle, body speed, yaw rate, and the
    steady-state steering angle of the kinematic bicycle."""
    t = t0 + dt * np.arange(n)
    w = speed / radius
    th = w * t
    y = np.zeros((n, 8))
    y[:, 0] = radius * np.sin(th)
    y[:, 1] = radius * (1 - np.cos(th))
    y[:, 2] = th
    y[:, 3] = speed
    y[:, 5] = w
    y[:, 6] = np.arctan(0.30 / radius)
    return y


def drive(solver, plant, seconds=6.0, control_dt=0.05, params=None):
    if params:
        solver.set_parameters(**params)
    x = np.array([0.0, 0.0, 0.0, 2.0, 0.0, 0.0])
    solver.reset(x)
    errors = []
    for k in range(int(round(seconds / control_dt))):
        solver.set_reference(circle_reference(k * control_dt, solver.dt, solver.N + 1))
        solver.prepare()
        u = solver.feedback(x)
        solver.shift()
        x = plant.step(x, u, control_dt)
        ref = circle_reference((k + 1) * control_dt, solver.dt, 1)[0]
        errors.append(float(np.hypot(x[0] - ref[0], x[1] - ref[1])))
    return np.array(errors)


if __name__ == "__main__":
    art = nmpcgen.build(HERE / "car.toml", out_dir=HERE / "generated" / "car")
    solver = nmpcgen.load(art)
    e = drive(solver, CarSim())
    print(f"circle 4 m at 2 m/s, 6 s: mean position error {1000 * e.mean():.0f} mm, final {1000 * e[-1]:.0f} mm")
    e = drive(solver, CarSim(mass=4.0), params={"mass": 4.0})
    print(f"with 1 kg of payload, told at run time: mean position error {1000 * e.mean():.0f} mm")
