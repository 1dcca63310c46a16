"""Error hierarchy of nmpcgen.

Every error raised on purpose by nmpcgen derives from :class:`NmpcgenError`.  The CLI maps each
class to its own exit code (see :data:`EXIT_CODES`), so scripts can tell bad input from a failed
build from a solver that could not find a command.
"""

from __future__ import annotations


class NmpcgenError(Exception):
    """Base class of all nmpcgen errors."""

    exit_code = 1


class ConfigError(NmpcgenError):
    """A configuration file or value is invalid.  The message names the field, the value given
    and what is allowed."""

    exit_code = 2


class InputError(ConfigError):
    """An array or argument given to the Python API has the wrong shape, type or values."""


class ModelError(NmpcgenError):
    """A residual model (TorchScript file) is missing, unreadable or does not match the config."""

    exit_code = 3


class ArtefactError(NmpcgenError):
    """A generated solver folder is missing files, or its manifest does not match its content."""

    exit_code = 4


class BuildError(NmpcgenError):
    """Compiling the generated C failed.  Carries the command, the exit code and the compiler's
    output."""

    exit_code = 5

    def __init__(self, message: str, command=None, returncode=None, output: str = ""):
        self.command = list(command) if command is not None else None
        self.returncode = returncode
        self.output = output
        text = message
        if command is not None:
            text += f"\ncommand: {' '.join(str(c) for c in command)}"
        if returncode is not None:
            text += f"\nexit code: {returncode}"
        if output:
            text += f"\ncompiler output:\n{output}"
        super().__init__(text)


class SolverError(NmpcgenError):
    """The solver returned a non-zero status.  ``status`` is the numeric status of the C API and
    ``status_name`` its symbolic name."""

    exit_code = 6

    def __init__(self, message: str, status: int = -1, status_name: str = "UNKNOWN"):
        self.status = int(status)
        self.status_name = status_name
        super().__init__(f"{message} (status {status}: {status_name})")


class ConcurrentUseError(SolverError):
    """A Solver was called from a second thread while another thread was inside one of its calls.
    One Solver serves one thread at a time; load one solver per thread instead."""

    def __init__(self, message: str):
        super().__init__(message, -1, "CONCURRENT_USE")


EXIT_CODES = {
    "ok": 0,
    "internal": 1,
    "config": ConfigError.exit_code,
    "model": ModelError.exit_code,
    "artefact": ArtefactError.exit_code,
    "build": BuildError.exit_code,
    "solver": SolverError.exit_code,
}
