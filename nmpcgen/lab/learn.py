"""Learning the residual from flight data: collection, labels, datasets and training (MLPs and a sparse-GP
baseline); behind ``nmpcgen collect`` and ``nmpcgen train``.  How each step works and why: docs/lab.md.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util
import json
import math
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn

from .. import __version__
from ..config import Airframe, Config, ResidualConfig, load_config
from ..errors import ConfigError, ModelError
from .plant import NU, NX
from .experiment import solver_state
from ..nets import NormalisationMixin, ResidualMLP
from .sim import CtbrSim, SimplifiedSim, ctbr_dynamics, nominal_dynamics, rotation_matrix
from .trajectories import CtbrReference, Trajectory, parse_heading

__all__ = [
    "DatasetError",
    "Dataset",
    "TargetFlight",
    "feature_names",
    "target_names",
    "features",
    "labels",
    "collect",
    "plant_settings",
    "train_mlp",
    "train_module",
    "load_factory",
    "fit_gp",
    "SparseGPResidual",
    "Normalised",
    "plot_report",
    "save_model",
    "LABEL_SUBSTEPS",
    "DATASET_FORMAT",
    "LABEL_PAIRING",
    "PAIRINGS",
    "midpoint_states",
    "training_features",
    "load_plant",
    "check_plant",
    "plant_name",
    "make_plant",
    "PLANT_KINDS",
    "LAB_MODELS",
    "check_lab_model",
]

#: The nominal models that collect, train, eval and demo fly (the lab's simulators and labels).
LAB_MODELS = ("quadrotor", "quadrotor_ctbr")


def check_lab_model(cfg: Config, what: str) -> None:
    """ConfigError unless the lab (``what``: collect, eval, ...) can fly ``cfg``'s model: the rotor-thrust
    quadrotor, or ``quadrotor_ctbr`` (with its rate state, or without it: the plant then measures the
    rates and the solver takes ``[p, q, v]``, see :func:`nmpcgen.lab.experiment.solver_state`)."""
    if cfg.model not in LAB_MODELS:
        raise ConfigError(
            f"model: {what} flies the lab's multirotor simulators, which take model {' or '.join(LAB_MODELS)}; "
            f"the config {cfg.source or cfg.name!r} has model {cfg.model!r} (fly another vehicle through "
            f"its own plant and nmpcgen.lab.experiment.fly)"
        )


def _nominal(cfg: Config | None, airframe):
    """``(derivative(x, u), clip(u))`` of the nominal model the labels subtract: the rotor-thrust
    quadrotor of ``airframe`` (commands clipped to [0, 1], as the motors do), or ``cfg``'s CTBR
    model (the collective thrust clipped to [0, 1], as the rate loop does; the rate commands as
    given)."""
    if cfg is not None and cfg.model == "quadrotor_ctbr":
        tau, af = cfg.ctbr.rate_time_constant, cfg.airframe

        def clip_ctbr(u):
            u = u.copy()
            u[:, 0] = np.clip(u[:, 0], 0.0, 1.0)
            return u

        return (lambda x, u: ctbr_dynamics(x, u, af, tau)), clip_ctbr
    af = cfg.airframe if cfg is not None else airframe
    return (lambda x, u: nominal_dynamics(x, u, af)), (lambda u: np.clip(u, 0.0, 1.0))


LABEL_SUBSTEPS = 4  #: RK4 substeps of the nominal prediction over one control step
DATASET_FORMAT = 1  #: version of the .npz layout written by :meth:`Dataset.save`
BLOCK_SECONDS = 1.0  #: length of the flight blocks that the validation split draws [s]
PAIRINGS = ("midpoint", "start")  #: which state of a step its label is paired with (see the module docstring)
LABEL_PAIRING = "midpoint"  #: the pairing of new datasets and of relabelling

_AXES = {
    "v_body": "xyz",
    "v_world": "xyz",
    "w": "xyz",
    "q": "wxyz",
    "u": "0123",
    "a_body": "xyz",
    "a_world": "xyz",
    "alpha_body": "xyz",
}


class DatasetError(ConfigError):
    """A dataset file is missing, unreadable, or has a missing, misshapen or non-finite field.
    A kind of bad input: exit code 2 in the CLI."""


# ================================================================================================
# Features and labels


def feature_names(res: ResidualConfig) -> list[str]:
    """Names of the network inputs, e.g. ``['v_body_x', 'v_body_y', 'v_body_z']``."""
    return [f"{b}_{a}" for b in res.inputs for a in _AXES[b]]


def target_names(res: ResidualConfig) -> list[str]:
    """Names of the network outputs, e.g. ``['a_body_x', 'a_body_y', 'a_body_z']``."""
    return [f"{b}_{a}" for b in res.outputs for a in _AXES[b]]


def features(x, u, res: ResidualConfig) -> np.ndarray:
    """The network input ``z = phi(x, u)`` (n, n_in) of states (n, 13) and inputs (n, 4), the
    numpy twin of :func:`nmpcgen.model.features`."""
    x = np.asarray(x, dtype=float).reshape(-1, NX)
    u = np.asarray(u, dtype=float).reshape(-1, NU)
    parts = []
    for name in res.inputs:
        if name == "v_body":
            R = rotation_matrix(x[:, 3:7])
            parts.append(np.einsum("nji,nj->ni", R, x[:, 7:10]))
        elif name == "v_world":
            parts.append(x[:, 7:10])
        elif name == "w":
            parts.append(x[:, 10:13])
        elif name == "q":
            parts.append(x[:, 3:7])
        elif name == "u":
            parts.append(u)
        else:  # pragma: no cover - validated by ResidualConfig
            raise KeyError(name)
    return np.concatenate(parts, axis=1)


def midpoint_states(x, x_next) -> np.ndarray:
    """The mid-step states (n, 13): the mean of ``x`` and ``x_next``, with the quaternion
    renormalised (``x_next``'s sign aligned with ``x``'s first)."""
    x = np.asarray(x, dtype=float).reshape(-1, NX)
    x_next = np.asarray(x_next, dtype=float).reshape(-1, NX)
    q0, q1 = x[:, 3:7], x_next[:, 3:7]
    q1 = np.where(np.sum(q0 * q1, axis=1, keepdims=True) < 0.0, -q1, q1)
    mid = 0.5 * (x + x_next)
    q = 0.5 * (q0 + q1)
    mid[:, 3:7] = q / np.linalg.norm(q, axis=1, keepdims=True)
    return mid


def _check_pairing(pairing: str) -> None:
    if pairing not in PAIRINGS:
        raise ValueError(f"pairing: expected one of {', '.join(PAIRINGS)}, got {pairing!r}")


def training_features(x, u, x_next, res: ResidualConfig, pairing: str = LABEL_PAIRING) -> np.ndarray:
    """The network input paired with each step's label: :func:`features` of the mid-step state
    (``pairing="midpoint"``) or of the step start (``"start"``)."""
    _check_pairing(pairing)
    return features(midpoint_states(x, x_next) if pairing == "midpoint" else x, u, res)


def labels(
    x,
    u,
    x_next,
    dt,
    res: ResidualConfig,
    airframe: Airframe | None = None,
    substeps: int = LABEL_SUBSTEPS,
    pairing: str = LABEL_PAIRING,
    *,
    cfg: Config | None = None,
) -> np.ndarray:
    """Residual labels (n, n_out): ``(x_next - x_pred) / dt`` in each output block's frame, with
    ``x_pred`` the nominal RK4 prediction over ``dt``; body-frame blocks in the frame of the
    mid-step state (``pairing="midpoint"``) or of the step start (``"start"``), see the module
    docstring.  ``dt`` is a number or one per sample.  The nominal model is ``cfg``'s
    (``quadrotor`` or ``quadrotor_ctbr``) when given, else the rotor-thrust quadrotor of ``airframe``."""
    _check_pairing(pairing)
    derivative, clip = _nominal(cfg, airframe)
    x = np.asarray(x, dtype=float).reshape(-1, NX)
    u = clip(np.asarray(u, dtype=float).reshape(-1, NU))
    x_next = np.asarray(x_next, dtype=float).reshape(-1, NX)
    dt = np.broadcast_to(np.asarray(dt, dtype=float), (len(x),))
    if substeps < 1:
        raise ValueError(f"substeps: expected a positive integer, got {substeps!r}")
    pred = x.copy()
    h = (dt / substeps)[:, None]
    for _ in range(substeps):
        pred = _rk4_batch(pred, u, h, derivative)
    r = (x_next - pred) / dt[:, None]
    frame = midpoint_states(x, x_next) if pairing == "midpoint" else x
    parts = []
    for name in res.outputs:
        if name == "a_body":
            R = rotation_matrix(frame[:, 3:7])
            parts.append(np.einsum("nji,nj->ni", R, r[:, 7:10]))
        elif name == "a_world":
            parts.append(r[:, 7:10])
        elif name == "alpha_body":
            parts.append(r[:, 10:13])
        else:  # pragma: no cover - validated by ResidualConfig
            raise KeyError(name)
    return np.concatenate(parts, axis=1)


def _rk4_batch(x, u, h, derivative):
    """One RK4 step of ``derivative(x, u)`` with a per-sample step ``h`` (n, 1);
    :func:`nmpcgen.lab.sim.rk4_step` takes a scalar step, so the stages are written out here."""
    k1 = derivative(x, u)
    k2 = derivative(x + 0.5 * h * k1, u)
    k3 = derivative(x + 0.5 * h * k2, u)
    k4 = derivative(x + h * k3, u)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


# ================================================================================================
# Target flights for collection


def _bspline_matrix(p: int = 5) -> np.ndarray:
    """(p+1, p+1) matrix M of the uniform B-spline of degree p: on a segment with local time
    tau in [0, 1), ``point = sum_n tau^n (M @ P)[n]`` for its p+1 control points P."""
    M = np.zeros((p + 1, p + 1))
    for j in range(p + 1):
        m = p - j  # B_j(tau) = N(tau + p - j), N the cardinal B-spline
        for k in range(m + 1):
            M[:, j] += (
                (-1) ** k * math.comb(p + 1, k) / math.factorial(p) * np.polynomial.polynomial.polypow([m - k, 1.0], p)
            )
    return M


_BSPLINE = _bspline_matrix(5)
# falling factorials n! / (n - k)! for the k-th derivative of tau^n, k = 0..4, n = 0..5
_FALLING = np.array([[math.perm(n, k) for n in range(6)] for k in range(5)], dtype=float)


class TargetFlight(Trajectory):
    """Random targets for data collection: flights through (``targets_per_chunk`` > 1) or to
    (``= 1``) random targets ``min_distance``..``max_distance`` metres apart.

    The flight is a sequence of chunks, each starting and ending at rest.  A chunk draws a cruise
    speed from ``speed_range`` [m/s] and a duration from ``chunk_seconds`` (so that every speed
    gets about the same flight time), and as many targets as fill it (within
    ``targets_per_chunk``): each is ``min_distance``..``max_distance``
    from the previous one, in a direction that turns away from the last one by a random angle
    that shrinks with the speed (so that the turns stay within ``max_acceleration``), kept mostly
    horizontal and pulled back towards ``start`` when the flight strays more than ``radius`` away.
    The path is the uniform quintic B-spline with the targets as control points (velocity to snap
    continuous; the first and last point repeated so that it begins and ends at rest), with one
    segment per target lasting ``3 m / speed``, lengthened in 10 % steps until the chunk's peak
    acceleration is within ``max_acceleration`` [m/s²] and its reference rotor thrusts within
    [-0.1, 1.1] (the spacing of successive targets wanders slowly inside its range, so that the
    speed does not jump from one target to the next).  Rest-to-rest flights between two
    targets 4.5 m apart cannot reach the 12–18 m/s that the paper's fast references ask for
    within the thrust limit; flights through targets can, which is why they are the default for
    :func:`collect`.
    """

    def __init__(
        self,
        duration: float,
        seed: int | None = None,
        *,
        speed_range: Sequence[float] = (1.5, 18.0),
        chunk_seconds: Sequence[float] = (4.0, 10.0),
        targets_per_chunk: Sequence[int] = (1, 60),
        min_distance: float = 1.5,
        max_distance: float = 4.5,
        max_acceleration: float = 30.0,
        start: Sequence[float] = (0.0, 0.0, 1.0),
        radius: float = 30.0,
        airframe: Airframe | None = None,
        heading: str = "zero_rate",
    ):
        duration = float(duration)
        if not duration > 0:
            raise ValueError(f"duration: expected a positive number of seconds, got {duration!r}")
        lo, hi = (float(v) for v in speed_range)
        if not 0 < lo <= hi:
            raise ValueError(f"speed_range: expected 0 < low <= high [m/s], got {tuple(speed_range)!r}")
        n_lo, n_hi = (int(v) for v in targets_per_chunk)
        if not 1 <= n_lo <= n_hi:
            raise ValueError(f"targets_per_chunk: expected 1 <= low <= high, got {tuple(targets_per_chunk)!r}")
        if not 0 < min_distance <= max_distance:
            raise ValueError(
                f"min_distance, max_distance: expected 0 < min <= max, got {min_distance!r}, {max_distance!r}"
            )
        self.seed = seed
        c_lo, c_hi = (float(v) for v in chunk_seconds)
        if not 0 < c_lo <= c_hi:
            raise ValueError(f"chunk_seconds: expected 0 < low <= high [s], got {tuple(chunk_seconds)!r}")
        self.settings = {
            "speed_range": [lo, hi],
            "chunk_seconds": [c_lo, c_hi],
            "targets_per_chunk": [n_lo, n_hi],
            "min_distance": float(min_distance),
            "max_distance": float(max_distance),
            "max_acceleration": float(max_acceleration),
            "start": [float(s) for s in start],
            "radius": float(radius),
            "heading": heading if isinstance(heading, (str, float, int)) else repr(heading),
        }
        rng = np.random.default_rng(seed)
        home = np.asarray(start, dtype=float)
        point = home.copy()
        coeffs, starts, steps = [], [], []
        t = 0.0
        self.targets: list[np.ndarray] = []
        while t < duration:
            speed = rng.uniform(lo, hi)
            h = 0.5 * (min_distance + max_distance) / speed
            # as many targets as fill the chunk's duration (a chunk of n targets spans n + 5 segments)
            n = int(np.clip(round(rng.uniform(c_lo, c_hi) / h) - 5, n_lo, n_hi))
            direction = self._direction(rng, None, point, home, radius, 0.0)
            pts = [point]
            d = rng.uniform(min_distance, max_distance)
            for _ in range(n):
                # the spacing wanders slowly: a jump from 1.5 to 4.5 m at 0.2 s per target would
                # ask for a 75 m/s² change of speed
                d = float(np.clip(d + rng.normal(0.0, 0.1 * (max_distance - min_distance)), min_distance, max_distance))
                turn = min(math.pi, max_acceleration * h * h / max(d, 1e-9))
                direction = self._direction(rng, direction, pts[-1], home, radius, turn)
                pts.append(pts[-1] + d * direction)
            ctrl = np.array([pts[0]] * 5 + pts + [pts[-1]] * 5)  # rest at both ends
            seg = np.einsum("nj,sjk->snk", _BSPLINE, np.stack([ctrl[i : i + 6] for i in range(len(ctrl) - 5)]))
            h = self._feasible_step(seg, h, max_acceleration, airframe)
            coeffs.append(seg)
            starts.append(t + h * np.arange(len(seg)))
            steps.append(np.full(len(seg), h))
            t += h * len(seg)
            self.targets.extend(pts[1:])
            point = pts[-1]
        self._coeffs = np.concatenate(coeffs)  # (S, 6, 3) polynomial coefficients in tau
        self._seg_start = np.concatenate(starts)  # (S,)
        self._seg_h = np.concatenate(steps)  # (S,)
        self.n_chunks = len(coeffs)
        super().__init__(t, airframe, heading)

    @staticmethod
    def _direction(rng, previous, point, home, radius, turn):
        """A unit direction ``turn`` radians (at most, random) away from ``previous``, mostly
        horizontal, bent homewards beyond ``radius``; a fresh random one if ``previous`` is None."""
        if previous is None:
            d = rng.normal(size=3)
            d[2] *= 0.3
        else:
            perp = rng.normal(size=3)
            perp -= perp @ previous * previous
            perp /= np.linalg.norm(perp) + 1e-12
            angle = rng.uniform(0.0, turn)
            d = math.cos(angle) * previous + math.sin(angle) * perp
            d[2] *= 0.5  # damp climbs and dives
            away = point - home
            dist = float(np.linalg.norm(away))
            if dist > radius:  # bend towards home, within the turn limit
                d = d - min(turn, 0.5) * away / dist
        return d / np.linalg.norm(d)

    @staticmethod
    def _derivatives(coeffs: np.ndarray, h, tau: np.ndarray) -> np.ndarray:
        """Position and derivatives 1..4 (5, n, 3) on segments ``coeffs`` (n, 6, 3) of duration
        ``h`` (a number or (n,)) at local times ``tau`` (n,) in [0, 1]."""
        h = np.broadcast_to(np.asarray(h, dtype=float), tau.shape)
        out = np.empty((5, len(tau), 3))
        for k in range(5):
            powers = np.stack(
                [_FALLING[k, n] * (tau ** (n - k) if n >= k else np.zeros_like(tau)) for n in range(6)], axis=-1
            )  # (n, 6)
            out[k] = np.einsum("tn,tnk->tk", powers, coeffs) / (h**k)[:, None]
        return out

    def _feasible_step(self, seg: np.ndarray, h: float, max_acceleration: float, airframe) -> float:
        """The segment duration, lengthened from ``h`` in 10 % steps until the chunk's peak
        acceleration is within ``max_acceleration`` and its reference rotor thrusts (flatness,
        no twist) within [-0.1, 1.1]; a reference far outside leaves the nominal controller
        tumbling instead of collecting data."""
        from .trajectories import flat_reference

        tau = np.tile(np.linspace(0.0, 1.0, 12), len(seg))
        c = np.repeat(seg, 12, axis=0)
        for _ in range(60):
            d = self._derivatives(c, h, tau)
            if np.linalg.norm(d[2], axis=-1).max() <= max_acceleration:
                try:
                    _, u = flat_reference(d, airframe, heading="zero_rate", twist=np.zeros(len(tau)))
                    if u.min() >= -0.1 and u.max() <= 1.1:
                        return h
                except ValueError:  # thrust vanishes somewhere: slow down
                    pass
            h *= 1.1
        return h

    def _flat(self, t):
        i = np.clip(np.searchsorted(self._seg_start, t, side="right") - 1, 0, len(self._seg_h) - 1)
        h = self._seg_h[i]
        tau = np.clip((t - self._seg_start[i]) / h, 0.0, 1.0)
        return self._derivatives(self._coeffs[i], h, tau)

    def __repr__(self) -> str:
        return (
            f"TargetFlight(seed={self.seed!r}, {len(self.targets)} targets in {self.n_chunks} chunks; "
            f"duration={self.duration:.4g} s)"
        )


# ================================================================================================
# Datasets

_ARRAYS = {"x": NX, "u": NU, "x_next": NX}


@dataclass
class Dataset:
    """Flight tuples and their residual labels.

    ``x``, ``x_next`` (n, 13), ``u`` (n, 4), ``dt`` (n,): what was flown.  ``z`` (n, n_in) and ``y``
    (n, n_out): the features and labels for the residual spec named by ``feature_names`` and
    ``target_names``, paired as :attr:`pairing` says (:func:`collect`: the mid-step state).
    ``provenance``: a JSON-serialisable dict (see :func:`collect`).
    ``segment`` (n,): a counter that increases wherever the flight was restarted (sample i and
    i + 1 are consecutive in time when their segments agree).
    """

    x: np.ndarray
    u: np.ndarray
    x_next: np.ndarray
    dt: np.ndarray
    z: np.ndarray
    y: np.ndarray
    feature_names: list
    target_names: list
    provenance: dict = field(default_factory=dict)
    segment: np.ndarray | None = None

    def __post_init__(self):
        if self.segment is None:
            self.segment = np.zeros(len(self.x), dtype=np.int64)
        _validate(self._fields(), "dataset")

    def __len__(self) -> int:
        return len(self.x)

    def _fields(self) -> dict:
        return {
            "x": self.x,
            "u": self.u,
            "x_next": self.x_next,
            "dt": self.dt,
            "z": self.z,
            "y": self.y,
            "segment": self.segment,
            "feature_names": np.asarray(self.feature_names, dtype=str),
            "target_names": np.asarray(self.target_names, dtype=str),
        }

    # -- files ---------------------------------------------------------------------------------
    def save(self, path) -> Path:
        """Write a compressed ``.npz`` (no pickles); returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fields = self._fields()
        fields["provenance"] = np.asarray(json.dumps(self.provenance, sort_keys=True))
        fields["format"] = np.asarray(DATASET_FORMAT)
        with open(path, "wb") as fh:
            np.savez_compressed(fh, **fields)
        return path

    @classmethod
    def load(cls, path) -> "Dataset":
        """Read and validate a dataset file; :class:`DatasetError` names the file and the field."""
        path = Path(path)
        where = f"dataset {path}"
        if not path.is_file():
            raise DatasetError(f"{where}: file not found")
        try:
            with np.load(path, allow_pickle=False) as npz:
                data = {k: npz[k] for k in npz.files}
        except Exception as exc:  # zipfile, pickle refusal, truncated file ...
            raise DatasetError(f"{where}: not a readable .npz dataset ({type(exc).__name__}: {exc})") from None
        missing = [
            k
            for k in ("x", "u", "x_next", "dt", "z", "y", "feature_names", "target_names", "provenance")
            if k not in data
        ]
        if missing:
            raise DatasetError(
                f"{where}: missing field(s) {', '.join(missing)}; found {sorted(data)}. "
                f"Write datasets with nmpcgen collect or Dataset.save"
            )
        if "format" in data and int(data["format"]) > DATASET_FORMAT:
            raise DatasetError(
                f"{where}: field 'format' is {int(data['format'])}; this nmpcgen reads up to {DATASET_FORMAT}"
            )
        _validate(data, where)
        try:
            prov = json.loads(str(data["provenance"]))
        except ValueError as exc:
            raise DatasetError(f"{where}: field 'provenance' is not valid JSON ({exc})") from None
        if not isinstance(prov, dict):
            raise DatasetError(f"{where}: field 'provenance': expected a JSON object, got {type(prov).__name__}")
        seg = data.get("segment")
        return cls(
            x=data["x"].astype(float),
            u=data["u"].astype(float),
            x_next=data["x_next"].astype(float),
            dt=data["dt"].astype(float),
            z=data["z"].astype(float),
            y=data["y"].astype(float),
            feature_names=[str(s) for s in data["feature_names"]],
            target_names=[str(s) for s in data["target_names"]],
            provenance=prov,
            segment=None if seg is None else seg.astype(np.int64),
        )

    def sha256(self) -> str:
        """Digest of the arrays (not the provenance), to name a dataset in training reports."""
        h = hashlib.sha256()
        for k in ("x", "u", "x_next", "dt", "z", "y"):
            h.update(np.ascontiguousarray(getattr(self, k), dtype=np.float64).tobytes())
        return h.hexdigest()

    # -- relabelling and splitting ---------------------------------------------------------------
    @property
    def pairing(self) -> str | None:
        """The label pairing of the stored ``z``, ``y`` (see the module docstring): what the
        provenance records; ``"start"`` for datasets collected before it was recorded; None when
        the provenance has no labelling record at all (e.g. synthetic data, used as given)."""
        lab = self.provenance.get("labels")
        if not isinstance(lab, dict):
            return None
        return lab.get("pairing", "start")

    def for_config(self, cfg: Config, pairing: str = LABEL_PAIRING) -> tuple[np.ndarray, np.ndarray]:
        """``(z, y)`` for ``cfg.residual``: the stored arrays when they were made for the same spec,
        airframe and label pairing (or the provenance records none of them), otherwise recomputed
        from the raw tuples."""
        res = cfg.residual
        lab = self.provenance.get("labels")
        flown = lab.get("model", "quadrotor") if isinstance(lab, dict) else None  # None: not recorded
        if flown is not None and flown != cfg.model:
            raise DatasetError(
                f"dataset: flown with model {flown!r} (its inputs are that model's), but the config "
                f"{cfg.source or cfg.name!r} has model {cfg.model!r}; collect data with this config"
            )
        same_names = self.feature_names == feature_names(res) and self.target_names == target_names(res)
        recorded = self.provenance.get("airframe")  # None: not recorded (e.g. synthetic data)
        same_airframe = recorded is None or recorded == _jsonable(dataclasses.asdict(cfg.airframe))
        same_pairing = self.pairing in (None, pairing)
        if same_names and same_airframe and same_pairing:
            return self.z, self.y
        return (
            training_features(self.x, self.u, self.x_next, res, pairing),
            labels(self.x, self.u, self.x_next, self.dt, res, cfg.airframe, pairing=pairing, cfg=cfg),
        )

    def split(
        self, val_fraction: float = 0.2, seed: int = 0, block: float = BLOCK_SECONDS
    ) -> tuple[np.ndarray, np.ndarray]:
        """Indices (train, validation): whole blocks of ``block`` seconds of flight go to the
        validation set, drawn at random, until it holds ``val_fraction`` of the samples."""
        if not 0.0 < val_fraction < 1.0:
            raise ValueError(f"val_fraction: expected a number in (0, 1), got {val_fraction!r}")
        n = len(self)
        per_block = max(1, int(round(block / float(np.median(self.dt)))))
        blocks = np.arange(n) // per_block
        ids = np.unique(blocks)
        rng = np.random.default_rng(seed)
        n_val = min(max(1, int(round(val_fraction * len(ids)))), len(ids) - 1) if len(ids) > 1 else 0
        if n_val == 0:  # one block only: fall back to a sample-wise split
            perm = rng.permutation(n)
            k = max(1, int(round(val_fraction * n)))
            return np.sort(perm[k:]), np.sort(perm[:k])
        val_ids = rng.choice(ids, size=n_val, replace=False)
        is_val = np.isin(blocks, val_ids)
        return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def concatenate(datasets: Sequence[Dataset], provenance: dict) -> Dataset:
    """One dataset of the samples of ``datasets`` in order (their stored ``z``, ``y``, which must
    have the same names); the segments are renumbered so that no two datasets share one.
    ``provenance`` becomes the result's."""
    if not datasets:
        raise DatasetError("concatenate: no datasets")
    first = datasets[0]
    for d in datasets[1:]:
        if d.feature_names != first.feature_names or d.target_names != first.target_names:
            raise DatasetError(
                f"concatenate: features/targets {d.feature_names}/{d.target_names} differ from "
                f"{first.feature_names}/{first.target_names}"
            )
    segs, offset = [], 0
    for d in datasets:
        seg = d.segment - d.segment.min() + offset
        segs.append(seg)
        offset = int(seg.max()) + 1
    cat = lambda k: np.concatenate([getattr(d, k) for d in datasets])  # noqa: E731
    return Dataset(
        cat("x"),
        cat("u"),
        cat("x_next"),
        cat("dt"),
        cat("z"),
        cat("y"),
        list(first.feature_names),
        list(first.target_names),
        provenance,
        np.concatenate(segs),
    )


