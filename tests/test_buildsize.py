"""The build cost of a wide order-2 residual: configs/race_quad.toml with a 10-input, 6-output MLP.

Its Hessian slots once entered the stage functions as an expanded SX graph: 1.5 MB of C (1.47 MB of it
race_casadi.c), a minute of gcc at 1 GB, and a 9.2 MB vectors.txt.  Now the node is a stage loop
(templates/casadi_rk4_stages.c.j2) and the test vectors keep to a budget; this guards both, and that
``make check`` still proves the artefact with the shorter file (it replays it, and fails on a wrong command).
"""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

import nmpcgen
from nmpcgen import deploy, nets
from nmpcgen.config import load_config

from conftest import ROOT

#: The targets: C of the whole artefact, and vectors.txt.
MAX_C_BYTES = 500_000
MAX_VECTOR_BYTES = 1_000_000
#: The stage functions' file of race_quad (78 KB when this was written; 1.47 MB before the stage loop).
MAX_CASADI_C_BYTES = 150_000


def _make_check(folder):
    return subprocess.run(["make", "check"], cwd=folder, capture_output=True, text=True, timeout=300)


def test_race_quad_order2_build_is_small_and_checks(tmp_path):
    if not shutil.which("make"):
        pytest.skip("make is not installed")
    cfg = load_config(ROOT / "configs" / "race_quad.toml")
    assert (cfg.residual.n_in, cfg.residual.n_out, cfg.residual.order) == (10, 6, 2)
    model = tmp_path / "race_mlp.pt"
    nets.save(nets.mlp(10, 6, 2, 32, seed=0), model)
    out = nmpcgen.build(cfg, model, out_dir=tmp_path / "race")
    c_bytes = {f.name: f.stat().st_size for f in out.iterdir() if f.suffix in (".c", ".h")}
    assert sum(c_bytes.values()) <= MAX_C_BYTES, c_bytes
    assert c_bytes["race_casadi.c"] <= MAX_CASADI_C_BYTES, c_bytes
    vec = out / deploy.VECTORS
    assert vec.stat().st_size <= MAX_VECTOR_BYTES
    steps = int(vec.read_text().split(maxsplit=3)[2])
    assert steps >= deploy.MIN_STEPS
    # the replay passes, with every step's command compared ...
    r = _make_check(out)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"steps {steps}  solver failures 0" in r.stdout
    # ... and fails when the last step's expected command is off by 1e-7
    lines = vec.read_text().splitlines()
    u = [float(v) for v in lines[-1].split()]
    u[0] += 1e-7
    lines[-1] = " ".join("%.17g" % v for v in u)
    vec.write_text("\n".join(lines) + "\n")
    r = _make_check(out)
    m = re.search(r"max \|u0 - expected\| (\S+)", r.stdout)
    assert r.returncode != 0 and m and 5e-8 < float(m.group(1)) < 2e-7, r.stdout + r.stderr


def _variants():
    from nmpcgen.config import Config, ParametersConfig, ResidualConfig, from_dict

    yield (
        "quad-runtime-parameters",
        Config(
            name="t2par",
            residual=ResidualConfig(inputs=("v_body", "u"), outputs=("a_body",), order=2),
            parameters=ParametersConfig(runtime=("mass", "f_ext")),
        ),
    )
    yield "double-integrator", from_dict({"name": "t2di", "model": "double_integrator", "residual": {"order": 2}})


