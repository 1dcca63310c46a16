"""Data collection, labels, datasets, training and the GP baseline (nmpcgen.lab.learn)."""

import json

import numpy as np
import pytest
import torch
from torch import nn

import nmpcgen
from nmpcgen import cli, nets
from nmpcgen.lab import learn
from nmpcgen.config import Config, ResidualConfig, load_config
from nmpcgen.lab.experiment import fly
from nmpcgen.lab.sim import SimplifiedSim, nominal_dynamics, rotation_matrix
from nmpcgen.lab import trajectories as tr

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def cfg(configs_dir):
    return load_config(configs_dir / "quad_paper.toml")


@pytest.fixture(scope="module")
def nominal(cfg, gen_dir):
    return nmpcgen.load(nmpcgen.build(cfg.replace(name="learn_nominal"), None, gen_dir / "learn_nominal"), threads=1)


# ------------------------------------------------------------------------------------------------
# labels


def _synthetic_body_accel(vb, w):
    """A known, nonlinear, non-separable body-frame acceleration [m/s²] (not a drag law)."""
    return np.stack(
        [
            -0.4 * vb[:, 0] + 0.3 * np.sin(vb[:, 1]),
            -0.2 * vb[:, 1] * np.abs(vb[:, 1]) * 0.1 + 0.2 * w[:, 2],
            0.5 * np.tanh(vb[:, 2]) - 0.05 * (vb[:, 0] ** 2),
        ],
        axis=1,
    )


def _synthetic_alpha(w):
    return np.stack([-0.8 * w[:, 0], -0.8 * w[:, 1], 0.3 * np.cos(w[:, 2])], axis=1)


def _plant_step(x, u, dt, substeps=40):
    """Nominal model + the synthetic residual, RK4 at dt / substeps, vectorised over the batch."""

    def f(s):
        d = nominal_dynamics(s, u)
        R = rotation_matrix(s[:, 3:7])
        vb = np.einsum("nji,nj->ni", R, s[:, 7:10])
        d[:, 7:10] += np.einsum("nij,nj->ni", R, _synthetic_body_accel(vb, s[:, 10:13]))
        d[:, 10:13] += _synthetic_alpha(s[:, 10:13])
        return d

    h = dt / substeps
    for _ in range(substeps):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def _random_states(n, seed=0):
    rng = np.random.default_rng(seed)
    x = np.zeros((n, 13))
    x[:, 0:3] = rng.normal(size=(n, 3))
    q = rng.normal(size=(n, 4))
    x[:, 3:7] = q / np.linalg.norm(q, axis=1, keepdims=True)
    x[:, 7:10] = rng.uniform(-6, 6, size=(n, 3))
    x[:, 10:13] = rng.uniform(-2, 2, size=(n, 3))
    u = rng.uniform(0.05, 0.6, size=(n, 4))
    return x, u


