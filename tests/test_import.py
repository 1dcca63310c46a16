"""nmpcgen import: residual datasets from flight logs (CSV, PX4 ULog, ROS 2 bag) written by the
tests from simulated flights with a known drag, and the bad logs a user meets."""

import json
from pathlib import Path

import numpy as np
import pytest

import nmpcgen
from nmpcgen import cli
from nmpcgen.lab import learn, logs
from nmpcgen.lab import trajectories as tr
from nmpcgen.config import load_config
from nmpcgen.lab.experiment import fly
from nmpcgen.lab.sim import SimplifiedSim, nominal_dynamics, rotation_matrix
from ulog_writer import write_ulog

ROOT = Path(__file__).resolve().parents[1]
QUAD = ROOT / "configs" / "quad_paper.toml"
SUB = 0.004  # the logs' state period: 250 Hz
TICK_US = 4000

#: The filter's error: the labels of an imported log against the plant's true drag, RMS per body
#: axis x, y, z [m/s²], with the default Savitzky-Golay filter (cubic, 0.05 s).  Measured on these
#: flights (2-8 m/s, drag RMS 2.2 / 1.7 / 0.5 m/s²): 0.0017 / 0.0023 / 0.028 (CSV, rosbag2; ULog's
#: float32 the same to 1e-4); body z is larger because the thrust steps at every command, a kink in
#: the velocity that the filter blurs (the error grows about linearly with the window: 0.1 s gives
#: 0.003 / 0.004 / 0.056).  collect's own labels of the same flights are within 0.001 m/s² RMS.
LABEL_RMS_BOUND = (0.005, 0.005, 0.05)


class RecordingPlant:
    """The drag-only simulator (known drag, no noise) that records the flight as a logger would:
    each 20 ms control step integrated as five 4 ms steps with the same command, the state at
    every 4 ms (250 Hz) and the command at every step (50 Hz).  A reset starts a new log."""

    name = "recorded drag plant"

    def __init__(self, airframe, seed=0):
        self.sim = SimplifiedSim(airframe, force_torque_noise=False, motor_noise=False, seed=seed)
        self.rng = self.sim.rng
        self.records = []
        self.tick = 0

    def seed(self, seed):
        self.sim.seed(seed)
        self.rng = self.sim.rng

    def reset(self, x0):
        x = self.sim.reset(x0)
        self.records.append({"tick": [self.tick], "x": [x.copy()], "utick": [], "u": []})
        return x

    def step(self, x, u, dt):
        rec = self.records[-1]
        rec["utick"].append(self.tick)
        rec["u"].append(np.array(u, dtype=float))
        for _ in range(int(round(dt / SUB))):
            x = self.sim.step(x, u, SUB)
            self.tick += 1
            rec["tick"].append(self.tick)
            rec["x"].append(x.copy())
        return x

    def log(self, i=0):
        """(t_state (n,) [s], X (n, 13), t_cmd (m,), U (m, 4), microsecond ticks of both)."""
        r = self.records[i]
        ts, tu = np.array(r["tick"]) * TICK_US, np.array(r["utick"]) * TICK_US
        return ts * 1e-6, np.array(r["x"]), tu * 1e-6, np.array(r["u"]), ts, tu


# ------------------------------------------------------------------------------------------------
# the three log writers (the tests' own, not nmpcgen's exporters)


def write_csv_log(path, t, X, tu, U, drop=()):
    cols = [c for c in logs.CSV_COLUMNS if c not in drop]
    k = np.searchsorted(tu, t + 1e-9, side="right") - 1
    with open(path, "w") as fh:
        fh.write(",".join(cols) + "\n")
        for i in range(len(t)):
            vals = dict(zip(logs.CSV_STATE[1:], X[i]))
            vals["t"] = t[i]
            last = i == len(t) - 1
            for j in range(4):
                vals[f"u{j}"] = "" if last else repr(float(U[k[i], j]))
            fh.write(",".join(str(vals[c]) if isinstance(vals[c], str) else repr(float(vals[c])) for c in cols) + "\n")
    return path


def ned(v):
    return v * np.array([1.0, -1.0, -1.0])