def _jsonable(value):
    """``value`` as it reads back from JSON (tuples become lists)."""
    return json.loads(json.dumps(value))


def _validate(data: dict, where: str) -> None:
    """Shapes, dtypes and finiteness of the dataset fields in ``data``."""

    def fail(name, msg):
        raise DatasetError(f"{where}: field '{name}': {msg}")

    for name in ("feature_names", "target_names"):
        arr = np.asarray(data[name])
        if arr.ndim != 1 or arr.size == 0 or arr.dtype.kind not in "US":
            fail(name, f"expected a non-empty 1-D array of strings, got dtype {arr.dtype} shape {arr.shape}")
    n = None
    for name, width in list(_ARRAYS.items()) + [
        ("z", len(data["feature_names"])),
        ("y", len(data["target_names"])),
        ("dt", None),
    ]:
        arr = np.asarray(data[name])
        if arr.dtype.kind not in "fiu":
            fail(name, f"expected numbers, got dtype {arr.dtype}")
        expected = (n if n is not None else arr.shape[0],) + ((width,) if width is not None else ())
        if arr.ndim != len(expected) or arr.shape != expected:
            what = f"(n, {width})" if width is not None else "(n,)"
            fail(name, f"expected shape {what} with n = {expected[0]}, got {arr.shape}")
        if n is None:
            n = arr.shape[0]
            if n == 0:
                fail(name, "no samples")
        bad = ~np.isfinite(arr)
        if bad.any():
            row = int(np.flatnonzero(bad.reshape(len(arr), -1).any(axis=1))[0])
            fail(name, f"{int(bad.sum())} non-finite value(s) (NaN or Inf), first in sample {row}")
    if np.any(np.asarray(data["dt"]) <= 0):
        fail("dt", "expected positive time steps")
    if data.get("segment") is not None:
        seg = np.asarray(data["segment"])
        if seg.shape != (n,) or seg.dtype.kind not in "iu":
            fail("segment", f"expected integers of shape ({n},), got dtype {seg.dtype} shape {seg.shape}")


