"""Flight logs in and out: residual datasets from recorded flights (``nmpcgen import``: CSV, PX4 ULog,
ROS 2 bags), and flown flights written as CSV or ROS 2 bags.  The import's steps, the formats and their frames:
docs/lab.md.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from .. import __version__
from ..config import Config
from ..errors import ConfigError
from .tabulated import csv_rows

__all__ = [
    "Signal",
    "FlightLog",
    "LogError",
    "read_log",
    "read_csv_log",
    "read_ulog",
    "read_rosbag2",
    "log_dataset",
    "import_logs",
    "write_flight_csv",
    "write_flight_rosbag2",
    "FORMATS",
    "WINDOW",
    "CSV_COLUMNS",
    "BAG_TOPICS",
    "MAX_GAP",
]

FORMATS = ("ulog", "rosbag2", "csv")
WINDOW = 0.05  #: default Savitzky–Golay window [s] (2.5 control periods at 50 Hz)
POLYORDER = 3  #: Savitzky–Golay polynomial order
MAX_GAP = 5  #: the longest gap between two samples of a signal, in control periods
MIN_STEPS = 10  #: control steps a log must span at least

CSV_STATE = ("t", "x", "y", "z", "qw", "qx", "qy", "qz", "vx", "vy", "vz", "wx", "wy", "wz")
CSV_COMMAND = ("u0", "u1", "u2", "u3")
CSV_COLUMNS = CSV_STATE + CSV_COMMAND
CSV_EXPORT_EXTRA = (
    tuple(f"ref_{c}" for c in CSV_STATE[1:])
    + tuple(f"ref_{c}" for c in CSV_COMMAND)
    + ("status", "step_us", "network_us", "prepare_us", "feedback_us")
)
CSV_OPTIONAL = ("vx", "vy", "vz")

#: Topics of :func:`write_flight_rosbag2`.
BAG_TOPICS = {
    "/nmpcgen/odometry": ("nav_msgs/msg/Odometry", "flown state: pose in frame 'world', twist in 'body' (REP 147)"),
    "/nmpcgen/reference": ("nav_msgs/msg/Odometry", "reference state, same frames"),
    "/nmpcgen/command": ("std_msgs/msg/Float64MultiArray", "the 4 normalised rotor thrusts commanded at that time"),
    "/nmpcgen/reference_command": ("std_msgs/msg/Float64MultiArray", "the reference's 4 rotor thrusts"),
    "/nmpcgen/solver": (
        "std_msgs/msg/Float64MultiArray",
        "[status, step_us, network_us, prepare_us, feedback_us] of the step at that time",
    ),
}


class LogError(ConfigError):
    """A flight log that cannot be imported: missing, unreadable, truncated, lacking a topic or
    field, with bad timestamps or values, or too slow for the control period.  Bad input: exit
    code 2 in the CLI."""


@dataclass
class Signal:
    """Time-stamped samples: ``t`` (n,) [s], ``values`` (n, k); ``name`` says where they came from
    (``topic.field`` or CSV columns) for messages."""

    name: str
    t: np.ndarray
    values: np.ndarray


@dataclass
class FlightLog:
    """The signals of one recorded flight in nmpcgen's frames (see the module docstring)."""

    source: str
    format: str
    position: Signal
    velocity: Signal | None
    attitude: Signal
    rates: Signal
    command: Signal
    info: dict = field(default_factory=dict)


# ================================================================================================
# Checks


