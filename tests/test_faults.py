"""Hardening: fault injection at run time (Python and C, the C under AddressSanitizer and
UndefinedBehaviorSanitizer, the example under valgrind) and a bad-input matrix, part of it
generated with hypothesis.  The matrix's figures are printed at the end of the run."""

import math
import shutil
import subprocess

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import nmpcgen
from nmpcgen.artefact import c_sources
from nmpcgen.config import Config, OcpConfig, QpConfig, from_dict
from nmpcgen.errors import ConfigError, InputError, SolverError

import models
from conftest import constant_reference, hover_state
from matrix import record


@pytest.fixture(scope="module")
def mlp_solver(gen_dir):
    m = models.tanh_mlp(3, 3, seed=2)
    path = models.save(m, gen_dir / "faults.pt")
    return nmpcgen.load(nmpcgen.build(Config(name="faults"), path, out_dir=gen_dir / "faults"), raise_on_error=False)


def _ok_step(s, x0, cfg=Config()):
    s.set_reference(constant_reference(cfg))
    s.prepare()
    u = s.feedback(x0)
    return s.last_status, u


def _admissible(u):
    return np.all(np.isfinite(u)) and u.min() >= 0.0 and u.max() <= 1.0


RUNTIME_FAULTS = [
    "x0_nan",
    "x0_inf",
    "x0_quaternion",
    "reference_nan",
    "slots_nan",
    "slots_inf_in_place",
    "network_nan_at_runtime",
    "not_prepared",
    "x0_shape",
    "x0_dtype",
    "reference_shape",
]


@pytest.mark.parametrize("fault", RUNTIME_FAULTS)
def test_runtime_fault(mlp_solver, fault, tmp_path):
    s = mlp_solver
    x0 = hover_state(p=(0.1, 0.0, 0.9))
    s.reset(x0)
    st0, _ = _ok_step(s, x0)
    assert st0 == 0
    expected = None
    if fault.startswith("x0_") and fault not in ("x0_shape", "x0_dtype"):
        bad = x0.copy()
        if fault == "x0_nan":
            bad[7], expected = math.nan, "NONFINITE_INPUT"
        elif fault == "x0_inf":
            bad[0], expected = math.inf, "NONFINITE_INPUT"
        else:
            bad[3:7], expected = (1.2, 0.0, 0.0, 0.0), "BAD_QUATERNION"
        s.set_reference(constant_reference(Config()))
        s.prepare()
        u = s.feedback(bad)
        got = s.status_name(s.last_status)
    elif fault == "reference_nan":
        y = constant_reference(Config())
        y[3, 2] = math.nan
        s.set_reference(y)
        got, expected, u = s.status_name(s.last_status), "NONFINITE_INPUT", None
    elif fault == "slots_nan":
        slots = s.slots.copy()
        slots[2, 4] = math.nan
        s.set_slots(slots)
        got, expected, u = s.status_name(s.last_status), "NONFINITE_SLOTS", None
    elif fault == "slots_inf_in_place":
        s.set_reference(constant_reference(Config()))
        s.update_slots()
        s.slots[5, 7] = math.inf
        st = s.lib.faults_nmpc_prepare(s._s)
        got, expected, u = s.status_name(st), "NONFINITE_SLOTS", s.feedback(x0)
        assert s.status_name(s.last_status) == "NOT_PREPARED"
    elif fault == "network_nan_at_runtime":

        class Bad(torch.nn.Module):
            def forward(self, z):
                y = torch.tanh(z) * 0.1
                # NaN only far out (fast flight); the build's probes (batches near zero) see a finite model.
                # (y * nan in the other branch would make every Jacobian NaN: 0 * nan in the backward pass)
                return torch.where(z.abs().sum(dim=1, keepdim=True) > 20.0, torch.full_like(y, float("nan")), y)

        path = models.save(Bad(), tmp_path / "bad.pt")
        b = nmpcgen.load(nmpcgen.build(Config(name="badnet"), path, out_dir=tmp_path / "badnet"), raise_on_error=False)
        fast = hover_state(v=(25.0, 0.0, 0.0))
        b.reset(fast)
        b.set_reference(constant_reference(Config()))
        b.prepare()
        got, expected = b.status_name(b.last_status), "NONFINITE_SLOTS"
        u = b.feedback(fast)
        assert b.status_name(b.last_status) == "NOT_PREPARED"
        b.raise_on_error = True
        with pytest.raises(SolverError) as e:
            b.prepare()
        assert e.value.status_name == "NONFINITE_SLOTS"
    elif fault == "not_prepared":
        u = s.feedback(x0)
        got, expected = s.status_name(s.last_status), "NOT_PREPARED"
    else:
        with pytest.raises(InputError) as e:
            if fault == "x0_shape":
                s.feedback(np.zeros(12))
            elif fault == "x0_dtype":
                s.feedback(np.array(["a"] * 13))
            else:
                s.set_reference(np.zeros((10, 17)))
        got = expected = "InputError"
        assert "expected" in str(e.value)
        u = None
    ok = got == expected and (u is None or _admissible(u))
    # the solver recovers
    st1, u1 = _ok_step(s, x0)
    ok = ok and st1 == 0 and _admissible(u1)
    record("runtime fault", fault, ok)
    assert got == expected
    assert u is None or _admissible(u)
    assert st1 == 0