# ================================================================================================
# Collection


def plant_settings(plant) -> dict:
    """A JSON-serialisable description of ``plant`` for the provenance."""
    out = {
        "name": plant_name(plant),
        "class": f"{type(plant).__module__}.{type(plant).__qualname__}",
        "repr": repr(plant),
    }
    if isinstance(plant, CtbrSim):
        out.update(
            rate_time_constant=plant.rate_time_constant,
            controller_dt=plant.controller_dt,
            with_rates=plant.with_rates,
            rigid_body=plant_settings(plant.sim),
        )
    elif isinstance(plant, SimplifiedSim):
        out.update(
            substep=plant.substep,
            drag=plant.drag,
            force_torque_noise=plant.force_torque_noise,
            motor_noise=plant.motor_noise,
            drag_quadratic=list(plant.drag_quadratic),
            drag_linear=list(plant.drag_linear),
            force_noise_std=plant.force_noise_std,
            torque_noise_std=plant.torque_noise_std,
        )
    else:
        for k, v in sorted(vars(plant).items()):
            if not k.startswith("_") and isinstance(v, (bool, int, float, str)):
                out[k] = v
    return out


def _nominal_solver(cfg: Config, solver_dir):
    """``(solver, temporary folder or None)``: the nominal solver of ``cfg`` built into
    ``solver_dir``, or into a new temporary folder that the caller removes."""
    from ..pipeline import build
    from ..solver import load
    import tempfile

    tmp = None
    if solver_dir is None:
        tmp = Path(tempfile.mkdtemp(prefix="nmpcgen_collect_"))
        solver_dir = tmp / cfg.name
    try:
        return load(build(cfg, None, solver_dir), threads=1), tmp
    except BaseException:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        raise


