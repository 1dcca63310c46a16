"""What ``nmpcgen bench scaling`` measures: the nominal models, the networks, the methods, the targets
and the run's settings.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import numpy as np

from ... import deploy
from ...config import Config

# ------------------------------------------------------------------------------------------------
# what is benchmarked

#: The nominal models, in report order: the paper's Table II (runtime) and Table III (quadrotor).
NOMINAL_MODELS = ("double_integrator", "quadrotor")
PLANT_LABEL = {"double_integrator": "double integrator", "quadrotor": "quadrotor"}
#: Solver name of each plant's configs (the C prefix).
PLANT_NAME = {"double_integrator": "dint", "quadrotor": "quad"}


def plant_config(plant: str) -> Config:
    """The benchmark's config of ``plant``: the model's defaults (N = 10, dt = 0.1 s, RK4, its
    weights and bounds, its default residual: v_world -> a_world or v_body -> a_body)."""
    if plant not in NOMINAL_MODELS:
        raise ValueError(f"unknown plant {plant!r}; expected one of {NOMINAL_MODELS}")
    return Config(name=PLANT_NAME[plant], model=plant)


@dataclass(frozen=True)
class NetworkSpec:
    """A residual MLP ``n_in -> n_out`` with ``layers`` hidden layers of ``width`` units, timed on
    the nominal model ``plant`` (one of :data:`NOMINAL_MODELS`).  ``aliases``: other names of the same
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


NETWORKS = (
    NetworkSpec("2x16", 2, 16),
    NetworkSpec("2x128", 2, 128),
    NetworkSpec("5x16", 5, 16),
    NetworkSpec("5x128", 5, 128),
    NetworkSpec("12x32", 12, 32),
    NetworkSpec("12x128", 12, 128),
    NetworkSpec("20x512", 20, 512),
    NetworkSpec("21x512", 21, 512, "> 5 M parameters"),
    NetworkSpec("N-3-32", 3, 32, "Table III", plant="quadrotor"),
    NetworkSpec("N-4-64", 4, 64, "Table III", plant="quadrotor"),
    NetworkSpec("N-5-128", 5, 128, "Table III", plant="quadrotor"),
)
#: One model of each plant at least; 5x128 for the speed-up target.
QUICK_NETWORKS = ("2x16", "5x128", "N-3-32")
METHODS = ("ours-torch", "c-taylor", "c-exact", "naive")
#: the backends whose network phase is C inside prepare (timed on its own: ``<name>_nmpc_network``)
C_NETWORK = ("c-taylor", "c-exact")
NOMINAL = "nominal"

#: c-taylor prints every weight as a literal into the C (``static const float`` for these float32
#: models): above this size the source (over 3 MB) and gcc's time on it grow with the network,
#: so it is skipped; its run time keeps up with the torch path well beyond (see the table).
C_TAYLOR_MAX_PARAMS = 300_000
#: The naive variants: CasADi MX code with the stride-1 product (primary) and as CasADi prints it.
MX, MX_CASADI = "mx-codegen", "mx-codegen, CasADi loop order"
#: gcc CPU-time limit for one mx-codegen naive linearisation ("not run" beyond it).
NAIVE_COMPILE_LIMIT_S = 150.0
#: Output-layer scale of the timing models: tiny, non-zero (docs/design.md, "The experiments").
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
    "c-exact_network_vs_c-taylor": 4.5,  # c-exact's network phase / c-taylor's (four evaluations against one), at most
    "c-exact_step_vs_c-taylor_N-3-32": 2.0,  # whole step, at most
    "c-exact_step_vs_naive": 0.2,  # whole step / the exact-network naive's, at every size, at most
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

#: The closed loop's circle, gentler than the build-time check flight's: the keywords of
#: :func:`nmpcgen.deploy.circle_reference` (radius m, height m, period s), and how far below its start
#: point the flight begins (m).
CIRCLE = {"radius": 0.5, "height": 1.0, "period": 10.0}
START_DROP = 0.2


def start_state(x_rest) -> np.ndarray:
    """The closed loop's start: at rest (level, for the quadrotor), :data:`START_DROP` below the
    circle's start point (:func:`nmpcgen.deploy.initial_state`)."""
    return deploy.initial_state(x_rest, radius=CIRCLE["radius"], height=CIRCLE["height"], drop=START_DROP)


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