def test_qp_failures_give_status_and_admissible_command(tmp_path):
    # infeasible: rate bounds that cannot be met from a fast spin
    s = nmpcgen.load(
        nmpcgen.build(Config(name="infeas", ocp=OcpConfig(rate_bound=(0.1, 0.1, 0.1))), out_dir=tmp_path / "i"),
        raise_on_error=False,
    )
    x0 = hover_state(w=(15.0, -15.0, 8.0))
    s.reset(x0)
    st, u = _ok_step(s, x0)
    record("qp fault", "infeasible", s.status_name(st) == "QP_INFEASIBLE" and _admissible(u))
    assert s.status_name(st) == "QP_INFEASIBLE" and _admissible(u)
    # iteration cap
    c = Config(name="capped", qp=QpConfig(max_iter=2))
    m = nmpcgen.load(nmpcgen.build(c, out_dir=tmp_path / "m"), raise_on_error=False)
    x0 = hover_state(v=(3.0, 0.0, 0.0))
    m.reset(x0)
    st, u = _ok_step(m, x0, c)
    record("qp fault", "iteration cap", m.status_name(st) == "QP_MAXITER" and _admissible(u))
    assert m.status_name(st) == "QP_MAXITER" and _admissible(u)
    # hover fallback, as configured
    h = Config(name="hoverfb", qp=QpConfig(max_iter=2, fallback="hover"))
    hs = nmpcgen.load(nmpcgen.build(h, out_dir=tmp_path / "h"), raise_on_error=False)
    hs.reset(x0)
    st, u = _ok_step(hs, x0, h)
    ok = hs.status_name(st) == "QP_MAXITER" and np.allclose(u, h.airframe.hover_thrust)
    record("qp fault", "hover fallback", ok)
    assert ok


def _c_build(art, name, out, flags, extra_src):
    harness = out / "harness.c"
    text = (
        extra_src.read_text()
        .replace("solver_", f"{name}_")
        .replace("SOLVER_", f"{name.upper()}_")
        .replace('"solver_nmpc.h"', f'"{name}_nmpc.h"')
    )
    harness.write_text(text)
    exe = out / "harness"
    cmd = [
        "gcc",
        "-std=c99",
        "-Wall",
        "-Wextra",
        "-Werror",
        "-g",
        *flags,
        f"-I{art}",
        str(harness),
        *[str(art / s) for s in c_sources(name)],
        "-o",
        str(exe),
        "-lm",
    ]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return exe


SAN = ["-O1", "-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-fno-omit-frame-pointer"]


