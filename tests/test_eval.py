"""The closed-loop evaluation (nmpcgen.lab.evaluate, ``nmpcgen eval``)."""

import json

import numpy as np
import pytest
import torch

from nmpcgen import cli
from nmpcgen.lab import evaluate
from nmpcgen.config import Config
from nmpcgen.lab.sim import SimplifiedSim, nominal_dynamics, rotation_matrix

torch.set_num_threads(1)


def test_speed_labels():
    """'paper': the paper's code's nominal v_max (alpha = 0.25 v_max / r, 2 s coasting); 'peak':
    the true peak path speed."""
    c = evaluate.reference("circle", 7.0)
    assert abs(c.duration - 12.0) < 1e-9 and abs(c.profile.alpha * c.radius - 0.25 * 7.0) < 1e-12
    assert abs(c.peak_speed() - 0.25 * (3 + 4 / np.pi) * 7.0) < 1e-6  # 1.07 v_max
    lem = evaluate.reference("lemniscate", 12.0)
    assert lem.peak_speed() > 1.4 * 12.0
    assert abs(evaluate.reference("circle", 7.0, "peak").peak_speed() - 7.0) < 1e-6
    assert evaluate.reference("circle", 2.0).heading == "zero_rate"
    with pytest.raises(evaluate.ConfigError, match="track"):
        evaluate.reference("square", 2.0)


def _random_states(rng, n, v_max):
    """n quadrotor states: random attitudes, world velocities uniform in [-v_max, v_max]."""
    x = np.zeros((n, 13))
    q = rng.normal(size=(n, 4))
    x[:, 3:7] = q / np.linalg.norm(q, axis=1, keepdims=True)
    x[:, 7:10] = rng.uniform(-v_max, v_max, size=(n, 3))
    return x


def test_perfect_residual_is_the_simulators_disturbance():
    cfg = Config()
    sim = SimplifiedSim(cfg.airframe)
    perfect = evaluate.perfect_model(cfg, sim)
    rng = np.random.default_rng(0)
    n = 50
    x = _random_states(rng, n, 10.0)
    u = rng.uniform(0.1, 0.6, size=(n, 4))
    R = rotation_matrix(x[:, 3:7])
    vb = np.einsum("nji,nj->ni", R, x[:, 7:10])
    y = perfect(torch.tensor(np.hstack([vb, u]))).numpy()
    # drag: the simulator's deterministic derivative minus the nominal one, in the body frame
    drag_world = sim.derivative(x, u)[:, 7:10] - nominal_dynamics(x, u)[:, 7:10]
    loss_world = np.einsum(
        "nij,nj->ni",
        R,
        np.hstack(
            [
                np.zeros((n, 2)),
                y[:, 2:3] - (-(np.array(sim.drag_quadratic[2]) * np.abs(vb[:, 2:3]) + sim.drag_linear[2]) * vb[:, 2:3]),
            ]
        ),
    )
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R, y[:, 0:3]) - loss_world, drag_world, atol=1e-9)
    # motor loss: the mean of what the simulator's motor noise takes off each command
    u0 = np.array([0.2, 0.35, 0.5, 0.65])
    sim.seed(1)
    sim.step(np.r_[0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0.0], u0, 10.0)  # 20000 substeps
    mean_loss = (u0 - sim.last_disturbances.u_applied).mean(axis=0)
    expected = evaluate.MOTOR_LOSS_GAIN * (u0 / evaluate.MOTOR_LOSS_SCALE) ** 2
    np.testing.assert_allclose(mean_loss, expected, atol=5e-4)
    z = torch.tensor(np.r_[0.0, 0.0, 0.0, u0][None])
    ypred = perfect(z).numpy()[0]
    thrust_loss = cfg.airframe.max_thrust * expected
    assert abs(ypred[2] + thrust_loss.sum() / cfg.airframe.mass) < 1e-12
    tau = np.array([cfg.airframe.rotor_y, [-r for r in cfg.airframe.rotor_x], cfg.airframe.yaw_coeff]) @ thrust_loss
    np.testing.assert_allclose(ypred[3:], -tau / np.array(cfg.airframe.inertia), atol=1e-12)