def write_px4_ulog(path, ts_us, X, tu_us, U, *, skip_topic=None, drop_field=None, edit=None, pwm=None):
    """vehicle_local_position / vehicle_attitude / vehicle_angular_velocity at the state rate and
    actuator_motors at the command rate, in PX4's NED / FRD frames.  ``edit(topic, rows)`` may
    spoil the rows of a topic."""
    p, v, w = ned(X[:, 0:3]), ned(X[:, 7:10]), ned(X[:, 10:13])
    q = X[:, 3:7] * np.array([1.0, 1.0, -1.0, -1.0])
    pos_fields = [("uint64_t", "timestamp")] + [
        ("float", f) for f in ("x", "y", "z", "vx", "vy", "vz") if f != drop_field
    ]
    pos_rows = [
        (int(t),)
        + tuple(float(c) for c, f in zip(np.r_[p[i], v[i]], ("x", "y", "z", "vx", "vy", "vz")) if f != drop_field)
        for i, t in enumerate(ts_us)
    ]
    topics = {
        "vehicle_local_position": (pos_fields, pos_rows),
        "vehicle_attitude": (
            [("uint64_t", "timestamp"), ("float[4]", "q")],
            [(int(t),) + tuple(map(float, q[i])) for i, t in enumerate(ts_us)],
        ),
        "vehicle_angular_velocity": (
            [("uint64_t", "timestamp"), ("float[3]", "xyz")],
            [(int(t),) + tuple(map(float, w[i])) for i, t in enumerate(ts_us)],
        ),
        "actuator_motors": (
            [("uint64_t", "timestamp"), ("float[12]", "control")],
            [(int(t),) + tuple(map(float, U[i])) + (float("nan"),) * 8 for i, t in enumerate(tu_us)],
        ),
    }
    if pwm is not None:  # actuator_outputs: PWM lo..hi, log motor j = rotor order.index(j)
        lo, hi, order = pwm
        topics.pop("actuator_motors")
        topics["actuator_outputs"] = (
            [("uint64_t", "timestamp"), ("float[16]", "output")],
            [
                (int(t),) + tuple(lo + (hi - lo) * U[i, order.index(j)] for j in range(4)) + (900.0,) * 12
                for i, t in enumerate(tu_us)
            ],
        )
    if skip_topic:
        topics.pop(skip_topic)
    if edit:
        for name in topics:
            topics[name] = (topics[name][0], edit(name, topics[name][1]))
    write_ulog(path, topics)
    return path


def write_bag(path, ts_us, X, tu_us, U, odom_topic="/odom", command_topic="/command"):
    """nav_msgs/Odometry (twist in the body frame, REP 147) and Float64MultiArray commands."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types
    msgs = []
    for i, t in enumerate(ts_us):
        x = X[i]
        vb = rotation_matrix(x[3:7]).T @ x[7:10]
        ns = int(t) * 1000
        odom = T["nav_msgs/msg/Odometry"](
            header=T["std_msgs/msg/Header"](
                stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9), frame_id="world"
            ),
            child_frame_id="body",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](
                pose=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=x[0], y=x[1], z=x[2]),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=x[4], y=x[5], z=x[6], w=x[3]),
                ),
                covariance=np.zeros(36),
            ),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](
                    linear=T["geometry_msgs/msg/Vector3"](x=vb[0], y=vb[1], z=vb[2]),
                    angular=T["geometry_msgs/msg/Vector3"](x=x[10], y=x[11], z=x[12]),
                ),
                covariance=np.zeros(36),
            ),
        )
        msgs.append((ns, 0, odom))
    for i, t in enumerate(tu_us):
        arr = T["std_msgs/msg/Float64MultiArray"](
            layout=T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0), data=np.asarray(U[i], dtype=np.float64)
        )
        msgs.append((int(t) * 1000, 1, arr))
    with Writer(path, version=8) as wr:
        conns = [
            wr.add_connection(odom_topic, "nav_msgs/msg/Odometry", typestore=store),
            wr.add_connection(command_topic, "std_msgs/msg/Float64MultiArray", typestore=store),
        ]
        for ns, c, msg in sorted(msgs, key=lambda m: (m[0], m[1])):
            wr.write(conns[c], ns, store.serialize_cdr(msg, conns[c].msgtype))
    return path


# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cfg():
    return load_config(QUAD)


@pytest.fixture(scope="module")
def nominal(cfg, gen_dir):
    return nmpcgen.load(nmpcgen.build(cfg.replace(name="imp_nom"), out_dir=gen_dir / "imp_nom"), threads=1)


@pytest.fixture(scope="module")
def flown(cfg, nominal):
    """600 control steps (12 s) of collect in the recording drag plant: collect's dataset and the log."""
    plant = RecordingPlant(cfg.airframe)
    ds = learn.collect(cfg, plant, samples=600, seed=4, solver=nominal, progress=False, speed_range=(2.0, 10.0))
    assert ds.provenance["restarts"] == 0 and len(plant.records) == 1
    return ds, plant