def check_signal(sig: Signal, where: str, control_dt: float) -> None:
    """Timestamps strictly increasing and finite values; a median sample interval at most
    ``control_dt`` and no gap above :data:`MAX_GAP` control periods.  :class:`LogError` names
    ``where`` (the file), the signal and what was expected."""
    t, v = np.asarray(sig.t, dtype=float), np.asarray(sig.values, dtype=float)
    if len(t) < 2:
        raise LogError(
            f"{where}: {sig.name}: {len(t)} sample(s); expected a recorded flight (at least 2, "
            f"spanning {MIN_STEPS} control periods)"
        )
    if not np.all(np.isfinite(t)):
        i = int(np.flatnonzero(~np.isfinite(t))[0])
        raise LogError(f"{where}: {sig.name}: timestamp of sample {i} is {t[i]!r}; expected finite times")
    d = np.diff(t)
    if np.any(d == 0):
        i = int(np.flatnonzero(d == 0)[0])
        raise LogError(
            f"{where}: {sig.name}: duplicate timestamp t = {t[i]:.6f} s (samples {i} and {i + 1}); "
            f"expected strictly increasing times"
        )
    if np.any(d < 0):
        i = int(np.flatnonzero(d < 0)[0])
        raise LogError(
            f"{where}: {sig.name}: timestamps go back from t = {t[i]:.6f} s to {t[i + 1]:.6f} s "
            f"(sample {i + 1}); expected strictly increasing times"
        )
    bad = ~np.isfinite(v.reshape(len(v), -1)).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise LogError(
            f"{where}: {sig.name}: non-finite value {v[i].tolist()} at t = {t[i]:.6f} s (sample {i}); "
            f"expected finite numbers"
        )
    med = float(np.median(d))
    if med > control_dt * (1 + 1e-6):
        raise LogError(
            f"{where}: {sig.name}: logged at {1 / med:.1f} Hz (median interval {1e3 * med:.2f} ms); "
            f"expected at least the control rate {1 / control_dt:.1f} Hz (control period "
            f"{1e3 * control_dt:.1f} ms)"
        )
    if d.max() > MAX_GAP * control_dt:
        i = int(np.argmax(d))
        raise LogError(
            f"{where}: {sig.name}: no sample for {1e3 * d[i]:.1f} ms after t = {t[i]:.6f} s; expected "
            f"gaps of at most {MAX_GAP} control periods ({1e3 * MAX_GAP * control_dt:.0f} ms)"
        )


# ================================================================================================
# Readers


def _motors(motors, n_available: int, where: str, what: str) -> list[int]:
    idx = list(range(4)) if motors is None else list(motors)
    if len(idx) != 4 or len(set(idx)) != 4:
        raise LogError(f"{where}: --motors: expected 4 distinct indices (the log's motor of each rotor), got {idx}")
    for i in idx:
        if not 0 <= i < n_available:
            raise LogError(f"{where}: --motors: index {i} is out of range; {what} has {n_available} entries")
    return idx


def read_csv_log(path, *, motors=None) -> FlightLog:
    """A CSV flight log (columns in the module docstring)."""
    path = Path(path)
    where = f"log {path}"
    rows = csv_rows(path, where, LogError)
    if not rows:
        raise LogError(f"{where}: empty; expected a header row with columns {', '.join(CSV_COLUMNS)}")
    header = [h.strip() for h in rows[0]]
    unknown = [h for h in header if h not in CSV_COLUMNS + CSV_EXPORT_EXTRA]
    if unknown:
        raise LogError(
            f"{where}: unknown column(s) {', '.join(map(repr, unknown))}; expected {', '.join(CSV_COLUMNS)} "
            f"(vx, vy, vz optional)"
        )
    missing = [c for c in CSV_COLUMNS if c not in header and c not in CSV_OPTIONAL]
    if missing:
        raise LogError(
            f"{where}: missing column(s) {', '.join(missing)}; expected {', '.join(CSV_COLUMNS)} (vx, vy, vz optional)"
        )
    have_v = [c for c in CSV_OPTIONAL if c in header]
    if have_v and len(have_v) < 3:
        raise LogError(
            f"{where}: column(s) {', '.join(c for c in CSV_OPTIONAL if c not in header)} missing; give "
            f"all of vx, vy, vz or none"
        )
    used = [c for c in CSV_COLUMNS if c in header]
    col = {c: header.index(c) for c in used}
    n = len(rows) - 1
    data = np.full((n, len(used)), np.nan)
    for i, row in enumerate(rows[1:]):
        if len(row) != len(header):
            raise LogError(f"{where}: row {i + 2} has {len(row)} fields; expected {len(header)} (a truncated file?)")
        for j, c in enumerate(used):
            cell = row[col[c]].strip()
            if cell == "" and c in CSV_COMMAND and i == n - 1:
                continue  # the last state has no command after it
            try:
                data[i, j] = float(cell)
            except ValueError:
                raise LogError(f"{where}: row {i + 2}, column {c!r}: expected a number, got {cell!r}") from None
    d = {c: data[:, j] for j, c in enumerate(used)}
    t = d["t"]

    def sig(names, label=None, rows_=slice(None)):
        return Signal(label or f"columns {','.join(names)}", t[rows_], np.stack([d[c] for c in names], axis=1)[rows_])

    has_u = ~np.isnan(np.stack([d[c] for c in CSV_COMMAND], axis=1)).all(axis=1)
    ncmd = int(has_u.sum())
    cmd = sig(CSV_COMMAND, rows_=slice(0, ncmd))
    if ncmd < n and not has_u[:ncmd].all():
        raise LogError(f"{where}: columns u0..u3: empty cells before the last row")
    # a command in effect from its row on: only the rows where it changes are command messages
    if ncmd:
        change = np.ones(ncmd, dtype=bool)
        change[1:] = np.any(cmd.values[1:] != cmd.values[:-1], axis=1) | ~np.isfinite(cmd.values[1:]).all(axis=1)
        cmd = Signal(cmd.name, cmd.t[change], cmd.values[change])
        cmd_end = float(t[min(ncmd, n - 1)])  # held until the next row's state
    else:
        cmd_end = float("nan")
    idx = _motors(motors, 4, where, "u0..u3")
    cmd = Signal(cmd.name, cmd.t, cmd.values[:, idx])
    log = FlightLog(
        str(path),
        "csv",
        sig(("x", "y", "z")),
        sig(("vx", "vy", "vz")) if have_v else None,
        sig(("qw", "qx", "qy", "qz")),
        sig(("wx", "wy", "wz")),
        cmd,
        {"columns": header, "command_held_until": cmd_end},
    )
    return log