@pytest.mark.parametrize("kind", [k for k, _ in _variants()])
def test_order2_stage_loop_matches_casadi(kind, tmp_path):
    """The stage loop's dyn and lin equal CasADi's expanded graph of the whole node (the reference) on random,
    non-symmetric Hessian slots, away from zbar: with run-time parameters (the loop passes them on) and on
    another model (other NX, NU)."""
    import numpy as np

    from nmpcgen.build import build_module, import_module
    from nmpcgen.ocp import layout_of, nominal_parameters, stage_functions

    cfg = dict(_variants())[kind]
    layout = layout_of(cfg, True)
    model = tmp_path / "m.pt"
    nets.save(nets.mlp(layout.n_in, layout.n_out, 1, 8, seed=1), model)
    out = nmpcgen.generate(cfg, model, out_dir=tmp_path / cfg.name)
    assert "_casadi_stage_k(" in (out / f"{cfg.name}_casadi.c").read_text()
    mod = import_module(build_module(out, cfg.name))
    sf = stage_functions(cfg, layout, "ref")
    assert sf.stages is not None
    ffi, lib = mod.ffi, mod.lib
    rng = np.random.default_rng(3)
    par = nominal_parameters(cfg) * rng.uniform(0.8, 1.2, cfg.npar) if cfg.npar else None
    for _ in range(4):
        x = np.array(cfg.x_rest, dtype=float) + 0.3 * rng.normal(size=cfg.nx)
        if cfg.spec.quaternion is not None:
            qi = cfg.spec.quaternion
            x[qi : qi + 4] /= np.linalg.norm(x[qi : qi + 4])
        u = rng.uniform(0, 1, cfg.nu)
        p = rng.normal(size=layout.nslot)
        xn, xd = np.zeros(cfg.nx), np.zeros(cfg.nx)
        A, B = np.zeros(cfg.nx * cfg.nx), np.zeros(cfg.nx * cfg.nu)
        ptr = [ffi.cast("double *", a.ctypes.data) for a in (x, u, p)]
        extra = [ffi.cast("double *", par.ctypes.data)] if par is not None else []
        outs = [ffi.cast("double *", a.ctypes.data) for a in (xn, A, B)]
        getattr(lib, f"{cfg.name}_casadi_lin")(*ptr, *extra, *outs)
        getattr(lib, f"{cfg.name}_casadi_dyn")(*ptr, *extra, ffi.cast("double *", xd.ctypes.data))
        args = [x, u, p] + ([par] if par is not None else [])
        rx, rA, rB = (np.asarray(v) for v in sf.lin(*args))
        # dyn and lin's x_next: the same stages (gcc -O3 -march=native may round a feature 1 ulp apart in two functions)
        assert np.allclose(xn, xd, rtol=1e-14, atol=1e-15)
        assert np.allclose(xn, rx.ravel(), rtol=1e-13, atol=1e-13)
        assert np.allclose(A, rA.ravel(order="F"), rtol=1e-12, atol=1e-12)
        assert np.allclose(B, rB.ravel(order="F"), rtol=1e-12, atol=1e-12)
        assert np.abs(rB).max() > 1e-3 and np.abs(rA - np.eye(cfg.nx)).max() > 1e-3


def test_every_shipped_config_emits_under_budget(tmp_path):
    """Every configs/*.toml with an MLP of its residual sizes (the bench's 2 x 32 tanh) emits at most 500 KB of
    C (the build-time half of the target is benchmarks/results/buildsize.md's: wall seconds on a shared machine
    are no test)."""
    sizes = {}
    for path in sorted((ROOT / "configs").glob("*.toml")):
        cfg = load_config(path)
        model = tmp_path / f"{path.stem}.pt"
        nets.save(nets.mlp(cfg.residual.n_in, cfg.residual.n_out, 2, 32, seed=0), model)
        out = nmpcgen.generate(cfg, model, out_dir=tmp_path / path.stem)
        sizes[path.stem] = sum(f.stat().st_size for f in out.iterdir() if f.suffix in (".c", ".h"))
    assert len(sizes) >= 5 and max(sizes.values()) <= MAX_C_BYTES, sizes


