"""``nmpcgen bench scaling``: control rate against network size (the paper's Table II and Fig. 3,
and the optimisation times of its Table III).

One run builds a solver per residual MLP and method, then times them one after the other on one
CPU core, in the same process, so that every ratio compares figures taken minutes apart on the same
core.  Two nominal models ("plants", :data:`PLANTS`), each with its own nominal solver ("no
network" row):

``double_integrator`` (the paper's runtime experiment, Table II)
    x = [p, v] (world), u = commanded acceleration, p' = v, v' = u + g(v): residual
    ``v_world (3) -> a_world (3)``; the paper's sizes (hidden layers x width) 2x16, 2x128, 5x16,
    5x128, 12x32, 12x128, 20x512 and one model of more than 5 M parameters (21x512).
``quadrotor`` (Table III)
    the quadrotor NMPC (13 states, 4 rotor thrusts) with ``v' += R(q) g(R(q)^T v)``: residual
    ``v_body (3) -> a_body (3)``; the paper's N-3-32, N-4-64 and N-5-128.

Both: N = 10, dt = 0.1 s, RK4, the config's default weights and bounds.  All networks are untrained
tanh MLPs 3 -> 3 (the same shapes on both plants) with a tiny non-zero output layer
(``output_scale``), so that no code generator can fold the network away (DESIGN §7).

Methods, and exactly what each step time contains:

``ours-torch``
    backend ``taylor``: per step ``prepare()`` (the linearizer fills the Taylor slots of all N
    nodes in one batched torch call: ``network_us``; then the C QP preparation: ``prepare_us``) and
    ``feedback(x0)`` (``feedback_us``).  The step time is the wall time of the two Python calls.
``c-taylor``
    backend ``c-taylor``: the same, but the generated C computes the MLP's slots inside
    ``prepare`` (``network_us`` is then only the Python wrapper's few hundred nanoseconds; the
    network's cost is part of ``prepare_us``).  Skipped above :data:`C_TAYLOR_MAX_PARAMS`.
``naive``
    the exact network in every RK4 stage, the paper's "naive" approach.  Where the ``casadi``
    backend accepts the network (variant ``casadi-backend``) that is a complete solver, timed like
    the others (its straight-line C linearises the exact network inside ``prepare_us``).  For larger
    networks (variant ``mx-codegen``) :func:`naive_function` builds the linearisation as a CasADi MX
    function: RK4 with the exact MLP (:func:`nmpcgen.residual.to_casadi` on MX symbols) and its
    Jacobians with respect to x and u (``ca.jacobian``), mapped over the N nodes; CasADi's
    ``CodeGenerator`` prints it as C; its dense matrix-vector helper gets its loops interchanged
    (stride 1, bitwise the same results, see :func:`generate_naive`; variant ``mx-codegen, CasADi
    loop order`` keeps them as printed, for :attr:`Settings.naive_casadi_order`); gcc compiles it
    with the solver's flags together with a
    small C timing harness (:data:`HARNESS_C`), which calls it repeatedly at a fixed iterate
    (``network_us``: x_next, A_k and B_k of all N nodes; the median of the calls' thread CPU time,
    because a call of milliseconds spans scheduler slices on a shared core and its wall time would
    count other processes' time too; the wall-time median is kept as ``network_wall_us``).  The QP
    part is added from the nominal solver of the same plant, measured in the same run on the same
    closed loop (``prepare_us`` and ``feedback_us``: its median prepare and feedback; the step is
    the linearisation's median plus the nominal solver's median step).  The nominal solver's
    prepare also linearises the nominal model (a few microseconds), which the naive linearisation
    already did, so the naive step is overstated by that much.  If gcc needs more than
    :data:`NAIVE_COMPILE_LIMIT_S` of CPU time the size is reported as "not run".

The closed loop (all solver-based methods): a gentle 0.5 m circle at 1 m height (period 10 s; the
plant's rest state with the circle's position and world velocity, and its rest input: zero
acceleration, or level attitude and hover thrust), from rest 0.2 m below its start; the plant is the
nominal model plus the exact network (float64, :class:`ExactDynamics`), integrated by RK4 over one
node step (the quaternion renormalised); ``shift()`` after every step.  Every solver first flies it
with the plant computed between the steps (recording the measured states), then replays the same
steps back to back from the recorded states, in ``rounds`` interleaved blocks across the solvers,
each round followed by a share of the naive harnesses' calls (so slow drifts of the shared machine
reach every method alike, and the 5x128 target takes the median of the rounds' ratios); the
solvers are deterministic, so
the replay repeats the flight exactly (checked, ``replay_du``).  The reported medians are the
replay's, over the counted steps after ``warmup``; the flight's (``loop_step_us``,
``loop_network_us``) show the cost of the plant's computation in between, through the caches.
Agreement: the flights' commands of every method are compared step by step with those of
``ours-torch`` on the same network and plant (``max_du_vs_ours``); the mx-codegen linearisation is
checked against the float64 numpy/torch RK4 of the exact network and central differences
(``lin_check``).

Network efficiency: for models of at least 1 M parameters the network phase is compared with the
least arithmetic the slots need, ``N * (1 + min(n_in, n_out))`` rows through every weight matrix at
2 flops per weight and row, at this machine's single-core float32 matrix-multiply rate (best of
several ``torch.mm`` of a (40 x 512) by (512 x 512) block, measured in the same run).
"""

from __future__ import annotations

import copy
import gc
import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import deploy
from .bench import cpu_model
from .config import Config

# ------------------------------------------------------------------------------------------------
# what is benchmarked

#: The nominal models, in report order: the paper's Table II (runtime) and Table III (quadrotor).
PLANTS = ("double_integrator", "quadrotor")
PLANT_LABEL = {"double_integrator": "double integrator", "quadrotor": "quadrotor"}
#: Solver name of each plant's configs (the C prefix).
PLANT_NAME = {"double_integrator": "dint", "quadrotor": "quad"}


def plant_config(plant: str) -> Config:
    """The benchmark's config of ``plant``: the model's defaults (N = 10, dt = 0.1 s, RK4, its
    weights and bounds, its default residual: v_world -> a_world or v_body -> a_body)."""
    if plant not in PLANTS:
        raise ValueError(f"unknown plant {plant!r}; expected one of {PLANTS}")
    return Config(name=PLANT_NAME[plant], model=plant)


@dataclass(frozen=True)
class ModelSpec:
    """A residual MLP ``n_in -> n_out`` with ``layers`` hidden layers of ``width`` units, timed on
    the nominal model ``plant`` (one of :data:`PLANTS`).  ``aliases``: other names of the same
    model on the same plant (none at present)."""

    name: str
    layers: int
    width: int
    source: str = "Table II"
    aliases: tuple = ()
    n_in: int = 3
    n_out: int = 3
    plant: str = "double_integrator"

    @property
    def label(self) -> str:
        return " = ".join((self.name,) + tuple(self.aliases))

    @property
    def params(self) -> int:
        """Weights and biases (the normalisation buffers are not parameters)."""
        sizes = [self.n_in] + [self.width] * self.layers + [self.n_out]
        return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:]))

    @property
    def weights(self) -> int:
        """Entries of the weight matrices alone."""
        sizes = [self.n_in] + [self.width] * self.layers + [self.n_out]
        return sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))

    def weight_shapes(self) -> list[tuple[int, int]]:
        """(in, out) of every Linear layer."""
        sizes = [self.n_in] + [self.width] * self.layers + [self.n_out]
        return list(zip(sizes[:-1], sizes[1:]))


MODELS = (
    ModelSpec("2x16", 2, 16),
    ModelSpec("2x128", 2, 128),
    ModelSpec("5x16", 5, 16),
    ModelSpec("5x128", 5, 128),
    ModelSpec("12x32", 12, 32),
    ModelSpec("12x128", 12, 128),
    ModelSpec("20x512", 20, 512),
    ModelSpec("21x512", 21, 512, "> 5 M parameters"),
    ModelSpec("N-3-32", 3, 32, "Table III", plant="quadrotor"),
    ModelSpec("N-4-64", 4, 64, "Table III", plant="quadrotor"),
    ModelSpec("N-5-128", 5, 128, "Table III", plant="quadrotor"),
)
#: One model of each plant at least; 5x128 for the speed-up target.
QUICK_MODELS = ("2x16", "5x128", "N-3-32")
METHODS = ("ours-torch", "c-taylor", "naive")
NOMINAL = "nominal"

#: c-taylor prints every weight as a literal into the C (``static const float`` for these float32
#: models): above this size the source (over 3 MB) and gcc's time on it grow with the network,
#: so it is skipped; its run time keeps up with the torch path well beyond (see the table).
C_TAYLOR_MAX_PARAMS = 300_000
#: The naive variants: CasADi MX code with the stride-1 product (primary) and as CasADi prints it.
MX, MX_CASADI = "mx-codegen", "mx-codegen, CasADi loop order"
#: gcc CPU-time limit for one mx-codegen naive linearisation ("not run" beyond it).
NAIVE_COMPILE_LIMIT_S = 150.0
#: Output-layer scale of the timing models: tiny, non-zero (DESIGN §7).
OUTPUT_SCALE = 1e-3
#: Models at least this large get the network-efficiency check.
EFFICIENCY_MIN_PARAMS = 1_000_000
#: Shape of the reference matrix product: rows = N (1 + min(n_in, n_out)) of the default problem.
MM_ROWS, MM_WIDTH = 40, 512

#: The issue's targets.
TARGETS = {
    "speedup_5x128": 50.0,  # ours (fastest backend) / naive control rate at 5x128 (double integrator), at least
    "ours_step_N-3-32_us": 200.0,  # ours-torch median step (quadrotor), at most
    "ours_step_N-5-128_us": 300.0,
    "c-taylor_step_N-3-32_us": 80.0,
    "network_vs_min": 2.0,  # network phase / minimal arithmetic, models >= 1 M parameters (d. i.)
}

#: The paper's Table II (double integrator, i7 laptop CPU, Hz) and Table III (quadrotor, ms per step).
PAPER_TABLE2_HZ = {
    "naive": {"none": 4262, "2x16": 2228, "2x128": 116, "5x16": 1139, "5x128": 31},
    "rtn": {"none": 1096, "2x16": 1071, "2x128": 885, "5x16": 784, "5x128": 588, "20x512": 39},
}
PAPER_TABLE3_MS = {
    "naive": {"N-3-32": 8.2, "N-4-64": 35.9, "N-5-128": 178.7},
    "rtn": {"N-3-32": 2.2, "N-4-64": 2.3, "N-5-128": 3.2},
    "nominal": 1.0,
}

#: The closed loop: circle radius (m), height (m), period (s), start below the circle (m).
CIRCLE = (0.5, 1.0, 10.0, 0.2)


@dataclass
class Settings:
    """Sizes of one run; :func:`settings` gives the full and the quick ones."""

    rounds: int = 3
    steps: int = 200  # counted steps per round and runner
    warmup: int = 30
    naive_budget_s: float = 3.0  # time per mx-codegen naive model (after the first call)
    naive_min_reps: int = 3
    naive_max_reps: int = 200
    naive_mx_always: bool = True  # also time the mx-codegen variant where the casadi backend runs
    #: models (names) whose mx-codegen naive is also timed unpatched, in CasADi's own loop order
    naive_casadi_order: tuple = ("5x128", "N-5-128")
    mm_repeats: int = 15


def settings(quick: bool) -> Settings:
    if quick:
        return Settings(
            rounds=3,
            steps=40,
            warmup=10,
            naive_budget_s=0.5,
            naive_min_reps=3,
            naive_max_reps=50,
            naive_mx_always=False,
            mm_repeats=7,
        )
    return Settings()


