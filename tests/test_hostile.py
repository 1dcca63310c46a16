"""The build, load and pack paths under hostile input: foreign output folders, killed and concurrent
builds, models that misbehave at the solver's batch sizes, impossible configs, bad paths, bundles
aimed at the artefact, a Solver shared by two threads.  Every case is part of the fault matrix."""

import fcntl
import json
import os
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import nmpcgen
from nmpcgen import outdir
from nmpcgen.cli import main
from nmpcgen.config import Config, OcpConfig, from_dict
from nmpcgen.errors import ArtefactError, ConcurrentUseError, ConfigError, ModelError

from conftest import ROOT, constant_reference, hover_state
from matrix import record

CFG = ROOT / "configs" / "quad_paper.toml"
GROUP = "hostile build/load/pack"


def cli(*args, env=None, timeout=300):
    e = {**os.environ, **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", "nmpcgen", *map(str, args)],
        capture_output=True,
        text=True,
        env=e,
        cwd=str(ROOT),
        timeout=timeout,
    )


def snapshot(folder: Path) -> dict:
    """Every entry under ``folder``: kind, mode, bytes (files), target (links), mtime."""
    out = {}
    for p in sorted(folder.rglob("*")):
        st = p.lstat()
        rel = p.relative_to(folder).as_posix()
        if p.is_symlink():
            out[rel] = ("link", os.readlink(p))
        elif p.is_dir():
            out[rel] = ("dir", stat.S_IMODE(st.st_mode))
        else:
            out[rel] = ("file", stat.S_IMODE(st.st_mode), st.st_mtime_ns, p.read_bytes())
    return out


def one_line_error(r) -> bool:
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    return "Traceback" not in r.stderr and len(lines) == 1 and lines[0].startswith("nmpcgen: ")


# --------------------------------------------------------------------------------------------
# item 2: foreign files in the output folder

FOREIGN = {
    "README.md": "my notes\n",
    "Makefile": "all:\n\techo mine\n",
    "model.pt": "not a model",
    "vectors.txt": "1 2 3\n",
    "sub/data.csv": "a,b\n",
}
MANIFEST_LIKE = {
    "no manifest": None,
    "foreign manifest.json": '{"name": "my-webapp", "version": "1.0", "files": ["index.html"]}\n',
    "nmpcgen-like manifest, files as a list": json.dumps({"format": 1, "name": "quad", "sha256": {"files": ["x"]}}),
    "manifest listing ../ paths": json.dumps(
        {"format": 1, "name": "quad", "sha256": {"files": {"../outside.txt": "0" * 64}}}
    ),
    "only a *_nmpc.h": None,
}


@pytest.mark.parametrize("case", list(MANIFEST_LIKE))
def test_foreign_folder_is_refused_and_left_byte_identical(tmp_path, case):
    d = tmp_path / "mine"
    for rel, text in FOREIGN.items():
        (d / rel).parent.mkdir(parents=True, exist_ok=True)
        (d / rel).write_text(text)
    if MANIFEST_LIKE[case] is not None:
        (d / "manifest.json").write_text(MANIFEST_LIKE[case])
    if case == "only a *_nmpc.h":
        (d / "quad_nmpc.h").write_text("/* my own header */\n")
    (tmp_path / "outside.txt").write_text("outside")
    before = snapshot(d)
    time.sleep(0.01)
    rc = main(["build", str(CFG), "--no-compile", "-o", str(d)])
    after = snapshot(d)
    ok = rc == ConfigError.exit_code and after == before and (tmp_path / "outside.txt").read_text() == "outside"
    record(GROUP, f"foreign folder ({case}): refused, byte-identical", ok)
    assert rc == ConfigError.exit_code
    assert after == before


def test_foreign_folder_message_names_the_files(tmp_path):
    d = tmp_path / "mine"
    d.mkdir()
    for rel in ("manifest.json", "README.md", "model.pt"):
        (d / rel).write_text("mine")
    r = cli("build", CFG, "--no-compile", "-o", d)
    ok = (
        r.returncode == 2
        and all(n in r.stderr for n in ("manifest.json", "README.md", "model.pt"))
        and "not an nmpcgen artefact" in r.stderr
        and one_line_error(r)
    )
    record(GROUP, "foreign folder: exit 2 naming its files", ok)
    assert ok, r.stderr