def _ned(v):
    """NED/FRD <-> nmpcgen's z-up frames (the 180° turn about x, its own inverse)."""
    return v * np.array([1.0, -1.0, -1.0])


def _ned_quaternion(q):
    return q * np.array([1.0, 1.0, -1.0, -1.0])


def _truncated_ulog(path: Path) -> str | None:
    """A message that runs past the end of ``path`` (pyulog stops there silently): where, or None."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        fh.seek(16)
        pos = 16
        while pos + 3 <= size:
            head = fh.read(3)
            msg_size = int.from_bytes(head[:2], "little")
            if pos + 3 + msg_size > size:
                return (
                    f"the message at byte {pos} (type {chr(head[2]) if 32 <= head[2] < 127 else head[2]!r}, "
                    f"{msg_size} bytes) runs past the end of the file ({size} bytes)"
                )
            fh.seek(msg_size, 1)
            pos += 3 + msg_size
        if pos != size:
            return f"{size - pos} stray byte(s) at the end of the file"
    return None


ULOG_TOPICS = {
    "position": "vehicle_local_position",
    "attitude": "vehicle_attitude",
    "rates": "vehicle_angular_velocity",
}


def read_ulog(path, *, motors=None, pwm_min: float = 1000.0, pwm_max: float = 2000.0) -> FlightLog:
    """A PX4 ULog file (topics and frames in the module docstring), read with pyulog."""
    from pyulog import ULog

    path = Path(path)
    where = f"log {path}"
    try:
        with open(path, "rb") as fh:
            magic = fh.read(7)
    except OSError as exc:
        raise LogError(f"{where}: cannot read ({exc})") from None
    if magic != ULog.HEADER_BYTES:
        raise LogError(f"{where}: not a ULog file (the first bytes are {magic!r}, expected {ULog.HEADER_BYTES!r})")
    cut = _truncated_ulog(path)
    if cut:
        raise LogError(f"{where}: truncated: {cut}")
    try:
        ulog = ULog(str(path))
    except Exception as exc:
        raise LogError(f"{where}: pyulog cannot read it ({type(exc).__name__}: {exc})") from None
    if ulog.file_corruption:
        raise LogError(f"{where}: pyulog reports a corrupt file")
    topics = {}
    for d in ulog.data_list:
        if d.multi_id == 0 or d.name not in topics:
            topics[d.name] = d.data
    available = ", ".join(sorted(topics)) or "none"

    def topic(name):
        if name not in topics:
            raise LogError(f"{where}: topic {name!r} missing; expected it (found: {available})")
        return topics[name]

    def fields(name, names):
        data = topic(name)
        miss = [f for f in names if f not in data]
        if miss:
            raise LogError(f"{where}: topic {name!r} lacks field(s) {', '.join(miss)}; found {', '.join(sorted(data))}")
        if "timestamp" not in data:
            raise LogError(f"{where}: topic {name!r} lacks field 'timestamp'")
        return data["timestamp"].astype(float) * 1e-6, np.stack([data[f].astype(float) for f in names], axis=1)

    lp = ULOG_TOPICS["position"]
    t, p = fields(lp, ("x", "y", "z"))
    _, v = fields(lp, ("vx", "vy", "vz"))
    ta, q = fields(ULOG_TOPICS["attitude"], ("q[0]", "q[1]", "q[2]", "q[3]"))
    tw, w = fields(ULOG_TOPICS["rates"], ("xyz[0]", "xyz[1]", "xyz[2]"))
    if "actuator_motors" in topics:
        name, data = "actuator_motors", topics["actuator_motors"]
        n_avail = len([k for k in data if k.startswith("control[")])
        idx = _motors(motors, n_avail, where, "actuator_motors.control")
        tu, u = fields(name, [f"control[{i}]" for i in idx])
        cmd_name = f"{name}.control[{','.join(map(str, idx))}]"
    elif "actuator_outputs" in topics:
        name, data = "actuator_outputs", topics["actuator_outputs"]
        n_avail = len([k for k in data if k.startswith("output[")])
        idx = _motors(motors, n_avail, where, "actuator_outputs.output")
        tu, u = fields(name, [f"output[{i}]" for i in idx])
        if not pwm_max > pwm_min:
            raise LogError(f"{where}: --pwm-min {pwm_min} and --pwm-max {pwm_max}: expected min < max")
        u = (u - pwm_min) / (pwm_max - pwm_min)
        cmd_name = f"{name}.output[{','.join(map(str, idx))}] (PWM {pwm_min:g}..{pwm_max:g} -> 0..1)"
    else:
        raise LogError(
            f"{where}: topic 'actuator_motors' (or 'actuator_outputs') missing; expected the motor "
            f"commands (found: {available}). Rate and thrust setpoints are not imported: the config's "
            f"model has rotor-thrust inputs"
        )
    return FlightLog(
        str(path),
        "ulog",
        Signal(f"{lp}.x,y,z", t, _ned(p)),
        Signal(f"{lp}.vx,vy,vz", t, _ned(v)),
        Signal(f"{ULOG_TOPICS['attitude']}.q", ta, _ned_quaternion(q)),
        Signal(f"{ULOG_TOPICS['rates']}.xyz", tw, _ned(w)),
        Signal(cmd_name, tu, u),
        {"topics": sorted(topics), "frames": "NED/FRD converted to z-up (x, -y, -z)"},
    )


def read_rosbag2(
    path, *, odom_topic: str = "/odom", command_topic: str = "/command", motors=None, twist_frame: str = "child"
) -> FlightLog:
    """A ROS 2 bag folder (topics and frames in the module docstring), read with rosbags."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    where = f"log {path}"
    if twist_frame not in ("child", "world"):
        raise LogError(f"{where}: --twist-frame: expected 'child' or 'world', got {twist_frame!r}")
    if not (path / "metadata.yaml").is_file():
        raise LogError(f"{where}: no metadata.yaml in it; expected a ROS 2 bag folder (as ros2 bag record writes)")
    store = get_typestore(Stores.ROS2_HUMBLE)
    odom, cmd = [], []
    try:
        with Reader(path) as reader:
            conns = {c.topic: c for c in reader.connections}
            found = ", ".join(f"{k} ({c.msgtype})" for k, c in sorted(conns.items())) or "none"
            for topic, want in (
                (odom_topic, ("nav_msgs/msg/Odometry",)),
                (command_topic, ("std_msgs/msg/Float32MultiArray", "std_msgs/msg/Float64MultiArray")),
            ):
                if topic not in conns:
                    raise LogError(
                        f"{where}: topic {topic!r} missing; expected a {' or '.join(want)} topic (found: {found})"
                    )
                if conns[topic].msgtype not in want:
                    raise LogError(f"{where}: topic {topic!r} is {conns[topic].msgtype}; expected {' or '.join(want)}")
            for conn, stamp, raw in reader.messages(connections=[conns[odom_topic], conns[command_topic]]):
                msg = store.deserialize_cdr(raw, conn.msgtype)
                if conn.topic == odom_topic:
                    po, tw = msg.pose.pose, msg.twist.twist
                    odom.append(
                        [
                            stamp,
                            po.position.x,
                            po.position.y,
                            po.position.z,
                            po.orientation.w,
                            po.orientation.x,
                            po.orientation.y,
                            po.orientation.z,
                            tw.linear.x,
                            tw.linear.y,
                            tw.linear.z,
                            tw.angular.x,
                            tw.angular.y,
                            tw.angular.z,
                        ]
                    )
                else:
                    cmd.append((stamp, np.asarray(msg.data, dtype=float)))
    except LogError:
        raise
    except Exception as exc:
        raise LogError(f"{where}: not a readable ROS 2 bag ({type(exc).__name__}: {exc})") from None
    if not odom or not cmd:
        raise LogError(f"{where}: topic {odom_topic if not odom else command_topic!r} has no messages")
    widths = {len(c[1]) for c in cmd}
    if len(widths) != 1:
        raise LogError(f"{where}: topic {command_topic!r}: messages of {sorted(widths)} entries; expected one length")
    idx = _motors(motors, widths.pop(), where, f"{command_topic}.data")
    t_ref = min(odom[0][0], cmd[0][0])  # integer ns: relative times keep their precision
    t_odom = np.array([(r[0] - t_ref) * 1e-9 for r in odom])
    t_cmd = np.array([(c[0] - t_ref) * 1e-9 for c in cmd])
    o = np.array([r[1:] for r in odom], dtype=float)
    o = np.concatenate([t_odom[:, None], o], axis=1)
    q = o[:, 4:8]
    v = o[:, 8:11]
    if twist_frame == "child":
        from .sim import rotation_matrix

        nq = np.linalg.norm(q, axis=1, keepdims=True)
        v = np.einsum("nij,nj->ni", rotation_matrix(q / np.where(nq > 0, nq, 1.0)), v)
    return FlightLog(
        str(path),
        "rosbag2",
        Signal(f"{odom_topic}.pose.position", o[:, 0], o[:, 1:4]),
        Signal(f"{odom_topic}.twist.linear", o[:, 0], v),
        Signal(f"{odom_topic}.pose.orientation", o[:, 0], q),
        Signal(f"{odom_topic}.twist.angular", o[:, 0], o[:, 11:14]),
        Signal(f"{command_topic}.data[{','.join(map(str, idx))}]", t_cmd, np.array([c[1][idx] for c in cmd])),
        {
            "topics": sorted(conns),
            "odom_topic": odom_topic,
            "command_topic": command_topic,
            "twist_frame": twist_frame,
            "t0_ns": int(t_ref),
        },
    )