def collect(
    cfg: Config | str | Path,
    plant=None,
    samples: int = 20000,
    seed: int = 0,
    targets: str = "pass",
    control_dt: float = 0.02,
    solver=None,
    solver_dir=None,
    progress: bool = True,
    max_error: float = 3.0,
    **target_kwargs,
) -> Dataset:
    """Fly the nominal solver of ``cfg`` through a :class:`TargetFlight` in ``plant`` and return
    ``samples`` labelled tuples.

    ``plant``: default ``SimplifiedSim(cfg.airframe, seed=seed)`` (drag and noise on).
    ``targets``: ``"pass"`` flies through several targets per chunk, ``"stop"`` comes to rest at
    every target; both 1.5–4.5 m apart (``target_kwargs`` go to :class:`TargetFlight`).
    ``solver``: a loaded nominal solver to use (default: build one into ``solver_dir`` or a
    temporary folder).  Where the vehicle strays more than ``max_error`` metres from the
    reference (or the plant diverges), the flight restarts at the reference state; the restarts
    are counted in the provenance and mark a new ``segment``.
    """
    cfg = cfg if isinstance(cfg, Config) else load_config(cfg)
    if targets not in ("pass", "stop"):
        raise ConfigError(f"targets: expected 'pass' or 'stop', got {targets!r}")
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
        raise ConfigError(f"samples: expected a positive integer, got {samples!r}")
    check_lab_model(cfg, "collect")
    t_start = time.perf_counter()
    plant = make_plant("simplified", cfg.airframe, seed, cfg=cfg) if plant is None else plant
    plant.seed(seed)
    tmp = None
    if solver is None:
        solver, tmp = _nominal_solver(cfg, solver_dir)
    try:
        return _collect(
            cfg, plant, samples, seed, targets, control_dt, solver, progress, max_error, t_start, target_kwargs
        )
    finally:
        if tmp is not None:  # the temporary solver folder goes with the collection
            del solver
            shutil.rmtree(tmp, ignore_errors=True)


def _collect(
    cfg, plant, samples, seed, targets, control_dt, solver, progress, max_error, t_start, target_kwargs
) -> Dataset:
    ratio = solver.dt / control_dt
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ConfigError(f"control_dt: {control_dt!r} s must divide the solver's node spacing {solver.dt!r} s")
    ratio = int(round(ratio))
    if targets == "stop":
        target_kwargs.setdefault("targets_per_chunk", (1, 1))
    traj = TargetFlight(samples * control_dt + 1.0, seed=seed, airframe=cfg.airframe, **target_kwargs)
    flown = lab_reference(traj, cfg)

    # The reference on the control grid, once: window k is rows k, k + ratio, ..., k + N * ratio.
    n_grid = samples + ratio * solver.N + 1
    X_ref, U_ref = flown.sample_times(control_dt * np.arange(n_grid))
    Y_ref = np.hstack([X_ref[:, : solver.nx], U_ref])  # a 10-state model: its [p, q, v] (solver_state)
    window = ratio * np.arange(solver.N + 1)

    xs = np.empty((samples, NX))
    us = np.empty((samples, NU))
    xn = np.empty((samples, NX))
    seg = np.empty(samples, dtype=np.int64)
    failures = restarts = 0
    segment = 0
    x = plant.reset(X_ref[0])
    solver.reset(solver_state(solver, x))
    raise_before = solver.raise_on_error
    solver.raise_on_error = False
    bar = _progress(samples, "collect", progress)
    try:
        for k in range(samples):
            solver.set_reference(Y_ref[k + window])
            solver.prepare()
            u = solver.feedback(solver_state(solver, x))
            failures += solver.last_status != 0
            try:
                x_next = plant.step(x, u, control_dt)
            except (FloatingPointError, ValueError):
                x_next = None
            xs[k], us[k], seg[k] = x, u, segment
            if x_next is None:  # diverged: restart on the reference, drop the step
                xn[k] = np.nan
            else:
                xn[k] = x_next
            far = x_next is None or np.linalg.norm(x_next[0:3] - X_ref[k + 1, 0:3]) > max_error
            if far:
                restarts += 1
                segment += 1
                x = plant.reset(X_ref[k + 1])
                solver.reset(solver_state(solver, x))
            else:
                x = x_next
            bar.update(1)
    finally:
        bar.close()
        solver.raise_on_error = raise_before
    keep = np.all(np.isfinite(xn), axis=1)
    xs, us, xn, seg = xs[keep], us[keep], xn[keep], seg[keep]
    dts = np.full(len(xs), float(control_dt))
    res = cfg.residual
    prov = {
        "kind": "nmpcgen dataset",
        "nmpcgen_version": __version__,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": command_line(),
        "config": {"name": cfg.name, "source": cfg.source, "sha256": cfg.sha256()},
        "airframe": _jsonable(dataclasses.asdict(cfg.airframe)),
        "plant": plant_settings(plant),
        "seed": int(seed),
        "samples": int(len(xs)),
        "requested_samples": int(samples),
        "control_dt": float(control_dt),
        "controller": {"kind": "nominal RTI solver (no residual)", "N": solver.N, "dt": solver.dt},
        "targets": {
            "kind": targets,
            "class": "nmpcgen.lab.learn.TargetFlight",
            **traj.settings,
            "n_targets": len(traj.targets),
            "n_chunks": traj.n_chunks,
        },
        "labels": {
            "method": "(x_next - RK4_nominal(x, clip(u, 0, 1), dt)) / dt"
            if cfg.model == "quadrotor"
            else "(x_next - RK4_nominal(x, [clip(c, 0, 1), w_cmd], dt)) / dt",
            "model": cfg.model,
            "substeps": LABEL_SUBSTEPS,
            "pairing": LABEL_PAIRING,
            "frame": {"a_body": "R(q_mid)^T, q_mid the mid-step attitude", "a_world": "world", "alpha_body": "body"},
            "features": "phi(x_mid, u), x_mid = mean of x and x_next (quaternion renormalised)",
        },
        "feature_names": feature_names(res),
        "target_names": target_names(res),
        "failures": int(failures),
        "restarts": int(restarts),
        "dropped": int((~keep).sum()),
        "speed_max": float(np.linalg.norm(xs[:, 7:10], axis=1).max()),
        "wall_s": round(time.perf_counter() - t_start, 2),
    }
    return Dataset(
        xs,
        us,
        xn,
        dts,
        training_features(xs, us, xn, res),
        labels(xs, us, xn, dts, res, cfg.airframe, cfg=cfg),
        feature_names(res),
        target_names(res),
        prov,
        seg,
    )


def command_line() -> str | None:
    """``"nmpcgen <args>"`` when running as the nmpcgen command (or ``python -m nmpcgen``), else
    None (e.g. under pytest or from a script)."""
    prog = Path(sys.argv[0]).name if sys.argv else ""
    if prog == "nmpcgen" or (prog == "__main__.py" and "nmpcgen" in sys.argv[0]):
        return " ".join(["nmpcgen", *sys.argv[1:]])
    return None


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="it", disable=not enabled, leave=False, file=sys.stderr, mininterval=0.5)


# ================================================================================================
# Training


def load_factory(spec: str) -> Callable:
    """``"package.module:function"`` or ``"path/to/file.py:function"`` -> the function."""
    if not isinstance(spec, str) or ":" not in spec:
        raise ConfigError(f"factory: expected 'module:function' or 'file.py:function', got {spec!r}")
    mod_name, _, fn_name = spec.rpartition(":")
    try:
        if mod_name.endswith(".py"):
            path = Path(mod_name)
            if not path.is_file():
                raise ConfigError(f"factory {spec!r}: file {path} not found")
            sp = importlib.util.spec_from_file_location(f"nmpcgen_factory_{path.stem}", path)
            module = importlib.util.module_from_spec(sp)
            sp.loader.exec_module(module)
        else:
            module = importlib.import_module(mod_name)
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"factory {spec!r}: cannot import {mod_name!r} ({type(exc).__name__}: {exc})") from None
    fn = getattr(module, fn_name, None)
    if not callable(fn):
        raise ConfigError(f"factory {spec!r}: {mod_name!r} has no callable {fn_name!r}")
    return fn


def _normalisation(z: np.ndarray, y: np.ndarray):
    def stats(a):
        mean, std = a.mean(axis=0), a.std(axis=0)
        return mean, np.where(std > 1e-8 * np.maximum(1.0, np.abs(mean)), std, 1.0)

    return stats(z) + stats(y)


def _as_residual_module(module, n_in: int, n_out: int):
    """A module that maps raw z to raw y and has ``set_normalisation``: a ResidualMLP as is, an
    ``nn.Sequential`` as the body of a ResidualMLP (so the compiler's fast chain linearizer still
    applies), anything else inside :class:`Normalised`."""
    if not isinstance(module, nn.Module):
        raise ModelError(f"factory returned {type(module).__name__}, expected a torch.nn.Module")
    if hasattr(module, "set_normalisation"):
        return module
    if isinstance(module, nn.Sequential):
        wrapper = ResidualMLP(n_in, n_out, 0, 1).to(_dtype_of(module))
        wrapper.net = module
        return wrapper
    return Normalised(module, n_in, n_out).to(_dtype_of(module))


def _dtype_of(module):
    for p in module.parameters():
        return p.dtype
    return torch.float32


class Normalised(NormalisationMixin, nn.Module):
    """``y = y_mean + y_std * body((z - x_mean) / x_std)`` around a user module that has no
    normalisation of its own (see :func:`train_module`)."""

    def __init__(self, body: nn.Module, n_in: int, n_out: int):
        super().__init__()
        self.body = body
        self._init_normalisation(n_in, n_out)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.y_mean + self.y_std * self.body((z - self.x_mean) / self.x_std)


def _dataset_summary(ds: Dataset, path=None) -> dict:
    p = ds.provenance
    return {
        "path": str(path) if path is not None else None,
        "sha256": ds.sha256(),
        "samples": len(ds),
        "plant": p.get("plant", {}).get("repr"),
        "seed": p.get("seed"),
        "config_sha256": p.get("config", {}).get("sha256"),
    }


def _sig(value: float) -> float:
    """``value`` to 7 significant digits (keeps the per-epoch history of the reports small)."""
    return float(f"{value:.7g}")


#: Defaults of :func:`train_module` beyond the paper's recipe (see its docstring).
AVERAGE = 0.999  #: decay per step of the moving average of the weights
CRITERIA = ("geomean", "mean")


