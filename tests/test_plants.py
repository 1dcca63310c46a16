"""The plant protocol as closed-loop code uses it: reset before a flight, user plants."""

import numpy as np
import pytest

import nmpcgen
from nmpcgen.config import Config
from nmpcgen.lab.experiment import fly
from nmpcgen.lab.sim import SimplifiedSim
from nmpcgen.lab import trajectories as tr


@pytest.fixture(scope="module")
def nominal(gen_dir):
    return nmpcgen.load(nmpcgen.build(Config(name="plants"), out_dir=gen_dir / "plants"))


class MotorLagPlant:
    """A plant with hidden state: first-order rotor lag (time constant ``tau``) in front of the
    simulator.  The rotor thrusts are not part of the 13-state; ``reset`` must settle them at
    hover, and the plant refuses to step before it was reset.  ``reset`` also reports the start
    state as measured: ``offset`` metres off ``x0`` in x (a vehicle never stands exactly where
    it was asked to)."""

    def __init__(self, tau=0.03, offset=0.05, seed=0):
        self.sim = SimplifiedSim.perfect(seed=seed)
        self.rng = self.sim.rng
        self.tau, self.offset = tau, offset
        self.rotors = None  # hidden: the thrusts the rotors spin at now
        self.resets = 0

    def seed(self, seed):
        self.sim.seed(seed)
        self.rng = self.sim.rng

    def reset(self, x0):
        self.resets += 1
        self.rotors = np.full(4, self.sim.airframe.hover_thrust)
        x = self.sim.reset(x0)
        x[0] += self.offset
        return x

    def step(self, x, u, dt):
        if self.rotors is None:
            raise RuntimeError("MotorLagPlant.step before reset: the rotor speeds are unknown")
        a = np.exp(-dt / self.tau)
        applied = 0.5 * (self.rotors + (a * self.rotors + (1 - a) * np.clip(u, 0, 1)))
        self.rotors = a * self.rotors + (1 - a) * np.clip(u, 0, 1)
        return self.sim.step(x, applied, dt)


def test_fly_resets_the_plant_and_starts_from_what_reset_returns(nominal):
    plant = MotorLagPlant()
    traj = tr.hover((0.0, 0.0, 1.0), 1.0)
    f = fly(nominal, plant, traj)  # a fresh plant: steps only after reset
    assert plant.resets == 1
    x_ref0 = traj.sample(0.0)[0]
    assert f.x[0, 0] == pytest.approx(x_ref0[0] + plant.offset)  # the measured start, not x_ref0
    np.testing.assert_array_equal(f.x[0, 1:], x_ref0[1:])
    assert f.position_error[0] == pytest.approx(plant.offset)
    assert f.position_error[-1] < 0.5 * plant.offset  # and it flies back to the reference
    assert f.failures == 0


def test_a_second_flight_in_the_same_plant_starts_afresh(nominal):
    """Without the reset the rotor lag would carry the first flight's last thrusts (here: a
    circle's) into the second flight."""
    plant = MotorLagPlant(offset=0.0)
    circle = tr.circle(v_avg=3.0)
    hover = tr.hover((0.0, 5.0, 1.0), 1.0)
    first = fly(nominal, plant, hover)
    fly(nominal, plant, circle, duration=2.0)
    again = fly(nominal, plant, hover)
    assert plant.resets == 3
    np.testing.assert_array_equal(first.x, again.x)
    np.testing.assert_array_equal(first.u, again.u)


def test_fly_rejects_a_reset_that_returns_no_state(nominal):
    class Bad(MotorLagPlant):
        def reset(self, x0):
            return None

    with pytest.raises(ValueError, match="plant.reset"):
        fly(nominal, Bad(), tr.hover((0.0, 0.0, 1.0), 0.2))


# ------------------------------------------------------------------------------------------------
# user plants through the CLI: --plant FILE.py:FACTORY or package.module:FACTORY

import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

