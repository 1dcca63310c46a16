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
