"""A user's own nominal model (model = "file:PATH"): the example car through the public interface,
the oracle, a closed loop, and every way a model file can be wrong."""

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import nmpcgen
from nmpcgen.config import load_config
from nmpcgen.errors import ConfigError, ModelError
from nmpcgen.ocp import solve_ipopt

import models
from helpers import rti_converge

ROOT = Path(__file__).resolve().parents[1]
CAR = ROOT / "examples" / "car"


@pytest.fixture(scope="module")
def car(gen_dir):
    cfg = load_config(CAR / "car.toml")
    return cfg, nmpcgen.load(nmpcgen.build(cfg, out_dir=gen_dir / "car"))


def _reference(cfg):
    y = np.zeros((cfg.ocp.N + 1, cfg.nx + cfg.nu))
    y[:, 0] = np.linspace(0, 1.5, cfg.ocp.N + 1)
    y[:, 1] = 0.1
    y[:, 3] = 1.5
    return y


def test_car_is_the_users_model(car):
    cfg, s = car
    assert (cfg.nx, cfg.nu, cfg.spec.quaternion, cfg.spec.rate_index) == (6, 2, None, None)
    assert cfg.spec.features == ("v_body", "u") and cfg.residual.n_in == 5
    assert (s.dir / "vehicle_car.py").read_bytes() == (CAR / "car.py").read_bytes()
    assert s.manifest["config"]["model"] == "file:vehicle_car.py"
    assert [r["name"] for r in s.manifest["parameters"]["runtime"]] == ["mass", "cf", "cr"]


@pytest.mark.parametrize("affine", [False, True])
def test_car_oracle(car, tmp_path, affine):
    cfg, s = car
    exact = None
    if affine:
        model, exact = models.affine(5, 3, seed=8, scale=0.2)
        s = nmpcgen.load(nmpcgen.build(cfg, models.save(model, tmp_path / "a.pt"), out_dir=tmp_path / "car_aff"))
    x0 = np.array([0.0, 0.0, 0.1, 1.5, 0.0, 0.0])
    yref = _reference(cfg)
    s.set_parameters(mass=3.5, cf=50.0)
    s.reset(x0)
    X, U, its = rti_converge(s, x0, yref)
    Xi, Ui, st = solve_ipopt(cfg, x0, yref, residual=exact, params={"mass": 3.5, "cf": 50.0})
    dx, du = np.abs(X - Xi).max(), np.abs(U - Ui).max()
    print(
        f"\n  car (file model){' + affine residual' if affine else ''}, mass 3.5, cf 50: RTI {its} its, "
        f"|dX| {dx:.1e} |dU| {du:.1e}"
    )
    assert st["success"] and dx < 1e-6 and du < 1e-6
    s.set_parameters(mass=3.0, cf=60.0)


def test_car_closed_loop_and_moved_artefact(car, tmp_path):
    sys.path.insert(0, str(CAR))
    try:
        from car_sim import CarSim
        from fly import drive
    finally:
        sys.path.remove(str(CAR))
    cfg, s = car
    e = drive(s, CarSim(), seconds=4.0)
    print(f"\n  car circle 4 m at 2 m/s, 4 s, in car_sim: mean error {1000 * e.mean():.0f} mm")
    assert e.mean() < 0.1 and np.all(np.isfinite(e))
    moved = tmp_path / "elsewhere"
    shutil.copytree(s.dir, moved, ignore=shutil.ignore_patterns("_build"))
    s2 = nmpcgen.load(moved)  # the model file travels with the artefact
    assert s2.nx == 6


GOOD = (CAR / "car.py").read_text()


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "nmpcgen", *map(str, args)], capture_output=True, text=True, cwd=str(ROOT)
    )


