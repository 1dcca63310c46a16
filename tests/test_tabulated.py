"""Tabulated references from CSV (nmpcgen.tabulated, nmpcgen eval --trajectory)."""

import json

import numpy as np
import pytest

from nmpcgen import cli
from nmpcgen.lab import trajectories as tr
from nmpcgen.lab.sim import nominal_dynamics, rotation_matrix
from nmpcgen.lab.tabulated import TabulatedTrajectory, read_trajectory_csv


def write_csv(path, cols: dict, header=None):
    header = header or list(cols)
    rows = np.stack([cols[h] for h in header], axis=1)
    path.write_text(
        "# a comment line\n"
        + ",".join(header)
        + "\n"
        + "\n".join(",".join(f"{v:.12g}" for v in r) for r in rows)
        + "\n"
    )
    return path


def circle_table(dt=0.02, v_avg=3.0, with_v=False, with_a=False, t0=0.0):
    c = tr.circle(v_avg=v_avg, heading="zero_rate")
    t = np.arange(0.0, c.duration, dt)
    d = c.flat_outputs(t)
    cols = {"t": t + t0, "x": d[0][:, 0], "y": d[0][:, 1], "z": d[0][:, 2]}
    if with_v:
        cols.update(vx=d[1][:, 0], vy=d[1][:, 1], vz=d[1][:, 2])
    if with_a:
        cols.update(ax=d[2][:, 0], ay=d[2][:, 1], az=d[2][:, 2])
    return c, cols


@pytest.mark.parametrize(
    "with_v,with_a,tol_x,tol_u", [(False, False, 1e-3, 1e-3), (True, False, 1e-3, 1e-3), (True, True, 5e-4, 5e-4)]
)
def test_a_tabulated_circle_reproduces_the_analytic_reference(tmp_path, with_v, with_a, tol_x, tol_u):
    """50 Hz samples of the 3 m/s circle, read back: every state and input of the reference
    (attitude, body rates and rotor thrusts from flatness) within 1e-3 of the analytic one."""
    c, cols = circle_table(with_v=with_v, with_a=with_a, t0=100.0)  # the time is shifted to start at 0
    traj = read_trajectory_csv(write_csv(tmp_path / "c.csv", cols))
    assert traj.t0 == 100.0 and traj.duration == pytest.approx(cols["t"][-1] - 100.0)
    tt = np.linspace(0.3, traj.duration - 0.3, 401)
    X1, U1 = c.sample_times(tt)
    X2, U2 = traj.sample_times(tt)
    err_x, err_u = np.abs(X1 - X2).max(), np.abs(U1 - U2).max()
    print(f"\n  v={with_v} a={with_a}: max state error {err_x:.2e}, max input error {err_u:.2e}")
    assert err_x < tol_x and err_u < tol_u


def test_yaw_column_sets_the_heading_and_the_inputs_fly_the_path(tmp_path):
    c, cols = circle_table(v_avg=2.0, with_v=True)
    t = cols["t"]
    cols["yaw"] = 0.4 * np.sin(0.5 * t) + 3.0 * (t > 5) * 2 * np.pi  # a 2 pi jump: unwrapped
    traj = read_trajectory_csv(write_csv(tmp_path / "y.csv", cols))
    tt = t[25:-25:3] + 0.01  # between the samples: jerk and snap are those of each piece
    X, U = traj.sample_times(tt)
    R = rotation_matrix(X[:, 3:7])
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    np.testing.assert_allclose(np.angle(np.exp(1j * (yaw - 0.4 * np.sin(0.5 * tt)))), 0.0, atol=1e-9)
    # the nominal model driven by the reference inputs has the reference's acceleration and body rate changes
    xdot = nominal_dynamics(X, U)
    acc = traj.flat_outputs(tt)[2]
    np.testing.assert_allclose(xdot[:, 7:10], acc, atol=1e-8)
    h = 1e-5
    w_fd = (traj.sample_times(tt + h)[0][:, 10:13] - traj.sample_times(tt - h)[0][:, 10:13]) / (2 * h)
    np.testing.assert_allclose(xdot[:, 10:13], w_fd, atol=2e-3)
    # and the quaternion moves with the body rates: q' = 1/2 q (0, w)
    q_fd = (traj.sample_times(tt + h)[0][:, 3:7] - traj.sample_times(tt - h)[0][:, 3:7]) / (2 * h)
    np.testing.assert_allclose(xdot[:, 3:7], q_fd, atol=1e-4)


def test_yaw_zero_column_equals_the_yaw0_heading(tmp_path):
    c = tr.circle(v_avg=2.0, heading="yaw0")
    t = np.arange(0.0, c.duration, 0.02)
    d = c.flat_outputs(t)
    traj = TabulatedTrajectory(t, d[0], d[1], d[2], yaw=np.zeros(len(t)))
    tt = t[10:-10]
    X1, U1 = c.sample_times(tt)
    X2, U2 = traj.sample_times(tt)
    assert np.abs(X1 - X2).max() < 1e-3 and np.abs(U1 - U2).max() < 1e-3


