"""The second nominal model: the double integrator of the paper's runtime experiment (Table II).

x = [p, v] (world), u = commanded acceleration, p' = v, v' = u (+ the residual, v' += g(z)).  The
same compiler path as the quadrotor: config validation, the generated C (strict flags, identical
bytes for identical input, the artefact's own replay check), and the correctness oracle against
IPOPT for every backend.
"""

import subprocess

import numpy as np
import pytest

import nmpcgen
from nmpcgen.build import compile_strict
from nmpcgen.config import MODELS, Config, OcpConfig, QpConfig, ResidualConfig, from_dict
from nmpcgen.errors import ConfigError
from nmpcgen.ocp import solve_ipopt
from nmpcgen.residual import to_casadi

import models
from helpers import rti_converge

DI = "double_integrator"
X0 = np.array([0.0, 0.0, 0.0, 2.5, -1.0, 0.0])  # moving fast, away from the target
TARGET = (1.0, 0.5, 1.0)


def reference(cfg, p=TARGET):
    y = np.zeros((cfg.ocp.N + 1, cfg.nx + cfg.nu))
    y[:, 0:3] = p
    return y


def di(name, **kw):
    return Config(name=name, model=DI, **kw)


# --------------------------------------------------------------------------------------------
def test_sizes_and_defaults_come_from_the_model():
    cfg = di("dint")
    assert (cfg.nx, cfg.nu) == (6, 3)
    assert len(cfg.ocp.Q) == 6 and len(cfg.ocp.R) == 3 and cfg.ocp.Q_terminal == (0.0,) * 6
    assert cfg.residual.inputs == ("v_world",) and cfg.residual.outputs == ("a_world",)
    assert cfg.u_rest == (0.0,) * 3 and cfg.x_rest == (0.0,) * 6
    # the quadrotor keeps its sizes and defaults
    q = Config()
    assert (q.nx, q.nu, len(q.ocp.Q)) == (13, 4, 13) and q.u_rest == (q.airframe.hover_thrust,) * 4
    # round trip through the dict the manifest stores (no [airframe] for the double integrator)
    d = cfg.to_dict()
    assert "airframe" not in d and d["model"] == DI
    assert from_dict(d) == cfg


def test_residual_blocks_left_out_are_the_models_defaults():
    # only the order given: the blocks are the double integrator's, not the quadrotor's
    cfg = from_dict({"name": "d", "model": DI, "residual": {"order": 2}})
    assert (cfg.residual.inputs, cfg.residual.outputs, cfg.residual.order) == (("v_world",), ("a_world",), 2)
    cfg = di("d", residual=ResidualConfig(inputs=("v_world", "a_cmd")))
    assert cfg.residual.inputs == ("v_world", "a_cmd") and cfg.residual.outputs == ("a_world",)
    # blocks given explicitly are never replaced: a quadrotor block is an error, not silently swapped
    with pytest.raises(ConfigError, match=r"residual.inputs\[0\]"):
        di("d", residual=ResidualConfig(inputs=("v_body",), outputs=("a_world",)))
    assert ResidualConfig().inputs == ("v_body",) and ResidualConfig() == ResidualConfig(inputs=("v_body",))


@pytest.mark.parametrize(
    "data,field,needle",
    [
        ({"model": "tricopter"}, "model", "'tricopter'"),
        ({"model": DI, "airframe": {"mass": 1.0}}, "airframe", "remove [airframe]"),
        ({"model": DI, "ocp": {"Q": [1.0] * 13}}, "ocp.Q", "expected a list of 6 numbers, got 13"),
        ({"model": DI, "ocp": {"u_min": [0.0, 0.0, 0.0, 0.0]}}, "ocp.u_min", "expected a list of 3 numbers"),
        (
            {"model": DI, "ocp": {"rate_bound": [1.0, 1.0, 1.0]}},
            "ocp.rate_bound",
            "model 'double_integrator' does not have",
        ),
        (
            {"model": DI, "residual": {"inputs": ["v_body"], "outputs": ["a_world"]}},
            "residual.inputs[0]",
            "'v_body' is not available with model 'double_integrator'",
        ),
        (
            {"model": DI, "residual": {"inputs": ["v_world"], "outputs": ["a_body"]}},
            "residual.outputs[0]",
            "'a_body' is not available",
        ),
        ({"residual": {"inputs": ["a_cmd"]}}, "residual.inputs[0]", "not available with model 'quadrotor'"),
    ],
)
def test_bad_model_configs_name_the_field(data, field, needle):
    with pytest.raises(ConfigError) as err:
        from_dict({"name": "bad", **data})
    msg = str(err.value)
    assert msg.startswith(field) and needle in msg, msg


