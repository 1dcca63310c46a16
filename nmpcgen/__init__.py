"""nmpcgen: compile a trained residual network and a quadrotor config into an embedded
real-time-iteration NMPC solver in C (see docs/design.md).

Importing the package loads neither CasADi nor jinja2: they are imported by the compiler
(:func:`generate`) when it runs, so a runtime-only user of :func:`load` does not pay for them."""

from .version import __version__  # noqa: F401

from . import _moved  # noqa: E402  (old flat import paths of the lab and bench modules)

_moved.install()

from .config import Config, load_config  # noqa: E402
from .errors import (
    ArtefactError,
    BuildError,
    ConcurrentUseError,
    ConfigError,
    InputError,  # noqa: E402
    ModelError,
    NmpcgenError,
    SolverError,
)
from .pipeline import build, generate  # noqa: E402
from .solver import Solver, load  # noqa: E402
from .realtime import realtime  # noqa: E402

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
    "InputError",
    "ConcurrentUseError",
    "realtime",
]