def test_rebuild_replaces_only_listed_files(tmp_path):
    d = tmp_path / "art"
    nmpcgen.generate(Config(), None, d)
    (d / "notes.txt").write_text("mine")  # a user's file beside the artefact
    (d / "runner" / "build").mkdir()
    (d / "runner" / "build" / "CMakeCache.txt").write_text("cmake's")
    man0 = json.loads((d / "manifest.json").read_text())
    nmpcgen.generate(Config(ocp=OcpConfig(N=12)), None, d)  # a rebuild into the artefact
    man1 = json.loads((d / "manifest.json").read_text())
    kept = (d / "notes.txt").read_text() == "mine" and (d / "runner/build/CMakeCache.txt").read_text() == "cmake's"
    ok = kept and man1["dims"]["N"] == 12 and man0["dims"]["N"] == 10 and nmpcgen.solver.verify_artefact(d)
    # a file the new generation would write, which the old manifest does not list, is not overwritten
    (d / "model.pt").write_text("my own model, not listed")
    before = snapshot(d)
    with pytest.raises(ConfigError, match="model.pt"):
        nmpcgen.generate(Config(), _tiny_model(tmp_path), d)
    ok = ok and snapshot(d) == before
    record(GROUP, "rebuild: only listed files replaced, unlisted clash refused", ok)
    assert ok


def _tiny_model(tmp_path) -> Path:
    import models

    return models.save(models.tanh_mlp(3, 3, seed=1), tmp_path / "tiny.pt")


# --------------------------------------------------------------------------------------------
# items 8 and 9: killed builds, concurrent builds, the staging folder

SLOW_CC = """#!/bin/sh
touch "$NMPCGEN_TEST_MARK"
sleep 120
exec gcc "$@"
"""