def train_module(
    module,
    ds: Dataset,
    cfg: Config,
    *,
    lr: float = 1e-4,
    batch: int = 64,
    max_epochs: int = 1000,
    patience: int = 50,
    val_fraction: float = 0.2,
    seed: int = 0,
    progress: bool = True,
    dataset_path=None,
    name: str = "model",
    min_delta: float = 1e-4,
    average: float | None = AVERAGE,
    criterion: str = "geomean",
    loss_weights=None,
):
    """Train ``module`` (raw z -> raw y, see :func:`_as_residual_module`) on ``ds`` relabelled for
    ``cfg``: Adam(lr), minibatches of ``batch``, MSE on the normalised targets, early stopping when
    the validation ``criterion`` has not improved by ``min_delta`` (relative) for ``patience``
    epochs; the best epoch's weights are kept.

    ``average``: the decay per optimiser step of an exponential moving average of the weights
    (Polyak averaging; None or 0: off).  With it the validation, the best epoch and the returned
    weights are the averaged ones: at the recipe's small fixed learning rate the Adam iterate
    keeps jittering around the minimum (the validation loss of the raw iterate scatters by ~10 %
    from one epoch to the next on the paper's data, which made early stopping pick an arbitrary
    epoch), and the average removes that jitter.

    ``criterion``: what early stopping watches, from the per-output validation MSEs (normalised
    targets): ``"mean"``, their mean (the training loss on the validation set), or
    ``"geomean"``, their geometric mean, so that every output's relative improvement counts the
    same.  On the simulator's data the body-z label carries variance that no velocity feature
    explains (the motor-noise thrust loss depends on the commands), which makes up 95 % of the
    mean; with it, early stopping sees neither the x/y fit improving nor the network starting to
    trade it for memorising z.

    ``loss_weights``: one positive weight per output for its term of the MSE (the loss is
    ``sum_i w_i MSE_i / sum_i w_i``; None: equal weights, the plain MSE).  An output whose label
    carries variance that no feature explains feeds the shared hidden layers gradient noise, and
    Adam's step sizes shrink with it for every output: on the simulator's data, weighting body z
    by 0.1 brings the x/y fit to the true drag about twice as far in the same epochs (see
    :data:`nmpcgen.lab.evaluate.LOSS_WEIGHTS`).  Early stopping still watches the unweighted
    per-output validation MSEs.  Returns ``(module in eval mode, report dict)``."""
    res = cfg.residual
    z, y = ds.for_config(cfg)
    module = _as_residual_module(module, res.n_in, res.n_out)
    dtype = _dtype_of(module)
    if average is not None and not 0.0 <= float(average) < 1.0:
        raise ConfigError(f"average: expected a decay in [0, 1) per step, or None, got {average!r}")
    if criterion not in CRITERIA:
        raise ConfigError(f"criterion: expected one of {', '.join(CRITERIA)}, got {criterion!r}")
    decay = float(average or 0.0)
    weights = _loss_weights(loss_weights, target_names(res))
    train_idx, val_idx = ds.split(val_fraction, seed)
    xm, xs, ym, ys = _normalisation(z[train_idx], y[train_idx])
    module.set_normalisation(xm, xs, ym, ys)
    Z = torch.as_tensor(z, dtype=dtype)
    Y = torch.as_tensor((y - ym) / ys, dtype=dtype)  # losses in normalised target units
    y_mean = torch.as_tensor(ym, dtype=dtype)
    y_std = torch.as_tensor(ys, dtype=dtype)
    tr, va = torch.as_tensor(train_idx), torch.as_tensor(val_idx)
    w_loss = None if weights is None else torch.as_tensor(np.asarray(weights) / np.sum(weights), dtype=dtype)
    params = [p for p in module.parameters() if p.requires_grad]
    shadow = [p.detach().clone() for p in params] if decay > 0 else None

    def swap() -> None:
        """Exchange the live weights with the averaged ones (no-op without averaging)."""
        if shadow is not None:
            with torch.no_grad():
                for p, q in zip(params, shadow):
                    tmp = p.detach().clone()
                    p.copy_(q)
                    q.copy_(tmp)

    def loss_on(idx) -> tuple[float, list]:
        """Validation loss and its per-output parts (normalised MSE)."""
        with torch.no_grad():
            per = torch.mean(((module(Z[idx]) - y_mean) / y_std - Y[idx]) ** 2, dim=0)
            return float(per.mean()), [float(v) for v in per]

    t0 = time.perf_counter()
    history = []
    steps = 0
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        opt = torch.optim.Adam(module.parameters(), lr=lr)
        best, best_epoch, best_state, stale = math.inf, 0, None, 0
        from tqdm import tqdm

        bar = tqdm(
            range(1, max_epochs + 1),
            desc=f"train {name}",
            unit="epoch",
            disable=not progress,
            leave=False,
            file=sys.stderr,
        )
        stopped = "max_epochs"
        for epoch in bar:
            module.train()
            perm = tr[torch.randperm(len(tr), generator=gen)]
            total = 0.0
            for start in range(0, len(perm), batch):
                idx = perm[start : start + batch]
                opt.zero_grad(set_to_none=True)
                sq = ((module(Z[idx]) - y_mean) / y_std - Y[idx]) ** 2
                loss = torch.mean(sq) if weights is None else torch.mean(sq, 0).mul(w_loss).sum()
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(idx)
                if shadow is not None:
                    steps += 1
                    d = min(decay, (1.0 + steps) / (10.0 + steps))  # short warm-up of the average
                    with torch.no_grad():
                        torch._foreach_lerp_(shadow, [p.detach() for p in params], 1.0 - d)
            module.eval()
            swap()  # validate (and keep) the averaged weights
            train_loss, (val_loss, val_parts) = total / len(perm), loss_on(va)
            score = val_loss if criterion == "mean" else math.exp(np.mean(np.log(np.maximum(val_parts, 1e-300))))
            history.append(
                {
                    "epoch": epoch,
                    "train": _sig(train_loss),
                    "val": _sig(val_loss),
                    "val_outputs": [_sig(v) for v in val_parts],
                    "criterion": _sig(score),
                }
            )
            if score < best * (1.0 - min_delta):
                best, best_epoch, stale = score, epoch, 0
                best_state = {k: v.detach().clone() for k, v in module.state_dict().items()}
            else:
                stale += 1
            swap()
            bar.set_postfix(train=f"{train_loss:.4f}", val=f"{val_loss:.4g}", best=best_epoch)
            if stale >= patience:
                stopped = "early"
                break
        bar.close()
    module.load_state_dict(best_state)
    module.eval()
    with torch.no_grad():
        pred = module(Z[va]).double().numpy()
    rmse = np.sqrt(np.mean((pred - y[val_idx]) ** 2, axis=0))
    report = {
        "name": name,
        "kind": "module",
        "n_params": int(sum(p.numel() for p in module.parameters())),
        "inputs": feature_names(res),
        "outputs": target_names(res),
        "optimizer": {"name": "adam", "lr": lr, "batch": batch},
        "loss": "MSE of normalised targets" if weights is None else "weighted MSE of normalised targets",
        "loss_weights": None if weights is None else list(weights),
        "max_epochs": max_epochs,
        "patience": patience,
        "min_delta": min_delta,
        "seed": seed,
        "average": decay or None,
        "criterion": criterion,
        "dtype": str(dtype).replace("torch.", ""),
        "label_pairing": LABEL_PAIRING if ds.pairing is not None else None,
        "split": {
            "val_fraction": val_fraction,
            "block_s": BLOCK_SECONDS,
            "train": int(len(train_idx)),
            "val": int(len(val_idx)),
        },
        "normalisation": {"x_mean": xm.tolist(), "x_std": xs.tolist(), "y_mean": ym.tolist(), "y_std": ys.tolist()},
        "epochs": history,
        "best_epoch": best_epoch,
        "best_val": history[best_epoch - 1]["val"],
        "best_criterion": best,
        "stopped": stopped,
        "val_rmse": dict(zip(target_names(res), rmse.tolist())),
        "val_rmse_nominal": dict(zip(target_names(res), np.sqrt(np.mean(y[val_idx] ** 2, axis=0)).tolist())),
        "dataset": _dataset_summary(ds, dataset_path),
        "config_sha256": cfg.sha256(),
        "nmpcgen_version": __version__,
        "seconds": round(time.perf_counter() - t0, 2),
    }
    return module, report


def _loss_weights(weights, names: list[str]) -> list[float] | None:
    """``weights`` checked against the outputs ``names``: None, or one finite positive number each."""
    if weights is None:
        return None
    try:
        w = [float(v) for v in weights]
    except (TypeError, ValueError):
        raise ConfigError(
            f"loss_weights: expected {len(names)} numbers (one per output: {', '.join(names)}), got {weights!r}"
        ) from None
    if len(w) != len(names):
        raise ConfigError(
            f"loss_weights: expected {len(names)} weights (one per output: {', '.join(names)}), "
            f"got {len(w)}: {weights!r}"
        )
    for name, v in zip(names, w):
        if not math.isfinite(v) or v <= 0:
            raise ConfigError(f"loss_weights: the weight of {name} must be a finite number > 0, got {v!r}")
    return w


def train_mlp(
    ds: Dataset,
    cfg: Config,
    layers: int = 3,
    width: int = 32,
    activation: str = "tanh",
    seed: int = 0,
    dtype: str = "float32",
    **kwargs,
):
    """An N-``layers``-``width`` MLP (:class:`nmpcgen.nets.ResidualMLP`, ``dtype`` float32 or
    float64) trained with :func:`train_module`; returns ``(model, report)``."""
    dtypes = {"float32": torch.float32, "float64": torch.float64}
    if dtype not in dtypes:
        raise ConfigError(f"dtype: expected float32 or float64, got {dtype!r}")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = ResidualMLP(cfg.residual.n_in, cfg.residual.n_out, layers, width, activation).to(dtypes[dtype])
    kwargs.setdefault("name", f"N-{layers}-{width}")
    model, report = train_module(model, ds, cfg, seed=seed, **kwargs)
    report.update(kind="mlp", layers=layers, width=width, activation=activation)
    return model, report


def plot_report(report: dict, path) -> Path:
    """Training and validation loss per epoch (an MLP) or the bound per iteration (a GP) as a PNG."""
    from ..bench.reporting import save_figure

    return save_figure(report_figure(report), path, dpi=100)


