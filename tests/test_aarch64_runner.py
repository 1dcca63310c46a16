"""The ``taylor`` backend's libtorch runner, cross-built for aarch64 against PyPI's aarch64 torch wheel
(``make aarch64-libtorch``) and run under qemu-aarch64: it loads the artefact's TorchScript
linearizer with the aarch64 libtorch, flies the recorded vectors and matches the Python runtime's
commands (float32 network: 1e-6).

The wheel's download is the only reason to skip (no access to the package registry); every missing
tool fails with the make setup hint, as in test_deploy.
"""

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

import nmpcgen
from nmpcgen import resources

from conftest import ROOT

NAME = "jeta64"
QEMU = ["qemu-aarch64", "-L", "/usr/aarch64-linux-gnu"]
TOL_U = 1e-6  #: commands, float32 network
TOL_SLOTS = 1e-5  #: network slots (values of a few m/s², float32)
#: An aarch64 /proc/cpuinfo (two Neoverse-N1 cores; the host's /sys lists two CPUs).
FAKE_CPUINFO = "".join(
    f"processor\t: {i}\nBogoMIPS\t: 50.00\nFeatures\t: fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics fphp "
    f"asimdhp cpuid asimdrdm lrcpc dcpop asimddp\nCPU implementer\t: 0x41\nCPU architecture: 8\n"
    f"CPU variant\t: 0x3\nCPU part\t: 0xd0c\nCPU revision\t: 1\n\n"
    for i in range(os.cpu_count() or 1)
)
_BUILD_VARS = (
    "CC",
    "CXX",
    "CFLAGS",
    "CXXFLAGS",
    "CPPFLAGS",
    "LDFLAGS",
    "MAKEFLAGS",
    "MFLAGS",
    "MAKELEVEL",
    "CMAKE_PREFIX_PATH",
    "LD_LIBRARY_PATH",
    "LD_PRELOAD",
)


def need(tool: str) -> str:
    path = shutil.which(tool)
    if path is None:
        pytest.fail(
            f"{tool} not found on PATH: run `make setup` (it installs g++-aarch64-linux-gnu, qemu-user "
            f"and cmake with apt-get)"
        )
    return path


def env(**extra) -> dict:
    e = {k: v for k, v in os.environ.items() if k not in _BUILD_VARS}
    e.update(extra)
    return e


def run(cmd, cwd, timeout=900, **extra) -> str:
    r = subprocess.run(
        [str(c) for c in cmd], cwd=cwd, env=env(**extra), capture_output=True, text=True, timeout=timeout
    )
    out = r.stdout + r.stderr
    assert r.returncode == 0, f"{' '.join(map(str, cmd))} exited {r.returncode}:\n{out[-4000:]}"
    return out


def aarch64_libtorch() -> Path:
    """``make aarch64-libtorch``: the unpacked aarch64 libtorch (downloaded once per machine)."""
    need("make")
    need("unzip")
    r = subprocess.run(
        ["make", "-s", "aarch64-libtorch"], cwd=ROOT, env=env(), capture_output=True, text=True, timeout=1800
    )
    if r.returncode != 0 and "pip download failed" in r.stderr:
        pytest.skip(f"the aarch64 torch wheel could not be fetched from the package registry:\n{r.stderr[-1500:]}")
    assert r.returncode == 0, r.stdout + r.stderr
    path = Path(r.stdout.strip().splitlines()[-1])
    assert (path / ".complete").is_file() and (path / "torch" / "lib" / "libtorch_cpu.so").is_file(), path
    return path


@pytest.mark.slow  # a 700 MB download and a libtorch C++ cross-build; test_deploy cross-builds the C artefact in make test
def test_taylor_runner_cross_built_for_aarch64_matches_python(tmp_path):
    for tool in ("aarch64-linux-gnu-gcc", "aarch64-linux-gnu-g++", "qemu-aarch64", "cmake"):
        need(tool)
    lt = aarch64_libtorch()
    cuda_libs = sorted(
        {p.parent for p in (lt / "nvidia").rglob("libcudart.so*")}
        | {p.parent for p in (lt / "nvidia").rglob("libcupti.so*")}
    )
    assert cuda_libs, f"{lt}: the CUDA runtime libraries of the wheel's libtorch_cpu are missing"
    # the artefact: the shipped example model (float32 MLP), taylor backend; its vectors come from
    # the Python runtime (x86-64 libtorch)
    art = nmpcgen.build(
        nmpcgen.load_config(resources.config_file()).replace(name=NAME), resources.example_model(), tmp_path / NAME
    )
    build = tmp_path / "build-aarch64"
    run(
        [
            "cmake",
            "-S",
            art / "runner",
            "-B",
            build,
            "-DCMAKE_SYSTEM_NAME=Linux",
            "-DCMAKE_SYSTEM_PROCESSOR=aarch64",
            "-DCMAKE_C_COMPILER=aarch64-linux-gnu-gcc",
            "-DCMAKE_CXX_COMPILER=aarch64-linux-gnu-g++",
            f"-DLIBTORCH_DIR={lt / 'torch'}",
            f"-DLIBTORCH_LINK_DIRS={';'.join(map(str, cuda_libs))}",
        ],
        tmp_path,
    )
    run(["cmake", "--build", build, "-j2"], tmp_path, timeout=1800)
    exe = build / f"runner_{NAME}"
    head = exe.read_bytes()[:20]
    assert head[:4] == b"\x7fELF" and int.from_bytes(head[18:20], "little") == 183, "not an aarch64 executable"

    # qemu-user 7 passes the host's /proc/cpuinfo through; libtorch's CPU probe needs an ARM one
    # (tests/c/cpuinfo_shim.c, preloaded into the guest only)
    shim = tmp_path / "cpuinfo_shim.so"
    run(
        [
            "aarch64-linux-gnu-gcc",
            "-O2",
            "-shared",
            "-fPIC",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-o",
            shim,
            ROOT / "tests" / "c" / "cpuinfo_shim.c",
            "-ldl",
        ],
        tmp_path,
    )
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(FAKE_CPUINFO)
    libpath = ":".join(map(str, [lt / "torch" / "lib", *cuda_libs]))
    guest = ["-E", f"LD_PRELOAD={shim}", "-E", f"LD_LIBRARY_PATH={libpath}", "-E", f"NMPCGEN_FAKE_CPUINFO={cpuinfo}"]
    out = run([*QEMU, *guest, exe, "--vectors", "vectors.txt", "--tol", str(TOL_U)], art)
    print(out)
    assert "libtorch 2.13" in out and "device cpu" in out, out
    steps = int((art / "vectors.txt").read_text().split(maxsplit=3)[2])  # header: nmpcgen-vectors 1 STEPS
    m = re.search(r"steps (\d+)  solver failures (\d+)", out)
    assert m and int(m.group(2)) == 0, out
    du = float(re.search(r"max \|u0 - expected\| (\S+)", out).group(1))
    dslots = float(re.search(r"max \|slots - expected\| (\S+)", out).group(1))
    assert du <= TOL_U, out
    assert dslots <= TOL_SLOTS, out
    assert int(m.group(1)) == steps > 0, (steps, out)