# the nominal artefact's matrix is the MLP one's without the network: make test-all
@pytest.mark.parametrize("with_model", [pytest.param(False, marks=pytest.mark.slow), True], ids=["nominal", "mlp"])
def test_c_fault_matrix_under_sanitizers(tmp_path, with_model):
    from pathlib import Path

    name = "sanm" if with_model else "sann"
    model = models.save(models.tanh_mlp(3, 3, seed=4), tmp_path / "m.pt") if with_model else None
    cfg = Config(name=name, ocp=OcpConfig(rate_bound=(4.0, 4.0, 3.0)))
    art = nmpcgen.generate(cfg, model, tmp_path / name)
    exe = _c_build(art, name, tmp_path, SAN, Path(__file__).parent / "c" / "fault_harness.c")
    r = subprocess.run([str(exe)], capture_output=True, text=True, timeout=120)
    print("\n  " + r.stdout.strip().splitlines()[-1])
    n = int(r.stdout.split("faults ")[1].split()[0])
    f = int(r.stdout.split("faults ")[1].split()[2])
    for i in range(n):
        record("C fault (asan+ubsan)", f"{name}#{i}", i >= f)
    assert r.returncode == 0 and "runtime error" not in r.stderr and "AddressSanitizer" not in r.stderr, (
        r.stdout + r.stderr
    )
    # the generated closed-loop example, sanitized
    subprocess.run(
        ["make", "-s", "-C", str(art), "example", f"CFLAGS={' '.join(SAN)}"], check=True, capture_output=True
    )
    r = subprocess.run([str(art / f"main_{name}")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "runtime error" not in r.stderr, r.stdout + r.stderr
    record("C example (asan+ubsan)", name, True)


def test_valgrind_clean_example(tmp_path):
    if shutil.which("valgrind") is None:
        pytest.fail("valgrind not found: run `make setup`")
    art = nmpcgen.generate(Config(name="vg"), None, tmp_path / "vg")
    subprocess.run(["make", "-s", "-C", str(art), "example", "CFLAGS=-O1 -g"], check=True, capture_output=True)
    r = subprocess.run(
        ["valgrind", "--error-exitcode=1", "--leak-check=full", "--errors-for-leak-kinds=all", str(art / "main_vg")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    record("C example (valgrind)", "vg", r.returncode == 0)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "ERROR SUMMARY: 0 errors" in r.stderr


# --------------------------------------------------------------------------------------------
# bad configs generated with hypothesis: every one gives a ConfigError naming a field
_FIELDS = {
    ("airframe", "mass"): st.one_of(st.floats(max_value=0.0), st.text(max_size=3), st.just(float("inf"))),
    ("airframe", "inertia"): st.one_of(
        st.lists(st.floats(0.01, 1), max_size=2), st.lists(st.floats(-1, 0), min_size=3, max_size=3)
    ),
    ("airframe", "max_thrust"): st.floats(max_value=2.0),
    ("ocp", "N"): st.one_of(st.integers(max_value=0), st.integers(min_value=201, max_value=10**6), st.floats(0.5, 9.5)),
    ("ocp", "dt"): st.one_of(
        st.floats(max_value=0.0), st.floats(min_value=10.01, max_value=1e9), st.just(float("nan"))
    ),
    ("ocp", "Q"): st.lists(st.floats(0, 10), max_size=12),
    ("ocp", "R"): st.lists(st.floats(-10, 0), min_size=4, max_size=4),
    ("ocp", "rate_bound"): st.lists(st.floats(-5, 0), min_size=3, max_size=3),
    ("residual", "inputs"): st.lists(st.sampled_from(["speed", "x", "omega"]), min_size=1, max_size=3),
    ("residual", "order"): st.integers().filter(lambda v: v not in (1, 2)),
    ("qp", "max_iter"): st.integers(max_value=0),
    ("qp", "quat_tol"): st.floats(min_value=1.01, max_value=100),
}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(key=st.sampled_from(sorted(_FIELDS)), data=st.data())
def test_generated_bad_configs(key, data):
    table, field = key
    value = data.draw(_FIELDS[key])
    with pytest.raises(ConfigError) as e:
        from_dict({table: {field: value}})
    ok = f"{table}.{field}" in str(e.value)
    record("bad config (hypothesis)", f"{table}.{field}={value!r}", ok)
    assert ok, str(e.value)