from nmpcgen import cli  # noqa: E402
from nmpcgen.lab import learn  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "plants" / "rotor_lag.py"


def test_collect_and_eval_fly_the_example_plant_through_the_cli(tmp_path, capsys):
    spec = f"{EXAMPLE}:make_plant"
    data = tmp_path / "lag.npz"
    assert (
        cli.main(["collect", "--plant", spec, "--samples", "150", "--seed", "2", "-o", str(data), "--no-progress"]) == 0
    )
    ds = learn.Dataset.load(data)
    assert ds.provenance["plant"]["name"] == "RotorLagQuad"
    assert ds.provenance["plant"]["spec"] == spec
    assert "tau=0.02" in ds.provenance["plant"]["repr"]
    # the rotor lag and the plant's drag are in the labels: the nominal model does not know them
    assert np.sqrt(np.mean(ds.y[:, :2] ** 2)) > 1e-3
    out = tmp_path / "eval.json"
    assert (
        cli.main(
            [
                "eval",
                "--plant",
                spec,
                "--model",
                "nominal,perfect",
                "--track",
                "circle",
                "--speed",
                "2",
                "--duration",
                "1.5",
                "--work",
                str(tmp_path / "w"),
                "--json",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    meta = json.loads(out.read_text())["meta"]
    assert meta["plant"]["name"] == "RotorLagQuad" and meta["plant"]["spec"] == spec
    assert meta["models"]["nominal"]["plant"]["name"] == "RotorLagQuad"
    assert meta["models"]["perfect"]["plant"]["name"] == "SimplifiedSim"  # the paper's Perfect row
    cells = {c["model"]: c for c in json.loads(out.read_text())["cells"]}
    # the lagging, dragged plant is flown, not the ideal one
    assert cells["nominal"]["mean_error_mm"] > cells["perfect"]["mean_error_mm"]


def test_a_plant_factory_from_a_module(tmp_path, monkeypatch, capsys):
    pkg = tmp_path / "myplants"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "quad.py").write_text(
        "from nmpcgen.lab.sim import SimplifiedSim\n"
        "class Mine(SimplifiedSim):\n"
        "    name = 'MyQuad'\n"
        "def factory(config, seed):\n"
        "    return Mine(config.airframe, seed=seed)\n"
        "def not_a_plant(config, seed):\n"
        "    return 42\n"
        "def broken(config, seed):\n"
        "    raise RuntimeError('no hardware attached')\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    data = tmp_path / "d.npz"
    assert (
        cli.main(["collect", "--plant", "myplants.quad:factory", "--samples", "50", "-o", str(data), "--no-progress"])
        == 0
    )
    assert learn.Dataset.load(data).provenance["plant"]["name"] == "MyQuad"
    capsys.readouterr()
    for spec, text in (
        ("myplants.quad:not_a_plant", "not a plant: it lacks seed, reset, step, rng"),
        ("myplants.quad:broken", "raised RuntimeError: no hardware attached"),
        ("myplants.quad:nothing", "has no callable 'nothing'"),
        ("myplants.nowhere:factory", "cannot import 'myplants.nowhere'"),
        (f"{tmp_path / 'missing.py'}:make_plant", "missing.py not found"),
        ("rotorlag", "expected one of simplified, drag, perfect or a factory"),
    ):
        out = tmp_path / "never.npz"
        for cmd in (
            ["collect", "--plant", spec, "--samples", "20", "-o", str(out), "--no-progress"],
            [
                "eval",
                "--plant",
                spec,
                "--model",
                "nominal",
                "--duration",
                "0.2",
                "--work",
                str(tmp_path / "w"),
                "--no-progress",
            ],
        ):
            assert cli.main(cmd) == 2, (spec, cmd[0])
            err = capsys.readouterr().err
            assert text in err and spec in err, (spec, err)
        assert not out.exists()
    sys.modules.pop("myplants.quad", None)
    sys.modules.pop("myplants", None)
