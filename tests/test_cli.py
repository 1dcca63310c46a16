"""CLI and bad input end to end: each failure has its own error and exit code, and no failed
build leaves a folder that looks like a valid artefact."""

import json
import math
import os
import subprocess
import sys

import pytest
import torch

from nmpcgen import nets
from nmpcgen.cli import main
from nmpcgen.errors import BuildError, ConfigError, ModelError, SolverError

import models


def run_cli(*args, env=None):
    e = dict(os.environ)
    e.update(env or {})
    return subprocess.run(
        [sys.executable, "-m", "nmpcgen", *map(str, args)],
        capture_output=True,
        text=True,
        env=e,
        cwd=os.path.dirname(os.path.dirname(__file__)),
    )


def test_exit_codes_are_distinct():
    codes = {ConfigError.exit_code, ModelError.exit_code, BuildError.exit_code, SolverError.exit_code}
    assert len(codes) == 4 and 0 not in codes and 1 not in codes


def test_build_and_inspect(tmp_path, configs_dir):
    m = models.tanh_mlp(3, 3, seed=1)
    nets.save(m, tmp_path / "m.pt")
    r = run_cli("build", configs_dir / "quad_paper.toml", "--model", tmp_path / "m.pt", "-o", tmp_path / "q")
    assert r.returncode == 0, r.stderr
    assert "built solver 'quad'" in r.stdout
    r = run_cli("inspect", tmp_path / "q")
    assert r.returncode == 0, r.stderr
    assert "nx=13 nu=4 N=10" in r.stdout and "order=1 n_in=3 n_out=3 nslot=15" in r.stdout
    assert "qp solver riccati; the iterate takes the whole step" in r.stdout  # no constraint rows
    r = run_cli("inspect", tmp_path / "q", "--json")
    man = json.loads(r.stdout)
    assert man["iterate_step"] == 1.0
    assert man["residual"]["offsets"] == {"zbar": 0, "gbar": 3, "J": 6, "H": None}
    # an edited artefact is detected
    f = tmp_path / "q" / "quad_qp.c"
    f.write_text(f.read_text() + "\n/* edited */\n")
    r = run_cli("inspect", tmp_path / "q")
    assert r.returncode == 4 and "content changed" in r.stderr


def test_double_integrator_config_builds_from_the_cli(tmp_path, configs_dir):
    nets.save(models.tanh_mlp(3, 3, seed=2), tmp_path / "m.pt")
    r = run_cli("build", configs_dir / "double_integrator.toml", "--model", tmp_path / "m.pt", "-o", tmp_path / "d")
    assert r.returncode == 0, r.stderr
    r = run_cli("inspect", tmp_path / "d")
    assert r.returncode == 0, r.stderr
    assert "model      double_integrator" in r.stdout and "nx=6 nu=3 N=10" in r.stdout
    # a quadrotor network input on the double integrator is refused, naming the field
    bad = tmp_path / "bad.toml"
    bad.write_text((configs_dir / "double_integrator.toml").read_text().replace('["v_world"]', '["v_body"]'))
    r = run_cli("build", bad, "-o", tmp_path / "bad")
    assert r.returncode == ConfigError.exit_code and "residual.inputs[0]" in r.stderr, r.stderr


def _bad_models(tmp_path):
    out = {}
    out["missing"] = (tmp_path / "nope.pt", "model file not found")
    sd = tmp_path / "state_dict.pt"
    torch.save(models.tanh_mlp(3, 3).state_dict(), sd)
    out["state_dict"] = (sd, "TorchScript")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00garbage" * 10)
    out["garbage"] = (junk, "TorchScript")
    wrong_in = tmp_path / "wrong_in.pt"
    nets.save(models.tanh_mlp(5, 3), wrong_in)
    out["wrong_in"] = (wrong_in, "n_in=3")
    wrong_out = tmp_path / "wrong_out.pt"
    nets.save(models.tanh_mlp(3, 2), wrong_out)
    out["wrong_out"] = (wrong_out, "expected output of shape (7, 3)")
    nan = models.tanh_mlp(3, 3)
    with torch.no_grad():
        nan.net[-1].bias.fill_(math.nan)
    nets.save(nan, tmp_path / "nan.pt")
    out["nan"] = (tmp_path / "nan.pt", "finite")
    return out


@pytest.mark.parametrize("case", ["missing", "state_dict", "garbage", "wrong_in", "wrong_out", "nan"])
def test_bad_models(tmp_path, configs_dir, case):
    path, needle = _bad_models(tmp_path)[case]
    out = tmp_path / "out"
    r = run_cli("build", configs_dir / "quad_paper.toml", "--model", path, "-o", out)
    from matrix import record

    record(
        "bad model (CLI)",
        case,
        r.returncode == ModelError.exit_code and needle in r.stderr and not (out / "manifest.json").exists(),
    )
    assert r.returncode == ModelError.exit_code, (r.returncode, r.stderr)
    assert needle in r.stderr and str(path.name) in r.stderr, r.stderr
    assert not (out / "manifest.json").exists()


def test_bad_config_exit_code(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[ocp]\nN = -3\n")
    r = run_cli("build", bad, "-o", tmp_path / "o")
    assert r.returncode == ConfigError.exit_code and "ocp.N" in r.stderr
    r = run_cli("build", tmp_path / "missing.toml")
    assert r.returncode == ConfigError.exit_code and "not found" in r.stderr
    r = run_cli("frobnicate")
    assert r.returncode == ConfigError.exit_code


def test_build_failure_exit_code_leaves_no_valid_artefact(tmp_path, configs_dir):
    out = tmp_path / "o"
    r = run_cli("build", configs_dir / "quad_paper.toml", "-o", out, env={"CC": "false"})
    assert r.returncode == BuildError.exit_code, r.stderr
    assert "command: false" in r.stderr
    assert not out.exists()  # the build staged everything; the folder it created is gone again


def test_refuses_foreign_output_folder(tmp_path, configs_dir):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    assert main(["build", str(configs_dir / "quad_paper.toml"), "-o", str(out)]) == ConfigError.exit_code
    assert (out / "thesis.tex").read_text() == "precious" and not (out / "quad_nmpc.c").exists()
