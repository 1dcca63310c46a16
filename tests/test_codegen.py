"""Generated C: strict C99, reproducible, prefixed, self-contained; the build and the loader."""

import re
import subprocess

import numpy as np
import pytest

import nmpcgen
from nmpcgen import codegen
from nmpcgen.build import build_module, compile_strict
from nmpcgen.config import Config, OcpConfig, load_config
from nmpcgen.errors import ArtefactError, BuildError
from nmpcgen.ocp import layout_of, stage_functions

from conftest import constant_reference, hover_state


@pytest.fixture(scope="module")
def quad(gen_dir):
    return nmpcgen.build(Config(), out_dir=gen_dir / "quad")


def test_strict_c99(quad, configs_dir, gen_dir):
    compile_strict(quad, "quad")
    race = nmpcgen.generate(
        load_config(configs_dir / "race_quad.toml").replace(name="racestrict"), out_dir=gen_dir / "racestrict"
    )
    compile_strict(race, "racestrict")


def test_regeneration_is_byte_identical(tmp_path):
    cfg = Config(ocp=OcpConfig(rate_bound=(3.0, 3.0, 2.0)))
    a = nmpcgen.generate(cfg, out_dir=tmp_path / "a")
    b = nmpcgen.generate(cfg, out_dir=tmp_path / "b")
    fa = sorted(str(p.relative_to(a)) for p in a.rglob("*") if p.is_file())
    assert fa == sorted(str(p.relative_to(b)) for p in b.rglob("*") if p.is_file())
    for name in fa:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    # unchanged content is not rewritten (make stays incremental)
    mtime = (a / "quad_nmpc.c").stat().st_mtime_ns
    nmpcgen.generate(cfg, out_dir=tmp_path / "a")
    assert (a / "quad_nmpc.c").stat().st_mtime_ns == mtime


def test_no_host_paths_or_timestamps(quad):
    host = str(quad.resolve().parents[1])
    for f in quad.iterdir():
        if f.is_file() and f.suffix in (".c", ".h", ".json", ".md", ""):
            text = f.read_text(errors="replace")
            assert host not in text, f
            assert "/root" not in text and "/home/" not in text and "/tmp/" not in text, f
            assert not re.search(r"20\d\d-\d\d-\d\d[ T]\d\d:\d\d", text), f


def test_expected_files_and_manifest(quad):
    names = {p.name for p in quad.iterdir() if p.is_file()} | {f"runner/{p.name}" for p in (quad / "runner").iterdir()}
    for want in (
        "quad_nmpc.h",
        "quad_nmpc.c",
        "quad_qp.h",
        "quad_qp.c",
        "quad_casadi.h",
        "quad_casadi.c",
        "quad_cffi.h",
        "Makefile",
        "main_quad.c",
        "README.md",
        "manifest.json",
    ):
        assert want in names
    man = nmpcgen.solver.verify_artefact(quad)
    assert man["dims"]["N"] == 10 and man["residual"] is None
    assert set(man["sha256"]["files"]) == names - {"manifest.json"}


def test_exported_symbols_are_prefixed(quad):
    subprocess.run(["make", "-s", "-C", str(quad), "static"], check=True, capture_output=True)
    out = subprocess.run(
        ["nm", "-g", "--defined-only", str(quad / "libquad_nmpc.a")], capture_output=True, text=True, check=True
    ).stdout
    syms = [ln.split()[-1] for ln in out.splitlines() if re.match(r"^[0-9a-f]+ [A-Z] ", ln)]
    assert syms and all(s.startswith("quad_") for s in syms), syms