@pytest.mark.slow  # trains and flies the reduced table; test_installed runs nmpcgen eval from the wheel
def test_reduced_table_runs_and_writes(tmp_path, configs_dir):
    out = tmp_path / "results"
    rc = cli.main(
        [
            "eval",
            "--table",
            "--model",
            "nominal,perfect,exact",
            "--track",
            "circle",
            "--speed",
            "4.5",
            "--duration",
            "3",
            "--out",
            str(out),
            "--work",
            str(tmp_path / "work"),
            "--no-progress",
            "--config",
            str(configs_dir / "quad_paper.toml"),
        ]
    )
    assert rc == 0
    md = (out / "eval.md").read_text()
    data = json.loads((out / "eval.json").read_text())
    assert (out / "eval_circle.png").stat().st_size > 5000
    assert "| Nominal |" in md and "| Perfect |" in md and "| Exact |" in md and "circle 4.5" in md
    assert "## Notes" in md
    cells = {c["model"]: c for c in data["cells"]}
    assert set(cells) == {"nominal", "perfect", "exact"}
    for c in cells.values():
        assert c["track"] == "circle" and c["speed"] == 4.5 and c["failures"] == 0
        assert abs(c["duration_s"] - 3.0) < 1e-9
        for k in ("mean_error_mm", "rmse_mm", "step_mean_ms", "step_max_ms", "v_avg", "v_peak"):
            assert np.isfinite(c[k]) and c[k] >= 0
    # Perfect (the paper's): the nominal controller in the disturbance-free plant; Exact: the exact
    # disturbance model in the disturbed plant; both far below Nominal, Perfect below Exact
    assert cells["exact"]["mean_error_mm"] < 0.2 * cells["nominal"]["mean_error_mm"]
    assert cells["perfect"]["mean_error_mm"] < 0.5 * cells["exact"]["mean_error_mm"]
    assert data["meta"]["speed_def"] == "paper"
    models = data["meta"]["models"]
    assert models["exact"]["residual"]["inputs"] == ["v_body", "u"]
    assert models["exact"]["plant"]["spec"] == "simplified" and models["exact"]["plant"]["name"] == "SimplifiedSim"
    assert "drag=True" in models["exact"]["plant"]["repr"] and "drag=False" in models["perfect"]["plant"]["repr"]
    assert models["perfect"]["path"] is None and models["perfect"]["plant"]["spec"] == "perfect"
    assert data["meta"]["plant"]["spec"] == "simplified"
    assert any("Exact on the circle at 4.5" in t["check"] for t in data["targets"])


def test_single_configuration(tmp_path, capsys):
    path = tmp_path / "cell.json"
    rc = cli.main(
        [
            "eval",
            "--model",
            "nominal",
            "--track",
            "lemniscate",
            "--speed",
            "2",
            "--duration",
            "2",
            "--work",
            str(tmp_path / "work"),
            "--json",
            str(path),
            "--no-progress",
        ]
    )
    assert rc == 0
    assert "Nominal lemniscate" in capsys.readouterr().out
    (cell,) = json.loads(path.read_text())["cells"]
    assert cell["model"] == "nominal" and cell["speed"] == 2.0 and cell["mean_error_mm"] > 1.0


