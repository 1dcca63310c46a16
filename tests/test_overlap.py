"""The network phase beside the network-independent part of the C preparation (issue 4, item 2).

``prepare`` = ``prepare_start`` (checks, cost gradients: no slots needed) + ``prepare_finish``
(linearisation with the Taylor residual, condensing, factorisation).  With ``overlap`` the Python
runtime runs the network on a worker thread during ``prepare_start``; the result must be exactly the
sequential one.
"""

import numpy as np
import pytest
import torch

import nmpcgen
from nmpcgen.config import Config

import models
from conftest import constant_reference, hover_state


@pytest.fixture(scope="module")
def artefact(gen_dir):
    m = models.tanh_mlp(3, 3, width=32, layers=2, seed=4, output_scale=1.5)
    path = models.save(m, gen_dir / "overlap_net.pt")
    return nmpcgen.build(Config(name="ovl"), path, gen_dir / "ovl")


def _fly(solver, steps=40):
    x = hover_state(p=(0.0, 0.0, 0.8), v=(1.5, -0.5, 0.0))
    solver.reset(x)
    cfg = Config(name="ovl")
    us = []
    for t in range(steps):
        yref = constant_reference(cfg, (0.5 * np.sin(0.1 * t), 0.3, 1.0))
        u = solver.step(x, yref, shift=True)  # the 'plant' below advances one node (dt)
        us.append(u)
        x = solver.iterate()[0][0].copy()  # after the shift: the plan's state one step ahead as the plant
        x[3:7] /= np.linalg.norm(x[3:7])
    return np.array(us), solver.timings


def test_overlap_gives_the_sequential_result_exactly(artefact):
    seq = nmpcgen.load(artefact, overlap=False)
    ovl = nmpcgen.load(artefact, overlap=True)
    assert not seq.overlap and ovl.overlap
    u_seq, _ = _fly(seq)
    u_ovl, tm = _fly(ovl)
    assert np.array_equal(u_seq, u_ovl)
    assert tm["network_us"] > 0 and tm["prepare_us"] > 0
    ovl.close()
    assert ovl._worker is None


def test_overlap_defaults_off_on_cpu_and_without_a_network(artefact, gen_dir):
    assert not nmpcgen.load(artefact).overlap
    nominal = nmpcgen.build(Config(name="ovlnom"), None, gen_dir / "ovlnom")
    assert not nmpcgen.load(nominal, overlap=True).overlap  # nothing to overlap


def test_prepare_finish_recomputes_stale_cost_gradients(artefact):
    """start, then a new reference, then finish: finish must see the new reference (the gradients
    computed by start are stale), exactly as a plain prepare with the new reference."""
    cfg = Config(name="ovl")
    x = hover_state(v=(1.0, 0.0, 0.0))
    a = nmpcgen.load(artefact)
    b = nmpcgen.load(artefact)
    for s in (a, b):
        s.reset(x)
        s.set_reference(constant_reference(cfg, (0.0, 0.0, 1.0)))
        s.update_slots()
    fa = a._fn
    assert fa("prepare_start")(a._s) == 0
    a.set_reference(constant_reference(cfg, (2.0, -1.0, 1.5)))
    assert fa("prepare_finish")(a._s) == 0
    b.set_reference(constant_reference(cfg, (2.0, -1.0, 1.5)))
    b._fn("prepare")(b._s)
    assert np.array_equal(a.feedback(x), b.feedback(x))
    # and prepare_start alone does not make the solver ready for feedback
    a.set_reference(constant_reference(cfg, (0.0, 0.0, 1.0)))
    assert fa("prepare_start")(a._s) == 0
    a.raise_on_error = False
    a.feedback(x)
    assert a.status_name(a.last_status) == "NOT_PREPARED"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_overlap_matches_cpu(artefact):
    cpu = nmpcgen.load(artefact, overlap=False)
    gpu = nmpcgen.load(artefact, device="cuda")
    assert gpu.overlap
    u_cpu, _ = _fly(cpu)
    u_gpu, _ = _fly(gpu)
    assert np.abs(u_cpu - u_gpu).max() < 1e-5  # float32 model, different kernels