def true_residual(cfg, ds):
    """The plant's drag in the body frame of each sample's mid-step state (what the label estimates)."""
    sim = SimplifiedSim(cfg.airframe, force_torque_noise=False, motor_noise=False)
    mid = learn.midpoint_states(ds.x, ds.x_next)
    u = np.clip(ds.u, 0, 1)
    r = sim.derivative(mid, u)[:, 7:10] - nominal_dynamics(mid, u, cfg.airframe)[:, 7:10]
    return np.einsum("nji,nj->ni", rotation_matrix(mid[:, 3:7]), r)


def _rms(a):
    return np.sqrt(np.mean(a**2, axis=0))


@pytest.mark.parametrize("fmt", ["csv", "ulog", "rosbag2"])
def test_imported_labels_match_the_known_drag(tmp_path, cfg, flown, fmt, capsys):
    ds_c, plant = flown
    t, X, tu, U, ts_us, tu_us = plant.log()
    path = {
        "csv": lambda p: write_csv_log(p, t, X, tu, U),
        "ulog": lambda p: write_px4_ulog(p, ts_us, X, tu_us, U),
        "rosbag2": lambda p: write_bag(p, ts_us, X, tu_us, U),
    }[fmt](tmp_path / f"flight.{fmt}")
    out = tmp_path / "imported.npz"
    assert cli.main(["import", str(path), "--format", fmt, "--config", str(QUAD), "-o", str(out)]) == 0
    ds = learn.Dataset.load(out)
    assert len(ds) == len(ds_c) == 600  # the same steps on the same grid
    np.testing.assert_allclose(ds.u, ds_c.u, atol=1e-6)  # commands: exactly the flown ones (ULog: float32)
    np.testing.assert_allclose(ds.x[:, 0:3], ds_c.x[:, 0:3], atol=2e-4)
    truth = true_residual(cfg, ds)
    err = _rms(ds.y - truth)
    err_c = _rms(ds_c.y - true_residual(cfg, ds_c))
    scale = _rms(truth)
    print(
        f"\n  {fmt}: label RMS error vs the true drag {np.round(err, 4)} m/s² (collect's {np.round(err_c, 4)}; "
        f"drag RMS {np.round(scale, 3)}), max {np.round(np.abs(ds.y - truth).max(axis=0), 3)}"
    )
    assert np.all(err < np.array(LABEL_RMS_BOUND)), err
    assert np.all(err_c < 0.002)
    prov = ds.provenance
    assert prov["config"]["sha256"] == cfg.sha256() and prov["source"]["format"] == fmt
    assert prov["source"]["logs"][0]["file"] == str(path) and prov["source"]["logs"][0]["sha256"]
    assert prov["labels"]["pairing"] == "midpoint" and prov["plant"]["name"] == f"flight log ({fmt})"
    assert prov["source"]["logs"][0]["signals"]["position"]["rate_hz"] == pytest.approx(250.0)


def test_ulog_pwm_outputs_and_motor_order(tmp_path, cfg, flown):
    """actuator_outputs (PWM) instead of actuator_motors, with the motors in another order."""
    ds_c, plant = flown
    _, X, _, U, ts_us, tu_us = plant.log()
    path = write_px4_ulog(tmp_path / "pwm.ulg", ts_us, X, tu_us, U, pwm=(1100.0, 1900.0, [2, 0, 3, 1]))
    out = tmp_path / "pwm.npz"
    assert (
        cli.main(
            [
                "import",
                str(path),
                "--format",
                "ulog",
                "--config",
                str(QUAD),
                "-o",
                str(out),
                "--pwm-min",
                "1100",
                "--pwm-max",
                "1900",
                "--motors",
                "2,0,3,1",
            ]
        )
        == 0
    )
    ds = learn.Dataset.load(out)
    np.testing.assert_allclose(ds.u, ds_c.u, atol=1e-5)
    assert "actuator_outputs.output[2,0,3,1] (PWM 1100..1900 -> 0..1)" in json.dumps(ds.provenance)


