"""A reference given as a table: :class:`TabulatedTrajectory`, read from CSV by
:func:`read_trajectory_csv` (``nmpcgen eval --trajectory FILE.csv``).  The columns, the derivatives and the
heading: docs/lab.md.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from ..config import Airframe
from ..errors import ConfigError
from . import trajectories as tr

__all__ = ["TabulatedTrajectory", "read_trajectory_csv", "COLUMNS", "REQUIRED", "MIN_ROWS"]

REQUIRED = ("t", "x", "y", "z")
COLUMNS = REQUIRED + ("vx", "vy", "vz", "ax", "ay", "az", "yaw")
MIN_ROWS = 6  #: a quintic spline needs six samples


class TabulatedTrajectory(tr.Trajectory):
    """A reference through tabulated samples (see the module docstring for the splines).

    ``t`` (n,) strictly increasing [s]; ``position`` (n, 3) [m]; ``velocity``, ``acceleration``
    (n, 3) or None; ``yaw`` (n,) [rad] or None; ``heading`` the rule without ``yaw``
    (``"zero_rate"`` or ``"yaw0"``).  ``source`` names the table in messages.
    """

    def __init__(
        self,
        t,
        position,
        velocity=None,
        acceleration=None,
        yaw=None,
        *,
        airframe: Airframe | None = None,
        heading: str = "zero_rate",
        source: str = "table",
    ):
        from scipy.interpolate import BPoly, make_interp_spline

        self.source = str(source)
        t = self._column(t, "t", 1)
        if len(t) < MIN_ROWS:
            raise ConfigError(
                f"{self.source}: {len(t)} samples; expected at least {MIN_ROWS} (a quintic spline needs six)"
            )
        dt = np.diff(t)
        if np.any(dt <= 0):
            i = int(np.flatnonzero(dt <= 0)[0])
            raise ConfigError(
                f"{self.source}: column 't': time must increase strictly, but sample {i + 1} has "
                f"t = {float(t[i + 1])!r} after t = {float(t[i])!r}"
            )
        self.t0 = float(t[0])
        t = t - t[0]
        p = self._column(position, "x, y, z", 3, len(t))
        v = None if velocity is None else self._column(velocity, "vx, vy, vz", 3, len(t))
        a = None if acceleration is None else self._column(acceleration, "ax, ay, az", 3, len(t))
        if a is not None and v is None:
            raise ConfigError(f"{self.source}: columns ax, ay, az need the velocity columns vx, vy, vz too")
        self.columns = (
            ["t", "x", "y", "z"]
            + (["vx", "vy", "vz"] if v is not None else [])
            + (["ax", "ay", "az"] if a is not None else [])
            + (["yaw"] if yaw is not None else [])
        )
        self.times, self.positions = t, p
        if v is None:
            spline = make_interp_spline(t, p, k=5)
            self._derivs = [spline] + [spline.derivative(k) for k in range(1, 5)]
        else:
            if a is None:
                a = make_interp_spline(t, v, k=5).derivative()(t)
            axes = [BPoly.from_derivatives(t, np.stack([p[:, i], v[:, i], a[:, i]], axis=1)) for i in range(3)]
            per_k = [[ax] + [ax.derivative(k) for k in range(1, 5)] for ax in axes]
            self._derivs = [
                (lambda tt, fs=tuple(f[k] for f in per_k): np.stack([f(tt) for f in fs], axis=-1)) for k in range(5)
            ]
        self._yaw = None
        if yaw is not None:
            psi = np.unwrap(self._column(yaw, "yaw", 1, len(t)))
            spline = make_interp_spline(t, psi, k=5)
            self._yaw = [spline, spline.derivative(1), spline.derivative(2)]
        super().__init__(float(t[-1]), airframe, "yaw0" if yaw is not None else heading)

    def _column(self, value, name, width, n=None):
        arr = np.asarray(value, dtype=float)
        shape = (n if n is not None else arr.shape[0],) + ((width,) if width > 1 else ())
        if arr.shape != shape:
            raise ConfigError(f"{self.source}: column(s) {name}: expected shape {shape}, got {arr.shape}")
        bad = ~np.isfinite(arr.reshape(len(arr), -1)).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ConfigError(
                f"{self.source}: column(s) {name}: expected finite numbers, got {arr[i].tolist()!r} in sample {i}"
            )
        return arr

    def _flat(self, t: np.ndarray) -> np.ndarray:
        return np.stack([f(t) for f in self._derivs])

    def yaw(self, t) -> np.ndarray:
        """Yaw ψ(t) [rad] (n,) of a table with a ``yaw`` column."""
        if self._yaw is None:
            raise ValueError(f"{self.source}: no yaw column")
        return self._yaw[0](np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self.duration))

    def sample_times(self, t):
        if self._yaw is None:
            return super().sample_times(t)
        t = np.atleast_1d(np.asarray(t, dtype=float))
        inside = (t >= 0.0) & (t <= self.duration)
        tc = np.clip(t, 0.0, self.duration)
        psi = np.stack([f(tc) for f in self._yaw])
        psi[1:, ~inside] = 0.0
        return yaw_reference(self.flat_outputs(t), psi, self.airframe, t)

    def __repr__(self) -> str:
        return (
            f"TabulatedTrajectory({self.source}, {len(self.times)} samples, columns {','.join(self.columns)}, "
            f"duration={self.duration:.4g} s)"
        )


#: the reference of a yaw profile (moved to :mod:`nmpcgen.lab.trajectories`)
yaw_reference = tr.yaw_reference


def csv_rows(path, where: str, error: type[ConfigError] = ConfigError) -> list[list[str]]:
    """The rows of a CSV file (a reference here, a flight log in :mod:`nmpcgen.lab.logs`) but the empty ones and the
    comments (``#``); ``error`` naming ``where`` if the file cannot be read as CSV."""
    try:
        with open(path, newline="") as fh:
            return [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise error(f"{where}: not a readable CSV file ({type(exc).__name__}: {exc})") from None


def read_trajectory_csv(path, airframe: Airframe | None = None, heading: str = "zero_rate") -> TabulatedTrajectory:
    """Read a CSV reference (columns in the module docstring) into a :class:`TabulatedTrajectory`."""
    path = Path(path)
    where = f"trajectory {path}"
    if not path.is_file():
        raise ConfigError(f"{where}: file not found")
    rows = csv_rows(path, where)
    if not rows:
        raise ConfigError(
            f"{where}: empty; expected a header row with columns {', '.join(REQUIRED)} "
            f"(optional: {', '.join(COLUMNS[4:])})"
        )
    header = [h.strip() for h in rows[0]]
    unknown = [h for h in header if h not in COLUMNS]
    if unknown:
        raise ConfigError(
            f"{where}: unknown column(s) {', '.join(map(repr, unknown))}; expected columns "
            f"{', '.join(REQUIRED)} and optionally {', '.join(COLUMNS[4:])}"
        )
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise ConfigError(f"{where}: column(s) {', '.join(dup)} appear more than once")
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise ConfigError(
            f"{where}: missing column(s) {', '.join(missing)}; expected at least "
            f"{', '.join(REQUIRED)} (found {', '.join(header)})"
        )
    for group in (("vx", "vy", "vz"), ("ax", "ay", "az")):
        have = [c for c in group if c in header]
        if have and len(have) < 3:
            raise ConfigError(
                f"{where}: column(s) {', '.join(c for c in group if c not in header)} missing; "
                f"give all of {', '.join(group)} or none"
            )
    data = np.empty((len(rows) - 1, len(header)))
    for i, row in enumerate(rows[1:]):
        if len(row) != len(header):
            raise ConfigError(
                f"{where}: row {i + 2} has {len(row)} fields; expected {len(header)} ({', '.join(header)})"
            )
        for j, cell in enumerate(row):
            try:
                data[i, j] = float(cell)
            except ValueError:
                raise ConfigError(
                    f"{where}: row {i + 2}, column {header[j]!r}: expected a number, got {cell!r}"
                ) from None
            if not math.isfinite(data[i, j]):
                raise ConfigError(f"{where}: row {i + 2}, column {header[j]!r}: expected a finite number, got {cell!r}")
    col = {h: data[:, j] for j, h in enumerate(header)}
    t = col["t"]
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0])
        raise ConfigError(
            f"{where}: column 't': time must increase strictly, but row {i + 3} has t = {float(t[i + 1])!r} "
            f"after t = {float(t[i])!r} in row {i + 2}"
        )

    def stack(names):
        return np.stack([col[n] for n in names], axis=1) if names[0] in col else None

    return TabulatedTrajectory(
        t,
        stack(("x", "y", "z")),
        stack(("vx", "vy", "vz")),
        stack(("ax", "ay", "az")),
        col.get("yaw"),
        airframe=airframe,
        heading=heading,
        source=where,
    )
