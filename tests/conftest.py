import os
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OMP_NUM_THREADS", "1")

from nmpcgen.config import Config  # noqa: E402


def hover_state(p=(0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0)):
    x = np.zeros(13)
    x[0:3] = p
    x[3] = 1.0
    x[7:10] = v
    x[10:13] = w
    return x


def constant_reference(cfg: Config, p=(0.0, 0.0, 1.0)):
    y = np.zeros((cfg.ocp.N + 1, 17))
    y[:, 0:3] = p
    y[:, 3] = 1.0
    y[:, 13:] = cfg.airframe.hover_thrust
    return y


@pytest.fixture(scope="session", autouse=True)
def _module_cache(tmp_path_factory):
    """Compiled solver modules go to a cache of this session (also for the CLI's subprocesses)."""
    old = os.environ.get("NMPCGEN_CACHE_DIR")
    os.environ["NMPCGEN_CACHE_DIR"] = str(tmp_path_factory.mktemp("module-cache"))
    yield
    if old is None:
        os.environ.pop("NMPCGEN_CACHE_DIR", None)
    else:
        os.environ["NMPCGEN_CACHE_DIR"] = old


@pytest.fixture(scope="session")
def gen_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("generated")


@pytest.fixture(scope="session")
def configs_dir():
    return ROOT / "configs"


_MATRIX: list = []


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    from matrix import drain

    cases = drain()
    if cases:
        rep.user_properties.append(("matrix", cases))


def pytest_runtest_logreport(report):
    for key, value in report.user_properties:
        if key == "matrix":
            _MATRIX.extend(tuple(c) for c in value)


def pytest_terminal_summary(terminalreporter):
    if not _MATRIX:
        return
    groups = {}
    for g, _, ok in _MATRIX:
        n, p = groups.get(g, (0, 0))
        groups[g] = (n + 1, p + ok)
    terminalreporter.write_sep("-", "fault and bad-input matrix")
    for g, (n, p) in sorted(groups.items()):
        terminalreporter.write_line(f"{g:<28} tried {n:4d}  passed {p:4d}")
    terminalreporter.write_line(f"{'total':<28} tried {len(_MATRIX):4d}  passed {sum(c[2] for c in _MATRIX):4d}")
