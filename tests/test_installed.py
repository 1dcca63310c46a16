"""nmpcgen as a user gets it: the wheel, installed into a fresh virtual environment, run from an
unrelated folder.  Every command a new user tries exits 0 there, and nothing is written outside
that folder (the installed package, the source tree and the temporary-files folder stay as they
were)."""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _torch_spec() -> str:
    """The torch pin of the Makefile (the one make setup installs and the tests exercise)."""
    m = re.search(r"^TORCH_SPEC \?= (\S+)", (ROOT / "Makefile").read_text(), re.M)
    assert m, "TORCH_SPEC not found in the Makefile"
    return m.group(1)


def _snapshot(folder: Path) -> dict:
    return {
        str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in folder.rglob("*")
        if p.is_file() or p.is_symlink()
    }


def _source_copy(dest: Path) -> Path:
    """The repository's files (tracked and new, not ignored) in ``dest``, so the wheel's build
    writes nothing into the checkout."""
    files = (
        subprocess.run(
            ["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, check=True, capture_output=True
        )
        .stdout.decode()
        .split("\0")
    )
    for rel in filter(None, files):
        src = ROOT / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    return dest


def test_wheel_in_a_fresh_venv_from_an_unrelated_folder(tmp_path_factory):
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs the git checkout to list the source files")
    base = tmp_path_factory.mktemp("installed")
    src = _source_copy(base / "src")
    dist = base / "dist"
    r = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(dist), str(src)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    wheel = next(dist.glob("nmpcgen-*.whl"))
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    py = venv / "bin" / "python"
    # the CPU torch pin of the Makefile, then the wheel with the experiments' extra (the pip cache is reused)
    r = subprocess.run(
        [str(py), "-m", "pip", "install", "-q", _torch_spec(), f"{wheel}[experiments]"],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, r.stdout + r.stderr

    import zipfile

    names = set(zipfile.ZipFile(wheel).namelist())
    for need in (
        "nmpcgen/py.typed",
        "nmpcgen/configs/quad_paper.toml",
        "nmpcgen/examples/residual_n3_32.pt",
        "nmpcgen/templates/nmpc.c.j2",
        "nmpcgen/templates/runner/runner.cpp.j2",
    ):
        assert need in names, need
    assert any(n.endswith("licenses/LICENSE") for n in names)

    # the user's folder: the only place the commands may write (HOME and TMPDIR point into it)
    user = tmp_path_factory.mktemp("user")
    work, home, tmp = user / "work", user / "home", user / "tmp"
    for d in (work, home, tmp):
        d.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV", "MPL"))}
    env.update(
        HOME=str(home), TMPDIR=str(tmp), PATH=f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}", OMP_NUM_THREADS="1"
    )
    before = {"venv": _snapshot(venv), "src": _snapshot(src)}
    exe = str(venv / "bin" / "nmpcgen")

    def run(*args, timeout=600):
        r = subprocess.run([exe, *args], cwd=work, env=env, capture_output=True, text=True, timeout=timeout)
        assert r.returncode == 0, f"nmpcgen {' '.join(args)} exited {r.returncode}:\n{r.stdout}\n{r.stderr}"
        return r.stdout

    assert run("--version").strip().startswith("nmpcgen ")
    run("init", "proj")
    assert sorted(p.name for p in (work / "proj").iterdir()) == ["quad_paper.toml", "residual_n3_32.pt"]
    run("build", "proj/quad_paper.toml", "--model", "proj/residual_n3_32.pt", "-o", "quad")
    out = run("inspect", "quad")
    assert "nx=13 nu=4 N=10" in out and "verified against the manifest" in out
    out = run("demo", "-o", "demo")
    assert "learned:" in out and "nominal:" in out and (work / "demo" / "demo_lemniscate.png").is_file()
    run("collect", "--samples", "100", "-o", "data.npz", "--no-progress")
    run("train", "data.npz", "--layers", "1", "--width", "8", "--max-epochs", "2", "-o", "r.pt", "--no-progress")
    assert (work / "r.pt").is_file() and (work / "r.png").is_file()
    out = run(
        "eval",
        "--model",
        "r.pt",
        "--track",
        "circle",
        "--speed",
        "2",
        "--duration",
        "1",
        "--work",
        "eval_work",
        "--no-progress",
    )
    assert "circle" in out
    # the Python API from the same folder
    r = subprocess.run(
        [str(py), "-c", "import nmpcgen; s = nmpcgen.load('quad'); print(repr(s)); s.close()"],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0 and "<nmpcgen.Solver 'quad'" in r.stdout, r.stderr

    assert _snapshot(venv) == before["venv"], "a command wrote into the installed environment"
    assert _snapshot(src) == before["src"], "a command wrote into the source tree"
    # nmpcgen's scratch folders are gone; torch itself makes its inductor cache folder in TMPDIR when
    # an optimiser is created (train), which is torch's and inside the user's folder as well
    left = [p.name for p in tmp.iterdir() if not p.name.startswith("torchinductor_")]
    assert left == [], f"left in TMPDIR: {left}"
