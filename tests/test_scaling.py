"""``nmpcgen bench scaling``: the benchmark's machinery on one tiny model, few steps.

Checks the records' structure, that the naive (exact network) solvers and ours fly the same
network (their commands agree closely and differ clearly from the nominal solver's), that the
CasADi MX naive linearisation matches an independent float64 RK4, and the CLI hook.
"""
import json
import os

import numpy as np
import pytest
import torch

from nmpcgen import nets, scaling
from nmpcgen.cli import make_parser

TINY = scaling.ModelSpec("t2x8", 2, 8, source="test")
PHASES = ("step_us", "step_p90_us", "network_us", "prepare_us", "feedback_us")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("scaling")
    st = scaling.Settings(rounds=2, steps=15, warmup=5, naive_budget_s=0.05, naive_min_reps=3,
                          naive_max_reps=10, naive_mx_always=True, mm_repeats=3)
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    threads = torch.get_num_threads()
    # a clearly visible network (output scale 0.3), so that agreeing commands mean the same network
    report = scaling.run(models=[TINY], st=st, work_dir=tmp / "work", out_dir=tmp / "out",
                         json_path=tmp / "out" / "scaling.json", output_scale=0.3, naive_cflags=["-O1"])
    if affinity is not None:
        assert os.sched_getaffinity(0) == affinity  # the pinning is undone
    assert torch.get_num_threads() == threads
    return report, tmp / "out"


def _rec(report, method, variant=None):
    rs = [r for r in report["records"] if r["method"] == method and (variant is None or r["variant"] == variant)]
    assert len(rs) == 1, (method, variant, rs)
    return rs[0]


def test_records_structure(run):
    report, _ = run
    recs = report["records"]
    got = {(r["model"], r["method"], r["variant"]) for r in recs}
    assert got == {("nominal", "nominal", "backend taylor, no network"), ("t2x8", "ours-torch", "backend taylor"),
                   ("t2x8", "c-taylor", "backend c-taylor"), ("t2x8", "naive", "casadi-backend"),
                   ("t2x8", "naive", "mx-codegen")}
    for r in recs:
        assert r["status"] == "ok", r
        assert r["params"] == (TINY.params if r["model"] == "t2x8" else 0)
        for key in PHASES:
            assert np.isfinite(r[key]) and r[key] >= 0, (r["method"], key)
        assert r["step_us"] > 0 and r["hz"] == pytest.approx(1e6 / r["step_us"])
        assert r["failures"] == 0
        assert r["steps"] == (2 * 15 if r["variant"] != "mx-codegen" else r["steps"])
        assert r["build_cached"] is False and r["build_s"] > 0  # a fresh work folder
        if r["variant"] != "mx-codegen":
            # the timed replay repeats the flight exactly; the flight's own times are kept too
            assert r["replay_du"] == 0.0, r
            assert r["loop_step_us"] > 0 and r["loop_network_us"] >= 0
    mx = _rec(report, "naive", "mx-codegen")
    assert 3 <= mx["steps"] <= 11
    nom = _rec(report, "nominal")
    # mx-codegen: linearisation from the harness plus the nominal solver's QP part
    assert mx["prepare_us"] == nom["prepare_us"] and mx["feedback_us"] == nom["feedback_us"]
    assert mx["step_us"] == pytest.approx(mx["network_us"] + nom["step_us"])
    # the torch phase is measured for ours only
    assert _rec(report, "ours-torch")["network_us"] > _rec(report, "c-taylor")["network_us"]
    meta = report["meta"]
    assert meta["mm_rate_gflops"] > 0 and meta["torch_threads"] == 1
    assert "none available" in meta["gpu"]
    assert meta["idle_probe"]["model"] == "t2x8" and meta["idle_probe"]["back_to_back_us"] > 0
    assert {t["target"] for t in report["targets"]} and all(t["ok"] is None for t in report["targets"])
    assert set(report["largest"]) == set(scaling.METHODS)


def test_naive_and_ours_fly_the_same_network(run):
    report, _ = run
    ours = _rec(report, "ours-torch")
    net_effect = ours["max_du_vs_nominal"]
    assert net_effect > 1e-3  # the network changes the commands visibly
    naive = _rec(report, "naive", "casadi-backend")
    # exact network in every RK4 stage vs its Taylor model per node: close, not identical
    assert naive["max_du_vs_ours"] < 0.02 * net_effect
    # c-taylor evaluates the same Taylor model in C (float64) as torch (float32)
    assert _rec(report, "c-taylor")["max_du_vs_ours"] < 1e-5
    lin = _rec(report, "naive", "mx-codegen")["lin_check"]
    assert lin["x_next"] < 1e-12
    assert lin["A"] < 1e-7 and lin["B"] < 1e-7


def test_outputs_written(run):
    report, out = run
    data = json.loads((out / "scaling.json").read_text())
    assert len(data["records"]) == len(report["records"])
    for r in data["records"]:
        assert {"model", "method", "variant", "params", "step_us", "network_us", "prepare_us", "feedback_us",
                "hz", "status"} <= set(r)
    md = (out / "scaling.md").read_text()
    assert "No GPU was available" in md and "double-integrator" in md and "| t2x8 |" in md
    assert (out / "scaling.png").stat().st_size > 1000


def test_model_sizes_and_minimal_arithmetic():
    for spec in scaling.MODELS:
        if spec.params < 200_000:
            m = nets.mlp(spec.n_in, spec.n_out, spec.layers, spec.width)
            assert spec.params == sum(p.numel() for p in m.parameters()), spec.name
    by = {m.name: m for m in scaling.MODELS}
    assert by["21x512"].params >= 5_000_000
    assert by["5x128"].params == 66947 and "N-5-128" in by["5x128"].aliases
    spec = by["20x512"]
    # 40 rows through every weight matrix, 2 flops each, at 1e11 flop/s
    assert scaling.minimal_network_us(spec, 10, 1e11) == pytest.approx(2 * 40 * spec.weights / 1e11 * 1e6)


def test_cli_hook():
    args = make_parser().parse_args(["bench", "scaling", "--quick", "--json", "x.json"])
    assert args.what == "scaling" and args.quick and args.json == "x.json"
