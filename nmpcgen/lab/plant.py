"""The interface between a controller and the thing it controls: :class:`Plant` (``reset``, ``step``,
``rng``), which every simulator, a user's own simulator or a hardware bridge implements, and the state and
input checks every plant shares.  The conventions: docs/lab.md.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

NX = 13  #: length of the state vector
NU = 4  #: number of rotor inputs

#: Slices of the state vector.
POS = slice(0, 3)
QUAT = slice(3, 7)
VEL = slice(7, 10)
RATE = slice(10, 13)


@runtime_checkable
class Plant(Protocol):
    """A quadrotor, simulated or real, that a controller drives one control period at a time.

    Attributes
    ----------
    rng:
        The plant's random source (:class:`numpy.random.Generator`).  Every random draw a plant
        makes (noise, disturbances) comes from it, so that :meth:`seed` makes runs reproducible.
        A deterministic plant still carries one.
    """

    rng: np.random.Generator

    def seed(self, seed: int | None) -> None:
        """Restart the random source from ``seed`` (``None``: fresh entropy from the OS)."""
        ...

    def reset(self, x0: np.ndarray) -> np.ndarray:
        """Put the plant at state ``x0`` (13,) and return the state it actually starts from
        (for a simulator: a validated copy of ``x0`` with the quaternion normalised; for hardware:
        the measured state)."""
        ...

    def step(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """Apply the input ``u`` (4,) for ``dt`` seconds, starting from state ``x`` (13,), and
        return the state (13,) at the end of the period."""
        ...


def check_state(x, name: str = "x") -> np.ndarray:
    """Return ``x`` as a float array of shape (13,); raise :class:`ValueError` naming ``name`` if
    it has another shape or a non-finite entry, or if its quaternion part is far from unit norm
    (more than 1e-3 off).  The returned copy has its quaternion normalised."""
    arr = finite_array(x, name, NX, "[p(3), q(4, w-x-y-z), v(3), w(3)]")
    norm = float(np.linalg.norm(arr[QUAT]))
    if abs(norm - 1.0) > 1e-3:
        raise ValueError(
            f"{name}: quaternion part x[3:7] = {arr[QUAT].tolist()} has norm {norm:.6g}; "
            f"expected a unit quaternion (norm 1 within 1e-3)"
        )
    arr[QUAT] /= norm
    return arr


def check_input(u, name: str = "u", n: int = NU) -> np.ndarray:
    """Return ``u`` as a float array of shape (n,) (default 4 rotors); raise :class:`ValueError`
    naming ``name`` if it has another shape or a non-finite entry.  The range is not checked here:
    plants saturate their inputs to ``[0, 1]`` as real motors do."""
    return finite_array(u, name, n, "normalised rotor thrusts")


def finite_array(value, name: str, n: int, what: str, batch: bool = False) -> np.ndarray:
    """``value`` as a float array of shape (n,) (a copy), or with ``batch`` of shape (..., n) (no copy where it
    already is one); :class:`ValueError` naming ``name`` and ``what`` for another shape or a non-finite entry.
    Every plant's and the simulator's array check."""
    shape = f"(..., {n})" if batch else f"({n},)"
    try:
        arr = np.asarray(value, dtype=float) if batch else np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(
            f"{name}: expected an array of shape {shape} ({what}), got {type(value).__name__} {value!r}"
        ) from None
    if (arr.ndim == 0 or arr.shape[-1] != n) if batch else arr.shape != (n,):
        raise ValueError(f"{name}: expected shape {shape} ({what}), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        if batch:
            raise ValueError(
                f"{name}: expected finite values, got {arr.size - np.isfinite(arr).sum()} "
                f"non-finite entries, e.g. {float(arr[~np.isfinite(arr)].flat[0])!r}"
            )
        bad = np.flatnonzero(~np.isfinite(arr))
        raise ValueError(
            f"{name}: expected finite values, got {float(arr[bad[0]])!r} at index {bad[0]} of {arr.tolist()}"
        )
    return arr
