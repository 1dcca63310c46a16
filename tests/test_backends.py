"""The three ways the network reaches the C: taylor (torch slots), c-taylor (MLP slots computed in
the C) and casadi (the exact MLP in every RK4 stage: the paper's naive approach)."""
import subprocess

import numpy as np
import pytest
import torch

import nmpcgen
from nmpcgen.build import compile_strict
from nmpcgen.config import Config, ResidualConfig
from nmpcgen.errors import ModelError
from nmpcgen.ocp import solve_ipopt
from nmpcgen.residual import to_casadi

import models
from conftest import constant_reference, hover_state
from helpers import rti_converge

X0 = hover_state(v=(1.9, 0.0, 0.0))
TARGET = (1.0, 0.0, 1.0)


@pytest.fixture(scope="module")
def net(gen_dir):
    m = models.tanh_mlp(3, 3, width=16, layers=2, seed=11, output_scale=2.0)
    return m, models.save(m, gen_dir / "backend_net.pt")


def _converged(gen_dir, cfg, path, backend):
    s = nmpcgen.load(nmpcgen.build(cfg, path, gen_dir / f"{cfg.name}_{backend}", backend=backend))
    s.reset(X0)
    X, U, _ = rti_converge(s, X0, constant_reference(cfg, TARGET))
    return s, X, U


def test_naive_backend_reaches_exact_network_optimum(gen_dir, net):
    model, path = net
    cfg = Config(name="naive")
    s, X, U = _converged(gen_dir, cfg, path, "casadi")
    assert s.linearizer is None and s.manifest["backend"] == "casadi" and s.manifest["residual"] is None
    Xe, Ue, st = solve_ipopt(cfg, X0, constant_reference(cfg, TARGET), residual=lambda z: to_casadi(model, z))
    assert st["success"]
    assert np.abs(X - Xe).max() < 1e-6 and np.abs(U - Ue).max() < 1e-6
    assert int(np.sum((U < 1e-7) | (U > 1 - 1e-7))) > 0  # with active input bounds
    compile_strict(s.dir, "naive")


@pytest.mark.parametrize("order", [1, 2])
def test_c_taylor_equals_torch_slots(gen_dir, net, order):
    _, path = net
    cfg = Config(name=f"ct{order}", residual=ResidualConfig(order=order))
    s1, X1, U1 = _converged(gen_dir, cfg, path, "taylor")
    s2, X2, U2 = _converged(gen_dir, cfg, path, "c-taylor")
    assert s2.linearizer is None and (s2.dir / f"ct{order}_mlp.c").is_file()
    assert np.abs(X1 - X2).max() < 1e-10 and np.abs(U1 - U2).max() < 1e-10
    # the slots the C computed equal torch's at the same iterate
    s1.set_iterate(*s2.iterate())
    s1.update_slots()
    s2.set_reference(constant_reference(cfg, TARGET))
    s2.prepare()
    assert np.abs(s1.slots - s2.slots).max() < 1e-12
    compile_strict(s2.dir, f"ct{order}")
    r = subprocess.run(["make", "-s", "-C", str(s2.dir), "check"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.parametrize("backend", ["c-taylor", "casadi"])
def test_untranslatable_model_names_the_layer(tmp_path, backend):
    odd = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.LayerNorm(8), torch.nn.Linear(8, 3))
    path = models.save(odd, tmp_path / "odd.pt")
    with pytest.raises(ModelError) as e:
        nmpcgen.build(Config(name="odd"), path, tmp_path / "odd", backend=backend)
    assert "layer '1'" in str(e.value) and "LayerNorm" in str(e.value) and "odd.pt" in str(e.value)
    assert not (tmp_path / "odd" / "manifest.json").exists()


def test_naive_backend_refuses_huge_networks(tmp_path):
    m = models.tanh_mlp(3, 3, width=256, layers=3, seed=0)
    path = models.save(m, tmp_path / "big.pt")
    with pytest.raises(ModelError, match="too large for backend 'casadi'"):
        nmpcgen.build(Config(name="big"), path, tmp_path / "big", backend="casadi")