def test_c_exact_row_flies_beside_taylor(tmp_path, capsys):
    """NAME@BACKEND: the same network flown with a solver of another backend (the table's N-3-32 (c-exact)
    row); a backend that needs a network refuses a model without one, an unknown backend is named."""
    import models as test_models

    net = test_models.save(test_models.tanh_mlp(3, 3, width=8, layers=1, seed=3, output_scale=0.5), tmp_path / "net.pt")
    out = tmp_path / "results"
    args = ["eval", "--table", "--track", "circle", "--speed", "4.5", "--duration", "2", "--no-progress"]
    args += ["--out", str(out), "--work", str(tmp_path / "work"), "--model", f"{net},{net}@c-exact"]
    assert cli.main(args) == 0
    data = json.loads((out / "eval.json").read_text())
    cells = {c["model"]: c for c in data["cells"]}
    assert set(cells) == {"net", "net@c-exact"} and all(c["failures"] == 0 for c in cells.values())
    assert data["meta"]["models"]["net@c-exact"]["backend"] == "c-exact"
    assert (tmp_path / "work" / "solvers" / "ev_net_c_exact" / "ev_net_c_exact_mlp.c").is_file()
    # the same network, an exact linearisation instead of the Taylor slots: close, not the same flight
    a, b = cells["net"]["mean_error_mm"], cells["net@c-exact"]["mean_error_mm"]
    assert a != b and abs(a - b) < 0.2 * a
    md = (out / "eval.md").read_text()
    assert "| net (c-exact) |" in md and "`c-exact`" in md
    assert evaluate.display_name("n3_32@c-exact") == "N-3-32 (c-exact)"
    assert "n3_32@c-exact" in evaluate.TABLE_MODELS
    capsys.readouterr()
    for bad, word in (("nominal@c-exact", "has none"), (f"{net}@nope", "unknown backend 'nope'")):
        assert cli.main(["eval", "--model", bad, "--work", str(tmp_path / "work"), "--no-progress"]) == 2
        assert word in capsys.readouterr().err


def test_bad_arguments(tmp_path, capsys):
    assert cli.main(["eval", "--model", "no_such_model", "--work", str(tmp_path)]) == 2
    assert "no_such_model" in capsys.readouterr().err
    assert cli.main(["eval", "--model", str(tmp_path / "missing.pt"), "--work", str(tmp_path)]) == 3
    with pytest.raises(SystemExit) as exc:
        cli.main(["eval", "--model", "nominal", "--track", "square"])
    assert exc.value.code == 2
    assert cli.main(["eval", "--model", "nominal", "--speed", "fast", "--work", str(tmp_path)]) == 2
    assert cli.main(["eval", "--model", "nominal", "--jobs", "0", "--work", str(tmp_path)]) == 2
    assert "jobs" in capsys.readouterr().err


def _cell(model, track, speed, err):
    return evaluate.Cell(
        model=model,
        track=track,
        speed=speed,
        v_avg=speed / 2,
        v_peak=speed,
        duration_s=12.0,
        mean_error_mm=err,
        rmse_mm=1.2 * err,
        max_error_mm=3 * err,
        step_mean_ms=0.3,
        step_median_ms=0.25,
        step_max_ms=1.0,
        network_mean_ms=0.1,
        failures=0,
        seed=1,
    )


def test_markdown_layout_and_target_checks():
    cells = []
    for t in evaluate.TRACKS:
        for s in evaluate.SPEEDS:
            cells += [
                _cell("nominal", t, s, 30 * s),
                _cell("perfect", t, s, 1.0),
                _cell("gp20", t, s, 10.0),
                _cell("n3_32", t, s, 5.0 if s < 12 else 11.0),
            ]
    md = evaluate.markdown(cells, {"notes": ["a note"], "wall_s": 1.0})
    header = next(line for line in md.splitlines() if line.startswith("| model |"))
    assert header.count("|") == 15 + 1  # model, 10 speeds, 4 step columns
    assert "| N-3-32 |" in md and "| GP-20 |" in md and "n/a" in md and "- a note" in md
    checks = {c.target: c.ok for c in evaluate.target_checks(cells)}
    assert any("N-3-32 on the circle at 12" in t and ok for t, ok in checks.items())
    assert any("N-3-32 <= GP-20 on the circle at 12" in t and not ok for t, ok in checks.items())
    assert all(ok for t, ok in checks.items() if t.startswith("Perfect"))
    assert evaluate.display_name("n5_128") == "N-5-128" and evaluate.display_name("gp20") == "GP-20"
    margin = evaluate.gp_margin(cells)
    assert margin["model"] == "n3_32" and margin["speed"] == 12.0 and abs(margin["mm"] + 1.0) < 1e-12
    assert "trail GP-20 by up to 1.000 mm" in evaluate._margin_note({"gp20_margin": margin})
    assert evaluate.gp_margin([c for c in cells if c.model != "gp20"]) is None
    timed = evaluate.markdown(
        cells,
        {
            "notes": [],
            "wall_s": 9.0,
            "train_processes": 2,
            "flight_s": 2.0,
            "timings": {"train_n3_32_s": 3.0, "train_gp20_s": 4.0, "train_wall_s": 4.6},
        },
    )
    assert "(training 7 s of model time in 5 s wall in 2 processes, building and flying 2 s)" in timed


