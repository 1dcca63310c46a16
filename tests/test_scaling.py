"""``nmpcgen bench scaling``: the benchmark's machinery on one tiny model per nominal model, few steps.

One run times the same tiny network on the double integrator (Table II's setting) and on the
quadrotor (Table III's).  Checks the records' structure per plant, that the naive (exact network)
solvers and ours fly the same network on both (their commands agree closely and differ clearly
from the nominal solver's), that the plant (``ExactDynamics``) is the compiled solvers' own exact
RK4 node and Jacobians, that the CasADi MX naive linearisation matches it, the target and
"largest model" bookkeeping per plant, the report files and the CLI hook.
"""

import json
import os

import numpy as np
import pytest
import torch

from nmpcgen import deploy, nets
from nmpcgen.bench import scaling
from nmpcgen.bench.scaling import efficiency as scaling_efficiency, exact as scaling_exact
from nmpcgen.bench.scaling import report as scaling_report, spec as scaling_spec
from nmpcgen.cli import make_parser

DI, QUAD = "double_integrator", "quadrotor"
# the same name on both plants: records are told apart by plant
TINY = {
    DI: scaling_spec.NetworkSpec("t2x8", 2, 8, source="test"),
    QUAD: scaling_spec.NetworkSpec("t2x8", 2, 8, source="test", plant=QUAD),
}
PHASES = ("step_us", "step_p90_us", "network_us", "prepare_us", "feedback_us")
SCALE = 0.3  # a clearly visible network, so that agreeing commands mean the same network
ST = scaling_spec.Settings(
    rounds=2,
    steps=15,
    warmup=5,
    naive_budget_s=0.05,
    naive_min_reps=3,
    naive_max_reps=10,
    naive_mx_always=True,
    naive_casadi_order=("t2x8",),
    mm_repeats=3,
)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The benchmark on both tiny models, run once per test session: under pytest-xdist the first
    worker runs it in the session's shared temporary folder and the others read its JSON."""
    import fcntl

    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # shared by the workers of this session
    tmp = base / "scaling_shared"
    tmp.mkdir(exist_ok=True)
    done = tmp / "done"
    with open(tmp / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if done.is_file():
            return json.loads((tmp / "out" / "scaling.json").read_text()), tmp
        affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
        threads = torch.get_num_threads()
        # compiled modules live in a private cache shared by every build of the user; a cache of this run's
        # own makes every build here a fresh one, whatever other tests compiled before
        saved = os.environ.get("NMPCGEN_CACHE_DIR")
        os.environ["NMPCGEN_CACHE_DIR"] = str(tmp / "module_cache")
        try:
            report = scaling.run(
                models=[TINY[DI], TINY[QUAD]],
                st=ST,
                work_dir=tmp / "work",
                out_dir=tmp / "out",
                json_path=tmp / "out" / "scaling.json",
                output_scale=SCALE,
                naive_cflags=["-O1"],
            )
        finally:
            if saved is None:
                os.environ.pop("NMPCGEN_CACHE_DIR", None)
            else:
                os.environ["NMPCGEN_CACHE_DIR"] = saved
        if affinity is not None:
            assert os.sched_getaffinity(0) == affinity  # the pinning is undone
        assert torch.get_num_threads() == threads
        done.write_text("ok")
    return report, tmp


def _rec(report, plant, method, variant=None):
    rs = [
        r
        for r in report["records"]
        if r["plant"] == plant and r["method"] == method and (variant is None or r["variant"] == variant)
    ]
    assert len(rs) == 1, (plant, method, variant, rs)
    return rs[0]


def test_records_structure(run):
    report, _ = run
    recs = report["records"]
    got = {(r["plant"], r["model"], r["method"], r["variant"]) for r in recs}
    want = set()
    for p in (DI, QUAD):
        want |= {
            (p, "nominal", "nominal", "backend taylor, no network"),
            (p, "t2x8", "ours-torch", "backend taylor"),
            (p, "t2x8", "c-taylor", "backend c-taylor"),
            (p, "t2x8", "c-exact", "backend c-exact"),
            (p, "t2x8", "naive", "casadi-backend"),
            (p, "t2x8", "naive", "mx-codegen"),
            (p, "t2x8", "naive", "mx-codegen, CasADi loop order"),
        }
    assert got == want
    assert [r["plant"] for r in recs] == sorted((r["plant"] for r in recs), key=scaling_spec.NOMINAL_MODELS.index)
    for r in recs:
        assert r["status"] == "ok", r
        assert r["params"] == (TINY[DI].params if r["model"] == "t2x8" else 0)
        for key in PHASES:
            assert np.isfinite(r[key]) and r[key] >= 0, (r["method"], key)
        assert r["step_us"] > 0 and r["hz"] == pytest.approx(1e6 / r["step_us"])
        assert r["failures"] == 0
        mx = r["variant"].startswith("mx-codegen")
        assert r["steps"] == (r["steps"] if mx else 2 * 15)
        assert r["build_cached"] is False and r["build_s"] > 0  # a fresh work folder
        if not mx:
            # the timed replay repeats the flight exactly; the flight's own times are kept too
            assert r["replay_du"] == 0.0, r
            assert r["loop_step_us"] > 0 and r["loop_network_us"] >= 0
    for p in (DI, QUAD):
        mx = _rec(report, p, "naive", "mx-codegen")
        assert 3 <= mx["steps"] <= 11
        # the stride-1 product loops compute bitwise the same linearisation as CasADi's own
        casadi_order = _rec(report, p, "naive", "mx-codegen, CasADi loop order")
        assert mx["stride1"] is True and casadi_order["stride1"] is False
        assert mx["outputs_sha256"] == casadi_order["outputs_sha256"]
        assert mx["lin_check"] == casadi_order["lin_check"]
        # the primary naive record: the casadi backend's, then the stride-1 mx-codegen
        assert scaling_report.find(report["records"], "t2x8", "naive", plant=p)["variant"] == "casadi-backend"
        assert (
            scaling_report.find(
                [r for r in report["records"] if r["variant"] != "casadi-backend"], "t2x8", "naive", plant=p
            )["variant"]
            == "mx-codegen"
        )
        nom = _rec(report, p, "nominal")
        # mx-codegen: linearisation from the harness plus the same plant's nominal solver's QP part
        assert mx["prepare_us"] == nom["prepare_us"] and mx["feedback_us"] == nom["feedback_us"]
        assert mx["step_us"] == pytest.approx(mx["network_us"] + nom["step_us"])
        # the torch phase is measured for ours only
        assert _rec(report, p, "ours-torch")["network_us"] > _rec(report, p, "c-taylor")["network_us"]
        # the C network phase alone, per round: c-exact evaluates the network at four stage points, c-taylor once
        ct, ce = _rec(report, p, "c-taylor"), _rec(report, p, "c-exact")
        assert len(ct["network_c_rounds_us"]) == len(ce["network_c_rounds_us"]) == 2
        assert 0 < ct["network_c_us"] < ce["network_c_us"]
    # the naive linearisation of 13 states costs more than that of 6 (same network)
    assert (
        _rec(report, QUAD, "naive", "mx-codegen")["network_us"] > _rec(report, DI, "naive", "mx-codegen")["network_us"]
    )
    meta = report["meta"]
    assert meta["mm_rate_gflops"] > 0 and meta["torch_threads"] == 1
    assert "none available" in meta["gpu"]
    assert meta["plants"][DI]["nx"] == 6 and meta["plants"][DI]["nu"] == 3
    assert meta["plants"][DI]["residual"] == "v_world (3) -> a_world (3)"
    assert meta["plants"][QUAD]["nx"] == 13 and meta["plants"][QUAD]["residual"] == "v_body (3) -> a_body (3)"
    assert meta["idle_probe"]["model"] == "t2x8" and meta["idle_probe"]["back_to_back_us"] > 0
    assert {t["target"] for t in report["targets"]} and all(t["ok"] is None for t in report["targets"])
    assert set(report["largest"]) == set(scaling_spec.METHODS)
    # t2x8 of the double integrator runs at >= 100 Hz with every method
    assert all(d["100"] is not None and d["100"]["model"] == "t2x8" for d in report["largest"].values())


@pytest.mark.parametrize("plant", [DI, QUAD])
def test_naive_and_ours_fly_the_same_network(run, plant):
    report, _ = run
    ours = _rec(report, plant, "ours-torch")
    net_effect = ours["max_du_vs_nominal"]
    assert net_effect > 1e-3  # the network changes the commands visibly
    naive = _rec(report, plant, "naive", "casadi-backend")
    # exact network in every RK4 stage vs its Taylor model per node: close, not identical
    assert naive["max_du_vs_ours"] < 0.02 * net_effect
    # c-taylor evaluates the same Taylor model in C as torch, both in float32 (their own rounding and tanh)
    assert _rec(report, plant, "c-taylor")["max_du_vs_ours"] < 1e-5
    # c-exact flies the exact network like the casadi backend (the network in float32 against float64)
    ce = _rec(report, plant, "c-exact")
    print(f"\n  {plant}: c-exact vs casadi backend {ce['max_du_vs_casadi']:.1e}, vs ours {ce['max_du_vs_ours']:.1e}")
    assert ce["max_du_vs_casadi"] < 1e-4 and ce["max_du_vs_casadi"] < 0.1 * ce["max_du_vs_ours"]
    lin = _rec(report, plant, "naive", "mx-codegen")["lin_check"]
    assert lin["x_next"] < 1e-12
    assert lin["A"] < 1e-7 and lin["B"] < 1e-7


def _random_state(cfg, rng):
    x = np.array(cfg.x_rest, dtype=float) + rng.normal(scale=0.5, size=cfg.nx)
    if cfg.spec.quaternion is not None:
        q = x[3:7]
        x[3:7] = q / np.linalg.norm(q)
    return x, rng.uniform(np.asarray(cfg.ocp.u_min), np.asarray(cfg.ocp.u_max)) * 0.5


@pytest.mark.parametrize("plant", [DI, QUAD])
def test_exact_dynamics_is_the_compiled_exact_node(run, plant):
    """The plant (numpy/torch RK4 of the exact network) against the casadi backend's own compiled
    RK4 node and its Jacobians (the exact network in every stage, float64)."""
    import nmpcgen

    _, tmp = run
    cfg = scaling_spec.plant_config(plant)
    mdir = tmp / "work" / plant / "t2x8"
    solver = nmpcgen.load(mdir / "casadi", threads=1)
    assert (solver.nx, solver.nu) == (cfg.nx, cfg.nu)
    model = nets.mlp(3, 3, 2, 8, seed=0, output_scale=SCALE)
    exact = scaling_exact.ExactDynamics(cfg, model)
    nominal = scaling_exact.ExactDynamics(cfg)
    ffi, lib, name = solver.ffi, solver.lib, solver.name
    c = lambda a: ffi.cast("double *", a.ctypes.data)  # noqa: E731
    p = np.zeros(1)
    rng = np.random.default_rng(3)
    for _ in range(4):
        x, u = _random_state(cfg, rng)
        xn, xl = np.zeros(cfg.nx), np.zeros(cfg.nx)
        A, B = np.zeros(cfg.nx * cfg.nx), np.zeros(cfg.nx * cfg.nu)
        getattr(lib, f"{name}_casadi_dyn")(c(x), c(u), c(p), c(xn))
        getattr(lib, f"{name}_casadi_lin")(c(x), c(u), c(p), c(xl), c(A), c(B))
        ref = exact.rk4(x, u)
        assert np.allclose(xn, ref, rtol=0, atol=1e-12) and np.allclose(xl, ref, rtol=0, atol=1e-12)
        # the network is visible in one node step (so the match is not the nominal model's alone)
        assert np.abs(ref - nominal.rk4(x, u)).max() > 1e-4
        Ar, Br = exact.jacobians(x, u)
        assert np.allclose(A.reshape(cfg.nx, cfg.nx, order="F"), Ar, rtol=0, atol=1e-7)
        assert np.allclose(B.reshape(cfg.nx, cfg.nu, order="F"), Br, rtol=0, atol=1e-7)
        # batched evaluation agrees with the single one
        assert np.allclose(exact.rk4(np.stack([x, x]), np.stack([u, u]))[1], ref, rtol=0, atol=1e-15)


def test_double_integrator_nominal_plant_is_exact():
    cfg = scaling_spec.plant_config(DI)
    dt = cfg.ocp.dt
    plant = scaling_exact.ExactDynamics(cfg)
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=6), rng.normal(size=3)
    xn = plant.step(x, u)
    assert np.allclose(xn[:3], x[:3] + dt * x[3:] + 0.5 * dt * dt * u, atol=1e-14)
    assert np.allclose(xn[3:], x[3:] + dt * u, atol=1e-14)
    A, B = plant.jacobians(x, u)
    I3 = np.eye(3)
    assert np.allclose(A, np.block([[I3, dt * I3], [0 * I3, I3]]), atol=1e-9)
    assert np.allclose(B, np.vstack([0.5 * dt * dt * I3, dt * I3]), atol=1e-9)
    # the reference: rest state (zeros) with the circle's position and world velocity at x[3:5]
    y = deploy.circle_reference(cfg.ocp.N, dt, cfg.u_rest, 7, cfg.x_rest, cfg.spec.v_index, **scaling_spec.CIRCLE)
    assert y.shape == (cfg.ocp.N + 1, 9)
    r, height, period, drop = (*scaling_spec.CIRCLE.values(), scaling_spec.START_DROP)
    om = 2 * np.pi / period
    t = 7 * dt
    assert np.allclose(
        y[0],
        [r * np.cos(om * t), r * np.sin(om * t), height, -r * om * np.sin(om * t), r * om * np.cos(om * t), 0, 0, 0, 0],
    )
    assert np.allclose(scaling_spec.start_state(cfg.x_rest), [r, 0, height - drop, 0, 0, 0])
    q = scaling_spec.plant_config(QUAD)
    yq = deploy.circle_reference(q.ocp.N, dt, q.u_rest, 7, q.x_rest, q.spec.v_index, **scaling_spec.CIRCLE)
    assert yq.shape == (q.ocp.N + 1, 17) and np.allclose(yq[:, 3:7], [1, 0, 0, 0])
    assert np.allclose(yq[0, 7:9], y[0, 3:5]) and np.allclose(yq[:, 13:], q.airframe.hover_thrust)


