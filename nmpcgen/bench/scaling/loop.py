"""The closed loop every solver-based method flies: the reference circle, the flight and its replay."""

from __future__ import annotations

import time

import numpy as np

from ... import deploy
from ...config import Config
from .exact import ExactDynamics
from .spec import CIRCLE, start_state

# ------------------------------------------------------------------------------------------------
# the closed loop


class LoopRunner:
    """A solver on the closed loop, in two passes.

    :meth:`fly` flies the loop with the plant integrated between the steps and records the measured
    states, the commands and the step times.  :meth:`replay` resets the solver and runs the same
    steps again back to back, feeding the recorded states: the solver is deterministic, so it
    computes exactly the same steps (checked: ``replay_du``), but no plant code runs between them.
    The replay's times are the reported ones; the flight's (``loop_*``) show what the plant's
    computation in between costs through the caches."""

    def __init__(self, solver, plant: ExactDynamics, cfg: Config):
        self.s = solver
        self.plant = plant
        self.N, self.dt = cfg.ocp.N, cfg.ocp.dt
        self.x_rest, self.u_rest, self.v_index = cfg.x_rest, cfg.u_rest, cfg.spec.v_index
        self.s.raise_on_error = False
        self.xs: list[np.ndarray] = []  # measured state of every step
        self.u: list[np.ndarray] = []  # the flight's commands
        self.loop_rows: list[tuple] = []  # flight: (step_us, network_us, prepare_us, feedback_us)
        self.rows: list[tuple] = []  # replay: the same
        self.replay_u: list[np.ndarray] = []
        self.iterate = None  # (X, U) of the flight's sampled step
        self.failures = 0
        self._t = 0  # next step of the replay

    def _step(self, t: int, x: np.ndarray):
        s = self.s
        s.set_reference(deploy.circle_reference(self.N, self.dt, self.u_rest, t, self.x_rest, self.v_index, **CIRCLE))
        t0 = time.perf_counter_ns()
        s.prepare()
        u = s.feedback(x)
        t1 = time.perf_counter_ns()
        tm = s.timings
        return u, ((t1 - t0) * 1e-3, tm["network_us"], tm["prepare_us"], tm["feedback_us"])

    def fly(self, steps: int, counted_from: int = 0, sample_at: int | None = None) -> None:
        """The closed loop from rest below the circle; steps before ``counted_from`` are not timed."""
        x = start_state(self.x_rest)
        self.s.reset(x)
        for t in range(steps):
            u, row = self._step(t, x)
            self.xs.append(x)
            self.u.append(u)
            if t >= counted_from:
                self.loop_rows.append(row)
            if self.s.last_status != 0:
                self.failures += 1
            if t == sample_at:
                self.iterate = self.s.iterate()
            x = self.plant.step(x, u)
            self.s.shift()

    def replay(self, steps: int, record: bool = True) -> None:
        """Continue the replay of the flown steps for ``steps`` steps (from the start: a reset)."""
        if self._t == 0:
            self.s.reset(self.xs[0])
        for _ in range(steps):
            t = self._t
            u, row = self._step(t, self.xs[t])
            self.replay_u.append(u)
            if record:
                self.rows.append(row)
            self.s.shift()
            self._t += 1

    @staticmethod
    def _medians(rows) -> dict:
        a = np.asarray(rows)
        return {
            "step_us": float(np.median(a[:, 0])),
            "step_p90_us": float(np.percentile(a[:, 0], 90)),
            "network_us": float(np.median(a[:, 1])),
            "prepare_us": float(np.median(a[:, 2])),
            "feedback_us": float(np.median(a[:, 3])),
        }

    def stats(self, rounds: int = 1) -> dict:
        out = {"steps": len(self.rows), **self._medians(self.rows), "failures": self.failures}
        per = len(self.rows) // max(rounds, 1)
        if rounds > 1 and per:
            chunks = [np.asarray(self.rows[i * per : (i + 1) * per]) for i in range(rounds)]
            out["round_step_us"] = [float(np.median(c[:, 0])) for c in chunks]
            out["round_network_us"] = [float(np.median(c[:, 1])) for c in chunks]
        loop = self._medians(self.loop_rows)
        out.update({f"loop_{k}": v for k, v in loop.items() if k in ("step_us", "network_us")})
        n = len(self.replay_u)
        out["replay_du"] = float(np.abs(np.asarray(self.replay_u) - np.asarray(self.u[:n])).max())
        return out