def read_log(path, fmt: str, **options) -> FlightLog:
    """Read ``path`` in format ``fmt`` (one of :data:`FORMATS`); ``options`` go to its reader."""
    path = Path(path)
    if fmt not in FORMATS:
        raise LogError(f"log {path}: --format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    if not path.exists():
        raise LogError(f"log {path}: not found")
    if fmt == "csv":
        return read_csv_log(path, motors=options.get("motors"))
    if fmt == "ulog":
        return read_ulog(path, **{k: v for k, v in options.items() if k in ("motors", "pwm_min", "pwm_max")})
    return read_rosbag2(
        path, **{k: v for k, v in options.items() if k in ("motors", "odom_topic", "command_topic", "twist_frame")}
    )


# ================================================================================================
# Resampling, smoothing, labelling


def _savgol(t: np.ndarray, values: np.ndarray, t_out: np.ndarray, window: float, deriv: int = 0) -> np.ndarray:
    """Savitzky–Golay smoothing (``deriv`` 0) or derivative (1) of samples at times ``t``,
    evaluated at ``t_out``: resampled to a uniform grid at the median interval, filtered with a
    cubic over ``window`` seconds, interpolated linearly."""
    from scipy.signal import savgol_filter

    h = float(np.median(np.diff(t)))
    grid = t[0] + h * np.arange(int(math.floor((t[-1] - t[0]) / h + 1e-6)) + 1)
    uni = np.stack([np.interp(grid, t, values[:, j]) for j in range(values.shape[1])], axis=1)
    n = max(POLYORDER + 2, int(round(window / h)) | 1)
    n = n if n % 2 else n + 1
    if n > len(grid):
        raise LogError(f"the filter window {window} s ({n} samples) is longer than the signal ({len(grid)} samples)")
    out = savgol_filter(uni, n, POLYORDER, deriv=deriv, delta=h, axis=0, mode="interp")
    return np.stack([np.interp(t_out, grid, out[:, j]) for j in range(out.shape[1])], axis=1)


def _mean_command(sig: Signal, t_grid: np.ndarray, dt: float) -> np.ndarray:
    """The time average of the held command over ``[t_k, t_k + dt)`` for each grid time."""
    t, u = sig.t, sig.values
    # the integral of the piecewise-constant command, at the message times
    cum = np.concatenate([np.zeros((1, u.shape[1])), np.cumsum(u[:-1] * np.diff(t)[:, None], axis=0)])

    def integral(s):
        k = np.clip(np.searchsorted(t, s, side="right") - 1, 0, len(t) - 1)
        return cum[k] + u[k] * (s - t[k])[:, None]

    return (integral(t_grid + dt) - integral(t_grid)) / dt


def log_dataset(cfg: Config, log: FlightLog, *, control_dt: float = 0.02, window: float = WINDOW, segment: int = 0):
    """The labelled steps of one flight log (a :class:`nmpcgen.lab.learn.Dataset` with a provenance of
    its own; :func:`import_logs` merges logs)."""
    from . import learn

    where = f"log {log.source}"
    ratio = cfg.ocp.dt / control_dt
    if not (control_dt > 0 and abs(ratio - round(ratio)) < 1e-9 and round(ratio) >= 1):
        raise LogError(f"{where}: --control-dt {control_dt!r} s must divide the config's node spacing {cfg.ocp.dt} s")
    if not window > 0:
        raise LogError(f"{where}: --window: expected a positive number of seconds, got {window!r}")
    sigs = [s for s in (log.position, log.velocity, log.attitude, log.rates, log.command) if s is not None]
    for s in sigs:
        check_signal(s, where, control_dt)
    lo = max(float(s.t[0]) for s in sigs)
    hi = min(float(s.t[-1]) for s in sigs[:-1])
    held = log.info.get("command_held_until")
    hi = min(hi, float(held) if held is not None and math.isfinite(held) else hi)
    starts = log.command.t[log.command.t >= lo - 1e-9]
    if not len(starts):
        raise LogError(f"{where}: {log.command.name}: no command inside the states' time span [{lo:.3f}, {hi:.3f}] s")
    t0 = float(starts[0])
    steps = int(math.floor((hi - t0) / control_dt + 1e-9))
    if steps < MIN_STEPS:
        raise LogError(
            f"{where}: the signals overlap for {max(hi - t0, 0.0):.3f} s from the first command; expected "
            f"at least {MIN_STEPS} control periods ({MIN_STEPS * control_dt:.2f} s) (a truncated log?)"
        )
    grid = t0 + control_dt * np.arange(steps + 1)
    p = _savgol(log.position.t, log.position.values, grid, window)
    if log.velocity is not None:
        v = _savgol(log.velocity.t, log.velocity.values, grid, window)
    else:
        v = _savgol(log.position.t, log.position.values, grid, window, deriv=1)
    q = np.array(log.attitude.values, dtype=float)
    norm = np.linalg.norm(q, axis=1)
    if np.any(np.abs(norm - 1.0) > 0.05):
        i = int(np.flatnonzero(np.abs(norm - 1.0) > 0.05)[0])
        raise LogError(
            f"{where}: {log.attitude.name}: quaternion {q[i].tolist()} at t = {log.attitude.t[i]:.6f} s "
            f"has norm {norm[i]:.4f}; expected unit quaternions"
        )
    q /= norm[:, None]
    flip = np.cumprod(np.where(np.sum(q[1:] * q[:-1], axis=1) < 0, -1.0, 1.0))
    q[1:] *= flip[:, None]  # one hemisphere: a continuous signal to smooth
    q = _savgol(log.attitude.t, q, grid, window)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w = _savgol(log.rates.t, log.rates.values, grid, window)
    X = np.concatenate([p, q, v, w], axis=1)
    U = _mean_command(log.command, grid[:-1], control_dt)
    x, xn = X[:-1], X[1:]
    dts = np.full(len(x), float(control_dt))
    res = cfg.residual
    ds = learn.Dataset(
        x,
        U,
        xn,
        dts,
        learn.training_features(x, U, xn, res),
        learn.labels(x, U, xn, dts, res, cfg.airframe),
        learn.feature_names(res),
        learn.target_names(res),
        {},
        np.full(len(x), segment, dtype=np.int64),
    )
    info = {
        "file": str(log.source),
        "format": log.format,
        "sha256": _file_sha256(Path(log.source)),
        "steps": int(len(x)),
        "t_start": t0,
        "t_end": float(grid[-1]),
        "signals": {
            k: {"name": s.name, "samples": int(len(s.t)), "rate_hz": round(1.0 / float(np.median(np.diff(s.t))), 3)}
            for k, s in (
                ("position", log.position),
                ("velocity", log.velocity),
                ("attitude", log.attitude),
                ("rates", log.rates),
                ("command", log.command),
            )
            if s is not None
        },
        **log.info,
    }
    return ds, info


def _file_sha256(path: Path) -> str | None:
    h = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for f in files:
        h.update(f.read_bytes())
    return h.hexdigest()


def import_logs(
    cfg: Config, paths: Sequence, fmt: str, output=None, *, control_dt: float = 0.02, window: float = WINDOW, **options
):
    """``nmpcgen import``: read every log in ``paths`` (format ``fmt``, reader ``options``), label
    it (:func:`log_dataset`) and return one :class:`nmpcgen.lab.learn.Dataset` of all, each log its
    own segment; written to ``output`` when given, only after every log was read."""
    from . import learn

    t_start = time.perf_counter()
    if not paths:
        raise LogError("import: no log given")
    parts, infos = [], []
    for k, path in enumerate(paths):
        log = read_log(path, fmt, **options)
        ds, info = log_dataset(cfg, log, control_dt=control_dt, window=window, segment=k)
        parts.append(ds)
        infos.append(info)
    res = cfg.residual
    xs = np.concatenate([d.x for d in parts])
    prov = {
        "kind": "nmpcgen dataset",
        "nmpcgen_version": __version__,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": learn.command_line(),
        "config": {"name": cfg.name, "source": cfg.source, "sha256": cfg.sha256()},
        "airframe": learn._jsonable(dataclasses.asdict(cfg.airframe)),
        "plant": {"name": f"flight log ({fmt})", "class": None, "repr": ", ".join(str(p) for p in paths)},
        "source": {
            "kind": "flight log",
            "format": fmt,
            "logs": infos,
            "options": {k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in options.items()},
        },
        "samples": int(len(xs)),
        "control_dt": float(control_dt),
        "import": {
            "grid": "t_k = t_0 + k control_dt from the first command inside the signals' common span",
            "filter": f"Savitzky-Golay, cubic, window {window} s, on a uniform grid at each signal's "
            f"median rate, then linear interpolation",
            "window_s": float(window),
            "polyorder": POLYORDER,
            "command": "time average of the held command over [t_k, t_k + control_dt)",
        },
        "labels": {
            "method": "(x_next - RK4_nominal(x, clip(u, 0, 1), dt)) / dt",
            "substeps": learn.LABEL_SUBSTEPS,
            "pairing": learn.LABEL_PAIRING,
            "frame": {"a_body": "R(q_mid)^T, q_mid the mid-step attitude", "a_world": "world", "alpha_body": "body"},
            "features": "phi(x_mid, u), x_mid = mean of x and x_next (quaternion renormalised)",
        },
        "feature_names": learn.feature_names(res),
        "target_names": learn.target_names(res),
        "restarts": len(paths) - 1,
        "failures": 0,
        "dropped": 0,
        "speed_max": float(np.linalg.norm(xs[:, 7:10], axis=1).max()),
        "wall_s": round(time.perf_counter() - t_start, 2),
    }
    ds = learn.concatenate(parts, prov)
    if output is not None:
        output = Path(output)
        tmp = output.with_name(output.name + ".tmp")
        try:
            ds.save(tmp)
            os.replace(tmp, output)
        finally:
            if tmp.exists():
                tmp.unlink()
    return ds


# ================================================================================================
# Export


def _flight_rows(flight, control_dt: float | None = None):
    """Per state row k = 0..T: time, state, reference, and (k < T) command, reference command,
    status and phase times."""
    T = len(flight.u)
    dt = control_dt if control_dt is not None else (float(flight.t[1] - flight.t[0]) if T > 1 else 0.02)
    t = np.concatenate([flight.t, [flight.t[-1] + dt]]) if T else np.zeros(1)
    status = getattr(flight, "status", None)
    status = np.asarray(status, dtype=float) if status is not None else np.full(T, np.nan)
    ph = flight.phase_us or {}
    return t, T, status, ph


def write_flight_csv(flight, path, control_dt: float | None = None) -> Path:
    """The flight as CSV: columns :data:`CSV_COLUMNS` then :data:`CSV_EXPORT_EXTRA`, one row per
    state; the command, its reference, the status and the step times of step k on row k (empty on
    the last row, the state after the last step).  ``nmpcgen import --format csv`` reads it back."""
    path = Path(path)
    t, T, status, ph = _flight_rows(flight, control_dt)
    ur = getattr(flight, "u_ref", None)
    header = list(CSV_COLUMNS) + list(CSV_EXPORT_EXTRA)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(header)
        for k in range(T + 1):
            row = [f"{t[k]:.6f}"] + [repr(float(v)) for v in flight.x[k]]
            last = k == T
            row += [""] * 4 if last else [repr(float(v)) for v in flight.u[k]]
            row += [repr(float(v)) for v in flight.x_ref[k]]
            row += [""] * 4 if last or ur is None else [repr(float(v)) for v in ur[k]]
            row += [""] if last or not np.isfinite(status[k]) else [str(int(status[k]))]
            row += [""] if last else [repr(float(flight.step_us[k]))]
            row += (
                [""] * 3
                if last
                else [repr(float(ph[n][k])) if n in ph else "" for n in ("network_us", "prepare_us", "feedback_us")]
            )
            wr.writerow(row)
    return path


def write_flight_rosbag2(flight, path, control_dt: float | None = None, start_ns: int = 0) -> Path:
    """The flight as a ROS 2 bag folder (rosbags writer, sqlite3 storage) with the topics of
    :data:`BAG_TOPICS`; stamps (header and bag) are ``start_ns`` plus the flight time.  An
    existing ``path`` is not overwritten (rosbags refuses)."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore
    from .sim import rotation_matrix

    store = get_typestore(Stores.ROS2_HUMBLE)
    T_ = store.types
    Odometry, Header, Time = T_["nav_msgs/msg/Odometry"], T_["std_msgs/msg/Header"], T_["builtin_interfaces/msg/Time"]
    PoseWC, Pose = T_["geometry_msgs/msg/PoseWithCovariance"], T_["geometry_msgs/msg/Pose"]
    Point, Quat = T_["geometry_msgs/msg/Point"], T_["geometry_msgs/msg/Quaternion"]
    TwistWC, Twist, Vec = (
        T_["geometry_msgs/msg/TwistWithCovariance"],
        T_["geometry_msgs/msg/Twist"],
        T_["geometry_msgs/msg/Vector3"],
    )
    F64, Layout = T_["std_msgs/msg/Float64MultiArray"], T_["std_msgs/msg/MultiArrayLayout"]
    path = Path(path)
    if path.exists():
        raise ConfigError(f"bag {path}: exists; a flight log is written to a new folder (not overwritten)")
    t, T, status, ph = _flight_rows(flight, control_dt)
    ur = getattr(flight, "u_ref", None)
    zeros36 = np.zeros(36)

    def odom(x, ns):
        vb = rotation_matrix(x[3:7]).T @ x[7:10]
        hdr = Header(stamp=Time(sec=int(ns // 10**9), nanosec=int(ns % 10**9)), frame_id="world")
        return Odometry(
            header=hdr,
            child_frame_id="body",
            pose=PoseWC(
                pose=Pose(
                    position=Point(x=float(x[0]), y=float(x[1]), z=float(x[2])),
                    orientation=Quat(x=float(x[4]), y=float(x[5]), z=float(x[6]), w=float(x[3])),
                ),
                covariance=zeros36,
            ),
            twist=TwistWC(
                twist=Twist(
                    linear=Vec(x=float(vb[0]), y=float(vb[1]), z=float(vb[2])),
                    angular=Vec(x=float(x[10]), y=float(x[11]), z=float(x[12])),
                ),
                covariance=zeros36,
            ),
        )

    def arr(values):
        return F64(layout=Layout(dim=[], data_offset=0), data=np.asarray(values, dtype=np.float64))

    with Writer(path, version=8) as wr:
        conns = {name: wr.add_connection(name, msgtype, typestore=store) for name, (msgtype, _) in BAG_TOPICS.items()}
        for k in range(T + 1):
            ns = int(start_ns + round(t[k] * 1e9))
            for name, msg in (
                ("/nmpcgen/odometry", odom(flight.x[k], ns)),
                ("/nmpcgen/reference", odom(flight.x_ref[k], ns)),
            ):
                wr.write(conns[name], ns, store.serialize_cdr(msg, BAG_TOPICS[name][0]))
            if k < T:
                wr.write(
                    conns["/nmpcgen/command"],
                    ns,
                    store.serialize_cdr(arr(flight.u[k]), BAG_TOPICS["/nmpcgen/command"][0]),
                )
                if ur is not None:
                    wr.write(
                        conns["/nmpcgen/reference_command"],
                        ns,
                        store.serialize_cdr(arr(ur[k]), "std_msgs/msg/Float64MultiArray"),
                    )
                row = [status[k], flight.step_us[k]] + [
                    ph[n][k] if n in ph else np.nan for n in ("network_us", "prepare_us", "feedback_us")
                ]
                wr.write(conns["/nmpcgen/solver"], ns, store.serialize_cdr(arr(row), "std_msgs/msg/Float64MultiArray"))
    return path