def test_eval_flies_a_csv_trajectory(tmp_path, capsys):
    _, cols = circle_table(v_avg=2.0)
    path = write_csv(tmp_path / "my_track.csv", cols)
    out = tmp_path / "cell.json"
    assert (
        cli.main(
            [
                "eval",
                "--model",
                "nominal",
                "--trajectory",
                str(path),
                "--duration",
                "3",
                "--work",
                str(tmp_path / "w"),
                "--json",
                str(out),
                "--md",
                str(tmp_path / "cell.md"),
                "--log-csv",
                str(tmp_path / "logs"),
                "--log-bag",
                str(tmp_path / "bags"),
                "--no-progress",
            ]
        )
        == 0
    )
    # the flight as logs (nmpcgen.logs): one CSV and one bag folder per flight
    stem = f"eval_nominal_my_track.csv_{json.loads(out.read_text())['cells'][0]['speed']:g}"
    assert (tmp_path / "logs" / f"{stem}.csv").is_file()
    assert (tmp_path / "bags" / stem / "metadata.yaml").is_file()
    data = json.loads(out.read_text())
    (cell,) = data["cells"]
    assert cell["track"] == "my_track.csv" and 5.0 < cell["mean_error_mm"] < 300.0
    assert cell["speed"] == pytest.approx(2.0, abs=0.05) and cell["v_avg"] == pytest.approx(2.0, abs=0.05)
    assert data["meta"]["trajectory"]["columns"] == ["t", "x", "y", "z"]
    md = (tmp_path / "cell.md").read_text()
    assert "my_track.csv" in md
    # the error measures are named: in the tables' headings and the JSON's metrics
    assert "## Mean Euclidean position error [mm]" in md
    assert "## RMSE (root mean square) of the Euclidean position error [mm]" in md
    assert data["metrics"]["mean_error_mm"].startswith("mean Euclidean position error")
    assert data["metrics"]["rmse_mm"].startswith("root mean square of the Euclidean position error")
    assert cell["rmse_mm"] >= cell["mean_error_mm"]
    assert "Nominal my_track.csv" in capsys.readouterr().out.replace("  ", " ")


def _bad(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "name,text,expect",
    [
        ("nopos.csv", "t,x,y\n" + "".join(f"{i},0,0\n" for i in range(8)), "missing column(s) z"),
        (
            "back.csv",
            "t,x,y,z\n" + "".join(f"{t},0,0,1\n" for t in (0, 1, 2, 3, 2.5, 4, 5, 6)),
            "column 't': time must increase strictly, but row 6 has t = 2.5 after t = 3.0",
        ),
        ("dup.csv", "t,x,y,z\n" + "".join(f"{t},0,0,1\n" for t in (0, 1, 1, 2, 3, 4, 5)), "t = 1.0 after t = 1.0"),
        (
            "nan.csv",
            "t,x,y,z\n" + "".join(f"{i},{'nan' if i == 3 else 0},0,1\n" for i in range(8)),
            "row 5, column 'x': expected a finite number, got 'nan'",
        ),
        (
            "word.csv",
            "t,x,y,z\n" + "".join(f"{i},0,{'up' if i == 2 else 0},1\n" for i in range(8)),
            "row 4, column 'y': expected a number, got 'up'",
        ),
        ("few.csv", "t,x,y,z\n" + "".join(f"{i},0,0,1\n" for i in range(4)), "4 samples; expected at least 6"),
        ("extra.csv", "t,x,y,z,speed\n" + "".join(f"{i},0,0,1,0\n" for i in range(8)), "unknown column(s) 'speed'"),
        (
            "partv.csv",
            "t,x,y,z,vx\n" + "".join(f"{i},0,0,1,0\n" for i in range(8)),
            "column(s) vy, vz missing; give all of vx, vy, vz or none",
        ),
        ("short.csv", "t,x,y,z\n0,0,0,1\n1,0,0\n", "row 3 has 3 fields; expected 4"),
        ("empty.csv", "", "empty; expected a header row"),
    ],
)
def test_bad_trajectory_files_name_file_and_field(tmp_path, capsys, name, text, expect):
    path = _bad(tmp_path, name, text)
    rc = cli.main(
        ["eval", "--model", "nominal", "--trajectory", str(path), "--work", str(tmp_path / "w"), "--no-progress"]
    )
    err = capsys.readouterr().err
    assert rc == 2 and expect in err and str(path) in err, err
    assert not (tmp_path / "w").exists()  # nothing built or written


def test_trajectory_excludes_the_table_options(tmp_path, capsys):
    _, cols = circle_table()
    path = write_csv(tmp_path / "c.csv", cols)
    for extra in (["--table"], ["--track", "circle"], ["--speed", "3"]):
        assert cli.main(["eval", "--model", "nominal", "--trajectory", str(path), *extra]) == 2
        assert "--trajectory flies the one reference" in capsys.readouterr().err
    assert cli.main(["eval", "--model", "nominal", "--trajectory", str(tmp_path / "none.csv")]) == 2
    assert "none.csv: file not found" in capsys.readouterr().err