def test_example_runs_hover(quad):
    r = subprocess.run(["make", "-s", "-C", str(quad), "example"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([str(quad / "main_quad")], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "position" in r.stdout


def test_emitted_c_matches_casadi(gen_dir):
    """The C emitted from the CasADi graph computes what CasADi computes (order-2 residual,
    two output blocks, rate bounds)."""
    import models
    from nmpcgen.config import ResidualConfig

    res = ResidualConfig(inputs=("v_body", "w"), outputs=("a_body", "alpha_body"), order=2)
    cfg = Config(name="emitchk", residual=res, ocp=OcpConfig(rate_bound=(2.0, 2.0, 1.0)))
    layout = layout_of(cfg, True)
    model, _ = models.quadratic(6, 6, seed=2)
    out = nmpcgen.build(cfg, models.save(model, gen_dir / "emitchk.pt"), out_dir=gen_dir / "emitchk")
    from nmpcgen.build import import_module

    mod = import_module(build_module(out, "emitchk"))
    sf = stage_functions(cfg, layout, "ref")
    rng = np.random.default_rng(1)
    for _ in range(5):
        x = hover_state(v=rng.normal(size=3), w=rng.normal(size=3))
        q = rng.normal(size=4)
        x[3:7] = q / np.linalg.norm(q)
        u = rng.uniform(0, 1, 4)
        p = rng.normal(size=layout.nslot)
        xn = np.zeros(13)
        A = np.zeros(13 * 13)
        B = np.zeros(13 * 4)
        c = mod.ffi.cast
        mod.lib.emitchk_casadi_lin(
            c("double *", x.ctypes.data),
            c("double *", u.ctypes.data),
            c("double *", p.ctypes.data),
            c("double *", xn.ctypes.data),
            c("double *", A.ctypes.data),
            c("double *", B.ctypes.data),
        )
        rx, rA, rB = (np.asarray(v) for v in sf.lin(x, u, p))
        assert np.allclose(xn, rx.ravel(), rtol=1e-13, atol=1e-13)
        assert np.allclose(A, rA.ravel(order="F"), rtol=1e-12, atol=1e-12)
        assert np.allclose(B, rB.ravel(order="F"), rtol=1e-12, atol=1e-12)


def test_two_solvers_one_process(gen_dir, configs_dir):
    a = nmpcgen.load(nmpcgen.build(Config(name="alpha"), out_dir=gen_dir / "alpha"))
    cfg_b = load_config(configs_dir / "race_quad.toml").replace(name="beta")
    from nmpcgen.config import ResidualConfig

    cfg_b = cfg_b.replace(residual=ResidualConfig())
    b = nmpcgen.load(nmpcgen.build(cfg_b, out_dir=gen_dir / "beta"))
    assert (a.N, b.N) == (10, 20)
    x0 = hover_state()
    for s, cfg in ((a, Config()), (b, cfg_b)):
        s.reset(x0)
        s.set_reference(constant_reference(cfg))
        s.prepare()
        u = s.feedback(x0)
        assert np.all(u > cfg.airframe.hover_thrust)  # climbing towards z = 1
    assert a.lib is not b.lib


def test_rebuild_only_when_inputs_change(tmp_path):
    out = nmpcgen.build(Config(name="cache"), out_dir=tmp_path / "c")
    m1 = build_module(out, "cache")
    t1 = m1.stat().st_mtime_ns
    assert build_module(out, "cache") == m1 and m1.stat().st_mtime_ns == t1
    nmpcgen.build(Config(name="cache", ocp=OcpConfig(N=12)), out_dir=tmp_path / "c")
    m2 = build_module(out, "cache")
    assert m2 != m1 and m2.is_file() and m1.is_file()  # both cached (pruned after 30 days unused)
    assert not (out / "_build").exists() and m2.parent != out  # the module lives in the private cache


def test_build_error_carries_compiler_output(tmp_path):
    out = nmpcgen.generate(Config(name="broken"), out_dir=tmp_path / "b")
    src = out / "broken_qp.c"
    src.write_text(src.read_text() + "\nthis is not C;\n")
    with pytest.raises(BuildError) as e:
        build_module(out, "broken")
    assert e.value.returncode != 0 and "broken_qp.c" in e.value.output and e.value.command[0]
    with pytest.raises(ArtefactError, match="content changed"):
        nmpcgen.load(out)


def test_templates_are_packaged():
    import tomllib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    py = tomllib.loads((root / "pyproject.toml").read_text())
    assert py["tool"]["setuptools"]["package-dir"]["nmpcgen.templates"] == "templates"
    for t, _ in codegen.TEMPLATES:
        for name in {t.format(runner=r) for r in codegen.RUNNERS.values()}:  # the runner's variants
            assert (root / "templates" / name).is_file(), name
    # every template under templates/ (the benchmark harnesses too) goes into the wheel
    from fnmatch import fnmatch

    globs = [Path(g) for g in py["tool"]["setuptools"]["package-data"]["nmpcgen.templates"]]
    for f in (root / "templates").rglob("*.j2"):
        rel = f.relative_to(root / "templates")
        assert any(rel.parent == g.parent and fnmatch(rel.name, g.name) for g in globs), rel


def test_templates_branch_on_backend_flags_not_names():
    """The templates read the backend description's flags (``backend.slots_in_c``, ...: nmpcgen.backends), never
    compare a backend's name: a new backend is one more entry in BACKENDS, not an edit of every template."""
    from nmpcgen.backends import BACKENDS
    from nmpcgen.templating import template_dir

    tags = 0
    for t in sorted(template_dir().rglob("*.j2")):
        for tag in re.findall(r"{%.*?%}|{{.*?}}", t.read_text(), re.S):
            tags += 1
            named = [n for n in BACKENDS if f'"{n}"' in tag or f"'{n}'" in tag]
            assert not named, f"{t.name}: {tag!r} compares the backend's name {named}; read a flag of backends.Backend"
    assert tags > 500  # the templates were read