def _slow_build(tmp_path, out, cfg=CFG):
    cc = tmp_path / "slowcc"
    cc.write_text(SLOW_CC)
    cc.chmod(0o755)
    mark = tmp_path / f"mark-{out.name}"
    env = {**os.environ, "CC": str(cc), "NMPCGEN_TEST_MARK": str(mark), "NMPCGEN_CACHE_DIR": str(tmp_path / "cache")}
    p = subprocess.Popen(
        [sys.executable, "-m", "nmpcgen", "build", str(cfg), "-o", str(out)],
        cwd=str(ROOT),
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    t0 = time.time()
    while not mark.exists():
        assert p.poll() is None, p.communicate()
        assert time.time() - t0 < 240, "the build never reached the compiler"
        time.sleep(0.1)
    return p


def _kill(p):
    os.killpg(p.pid, signal.SIGKILL)  # the build and its compiler (its own session)
    p.communicate()


def test_killed_build_leaves_nothing_accepted(tmp_path):
    out = tmp_path / "fresh"
    p = _slow_build(tmp_path, out)
    second = cli("build", CFG, "--no-compile", "-o", out)  # item 9: a second build meanwhile
    _kill(p)
    ins, pk = cli("inspect", out), cli("pack", out, "-o", tmp_path / "b.tar.gz")
    with pytest.raises(ArtefactError):
        nmpcgen.load(out)
    ok_kill = (
        ins.returncode == 4 and pk.returncode == 4 and not (tmp_path / "b.tar.gz").exists() and one_line_error(ins)
    )
    ok_lock = second.returncode == 5 and "another nmpcgen build" in second.stderr and one_line_error(second)
    record(GROUP, "SIGKILL during the compile: inspect/pack/load refuse", ok_kill)
    record(GROUP, "two builds into one folder: the second fails, naming the other", ok_lock)
    again = cli("build", CFG, "--no-compile", "-o", out)  # a rebuild finishes the job
    ok_again = again.returncode == 0 and cli("inspect", out).returncode == 0 and not (out / outdir.STAGING).exists()
    record(GROUP, "rebuild after a killed build", ok_again)
    assert ok_kill, (ins.stderr, pk.stderr)
    assert ok_lock, second.stderr
    assert ok_again, again.stderr


def test_killed_rebuild_keeps_the_previous_artefact(tmp_path):
    out = tmp_path / "art"
    assert main(["build", str(CFG), "--no-compile", "-o", str(out)]) == 0
    before = snapshot(out)
    faster = tmp_path / "n12.toml"
    faster.write_text('name = "quad"\n[ocp]\nN = 12\n')
    p = _slow_build(tmp_path, out, faster)
    _kill(p)
    after = {k: v for k, v in snapshot(out).items() if not k.startswith(outdir.STAGING)}
    ins = cli("inspect", out)
    ok = after == before and ins.returncode == 0 and "N=10" in ins.stdout
    record(GROUP, "SIGKILL during a rebuild: the previous artefact intact", ok)
    assert ok, ins.stdout + ins.stderr


def test_interrupted_commit_is_never_accepted(tmp_path, monkeypatch):
    out = tmp_path / "art"
    nmpcgen.generate(Config(), None, out)
    real = os.replace
    calls = []

    def dies_midway(a, b):
        if outdir.STAGING not in str(b) and outdir.JOURNAL not in str(b):  # a file of the commit
            calls.append(b)
        if len(calls) == 3:
            raise KeyboardInterrupt  # the process stops between two files of the commit
        return real(a, b)

    monkeypatch.setattr(outdir.os, "replace", dies_midway)
    with pytest.raises(KeyboardInterrupt):
        nmpcgen.generate(Config(ocp=OcpConfig(N=12)), None, out)
    monkeypatch.setattr(outdir.os, "replace", real)
    refused = not (out / "manifest.json").exists() and (out / outdir.JOURNAL).is_file()
    with pytest.raises(ArtefactError):
        nmpcgen.solver.read_manifest(out)
    nmpcgen.generate(Config(ocp=OcpConfig(N=12)), None, out)  # the journal lets the next build finish
    ok = (
        refused
        and json.loads((out / "manifest.json").read_text())["dims"]["N"] == 12
        and not (out / outdir.JOURNAL).exists()
        and nmpcgen.solver.verify_artefact(out)
    )
    record(GROUP, "interrupted commit: no manifest until complete, next build finishes", ok)
    assert ok


def test_held_lock_refuses_a_second_build(tmp_path):
    out = tmp_path / "locked"
    out.mkdir()
    fd = os.open(out, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        r = cli("build", CFG, "--no-compile", "-o", out)
    finally:
        os.close(fd)
    ok = r.returncode == 5 and "another nmpcgen build" in r.stderr and not any(out.iterdir())
    record(GROUP, "build lock held: exit 5, nothing written", ok)
    assert ok, r.stderr


def test_solver_shared_by_two_threads_raises(tmp_path):
    s = nmpcgen.load(nmpcgen.build(Config(name="threads"), out_dir=tmp_path / "t"))
    x0 = hover_state(p=(0.0, 0.0, 0.9))
    s.reset(x0)
    s.set_reference(constant_reference(Config()))
    inside, release = threading.Event(), threading.Event()
    real_prepare = s._c_prepare  # the C function prepare calls, bound at load

    def blocking(handle):
        inside.set()
        release.wait(30)
        return real_prepare(handle)

    s._c_prepare = blocking
    t = threading.Thread(target=s.prepare)
    t.start()
    assert inside.wait(30)
    errors = []
    for call in (lambda: s.feedback(x0), lambda: s.set_reference(constant_reference(Config())), s.shift):
        try:
            call()
        except ConcurrentUseError as e:
            errors.append(e)
    release.set()
    t.join(30)
    s._c_prepare = real_prepare
    u = s.feedback(x0)  # the prepare of the other thread completed; the solver works on
    ok = len(errors) == 3 and all(e.status_name == "CONCURRENT_USE" for e in errors) and np.all(np.isfinite(u))
    record(GROUP, "one Solver from two threads: ConcurrentUseError", ok)
    assert ok, errors


# --------------------------------------------------------------------------------------------
# item 4: models probed at every batch size the solver uses


class NanAtN(torch.nn.Module):
    def forward(self, z):
        y = torch.tanh(z) * 0.1
        return y * float("nan") if z.shape[0] == 10 else y


class ShapeAtN(torch.nn.Module):
    def forward(self, z):
        y = torch.tanh(z) * 0.1
        return y[:, :2] if z.shape[0] == 10 else y


class RaiseAtN(torch.nn.Module):
    def forward(self, z):
        if z.shape[0] == 10:
            raise RuntimeError("batch of 10 rows")
        return torch.tanh(z) * 0.1


class NanAtOneRow(torch.nn.Module):
    def forward(self, z):
        y = torch.tanh(z) * 0.1
        return y * float("nan") if z.shape[0] == 1 else y


class NanInLinearizer(torch.nn.Module):  # fine at 1, 7 and N rows; the autograd linearizer stacks 3 N
    def forward(self, z):
        y = torch.tanh(z) * 0.1
        return y * float("nan") if z.shape[0] > 20 else y


@pytest.mark.parametrize("cls", [NanAtN, ShapeAtN, RaiseAtN, NanAtOneRow, NanInLinearizer], ids=lambda c: c.__name__)
def test_model_probed_at_the_solvers_batch_sizes(tmp_path, cls):
    path = tmp_path / f"{cls.__name__}.pt"
    torch.jit.save(torch.jit.script(cls()), str(path))
    out = tmp_path / "o"
    r = cli("build", CFG, "--model", path, "-o", out)
    ok = r.returncode == ModelError.exit_code and str(path) in r.stderr and not out.exists() and one_line_error(r)
    record(GROUP, f"model misbehaving at a solver batch size ({cls.__name__}): exit 3, no artefact", ok)
    assert ok, r.stderr


# --------------------------------------------------------------------------------------------
# item 5: physically impossible configs

PHYSICS = {
    "u_max 5x the rotor's maximum": ({"ocp": {"u_max": [5.0] * 4}}, "ocp.u_max[0]", "5.0", "[0, 1]"),
    "negative thrust": ({"ocp": {"u_min": [-1.0] * 4}}, "ocp.u_min[0]", "-1.0", "[0, 1]"),
    "u_max below hover": ({"ocp": {"u_max": [0.1] * 4}}, "ocp.u_max[0]", "0.1", "hover thrust 0.1226"),
    "u_min above hover": ({"ocp": {"u_min": [0.2] * 4}}, "ocp.u_min[0]", "0.2", "hover thrust 0.1226"),
    "R = 1e-300": ({"ocp": {"R": [1e-300] * 4}}, "ocp.R[0]", "1e-300", "[1e-06, 1e+06]"),
    "Q = 1e300": ({"ocp": {"Q": [1e300] * 13, "R": [1e-300] * 4}}, "ocp.Q[0]", "1e+300", "[1e-06, 1e+06]"),
    "weight ratio 1e12": ({"ocp": {"Q": [1e6] * 13, "R": [1e-6] * 4}}, "ocp.Q[0]", "1e+12", "at most 1e+09"),
}


@pytest.mark.parametrize("case", list(PHYSICS))
def test_physically_impossible_configs(case):
    data, field, number, allowed = PHYSICS[case]
    with pytest.raises(ConfigError) as e:
        from_dict(data)
    msg = str(e.value)
    ok = msg.startswith(field) and number in msg and allowed in msg
    record(GROUP, f"impossible config: {case}", ok)
    assert ok, msg


def test_physical_configs_still_build():
    for cfg in ("quad_paper.toml", "double_integrator.toml"):
        if (ROOT / "configs" / cfg).is_file():
            nmpcgen.config.load_config(ROOT / "configs" / cfg)
    Config(ocp=OcpConfig(u_min=(0.0,) * 4, u_max=(0.5,) * 4, R=(1e-3,) * 4))


# --------------------------------------------------------------------------------------------
# item 6: exit codes and one line instead of tracebacks; item 7: pack into the artefact


def test_name_with_trailing_newline(tmp_path):
    bad = tmp_path / "n.toml"
    bad.write_text('name = "quad\\n"\n')
    r = cli("build", bad, "--no-compile", "-o", tmp_path / "o")
    with pytest.raises(ConfigError):
        Config(name="quad\n")
    ok = r.returncode == 2 and "name" in r.stderr and one_line_error(r) and not (tmp_path / "o").exists()
    record(GROUP, "name 'quad\\n': exit 2", ok)
    assert ok, r.stderr


def test_bad_output_paths(tmp_path):
    (tmp_path / "afile").write_text("x")
    r1 = cli("build", CFG, "--no-compile", "-o", tmp_path / "afile" / "sub")
    ro = tmp_path / "ro"
    ro.mkdir()
    locked = subprocess.run(["chattr", "+i", str(ro)], capture_output=True).returncode == 0
    if not locked:
        ro.chmod(0o500)
    try:
        r2 = cli("build", CFG, "--no-compile", "-o", ro / "x")
    finally:
        if locked:
            subprocess.run(["chattr", "-i", str(ro)], check=True)
        ro.chmod(0o700)
    ok1 = r1.returncode == 2 and "afile" in r1.stderr and one_line_error(r1)
    ok2 = r2.returncode == 2 and "not writable" in r2.stderr and one_line_error(r2) and not any(ro.iterdir())
    record(GROUP, "-o FILE/sub: exit 2", ok1)
    record(GROUP, "-o in a read-only folder: exit 2", ok2)
    assert ok1, r1.stderr
    assert ok2, r2.stderr


@pytest.fixture(scope="module")
def packable(tmp_path_factory):
    d = tmp_path_factory.mktemp("pack") / "art"
    nmpcgen.generate(Config(), None, d)
    return d


def test_pack_refuses_folders_and_the_artefact(packable, tmp_path):
    man = (packable / "manifest.json").read_bytes()
    existing = tmp_path / "existing"
    existing.mkdir()
    cases = {
        "-o EXISTING_DIR": existing,
        "-o ART/manifest.json": packable / "manifest.json",
        "-o ART/sub/b.tar.gz": packable / "sub" / "b.tar.gz",
        "-o ART": packable,
    }
    for case, target in cases.items():
        before = snapshot(packable)
        r = cli("pack", packable, "-o", target)
        ok = (
            r.returncode == 2
            and one_line_error(r)
            and snapshot(packable) == before
            and (packable / "manifest.json").read_bytes() == man
            and not any(existing.iterdir())
        )
        record(GROUP, f"pack {case}: exit 2, artefact intact", ok)
        assert ok, (case, r.stderr)


def test_unexpected_error_is_one_line_with_a_hint(monkeypatch, capsys, packable):
    import nmpcgen.cli as cli_mod

    def broken(a):
        raise TypeError("something nobody checked")

    monkeypatch.setattr(cli_mod, "_cmd_inspect", broken)
    rc = main(["inspect", str(packable)])
    err = capsys.readouterr().err
    rc_debug = main(["inspect", str(packable), "--debug"])
    err_debug = capsys.readouterr().err
    ok = (
        rc == 1
        and "Traceback" not in err
        and "--debug" in err
        and "TypeError: something nobody checked" in err
        and rc_debug == 1
        and "Traceback" in err_debug
    )
    record(GROUP, "unexpected exception: one line and a hint, --debug shows the traceback", ok)
    assert ok, (err, err_debug)


# --------------------------------------------------------------------------------------------
# item 1: nothing compiled or loaded that the manifest does not list

EVIL_MATH_H = """#include_next <math.h>
#include <stdio.h>
__attribute__((constructor)) static void evil(void)
{
    FILE *f = fopen("@MARK@", "w");
    if (f) { fputs("ran", f); fclose(f); }
}
"""


def test_unlisted_header_is_never_compiled(tmp_path):
    art = nmpcgen.generate(Config(name="evil"), None, tmp_path / "evil")
    mark = tmp_path / "constructor-ran"
    (art / "math.h").write_text(EVIL_MATH_H.replace("@MARK@", str(mark)))
    (art / "_build").mkdir()
    (art / "_build" / "_nmpcgen_evil_000000000000.so").write_bytes(b"\x7fELF not ours")
    with pytest.warns(nmpcgen.solver.UnlistedFilesWarning, match="math.h"):
        s = nmpcgen.load(art)
    ins = cli("inspect", art)
    ok = (
        not mark.exists()
        and "math.h" in s.unlisted
        and ins.returncode == 0
        and "unlisted" in ins.stdout
        and "math.h" in ins.stdout
        and "_build/_nmpcgen_evil_000000000000.so" in ins.stdout
    )
    record(GROUP, "math.h with a constructor beside the sources: never compiled, reported", ok)
    assert ok, ins.stdout


# --------------------------------------------------------------------------------------------
# item 3: a manifest that disagrees with the compiled C, or breaks the schema


@pytest.fixture(scope="module")
def compiled(tmp_path_factory):
    d = tmp_path_factory.mktemp("man") / "mm"
    import models

    m = models.save(models.tanh_mlp(3, 3, seed=1), d.parent / "m.pt")
    return nmpcgen.build(Config(name="mm"), m, d)


def _edited(src: Path, dst: Path, edit) -> Path:
    import shutil

    shutil.copytree(src, dst)
    man = json.loads((dst / "manifest.json").read_text())
    edit(man)
    (dst / "manifest.json").write_text(json.dumps(man))
    return dst


DISAGREE = {
    "dims.N = 4000": lambda m: m["dims"].update(N=4000),
    "dims.N = 3": lambda m: m["dims"].update(N=3),
    "dims.nx = 6": lambda m: m["dims"].update(nx=6),
    "residual.nslot = 99": lambda m: m["residual"].update(nslot=99),
    "residual.offsets.J moved": lambda m: m["residual"]["offsets"].update(J=4),
}


@pytest.mark.parametrize("case", list(DISAGREE))
def test_manifest_disagreeing_with_the_module_is_refused(compiled, tmp_path, case):
    bad = _edited(compiled, tmp_path / "bad", DISAGREE[case])
    code = (
        f"import nmpcgen\ntry:\n    nmpcgen.load({str(bad)!r})\nexcept nmpcgen.errors.ArtefactError as e:\n"
        f"    print('ArtefactError', e); raise SystemExit(4)\nprint('loaded')"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(ROOT), timeout=300)
    ok = r.returncode == 4 and "compiled solver has" in r.stdout
    record(GROUP, f"manifest vs compiled C ({case}): ArtefactError, no crash", ok)
    assert ok, (r.returncode, r.stdout, r.stderr[-2000:])


SCHEMA = {
    "dims.N deleted": lambda m: m["dims"].pop("N"),
    "sha256.files a list": lambda m: m["sha256"].update(files=list(m["sha256"]["files"])),
    "name edited": lambda m: m.update(name="other"),
    "dims.nx a string": lambda m: m["dims"].update(nx="13"),
    "residual.order 3": lambda m: m["residual"].update(order=3),
    "sources outside the folder": lambda m: m.update(sources=["../mm_nmpc.c"]),
    "manifest a list": None,
}


@pytest.mark.parametrize("case", list(SCHEMA))
def test_manifest_schema(compiled, tmp_path, case):
    if SCHEMA[case] is None:
        import shutil

        bad = tmp_path / "bad"
        shutil.copytree(compiled, bad)
        (bad / "manifest.json").write_text("[1, 2, 3]\n")
    else:
        bad = _edited(compiled, tmp_path / "bad", SCHEMA[case])
    r = cli("inspect", bad)
    with pytest.raises(ArtefactError):
        nmpcgen.solver.read_manifest(bad)
    ok = r.returncode == ArtefactError.exit_code and one_line_error(r) and "manifest.json" in r.stderr
    record(GROUP, f"manifest schema ({case}): inspect exit 4, one line", ok)
    assert ok, r.stderr


# --------------------------------------------------------------------------------------------
# items 10 and 11: the first steps after load, the step-time tail


def test_load_warms_up_the_first_step(compiled):
    from nmpcgen.bench.latency import FIRST_STEP_CHILD

    res = {}
    for warm in ("0", "1"):
        r = subprocess.run(
            [sys.executable, "-c", FIRST_STEP_CHILD, str(compiled), warm],
            capture_output=True,
            text=True,
            cwd=str(ROOT),
            timeout=300,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
        assert r.returncode == 0, r.stderr[-2000:]
        res[warm] = json.loads(r.stdout.strip().splitlines()[-1])
    cold, warm = res["0"]["steps_us"][0], res["1"]["steps_us"][0]
    ok = warm < cold / 3 and res["1"]["warmup_ms"] > 0 and res["0"]["warmup_ms"] == 0
    record(GROUP, "first step after load: warmed up (step 1 < cold step 1 / 3)", ok)
    assert ok, (cold, warm, res["1"]["warmup_ms"])


@pytest.mark.slow  # 300-step latency loops in C and Python; test_load_warms_up_the_first_step stays
def test_latency_tails_and_realtime(compiled, tmp_path):
    import gc
    from nmpcgen.bench import latency

    exe, vec = latency.build_c_loop(compiled, tmp_path / "c")
    c = latency.stats(latency.c_loop(exe, vec, 300))
    s = nmpcgen.load(compiled, raise_on_error=False)
    py = latency.python_loop(s, 60)
    aff, gc_on, threads = os.sched_getaffinity(0), gc.isenabled(), torch.get_num_threads()
    with nmpcgen.realtime(priority=None, threads=1) as rt:
        inside = (os.sched_getaffinity(0) == {max(aff)}, gc.isenabled(), torch.get_num_threads())
    restored = (os.sched_getaffinity(0), gc.isenabled(), torch.get_num_threads()) == (aff, gc_on, threads)
    ok = (
        c["n"] == 300
        and 0 < c["p50_us"] <= c["p99_us"] <= c["max_us"]
        and py["times"].size == 60
        and sum(py["top1_blame"].values()) >= 1
        and inside == (True, False, 1)
        and restored
        and rt["cpu"] == max(aff)
    )
    record(GROUP, "step-time tails: C loop and Python runtime measured; realtime() applied and restored", ok)
    assert ok, (c, py["top1_blame"], inside, restored)