def _fake(plant, model, method, params, step_us, variant="v", **kw):
    return {
        "plant": plant,
        "model": model,
        "aliases": [],
        "method": method,
        "variant": variant,
        "params": params,
        "status": "ok",
        "step_us": step_us,
        "hz": 1e6 / step_us,
        "network_us": 1.0,
        "prepare_us": 1.0,
        "feedback_us": 1.0,
        **kw,
    }


def test_targets_and_largest_take_the_right_plant():
    recs = [
        _fake(DI, "5x128", "ours-torch", 66947, 100.0),
        _fake(DI, "5x128", "naive", 66947, 6000.0, "mx-codegen"),
        # a quadrotor model of the same shape must not enter the double integrator's figures
        _fake(QUAD, "N-5-128", "ours-torch", 66947, 250.0),
        _fake(QUAD, "N-5-128", "naive", 66947, 9e3),
        _fake(QUAD, "N-3-32", "ours-torch", 2339, 150.0),
        _fake(QUAD, "N-3-32", "c-taylor", 2339, 90.0),
        _fake(QUAD, "21x512", "ours-torch", 5_256_707, 5000.0, network_vs_min=9.0),
        _fake(
            DI,
            "20x512",
            "ours-torch",
            4_994_051,
            15000.0,
            network_vs_min=1.5,
            network_vs_min_rounds=[1.5],
            network_min_us=3000.0,
            matmul_separate_us=1.0,
            matmul_fused_us=1.0,
        ),
    ]
    t = {x["target"].split(":")[0]: x for x in scaling_report.target_checks(recs, {"mm_rate_gflops": 100.0})}
    assert t["5x128 (double integrator)"]["measured"] == pytest.approx(60.0)
    assert t["5x128 (double integrator)"]["ok"] is True
    # ours is the faster of the two nmpcgen backends, and the note gives both
    for ct_us, ratio, ok in ((200.0, 30.0, False), (75.0, 80.0, True)):
        five = [r for r in recs if r["model"] == "5x128"]
        slow = [dict(five[0], step_us=500.0, hz=2e3), five[1], _fake(DI, "5x128", "c-taylor", 66947, ct_us)]
        (x,) = [
            x
            for x in scaling_report.target_checks(slow + recs[2:], {"mm_rate_gflops": 100.0})
            if x["target"].startswith("5x128")
        ]
        assert x["measured"] == pytest.approx(ratio) and x["ok"] is ok
        assert "ours-torch 12.0x (500 µs)" in x["note"] and f"c-taylor {6000 / ct_us:.1f}x" in x["note"]
    # with rounds (every round times ours and naive side by side) the median of the rounds' ratios counts
    five = [dict(r, round_step_us=v) for r, v in zip(recs[:2], ([90.0, 100.0, 150.0], [6300.0, 6000.0, 6000.0]))]
    (x,) = [
        x
        for x in scaling_report.target_checks(five + recs[2:], {"mm_rate_gflops": 100.0})
        if x["target"].startswith("5x128")
    ]
    assert x["measured"] == pytest.approx(60.0) and "70.0x / 60.0x / 40.0x" in x["note"]
    assert t["N-5-128 (quadrotor)"]["measured"] == 250.0 and t["N-5-128 (quadrotor)"]["ok"] is True
    n3 = [
        x
        for x in scaling_report.target_checks(recs, {"mm_rate_gflops": 100.0})
        if x["target"].startswith("N-3-32") and "c-exact" not in x["target"]
    ]
    assert [(x["measured"], x["ok"]) for x in n3] == [(150.0, True), (90.0, False)]
    eff = [
        x for x in scaling_report.target_checks(recs, {"mm_rate_gflops": 100.0}) if "minimal arithmetic" in x["target"]
    ]
    assert len(eff) == 1 and eff[0]["target"].startswith("20x512") and eff[0]["ok"] is True
    big = scaling_report.largest_at(recs)
    assert big["ours-torch"]["50"]["model"] == "20x512" and big["ours-torch"]["100"]["model"] == "5x128"
    assert big["c-taylor"]["50"] is None  # N-3-32 is the quadrotor's
    assert scaling_report.largest_at(recs, plant=QUAD)["ours-torch"]["100"]["model"] == "21x512"
    assert scaling_report.find(recs, "5x128", "naive", plant=QUAD) is None