def report_figure(report: dict):
    """The figure of :func:`plot_report`; its y axis always labels several ticks (linear below a
    decade of range, log with 1-2-5 ticks above)."""
    from ..bench.reporting import pyplot

    plt = pyplot()

    fig, ax = plt.subplots(figsize=(6, 4))
    ep = report.get("epochs", [])
    if ep:
        e = [r["epoch"] for r in ep]
        ax.semilogy(e, [r["train"] for r in ep], label="train")
        ax.semilogy(e, [r["val"] for r in ep], label="validation")
        ax.axvline(report["best_epoch"], color="k", ls=":", lw=1, label=f"best ({report['best_epoch']})")
        ax.set_xlabel("epoch")
    else:  # GP: optimiser iterations of the negative bound, as the excess over each axis's best value
        it = report.get("iterations", [])
        for axis, hist in it.items() if isinstance(it, dict) else []:
            h = np.asarray(hist, dtype=float)
            if h.size:
                excess = h - h.min()
                floor = max(1e-6 * (np.abs(h).max() or 1.0), 1e-12)
                ax.semilogy(np.maximum(excess, floor), label=f"{axis} (best {h.min():.4g})")
        ax.set_xlabel("iteration")
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    lo, hi = ax.get_ylim()
    decades = np.log10(hi / lo) if lo > 0 and hi > lo else 1.0
    if decades < 1.0:  # less than a decade: a log axis would label one or two ticks
        ax.set_yscale("linear")
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 4))
    else:  # several labelled ticks per decade where there are few decades
        subs = (1.0, 2.0, 5.0) if decades < 4 else (1.0,)
        ax.yaxis.set_major_locator(LogLocator(base=10, subs=subs, numticks=15))
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_formatter(NullFormatter())
    ax.grid(True, which="major", alpha=0.3)
    ax.set_ylabel("loss (normalised MSE)" if ep else "negative ELBO per sample, above its best")
    ax.set_title(report.get("name", ""))
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


# ================================================================================================
# Sparse GP baseline


class SparseGPResidual(nn.Module):
    """Posterior mean of one sparse GP per output: ``y_i = y_mean_i + y_std_i * sum_m alpha_im
    exp(-1/2 |(x - Z_im) * inv_ls_i|^2)`` with ``x = (z - x_mean) / x_std``.  An inverse length
    scale of 0 switches an input off (per-axis GPs).  Float64, TorchScript-scriptable and
    differentiable, so the compiler linearises it with autograd."""

    def __init__(self, n_in: int, n_out: int, m: int):
        super().__init__()
        self.n_in, self.n_out = n_in, n_out
        f64 = torch.float64
        self.register_buffer("x_mean", torch.zeros(n_in, dtype=f64))
        self.register_buffer("x_std", torch.ones(n_in, dtype=f64))
        self.register_buffer("y_mean", torch.zeros(n_out, dtype=f64))
        self.register_buffer("y_std", torch.ones(n_out, dtype=f64))
        self.register_buffer("inducing", torch.zeros(n_out, m, n_in, dtype=f64))
        self.register_buffer("inv_ls", torch.ones(n_out, n_in, dtype=f64))
        self.register_buffer("alpha", torch.zeros(n_out, m, dtype=f64))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = (z - self.x_mean) / self.x_std  # (B, n_in)
        d = (x.unsqueeze(1).unsqueeze(2) - self.inducing.unsqueeze(0)) * self.inv_ls.unsqueeze(1)
        k = torch.exp(-0.5 * (d * d).sum(-1))  # (B, n_out, m)
        return self.y_mean + self.y_std * (k * self.alpha.unsqueeze(0)).sum(-1)


def _kmeans(x: np.ndarray, k: int, seed: int, iters: int = 50) -> np.ndarray:
    """Lloyd's k-means with k-means++ seeding (centres (k, d))."""
    rng = np.random.default_rng(seed)
    centres = [x[rng.integers(len(x))]]
    for _ in range(1, k):
        d2 = np.min(((x[:, None, :] - np.array(centres)[None]) ** 2).sum(-1), axis=1)
        centres.append(x[rng.choice(len(x), p=d2 / d2.sum())] if d2.sum() > 0 else x[rng.integers(len(x))])
    c = np.array(centres)
    for _ in range(iters):
        lab = np.argmin(((x[:, None, :] - c[None]) ** 2).sum(-1), axis=1)
        new = np.array([x[lab == j].mean(axis=0) if np.any(lab == j) else c[j] for j in range(k)])
        if np.allclose(new, c):
            break
        c = new
    return c


def _sgpr_fit(x: np.ndarray, y: np.ndarray, m: int, seed: int, iters: int, fit_points: int):
    """One SGPR on normalised data x (n, d), y (n,): maximise Titsias' collapsed bound over the
    log length scales, log signal and noise variances and the inducing points (init k-means).
    Returns (inducing (m, d), inv_ls (d,), alpha (m,), history of -bound / n, hyperparameters)."""
    rng = np.random.default_rng(seed)
    if len(x) > fit_points:
        sel = rng.choice(len(x), size=fit_points, replace=False)
        x, y = x[sel], y[sel]
    X = torch.as_tensor(x, dtype=torch.float64)
    Yt = torch.as_tensor(y, dtype=torch.float64)
    n, d = X.shape
    Zi = torch.tensor(_kmeans(x, m, seed), dtype=torch.float64, requires_grad=True)
    log_ls = torch.zeros(d, dtype=torch.float64, requires_grad=True)
    log_sf2 = torch.zeros((), dtype=torch.float64, requires_grad=True)
    log_sn2 = torch.tensor(math.log(0.05), dtype=torch.float64, requires_grad=True)
    eye = torch.eye(m, dtype=torch.float64)

    def kern(a, b, ls, sf2):
        da = (a.unsqueeze(1) - b.unsqueeze(0)) / ls
        return sf2 * torch.exp(-0.5 * (da * da).sum(-1))

    def parts():
        ls, sf2, sn2 = log_ls.exp(), log_sf2.exp(), log_sn2.exp() + 1e-6
        Kuu = kern(Zi, Zi, ls, sf2) + 1e-6 * sf2 * eye
        Kuf = kern(Zi, X, ls, sf2)
        Lu = torch.linalg.cholesky(Kuu)
        A = torch.linalg.solve_triangular(Lu, Kuf, upper=False) / sn2.sqrt()
        B = eye + A @ A.T
        Lb = torch.linalg.cholesky(B)
        c = torch.linalg.solve_triangular(Lb, (A @ Yt).unsqueeze(1), upper=False).squeeze(1) / sn2.sqrt()
        return sf2, sn2, Lu, A, Lb, c

    def neg_bound():
        sf2, sn2, Lu, A, Lb, c = parts()
        bound = (
            -0.5 * n * math.log(2 * math.pi)
            - torch.log(torch.diagonal(Lb)).sum()
            - 0.5 * n * torch.log(sn2)
            - 0.5 * (Yt @ Yt) / sn2
            + 0.5 * (c @ c)
            - 0.5 * (n * sf2 / sn2 - (A * A).sum())
        )
        return -bound / n

    opt = torch.optim.Adam([Zi, log_ls, log_sf2, log_sn2], lr=0.03)
    history = []
    for _ in range(iters):
        opt.zero_grad()
        loss = neg_bound()
        loss.backward()
        opt.step()
        history.append(float(loss.detach()))
    with torch.no_grad():
        sf2, sn2, Lu, A, Lb, c = parts()
        v = torch.linalg.solve_triangular(Lb.T, c.unsqueeze(1), upper=True)
        alpha = torch.linalg.solve_triangular(Lu.T, v, upper=True).squeeze(1) * sf2
    return (
        Zi.detach().numpy(),
        (1.0 / log_ls.exp()).detach().numpy(),
        alpha.numpy(),
        history,
        {"lengthscales": log_ls.exp().tolist(), "signal_var": float(sf2), "noise_var": float(sn2)},
    )


def fit_gp(
    ds: Dataset,
    cfg: Config,
    inducing: int = 20,
    inputs: str = "axis",
    seed: int = 0,
    iters: int = 300,
    fit_points: int = 8000,
    val_fraction: float = 0.2,
    progress: bool = True,
    dataset_path=None,
):
    """The GP-``inducing`` baseline: one sparse GP per output axis, RBF kernel.  ``inputs="axis"``:
    GP i sees only feature i (the literature's per-velocity-axis GPs; needs n_in == n_out);
    ``"all"``: every GP sees all features (ARD length scales).  Hyperparameters and inducing
    points maximise Titsias' collapsed variational bound on up to ``fit_points`` training
    samples.  Returns ``(SparseGPResidual, report)``."""
    from tqdm import tqdm

    res = cfg.residual
    z, y = ds.for_config(cfg)
    n_in, n_out = res.n_in, res.n_out
    if inputs not in ("axis", "all"):
        raise ConfigError(f"gp inputs: expected 'axis' or 'all', got {inputs!r}")
    if inputs == "axis" and n_in != n_out:
        raise ConfigError(
            f"gp inputs 'axis' pairs feature i with output i and needs n_in == n_out; the config's "
            f"residual has n_in={n_in}, n_out={n_out}; use inputs='all'"
        )
    if isinstance(inducing, bool) or not isinstance(inducing, int) or inducing < 1:
        raise ConfigError(f"gp: expected a positive number of inducing points, got {inducing!r}")
    t0 = time.perf_counter()
    train_idx, val_idx = ds.split(val_fraction, seed)
    xm, xs, ym, ys = _normalisation(z[train_idx], y[train_idx])
    xn, yn = (z - xm) / xs, (y - ym) / ys
    model = SparseGPResidual(n_in, n_out, inducing)
    Zall = np.zeros((n_out, inducing, n_in))
    inv = np.zeros((n_out, n_in))
    alpha = np.zeros((n_out, inducing))
    hist, hyper = {}, {}
    names = target_names(res)
    for i in tqdm(range(n_out), desc="fit GP", unit="axis", disable=not progress, leave=False, file=sys.stderr):
        cols = [i] if inputs == "axis" else list(range(n_in))
        Zi, inv_i, a_i, h, hp = _sgpr_fit(
            xn[train_idx][:, cols], yn[train_idx, i], inducing, seed + i, iters, fit_points
        )
        Zall[i][:, cols] = Zi
        inv[i, cols] = inv_i
        alpha[i] = a_i
        hist[names[i]] = h
        hyper[names[i]] = hp
    with torch.no_grad():
        for name, v in (
            ("x_mean", xm),
            ("x_std", xs),
            ("y_mean", ym),
            ("y_std", ys),
            ("inducing", Zall),
            ("inv_ls", inv),
            ("alpha", alpha),
        ):
            getattr(model, name).copy_(torch.as_tensor(v, dtype=torch.float64))
        pred = model(torch.as_tensor(z[val_idx], dtype=torch.float64)).numpy()
    model.eval()
    val = float(np.mean(((pred - y[val_idx]) / ys) ** 2))
    rmse = np.sqrt(np.mean((pred - y[val_idx]) ** 2, axis=0))
    report = {
        "name": f"GP-{inducing}",
        "kind": "sparse_gp",
        "inducing": inducing,
        "inputs": inputs,
        "features": feature_names(res),
        "outputs": names,
        "kernel": "RBF (squared exponential)",
        "objective": "Titsias collapsed variational bound (SGPR), Adam lr 0.03",
        "iters": iters,
        "fit_points": min(fit_points, len(train_idx)),
        "seed": seed,
        "label_pairing": LABEL_PAIRING if ds.pairing is not None else None,
        "split": {
            "val_fraction": val_fraction,
            "block_s": BLOCK_SECONDS,
            "train": int(len(train_idx)),
            "val": int(len(val_idx)),
        },
        "hyperparameters": hyper,
        "iterations": hist,
        "best_val": val,
        "val_rmse": dict(zip(names, rmse.tolist())),
        "val_rmse_nominal": dict(zip(names, np.sqrt(np.mean(y[val_idx] ** 2, axis=0)).tolist())),
        "dataset": _dataset_summary(ds, dataset_path),
        "config_sha256": cfg.sha256(),
        "nmpcgen_version": __version__,
        "seconds": round(time.perf_counter() - t0, 2),
    }
    return model, report


