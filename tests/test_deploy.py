"""Deploying on a Jetson-class board: test vectors, native and cross-compiled (qemu-aarch64) replay,
the libtorch C++ runner, source bundles and their reproducibility.

The tools come from ``make setup`` (gcc-aarch64-linux-gnu, qemu-user, cmake, g++); a missing one
fails the test with that hint instead of skipping it.
"""

import io
import json
import os
import re
import shutil
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

import nmpcgen
from nmpcgen import cli, deploy, nets
from nmpcgen.build import BUILD_DIR, _arch_flags
from nmpcgen.config import Config
from nmpcgen.residual import Linearizer

from conftest import ROOT

NAME = "jet"
TOL = 1e-9
RUNNER_STEPS = 200
QEMU = ["qemu-aarch64", "-L", "/usr/aarch64-linux-gnu"]
EM_AARCH64 = 183
#: Variables of the calling environment (CI, an outer make) that would change what the artefact's
#: Makefile or cmake build; the tests set what they need explicitly.
_BUILD_VARS = (
    "CC",
    "CXX",
    "AR",
    "CFLAGS",
    "CXXFLAGS",
    "CPPFLAGS",
    "LDFLAGS",
    "ARCH_FLAGS",
    "CROSS_COMPILE",
    "RUN",
    "MAKEFLAGS",
    "MFLAGS",
    "MAKELEVEL",
    "CMAKE_PREFIX_PATH",
    "NMPCGEN_ARCH_FLAGS",
)


def need(tool: str) -> str:
    path = shutil.which(tool)
    if path is None:
        pytest.fail(
            f"{tool} not found on PATH: run `make setup` (it installs gcc-aarch64-linux-gnu, "
            f"qemu-user, cmake and g++ with apt-get)"
        )
    return path


def clean_env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in _BUILD_VARS}
    env.update(extra)
    return env


def run(cmd, cwd, env=None, timeout=300) -> str:
    """Run ``cmd``; return stdout + stderr, failing the test with them on a non-zero exit."""
    r = subprocess.run(cmd, cwd=cwd, env=env or clean_env(), capture_output=True, text=True, timeout=timeout)
    out = r.stdout + r.stderr
    assert r.returncode == 0, f"{' '.join(map(str, cmd))} exited {r.returncode}:\n{out[-4000:]}"
    return out


def worst_u(output: str) -> float:
    m = re.search(r"max \|u0 - expected\| (\S+)", output)
    assert m, output
    return float(m.group(1))


def copy_sources(art: Path, dest: Path) -> Path:
    """The artefact's sources (what a bundle holds) in a fresh folder, so builds do not share objects."""
    for rel in deploy.bundle_files(art):
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(art / rel, dest / rel)
    return dest


def elf_machine(path: Path) -> int:
    head = path.read_bytes()[:20]
    assert head[:4] == b"\x7fELF", f"{path} is not an ELF file"
    return int.from_bytes(head[18:20], "little" if head[5] == 1 else "big")


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    """A float64 tanh MLP residual, saved as portable TorchScript (no debug records with host paths)."""
    path = tmp_path_factory.mktemp("deploy_model") / "residual.pt"
    nets.save(nets.mlp(3, 3, 1, 16, dtype=torch.float64), path)
    path.write_bytes(deploy.portable_torchscript(path.read_bytes()))
    return path


@pytest.fixture(scope="module")
def art(tmp_path_factory, model_file):
    return nmpcgen.build(Config(name=NAME), model_file, out_dir=tmp_path_factory.mktemp("deploy") / NAME)


@pytest.fixture(scope="module")
def bundle(art, tmp_path_factory):
    out = tmp_path_factory.mktemp("bundle") / f"{NAME}.tar.gz"
    assert cli.main(["pack", str(art), "-o", str(out)]) == 0
    return out


# ------------------------------------------------------------------------------------------------
# test vectors