def test_c_exact_targets():
    """c-exact's rows: network phase and step against c-taylor's at N-3-32, step against the naive's at every
    quadrotor size; a missing record is 'not measured', never a pass."""
    recs = [
        _fake(QUAD, "N-3-32", "c-taylor", 2339, 40.0, network_c_us=5.0, network_c_rounds_us=[5.0, 5.0]),
        _fake(QUAD, "N-3-32", "c-exact", 2339, 60.0, network_c_us=21.0, network_c_rounds_us=[20.0, 22.0]),
        _fake(QUAD, "N-3-32", "naive", 2339, 280.0, "mx-codegen"),
        _fake(QUAD, "N-4-64", "c-exact", 12931, 300.0),
        _fake(QUAD, "N-4-64", "naive", 12931, 1200.0, "mx-codegen"),
        _fake(QUAD, "N-5-128", "c-exact", 66947, 100.0),
    ]
    t = {x["target"]: x for x in scaling_report.target_checks(recs, {"mm_rate_gflops": 100.0})}
    net = t["N-3-32 (quadrotor): c-exact network phase / c-taylor's"]
    assert net["measured"] == pytest.approx(4.2) and net["ok"] is True and "4.00 / 4.40" in net["note"]
    step = t["N-3-32 (quadrotor): c-exact median full step / c-taylor's"]
    assert step["measured"] == pytest.approx(1.5) and step["ok"] is True
    vs = {k.split(" ")[0]: v for k, v in t.items() if "c-exact median full step / the naive's" in k}
    assert vs["N-3-32"]["measured"] == pytest.approx(60 / 280) and vs["N-3-32"]["ok"] is False
    assert vs["N-4-64"]["measured"] == pytest.approx(0.25) and vs["N-4-64"]["ok"] is False
    assert vs["N-5-128"]["ok"] is None and vs["N-5-128"]["measured"] is None
    # on the double integrator, at every size the casadi backend builds (there the naive is the casadi backend)
    di = [
        _fake(DI, "2x16", "c-exact", 387, 20.0, round_step_us=[20.0, 21.0]),
        _fake(DI, "2x16", "naive", 387, 60.0, "casadi-backend", round_step_us=[60.0, 70.0]),
        _fake(DI, "5x16", "c-exact", 1203, 30.0),
        _fake(DI, "5x16", "naive", 1203, 200.0, "casadi-backend"),
        _fake(DI, "2x128", "c-exact", 17411, 80.0),
        _fake(DI, "2x128", "naive", 17411, 700.0, "mx-codegen"),
    ]
    t = {x["target"]: x for x in scaling_report.target_checks(recs + di, {"mm_rate_gflops": 100.0})}
    vs = {k.split(" ")[0]: v for k, v in t.items() if "c-exact median full step / the casadi backend's" in k}
    assert sorted(vs) == ["2x16", "5x16"]  # 2x128: the casadi backend refuses it
    assert vs["2x16"]["measured"] == pytest.approx(1 / 3) and vs["2x16"]["ok"] is False
    assert "0.333 / 0.300" in vs["2x16"]["note"]
    assert vs["5x16"]["measured"] == pytest.approx(0.15) and vs["5x16"]["ok"] is True
    recs[1] = dict(recs[1], network_c_us=30.0)
    t = {x["target"]: x for x in scaling_report.target_checks(recs, {"mm_rate_gflops": 100.0})}
    assert t["N-3-32 (quadrotor): c-exact network phase / c-taylor's"]["ok"] is False
    t = {x["target"]: x for x in scaling_report.target_checks(recs[2:], {"mm_rate_gflops": 100.0})}
    assert t["N-3-32 (quadrotor): c-exact network phase / c-taylor's"]["ok"] is None