def test_csv_without_velocity_differentiates_the_position(tmp_path, cfg, flown):
    ds_c, plant = flown
    t, X, tu, U, *_ = plant.log()
    path = write_csv_log(tmp_path / "nov.csv", t, X, tu, U, drop=("vx", "vy", "vz"))
    ds = logs.import_logs(cfg, [path], "csv")
    err = _rms(ds.x[:, 7:10] - ds_c.x[:, 7:10])
    print(f"\n  velocity from the position (Savitzky-Golay derivative): RMS error {np.round(err, 4)} m/s")
    assert np.all(err < 0.01)


@pytest.mark.slow  # trains two models; the import's labels are checked against the known drag in make test
def test_a_residual_from_the_imported_ulog_is_as_good_as_one_from_collect(tmp_path, cfg, nominal, gen_dir, capsys):
    """Same flights, two datasets: collect's labels and the ULog import's; a small MLP from each;
    both fly the circle in the drag plant."""
    plant = RecordingPlant(cfg.airframe)
    ds_c = learn.collect(cfg, plant, samples=2500, seed=1, solver=nominal, progress=False)
    data_c = ds_c.save(tmp_path / "collect.npz")
    for i in range(len(plant.records)):  # one log per continuous flight
        *_, ts_us, tu_us = plant.log(i)
        write_px4_ulog(tmp_path / f"flight{i}.ulg", ts_us, plant.log(i)[1], tu_us, plant.log(i)[3])
    data_u = tmp_path / "ulog.npz"
    assert (
        cli.main(
            [
                "import",
                *[str(tmp_path / f"flight{i}.ulg") for i in range(len(plant.records))],
                "--format",
                "ulog",
                "--config",
                str(QUAD),
                "-o",
                str(data_u),
            ]
        )
        == 0
    )
    models = {}
    for name, data in (("collect", data_c), ("ulog", data_u)):
        models[name] = tmp_path / f"{name}.pt"
        assert (
            cli.main(
                [
                    "train",
                    str(data),
                    "--layers",
                    "2",
                    "--width",
                    "16",
                    "--lr",
                    "3e-3",
                    "--max-epochs",
                    "40",
                    "--patience",
                    "8",
                    "-o",
                    str(models[name]),
                    "--no-progress",
                ]
            )
            == 0
        )
    traj = tr.circle(v_max=6.0, heading="zero_rate")
    drag = SimplifiedSim(cfg.airframe, force_torque_noise=False, motor_noise=False)
    err = {"nominal": fly(nominal, drag, traj, duration=7.0).mean_error}
    for name, path in models.items():
        s = nmpcgen.load(nmpcgen.build(cfg.replace(name=f"imp_{name}"), path, gen_dir / f"imp_{name}"), threads=1)
        f = fly(s, drag, traj, duration=7.0)
        assert f.failures == 0
        err[name] = f.mean_error
    red = {k: 1.0 - err[k] / err["nominal"] for k in models}
    print(
        f"\n  circle 6 m/s, 7 s, drag plant, mean Euclidean error: nominal {1e3 * err['nominal']:.1f} mm, "
        f"collect-trained {1e3 * err['collect']:.1f} mm ({100 * red['collect']:.1f} % less), ULog-trained "
        f"{1e3 * err['ulog']:.1f} mm ({100 * red['ulog']:.1f} % less); ratio {red['ulog'] / red['collect']:.3f}"
    )
    assert red["collect"] > 0.5
    assert red["ulog"] >= 0.8 * red["collect"]


# ------------------------------------------------------------------------------------------------
# bad logs: a clear error naming the file and the field, exit 2, no dataset written


def _spoil(topic_name, how):
    def edit(name, rows):
        if name != topic_name:
            return rows
        rows = list(rows)
        if how == "duplicate":
            rows[10] = (rows[9][0],) + rows[10][1:]
        elif how == "backwards":
            rows[10], rows[11] = rows[11], rows[10]
        elif how == "nan":
            rows[20] = rows[20][:1] + (float("nan"),) + rows[20][2:]
        elif how == "slow":
            rows = rows[::6]  # 41.7 Hz < 50 Hz
        return rows

    return edit