def test_vectors_come_from_the_python_runtime(art):
    man = nmpcgen.solver.verify_artefact(art)
    assert deploy.VECTORS in man["sha256"]["files"]
    solver = nmpcgen.load(art)
    N, nslot, nin = solver.N, solver.nslot, solver.nin
    data = (art / deploy.VECTORS).read_bytes()
    assert data.startswith(f"nmpcgen-vectors 1 {deploy.vector_steps(N, nslot)}\n".encode())
    rec = deploy.parse_vectors(data, N, nslot)
    assert deploy.MIN_STEPS <= rec.steps <= 200
    # the slots are the real linearizer's at the recorded expansion points, and not trivial
    lin = Linearizer.load(art / f"{NAME}_linearizer.pt")
    for t in (0, rec.steps // 2, rec.steps - 1):
        assert np.array_equal(lin(rec.slots[t][:, :nin]), rec.slots[t])
    assert np.abs(rec.slots[:, :, nin:]).max() > 1e-3
    # the commands move: a real closed loop, converging onto the circle
    assert np.ptp(rec.u0, axis=0).min() > 1e-3
    err = np.linalg.norm(rec.x0[-1, :3] - rec.yref[-1, 0, :3])
    assert err < 0.05, err
    # flying again reproduces the file byte for byte
    assert deploy.format_vectors(deploy.fly_check(solver, rec.steps)) == data


def test_rebuild_is_byte_identical(art, model_file, tmp_path):
    other = nmpcgen.build(Config(name=NAME), model_file, out_dir=tmp_path / NAME)
    names = deploy.bundle_files(art)
    assert names == deploy.bundle_files(other)
    for rel in names:
        assert (art / rel).read_bytes() == (other / rel).read_bytes(), rel
    assert deploy.pack_bytes(art) == deploy.pack_bytes(other)


def test_portable_torchscript(model_file, tmp_path):
    raw = tmp_path / "raw.pt"
    nets.save(nets.mlp(3, 3, 1, 16, dtype=torch.float64, seed=3), raw)
    data = raw.read_bytes()
    assert deploy.torchscript_debug_records(data)  # torch's own archives name source files
    clean = deploy.portable_torchscript(data)
    assert deploy.torchscript_debug_records(clean) == []
    assert deploy.portable_torchscript(clean) == clean
    for info in zipfile.ZipFile(io.BytesIO(clean)).infolist():
        assert info.date_time == (1980, 1, 1, 0, 0, 0)
        assert (info.header_offset + 30 + len(info.filename) + len(info.extra)) % 64 == 0
    (tmp_path / "clean.pt").write_bytes(clean)
    z = torch.randn(5, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    a, b = torch.jit.load(str(raw)), torch.jit.load(str(tmp_path / "clean.pt"))
    assert torch.equal(a(z), b(z))
    assert deploy.portable_torchscript(b"not a zip") == b"not a zip"


# ------------------------------------------------------------------------------------------------
# the C example: native and cross-compiled


def test_make_check_native(art, tmp_path):
    need("gcc")
    need("make")
    src = copy_sources(art, tmp_path)
    out = run(["make", "-j2", "all", "check"], src)
    assert worst_u(out) <= TOL
    assert "solver failures 0" in out
    print(f"native make check: {out.strip().splitlines()[-1]}")


def test_cross_compile_aarch64_under_qemu(art, tmp_path):
    need("aarch64-linux-gnu-gcc")
    need(QEMU[0])
    assert Path(QEMU[2]).is_dir(), f"{QEMU[2]} missing: run `make setup` (libc6-dev-arm64-cross)"
    src = copy_sources(art, tmp_path)
    out = run(["make", "-j2", "CROSS_COMPILE=aarch64-linux-gnu-", f"RUN={' '.join(QEMU)}", "all", "check"], src)
    for binary in (f"main_{NAME}", f"{NAME}_nmpc.o", f"lib{NAME}_nmpc.so"):
        assert elf_machine(src / binary) == EM_AARCH64, binary
    assert worst_u(out) <= TOL  # against the Python runtime's x86-64 commands
    assert "solver failures 0" in out
    print(f"aarch64 under qemu: {out.strip().splitlines()[-1]}")


# ------------------------------------------------------------------------------------------------
# the libtorch runner


def cmake_build(runner_src: Path, build: Path, *defs: str) -> Path:
    need("cmake")
    need("g++")
    run(["cmake", "-S", str(runner_src), "-B", str(build), *defs], build.parent)
    run(["cmake", "--build", str(build), "-j2"], build.parent, timeout=600)
    return build


@pytest.fixture(scope="module")
def runner(art, tmp_path_factory):
    build = tmp_path_factory.mktemp("runner") / "build"
    cmake_build(art / "runner", build, f"-DCMAKE_PREFIX_PATH={torch.utils.cmake_prefix_path}")
    exe = build / f"runner_{NAME}"
    assert exe.is_file()
    return exe


def test_runner_abi_matches_torch(runner, art):
    out = run([str(runner), "--steps", "3"], art)
    m = re.search(r"_GLIBCXX_USE_CXX11_ABI (-?\d)", out)
    assert m, out
    assert int(m.group(1)) == int(torch._C._GLIBCXX_USE_CXX11_ABI), out
    assert f"libtorch {torch.__version__.split('+')[0]}" in out
    cmds = json.loads((runner.parent / "compile_commands.json").read_text())
    cpp = [c["command"] for c in cmds if c["file"].endswith(f"runner_{NAME}.cpp")]
    assert cpp and "-std=c++17" in cpp[0]
    for flag in re.findall(r"-D_GLIBCXX_USE_CXX11_ABI=\d", cpp[0]):  # torch's TORCH_CXX_FLAGS, if any
        assert flag.endswith(str(int(torch._C._GLIBCXX_USE_CXX11_ABI))), cpp[0]


def test_runner_matches_python_runtime(runner, art, tmp_path):
    """Over 200 closed-loop steps the runner (libtorch slots, C solver, C plant) reproduces the
    Python runtime's commands to 1e-9, against a vector file and on its own built-in flight."""
    solver = nmpcgen.load(art)
    flight = deploy.fly_check(solver, RUNNER_STEPS)
    vec = tmp_path / "vectors200.txt"
    vec.write_bytes(deploy.format_vectors(flight))
    out = run([str(runner), "--vectors", str(vec), "--model", str(art / f"{NAME}_linearizer.pt")], tmp_path)
    assert f"steps {RUNNER_STEPS}  solver failures 0" in out
    assert worst_u(out) <= TOL, out
    slots = float(re.search(r"max \|slots - expected\| (\S+)", out).group(1))
    assert slots <= 1e-9, out
    print(out)
    # the built-in flight (same circle, computed in C++) printing its commands
    out = run([str(runner), "--steps", str(RUNNER_STEPS), "--print"], art)
    u = np.array(
        [
            [float(v) for v in m.groups()]
            for m in re.finditer(r"^step \d+ u0 (\S+) (\S+) (\S+) (\S+) status 0 ", out, re.M)
        ]
    )
    assert u.shape == (RUNNER_STEPS, 4), out[-2000:]
    assert np.abs(u - flight.u0).max() <= TOL


def test_runner_refuses_a_missing_cuda_device(runner, art):
    if torch.cuda.is_available():
        out = run([str(runner), "--device", "cuda", "--steps", "20"], art)
        assert "device cuda" in out
        return
    r = subprocess.run([str(runner), "--device", "cuda", "--steps", "2"], cwd=art, capture_output=True, text=True)
    assert r.returncode == 2 and "no CUDA device" in r.stderr, r.stdout + r.stderr


def test_nominal_runner_needs_no_torch(tmp_path):
    art = nmpcgen.build(Config(name="jetnom"), out_dir=tmp_path / "jetnom")
    cmake_text = (art / "runner" / "CMakeLists.txt").read_text()
    assert "find_package(Torch" not in cmake_text
    assert "torch/" not in (art / "runner" / "runner_jetnom.cpp").read_text()
    build = cmake_build(art / "runner", tmp_path / "build")  # no CMAKE_PREFIX_PATH: no libtorch at all
    out = run([str(build / "runner_jetnom"), "--vectors", "vectors.txt"], art)
    assert "nominal solver" in out
    assert worst_u(out) <= TOL


def test_c_taylor_runner_needs_no_torch(model_file, tmp_path):
    """A c-taylor artefact's runner computes the network in C (the plant's slots too, like the Python
    fly), builds without libtorch and reproduces the Python runtime's commands and slots; with a float32
    network, so that the float C takes part.  (That its Python flight has the network in the plant:
    test_c_taylor_flight_has_the_network_in_its_plant.)"""
    torch.manual_seed(3)
    f32 = nets.save(nets.mlp(3, 3, 2, 24, seed=3, output_scale=0.5), tmp_path / "f32.pt")
    art = nmpcgen.build(Config(name="jetct"), f32, out_dir=tmp_path / "jetct", backend="c-taylor")
    runner_src = (art / "runner" / "runner_jetct.cpp").read_text()
    assert "find_package(Torch" not in (art / "runner" / "CMakeLists.txt").read_text()
    assert "torch/" not in runner_src and "jetct_mlp_slots" in runner_src
    # the Python build's flags, so that the float C rounds alike in both
    arch = " ".join(_arch_flags())
    build = cmake_build(art / "runner", tmp_path / "build", f"-DARCH_FLAGS={arch}")
    out = run([str(build / "runner_jetct"), "--vectors", "vectors.txt"], art)
    assert "network in C (jetct_mlp.c, float" in out and "solver failures 0" in out
    assert worst_u(out) <= TOL, out
    assert float(re.search(r"max \|slots - expected\| (\S+)", out).group(1)) <= 1e-9, out
    # make check with the Makefile's own flags (no -march: no fused multiply-adds on x86-64) passes at the
    # float tolerance (bit-exact was asked for once and failed), and with the Python build's flags it is exact
    out = run(["make", "-s", "check"], art)
    assert "(tolerance 1e-06)" in out and worst_u(out) <= 1e-6, out
    run(["make", "-s", "clean"], art)
    out = run(["make", "-s", "check", f"ARCH_FLAGS={arch}"], art)
    assert worst_u(out) == 0.0, out


@pytest.mark.slow  # three more builds and flights; the runner's replay above checks the c-taylor vectors
def test_c_taylor_flight_has_the_network_in_its_plant(model_file, tmp_path):
    """The plant of the c-taylor flight holds the network (float64: the same slots as torch's to rounding)."""
    ct = nmpcgen.load(nmpcgen.build(Config(name="jetct2"), model_file, out_dir=tmp_path / "ct2", backend="c-taylor"))
    ta = nmpcgen.load(nmpcgen.build(Config(name="jetct2"), model_file, out_dir=tmp_path / "ta2"))
    nominal = nmpcgen.load(nmpcgen.build(Config(name="jetnom2"), out_dir=tmp_path / "nom2"))
    u_ct, u_ta, u_nom = (deploy.fly_check(s, 60).u0 for s in (ct, ta, nominal))
    assert np.abs(u_ct - u_ta).max() <= 1e-9
    assert np.abs(u_ct - u_nom).max() > 1e-3  # the network moves the commands: it is in the plant


# ------------------------------------------------------------------------------------------------
# the bundle


def test_bundle_is_sources_only_and_reproducible(art, bundle, tmp_path):
    data = bundle.read_bytes()
    assert data[:3] == b"\x1f\x8b\x08" and data[3] & 0x08 == 0, "gzip header must not name a file"
    assert data[4:8] == b"\0\0\0\0", "gzip header mtime must be 0"
    with tarfile.open(bundle) as tar:
        members = tar.getmembers()
    names = [m.name for m in members]
    assert names == sorted(names)
    files = {m.name[len(NAME) + 1 :] for m in members if m.isfile()}
    assert files == set(deploy.bundle_files(art))
    for want in (
        "Makefile",
        "README.md",
        "manifest.json",
        "vectors.txt",
        f"{NAME}_nmpc.c",
        f"{NAME}_nmpc.h",
        f"main_{NAME}.c",
        "runner/CMakeLists.txt",
        f"runner/runner_{NAME}.cpp",
        "model.pt",
        f"{NAME}_linearizer.pt",
    ):
        assert want in files, want
    for m in members:
        assert m.name == NAME or m.name.startswith(f"{NAME}/"), m.name
        assert m.mtime == deploy.PACK_MTIME and m.uid == 0 and m.gid == 0 and m.uname == "" and m.gname == ""
        assert not re.search(r"(^|/)(_build|build)(/|$)|\.(o|so|a)$|(^|/)main_" + NAME + "$", m.name), m.name
    # build products in the folder stay out; packing again gives the same bytes
    dirty = copy_sources(art, tmp_path / "dirty")
    for junk in ("jet_nmpc.o", "libjet_nmpc.a", "libjet_nmpc.so", f"main_{NAME}", "_build/x.so", "runner/build/x"):
        (dirty / junk).parent.mkdir(parents=True, exist_ok=True)
        (dirty / junk).write_bytes(b"\x7fELF junk")
    assert deploy.pack_bytes(dirty) == data
    assert cli.main(["pack", str(dirty), "-o", str(tmp_path / "again.tar.gz")]) == 0
    assert (tmp_path / "again.tar.gz").read_bytes() == data


def test_bundle_builds_and_checks_without_nmpcgen(bundle, tmp_path):
    need("gcc")
    need("make")
    dest = tmp_path / "unpacked"
    dest.mkdir()
    with tarfile.open(bundle) as tar:
        tar.extractall(dest, filter="data")
    env = {"PATH": "/usr/local/bin:/usr/bin:/bin", "HOME": str(tmp_path), "LANG": "C"}
    python = shutil.which("python3", path=env["PATH"])
    if python:  # no Python at all is fine too
        probe = subprocess.run([python, "-c", "import nmpcgen"], cwd=dest, env=env, capture_output=True)
        assert probe.returncode != 0, "the clean environment must not see nmpcgen"
    assert shutil.which("nmpcgen", path=env["PATH"]) is None
    out = run(["make", "-j2", "check"], dest / NAME, env=env)
    assert worst_u(out) <= TOL


# ------------------------------------------------------------------------------------------------
# no host paths, no timestamps

_TIMESTAMPS = [
    re.compile(rb"(19|20)\d\d-[01]\d-[0-3]\d[ T][0-2]\d:[0-5]\d"),  # ISO 8601
    re.compile(rb"\b(Jan|Feb|Mar|Apr|May|Jun|Jul|Aug|Sep|Oct|Nov|Dec) [ 0-3]\d (19|20)\d\d\b"),  # __DATE__
    re.compile(rb"\b[0-2]\d:[0-5]\d:[0-5]\d\b"),
]  # __TIME__


def _host_strings(art: Path) -> list[bytes]:
    strings = {
        str(art.resolve()),
        str(art.resolve().parent),
        str(ROOT),
        str(Path(sys.prefix).resolve()),
        "/root",
        "/home",
        "/tmp",
    }
    home = str(Path.home())
    if home not in ("/", ""):
        strings.add(home)
    return sorted(s.encode() for s in strings)


def test_no_host_paths_or_timestamps(art, bundle):
    host = _host_strings(art)
    contents = {}
    for f in sorted(art.rglob("*")):
        rel = f.relative_to(art)
        if f.is_file() and rel.parts[0] != BUILD_DIR:
            contents[f"artefact:{rel}"] = f.read_bytes()
    with tarfile.open(bundle) as tar:
        for m in tar.getmembers():
            if m.isfile():
                contents[f"bundle:{m.name}"] = tar.extractfile(m).read()
    assert len(contents) >= 2 * 16
    for where, data in contents.items():
        for s in host:
            assert s not in data, f"{where} contains the host path {s.decode()!r}"
        for pat in _TIMESTAMPS:
            m = pat.search(data)
            assert m is None, f"{where} contains a timestamp-like {m.group(0)!r}"
    lin = art / f"{NAME}_linearizer.pt"
    assert deploy.torchscript_debug_records(lin.read_bytes()) == []


#: An absolute path into a host's usual top-level folders (not "<work>/..." placeholders).
_HOST_PATH = re.compile(rb"(?<![\w.<>-])/(root|home|tmp|work|usr|opt|var|mnt|srv|Users|private)/")


def test_committed_results_hold_no_host_paths():
    """benchmarks/results/ is committed: paths in it are relative to the repository (or a name)."""
    from matrix import record

    results = ROOT / "benchmarks" / "results"
    files = sorted(f for f in results.rglob("*") if f.is_file() and f.suffix in (".json", ".md", ".txt", ".csv"))
    assert len(files) >= 4
    found = []
    for f in files:
        data = f.read_bytes()
        for s in _host_strings(results):
            if s not in (b"/tmp", b"/root", b"/home") and s in data:
                found.append(f"{f.name}: {s.decode()}")
        m = _HOST_PATH.search(data)
        if m:
            found.append(f"{f.name}: {data[m.start() : m.start() + 60]!r}")
    record("hostile build/load/pack", "committed results: no host paths", not found)
    assert not found, found


def test_make_setup_is_idempotent_when_tools_are_present():
    for tool in ("aarch64-linux-gnu-gcc", QEMU[0], "cmake", "g++"):
        need(tool)
    out = run(["make", "-s", "deploy-tools"], ROOT)
    assert "apt-get" not in out and "installing" not in out, out