def test_outputs_written(run):
    report, tmp = run
    out = tmp / "out"
    data = json.loads((out / "scaling.json").read_text())
    assert len(data["records"]) == len(report["records"])
    for r in data["records"]:
        assert {
            "model",
            "plant",
            "method",
            "variant",
            "params",
            "step_us",
            "network_us",
            "prepare_us",
            "feedback_us",
            "hz",
            "status",
        } <= set(r)
    md = (out / "scaling.md").read_text()
    assert "No GPU was available" in md and "Deviation" not in md
    assert "## Table II: double integrator" in md and "## Table III: quadrotor" in md
    t2 = md.split("## Table II")[1].split("## Table III")[0]
    t3 = md.split("## Table III")[1].split("## Targets")[0]
    assert "| t2x8 |" in t2 and "| t2x8 |" in t3 and "4262" in t2 and "4262" not in t3
    assert " µs |" in t3  # times with units, like the paper's Table III
    assert md.count("bitwise the same outputs") == 2
    assert (out / "scaling.png").stat().st_size > 1000


def test_model_sizes_and_minimal_arithmetic():
    for spec in scaling_spec.NETWORKS:
        if spec.params < 200_000:
            m = nets.mlp(spec.n_in, spec.n_out, spec.layers, spec.width)
            assert spec.params == sum(p.numel() for p in m.parameters()), spec.name
    by = {m.name: m for m in scaling_spec.NETWORKS}
    assert by["21x512"].params >= 5_000_000
    table2 = ("2x16", "2x128", "5x16", "5x128", "12x32", "12x128", "20x512", "21x512")
    assert all(by[n].plant == DI for n in table2)
    assert all(by[n].plant == QUAD for n in ("N-3-32", "N-4-64", "N-5-128"))
    # N-5-128 is its own model on the quadrotor, the same shape as 5x128
    assert by["5x128"].params == by["N-5-128"].params == 66947 and not by["5x128"].aliases
    assert {by[n].plant for n in scaling_spec.QUICK_NETWORKS} == {DI, QUAD} and "5x128" in scaling_spec.QUICK_NETWORKS
    spec = by["20x512"]
    # 40 rows through every weight matrix, 2 flops each, at 1e11 flop/s
    assert scaling_efficiency.minimal_network_us(spec, 10, 1e11) == pytest.approx(2 * 40 * spec.weights / 1e11 * 1e6)
    di, q = scaling_spec.plant_config(DI), scaling_spec.plant_config(QUAD)
    assert (di.nx, di.nu, di.ocp.N, di.ocp.dt) == (6, 3, 10, 0.1) and (q.nx, q.nu, q.ocp.N) == (13, 4, 10)