# ================================================================================================
# CLI entry points (``nmpcgen collect``, ``nmpcgen train``; parsers in :mod:`nmpcgen.cli`)

PLANT_KINDS = ("simplified", "drag", "perfect")


def make_plant(kind: str, airframe: Airframe, seed: int, cfg: Config | None = None):
    """``"simplified"``: drag and noise (the paper's simulator); ``"drag"``: drag only, no noise;
    ``"perfect"``: neither.  For a ``cfg`` of model ``quadrotor_ctbr`` the same rigid body behind
    a body-rate loop (:class:`~nmpcgen.lab.sim.CtbrSim`, the config's rate time constant)."""
    if kind not in PLANT_KINDS:
        raise ConfigError(f"plant: expected one of {', '.join(PLANT_KINDS)}, got {kind!r}")
    noise = {} if kind == "simplified" else dict(force_torque_noise=False, motor_noise=False)
    if kind == "perfect":
        noise["drag"] = False
    if cfg is not None and cfg.model == "quadrotor_ctbr":
        check_lab_model(cfg, "the CTBR plant")
        return CtbrSim(airframe, cfg.ctbr.rate_time_constant, seed=seed, **noise)
    return SimplifiedSim(airframe, seed=seed, **noise)


def lab_reference(traj, cfg: Config):
    """The reference that ``cfg``'s solver flies along ``traj``: the trajectory itself for the
    rotor-thrust quadrotor, its collective-thrust + body-rate form (:class:`CtbrReference`) for
    model ``quadrotor_ctbr``."""
    if cfg.model == "quadrotor_ctbr":
        return CtbrReference(traj, rate_time_constant=cfg.ctbr.rate_time_constant)
    return traj


def plant_name(plant) -> str:
    """The plant's own name for metadata: its ``name`` attribute when that is a non-empty
    string, else its class name."""
    name = getattr(plant, "name", None)
    return name if isinstance(name, str) and name else type(plant).__name__


#: What :func:`check_plant` asks of a plant (see :class:`nmpcgen.lab.plant.Plant`).
PLANT_METHODS = ("seed", "reset", "step")


def check_plant(plant, where: str):
    """``plant`` if it implements the plant protocol (callable ``seed``, ``reset``, ``step`` and
    an ``rng`` attribute); else :class:`ConfigError` naming ``where`` and what is missing."""
    missing = [m for m in PLANT_METHODS if not callable(getattr(plant, m, None))]
    if not hasattr(plant, "rng"):
        missing.append("rng (attribute)")
    if missing:
        raise ConfigError(
            f"{where}: returned {type(plant).__name__} {plant!r:.80}, which is not a plant: it lacks "
            f"{', '.join(missing)}; expected an object with seed(seed), reset(x0) -> x, "
            f"step(x, u, dt) -> x and an rng attribute (see nmpcgen.lab.plant.Plant)"
        )
    return plant


def load_plant(spec: str, cfg: Config, seed: int | None):
    """The plant named by ``spec``: one of :data:`PLANT_KINDS` (the built-in simulator's variants,
    :func:`make_plant`), or a factory ``path/to/file.py:FACTORY`` / ``package.module:FACTORY``
    called as ``FACTORY(cfg, seed)`` that returns an object implementing the plant protocol.
    Bad specs, a factory that fails and a result that is no plant raise :class:`ConfigError`
    (exit code 2) naming the spec."""
    if spec in PLANT_KINDS:
        return make_plant(spec, cfg.airframe, seed, cfg=cfg)
    if not isinstance(spec, str) or ":" not in spec:
        raise ConfigError(
            f"plant: expected one of {', '.join(PLANT_KINDS)} or a factory 'file.py:FACTORY' / "
            f"'package.module:FACTORY', got {spec!r}"
        )
    try:
        factory = load_factory(spec)
    except ConfigError as exc:
        raise ConfigError(f"plant {exc}") from None
    try:
        plant = factory(cfg, seed)
    except Exception as exc:
        raise ConfigError(
            f"plant factory {spec!r}: calling it with (config, seed={seed!r}) raised {type(exc).__name__}: {exc}"
        ) from None
    return check_plant(plant, f"plant factory {spec!r}")


def _cli_config(path) -> Config:
    from ..resources import config_file

    return load_config(path if path else config_file())


def part_seed(seed: int, k: int) -> int:
    """The seed of part ``k`` of a collection with seed ``seed`` (part 0: ``seed`` itself, so that a
    collection of one part is exactly :func:`collect`'s)."""
    return int(seed) if k == 0 else int(np.random.SeedSequence([int(seed), int(k)]).generate_state(1)[0])


def _part_plan(samples: int, every: int) -> list[int]:
    n = -(-samples // every)
    return [min(every, samples - k * every) for k in range(n)]


def _collect_part(
    cfg: Config,
    spec: str,
    samples: int,
    seed: int,
    targets: str,
    progress: bool,
    path: Path,
    solver_dir,
    heading: str = "zero_rate",
) -> Path:
    """One part of :func:`collect_parts`, written to ``path`` (atomically: a temporary file renamed),
    flown by the nominal solver built in ``solver_dir``."""
    from ..solver import load

    torch.set_num_threads(1)
    plant = load_plant(spec, cfg, seed)
    ds = collect(
        cfg,
        plant,
        samples=samples,
        seed=seed,
        targets=targets,
        progress=progress,
        solver=load(solver_dir, threads=1),
        heading=parse_heading(heading),
    )
    ds.provenance["plant"]["spec"] = spec
    ds.provenance["targets"]["heading_spec"] = heading
    tmp = path.with_name(path.name + ".tmp")
    ds.save(tmp)
    tmp.replace(path)
    return path


def _run_parts(cfg, spec, plan, files, todo, seed, targets, progress, jobs, solver_dir, log, heading) -> None:
    if jobs <= 1 or len(todo) <= 1:
        for k in todo:
            _collect_part(cfg, spec, plan[k], part_seed(seed, k), targets, progress, files[k], solver_dir, heading)
            log(f"collect: part {k + 1}/{len(plan)} saved ({plan[k]} samples) -> {files[k]}")
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(jobs, len(todo)), mp_context=ctx) as pool:
        futures = {
            pool.submit(
                _collect_part, cfg, spec, plan[k], part_seed(seed, k), targets, False, files[k], solver_dir, heading
            ): k
            for k in todo
        }
        for fut in as_completed(futures):
            k = futures[fut]
            fut.result()
            log(f"collect: part {k + 1}/{len(plan)} saved ({plan[k]} samples) -> {files[k]}")


