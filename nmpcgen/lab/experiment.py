"""Closed-loop flights: a solver controls a plant along a reference trajectory.

:func:`fly` runs the RTI loop at the control period, the plant integrating in between, and
returns what a person would look at: the flown and reference positions, the commands, the
tracking error and the per-phase step times.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Control period of the experiments and benchmarks [s]: 50 Hz, as in the paper.
CONTROL_DT = 0.02


def command_alternation(u) -> float:
    """Mean change of the commands ``u`` (steps, inputs) from one step to the next over their mean
    change across two steps: about 0.5 for a smooth command, well above 1 where it alternates between
    two plans at every step (a period-2 real-time iteration)."""
    u = np.asarray(u, dtype=float)
    return float(np.abs(np.diff(u, axis=0)).mean() / np.abs(u[2:] - u[:-2]).mean())


@dataclass
class Flight:
    t: np.ndarray  # (T,) time of each control step [s]
    x: np.ndarray  # (T+1, nx) flown states (the plant's: 13 for the multirotors)
    u: np.ndarray  # (T, nu) commands
    x_ref: np.ndarray  # (T+1, nx) reference states at the same times
    step_us: np.ndarray  # (T,) solver step: network + prepare + feedback [us]
    phase_us: dict = field(default_factory=dict)  # name -> (T,) [us]
    failures: int = 0  # feedback steps that returned a non-OK status
    status: np.ndarray | None = None  # (T,) the solver's status of each step (0: OK)
    u_ref: np.ndarray | None = None  # (T, nu) the reference's inputs at each step

    def to_csv(self, path, control_dt: float | None = None):
        """Write the flight as CSV (columns: :data:`nmpcgen.lab.logs.CSV_COLUMNS` and
        :data:`nmpcgen.lab.logs.CSV_EXPORT_EXTRA`); returns the path."""
        from .logs import write_flight_csv

        return write_flight_csv(self, path, control_dt)

    def to_rosbag2(self, path, control_dt: float | None = None, start_ns: int = 0):
        """Write the flight as a ROS 2 bag (topics: :data:`nmpcgen.lab.logs.BAG_TOPICS`); returns the path."""
        from .logs import write_flight_rosbag2

        return write_flight_rosbag2(self, path, control_dt, start_ns)

    @property
    def position_error(self) -> np.ndarray:
        return np.linalg.norm(self.x[:, 0:3] - self.x_ref[:, 0:3], axis=1)

    @property
    def mean_error(self) -> float:
        """Mean Euclidean position error [m], ``mean |p - p_ref|`` (the paper's tables call it RMSE)."""
        return float(self.position_error.mean())

    @property
    def rmse(self) -> float:
        """Root-mean-square Euclidean position error [m]."""
        return float(np.sqrt(np.mean(self.position_error**2)))

    def summary(self) -> str:
        return (
            f"mean Euclidean error {1000 * self.mean_error:.1f} mm, RMSE {1000 * self.rmse:.1f} mm, step "
            f"median {np.median(self.step_us):.0f} us / max {self.step_us.max():.0f} us, "
            f"failures {self.failures}"
        )


def reference_window(traj, t: float, dt: float, N: int, nx: int | None = None) -> np.ndarray:
    """(N+1, nx+nu) reference rows [x_ref, u_ref] at t, t+dt, ..., t+N dt; ``nx``: the solver's state
    size when it is smaller than the reference's (see :func:`solver_state`)."""
    X, U = traj.sample_grid(t, dt, N + 1)
    return np.hstack([X if nx is None else X[:, :nx], U])


#: The multirotor state ``[p, q, v, w]`` that the lab's plants measure, and the 10-state
#: ``[p, q, v]`` of a model without a rate state (``quadrotor_ctbr`` with ``rate_time_constant = 0``).
MULTIROTOR_NX, NO_RATE_NX = 13, 10


def solver_state(solver, x: np.ndarray) -> np.ndarray:
    """The solver's state from the plant's: the same array when the sizes agree; the leading
    ``[p, q, v]`` of a multirotor plant's 13-state ``[p, q, v, w]`` for a 10-state model (the plant
    measures its body rates, as a gyro does, and keeps them in the record; the model takes the
    rates as its commands).  Any other pair of sizes (or a 10-state solver of another model) is a
    ValueError naming both."""
    n = solver.nx
    if x.shape == (n,):
        return x
    model = (getattr(solver, "manifest", None) or {}).get("model")
    if x.shape == (MULTIROTOR_NX,) and n == NO_RATE_NX and model == "quadrotor_ctbr":
        return x[:NO_RATE_NX]
    raise ValueError(
        f"plant state: shape {x.shape} does not fit solver {solver.name!r} with nx = {n} (expected ({n},), "
        f"or ({MULTIROTOR_NX},) [p, q, v, w] for a {NO_RATE_NX}-state [p, q, v] model)"
    )


def fly(
    solver, plant, traj, duration: float | None = None, control_dt: float = CONTROL_DT, x0=None, warmup: int = 0
) -> Flight:
    """Fly ``traj`` with ``solver`` in ``plant`` for ``duration`` seconds (default: the
    trajectory's), commanding every ``control_dt`` seconds.

    The flight starts with ``plant.reset(x0)`` (``x0``: default the reference's first state) and
    from the state that call returns (for a simulator the validated ``x0``; for a plant with
    hidden state or hardware, what it measures after resetting): the solver, the first command
    and the recorded ``x[0]`` all see that state, as every later step sees what ``plant.step``
    returned (through :func:`solver_state`: a 10-state model sees the leading ``[p, q, v]`` of a
    multirotor plant's state, while the flight records all of it).  ``warmup`` RTI iterations at
    the start state settle the iterate before the clock starts."""
    duration = traj.duration if duration is None else duration
    steps = int(round(duration / control_dt))
    xr0, _ = traj.sample(0.0)
    x = np.array(plant.reset(np.array(xr0 if x0 is None else x0, dtype=float)), dtype=float)
    if x.shape != xr0.shape or not np.all(np.isfinite(x)):
        raise ValueError(
            f"plant.reset: expected the start state, a finite array of shape {xr0.shape} (the reference's), "
            f"got shape {x.shape}: {x.tolist()}"
        )
    nx = solver.nx if x.shape != (solver.nx,) else None
    solver.reset(solver_state(solver, x))  # the sizes fit, or a ValueError before the flight
    for _ in range(warmup):
        solver.set_reference(reference_window(traj, 0.0, solver.dt, solver.N, nx))
        solver.prepare()
        solver.feedback(solver_state(solver, x))
    xs = [x.copy()]
    refs = [xr0.copy()]
    ur = traj.sample(0.0)[1]
    us, ts, step_us, statuses, u_refs = [], [], [], [], []
    phases = {"network_us": [], "prepare_us": [], "feedback_us": []}
    failures = 0
    raise_before = solver.raise_on_error
    solver.raise_on_error = False
    try:
        for i in range(steps):
            t = i * control_dt
            solver.set_reference(reference_window(traj, t, solver.dt, solver.N, nx))
            solver.prepare()
            u = solver.feedback(solver_state(solver, x))
            step_us.append(sum(solver.timings[k] for k in phases))
            statuses.append(int(solver.last_status))
            u_refs.append(ur)
            if solver.last_status != 0:
                failures += 1
            for k in phases:
                phases[k].append(solver.timings[k])
            x = plant.step(x, u, control_dt)
            xs.append(x.copy())
            xr, ur = traj.sample(t + control_dt)
            refs.append(xr)
            us.append(u)
            ts.append(t)
    finally:
        solver.raise_on_error = raise_before
    return Flight(
        np.array(ts),
        np.array(xs),
        np.array(us),
        np.array(refs),
        np.array(step_us),
        {k: np.array(v) for k, v in phases.items()},
        failures,
        np.array(statuses, dtype=np.int64),
        np.array(u_refs).reshape(-1, solver.nu),
    )


def plot_flight(flight: Flight, path, title: str = "") -> None:
    """Top view of reference and flown path, and the error over time, as a PNG."""
    from ..bench.reporting import pyplot, save_figure

    plt = pyplot()

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.5))
    a.plot(flight.x_ref[:, 0], flight.x_ref[:, 1], "k--", lw=1, label="reference")
    a.plot(flight.x[:, 0], flight.x[:, 1], "C0", lw=1.5, label="flown")
    a.set_xlabel("x [m]")
    a.set_ylabel("y [m]")
    a.set_aspect("equal")
    a.legend()
    a.set_title(title or "top view")
    tt = np.arange(len(flight.position_error)) * (flight.t[1] - flight.t[0] if len(flight.t) > 1 else 0.02)
    b.plot(tt, 1000 * flight.position_error, "C3")
    b.set_xlabel("t [s]")
    b.set_ylabel("position error [mm]")
    b.set_title(f"mean Euclidean error {1000 * flight.mean_error:.0f} mm, RMSE {1000 * flight.rmse:.0f} mm")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
