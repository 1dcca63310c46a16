"""nmpcgen: compile a trained residual network and a quadrotor config into an embedded
real-time-iteration NMPC solver in C."""

__version__ = "0.1.0"

from .config import Config, load_config  # noqa: E402
from .errors import (
    ArtefactError,
    BuildError,
    ConfigError,
    ModelError,
    NmpcgenError,  # noqa: E402
    SolverError,
)
from .pipeline import build, generate  # noqa: E402
from .solver import Solver, load  # noqa: E402

__all__ = [
    "Config",
    "load_config",
    "build",
    "generate",
    "load",
    "Solver",
    "NmpcgenError",
    "ConfigError",
    "ModelError",
    "BuildError",
    "SolverError",
    "ArtefactError",
]
