"""The runtime stands apart from the compiler: loading a built artefact and flying a few control
steps imports neither CasADi nor jinja2 (a board-side user does not pay for the compiler)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

import nmpcgen
from nmpcgen.backends import get as get_backend

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "quad_paper.toml"
MODEL = ROOT / "examples" / "residual_n3_32.pt"

_CHILD = r"""
import json, sys
import numpy as np
import nmpcgen
from nmpcgen.backends import get as get_backend
after_import = sorted(m for m in ("casadi", "jinja2") if m in sys.modules)
s = nmpcgen.load(sys.argv[1])
x = np.zeros(s.nx); x[2] = 1.0
if s.nx == 13:
    x[3] = 1.0
s.reset(x)
y = np.zeros((s.N + 1, s.ny)); y[:, :s.nx] = x; y[:, s.nx:] = s.iterate()[1][0]  # hold: the rest input
us = []
for _ in range(5):
    s.set_reference(y)
    s.prepare()
    us.append(s.feedback(x).tolist())
    s.shift()
print(json.dumps({"after_import": after_import, "loaded": sorted(m for m in ("casadi", "jinja2", "torch")
                                                               if m in sys.modules), "u": us}))
"""


@pytest.mark.parametrize("backend", ["taylor", "c-taylor"])
def test_runtime_imports_no_compiler(tmp_path, backend):
    art = nmpcgen.build(CONFIG, MODEL, tmp_path / "art", backend=backend)
    res = subprocess.run(
        [sys.executable, "-c", _CHILD, str(art)], capture_output=True, text=True, cwd=str(tmp_path), timeout=300
    )
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["after_import"] == []
    assert "casadi" not in out["loaded"] and "jinja2" not in out["loaded"], out["loaded"]
    # torch runs at run time only where the backend says so (taylor: the linearizer)
    assert ("torch" in out["loaded"]) == get_backend(backend).torch_at_runtime
    assert len(out["u"]) == 5 and all(0.0 <= v <= 1.0 for u in out["u"] for v in u)