def test_labels_recover_a_known_residual_in_its_own_frame():
    """Plant = nominal + known a_body(v_B, w) and alpha(w), no noise: the labels are the known
    residual at the mid-step state, in its body frame (the default pairing), to second order in
    dt; paired with the step start they are only first-order accurate."""
    x, u = _random_states(400)
    u = np.full_like(u, 0.1226)  # hover thrusts: no torques, so the body rates stay put
    x[:, 10:13] = 0.0
    dt = 0.02
    res = ResidualConfig(inputs=("v_body", "w"), outputs=("a_body", "alpha_body"))

    def truth(states):
        z = learn.features(states, u, res)
        return np.hstack([_synthetic_body_accel(z[:, 0:3], z[:, 3:6]), _synthetic_alpha(z[:, 3:6])])

    xn = _plant_step(x, u, dt)
    mid = learn.midpoint_states(x, xn)
    assert learn.LABEL_PAIRING == "midpoint"
    np.testing.assert_allclose(np.linalg.norm(mid[:, 3:7], axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(learn.training_features(x, u, xn, res), learn.features(mid, u, res), atol=1e-12)
    y = learn.labels(x, u, xn, dt, res)
    # a label is the residual averaged over the step: the value at the mid-step state
    np.testing.assert_allclose(y, truth(mid), atol=3e-3)
    y_start = learn.labels(x, u, xn, dt, res, pairing="start")
    assert np.all(np.abs(y_start - truth(x)) <= 1.5 * np.abs(truth(mid) - truth(x)) + 3e-3)

    # turning and torqued states: the body frame rotates by w dt during the step.  The midpoint
    # pairing follows it; the start pairing leaves a first-order error of a few % of the residual
    x, u = _random_states(400, seed=1)
    u = 0.1226 + np.random.default_rng(2).uniform(-0.03, 0.03, size=u.shape)
    xn = _plant_step(x, u, dt)
    mid = learn.midpoint_states(x, xn)
    y = learn.labels(x, u, xn, dt, res)
    y_start = learn.labels(x, u, xn, dt, res, pairing="start")
    rms = np.sqrt(np.mean(truth(x) ** 2))
    assert np.sqrt(np.mean((y_start - truth(x)) ** 2)) < 0.05 * rms
    # (the angular-acceleration block keeps a first-order error either way: the residual changes the
    # rates, and with them the nominal gyroscopic term the prediction subtracts)
    err_mid = np.sqrt(np.mean((y[:, 0:3] - truth(mid)[:, 0:3]) ** 2))
    err_start = np.sqrt(np.mean((y_start[:, 0:3] - truth(x)[:, 0:3]) ** 2))
    assert err_mid < 0.05 * err_start and err_mid < 2e-3, (err_mid, err_start)

    # the world-frame label is the body one rotated with the paired state's attitude
    yw = learn.labels(x, u, xn, dt, ResidualConfig(outputs=("a_world",)))
    np.testing.assert_allclose(yw, np.einsum("nij,nj->ni", rotation_matrix(mid[:, 3:7]), y[:, 0:3]), atol=1e-9)
    np.testing.assert_allclose(yw, np.einsum("nij,nj->ni", rotation_matrix(x[:, 3:7]), y_start[:, 0:3]), atol=1e-9)
    # with no residual at all the labels vanish (the nominal RK4 prediction is exact enough)
    from nmpcgen.lab.sim import rk4_step

    xs = x
    for _ in range(40):
        xs = rk4_step(xs, u, dt / 40)
    assert np.abs(learn.labels(x, u, xs, dt, res)).max() < 1e-6
    with pytest.raises(ValueError, match="pairing"):
        learn.labels(x, u, xn, dt, res, pairing="end")


def test_collected_labels_match_the_plants_drag(cfg, nominal):
    """Closed loop: the nominal solver flies targets in a noise-free plant whose only disturbance
    is a known (anisotropic) body drag; the labels match the drag law."""
    cq, cl = (0.05, 0.12, 0.02), (0.4, 0.2, 0.1)
    plant = SimplifiedSim(cfg.airframe, drag_quadratic=cq, drag_linear=cl, force_torque_noise=False, motor_noise=False)
    ds = learn.collect(cfg, plant, samples=800, seed=3, solver=nominal, progress=False)
    assert len(ds) == 800 and ds.provenance["restarts"] == 0
    vb = ds.z  # body velocity at the mid-step states
    truth = -(np.array(cq) * np.abs(vb) + np.array(cl)) * vb / cfg.airframe.mass
    err = ds.y - truth
    assert np.sqrt(np.mean(err**2)) < 0.003 * np.sqrt(np.mean(truth**2)) + 1e-3
    # paired with the step start (the earlier layout) the same labels scatter far more
    res = cfg.residual
    vb0 = learn.features(ds.x, ds.u, res)
    y0 = learn.labels(ds.x, ds.u, ds.x_next, ds.dt, res, cfg.airframe, pairing="start")
    truth0 = -(np.array(cq) * np.abs(vb0) + np.array(cl)) * vb0 / cfg.airframe.mass
    assert np.sqrt(np.mean((y0 - truth0) ** 2)) > 3 * np.sqrt(np.mean(err**2))
    # the dataset records its pairing and hands its arrays out as they are ...
    assert ds.pairing == "midpoint" and ds.provenance["labels"]["pairing"] == "midpoint"
    z, y = ds.for_config(cfg)
    assert z is ds.z and y is ds.y
    # ... while a dataset from before the pairing was recorded is relabelled from its raw tuples
    old_prov = json.loads(json.dumps(ds.provenance))
    del old_prov["labels"]["pairing"]
    old = learn.Dataset(ds.x, ds.u, ds.x_next, ds.dt, vb0, y0, ds.feature_names, ds.target_names, old_prov, ds.segment)
    assert old.pairing == "start"
    z, y = old.for_config(cfg)
    np.testing.assert_allclose(z, ds.z, atol=1e-12)
    np.testing.assert_allclose(y, ds.y, atol=1e-9)
    np.testing.assert_allclose(old.for_config(cfg, pairing="start")[1], y0, atol=1e-12)
    assert np.linalg.norm(ds.x[:, 7:10], axis=1).max() > 2.0  # it really flew
    # consecutive tuples chain: x_next of one step is x of the next
    np.testing.assert_allclose(ds.x_next[:-1], ds.x[1:], atol=1e-12)
    p = ds.provenance
    assert p["plant"]["drag_quadratic"] == list(cq) and p["plant"]["motor_noise"] is False
    assert p["config"]["sha256"] == cfg.sha256() and p["seed"] == 3
    assert p["feature_names"] == ["v_body_x", "v_body_y", "v_body_z"]


def test_target_flight_targets_and_feasibility():
    traj = learn.TargetFlight(120.0, seed=5)
    pts = np.array(traj.targets)
    assert traj.duration >= 120.0
    t = np.arange(0.0, traj.duration, 0.01)
    d = traj.flat_outputs(t)
    speed = np.linalg.norm(d[1], axis=1)
    assert speed.max() > 10.0  # covers fast flight
    assert np.linalg.norm(d[2], axis=1).max() <= 30.0 + 1e-6  # within the acceleration cap
    X, U = traj.sample_times(t)
    assert np.all(np.isfinite(X)) and U.min() > -0.2 and U.max() < 1.2
    # continuity of position to jerk (also across chunk and segment boundaries)
    for k in range(4):
        jump = np.abs(np.diff(d[k], axis=0)).max()
        assert jump < 0.05 * (np.abs(d[k + 1]).max() + 1.0), (k, jump)
    # targets 1.5-4.5 m apart; "stop" flights come to rest at every target
    stop = learn.TargetFlight(60.0, seed=1, targets_per_chunk=(1, 1))
    gaps = [np.linalg.norm(b - a) for a, b in zip(stop.targets[:-1], stop.targets[1:])]
    assert min(gaps) >= 1.5 - 1e-9 and max(gaps) <= 4.5 + 1e-9
    assert len(pts) > 10


# ------------------------------------------------------------------------------------------------
# datasets


def _synthetic_dataset(n=3000, seed=0, noise=0.01):
    """v_B uniform in [-8, 8]^3 at level attitude; y = a known drag-like function + noise."""
    rng = np.random.default_rng(seed)
    x = np.zeros((n, 13))
    x[:, 3] = 1.0
    x[:, 7:10] = rng.uniform(-8, 8, size=(n, 3))
    u = np.full((n, 4), 0.1226)
    z = x[:, 7:10].copy()
    y = -0.3 * z - 0.05 * z * np.abs(z) + np.array([0.0, 0.0, -0.2]) + noise * rng.normal(size=(n, 3))
    res = ResidualConfig()
    prov = {"airframe": None, "seed": seed, "kind": "synthetic"}
    return learn.Dataset(
        x, u, x.copy(), np.full(n, 0.02), z, y, learn.feature_names(res), learn.target_names(res), prov
    )


def test_dataset_round_trip(tmp_path):
    ds = _synthetic_dataset(200)
    path = ds.save(tmp_path / "d.npz")
    back = learn.Dataset.load(path)
    np.testing.assert_array_equal(back.y, ds.y)
    assert back.feature_names == ds.feature_names and back.provenance == ds.provenance
    assert back.sha256() == ds.sha256()
    tr_idx, va_idx = back.split(0.25, seed=1)
    assert len(np.intersect1d(tr_idx, va_idx)) == 0 and len(tr_idx) + len(va_idx) == len(back)
    assert 0.15 < len(va_idx) / len(back) < 0.35


@pytest.mark.parametrize(
    "mutate, field, text",
    [
        (lambda d: d.pop("y"), "y", "missing field"),
        (lambda d: d.update(z=d["z"][:, :2]), "z", "expected shape"),
        (lambda d: d.update(u=d["u"][:-1]), "u", "expected shape"),
        (lambda d: d["x"].__setitem__((7, 8), np.nan), "x", "non-finite"),
        (lambda d: d.update(dt=-d["dt"]), "dt", "positive"),
        (lambda d: d.update(provenance=np.asarray("{not json")), "provenance", "not valid JSON"),
    ],
)
def test_dataset_validation_names_file_and_field(tmp_path, mutate, field, text):
    path = _synthetic_dataset(50).save(tmp_path / "good.npz")
    with np.load(path) as npz:
        data = {k: npz[k].copy() for k in npz.files}
    mutate(data)
    bad = tmp_path / "bad.npz"
    np.savez(bad, **data)
    with pytest.raises(learn.DatasetError) as exc:
        learn.Dataset.load(bad)
    msg = str(exc.value)
    assert str(bad) in msg and field in msg and text in msg, msg


def test_dataset_not_a_dataset(tmp_path, capsys):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"this is not a zip file")
    with pytest.raises(learn.DatasetError, match="not a readable"):
        learn.Dataset.load(junk)
    with pytest.raises(learn.DatasetError, match="file not found"):
        learn.Dataset.load(tmp_path / "missing.npz")
    assert cli.main(["train", str(junk), "-o", str(tmp_path / "m.pt"), "--no-progress"]) == 2
    assert "junk.npz" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------
# training


def test_training_reaches_a_low_validation_loss(tmp_path):
    ds = _synthetic_dataset(3000)
    cfg = Config()
    model, report = learn.train_mlp(ds, cfg, layers=2, width=16, lr=3e-3, max_epochs=40, patience=8, progress=False)
    assert report["best_val"] < 0.01, report["best_val"]  # normalised MSE; the noise floor is ~1e-5
    assert report["epochs"][0]["val"] > 10 * report["best_val"]
    # the normalisation lives inside the model: raw z in, raw y out
    z = torch.tensor([[5.0, -3.0, 1.0]])
    expected = -0.3 * z - 0.05 * z * z.abs() + torch.tensor([0.0, 0.0, -0.2])
    assert torch.allclose(model(z), expected, atol=0.3)
    assert float(model.y_std[0]) > 1.0
    path = nets.save(model, tmp_path / "m.pt")
    from nmpcgen.residual import load_model, make_linearizer

    loaded = load_model(path, 3, 3)
    assert make_linearizer(loaded, 1, 3, 3).method == "chain"
    learn.plot_report(report, tmp_path / "r.png")
    assert (tmp_path / "r.png").stat().st_size > 1000
    # seeded: the same run gives the same weights
    again, _ = learn.train_mlp(ds, cfg, layers=2, width=16, lr=3e-3, max_epochs=3, patience=8, progress=False)
    twice, _ = learn.train_mlp(ds, cfg, layers=2, width=16, lr=3e-3, max_epochs=3, patience=8, progress=False)
    assert all(torch.equal(a, b) for a, b in zip(again.state_dict().values(), twice.state_dict().values()))


def test_weight_averaging_and_the_early_stopping_criterion():
    """The moving average of the weights smooths the validation curve (at a fixed learning rate
    the raw iterate jitters); the criterion is the geometric mean of the per-output validation
    MSEs and the best epoch is where it is lowest."""
    ds = _synthetic_dataset(2000, noise=0.0)
    ds.y[:, 2] += np.random.default_rng(7).normal(0.0, 1.0, len(ds))  # one output much noisier
    cfg = Config()
    common = dict(layers=2, width=16, lr=3e-3, max_epochs=30, patience=1000, min_delta=0.0, progress=False)
    _, raw = learn.train_mlp(ds, cfg, average=None, criterion="mean", **common)
    _, avg = learn.train_mlp(ds, cfg, average=0.99, **common)
    assert raw["average"] is None and avg["average"] == 0.99 and avg["criterion"] == "geomean"

    def jitter(report):
        return float(np.std(np.diff([e["val"] for e in report["epochs"][10:]])))

    assert jitter(avg) < 0.5 * jitter(raw), (jitter(avg), jitter(raw))
    crit = np.array([e["criterion"] for e in avg["epochs"]])
    parts = np.array([e["val_outputs"] for e in avg["epochs"]])
    np.testing.assert_allclose(crit, np.exp(np.log(parts).mean(axis=1)), rtol=1e-6)
    np.testing.assert_allclose(parts.mean(axis=1), [e["val"] for e in avg["epochs"]], rtol=1e-6)
    assert avg["best_epoch"] == 1 + int(np.argmin(crit))
    assert abs(avg["best_criterion"] / crit.min() - 1) < 1e-6
    assert [e["criterion"] for e in raw["epochs"]] == [e["val"] for e in raw["epochs"]]
    with pytest.raises(nmpcgen.ConfigError, match="average"):
        learn.train_mlp(ds, cfg, average=1.0, **common)
    with pytest.raises(nmpcgen.ConfigError, match="criterion"):
        learn.train_mlp(ds, cfg, criterion="median", **common)


def test_loss_weights_shift_the_fit_between_outputs_and_are_checked(tmp_path, configs_dir):
    """A noisy output weighted down: the loss is sum_i w_i MSE_i / sum_i w_i, so the quiet outputs
    fit better in the same epochs and the weighted one worse; early stopping and the report's
    per-output validation MSEs stay unweighted; bad weights name the field and the outputs."""
    ds = _synthetic_dataset(2000, noise=0.0)
    ds.y[:, 2] += np.random.default_rng(7).normal(0.0, 1.0, len(ds))  # z: much noisier than x, y
    cfg = Config()
    common = dict(layers=2, width=16, lr=1e-3, max_epochs=15, patience=1000, progress=False)
    _, equal = learn.train_mlp(ds, cfg, **common)
    _, down = learn.train_mlp(ds, cfg, loss_weights=(1.0, 1.0, 0.01), **common)
    assert equal["loss_weights"] is None and equal["loss"] == "MSE of normalised targets"
    assert down["loss_weights"] == [1.0, 1.0, 0.01] and down["loss"].startswith("weighted")
    e, d = np.array(equal["epochs"][-1]["val_outputs"]), np.array(down["epochs"][-1]["val_outputs"])
    assert d[0] + d[1] < 0.95 * (e[0] + e[1]), (d, e)  # x, y fit better (here by 12 %)
    assert d[2] > e[2], (d, e)  # z worse (it is fitted less)
    np.testing.assert_allclose(down["epochs"][-1]["val"], d.mean(), rtol=1e-6)  # unweighted report
    for bad, text in [
        ((1.0, 1.0), "expected 3 weights"),
        ((1.0, 0.0, 1.0), "a_body_y must be a finite"),
        ((1.0, float("nan"), 1.0), "a_body_y must be a finite"),
        ("abc", "expected 3"),
    ]:
        with pytest.raises(nmpcgen.ConfigError, match="loss_weights") as exc:
            learn.train_mlp(ds, cfg, loss_weights=bad, **common)
        assert text in str(exc.value), str(exc.value)
    data = ds.save(tmp_path / "d.npz")
    out = tmp_path / "w.pt"
    base = [
        "train",
        str(data),
        "--max-epochs",
        "2",
        "-o",
        str(out),
        "--no-progress",
        "--config",
        str(configs_dir / "quad_paper.toml"),
    ]
    assert cli.main(base + ["--loss-weights", "1,1,0.1"]) == 0
    assert json.loads(out.with_suffix(".json").read_text())["loss_weights"] == [1.0, 1.0, 0.1]
    assert cli.main(base + ["--loss-weights", "1,x,0.1"]) == 2


def my_factory(n_in, n_out):
    """A user factory for the test below: a Sequential, so the chain linearizer still applies."""
    return nn.Sequential(nn.Linear(n_in, 8), nn.SiLU(), nn.Linear(8, n_out))


def test_train_cli_with_factory(tmp_path, configs_dir):
    data = _synthetic_dataset(600).save(tmp_path / "d.npz")
    out = tmp_path / "f.pt"
    spec = f"{__file__}:my_factory"
    rc = cli.main(
        [
            "train",
            str(data),
            "--factory",
            spec,
            "--max-epochs",
            "3",
            "-o",
            str(out),
            "--no-progress",
            "--config",
            str(configs_dir / "quad_paper.toml"),
        ]
    )
    assert rc == 0 and out.is_file()
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["factory"] == spec and len(report["epochs"]) == 3
    assert out.with_suffix(".png").is_file()
    assert cli.main(["train", str(data), "--factory", "no_such_module:fn", "-o", str(out), "--no-progress"]) == 2


def test_gp_exports_and_builds(tmp_path, gen_dir):
    ds = _synthetic_dataset(1500, noise=0.02)
    cfg = Config(name="learn_gp")
    gp, report = learn.fit_gp(ds, cfg, inducing=20, iters=80, progress=False)
    z = torch.tensor([[4.0, -2.0, 0.5], [-6.0, 1.0, -3.0]], dtype=torch.float64)
    expected = -0.3 * z - 0.05 * z * z.abs() + torch.tensor([0.0, 0.0, -0.2], dtype=torch.float64)
    assert torch.allclose(gp(z), expected, atol=0.3), (gp(z), expected)
    assert report["best_val"] < 0.05
    path = nets.save(gp, tmp_path / "gp.pt")
    assert path.stat().st_size < 20_000
    # scriptable and differentiable: the compiler's autograd linearizer serves it
    out = nmpcgen.build(cfg, path, gen_dir / "learn_gp")
    solver = nmpcgen.load(out, threads=1)
    assert solver.linearizer.module.method == "autograd"
    x0 = np.zeros(13)
    x0[3] = 1.0
    x0[7] = 3.0
    solver.reset(x0)
    yref = np.zeros((solver.N + 1, 17))
    yref[:, 3] = 1.0
    yref[:, 13:] = cfg.airframe.hover_thrust
    solver.set_reference(yref)
    solver.prepare()
    u = solver.feedback(x0)
    assert np.all(np.isfinite(u)) and solver.last_status == 0
    # the slots hold the GP's value and Jacobian at their expansion points
    lay = solver.layout
    zbar = torch.tensor(solver.slots[:, lay.off_zbar : lay.off_gbar].copy())
    assert float(zbar[:, 0].abs().max()) > 1.0  # the nodes fly at ~3 m/s
    np.testing.assert_allclose(solver.slots[:, lay.off_gbar : lay.off_J], gp(zbar).numpy(), atol=1e-9)
    jac = torch.autograd.functional.jacobian(lambda v: gp(v.unsqueeze(0))[0], zbar[0])
    np.testing.assert_allclose(
        solver.slots[0, lay.off_J : lay.off_J + 9], jac.numpy().reshape(-1, order="F"), atol=1e-9
    )  # column-major J
    with pytest.raises(nmpcgen.ConfigError, match="n_in == n_out"):
        learn.fit_gp(ds, cfg.replace(residual=ResidualConfig(inputs=("v_body", "w"))), iters=1, progress=False)


# ------------------------------------------------------------------------------------------------
# end to end: collect and train through the CLI, fly against nominal


def test_learned_model_beats_nominal_on_a_drag_plant(tmp_path, cfg, nominal, gen_dir):
    data = tmp_path / "drag.npz"
    assert (
        cli.main(["collect", "--samples", "2500", "--seed", "1", "--plant", "drag", "-o", str(data), "--no-progress"])
        == 0
    )
    ds = learn.Dataset.load(data)
    assert ds.provenance["plant"]["drag"] is True and ds.provenance["plant"]["force_torque_noise"] is False
    assert ds.provenance["samples"] == 2500
    model_path = tmp_path / "n2_16.pt"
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
                str(model_path),
                "--no-progress",
            ]
        )
        == 0
    )
    learned = nmpcgen.load(nmpcgen.build(cfg.replace(name="learn_drag"), model_path, gen_dir / "learn_drag"), threads=1)
    traj = tr.circle(v_max=6.0, heading="zero_rate")
    plant = SimplifiedSim(cfg.airframe, force_torque_noise=False, motor_noise=False)
    f_nom = fly(nominal, plant, traj, duration=7.0)
    f_net = fly(learned, plant, traj, duration=7.0)
    print(f"\n  circle 6 m/s, 7 s, drag plant: nominal {f_nom.summary()}\n  learned {f_net.summary()}")
    assert f_net.failures == 0
    assert f_net.mean_error < 0.35 * f_nom.mean_error