def collect_parts(
    cfg: Config,
    spec: str,
    output,
    *,
    samples: int,
    seed: int = 0,
    targets: str = "pass",
    jobs: int = 1,
    save_every: int | None = None,
    resume: bool = False,
    progress: bool = True,
    log=print,
    solver_dir=None,
    heading: str = "zero_rate",
) -> Dataset:
    """``nmpcgen collect``: :func:`collect` in parts of ``save_every`` samples (part ``k`` flies its
    own target flight with :func:`part_seed`; None: one part, the flight :func:`collect` flies for
    ``seed``, so the default reproduces earlier datasets), ``jobs`` parts at a time in worker processes; each
    part is saved in ``<output>.parts/`` as it completes, and with ``resume`` the parts already
    there (of the same config, plant, seed and size) are kept instead of flown again.  The parts
    are then merged into ``output`` and their folder removed.  The result does not depend on
    ``jobs``.  The nominal solver is built once, into ``solver_dir`` (kept, and reused by a later
    collection when up to date) or a temporary folder (removed at the end)."""
    output = Path(output)
    parse_heading(heading)  # a bad heading fails here, before any flight
    if save_every is None:  # one part: exactly collect's flight for this seed
        if not isinstance(jobs, bool) and isinstance(jobs, (int, np.integer)) and jobs > 1:
            raise ConfigError(
                f"jobs: {jobs} processes need parts to share; give --save-every N (samples per part) as well"
            )
        save_every = samples
    for name, v, lo in (("samples", samples, 1), ("jobs", jobs, 1), ("save_every", save_every, 1)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ConfigError(f"{name}: expected a positive integer, got {v!r}")
    parts_dir = output.with_name(output.name + ".parts")
    plan = _part_plan(samples, save_every)
    files = [parts_dir / f"part_{k:04d}.npz" for k in range(len(plan))]
    if parts_dir.exists() and not resume:
        raise ConfigError(
            f"collect: {parts_dir} holds the parts of an unfinished collection; give --resume to "
            f"continue it (same config, plant, seed, --samples and --save-every), or remove it"
        )
    if resume and not parts_dir.exists():
        log(f"collect: nothing to resume in {parts_dir}; collecting from the start")
    parts_dir.mkdir(parents=True, exist_ok=True)
    done = []
    for k, (f, n) in enumerate(zip(files, plan)):
        if f.is_file():
            p = Dataset.load(f).provenance
            want = {"config": cfg.sha256(), "plant": spec, "seed": part_seed(seed, k), "samples": n, "heading": heading}
            got = {
                "config": p.get("config", {}).get("sha256"),
                "plant": p.get("plant", {}).get("spec"),
                "seed": p.get("seed"),
                "samples": p.get("requested_samples"),
                "heading": p.get("targets", {}).get("heading_spec", "zero_rate"),
            }
            if got != want:
                diff = ", ".join(
                    f"{key} {got[key]!r} (this collection: {want[key]!r})" for key in want if got[key] != want[key]
                )
                raise ConfigError(
                    f"collect --resume: part {f} is of another collection: {diff}; remove "
                    f"{parts_dir} or collect with the same options"
                )
            done.append(k)
    todo = [k for k in range(len(plan)) if k not in done]
    if done:
        log(f"collect: resuming, {len(done)} of {len(plan)} parts already in {parts_dir}")
    t0 = time.perf_counter()
    if todo:
        import tempfile
        from ..pipeline import build

        tmp = None if solver_dir is not None else Path(tempfile.mkdtemp(prefix="nmpcgen_collect_"))
        try:
            built = build(cfg, None, solver_dir if tmp is None else tmp / cfg.name)  # one solver for every part
            _run_parts(cfg, spec, plan, files, todo, seed, targets, progress, jobs, built, log, heading)
        finally:
            if tmp is not None:
                shutil.rmtree(tmp, ignore_errors=True)
    parts = [Dataset.load(f) for f in files]
    prov = dict(parts[0].provenance)
    prov.update(
        seed=int(seed),
        samples=int(sum(len(d) for d in parts)),
        requested_samples=int(samples),
        restarts=int(sum(d.provenance["restarts"] for d in parts)),
        failures=int(sum(d.provenance["failures"] for d in parts)),
        dropped=int(sum(d.provenance["dropped"] for d in parts)),
        speed_max=float(max(d.provenance["speed_max"] for d in parts)),
        wall_s=round(time.perf_counter() - t0, 2),
        command=command_line(),
        parts=[
            {"seed": d.provenance["seed"], "samples": len(d), "targets": d.provenance["targets"]["n_targets"]}
            for d in parts
        ],
        collection={"save_every": int(save_every), "jobs": int(jobs), "resumed_parts": len(done)},
    )
    ds = concatenate(parts, prov)
    tmp = output.with_name(output.name + ".tmp")
    ds.save(tmp)
    tmp.replace(output)
    shutil.rmtree(parts_dir)
    return ds


def main_collect(a) -> int:
    torch.set_num_threads(1)
    cfg = _cli_config(a.config)
    load_plant(a.plant, cfg, a.seed)  # a bad --plant fails here, before any flight
    ds = collect_parts(
        cfg,
        a.plant,
        a.output,
        samples=a.samples,
        seed=a.seed,
        targets=a.targets,
        jobs=a.jobs,
        save_every=a.save_every,
        resume=a.resume,
        progress=not a.no_progress,
        log=lambda m: print(m, file=sys.stderr),
        solver_dir=a.solver_dir,
        heading=a.heading,
    )
    out = Path(a.output)
    p = ds.provenance
    print(
        f"collected {len(ds)} samples ({len(ds) * p['control_dt']:.0f} s of flight in {len(p['parts'])} "
        f"part(s), peak speed {p['speed_max']:.1f} m/s, {p['restarts']} restarts, {p['failures']} solver "
        f"failures) in {p['wall_s']:.1f} s -> {out} ({out.stat().st_size / 1e6:.1f} MB)"
    )
    return 0


def save_model(model: nn.Module, path) -> Path:
    """Script ``model`` and write it as a portable TorchScript file (no host paths, reproducible
    bytes: :func:`nmpcgen.deploy.portable_torchscript`); returns the path."""
    import io
    from .. import deploy, nets

    buf = io.BytesIO()
    torch.jit.save(nets.script(model), buf)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(deploy.portable_torchscript(buf.getvalue()))
    return path


def _parse_weights(text: str | None) -> list | None:
    """'1,1,0.1' -> [1.0, 1.0, 0.1] (None stays None); the count and values are checked by train_module."""
    if text is None:
        return None
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise ConfigError(f"--loss-weights: expected comma-separated numbers, e.g. 1,1,0.1, got {text!r}") from None


def train_config(datasets: Sequence[Dataset], paths: Sequence, config=None, allow_other: bool = False) -> Config:
    """The config ``nmpcgen train`` trains for: ``config`` (a path) if given, else the one the
    datasets record (their provenance's config source, which must still hold the same config).
    A dataset collected for another config (its recorded sha256 differs) is refused unless
    ``allow_other``, which relabels its flights for the chosen config.  :class:`ConfigError`
    names the dataset file and both configs."""
    recs = [ds.provenance.get("config") if isinstance(ds.provenance.get("config"), dict) else None for ds in datasets]
    hint = "--allow-other-config relabels its flights for the given config"
    if config is not None:
        cfg = load_config(config)
        for rec, path in zip(recs, paths):
            if rec is not None and rec.get("sha256") != cfg.sha256() and not allow_other:
                raise ConfigError(
                    f"dataset {path}: collected for config {rec.get('source') or rec.get('name')!r} "
                    f"(sha256 {str(rec.get('sha256'))[:12]}), not for --config {config} (sha256 "
                    f"{cfg.sha256()[:12]}); {hint}"
                )
        return cfg
    for rec, path in zip(recs, paths):
        if rec is None:
            raise ConfigError(f"dataset {path}: records no config it was collected for; give --config")
    shas = {rec.get("sha256") for rec in recs}
    if len(shas) > 1 and not allow_other:
        listing = "; ".join(
            f"{p}: {r.get('source') or r.get('name')!r} ({str(r.get('sha256'))[:12]})" for r, p in zip(recs, paths)
        )
        raise ConfigError(
            f"train: the datasets were collected for different configs ({listing}); give --config and {hint}"
        )
    rec, path = recs[0], paths[0]
    source = rec.get("source")
    if not source or not Path(source).is_file():
        raise ConfigError(
            f"dataset {path}: collected for config {source or rec.get('name')!r}, which is not there now; give --config"
        )
    cfg = load_config(source)
    if cfg.sha256() != rec.get("sha256"):
        raise ConfigError(
            f"dataset {path}: config {source} has changed since the dataset was collected (sha256 "
            f"{str(rec.get('sha256'))[:12]}, now {cfg.sha256()[:12]}); give --config (with "
            f"--allow-other-config to relabel for it)"
        )
    return cfg


def merge_for_config(datasets: Sequence[Dataset], paths: Sequence, cfg: Config) -> Dataset:
    """One dataset of ``datasets``, each relabelled for ``cfg`` (:meth:`Dataset.for_config`); a
    single dataset is returned as it is."""
    if len(datasets) == 1:
        return datasets[0]
    parts = []
    for ds in datasets:
        z, y = ds.for_config(cfg)
        parts.append(
            Dataset(
                ds.x,
                ds.u,
                ds.x_next,
                ds.dt,
                z,
                y,
                feature_names(cfg.residual),
                target_names(cfg.residual),
                {},
                ds.segment,
            )
        )
    pairings = {ds.pairing for ds in datasets}
    prov = {
        "kind": "nmpcgen dataset (merged)",
        "nmpcgen_version": __version__,
        "config": {"name": cfg.name, "source": cfg.source, "sha256": cfg.sha256()},
        "airframe": _jsonable(dataclasses.asdict(cfg.airframe)),
        "sources": [
            {
                "path": str(p),
                "samples": len(ds),
                "sha256": ds.sha256(),
                "plant": (ds.provenance.get("plant") or {}).get("name"),
                "source": ds.provenance.get("source"),
                "config_sha256": (ds.provenance.get("config") or {}).get("sha256"),
            }
            for ds, p in zip(datasets, paths)
        ],
        "samples": int(sum(len(d) for d in datasets)),
    }
    if None not in pairings:
        prov["labels"] = {"pairing": LABEL_PAIRING}
    return concatenate(parts, prov)


def main_train(a) -> int:
    torch.set_num_threads(a.threads)
    paths = list(a.data)
    datasets = [Dataset.load(p) for p in paths]
    cfg = train_config(datasets, paths, a.config, a.allow_other_config)
    ds = merge_for_config(datasets, paths, cfg)
    data_name = paths[0] if len(paths) == 1 else ",".join(str(p) for p in paths)
    if sum(x is not None for x in (a.factory, a.gp)) > 1:
        raise ConfigError("train: give at most one of --factory and --gp")
    common = dict(seed=a.seed, progress=not a.no_progress, dataset_path=data_name)
    if a.gp is not None:
        model, report = fit_gp(ds, cfg, a.gp, inputs=a.gp_inputs, val_fraction=a.val_fraction, **common)
    else:
        opts = dict(
            lr=a.lr,
            batch=a.batch,
            max_epochs=a.max_epochs,
            patience=a.patience,
            val_fraction=a.val_fraction,
            loss_weights=_parse_weights(a.loss_weights),
            **common,
        )
        if a.factory:
            module = load_factory(a.factory)(cfg.residual.n_in, cfg.residual.n_out)
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(a.seed)
                module = _as_residual_module(module, cfg.residual.n_in, cfg.residual.n_out)
            model, report = train_module(module, ds, cfg, name=a.factory, **opts)
            report["factory"] = a.factory
        else:
            model, report = train_mlp(ds, cfg, a.layers, a.width, a.activation, **opts)
    out = save_model(model, a.output)
    from ..residual import load_model

    load_model(out, cfg.residual.n_in, cfg.residual.n_out)  # the file the compiler will read
    report["command"] = command_line()
    report["output"] = str(out)
    report["datasets"] = [_dataset_summary(d, p) for d, p in zip(datasets, paths)]
    rpath = Path(a.report) if a.report else out.with_suffix(".json")
    rpath.write_text(json.dumps(report, indent=1))
    png = plot_report(report, rpath.with_suffix(".png"))
    rmse = ", ".join(f"{k} {v:.3f}" for k, v in report["val_rmse"].items())
    extra = (
        f"best epoch {report['best_epoch']} ({report['stopped']})"
        if "best_epoch" in report
        else f"{report['iters']} iterations"
    )
    print(
        f"trained {report['name']} in {report['seconds']:.1f} s, {extra}; validation loss {report['best_val']:.4g}, "
        f"RMSE [m/s²] {rmse} -> {out} ({out.stat().st_size / 1024:.0f} KiB), report {rpath}, plot {png}"
    )
    return 0
