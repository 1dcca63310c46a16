"""The package's layout: subpackages in the wheel, the old flat import paths, the soak command."""

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_subpackages_are_in_the_wheel():
    packages = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    for init in (ROOT / "nmpcgen").rglob("__init__.py"):
        name = ".".join(init.parent.relative_to(ROOT).parts)
        assert name in packages, f"{name} is not in pyproject's packages: the wheel would lack it"


def test_old_import_paths_alias_the_moved_modules():
    """``import nmpcgen.trajectories`` (the flat layout) is the very module nmpcgen.lab.trajectories,
    with a DeprecationWarning naming the new path (in a fresh process: nothing imported it yet)."""
    code = (
        "import warnings, nmpcgen\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    import nmpcgen.trajectories as old\n"
        "import nmpcgen.lab.trajectories as new\n"
        "print(old is new, new.__spec__.name, [str(x.message) for x in w if x.category is DeprecationWarning])\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == (
        "True nmpcgen.lab.trajectories ['nmpcgen.trajectories moved to nmpcgen.lab.trajectories; import it from there']"
    )
    with pytest.raises(ImportError):
        import nmpcgen.no_such_module  # noqa: F401


def test_soak_command_still_runs():
    r = subprocess.run([sys.executable, "-m", "nmpcgen.soak", "--help"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and "usage: python -m nmpcgen.soak" in r.stdout, r.stderr


def test_internal_imports_use_the_new_paths():
    """Every import the CLI's verbs make (each ``from . import ...`` of cli.py, run as written) and every module of
    the package (nmpcgen.lab.*, nmpcgen.bench.*, the compiler's) imports without a DeprecationWarning: nothing inside the package goes through
    the old flat paths of nmpcgen._moved (in a fresh process, so that nothing is imported yet).  torch's own
    deprecation of TorchScript, which nmpcgen relies on, is the one warning left out (as in pyproject's pytest
    filterwarnings)."""
    code = (
        "import ast, importlib, pkgutil, re, warnings\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    import nmpcgen, nmpcgen.cli, nmpcgen.lab, nmpcgen.bench\n"
        "    n = 0\n"
        "    for node in ast.walk(ast.parse(open(nmpcgen.cli.__file__).read())):\n"
        "        if isinstance(node, ast.ImportFrom) and node.level == 1:\n"
        "            mod = 'nmpcgen' + ('.' + node.module if node.module else '')\n"
        "            exec(f\"from {mod} import {', '.join(a.name for a in node.names)}\", {})\n"
        "            n += 1\n"
        "    for m in pkgutil.walk_packages(nmpcgen.__path__, 'nmpcgen.'):\n"
        "        if not m.name.endswith('__main__'):\n"
        "            importlib.import_module(m.name)\n"
        "            n += 1\n"
        "torch_jit = re.compile(r'`torch\\.jit\\..*` is deprecated')\n"
        "print(n, [f'{x.filename}:{x.lineno}: {x.message}' for x in w\n"
        "          if issubclass(x.category, DeprecationWarning) and not torch_jit.match(str(x.message))])\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    n, warned = r.stdout.strip().split(" ", 1)
    assert int(n) > 60 and warned == "[]", r.stdout


def test_readme_layout_table_matches_the_tree():
    """README's layout table names every tracked top-level folder, every module of the package (the top-level ones
    by file, the subpackages' in their folder's row) and nothing that is not there."""
    import re

    text = (ROOT / "README.md").read_text()
    table = text[text.index("## Layout\n") : text.index("## The generated artefact\n")]
    rows = {}
    for line in table.splitlines():
        if line.startswith("| `"):
            path = line.split("|")[1]
            rows[path] = line
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if tracked.returncode != 0:
        pytest.skip("needs the git checkout to list the tracked files")
    folders = {f.split("/")[0] for f in tracked.stdout.splitlines() if "/" in f}
    for folder in sorted(folders):
        assert any(f"`{folder}/" in path for path in rows), f"README's layout table lacks {folder}/"
    named = " ".join(rows)
    for mod in sorted((ROOT / "nmpcgen").glob("*.py")):
        assert f"`nmpcgen/{mod.name}`" in named or f"`{mod.name}`" in named, f"README's layout table lacks {mod.name}"
    for sub in ("lab", "bench", "bench/scaling"):
        row = next(r for p, r in rows.items() if f"`nmpcgen/{sub.split('/')[0]}/`" in p)
        for mod in sorted((ROOT / "nmpcgen" / sub).glob("*.py")):
            if mod.stem != "__init__":
                assert re.search(rf"`{mod.stem}`", row), f"README's nmpcgen/{sub.split('/')[0]}/ row lacks {mod.stem}"
    for path in rows:
        for name in re.findall(r"`([^`]+)`", path):  # `nmpcgen/x.py`, then its neighbours by file name
            there = (ROOT / name.rstrip("/")).exists() or (ROOT / "nmpcgen" / name).exists()
            assert there, f"README's layout table names {name}, which is not in the tree"