@pytest.mark.parametrize(
    "source,model,needle,code",
    [
        (None, "file:missing.py", "model file", 3),
        ("x = 1\n", "file:m.py", "defines neither model() nor MODEL", 3),
        (
            GOOD.replace("x_rest=(0.0,) * 6", "x_rest=(0.0,) * 5"),
            "file:m.py",
            "x_rest: expected a list of 6 numbers",
            3,
        ),
        (
            GOOD.replace("        r,\n        a - ff", "        a - ff"),
            "file:m.py",
            "expected a CasADi column of 6 (nx), got (5, 1)",
            3,
        ),
        (GOOD.replace("V0 = 0.5", "V0 = 0.0"), "file:m.py", "dynamics at rest (x_rest, u_rest): x'[3] is nan", 3),
        (
            GOOD.replace('"v_body": Feature(3', '"v_body": Feature(4'),
            "file:m.py",
            "features.v_body: expected a CasADi column of 4",
            3,
        ),
        (GOOD.replace("def model()", "def modell()"), "file:m.py", "defines neither model() nor MODEL", 3),
        (
            GOOD.replace("import casadi as ca", 'import casadi as ca\nraise RuntimeError("broken")'),
            "file:m.py",
            "failed to import: RuntimeError: broken",
            3,
        ),
        (GOOD, "file:", "names no file", 2),
        (
            GOOD.replace('positive=("mass",', 'positive=("masss",'),
            "file:m.py",
            "positive: 'masss' is not a parameter",
            3,
        ),
        (
            GOOD.replace('"mass": 3.0,', '"mass": -3.0,'),
            "file:m.py",
            "parameters.mass: expected values > 0 (it is listed in positive), got -3.0",
            3,
        ),
    ],
)
def test_bad_model_files(tmp_path, source, model, needle, code):
    if source is not None:
        (tmp_path / "m.py").write_text(source)
    cfgp = tmp_path / "c.toml"
    cfgp.write_text(f'name = "bad"\nmodel = "{model}"\n')
    out = tmp_path / "out"
    r = _cli("build", cfgp, "-o", out)
    assert r.returncode == code, r.stderr
    assert needle in r.stderr and "model" in r.stderr, r.stderr
    assert not out.exists()  # nothing half-built
    with pytest.raises(ModelError if code == 3 else ConfigError):
        load_config(cfgp)


def test_unknown_blocks_of_a_model_file(tmp_path):
    shutil.copy(CAR / "car.py", tmp_path / "car.py")
    cfgp = tmp_path / "c.toml"
    cfgp.write_text('name = "bad"\nmodel = "file:car.py"\n[residual]\ninputs = ["v_world"]\n')
    r = _cli("build", cfgp, "-o", tmp_path / "out")
    assert (
        r.returncode == 2
        and "residual.inputs[0]: block 'v_world' is not available with model 'file:car.py'" in r.stderr
    ), r.stderr
    cfgp.write_text('name = "bad"\nmodel = "file:car.py"\n[residual]\noutputs = ["alpha_body"]\n')
    r = _cli("build", cfgp, "-o", tmp_path / "out")
    assert r.returncode == 2 and "residual.outputs[0]" in r.stderr and "expected one of ['a_body']" in r.stderr
    cfgp.write_text('name = "bad"\nmodel = "file:car.py"\n[parameters]\nruntime = ["mass", "mass"]\n')
    r = _cli("build", cfgp, "-o", tmp_path / "out")
    assert r.returncode == 2 and "parameters.runtime[1]: duplicate parameter name 'mass'" in r.stderr, r.stderr
    cfgp.write_text('name = "bad"\nmodel = "file:car.py"\n[parameters]\nruntime = ["grip"]\n')
    r = _cli("build", cfgp, "-o", tmp_path / "out")
    assert r.returncode == 2 and "unknown parameter 'grip'" in r.stderr and "'cf'" in r.stderr, r.stderr
    assert not (tmp_path / "out").exists()


def test_car_readme_from_a_fresh_folder(tmp_path):
    """examples/car/README.md as a user follows it: the folder copied elsewhere, the build command
    run inside it, then the README's Python block (load, closed loop, run-time parameters)."""
    import re

    fresh = tmp_path / "my_car"
    shutil.copytree(CAR, fresh, ignore=shutil.ignore_patterns("generated", "__pycache__"))
    readme = (CAR / "README.md").read_text()
    cmds = re.search(r"## Build\n\n```\n(.*?)```", readme, re.S)[1].split("\n")
    assert cmds[0] == "nmpcgen build car.toml -o gen/car"
    for cmd in filter(None, cmds):
        r = subprocess.run(
            [sys.executable, "-m", "nmpcgen", *cmd.split()[1:]], cwd=fresh, capture_output=True, text=True
        )
        assert r.returncode == 0, (cmd, r.stderr)
    assert (fresh / "gen" / "car" / "vehicle_car.py").is_file()
    (fresh / "snippet.py").write_text(re.search(r"```python\n(.*?)```", readme, re.S)[1])
    r = subprocess.run([sys.executable, "snippet.py"], cwd=fresh, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    x = np.array(re.search(r"after 3 s: \[(.*?)\]", r.stdout)[1].split(), dtype=float)
    assert abs(x[0] - 5.96) < 0.05 and abs(x[3] - 2.0) < 0.02 and np.abs(x[[1, 2, 4, 5]]).max() < 0.01, r.stdout