def test_every_model_offers_only_known_blocks():
    from nmpcgen.config import FEATURE_BLOCKS, OUTPUT_BLOCKS

    for spec in MODELS.values():
        assert set(spec.features) <= set(FEATURE_BLOCKS) and set(spec.outputs) <= set(OUTPUT_BLOCKS)
        assert len(spec.x_rest) == spec.nx and len(spec.Q) == spec.nx and len(spec.R) == spec.nu


# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def net(gen_dir):
    m = models.tanh_mlp(3, 3, width=16, layers=2, seed=5, output_scale=2.0)
    return m, models.save(m, gen_dir / "di_net.pt")


def _converged(gen_dir, cfg, path, backend="taylor"):
    s = nmpcgen.load(nmpcgen.build(cfg, path, gen_dir / f"{cfg.name}_{backend}", backend=backend))
    s.reset(X0)
    X, U, _ = rti_converge(s, X0, reference(cfg))
    return s, X, U


@pytest.mark.parametrize("order", [None, 1, 2])
def test_exact_residuals_reach_the_nlp_optimum(gen_dir, order):
    """No residual, or residuals the Taylor model of their order represents exactly, with input
    bounds active: RTI's fixed point is the NLP optimum."""
    cfg = di(
        f"diexact{order or 0}",
        residual=ResidualConfig(inputs=("v_world", "a_cmd"), outputs=("a_world",), order=order or 1),
        ocp=OcpConfig(u_min=(-3.0,) * 3, u_max=(3.0,) * 3),
    )
    model, exact, path = None, None, None
    if order == 1:
        model, exact = models.affine(6, 3, seed=2)
    elif order == 2:
        model, exact = models.quadratic(6, 3, seed=3, scale=0.02)
    if model is not None:
        path = models.save(model, gen_dir / f"di_exact{order}.pt")
    s, X, U = _converged(gen_dir, cfg, path)
    Xi, Ui, st = solve_ipopt(cfg, X0, reference(cfg), residual=exact)
    assert st["success"], st["return_status"]
    assert np.abs(X - Xi).max() < 1e-6 and np.abs(U - Ui).max() < 1e-6
    assert np.sum(np.isclose(np.abs(U), 3.0, atol=1e-7)) > 0, "input bounds should be active"
    compile_strict(s.dir, cfg.name)


def test_naive_backend_reaches_the_exact_network_optimum(gen_dir, net):
    model, path = net
    cfg = di("dinaive")
    s, X, U = _converged(gen_dir, cfg, path, "casadi")
    Xe, Ue, st = solve_ipopt(cfg, X0, reference(cfg), residual=lambda z: to_casadi(model, z))
    assert st["success"]
    assert np.abs(X - Xe).max() < 1e-6 and np.abs(U - Ue).max() < 1e-6
    compile_strict(s.dir, cfg.name)


def test_backends_agree_and_the_artefact_replays_its_vectors(gen_dir, net):
    _, path = net
    cfg = di("diback")
    s1, X1, U1 = _converged(gen_dir, cfg, path, "taylor")
    s2, X2, U2 = _converged(gen_dir, cfg, path, "c-taylor")
    assert np.abs(X1 - X2).max() < 1e-10 and np.abs(U1 - U2).max() < 1e-10
    for s in (s1, s2):
        r = subprocess.run(["make", "-s", "-C", str(s.dir), "check"], capture_output=True, text=True)
        assert r.returncode == 0 and "max |u0 - expected|" in r.stdout, r.stdout + r.stderr
    header = (s1.dir / "diback_nmpc.h").read_text()
    assert "#define DIBACK_NX 6" in header and "#define DIBACK_NU 3" in header
    code = (s1.dir / "diback_nmpc.c").read_text()
    assert "QUAT_TOL" not in code and "_BAD_QUATERNION;" not in code  # no quaternion to check


def test_generation_is_deterministic(tmp_path, net):
    _, path = net
    cfg = di("didet")
    a = nmpcgen.generate(cfg, path, tmp_path / "a")
    b = nmpcgen.generate(cfg, path, tmp_path / "b")
    for f in sorted(p for p in a.rglob("*") if p.is_file()):
        assert f.read_bytes() == (b / f.relative_to(a)).read_bytes(), f.name


def test_fallback_commands_the_rest_input(gen_dir):
    cfg = di("difall", qp=QpConfig(fallback="hover"))
    s = nmpcgen.load(nmpcgen.build(cfg, None, gen_dir / "difall"), raise_on_error=False)
    s.reset(X0)
    s.set_reference(reference(cfg))
    s.prepare()
    bad = X0.copy()
    bad[4] = np.nan
    u = s.feedback(bad)
    assert s.status_name(s.last_status) == "NONFINITE_INPUT"
    assert np.array_equal(u, np.zeros(3))
    # any finite state is valid (no quaternion to check): a large one solves
    s.prepare()
    u = s.feedback(np.array([50.0, -40.0, 3.0, 9.0, 0.0, -9.0]))
    assert s.last_status == 0 and np.all(np.isfinite(u))
