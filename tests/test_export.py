"""Flight logs out: Flight.to_csv / to_rosbag2 (eval and demo --log-csv / --log-bag), read back
by rosbags and by nmpcgen import."""

import csv
from pathlib import Path

import numpy as np
import pytest

import nmpcgen
from nmpcgen import cli
from nmpcgen.lab import learn, logs
from nmpcgen.lab import trajectories as tr
from nmpcgen.config import load_config
from nmpcgen.lab.experiment import fly
from nmpcgen.lab.sim import SimplifiedSim, rotation_matrix

ROOT = Path(__file__).resolve().parents[1]
QUAD = ROOT / "configs" / "quad_paper.toml"


@pytest.fixture(scope="module")
def flight(gen_dir):
    cfg = load_config(QUAD)
    solver = nmpcgen.load(nmpcgen.build(cfg.replace(name="export"), out_dir=gen_dir / "export"), threads=1)
    return fly(solver, SimplifiedSim(cfg.airframe, seed=3), tr.circle(v_avg=2.0, heading="zero_rate"), duration=2.0)


def test_flight_to_csv_and_back(tmp_path, flight):
    f = flight
    path = f.to_csv(tmp_path / "flight.csv")
    with open(path) as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == list(logs.CSV_COLUMNS) + list(logs.CSV_EXPORT_EXTRA)
    assert len(rows) == len(f.x) + 1 == 102
    col = {h: i for i, h in enumerate(rows[0])}
    np.testing.assert_array_equal([float(r[col["x"]]) for r in rows[1:]], f.x[:, 0])
    np.testing.assert_array_equal([float(r[col["u2"]]) for r in rows[1:-1]], f.u[:, 2])
    np.testing.assert_array_equal([float(r[col["ref_qw"]]) for r in rows[1:]], f.x_ref[:, 3])
    np.testing.assert_array_equal([float(r[col["ref_u0"]]) for r in rows[1:-1]], f.u_ref[:, 0])
    assert [int(r[col["status"]]) for r in rows[1:-1]] == f.status.tolist() == [0] * 100
    np.testing.assert_array_equal([float(r[col["step_us"]]) for r in rows[1:-1]], f.step_us)
    assert rows[-1][col["u0"]] == "" and rows[-1][col["status"]] == ""
    # nmpcgen import reads it back: the flown commands and (smoothed) states
    ds = logs.import_logs(load_config(QUAD), [path], "csv")
    assert len(ds) == 100
    np.testing.assert_allclose(ds.u, f.u, atol=1e-12)
    np.testing.assert_allclose(ds.x[:, 0:3], f.x[:-1, 0:3], atol=2e-3)


def test_flight_to_rosbag2_and_back(tmp_path, flight, capsys):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    f = flight
    bag = f.to_rosbag2(tmp_path / "bag", start_ns=1_700_000_000 * 10**9)
    store = get_typestore(Stores.ROS2_HUMBLE)
    with Reader(bag) as r:
        counts = {c.topic: c.msgcount for c in r.connections}
        types = {c.topic: c.msgtype for c in r.connections}
        assert types == {k: v[0] for k, v in logs.BAG_TOPICS.items()}
        assert counts == {
            "/nmpcgen/odometry": 101,
            "/nmpcgen/reference": 101,
            "/nmpcgen/command": 100,
            "/nmpcgen/reference_command": 100,
            "/nmpcgen/solver": 100,
        }
        conn = next(c for c in r.connections if c.topic == "/nmpcgen/odometry")
        msgs = [(t, store.deserialize_cdr(raw, conn.msgtype)) for _, t, raw in r.messages(connections=[conn])]
    t, m = msgs[40]
    x = f.x[40]
    assert t == 1_700_000_000 * 10**9 + round(f.t[40] * 1e9) and m.header.stamp.sec == 1_700_000_000
    assert (m.header.frame_id, m.child_frame_id) == ("world", "body")
    assert m.pose.pose.position.x == x[0] and m.pose.pose.orientation.w == x[3]
    vb = rotation_matrix(x[3:7]).T @ x[7:10]
    assert m.twist.twist.linear.y == pytest.approx(vb[1]) and m.twist.twist.angular.z == x[12]
    out = tmp_path / "back.npz"
    assert (
        cli.main(
            [
                "import",
                str(bag),
                "--format",
                "rosbag2",
                "--odom-topic",
                "/nmpcgen/odometry",
                "--command-topic",
                "/nmpcgen/command",
                "--config",
                str(QUAD),
                "-o",
                str(out),
            ]
        )
        == 0
    )
    ds = learn.Dataset.load(out)
    np.testing.assert_allclose(ds.u, f.u, atol=1e-12)
    np.testing.assert_allclose(ds.x[:, 7:10], f.x[:-1, 7:10], atol=2e-2)  # twist: body -> world
    with pytest.raises(nmpcgen.ConfigError, match="exists; a flight log is written to a new folder"):
        f.to_rosbag2(bag)


def test_demo_writes_its_flight(tmp_path, capsys):
    csv_path, bag = tmp_path / "demo.csv", tmp_path / "demo_bag"
    rc = cli.main(["demo", "-o", str(tmp_path / "demo"), "--log-csv", str(csv_path), "--log-bag", str(bag)])
    assert rc == 0
    out = capsys.readouterr().out
    assert f"flight log (CSV): {csv_path}" in out and f"flight log (ROS 2 bag): {bag}" in out
    ds = logs.import_logs(load_config(QUAD), [csv_path], "csv")
    ds2 = logs.import_logs(
        load_config(QUAD), [bag], "rosbag2", odom_topic="/nmpcgen/odometry", command_topic="/nmpcgen/command"
    )
    assert len(ds) == len(ds2) >= 500  # the lemniscate at 3 m/s: 10.2 s, 510 steps
    np.testing.assert_allclose(ds.u, ds2.u)