def _log(msg: str) -> None:
    print(f"[scaling {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------------
# one core, one thread

_THREAD_ENV = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "BLIS_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)


def single_thread_env() -> None:
    """Cap the thread pools of libraries loaded from now on and of child processes."""
    for var in _THREAD_ENV:
        os.environ[var] = "1"


def pin_single_core() -> dict:
    """torch to one thread, this thread (and the processes it starts) to one CPU: the idlest one
    allowed (:func:`idlest_cpu`).  Returns {"cpu", "torch_threads", "previous"}; :func:`unpin` undoes it."""
    import torch

    single_thread_env()
    previous = {"threads": torch.get_num_threads(), "cpus": None}
    torch.set_num_threads(1)
    cpu = None
    if hasattr(os, "sched_setaffinity"):
        cpus = sorted(os.sched_getaffinity(0))
        previous["cpus"] = set(cpus)
        cpu = idlest_cpu(cpus)
        os.sched_setaffinity(0, {cpu})
    return {"cpu": cpu, "torch_threads": torch.get_num_threads(), "previous": previous}


def idlest_cpu(cpus, window_s: float = 0.3) -> int:
    """The CPU of ``cpus`` with the least busy time over ``window_s`` (from /proc/stat; on a shared
    machine other processes may be pinned to a core); the last one where that cannot be read."""

    def busy() -> dict:
        out = {}
        for line in Path("/proc/stat").read_text().splitlines():
            f = line.split()
            if f[0].startswith("cpu") and f[0] != "cpu":
                vals = list(map(int, f[1:]))
                out[int(f[0][3:])] = sum(vals) - vals[3] - (vals[4] if len(vals) > 4 else 0)  # minus idle, iowait
        return out

    try:
        b0 = busy()
        time.sleep(window_s)
        b1 = busy()
        return min(cpus, key=lambda c: (b1.get(c, 0) - b0.get(c, 0), -c))
    except (OSError, ValueError, IndexError):
        return cpus[-1]


def unpin(pin: dict) -> None:
    """Restore the CPU set and torch thread count that :func:`pin_single_core` changed."""
    import torch

    prev = pin.get("previous") or {}
    if prev.get("cpus"):
        os.sched_setaffinity(0, prev["cpus"])
    if prev.get("threads"):
        torch.set_num_threads(prev["threads"])


def matmul_rate(rows: int = MM_ROWS, width: int = MM_WIDTH, repeats: int = 15, inner: int = 40) -> float:
    """Best single-thread float32 ``torch.mm`` rate in flop/s for (rows x width) @ (width x width)."""
    import torch

    gen = torch.Generator().manual_seed(0)
    a = torch.randn(rows, width, generator=gen)
    b = torch.randn(width, width, generator=gen)
    out = torch.empty(rows, width)
    for _ in range(inner):  # warm up
        torch.mm(a, b, out=out)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(inner):
            torch.mm(a, b, out=out)
        best = min(best, (time.perf_counter_ns() - t0) / inner)
    return 2.0 * rows * width * width / (best * 1e-9)


def idle_probe(solver, calls: int = 200, sleep_us: float = 50.0) -> dict:
    """Median network phase (``solver.update_slots()``) back to back and after a short sleep."""

    def median(gap: float) -> float:
        ts = []
        for _ in range(calls):
            if gap:
                time.sleep(gap)
            t0 = time.perf_counter_ns()
            solver.update_slots()
            ts.append((time.perf_counter_ns() - t0) * 1e-3)
        return float(np.median(ts[calls // 10 :]))

    return {"back_to_back_us": median(0.0), "after_sleep_us": median(sleep_us * 1e-6), "sleep_us": sleep_us}


def minimal_network_us(spec: ModelSpec, N: int, rate: float) -> float:
    """The least time the first-order slots need: N (1 + min(n_in, n_out)) rows through every weight
    matrix, 2 flops per weight and row, at ``rate`` flop/s."""
    rows = N * (1 + min(spec.n_in, spec.n_out))
    return 2.0 * rows * spec.weights / rate * 1e6


def matmul_profile(spec: ModelSpec, N: int, repeats: int = 7) -> dict:
    """A profile of the network phase: the best time of the first-order slots' arithmetic for
    ``spec`` as bare float32 matrix products and nothing else: values (N x in) and tangents
    (n_in N x in) through each weight as two products (``separate_us``), and stacked into one
    product per weight (``fused_us``: (N (1 + n_in)) x in), as the chain linearizer does.  Distinct weight matrices, as in the network,
    so weights that do not fit the caches are streamed like in the real call."""
    import torch

    gen = torch.Generator().manual_seed(1)
    mats = [
        (
            torch.randn(N, i, generator=gen),
            torch.randn(spec.n_in * N, i, generator=gen),
            torch.randn((1 + spec.n_in) * N, i, generator=gen),
            torch.randn(i, o, generator=gen),
        )
        for i, o in spec.weight_shapes()
    ]

    def best(fn) -> float:
        b = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter_ns()
            fn()
            b = min(b, time.perf_counter_ns() - t0)
        return b * 1e-3

    def separate():
        for a, T, _, W in mats:
            torch.mm(a, W)
            torch.mm(T, W)

    def fused():
        for _, _, X, W in mats:
            torch.mm(X, W)

    return {"separate_us": best(separate), "fused_us": best(fused)}


# ------------------------------------------------------------------------------------------------
# the exact dynamics in numpy/torch (plant and check of the naive linearisation)


class ExactDynamics:
    """The config's nominal model plus the exact network (a float64 copy of ``model``), the plant of
    the closed loop and the reference of the naive linearisation.  Batched over leading dimensions.

    Nominal models: ``quadrotor`` (:func:`nmpcgen.sim.nominal_dynamics` with the config's airframe)
    and ``double_integrator`` (p' = v, v' = u).  Feature blocks: ``v_world``, ``v_body``
    (quadrotor), ``p``, ``a_cmd`` (the double integrator's input); outputs ``a_world`` (v' += y)
    and ``a_body`` (v' += R(q) y, quadrotor), as :mod:`nmpcgen.model` defines them."""

    _FEATURES = {"double_integrator": ("p", "v_world", "a_cmd"), "quadrotor": ("v_body", "v_world")}
    _OUTPUTS = {"double_integrator": ("a_world",), "quadrotor": ("a_body", "a_world")}

    def __init__(self, cfg: Config, model=None):
        self.cfg = cfg
        self.kind = cfg.model
        if self.kind not in PLANTS:
            raise ValueError(f"unsupported nominal model {self.kind!r}; expected one of {PLANTS}")
        self.nx, self.nu = cfg.nx, cfg.nu
        self.vi = cfg.spec.v_index
        self.pi = cfg.spec.p_index
        self.qi = cfg.spec.quaternion
        self.inputs, self.outputs = tuple(cfg.residual.inputs), tuple(cfg.residual.outputs)
        if model is not None:
            bad = [b for b in self.inputs if b not in self._FEATURES[self.kind]]
            bad += [b for b in self.outputs if b not in self._OUTPUTS[self.kind]]
            if bad:
                raise ValueError(
                    f"the scaling benchmark's plant supports the residual blocks "
                    f"{self._FEATURES[self.kind]} -> {self._OUTPUTS[self.kind]} of model "
                    f"{self.kind!r}, got {cfg.residual.inputs} -> {cfg.residual.outputs}"
                )
        self.model = copy.deepcopy(model).double().eval() if model is not None else None

    def nominal(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        if self.kind == "quadrotor":
            from . import sim

            return sim.nominal_dynamics(x, u, self.cfg.airframe)
        v = x[..., self.vi : self.vi + 3]
        return np.concatenate(np.broadcast_arrays(v, u), axis=-1)

    def _rot(self, x: np.ndarray) -> np.ndarray:
        from . import sim

        return sim.rotation_matrix(x[..., self.qi : self.qi + 4])

    def xdot(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        xd = self.nominal(x, u)
        if self.model is None:
            return xd
        import torch

        R = self._rot(x) if self.qi is not None else None
        v = x[..., self.vi : self.vi + 3]
        parts = []
        for name in self.inputs:
            if name == "v_world":
                parts.append(v)
            elif name == "v_body":
                parts.append(np.einsum("...ji,...j->...i", R, v))
            elif name == "p":
                parts.append(x[..., self.pi : self.pi + 3])
            else:  # a_cmd
                parts.append(np.broadcast_to(u, x.shape[:-1] + (self.nu,)))
        z = np.concatenate(parts, axis=-1)
        with torch.no_grad():
            y = self.model(torch.from_numpy(np.ascontiguousarray(z.reshape(-1, z.shape[-1])))).numpy()
        y = y.reshape(z.shape[:-1] + (y.shape[-1],))
        off = 0
        for name in self.outputs:
            yb = y[..., off : off + 3]
            off += 3
            xd[..., self.vi : self.vi + 3] += yb if name == "a_world" else np.einsum("...ij,...j->...i", R, yb)
        return xd

    def rk4(self, x: np.ndarray, u: np.ndarray, dt: float | None = None) -> np.ndarray:
        h = self.cfg.ocp.dt if dt is None else dt
        k1 = self.xdot(x, u)
        k2 = self.xdot(x + 0.5 * h * k1, u)
        k3 = self.xdot(x + 0.5 * h * k2, u)
        k4 = self.xdot(x + h * k3, u)
        return x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One node step of the plant: :meth:`rk4`, the quaternion (if any) renormalised."""
        xn = self.rk4(x, u)
        if self.qi is not None:
            xn[..., self.qi : self.qi + 4] /= np.linalg.norm(xn[..., self.qi : self.qi + 4], axis=-1, keepdims=True)
        return xn

    def jacobians(self, x: np.ndarray, u: np.ndarray, h: float = 1e-5) -> tuple[np.ndarray, np.ndarray]:
        """Central differences of :meth:`rk4` for one node: (A (nx x nx), B (nx x nu))."""
        nx = self.nx
        xu = np.concatenate([x, u])
        E = np.eye(nx + self.nu) * h
        P = xu + E
        M = xu - E
        D = (self.rk4(P[:, :nx], P[:, nx:]) - self.rk4(M[:, :nx], M[:, nx:])) / (2 * h)  # (nx+nu, nx)
        return D.T[:, :nx], D.T[:, nx:]


# ------------------------------------------------------------------------------------------------
# the closed loop


def circle_reference(N: int, dt: float, step: int, x_rest, u_rest, v_index: int) -> np.ndarray:
    """(N+1, nx+nu) reference window of control step ``step`` on the gentle circle (:data:`CIRCLE`):
    :func:`nmpcgen.deploy.circle_reference` with this benchmark's circle."""
    r, height, period, _ = CIRCLE
    return deploy.circle_reference(N, dt, u_rest, step, x_rest, v_index, radius=r, height=height, period=period)


def initial_state(x_rest) -> np.ndarray:
    """At rest (level, for the quadrotor), :data:`CIRCLE`'s drop below the circle's start point."""
    r, height, _, drop = CIRCLE
    return deploy.initial_state(x_rest, radius=r, height=height, drop=drop)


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
        s.set_reference(circle_reference(self.N, self.dt, t, self.x_rest, self.u_rest, self.v_index))
        t0 = time.perf_counter_ns()
        s.prepare()
        u = s.feedback(x)
        t1 = time.perf_counter_ns()
        tm = s.timings
        return u, ((t1 - t0) * 1e-3, tm["network_us"], tm["prepare_us"], tm["feedback_us"])

    def fly(self, steps: int, counted_from: int = 0, sample_at: int | None = None) -> None:
        """The closed loop from rest below the circle; steps before ``counted_from`` are not timed."""
        x = initial_state(self.x_rest)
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


# ------------------------------------------------------------------------------------------------
# the naive linearisation as CasADi MX code


def naive_function(cfg: Config, model, name: str = "naive_lin"):
    """``name(X (nx x N), U (nu x N)) -> (X_next (nx x N), A (nx x nx N), B (nx x nu N))``: RK4 with
    the exact network in every stage (the config's nominal model and residual blocks, through
    :func:`nmpcgen.ocp.continuous_dynamics`) and its Jacobians, for all N nodes (a serial map of
    one node)."""
    import casadi as ca
    from .ocp import continuous_dynamics, rk4
    from .residual import to_casadi

    N, NX, NU = cfg.ocp.N, cfg.nx, cfg.nu
    x = ca.MX.sym("x", NX)
    u = ca.MX.sym("u", NU)
    xn = rk4(continuous_dynamics(cfg, lambda z: to_casadi(model, z)), x, u, cfg.ocp.dt)
    node = ca.Function(f"{name}_node", [x, u], [xn, ca.jacobian(xn, x), ca.jacobian(xn, u)])
    mapped = node.map(N, "serial")
    X = ca.MX.sym("X", NX, N)
    U = ca.MX.sym("U", NU, N)
    return ca.Function(name, [X, U], mapped(X, U), ["X", "U"], ["X_next", "A", "B"])


#: The timing harness of the naive linearisation (C99 + POSIX clock_gettime).
HARNESS_C = r"""/* Times the CasADi-generated naive linearisation @NAME@ (nmpcgen bench scaling).
 * usage: harness IN.bin OUT.bin TIMES.txt MIN_REPS MAX_REPS BUDGET_S
 * IN.bin: the inputs' nonzeros (doubles); OUT.bin: the outputs' nonzeros of the last call;
 * TIMES.txt: per call "wall_us cpu_us" (CLOCK_MONOTONIC, CLOCK_THREAD_CPUTIME_ID), the first line
 * being the first (cold) call. */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "@NAME@.h"

static double now_us(clockid_t clk)
{
    struct timespec ts;
    clock_gettime(clk, &ts);
    return (double)ts.tv_sec * 1e6 + (double)ts.tv_nsec * 1e-3;
}

/* CasADi's compressed sparsity: [nrow, ncol, colind..., row...], or [nrow, ncol, 1] if dense */
static casadi_int nnz(const casadi_int *sp) { return sp[2] == 1 ? sp[0] * sp[1] : sp[2 + sp[1]]; }

int main(int argc, char **argv)
{
    casadi_int sz_arg, sz_res, sz_iw, sz_w, i, n_in = @NAME@_n_in(), n_out = @NAME@_n_out();
    const casadi_real **arg;
    casadi_real **res, *w;
    casadi_int *iw;
    double *wall, *cpu, t0, c0, start;
    long reps = 0, min_reps, max_reps;
    double budget;
    int mem, status = 0;
    FILE *f;
    if (argc != 7) {
        fprintf(stderr, "usage: %s IN.bin OUT.bin TIMES.txt MIN_REPS MAX_REPS BUDGET_S\n", argv[0]);
        return 2;
    }
    min_reps = atol(argv[4]);
    max_reps = atol(argv[5]);
    budget = atof(argv[6]) * 1e6;
    @NAME@_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
    arg = calloc((size_t)(sz_arg + n_in), sizeof *arg);
    res = calloc((size_t)(sz_res + n_out), sizeof *res);
    iw = malloc(sizeof *iw * (size_t)(sz_iw + 1));
    w = malloc(sizeof *w * (size_t)(sz_w + 1));
    wall = malloc(sizeof *wall * (size_t)(max_reps + 1));
    cpu = malloc(sizeof *cpu * (size_t)(max_reps + 1));
    f = fopen(argv[1], "rb");
    if (!f) { perror(argv[1]); return 1; }
    for (i = 0; i < n_in; ++i) {
        casadi_int n = nnz(@NAME@_sparsity_in(i));
        casadi_real *a = malloc(sizeof *a * (size_t)(n + 1));
        if (fread(a, sizeof *a, (size_t)n, f) != (size_t)n) { fprintf(stderr, "short input\n"); return 1; }
        arg[i] = a;
    }
    fclose(f);
    for (i = 0; i < n_out; ++i)
        res[i] = malloc(sizeof(casadi_real) * (size_t)(nnz(@NAME@_sparsity_out(i)) + 1));
    @NAME@_incref();
    mem = @NAME@_checkout();
    for (start = now_us(CLOCK_MONOTONIC); reps <= max_reps; ++reps) {   /* call 0: the cold call */
        if (reps > min_reps && now_us(CLOCK_MONOTONIC) - start >= budget)
            break;
        t0 = now_us(CLOCK_MONOTONIC);
        c0 = now_us(CLOCK_THREAD_CPUTIME_ID);
        status |= @NAME@(arg, res, iw, w, mem);
        cpu[reps] = now_us(CLOCK_THREAD_CPUTIME_ID) - c0;
        wall[reps] = now_us(CLOCK_MONOTONIC) - t0;
        if (reps == 0)
            start = now_us(CLOCK_MONOTONIC);
    }
    @NAME@_release(mem);
    @NAME@_decref();
    if (status) { fprintf(stderr, "@NAME@ returned %d\n", status); return 1; }
    f = fopen(argv[2], "wb");
    for (i = 0; i < n_out; ++i)
        fwrite(res[i], sizeof(casadi_real), (size_t)nnz(@NAME@_sparsity_out(i)), f);
    fclose(f);
    f = fopen(argv[3], "w");
    for (i = 0; i < reps; ++i)
        fprintf(f, "%.3f %.3f\n", wall[i], cpu[i]);
    fclose(f);
    return 0;
}
"""


@dataclass
class NaiveBuild:
    """A compiled naive linearisation (or why there is none)."""

    dir: Path
    name: str
    function: object = None  # the CasADi Function (sparsities of the outputs)
    exe: Path | None = None
    gen_s: float = 0.0
    compile_s: float | None = None
    compile_cpu_s: float | None = None
    c_bytes: int = 0
    cached: bool = False
    error: str | None = None
    stride1: bool = False  # casadi_mtimes_dense's loops interchanged (generate_naive)


def _naive_cflags() -> list[str]:
    from .build import DEFAULT_ARCH_FLAGS, DEFAULT_CFLAGS

    arch = os.environ.get("NMPCGEN_ARCH_FLAGS")
    return list(DEFAULT_CFLAGS) + (arch.split() if arch is not None else list(DEFAULT_ARCH_FLAGS))


#: CasADi's dense product ``z += x y`` (x column-major), as its code generator prints it: for
#: every z[j] the k-loop runs innermost, i.e. along a row of x with a stride of nrow_x.
_MTIMES_CASADI = """    for (i=0; i<ncol_y; ++i) {
      for (j=0; j<nrow_x; ++j) {
        for (k=0; k<ncol_x; ++k) {
          z[j + i*nrow_x] += x[j + k*nrow_x] * y[k + i*ncol_x];
        }
      }
    }"""
#: The same loops interchanged (j innermost: stride 1, vectorisable).  Every z[j] still sums its
#: terms in the same k order, so the results are bitwise the same; gcc's own loop interchange
#: (-O3) does this for some generated files and not for others (see :func:`generate_naive`).
_MTIMES_STRIDE1 = """    for (i=0; i<ncol_y; ++i) {
      for (k=0; k<ncol_x; ++k) {
        for (j=0; j<nrow_x; ++j) {
          z[j + i*nrow_x] += x[j + k*nrow_x] * y[k + i*ncol_x];
        }
      }
    }"""


def generate_naive(cfg: Config, model, out_dir: Path, name: str = "naive_lin", stride1: bool = True) -> NaiveBuild:
    """Print :func:`naive_function` and the harness as C into ``out_dir`` (not compiled yet).

    With ``stride1`` the loops of CasADi's dense matrix-vector helper ``casadi_mtimes_dense`` are
    interchanged (:data:`_MTIMES_STRIDE1`): the same arithmetic in the same order per output, so
    bitwise the same results, but a stride-1 inner loop.  gcc -O3 interchanges these loops itself
    in some generated files (the quadrotor's, measured) and not in others (the double
    integrator's: 6x slower at 5x128), so without the patch the naive baseline would depend on a
    compiler heuristic.  ``nb.stride1`` tells whether the helper was found and patched."""
    import casadi as ca

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    F = naive_function(cfg, model, name)
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": True})
    cg.add(F)
    cg.generate(str(out_dir) + os.sep)
    src = out_dir / f"{name}.c"
    patched = False
    if stride1:
        text = src.read_text()
        if text.count(_MTIMES_CASADI) == 1:
            src.write_text(text.replace(_MTIMES_CASADI, _MTIMES_STRIDE1))
            patched = True
    (out_dir / "harness.c").write_text(HARNESS_C.replace("@NAME@", name))
    nb = NaiveBuild(out_dir, name, F, gen_s=time.perf_counter() - t0, stride1=patched)
    nb.c_bytes = src.stat().st_size
    return nb


#: Runs a command under a CPU-time limit and reports its children's CPU time (``times``) on stderr.
_LIMITED = 'ulimit -t "$1"; shift; "$@"; rc=$?; times >&2; exit $rc'


def _children_cpu_s(stderr: str) -> float | None:
    """User + system seconds of the children from the last line of ``times`` output."""
    import re

    lines = [ln for ln in stderr.strip().splitlines() if re.fullmatch(r"\s*\d+m[\d.]+s\s+\d+m[\d.]+s\s*", ln)]
    if not lines:
        return None
    return sum(int(m) * 60 + float(sec) for m, sec in re.findall(r"(\d+)m([\d.]+)s", lines[-1]))


def compile_naive(
    nb: NaiveBuild, cflags: list[str] | None = None, limit_s: float = NAIVE_COMPILE_LIMIT_S
) -> NaiveBuild:
    """gcc the generated C and the harness into one program (cached by the hash of sources and
    flags); sets ``exe``, ``compile_s`` (wall) and ``compile_cpu_s``, or ``error`` when gcc fails
    or needs more than ``limit_s`` of CPU time (a CPU-time limit, ``ulimit -t``: on a shared
    machine the wall time of a compile depends on the other processes)."""
    import signal

    flags = list(cflags) if cflags is not None else _naive_cflags()
    srcs = [nb.dir / f"{nb.name}.c", nb.dir / "harness.c"]
    h = hashlib.sha256(" ".join(flags).encode())
    for s in srcs + [nb.dir / f"{nb.name}.h"]:
        h.update(s.read_bytes())
    digest = h.hexdigest()[:16]
    exe = nb.dir / f"harness_{digest}"
    meta = nb.dir / f"harness_{digest}.json"
    if exe.is_file() and meta.is_file():
        m = json.loads(meta.read_text())
        nb.exe, nb.compile_s, nb.compile_cpu_s, nb.cached = exe, m["compile_s"], m.get("compile_cpu_s"), True
        return nb
    cc = os.environ.get("CC", "gcc")
    if shutil.which(cc) is None:
        nb.error = f"not run: C compiler {cc!r} not found"
        return nb
    cmd = [
        "sh",
        "-c",
        _LIMITED,
        "sh",
        str(int(limit_s)),
        cc,
        *flags,
        f"-I{nb.dir}",
        *map(str, srcs),
        "-o",
        str(exe) + ".tmp",
        "-lm",
    ]
    t0 = time.perf_counter()
    # own process group: on a timeout the compiler proper (cc1) is killed too, not only the driver
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=8 * limit_s)  # a safety net; the CPU limit acts first
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
    wall = time.perf_counter() - t0
    cpu = _children_cpu_s(err)
    nb.compile_cpu_s = cpu
    if proc.returncode != 0:
        if (cpu is not None and cpu >= 0.95 * limit_s) or proc.returncode < 0:
            nb.error = (
                f"not run: gcc {' '.join(flags)} needed more than {limit_s:.0f} s of CPU time on "
                f"{nb.c_bytes / 1e6:.0f} MB of CasADi-generated C (stopped after {wall:.0f} s)"
            )
        else:
            nb.error = f"not run: gcc failed ({proc.returncode}): {(out + err).strip()[-500:]}"
        Path(str(exe) + ".tmp").unlink(missing_ok=True)
        return nb
    nb.compile_s = wall
    os.replace(str(exe) + ".tmp", exe)
    meta.write_text(json.dumps({"compile_s": wall, "compile_cpu_s": cpu, "flags": flags}))
    for old in nb.dir.glob("harness_*"):
        if old.name not in (exe.name, meta.name) and old.name != "harness.c":
            old.unlink(missing_ok=True)
    nb.exe = exe
    return nb


def run_naive(
    nb: NaiveBuild, X: np.ndarray, U: np.ndarray, min_reps: int, max_reps: int, budget_s: float
) -> tuple[np.ndarray, dict]:
    """Run the harness at the iterate (X (N, nx), U (N, nu)): a first call, then at least
    ``min_reps`` and at most ``max_reps`` more, until ``budget_s`` has passed.  Returns (times,
    outputs): times (calls, 2) of [wall µs, thread CPU µs] per call, outputs {"X_next" (N, nx),
    "A" (N, nx, nx), "B" (N, nx, nu)}.  A first call slower than 1 s counts as a timed call;
    otherwise it is a warm-up and dropped."""
    d = nb.dir
    # column-major X (nx x N) and U (nu x N): node k's state is contiguous, i.e. X (N, nx) row by row
    data = [np.asarray(X, dtype=np.float64).ravel(), np.asarray(U, dtype=np.float64).ravel()]
    np.concatenate(data).tofile(d / "in.bin")
    res = subprocess.run(
        [
            str(nb.exe),
            str(d / "in.bin"),
            str(d / "out.bin"),
            str(d / "times.txt"),
            str(min_reps),
            str(max_reps),
            repr(float(budget_s)),
        ],
        capture_output=True,
        text=True,
    )
    if res.returncode != 0:
        raise RuntimeError(f"naive harness failed ({res.returncode}): {res.stderr.strip()}")
    times = np.loadtxt(d / "times.txt", ndmin=2)
    times = times if times[0, 0] > 1e6 or times.shape[0] == 1 else times[1:]
    raw = np.fromfile(d / "out.bin", dtype=np.float64)
    import casadi as ca

    F = nb.function
    outs, off = {}, 0
    for i, key in enumerate(("X_next", "A", "B")):
        sp = F.sparsity_out(i)
        n = sp.nnz()
        outs[key] = np.asarray(ca.DM(sp, raw[off : off + n]).full())
        off += n
    N, NX, NU = X.shape[0], X.shape[1], U.shape[1]
    outs["X_next"] = outs["X_next"].T
    outs["A"] = outs["A"].reshape(NX, N, NX).transpose(1, 0, 2)
    outs["B"] = outs["B"].reshape(NX, N, NU).transpose(1, 0, 2)
    return times, outs


def check_naive(outs: dict, exact: ExactDynamics, X: np.ndarray, U: np.ndarray) -> dict:
    """Max abs errors of the naive outputs against the float64 RK4 of the exact network (x_next)
    and its central differences (A, B)."""
    xn = exact.rk4(X, U)
    errA = errB = 0.0
    for k in range(X.shape[0]):
        A, B = exact.jacobians(X[k], U[k])
        errA = max(errA, float(np.abs(outs["A"][k] - A).max()))
        errB = max(errB, float(np.abs(outs["B"][k] - B).max()))
    return {"x_next": float(np.abs(outs["X_next"] - xn).max()), "A": errA, "B": errB}


# ------------------------------------------------------------------------------------------------
# building everything


@dataclass
class Job:
    """One method for one model: what was built and, after timing, its record."""

    spec: ModelSpec | None
    method: str
    variant: str
    dir: Path | None = None
    build: Future | None = None
    gen_s: float = 0.0
    build_s: float | None = None
    build_cached: bool = False
    error: str | None = None
    naive: NaiveBuild | None = None
    solver: object = None
    runner: LoopRunner | None = None
    record: dict = field(default_factory=dict)  # the mx-codegen naive's timings
    extra: dict = field(default_factory=dict)  # profiles measured in the timing phase
    cfg: Config | None = None  # the plant's config

    @property
    def plant(self) -> str:
        return self.cfg.model

    @property
    def key(self) -> tuple:
        """(plant, model name): models are told apart by plant and name."""
        return self.plant, (self.spec.name if self.spec else NOMINAL)


def _timed_build(art_dir: Path, name: str) -> tuple[float | None, bool]:
    """Compile a solver; returns (seconds, cached).  A module that was already built (same
    inputs; nothing compiles in under half a second) keeps the compile time recorded beside its
    folder when it was built (None if there is no record)."""
    from .build import build_module

    t0 = time.perf_counter()
    build_module(art_dir, name)
    dt = time.perf_counter() - t0
    side = art_dir.parent / f"{art_dir.name}.build.json"
    if dt < 0.5:
        return (float(json.loads(side.read_text())["build_s"]) if side.is_file() else None), True
    side.write_text(json.dumps({"build_s": dt}))
    return dt, False


def _timed_naive_compile(nb: NaiveBuild, cflags) -> NaiveBuild:
    return compile_naive(nb, cflags)


def prepare_jobs(
    cfgs: dict,
    specs,
    methods,
    work: Path,
    st: Settings,
    pool: ThreadPoolExecutor,
    output_scale: float,
    naive_cflags=None,
) -> tuple[list[Job], dict]:
    """Generate every artefact (here, serially) and queue its compilation in ``pool``; returns the
    jobs (the nominal solvers first, in :data:`PLANTS` order) and {(plant, model name): torch
    model}.  ``cfgs``: {plant: config} of the plants of ``specs``; artefacts go to
    ``work/<plant>/<model>/<backend>``."""
    from . import nets
    from .errors import ModelError
    from .pipeline import generate

    jobs: list[Job] = []
    for plant in (p for p in PLANTS if p in cfgs):
        cfg = cfgs[plant]
        nominal = Job(None, NOMINAL, "backend taylor, no network", work / plant / "nominal", cfg=cfg)
        generate(cfg, None, nominal.dir)
        nominal.build = pool.submit(_timed_build, nominal.dir, cfg.name)
        jobs.append(nominal)
    models = {}
    for spec in sorted(specs, key=lambda m: -m.params):  # the longest compiles start first
        cfg = cfgs[spec.plant]
        model = nets.mlp(spec.n_in, spec.n_out, spec.layers, spec.width, seed=0, output_scale=output_scale)
        models[(spec.plant, spec.name)] = model
        mdir = work / spec.plant / spec.name
        mdir.mkdir(parents=True, exist_ok=True)
        pt = nets.save(model, mdir / "model.pt")
        for method in methods:
            if method == "ours-torch":
                jobs.append(_solver_job(cfg, spec, method, "backend taylor", "taylor", pt, mdir, pool))
            elif method == "c-taylor":
                if spec.params > C_TAYLOR_MAX_PARAMS:
                    jobs.append(
                        Job(
                            spec,
                            method,
                            "backend c-taylor",
                            cfg=cfg,
                            error=(
                                f"skipped: {spec.params} parameters > {C_TAYLOR_MAX_PARAMS}; c-taylor prints every weight "
                                f"as a literal into the C (about {spec.params * 24 / 1e6:.0f} MB here), and gcc's time and "
                                f"memory on it grow with the network"
                            ),
                        )
                    )
                else:
                    jobs.append(_solver_job(cfg, spec, method, "backend c-taylor", "c-taylor", pt, mdir, pool))
            elif method == "naive":
                mx = True
                try:
                    jobs.append(_solver_job(cfg, spec, method, "casadi-backend", "casadi", pt, mdir, pool))
                    mx = st.naive_mx_always
                except ModelError as exc:
                    _log(f"{spec.plant}/{spec.name}: casadi backend refuses ({exc}); naive via MX codegen")
                variants = [(MX, "naive_mx", True)] if mx else []
                if spec.name in st.naive_casadi_order:
                    variants.append((MX_CASADI, "naive_mx_casadi_order", False))
                for variant, sub, stride1 in variants:
                    job = Job(spec, method, variant, mdir / sub, cfg=cfg)
                    _log(f"{spec.plant}/{spec.name}: generating the naive MX linearisation ({variant})")
                    job.naive = generate_naive(cfg, model, job.dir, stride1=stride1)
                    job.gen_s = job.naive.gen_s
                    job.build = pool.submit(_timed_naive_compile, job.naive, naive_cflags)
                    jobs.append(job)
            else:
                raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    return jobs, models


def _solver_job(cfg, spec, method, variant, backend, pt, mdir, pool) -> Job:
    from .pipeline import generate

    job = Job(spec, method, variant, mdir / backend, cfg=cfg)
    t0 = time.perf_counter()
    generate(cfg, pt, job.dir, backend=backend)
    job.gen_s = time.perf_counter() - t0
    job.build = pool.submit(_timed_build, job.dir, cfg.name)
    return job


def finish_builds(jobs: list[Job]) -> None:
    """Wait for every compile; record its time or error."""
    for job in jobs:
        if job.build is None:
            continue
        try:
            res = job.build.result()
        except Exception as exc:  # a failed build is reported, not fatal
            job.error = f"not run: build failed: {type(exc).__name__}: {str(exc)[:300]}"
            continue
        if isinstance(res, NaiveBuild):
            job.build_s, job.build_cached = res.compile_s, res.cached
            if res.error:
                job.error = res.error
        else:
            job.build_s, job.build_cached = res


# ------------------------------------------------------------------------------------------------
# the run


def _residual_label(cfg: Config) -> str:
    n_in, n_out = cfg.residual.n_in, cfg.residual.n_out
    return f"{' + '.join(cfg.residual.inputs)} ({n_in}) -> {' + '.join(cfg.residual.outputs)} ({n_out})"


def plant_meta(cfg: Config) -> dict:
    """The facts of one plant's config that the report states."""
    o = cfg.ocp
    return {
        "model": cfg.model,
        "name": cfg.name,
        "nx": cfg.nx,
        "nu": cfg.nu,
        "N": o.N,
        "dt": o.dt,
        "integrator": "RK4",
        "residual": _residual_label(cfg),
        "Q": list(o.Q),
        "R": list(o.R),
        "u_min": list(o.u_min),
        "u_max": list(o.u_max),
        "x_rest": list(cfg.x_rest),
        "u_rest": list(cfg.u_rest),
    }


def run(
    quick: bool = False,
    out_dir="benchmarks/results",
    json_path=None,
    work_dir=None,
    models=None,
    methods=METHODS,
    st: Settings | None = None,
    output_scale: float = OUTPUT_SCALE,
    naive_cflags=None,
    write: bool = True,
    jobs_parallel: int = 2,
) -> dict:
    """Build, time and report; returns the report {"meta", "records", "targets", "largest"}.

    ``models``: ModelSpecs or names of :data:`MODELS` (default all, or :data:`QUICK_MODELS` with
    ``quick``); each runs on its ``plant``, and every plant present gets its nominal solver.
    ``work_dir`` holds the artefacts (default ``generated/scaling``; builds are cached there).
    Compiles run ``jobs_parallel`` at a time before any timing; the timings run pinned to one core
    (the pinning is undone afterwards).  With ``write`` the markdown table and the plot go to
    ``out_dir`` (``scaling.md`` and ``scaling.png``, or ``scaling_quick.*``) and, if given, the
    JSON to ``json_path``."""
    import torch

    t_start = time.perf_counter()
    single_thread_env()
    torch.set_num_threads(1)
    # which linearizer was timed (nmpcgen/residual.py is being tuned): its source's digest, at the start
    lin_src = hashlib.sha256((Path(__file__).parent / "residual.py").read_bytes()).hexdigest()[:16]
    st = st or settings(quick)
    by_name = {m.name: m for m in MODELS}
    custom = models is not None
    if models is None:
        models = QUICK_MODELS if quick else [m.name for m in MODELS]
    specs = [by_name[m] if isinstance(m, str) else m for m in models]
    keys = [(m.plant, m.name) for m in specs]
    if len(set(keys)) != len(keys):
        raise ValueError(f"duplicate models: {keys}")
    cfgs = {p: plant_config(p) for p in PLANTS if any(m.plant == p for m in specs)}
    work = Path(work_dir) if work_dir is not None else Path("generated") / "scaling"
    work.mkdir(parents=True, exist_ok=True)

    _log(f"generating {len(specs)} models x {list(methods)} on {list(cfgs)} in {work}")
    with ThreadPoolExecutor(max_workers=max(1, jobs_parallel)) as pool:
        jobs, torch_models = prepare_jobs(cfgs, specs, methods, work, st, pool, output_scale, naive_cflags)
        _log("waiting for the compilers")
        finish_builds(jobs)
    t_built = time.perf_counter()
    _log(f"built in {t_built - t_start:.0f} s; timing on one core")

    pin = pin_single_core()
    # no garbage collection while timing (as timeit does): with the naive CasADi graphs and the
    # models alive, Python's collector ran through the first round's steps and made every in-process
    # solver's median about 1.5x slower in that round only (measured; the naive harnesses run in
    # processes of their own)
    gc.collect()
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        meta = time_jobs(jobs, torch_models, st)
    finally:
        if gc_was_enabled:
            gc.enable()
        unpin(pin)
    records = make_records(
        jobs, meta["mm_rate_gflops"] * 1e9, st.rounds, [v * 1e9 for v in meta["mm_rate_rounds_gflops"]]
    )
    order = {m: i for i, m in enumerate((NOMINAL,) + METHODS)}
    records.sort(key=lambda r: (PLANTS.index(r["plant"]), r["params"], order[r["method"]], r["variant"]))
    for job in jobs:  # free the solvers (the large ones hold tens of MB)
        job.solver = job.runner = None

    first = next(iter(cfgs.values()))
    meta.update(
        {
            "quick": quick,
            "custom": custom,
            "date": time.strftime("%Y-%m-%d %H:%M:%S"),
            "cpu": cpu_model(),
            "machine": platform.machine(),
            "python": platform.python_version(),
            "torch": torch.__version__,
            "casadi": _casadi_version(),
            "gcc": _gcc_version(),
            "pinned_cpu": pin["cpu"],
            "torch_threads": pin["torch_threads"],
            "plants": {p: plant_meta(c) for p, c in cfgs.items()},
            "residual_py_sha256": lin_src,
            "N": first.ocp.N,
            "dt": first.ocp.dt,
            "n_in": 3,
            "n_out": 3,
            "output_scale": output_scale,
            "settings": dict(st.__dict__),
            "naive_cflags": list(naive_cflags or _naive_cflags()),
            "mm_shape": [MM_ROWS, MM_WIDTH, MM_WIDTH],
            "gpu": "none available in this run (the runtime's cuda path is untested here)",
            "build_s": t_built - t_start,
            "builds": sum(1 for j in jobs if j.build is not None),
            "builds_cached": sum(1 for j in jobs if j.build_cached),
        }
    )
    report = {"meta": meta, "records": records}
    report["targets"] = target_checks(records, meta)
    report["largest"] = largest_at(records)
    meta["total_s"] = time.perf_counter() - t_start
    if write:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        stem = "scaling_quick" if quick else "scaling"
        write_plot(report, out / f"{stem}.png")
        meta["total_s"] = time.perf_counter() - t_start
        (out / f"{stem}.md").write_text(render_markdown(report, f"{stem}.png"))
        if json_path:
            Path(json_path).parent.mkdir(parents=True, exist_ok=True)
            Path(json_path).write_text(json.dumps(report, indent=1, default=_json_default) + "\n")
    return report


def time_jobs(jobs: list[Job], torch_models: dict, st: Settings) -> dict:
    """The timing phase (call it pinned to one core): the matrix-multiply rate, the closed loops of
    every solver, then interleaved rounds of their replays and of the naive harnesses (every round
    times every method, so ours and naive are measured side by side under the same load).  Fills
    ``job.runner`` / ``job.record``; returns the run's measured metadata.  ``torch_models``:
    {(plant, name): model}."""
    import nmpcgen

    load_before = os.getloadavg() if hasattr(os, "getloadavg") else None
    rate_before = matmul_rate(repeats=st.mm_repeats)
    nominals = {j.plant: j for j in jobs if j.spec is None}
    plants = {(p, NOMINAL): ExactDynamics(j.cfg) for p, j in nominals.items()}
    plants.update({key: ExactDynamics(nominals[key[0]].cfg, m) for key, m in torch_models.items()})
    loopers = [j for j in jobs if not j.error and j.naive is None]
    total = st.warmup + st.rounds * st.steps
    sample_at = st.warmup + st.steps // 2
    _log(f"closed loop with the plant: {len(loopers)} solvers x {total} steps")
    for job in loopers:
        job.solver = nmpcgen.load(job.dir, threads=1)
        job.runner = LoopRunner(job.solver, plants[job.key], job.cfg)
        job.runner.fly(total, counted_from=st.warmup, sample_at=sample_at)
    for job in loopers:
        job.runner.replay(st.warmup, record=False)
    ours = {j.key: j for j in loopers if j.method == "ours-torch"}
    naive: dict[int, tuple] = {}  # id(job) -> (job, X, U, [times per round])
    for job in jobs:
        if job.naive is None or job.error:
            continue
        if job.plant not in nominals or nominals[job.plant].runner is None:
            job.error = "not run: the nominal solver of this plant did not run (its QP part is missing)"
            continue
        ref = ours.get(job.key)
        if ref is not None and ref.runner.iterate is not None:  # an iterate of ours' closed loop
            Xs, Us = ref.runner.iterate
            X, U = Xs[: job.cfg.ocp.N], Us
        else:
            X = np.tile(initial_state(job.cfg.x_rest), (job.cfg.ocp.N, 1))
            U = np.tile(np.asarray(job.cfg.u_rest, dtype=float), (job.cfg.ocp.N, 1))
        naive[id(job)] = (job, X, U, [])
    round_rates, outputs = [], {}
    for r in range(st.rounds):
        _log(f"round {r + 1}/{st.rounds}: {len(loopers)} solvers x {st.steps} steps, {len(naive)} naive linearisations")
        # the reference rate next to every round: the core's speed drifts on a shared machine
        round_rates.append(matmul_rate(repeats=st.mm_repeats))
        for job in loopers:
            job.runner.replay(st.steps)
        for key, (job, X, U, per_round) in list(naive.items()):
            try:
                times, outputs[key] = run_naive(
                    job.naive,
                    X,
                    U,
                    -(-st.naive_min_reps // st.rounds),
                    max(1, st.naive_max_reps // st.rounds),
                    st.naive_budget_s / st.rounds,
                )
            except RuntimeError as exc:
                job.error = f"not run: {exc}"
                del naive[key]
                continue
            per_round.append(times)
    nom_stats = {p: j.runner.stats(st.rounds) for p, j in nominals.items() if j.runner is not None}
    for job in ours.values():
        job.extra["matmul"] = matmul_profile(job.spec, job.cfg.ocp.N, repeats=7 if job.spec.params > 1e6 else 15)
    for key, (job, X, U, per_round) in naive.items():
        _log(
            f"{job.plant}/{job.spec.name}: the naive linearisation, {job.variant} ({job.naive.c_bytes / 1e6:.1f} MB "
            "of C): checking its outputs"
        )
        outs, times = outputs[key], np.concatenate(per_round)
        # thread CPU time: a call of milliseconds spans scheduler slices on a shared core, and its
        # wall time would then count other processes' time (which flatters ours)
        lin = float(np.median(times[:, 1]))
        nom = nom_stats[job.plant]
        nom_rounds = nom.get("round_step_us") or [nom["step_us"]] * len(per_round)
        job.record = {
            "steps": int(times.shape[0]),
            "step_us": lin + nom["step_us"],
            "step_p90_us": float(np.percentile(times[:, 1], 90)) + nom["step_us"],
            "round_step_us": [float(np.median(t[:, 1])) + n for t, n in zip(per_round, nom_rounds)],
            "network_us": lin,
            "network_wall_us": float(np.median(times[:, 0])),
            "prepare_us": nom["prepare_us"],
            "feedback_us": nom["feedback_us"],
            "failures": 0,
            "lin_check": check_naive(outs, plants[job.key], X, U),
            "stride1": job.naive.stride1,
            "outputs_sha256": hashlib.sha256(
                b"".join(np.ascontiguousarray(outs[k]).tobytes() for k in ("X_next", "A", "B"))
            ).hexdigest()[:16],
            "qp_from": f"nominal {PLANT_LABEL[job.plant]} solver (same run, same closed loop)",
        }
    probe = None
    if ours:
        first = min(ours.values(), key=lambda j: (j.spec.params, PLANTS.index(j.plant)))
        probe = {"model": first.spec.name, "plant": first.plant, **idle_probe(first.solver)}
    rate_after = matmul_rate(repeats=st.mm_repeats)
    return {
        "idle_probe": probe,
        "mm_rate_gflops": float(np.median(round_rates)) / 1e9,
        "mm_rate_rounds_gflops": [v / 1e9 for v in round_rates],
        "mm_rate_before_gflops": rate_before / 1e9,
        "mm_rate_after_gflops": rate_after / 1e9,
        "loadavg_before_timing": load_before,
        "loadavg_after_timing": os.getloadavg() if load_before is not None else None,
    }


def make_records(jobs: list[Job], rate: float, rounds: int = 1, round_rates=None) -> list[dict]:
    """One JSON-ready record per job (model, plant and method); ``rate``: matrix-multiply flop/s;
    ``rounds``: replay rounds (for the per-round medians); ``round_rates``: the reference rate
    measured before each round (flop/s)."""
    ours = {j.key: j for j in jobs if j.method == "ours-torch" and j.runner is not None}
    nominals = {j.plant: j for j in jobs if j.spec is None}
    records = []
    for job in jobs:
        spec, N = job.spec, job.cfg.ocp.N
        nominal = nominals.get(job.plant)
        rec = {
            "model": spec.name if spec else NOMINAL,
            "plant": job.plant,
            "aliases": list(spec.aliases) if spec else [],
            "layers": spec.layers if spec else 0,
            "width": spec.width if spec else 0,
            "params": spec.params if spec else 0,
            "method": job.method,
            "variant": job.variant,
            "status": "ok",
            "reason": None,
            "gen_s": round(job.gen_s, 3),
            "build_s": None if job.build_s is None else round(job.build_s, 3),
            "build_cached": job.build_cached,
        }
        if job.naive is not None:
            rec["c_mb"] = round(job.naive.c_bytes / 1e6, 2)
            cpu = job.naive.compile_cpu_s
            rec["build_cpu_s"] = None if cpu is None else round(cpu, 3)
        if job.error:
            rec.update(status="skipped" if job.error.startswith("skipped") else "not run", reason=job.error)
        elif job.runner is not None:
            rec.update(job.runner.stats(rounds))
        elif job.record:
            rec.update(job.record)
        else:
            rec.update(status="not run", reason="not run: not timed")
        if rec["status"] == "ok":
            rec["hz"] = 1e6 / rec["step_us"]
            if job.runner is not None and spec is not None:
                u_me = np.asarray(job.runner.u)
                # the network's effect on the commands (the nominal solver flies the nominal plant)
                if nominal is not None and nominal.runner is not None:
                    rec["max_du_vs_nominal"] = float(np.abs(u_me - np.asarray(nominal.runner.u)).max())
                if job.method != "ours-torch" and job.key in ours:
                    rec["max_du_vs_ours"] = float(np.abs(u_me - np.asarray(ours[job.key].runner.u)).max())
            if "matmul" in job.extra:
                rec["matmul_separate_us"] = job.extra["matmul"]["separate_us"]
                rec["matmul_fused_us"] = job.extra["matmul"]["fused_us"]
            if spec is not None and job.method == "ours-torch" and spec.params >= EFFICIENCY_MIN_PARAMS:
                tmin = minimal_network_us(spec, N, rate)
                rec["network_min_us"] = tmin
                rates = round_rates or [rate]
                nets_r = rec.get("round_network_us") or [rec["network_us"]]
                if len(nets_r) != len(rates):
                    nets_r, rates = [rec["network_us"]], [rate]
                # per round: that round's network median against that round's reference rate
                ratios = [n / minimal_network_us(spec, N, r) for n, r in zip(nets_r, rates)]
                rec["network_vs_min_rounds"] = ratios
                rec["network_vs_min"] = float(np.median(ratios))
        records.append(rec)
    return records


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


# ------------------------------------------------------------------------------------------------
# evaluation


def find(records, model: str, method: str, variant: str | None = None, plant: str | None = None) -> dict | None:
    """The record of ``model`` (name or alias) and ``method`` on ``plant`` (default: any); for
    naive the primary variant (casadi-backend where it ran, else mx-codegen) unless ``variant``
    is given."""
    cands = [
        r
        for r in records
        if (r["model"] == model or model in r["aliases"])
        and r["method"] == method
        and (variant is None or r["variant"] == variant)
        and (plant is None or r.get("plant") == plant)
    ]
    ok = [r for r in cands if r["status"] == "ok"]
    pool = ok or cands
    if not pool:
        return None
    order = {"casadi-backend": 0, MX: 1, MX_CASADI: 2}
    return sorted(pool, key=lambda r: order.get(r["variant"], 0))[0]


def target_checks(records, meta) -> list[dict]:
    """The issue's targets: {"target", "measured", "limit", "ok" (None: not measured), "note"}.
    The speed-up and the network efficiency on the double integrator (the paper's Table II
    setting), the step times on the quadrotor (Table III)."""
    out = []
    DI, QUAD = "double_integrator", "quadrotor"

    def add(target, measured, limit, ok, note=""):
        out.append({"target": target, "measured": measured, "limit": limit, "ok": ok, "note": note})

    n = find(records, "5x128", "naive", plant=DI)
    found = {m: find(records, "5x128", m, plant=DI) for m in ("ours-torch", "c-taylor")}
    ours = [r for r in found.values() if r and r["status"] == "ok"]
    label = "5x128 (double integrator): ours (the faster of ours-torch and c-taylor) rate / naive rate"
    if ours and n and n["status"] == "ok":
        best = max(ours, key=lambda r: r["hz"])
        each = "; ".join(f"{r['method']} {r['hz'] / n['hz']:.1f}x ({r['step_us']:.0f} µs)" for r in ours)
        note = f"{each}; naive {n['step_us'] / 1e3:.2f} ms ({n['variant']}); the paper measured 19x (588 / 31 Hz)"
        ratio = best["hz"] / n["hz"]
        rounds = list(zip(n.get("round_step_us") or [], best.get("round_step_us") or []))
        if len(rounds) > 1:
            # every round timed both under the same load: the median of the rounds' ratios
            per = [a / b for a, b in rounds]
            ratio = float(np.median(per))
            note = (
                f"median of the {len(per)} rounds' ratios, {best['method']}: "
                + " / ".join(f"{v:.1f}x" for v in per)
                + f"; medians of all steps: {note}"
            )
        o = found["ours-torch"]
        if o and o["status"] == "ok" and o.get("matmul_fused_us"):
            note += (
                f"; ours-torch: network {o['network_us']:.0f} of {o['step_us']:.0f} µs, its arithmetic as bare "
                f"matrix products {o['matmul_fused_us']:.0f} µs"
            )
            nominal = find(records, "nominal", "nominal", plant=DI)
            if nominal and nominal["status"] == "ok":
                # what the torch path could reach with no cost beyond the bare products and the network-free solver
                floor = o["matmul_fused_us"] + nominal["step_us"]
                note += (
                    f", so at most {n['step_us'] / floor:.0f}x with nothing but those products and the "
                    f"network-free solver ({nominal['step_us']:.1f} µs)"
                )
        printed = find(records, "5x128", "naive", variant=MX_CASADI, plant=DI)
        if printed and printed["status"] == "ok" and printed is not n:
            note += f"; against the naive C as CasADi prints it ({printed['step_us'] / 1e3:.1f} ms): " + ", ".join(
                f"{r['method']} {r['hz'] * printed['step_us'] / 1e6:.0f}x" for r in ours
            )
        add(label, ratio, f">= {TARGETS['speedup_5x128']:.0f}x", ratio >= TARGETS["speedup_5x128"], note)
    else:
        add(label, None, f">= {TARGETS['speedup_5x128']:.0f}x", None, "not measured")
    for model, method, key in (
        ("N-3-32", "ours-torch", "ours_step_N-3-32_us"),
        ("N-5-128", "ours-torch", "ours_step_N-5-128_us"),
        ("N-3-32", "c-taylor", "c-taylor_step_N-3-32_us"),
    ):
        r = find(records, model, method, plant=QUAD)
        label = f"{model} (quadrotor): {method} median full step"
        if r and r["status"] == "ok":
            note = f"network {r['network_us']:.1f}, prepare {r['prepare_us']:.1f}, feedback {r['feedback_us']:.1f} µs"
            if r.get("round_step_us"):
                note += "; round medians " + " / ".join(f"{v:.0f}" for v in r["round_step_us"]) + " µs"
            add(label, r["step_us"], f"<= {TARGETS[key]:.0f} µs", r["step_us"] <= TARGETS[key], note)
        else:
            add(label, None, f"<= {TARGETS[key]:.0f} µs", None, "not measured")
    big = [
        r
        for r in records
        if r["method"] == "ours-torch" and r.get("plant") == DI and r.get("network_vs_min") is not None
    ]
    for r in big:
        add(
            f"{r['model']} (double integrator, {r['params'] / 1e6:.2f} M params): network phase / minimal arithmetic",
            r["network_vs_min"],
            f"<= {TARGETS['network_vs_min']:.0f}x",
            r["network_vs_min"] <= TARGETS["network_vs_min"],
            f"median over the rounds ({' / '.join(f'{v:.2f}' for v in r['network_vs_min_rounds'])}); network "
            f"{r['network_us']:.0f} µs, minimum {r['network_min_us']:.0f} µs at "
            f"{meta['mm_rate_gflops']:.1f} GFLOP/s; "
            f"its arithmetic as bare matrix products: {r['matmul_fused_us']:.0f} µs stacked into one product per "
            f"layer, {r['matmul_separate_us']:.0f} µs as two (values, tangents)",
        )
    if not big:
        add(
            f"models >= {EFFICIENCY_MIN_PARAMS / 1e6:.0f} M params (double integrator): network phase / minimal "
            "arithmetic",
            None,
            f"<= {TARGETS['network_vs_min']:.0f}x",
            None,
            "no such model in this run",
        )
    return out


def largest_at(records, rates=(50.0, 100.0), plant: str = "double_integrator") -> dict:
    """{method: {"50": {"model", "params", "hz"} | None, "100": ...}} among the measured models of
    ``plant`` (the paper's Table II setting by default)."""
    out = {}
    for method in METHODS:
        rs = [
            find(records, r["model"], method, plant=plant)
            for r in records
            if r["method"] == method and r.get("plant") == plant
        ]
        rs = [r for r in {id(r): r for r in rs if r}.values() if r["status"] == "ok"]
        out[method] = {}
        for hz in rates:
            fast = [r for r in rs if r["hz"] >= hz]
            best = max(fast, key=lambda r: r["params"]) if fast else None
            out[method][f"{hz:.0f}"] = (
                None if best is None else {"model": best["model"], "params": best["params"], "hz": best["hz"]}
            )
    return out


# ------------------------------------------------------------------------------------------------
# output


def _n(v: int) -> str:
    """12 345 678 (thin groups of three, no commas: the tables use commas between cells' items)."""
    return f"{int(v):,}".replace(",", " ")


def _fmt_ratio(v: float) -> str:
    return f"{v:.2g}x" if v < 10 else f"{v:.0f}x"


def _fmt_us(v) -> str:
    if v is None:
        return "–"
    if v >= 1e5:
        return f"{v / 1e3:,.0f} ms".replace(",", " ")
    if v >= 1e4:
        return f"{v / 1e3:.1f} ms"
    return f"{v:.1f}" if v < 100 else f"{v:.0f}"


def _fmt_hz(v) -> str:
    if v is None:
        return "–"
    if v >= 100:
        return f"{v:.0f}"
    if v >= 1:
        return f"{v:.1f}"
    return f"{v:.3f}"


def _fmt_time(v) -> str:
    """A step time with its unit, like the paper's Table III (µs below 1 ms, else ms)."""
    if v is None:
        return "–"
    if v < 1e3:
        return f"{v:.0f} µs" if v >= 100 else f"{v:.1f} µs"
    return (
        f"{v / 1e3:.2f} ms" if v < 1e4 else f"{v / 1e3:.1f} ms" if v < 1e5 else f"{v / 1e3:,.0f} ms".replace(",", " ")
    )


def _model_names(records, plant: str) -> list[str]:
    rs = [r for r in records if r.get("plant") == plant and r["model"] != NOMINAL]
    return sorted({r["model"] for r in rs}, key=lambda m: (next(r["params"] for r in rs if r["model"] == m), m))


def _vs_naive(rs: dict) -> str:
    """The cells ours-torch/naive and c-taylor/naive: how many times longer the naive step takes (= the ratio
    of the control rates)."""
    n = rs.get("naive")
    cells = []
    for meth in ("ours-torch", "c-taylor"):
        o = rs.get(meth)
        ok = o and n and o["status"] == n["status"] == "ok"
        cells.append(_fmt_ratio(n["step_us"] / o["step_us"]) if ok else "")
    return " | ".join(cells)


def _table2(records) -> list[str]:
    """The double integrator's rows, in Hz like the paper's Table II."""
    P = "double_integrator"
    L = [
        "| model | params | ours-torch µs | Hz | c-taylor µs | Hz | naive µs | Hz | ours-torch/naive | "
        "c-taylor/naive | paper naive Hz | paper RTN Hz | paper RTN/naive |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]

    def paper(k):
        pn, pr = PAPER_TABLE2_HZ["naive"].get(k), PAPER_TABLE2_HZ["rtn"].get(k)
        ratio = _fmt_ratio(pr / pn) if pn and pr else ""
        return f"{pn or ''} | {pr or ''} | {ratio}"

    nom = find(records, NOMINAL, NOMINAL, plant=P)
    if nom and nom["status"] == "ok":
        L.append(
            f"| no network (nominal solver) | 0 | {_fmt_us(nom['step_us'])} | {_fmt_hz(nom['hz'])} | | | | | | | "
            f"{paper('none')} |"
        )
    for m in _model_names(records, P):
        rs = {meth: find(records, m, meth, plant=P) for meth in METHODS}
        any_r = next(r for r in records if r["model"] == m and r.get("plant") == P)
        cells = []
        for meth in METHODS:
            r = rs[meth]
            if r is None:
                cells += ["", ""]
            elif r["status"] != "ok":
                cells += [r["status"], ""]
            else:
                cells += [_fmt_us(r["step_us"]), _fmt_hz(r["hz"])]
        L.append(
            f"| {' = '.join([m] + any_r['aliases'])} | {_n(any_r['params'])} | "
            + " | ".join(cells)
            + f" | {_vs_naive(rs)} | {paper(m)} |"
        )
    return L


def _table3(records) -> list[str]:
    """The quadrotor's rows, as times per step like the paper's Table III."""
    P = "quadrotor"
    L = [
        "| model | params | ours-torch | c-taylor | naive | ours-torch/naive | c-taylor/naive | paper naive | "
        "paper RTN |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    nom = find(records, NOMINAL, NOMINAL, plant=P)
    if nom and nom["status"] == "ok":
        L.append(
            f"| no network (nominal solver) | 0 | {_fmt_time(nom['step_us'])} | | | | | | "
            f"{PAPER_TABLE3_MS['nominal']} ms |"
        )
    for m in _model_names(records, P):
        rs = {meth: find(records, m, meth, plant=P) for meth in METHODS}
        any_r = next(r for r in records if r["model"] == m and r.get("plant") == P)
        cells = []
        for meth in METHODS:
            r = rs[meth]
            cells.append("" if r is None else r["status"] if r["status"] != "ok" else _fmt_time(r["step_us"]))
        pn, pr = PAPER_TABLE3_MS["naive"].get(m), PAPER_TABLE3_MS["rtn"].get(m)
        L.append(
            f"| {' = '.join([m] + any_r['aliases'])} | {_n(any_r['params'])} | "
            + " | ".join(cells)
            + f" | {_vs_naive(rs)} | {'' if pn is None else f'{pn} ms'} | {'' if pr is None else f'{pr} ms'} |"
        )
    return L


def _phase_rows(records, plant: str) -> list[str]:
    L = [
        "| model | method | variant | steps | network | prepare | feedback | step | p90 step | Hz | loop step "
        "(network) | build s | max \\|Δu\\| | lin err | note |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    rs = [r for r in records if r.get("plant") == plant]
    for r in sorted(
        rs, key=lambda r: (r["params"], METHODS.index(r["method"]) if r["method"] in METHODS else -1, r["variant"])
    ):
        if r["status"] != "ok":
            L.append(f"| {r['model']} | {r['method']} | {r['variant']} | | | | | | | | | | | | {r['reason']} |")
            continue
        du = f"{r['max_du_vs_ours']:.1e}" if r.get("max_du_vs_ours") is not None else ""
        lc = r.get("lin_check")
        le = f"{lc['x_next']:.0e} / {lc['A']:.0e} / {lc['B']:.0e}" if lc else ""
        note = []
        if r.get("failures"):
            note.append(f"{r['failures']} failed steps")
        if r.get("matmul_separate_us") is not None:
            note.append(
                f"bare matrix products {_fmt_us(r['matmul_fused_us'])} stacked, "
                f"{_fmt_us(r['matmul_separate_us'])} as two"
            )
        if r.get("network_vs_min") is not None:
            note.append(f"network / minimum {r['network_vs_min']:.2f}x (minimum {r['network_min_us']:.0f} µs)")
        if r.get("round_step_us") and len(r["round_step_us"]) > 1:
            note.append("round medians " + " / ".join(_fmt_us(v) for v in r["round_step_us"]))
        if r["variant"].startswith(MX):
            note.append(
                f"{r.get('c_mb', 0):.1f} MB of C; prepare/feedback from the nominal solver"
                + ("; stride-1 product" if r.get("stride1") else "; CasADi's product loops, as printed")
            )
        if r["method"] in ("c-taylor",) or r["variant"] == "casadi-backend":
            note.append("network inside prepare")
        loop = (
            f"{_fmt_us(r['loop_step_us'])} ({_fmt_us(r['loop_network_us'])})"
            if r.get("loop_step_us") is not None
            else ""
        )
        bs = "" if r.get("build_s") is None else f"{r['build_s']:.1f}"
        if r.get("build_cached") and r.get("build_s") is None:
            bs = "reused"
        if r.get("build_cpu_s") is not None:
            bs += f" ({r['build_cpu_s']:.0f} CPU)"
        if r.get("build_cached") and r.get("build_s") is not None:
            bs += " (reused)"
        L.append(
            f"| {r['model']} | {r['method']} | {r['variant']} | {r['steps']} | {_fmt_us(r['network_us'])} | "
            f"{_fmt_us(r['prepare_us'])} | {_fmt_us(r['feedback_us'])} | {_fmt_us(r['step_us'])} | "
            f"{_fmt_us(r['step_p90_us'])} | {_fmt_hz(r['hz'])} | {loop} | {bs} | {du} | {le} | "
            f"{'; '.join(note)} |"
        )
    return L


def render_markdown(report: dict, plot_name: str = "scaling.png") -> str:
    meta, records = report["meta"], report["records"]
    plants = [p for p in PLANTS if p in meta.get("plants", {})]
    pm = meta.get("plants", {})
    L = []
    L.append("# Control rate against network size (`nmpcgen bench scaling`)\n")
    kind = (
        "Quick run (`--quick`)" if meta["quick"] else "Run with selected models" if meta.get("custom") else "Full run"
    )
    setup = []
    if "double_integrator" in pm:
        d = pm["double_integrator"]
        setup.append(
            f"the **double integrator** of the paper's Table II (x = [p, v] world, u = commanded acceleration "
            f"in [{d['u_min'][0]:g}, {d['u_max'][0]:g}] m/s², p' = v, v' = u + g(v); residual {d['residual']})"
        )
    if "quadrotor" in pm:
        q = pm["quadrotor"]
        setup.append(
            f"the **quadrotor** of its Table III ({q['nx']} states, {q['nu']} normalised rotor thrusts; "
            f"residual {q['residual']}, v' += R(q) g(R(q)^T v))"
        )
    L.append(
        f"{kind} of {meta['date']}: {meta['cpu']}, "
        f"one core (cpu {meta['pinned_cpu']}, torch threads {meta['torch_threads']}), torch {meta['torch']}, "
        f"casadi {meta['casadi']}, {meta['gcc']}. Nominal models: "
        + " and ".join(setup)
        + f"; both NMPC with N = {meta['N']}, dt = {meta['dt']} s, RK4, the config's default weights. Residual "
        f"MLPs: tanh, untrained, output layer scaled by {meta['output_scale']:g} (non-zero, so that no code "
        f"generator folds the network away). Run time {meta['total_s']:.0f} s (building {meta['build_s']:.0f} s"
        + (
            f"; {meta['builds_cached']} of {meta['builds']} compiled artefacts reused from an earlier run in "
            "the same work folder"
            if meta.get("builds_cached")
            else ""
        )
        + "). "
        "**No GPU was available in this run**: every figure is CPU; the runtime's cuda path "
        "(`nmpcgen.load(..., device='cuda')`) exists but is untested here.\n"
    )
    lb, la = meta.get("loadavg_before_timing"), meta.get("loadavg_after_timing")
    if lb and la:
        L.append(
            f"The machine is shared (2 cores): 1-minute load average {lb[0]:.2f} before and {la[0]:.2f} after "
            "the timings.\n"
        )
    L.append(f"![control rate vs parameters]({plot_name})\n")

    if "double_integrator" in plants:
        L.append("## Table II: double integrator, control rate\n")
        L.append(
            "Median whole step (network + prepare + feedback) in µs and the control rate it allows (1 / step); "
            "`ours-torch/naive` and `c-taylor/naive` are the ratios of the rates. Paper columns: its Table II "
            "(same nominal model, N = 10, RK4, untrained MLPs; i7 laptop CPU, acados with HPIPM).\n"
        )
        L += _table2(records)
        L.append("")
    if "quadrotor" in plants:
        L.append("## Table III: quadrotor, optimisation time per step\n")
        L.append(
            "Median whole step; `ours-torch/naive` and `c-taylor/naive`: how many times longer the naive step "
            "takes. Paper columns: its Table III (the same networks' sizes on the quadrotor, one CPU core; its RTN times include the "
            "network on the CPU as well).\n"
        )
        L += _table3(records)
        L.append("")

    L.append("## Targets\n")
    L.append("| target | measured | limit | result | note |")
    L.append("|---|---:|---|---|---|")
    for t in report["targets"]:
        v = t["measured"]
        meas = "–" if v is None else (f"{v:.2f}x" if "x" in t["limit"] else f"{v:.1f} µs")
        res = "not measured" if t["ok"] is None else ("**met**" if t["ok"] else "**missed**")
        L.append(f"| {t['target']} | {meas} | {t['limit']} | {res} | {t['note']} |")
    L.append("")

    L.append("## Largest model that still runs at 50 Hz and at 100 Hz (double integrator)\n")
    L.append(
        "Among the double-integrator models of this run (largest parameter count whose median step allows "
        "the rate; the paper: RTN still 39 Hz at 20x512).\n"
    )
    L.append("| method | 50 Hz | 100 Hz |")
    L.append("|---|---|---|")
    for meth, d in report["largest"].items():

        def cell(v):
            return "none" if v is None else f"{v['model']} ({_n(v['params'])} params, {_fmt_hz(v['hz'])} Hz)"

        L.append(f"| {meth} | {cell(d['50'])} | {cell(d['100'])} |")
    L.append("")

    L.append("## Per-phase medians\n")
    L.append(
        "µs; `steps`: counted steps (naive mx-codegen: timed calls of the linearisation); `loop step (network)`: "
        "medians of the flight with the plant computed between the steps; `build`: gcc wall seconds (naive "
        "mx-codegen: and CPU seconds; reused builds keep the time of their first compile); `max |Δu|`: "
        "largest difference of the commands from ours-torch's "
        "on the same closed loop; `lin err`: naive mx-codegen's x_next / A / B against a float64 RK4 of the exact "
        "network and its central differences.\n"
    )
    for p in plants:
        L.append(f"### {PLANT_LABEL[p].capitalize()}\n")
        L += _phase_rows(records, p)
        L.append("")

    L.append("## What is timed\n")
    L.append(
        "- **ours-torch** (backend `taylor`): wall time of `prepare()` + `feedback(x0)` through the Python "
        "runtime: the batched torch linearizer (float32, one thread; `network`), the C QP preparation "
        "(`prepare`) and the QP solve (`feedback`)."
    )
    L.append("- **c-taylor**: the same calls; the generated C computes the MLP's Taylor slots inside `prepare`.")
    L.append(
        "- **naive, casadi-backend**: a complete solver whose RK4 stages contain the exact network, printed "
        "as straight-line C; the exact network's linearisation is part of `prepare`."
    )
    L.append(
        "- **naive, mx-codegen** (networks the casadi backend refuses, and for comparison the others): RK4 with "
        "the exact MLP (`to_casadi` on MX symbols) and `ca.jacobian` w.r.t. x and u, mapped serially over the "
        "N nodes, printed by `casadi.CodeGenerator` (its network products are matrix-vector products, one per "
        "layer, RK4 stage and derivative direction), with the loops of CasADi's dense product helper "
        "`casadi_mtimes_dense` interchanged so that the inner loop runs along a column (stride 1; every output "
        "still sums its terms in the same order, so the results are bitwise the same: `outputs_sha256` in the "
        "JSON), compiled with "
        f"`gcc {' '.join(meta['naive_cflags'])}` with a C "
        "harness that calls it back to back at a fixed iterate of the closed loop (`network` column: the median "
        "of the calls' thread CPU time, `CLOCK_THREAD_CPUTIME_ID`, since a call of milliseconds spans scheduler "
        "slices on a shared core; their wall-time median is `network_wall_us` in the JSON). The QP part is "
        "the median prepare and feedback of the nominal solver of the same nominal model on the same closed "
        "loop, measured in this run; `step` = linearisation + nominal step. The nominal prepare re-linearises "
        "the nominal model (a few µs), so this slightly overstates the naive step. A size whose compile needs "
        f"more than {NAIVE_COMPILE_LIMIT_S:.0f} s of CPU time (`ulimit -t`) is reported as not run."
    )
    L.append(
        f"- Closed loop, both nominal models: a {CIRCLE[0]} m circle at {CIRCLE[1]} m height (period "
        f"{CIRCLE[2]:.0f} s; reference = the model's rest state with the circle's position and world velocity, "
        f"and its rest input: zero acceleration, or level attitude and hover thrust) from rest {CIRCLE[3]} m "
        "below its start; plant = the nominal model + the exact network (float64), RK4 over one node step "
        "(the quadrotor's quaternion renormalised), `shift()` after every step. Each solver flies it once with "
        "the plant computed between the steps (`loop step` column), then replays the same steps back to back "
        "from the recorded states (identical commands: the solvers are deterministic) in "
        f"{meta['settings']['rounds']} rounds of {meta['settings']['steps']} counted steps, interleaved across "
        f"all solvers of both models, after {meta['settings']['warmup']} warm-up steps, every round followed by "
        f"its share (1/{meta['settings']['rounds']}) of the naive linearisations' timed calls; the replay's "
        "medians are the reported figures (the 5x128 target: the median of the rounds' ratios)."
    )
    L.append(
        f"- Minimal arithmetic of the network phase: N (1 + min(n_in, n_out)) = {meta['N'] * 4} rows through "
        f"every weight matrix, 2 flops per weight and row, at {meta['mm_rate_gflops']:.1f} GFLOP/s: the best "
        f"single-thread float32 `torch.mm` of a ({MM_ROWS} x {MM_WIDTH}) by ({MM_WIDTH} x {MM_WIDTH}) block, "
        "measured before every replay round (rounds: "
        + " / ".join(f"{v:.1f}" for v in meta["mm_rate_rounds_gflops"])
        + f" GFLOP/s; the median is shown; before and after all timings {meta['mm_rate_before_gflops']:.1f} and "
        f"{meta['mm_rate_after_gflops']:.1f}). The ratio is taken per round, network median against that "
        "round's rate, and its median reported."
    )
    L.append("")
    L.append("## Notes\n")
    L.append(
        "- The paper's columns are for orientation, not a like-for-like comparison: other machine (an i7 "
        "laptop), other QP solver (acados with HPIPM there, nmpcgen's own condensed dual active-set solver "
        "here) and other code generation. Compare the ratios and the trends with network size."
    )
    L.append(
        "- 5x128 (Table II, double integrator) and N-5-128 (Table III, quadrotor) have the same architecture "
        "but different nominal models; they are built and timed separately. The network phase of ours-torch "
        "is the same computation on both (3 -> 3 networks, N = 10), the QP parts differ (6 states and 3 "
        "inputs against 13 and 4)."
    )
    L.append(
        f"- c-taylor is skipped above {_n(C_TAYLOR_MAX_PARAMS)} parameters: it writes every weight into the C "
        "as a literal, so the source and gcc's time on it grow with the network. It computes in the model's "
        "precision (float here): all nodes' value and tangent rows go through each weight matrix as one "
        "register-blocked product (gcc vectorises it; with AVX-512, 10 rows by 2 vectors of accumulators), the activations over "
        "whole rows, tanh as a rational function."
    )
    L.append(
        "- Timing models have a tiny but non-zero output layer, so neither CasADi nor gcc can fold the network "
        "away; the naive linearisation is checked against an independent float64 RK4 (`lin err`)."
    )
    casadi_order = [r for r in records if r["variant"] == MX_CASADI and r["status"] == "ok"]
    if casadi_order:
        cmp = []
        for r in casadi_order:
            f = find(records, r["model"], "naive", MX, plant=r["plant"])
            if f and f["status"] == "ok":
                same = (
                    "bitwise the same outputs"
                    if f.get("outputs_sha256") == r.get("outputs_sha256")
                    else "**different outputs**"
                )
                cmp.append(
                    f"{r['model']} ({PLANT_LABEL[r['plant']]}): {_fmt_time(r['network_us'])} as printed "
                    f"against {_fmt_time(f['network_us'])} with the stride-1 loops, {same}"
                )
        L.append(
            "- Naive loop order: gcc -O3 interchanges the loops of CasADi's `casadi_mtimes_dense` itself in some "
            "generated files and not in others (with gcc 12 here: in the quadrotor's, not in the double "
            "integrator's), so as printed the naive figures would hang on a compiler heuristic; the naive rows "
            "use the interchanged (stride-1) loops, the stronger baseline. The variant "
            "`mx-codegen, CasADi loop order` times the C exactly as CasADi prints it (thread CPU time): "
            + "; ".join(cmp)
            + "."
        )
    L.append(
        "- Naive build: the harness links the CasADi C into one executable. A plain `-fPIC -shared` build of "
        "the same C (the way `casadi.external` loads it) ran several times slower in a spot check, because "
        "CasADi's generated helpers (`casadi_mtimes_dense`, ...) are not `static` and `-fPIC` keeps gcc from "
        "inlining them (semantic interposition; `-fno-semantic-interposition` restores the speed). The figures "
        "here are the fast build's, so the naive baseline is not handicapped."
    )
    probe = meta.get("idle_probe")
    if probe:
        L.append(
            f"- Cache and idle sensitivity: the `loop step` column has the plant's numpy/torch code run between "
            f"the steps, the replay does not; the torch phase is sensitive to such code and to idle gaps. On "
            f"this VM the network phase of {probe['model']} ({PLANT_LABEL.get(probe.get('plant'), '')}) took "
            f"{probe['back_to_back_us']:.0f} µs back to back and {probe['after_sleep_us']:.0f} µs after a "
            f"{probe['sleep_us']:.0f} µs sleep (measured in this run): a controller that idles between its "
            "periods sees figures nearer the loop column."
        )
    L.append(
        "- The machine is shared (2 cores); the timings run on the core that was idlest when they began, and "
        "medians over interleaved rounds damp, but do not remove, interference from other processes. Python's "
        "garbage collector is off while timing (as in `timeit`)."
    )
    L.append("")
    return "\n".join(L)


def write_plot(report: dict, path: Path) -> None:
    """Log-log control rate against parameters per method and nominal model (like the paper's
    Fig. 3): the double integrator solid, the quadrotor dashed, the paper's Table II hollow."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = report["records"]
    fig, ax = plt.subplots(figsize=(10.5, 5.8))
    styles = {"ours-torch": ("C0", "o"), "c-taylor": ("C2", "s"), "naive": ("C3", "^")}
    lines = {"double_integrator": ("-", 1.8), "quadrotor": ("--", 1.0)}
    short = {"double_integrator": "double int.", "quadrotor": "quadrotor"}
    for plant in PLANTS:
        ls, lw = lines[plant]
        for meth in METHODS:
            rs = [
                find(recs, r["model"], meth, plant=plant)
                for r in recs
                if r["method"] == meth and r.get("plant") == plant
            ]
            rs = sorted({id(r): r for r in rs if r and r["status"] == "ok"}.values(), key=lambda r: r["params"])
            if rs:
                c, mk = styles[meth]
                ax.plot(
                    [r["params"] for r in rs],
                    [r["hz"] for r in rs],
                    marker=mk,
                    color=c,
                    ls=ls,
                    lw=lw,
                    ms=6 if plant == "double_integrator" else 4,
                    label=f"{meth}, {short[plant]}",
                )
        nom = find(recs, NOMINAL, NOMINAL, plant=plant)
        if nom and nom["status"] == "ok":
            ax.axhline(
                nom["hz"],
                color="grey",
                ls=":" if plant == "double_integrator" else "-.",
                lw=1,
                label=f"nominal solver, {short[plant]} ({nom['hz']:.0f} Hz)",
            )
    spec = {m.name: m for m in MODELS}
    for key, (c, mk) in (("naive", ("C3", "^")), ("rtn", ("C0", "o"))):
        pts = [(spec[k].params, v) for k, v in PAPER_TABLE2_HZ[key].items() if k in spec]
        if pts:
            ax.scatter(
                *zip(*pts),
                facecolors="none",
                edgecolors=c,
                marker=mk,
                s=70,
                label=f"paper Table II {'naive' if key == 'naive' else 'RTN'} (double integrator)",
            )
    ax.set_xscale("log")
    ax.set_yscale("log")
    x_right = ax.get_xlim()[1]
    for hz in (50, 100):
        ax.axhline(hz, color="k", ls="--", lw=0.8)
        ax.text(x_right / 1.15, hz * 1.06, f"{hz} Hz", fontsize=8, ha="right")
    ax.set_xlabel("network parameters")
    ax.set_ylabel("control rate [Hz] (1 / median step)")
    ax.set_title(
        "NMPC with residual MLPs, N = 10, RK4, one CPU core" + (" (quick run)" if report["meta"]["quick"] else "")
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------
# machine description


def _casadi_version() -> str:
    import casadi

    return casadi.__version__


def _gcc_version() -> str:
    try:
        out = subprocess.run([os.environ.get("CC", "gcc"), "--version"], capture_output=True, text=True).stdout
        return out.splitlines()[0] if out else "gcc ?"
    except (OSError, IndexError):
        return "gcc ?"


def summary_lines(report: dict) -> list[str]:
    """A few lines for the terminal."""
    out = []
    for t in report["targets"]:
        v = t["measured"]
        meas = "-" if v is None else (f"{v:.2f}x" if "x" in t["limit"] else f"{v:.1f} us")
        res = "not measured" if t["ok"] is None else ("met" if t["ok"] else "MISSED")
        out.append(f"{t['target']}: {meas} (limit {t['limit'].replace('µ', 'u')}) {res}")
    return out


def main(args) -> int:
    """``nmpcgen bench scaling [--quick] [--json PATH] [--out DIR]``."""
    report = run(
        quick=bool(getattr(args, "quick", False)),
        out_dir=getattr(args, "out", "benchmarks/results"),
        json_path=getattr(args, "json", None),
    )
    stem = "scaling_quick" if report["meta"]["quick"] else "scaling"
    for line in summary_lines(report):
        print(line)
    out = Path(getattr(args, "out", "benchmarks/results"))
    print(f"wrote {out / (stem + '.md')} in {report['meta']['total_s']:.0f} s")
    return 0