def test_cli_hook():
    args = make_parser().parse_args(["bench", "scaling", "--quick", "--json", "x.json"])
    assert args.what == "scaling" and args.quick and args.json == "x.json"
    # --models selects networks of the study; an unknown name is refused before anything is built
    from nmpcgen.errors import ConfigError

    args = make_parser().parse_args(["bench", "scaling", "--models", "N-3-32,N-9-9", "--out", "nowhere"])
    with pytest.raises(ConfigError, match="unknown network 'N-9-9'"):
        scaling.main(args)


def test_naive_patch_interchanges_casadis_product_loops(tmp_path):
    """The one post-processing step of CasADi's generated C (bench/scaling/naive.py): the loops of its dense
    product helper, as this CasADi prints them (templates/bench/casadi_mtimes_dense.c.j2), are found exactly once
    and interchanged; without the patch, or on text without the helper, nothing changes."""
    from pathlib import Path

    from nmpcgen.bench.scaling import naive
    from nmpcgen.config import load_config

    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "double_integrator.toml")
    model = nets.mlp(cfg.residual.n_in, cfg.residual.n_out, 2, 8, seed=2, output_scale=0.3, dtype=torch.float64)
    casadi, stride1 = naive.mtimes_loops(False), naive.mtimes_loops(True)
    assert casadi != stride1 and sorted(map(str.strip, casadi.splitlines())) == sorted(
        map(str.strip, stride1.splitlines())
    )
    plain = naive.generate_naive(cfg, model, tmp_path / "plain", stride1=False)
    patched = naive.generate_naive(cfg, model, tmp_path / "patched", stride1=True)
    a = (plain.dir / "naive_lin.c").read_text()
    b = (patched.dir / "naive_lin.c").read_text()
    assert plain.stride1 is False and patched.stride1 is True
    assert a.count(casadi) == 1 and stride1 not in a
    assert b.count(stride1) == 1 and casadi not in b
    assert b == a.replace(casadi, stride1)
    assert naive.patch_mtimes("int f(void) { return 0; }\n") == ("int f(void) { return 0; }\n", False)