@pytest.mark.parametrize(
    "case,expect",
    [
        ("missing_topic", "topic 'vehicle_angular_velocity' missing; expected it (found: actuator_motors"),
        ("missing_field", "topic 'vehicle_local_position' lacks field(s) vy"),
        ("duplicate", "vehicle_attitude.q: duplicate timestamp t = 0.036000 s (samples 9 and 10)"),
        ("backwards", "vehicle_attitude.q: timestamps go back from t = 0.044000 s to 0.040000 s"),
        ("nan", "vehicle_attitude.q: non-finite value [nan"),
        (
            "slow",
            "vehicle_attitude.q: logged at 41.7 Hz (median interval 24.00 ms); expected at least the control rate 50.0 Hz",
        ),
        ("truncated", "truncated: the message at byte"),
        ("short", "expected at least 10 control periods"),
        ("not_ulog", "not a ULog file"),
    ],
)
def test_bad_ulogs(tmp_path, flown, capsys, case, expect):
    _, plant = flown
    _, X, _, U, ts_us, tu_us = plant.log()
    path = tmp_path / "bad.ulg"
    kw = {"missing_topic": dict(skip_topic="vehicle_angular_velocity"), "missing_field": dict(drop_field="vy")}.get(
        case, {}
    )
    if case in ("duplicate", "backwards", "nan", "slow"):
        kw = dict(edit=_spoil("vehicle_attitude", case))
    if case == "short":
        ts_us, X, tu_us, U = ts_us[:30], X[:30], tu_us[:6], U[:6]
    write_px4_ulog(path, ts_us, X, tu_us, U, **kw)
    if case == "truncated":
        path.write_bytes(path.read_bytes()[:-7])
    if case == "not_ulog":
        path.write_bytes(b"PK\x03\x04 not a log")
    out = tmp_path / "never.npz"
    assert cli.main(["import", str(path), "--format", "ulog", "--config", str(QUAD), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"log {path}" in err and expect in err, err
    assert not out.exists() and not Path(str(out) + ".tmp").exists()


def test_bad_bags_and_csvs(tmp_path, flown, capsys):
    _, plant = flown
    t, X, tu, U, ts_us, tu_us = plant.log()
    out = tmp_path / "never.npz"

    def run(path, fmt, *extra):
        rc = cli.main(["import", str(path), "--format", fmt, "--config", str(QUAD), "-o", str(out), *extra])
        err = capsys.readouterr().err
        assert rc == 2 and f"log {path}" in err and not out.exists(), err
        return err

    bag = write_bag(tmp_path / "bag", ts_us[:200], X[:200], tu_us[:40], U[:40])
    err = run(bag, "rosbag2", "--command-topic", "/motors")
    assert (
        "topic '/motors' missing; expected a std_msgs/msg/Float32MultiArray or std_msgs/msg/Float64MultiArray"
        " topic (found: /command (std_msgs/msg/Float64MultiArray), /odom (nav_msgs/msg/Odometry))" in err
    ), err
    assert "topic '/command' is std_msgs/msg/Float64MultiArray; expected nav_msgs/msg/Odometry" in run(
        bag, "rosbag2", "--odom-topic", "/command"
    )
    db = next(bag.glob("*.db3"))
    db.write_bytes(db.read_bytes()[: db.stat().st_size // 3])
    assert "not a readable ROS 2 bag" in run(bag, "rosbag2")
    assert "not found" in run(tmp_path / "nothing", "rosbag2")
    (tmp_path / "empty_dir").mkdir()
    assert "no metadata.yaml in it; expected a ROS 2 bag folder" in run(tmp_path / "empty_dir", "rosbag2")

    good = write_csv_log(tmp_path / "ok.csv", t[:100], X[:100], tu, U)
    lines = good.read_text().splitlines()
    cut = tmp_path / "cut.csv"
    cut.write_text("\n".join(lines[:-1]) + "\n" + lines[-1][:20])
    assert "row 101 has 2 fields; expected 18" in run(cut, "csv") and "(a truncated file?)" in run(cut, "csv")
    nocol = tmp_path / "nocol.csv"
    nocol.write_text("\n".join(",".join(r.split(",")[:-1]) for r in lines))
    assert "missing column(s) u3" in run(nocol, "csv")
    nan = tmp_path / "nan.csv"
    nan.write_text("\n".join(lines[:5] + [lines[5].replace(lines[5].split(",")[2], "nan", 1)] + lines[6:]))
    assert "columns x,y,z: non-finite value" in run(nan, "csv")
    slow = tmp_path / "slow.csv"
    slow.write_text("\n".join([lines[0]] + lines[1::6]))
    assert "logged at 41.7 Hz" in run(slow, "csv")
    assert "--control-dt 0.03 s must divide the config's node spacing 0.1 s" in run(good, "csv", "--control-dt", "0.03")
    # the config is needed: labels are in its residual's output space
    assert cli.main(["import", str(good), "--format", "csv", "-o", str(out)]) == 2
    assert "give --config" in capsys.readouterr().err and not out.exists()