def test_trained_models_are_stale_after_a_recipe_change(tmp_path):
    """A model in the work folder is trained again when its report records another label pairing
    or training recipe than the current one."""
    from nmpcgen.lab import learn

    cfg = Config()
    ev = evaluate.Evaluation(cfg, tmp_path, progress=False, log=lambda s: None)
    assert ev.loss_weights == evaluate.LOSS_WEIGHTS[("a_body",)]  # "auto" for the a_body residual
    good = {
        "config_sha256": ev.mlp_cfg.sha256(),
        "max_epochs": evaluate.MAX_EPOCHS,
        "patience": 50,
        "seed": 0,
        "average": learn.AVERAGE,
        "criterion": "geomean",
        "label_pairing": learn.LABEL_PAIRING,
        "loss_weights": list(ev.loss_weights),
    }
    path = tmp_path / "r.json"

    def stale(**change):
        report = {k: v for k, v in {**good, **change}.items() if v is not ...}
        path.write_text(json.dumps(report))
        return ev._stale(path, None)

    assert not stale()
    assert stale(label_pairing=...)  # a report from before the midpoint pairing
    assert stale(label_pairing="start")
    assert stale(average=None) and stale(criterion="mean") and stale(patience=10)
    assert stale(loss_weights=None) and stale(loss_weights=[1.0, 1.0, 1.0])  # equal weights: another recipe
    assert stale(config_sha256=cfg.sha256())  # an MLP trained on v_body alone (the MLP rows add u)
    plain = evaluate.Evaluation(cfg, tmp_path, progress=False, log=lambda s: None, loss_weights=None, mlp_inputs=None)
    path.write_text(json.dumps({**good, "loss_weights": None, "config_sha256": cfg.sha256()}))
    assert not plain._stale(path, None) and plain.mlp_cfg is cfg
    gp = {"config_sha256": cfg.sha256(), "iters": 300, "seed": 0, "label_pairing": learn.LABEL_PAIRING}
    path.write_text(json.dumps(gp))
    assert not ev._stale(path, object())
    path.write_text(json.dumps({**gp, "label_pairing": "start"}))
    assert ev._stale(path, object())


@pytest.mark.slow  # trains the same models twice (1 and 2 worker processes)
def test_parallel_training_gives_the_same_models(tmp_path):
    """train_missing trains in worker processes; the models do not depend on how many, and a
    model that is present and current is not trained again."""
    from test_learn import _synthetic_dataset

    cfg = Config()
    data = _synthetic_dataset(400).save(tmp_path / "d.npz")
    names = ["n1_4", "n2_8", "gp4"]
    kw = dict(data=data, max_epochs=2, patience=5, gp_iters=5, progress=False, log=lambda s: None)
    serial = evaluate.Evaluation(cfg, tmp_path / "serial", **kw)
    serial.train_missing(names, jobs=1)
    par = evaluate.Evaluation(cfg, tmp_path / "par", **kw)
    par.train_missing(names, jobs=2)
    assert "train_wall_s" in par.timings and all(f"train_{n}_s" in par.timings for n in names)
    for n in names:
        a = torch.jit.load(str(tmp_path / "serial" / "models" / f"{n}.pt")).state_dict()
        b = torch.jit.load(str(tmp_path / "par" / "models" / f"{n}.pt")).state_dict()
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), n
        report = json.loads((tmp_path / "par" / "models" / f"{n}.json").read_text())
        if n.startswith("n"):
            assert report["loss_weights"] == list(evaluate.LOSS_WEIGHTS[("a_body",)])
    assert not any(par.needs_training(n) for n in names)
    again = evaluate.Evaluation(cfg, tmp_path / "par", **kw)
    again.train_missing(names, jobs=2)
    assert again.timings == {}  # nothing trained twice
    assert again.needs_training("n1_4") is False and again.needs_training("nominal") is False