def _compile_cpu_s(cmd, cwd) -> float:
    import resource

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(cmd, cwd=cwd, check=True, capture_output=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def test_straight_line_stage_functions_compile_light(tmp_path):
    """The order-1 hexa's hexa_casadi.c (one straight-line function of some 9000 statements) is compiled for the
    module with STRAIGHT_LINE_FLAGS: measured in this run against -O3 (the flags of every other source),
    in CPU seconds of gcc, so the load of the machine cancels out (2.4 s against 5.9 s when this was written)."""
    from nmpcgen.build import STRAIGHT_LINE_FLAGS, _is_gcc, compiler, source_flags

    if not _is_gcc(compiler()):
        pytest.skip("the light flags are gcc's")
    cfg = load_config(ROOT / "configs" / "hexa.toml")
    assert cfg.residual.order == 1
    model = tmp_path / "hexa.pt"
    nets.save(nets.mlp(cfg.residual.n_in, cfg.residual.n_out, 2, 32, seed=0), model)
    out = nmpcgen.generate(cfg, model, out_dir=tmp_path / "hexa")
    src = "hexa_casadi.c"
    light = source_flags("hexa", src, (out / src).read_bytes())
    assert light[: len(STRAIGHT_LINE_FLAGS)] == list(STRAIGHT_LINE_FLAGS)
    for other in ("hexa_qp.c", "hexa_nmpc.c"):  # the QP and the RTI driver keep -O3
        assert source_flags("hexa", other, (out / other).read_bytes())[0] == "-O3"
    o3 = ["-O3", *light[len(STRAIGHT_LINE_FLAGS) :]]
    t = {}
    for label, flags in (("light", light), ("O3", o3)):
        t[label] = _compile_cpu_s([compiler(), "-fPIC", *flags, "-c", src, "-o", f"{label}.o"], out)
    assert t["light"] <= 0.6 * t["O3"], t


def test_light_flags_only_for_straight_line_gcc(monkeypatch, tmp_path):
    """The light flags go to a loop-free stage functions' file compiled by gcc; a stage loop (order 2: 1.26x
    slower at -O1), another compiler (clang defines __GNUC__ too) and every other source keep -O3, and
    NMPCGEN_CASADI_CFLAGS overrides the stage functions' flags."""
    from nmpcgen.build import STRAIGHT_LINE_FLAGS, _is_gcc, compiler, source_flags

    line, loop = b"void x_casadi_dyn(void) { w0 = w1 * w2; }\n", b"void f(void) { int i; for (i = 0; i < 3; ++i) ; }\n"
    monkeypatch.delenv("NMPCGEN_CASADI_CFLAGS", raising=False)
    if _is_gcc(compiler()):
        assert source_flags("x", "x_casadi.c", line)[0] == STRAIGHT_LINE_FLAGS[0]
    assert source_flags("x", "x_casadi.c", loop)[0] == "-O3"
    assert source_flags("x", "x_nmpc.c", line)[0] == "-O3"
    fake = tmp_path / "cc"
    fake.write_text("#!/bin/sh\necho '#define __clang__ 1'\necho '#define __GNUC__ 4'\n")
    fake.chmod(0o755)
    monkeypatch.setenv("CC", str(fake))
    assert source_flags("x", "x_casadi.c", line)[0] == "-O3"
    monkeypatch.setenv("NMPCGEN_CASADI_CFLAGS", "-O2 -g")
    assert source_flags("x", "x_casadi.c", loop)[:2] == ["-O2", "-g"]
    assert source_flags("x", "x_nmpc.c", line)[0] == "-O3"


def test_buildsize_report_of_one_tree():
    """``python -m nmpcgen.bench.buildsize`` without ``--before``: the report names the one tree in its rows and
    header, and a build over 10 s reads as a missed target."""
    from nmpcgen.bench.buildsize import markdown

    row = {
        "tree": "after",
        "n_in": 3,
        "n_out": 3,
        "order": 1,
        "N": 10,
        "generate_s": 3.0,
        "build_cpu_s": 7.0,
        "build_load": 0.5,
        "peak_mb": 260.0,
        "c_bytes": 100_000,
        "casadi_c_bytes": 18_000,
        "vectors_bytes": 260_000,
    }
    rows = [
        dict(row, config="fast", build_s=5.0, build_runs_s=[5.0, 5.2]),
        dict(row, config="slow", build_s=10.5, build_runs_s=[10.5, 11.0]),
    ]
    report = {"machine": "x", "before": None, "after": "main@abc", "builds": rows, "steps": {}, "repeat": 2}
    md = markdown(report)
    assert "tree: main@abc." in md and "before:" not in md
    lines = {ln.split("|")[1].strip(): ln for ln in md.splitlines() if ln.startswith(("| fast", "| slow"))}
    assert "| main@abc |" in lines["fast"] and lines["fast"].endswith("| yes |")
    assert lines["slow"].endswith("| no |")