def test_drag_fit_of_the_exact_drag_is_zero(tmp_path):
    """drag_fit_rms measures a model against the simulator's drag law: zero for the drag itself."""
    from nmpcgen.lab import learn

    cfg = Config()
    rng = np.random.default_rng(3)
    n = 200
    x = _random_states(rng, n, 8.0)
    u = np.full((n, 4), 0.2)
    res = cfg.residual
    ds = learn.Dataset(
        x,
        u,
        x,
        np.full(n, 0.02),
        learn.features(x, u, res),
        np.zeros((n, 3)),
        learn.feature_names(res),
        learn.target_names(res),
        {},
    )
    sim = SimplifiedSim(cfg.airframe)
    drag = evaluate.PerfectResidual(cfg.airframe, sim.drag_quadratic, sim.drag_linear, motor_loss=False)

    class DragOnly(torch.nn.Module):
        def __init__(self, bias: float):
            super().__init__()
            self.inner = drag
            self.bias = bias

        def forward(self, z: torch.Tensor) -> torch.Tensor:
            full = torch.cat([z, torch.zeros(z.shape[0], 4, dtype=z.dtype)], dim=1)
            return self.inner(full)[:, 0:3] + self.bias

    fit = evaluate.drag_fit_rms(learn.save_model(DragOnly(0.0).eval(), tmp_path / "d.pt"), cfg, ds, sim)
    assert max(fit) < 1e-12, fit
    fit = evaluate.drag_fit_rms(learn.save_model(DragOnly(0.1).eval(), tmp_path / "b.pt"), cfg, ds, sim)
    np.testing.assert_allclose(fit, 0.1, atol=1e-9)
    assert evaluate.drag_fit_rms(tmp_path / "d.pt", evaluate.perfect_config(cfg), ds) is None
    # the MLP rows' inputs v_body + u: the drag of the same states, the model gets the commands too
    from nmpcgen.config import ResidualConfig

    cfg_u = cfg.replace(residual=ResidualConfig(inputs=("v_body", "u"), outputs=("a_body",)))
    assert evaluate.Evaluation(cfg, tmp_path).mlp_cfg.residual.inputs == ("v_body", "u")

    class DragU(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.inner = drag

        def forward(self, z: torch.Tensor) -> torch.Tensor:
            return self.inner(z)[:, 0:3] + 0.01 * z[:, 3:6]  # 0.002 m/s² from u = 0.2

    fit = evaluate.drag_fit_rms(learn.save_model(DragU().eval(), tmp_path / "u.pt"), cfg_u, ds, sim)
    np.testing.assert_allclose(fit, 0.002, atol=1e-9)


def test_naive_timings_take_the_quadrotor_records(tmp_path):
    """bench scaling also times the double integrator; eval's naive column is the quadrotor's."""
    rec = lambda plant, us: {
        "method": "naive",
        "status": "ok",
        "layers": 5,
        "width": 128,  # noqa: E731
        "variant": "mx-codegen",
        "step_us": us,
        "plant": plant,
    }
    path = tmp_path / "scaling.json"
    path.write_text(json.dumps({"records": [rec("quadrotor", 5000.0), rec("double_integrator", 2000.0)]}))
    assert evaluate.naive_timings(path, ["n5_128"]) == {"n5_128": {"ms": 5.0, "variant": "mx-codegen"}}
    path.write_text(json.dumps({"records": [rec("double_integrator", 2000.0)]}))
    assert evaluate.naive_timings(path, ["n5_128"]) == {}
