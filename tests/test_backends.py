"""The ways the network reaches the C: taylor (torch slots), c-taylor (MLP slots computed in the C),
c-exact (the MLP's value and Jacobian at every RK4 stage point, in the C) and casadi (the exact MLP in
every RK4 stage: the paper's naive approach)."""

import copy
from pathlib import Path
import shutil
import subprocess

import numpy as np
import pytest
import torch

import nmpcgen
from nmpcgen.build import compile_strict
from nmpcgen.config import Config, OcpConfig, ResidualConfig
from nmpcgen.errors import ConfigError, ModelError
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


@pytest.mark.slow  # the quadrotor repeat of test_double_integrator's naive-backend optimum check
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


@pytest.mark.parametrize("order", [1, pytest.param(2, marks=pytest.mark.slow)])  # order 2: make test-all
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


@pytest.mark.parametrize(
    "inputs,order",
    [
        pytest.param(("v_body",), 2, id="v_body-order2"),
        # the same check with the input in the network (a minute; make test keeps the case above and
        # test_c_exact_with_runtime_parameters_reaches_the_ipopt_optimum)
        pytest.param(("v_body", "u"), 1, id="v_body,u-order1", marks=pytest.mark.slow),
    ],
)
def test_c_exact_reaches_the_exact_network_point(gen_dir, inputs, order):
    """c-exact's RTI fixed point is the casadi backend's (the exact-network optimum) in float64, on an
    aggressive start with active input bounds, where c-taylor's frozen-slot point lies measurably away; the
    config's Taylor order does not reach c-exact (its slots are order 1 at every stage point)."""
    n_in = 3 + 4 * ("u" in inputs)
    model = models.tanh_mlp(n_in, 3, width=16, layers=2, seed=11, output_scale=2.0)
    tag = "".join(b[0] for b in inputs) + str(order)
    path = models.save(model, gen_dir / f"exact_{tag}.pt")
    cfg = Config(name=f"cx{tag}", residual=ResidualConfig(inputs=inputs, order=order), ocp=OcpConfig(N=8))
    got = {b: _converged(gen_dir, cfg, path, b) for b in ("c-exact", "casadi", "c-taylor")}
    s, X, U = got["c-exact"]
    _, Xe, Ue = got["casadi"]
    _, Xt, Ut = got["c-taylor"]
    dz = np.abs(np.diff(s.features()[:, :3], axis=0)).max()
    n_bound = int(np.sum((U < 1e-7) | (U > 1 - 1e-7)))
    d_exact = max(np.abs(X - Xe).max(), np.abs(U - Ue).max())
    d_taylor = max(np.abs(Xt - Xe).max(), np.abs(Ut - Ue).max())
    print(
        f"\n  {inputs} (config order {order}): c-exact vs casadi {d_exact:.1e}, c-taylor vs casadi {d_taylor:.1e}; "
        f"max |dv_body| between nodes {dz:.2f} m/s; active input bounds {n_bound}"
    )
    assert s.linearizer is None and s.manifest["backend"] == "c-exact" and s.manifest["residual"]["order"] == 1
    assert n_bound > 0 and dz > 0.5
    assert d_exact < 1e-8
    assert d_taylor > 1e-4  # the Taylor backends' frozen-slot point is another one
    # the network phase alone (what the benchmark times) recomputes the slots prepare computes at this iterate
    s.prepare()
    before = s.slots.copy()
    s.slots[:] = 0.0
    assert getattr(s.lib, f"{cfg.name}_nmpc_network")(s._s) == 0
    assert np.array_equal(s.slots, before) and np.abs(before).max() > 0
    if order == 2:
        compile_strict(s.dir, cfg.name)
        r = subprocess.run(["make", "-s", "-C", str(s.dir), "check"], capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr


def test_c_exact_with_runtime_parameters_reaches_the_ipopt_optimum(gen_dir, net):
    """c-exact with run-time parameters (mass, f_ext: the stage-point functions take them too) against IPOPT on
    the exact-network NLP with the same parameters."""
    from nmpcgen.config import ParametersConfig

    model, path = net
    cfg = Config(name="cxpar", parameters=ParametersConfig(runtime=("mass", "f_ext")), ocp=OcpConfig(N=6))
    s = nmpcgen.load(nmpcgen.build(cfg, path, gen_dir / "cxpar", backend="c-exact"))
    params = {"mass": 1.2, "f_ext": np.array([0.3, -0.2, 0.4])}
    s.set_parameters(**params)
    yref = constant_reference(cfg, TARGET)
    s.reset(X0)
    X, U, _ = rti_converge(s, X0, yref)
    Xi, Ui, st = solve_ipopt(cfg, X0, yref, X0=X, U0=U, residual=lambda z: to_casadi(model, z), params=params)
    assert st["success"], st["return_status"]
    d = max(np.abs(X - Xi).max(), np.abs(U - Ui).max())
    print(f"\n  c-exact with mass 1.2, f_ext: |RTI - IPOPT (exact network)| {d:.1e}")
    assert d < 1e-7


def test_c_exact_needs_an_mlp_model(tmp_path):
    with pytest.raises(ConfigError, match="'c-exact' needs a model"):
        nmpcgen.build(Config(name="nomodel"), None, tmp_path / "nomodel", backend="c-exact")
    assert not (tmp_path / "nomodel").exists()


def test_c_exact_output_is_byte_identical(gen_dir, net):
    from nmpcgen import pipeline

    _, path = net
    cfg = Config(name="cxid", ocp=OcpConfig(N=5))
    a, _ = pipeline._render(cfg, path, "c-exact")
    b, _ = pipeline._render(cfg, path, "c-exact")
    assert a == b and {"cxid_mlp.c", "cxid_mlp.h"} <= set(a)
    c = a["cxid_casadi.c"].decode()
    assert all(f"cxid_casadi_zstage{i}(" in c for i in (2, 3, 4)) and "/tmp" not in c and "/work" not in c


@pytest.mark.parametrize("backend", ["c-taylor", "c-exact", "casadi"])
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


# --------------------------------------------------------------------------------------------------------
# c-taylor's C on its own: every register blocking the preprocessor picks, float and double
C_MAIN = r"""#include <stdio.h>
#include "@p@_mlp.h"
static @p@_mlp_real work[@P@_MLP_WORK];
static const double z[@NZ@] = { @Z@ };
static double slots[@NS@];
int main(void)
{
    int i;
    @p@_mlp_slots(z, slots, work + 1); /* + 1: the function aligns its buffers itself */
    for (i = 0; i < @NS@; ++i)
        printf("%.17g\n", slots[i]);
    return 0;
}
"""

STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]
#: the AArch64 build (compiler) and how it runs here (qemu-user)
AARCH64 = (["aarch64-linux-gnu-gcc", "-O3"], ["qemu-aarch64", "-L", "/usr/aarch64-linux-gnu"])
#: the builds and which blocking of <name>_mlp.c each one takes (see the #if chain in ctaylor.render)
BUILDS = {
    "native -O3 (this host's instruction set: AVX-512 10 x 2 vectors, AVX2 6 x 1)": (
        ["gcc", "-O3", "-march=native"],
        None,
    ),
    "x86-64-v3 -O3 (AVX2: 6 x 1, explicit vectors)": (["gcc", "-O3", "-march=x86-64-v3"], None),
    "x86-64 -O2 (plain C: 3 x 1)": (["gcc", "-O2"], None),
    "aarch64 -O3 under qemu (NEON: 4 x 1, explicit vectors)": AARCH64,
}


def _need_cross_tools():
    """Fail (make setup installs them) where the AArch64 cross compiler or qemu-user is missing."""
    need = [t for t in ("aarch64-linux-gnu-gcc", "qemu-aarch64") if shutil.which(t) is None]
    if need:
        pytest.fail(f"{', '.join(need)} not found on PATH: run `make setup` (gcc-aarch64-linux-gnu, qemu-user)")


def _every_activation(dtype):
    nn = torch.nn
    torch.manual_seed(5)
    m = nn.Sequential(
        nn.Linear(3, 40),
        nn.Tanh(),
        nn.Linear(40, 40),
        nn.SiLU(),
        nn.Linear(40, 24),
        nn.Sigmoid(),
        nn.Linear(24, 20),
        nn.ELU(0.7),
        nn.Linear(20, 20),
        nn.Softplus(beta=1.5),
        nn.Linear(20, 17),
        nn.ReLU(),
        nn.Linear(17, 3),
    )
    return m.to(dtype).eval()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("order", [1, 2])
def test_c_taylor_kernels_on_every_blocking(tmp_path, dtype, order):
    """The slots of the generated C, built for every instruction set it has a blocking for (the row and column
    remainders included: N = 7 gives 28 or 70 rows, widths 40, 24, 20 and 17 are no multiple of the vectors), equal
    the exact float64 slots: to 1e-12 for a float64 model, and for a float32 one as closely as torch's own float32
    slots do, within a factor of 2 (the C computes in float, its tanh a rational approximation)."""
    from nmpcgen.layout import SlotLayout
    from nmpcgen.residual import make_linearizer, Linearizer

    _need_cross_tools()
    N = 7
    model = _every_activation(dtype)
    layout = SlotLayout(3, 3, order)
    z = np.random.default_rng(1).normal(size=(N, 3)) * 2.0
    exact = Linearizer(make_linearizer(copy.deepcopy(model).double(), order, 3, 3))(z)  # the same weights
    torch32 = Linearizer(make_linearizer(model, order, 3, 3))(z)
    scale = np.abs(exact).max()
    tol = 1e-12 * scale if dtype == torch.float64 else 2 * np.abs(torch32 - exact).max() + 1e-9 * scale
    for what, (cc, run) in BUILDS.items():
        err = np.abs(_c_slots(tmp_path, model, layout, z, cc, run, what) - exact).max()
        assert err <= tol, f"{what}: max |C - exact| {err:.3g} > {tol:.3g}"


def _x86_v3() -> bool:
    """This host runs x86-64-v3 code (AVX2 and FMA)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return all(f" {f}" in flags for f in ("avx2", "fma", "bmi2"))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("order", [1, 2])
def test_c_taylor_explicit_vectors_are_the_scalar_loops_bit_for_bit(tmp_path, dtype, order):
    """On x86 with FMA (the products, the float tanh loops) and on AArch64 (the products) the MLP's C runs explicit
    vectors; built with <NAME>_MLP_SCALAR the same file runs the scalar loops: both give the same slots to the
    last bit, for every layer kind (the whole-vector, thin and dot-product products, every activation, head and
    inner tanh loops with their remainders, N = 7: row remainders). AArch64 under qemu; x86 where this host
    runs x86-64-v3 code."""
    from nmpcgen.layout import SlotLayout

    _need_cross_tools()
    builds = {"aarch64 -O3 under qemu": AARCH64}
    if _x86_v3():
        builds["x86-64-v3 -O3"] = (["gcc", "-O3", "-march=x86-64-v3"], None)
    N = 7
    z = np.random.default_rng(3).normal(size=(N, 3)) * 3.0
    z[2, 1] = 40.0  # beyond the tanh clamp
    models = {"every activation": _every_activation(dtype)}
    for name in ("a thin hidden layer", "dot products from wide inputs", "ends in an activation"):
        torch.manual_seed(2)
        models[name] = SHAPES[name]().to(dtype).eval()
    for what, (cc, run) in builds.items():
        cc = [*cc, "-ffp-contract=off"]
        for name, model in models.items():
            lay = SlotLayout(3, 3, order)
            vec = _c_slots(tmp_path, model, lay, z, cc, run, what=name)
            scalar = _c_slots(tmp_path, model, lay, z, [*cc, "-DKT_MLP_SCALAR"], run, what=name)
            assert np.array_equal(vec, scalar), (
                f"{what}, {name}: max |vector - scalar| {np.abs(vec - scalar).max():.3g}"
            )


def _c_slots(tmp_path, model, layout, z, cc, run=None, what=""):
    """Render ``model``'s c-taylor C, build it with C_MAIN by ``cc`` (strict flags), run it (under ``run``) and
    return its slots at ``z``."""
    from nmpcgen import ctaylor

    N = z.shape[0]
    head, src, _ = ctaylor.render("kt", model, layout, N)
    assert ("float" if next(model.parameters()).dtype == torch.float32 else "double") in head
    (tmp_path / "kt_mlp.h").write_text(head)
    (tmp_path / "kt_mlp.c").write_text(src)
    main = (
        C_MAIN.replace("@p@", "kt")
        .replace("@P@", "KT")
        .replace("@NZ@", str(z.size))
        .replace("@Z@", ", ".join(repr(float(v)) for v in z.ravel()))
        .replace("@NS@", str(N * layout.nslot))
    )
    (tmp_path / "main.c").write_text(main)
    exe = tmp_path / f"main_{cc[0]}_{cc[-1].lstrip('-')}"
    r = subprocess.run(
        [*cc, *STRICT, str(tmp_path / "main.c"), str(tmp_path / "kt_mlp.c"), "-o", str(exe), "-lm"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, f"{what}: {r.stderr}"
    out = subprocess.run([*(run or []), str(exe)], capture_output=True, text=True, check=True).stdout
    return np.array([float(v) for v in out.split()]).reshape(N, layout.nslot)


_nn = torch.nn
SHAPES = {
    "ends in an activation": lambda: _nn.Sequential(_nn.Linear(3, 20), _nn.Tanh(), _nn.Linear(20, 3), _nn.Tanh()),
    "starts with one": lambda: _nn.Sequential(_nn.Tanh(), _nn.Linear(3, 20), _nn.Sigmoid(), _nn.Linear(20, 3)),
    "one affine map": lambda: _nn.Sequential(_nn.Linear(3, 3)),
    "two activations in a row": lambda: _nn.Sequential(_nn.Linear(3, 33), _nn.Tanh(), _nn.ReLU(), _nn.Linear(33, 3)),
    "a wide output layer": lambda: _nn.Sequential(_nn.Linear(3, 20), _nn.Tanh(), _nn.Linear(20, 20)),
    "a thin hidden layer": lambda: _nn.Sequential(
        _nn.Linear(3, 20), _nn.Tanh(), _nn.Linear(20, 6), _nn.Tanh(), _nn.Linear(6, 3)
    ),
    "dot products from wide inputs": lambda: _nn.Sequential(_nn.Linear(3, 70), _nn.Tanh(), _nn.Linear(70, 3)),
}


@pytest.mark.parametrize("shape", sorted(SHAPES))
def test_c_taylor_network_shapes(tmp_path, shape):
    """The other shapes a chain can have (no leading affine map, none after the last activation, no activation,
    an output layer too wide for the thin product, a thin hidden layer of 6 (float: 8 columns, 4 rows a
    block), an output layer of 3 from 70 inputs, in dot products), float and double, orders 1 and 2."""
    from nmpcgen.layout import SlotLayout
    from nmpcgen.residual import make_linearizer, Linearizer

    torch.manual_seed(0)
    base = SHAPES[shape]().eval()
    n_out = base[-1].out_features if isinstance(base[-1], _nn.Linear) else base[-2].out_features
    z = np.random.default_rng(1).normal(size=(5, 3))
    for dtype in (torch.float32, torch.float64):
        model = copy.deepcopy(base).to(dtype)
        for order in (1, 2):
            exact = Linearizer(make_linearizer(copy.deepcopy(model).double(), order, 3, n_out))(z)
            got = _c_slots(tmp_path, model, SlotLayout(3, n_out, order), z, ["gcc", "-O3", "-march=native"])
            assert np.abs(got - exact).max() <= (1e-14 if dtype == torch.float64 else 3e-7), (dtype, order)


def test_c_taylor_float_tanh_is_within_7_ulp(tmp_path):
    """The rational tanh of the float C (no branch, no libm call), checked on 2.2 million points of [-11, 11]:
    at most 7 ulp from tanh, odd, within [-1, 1], and exactly 0 at 0 and +-1 beyond the clamp."""
    from nmpcgen import ctaylor
    from nmpcgen.layout import SlotLayout

    m = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 3)).eval()
    head, src, _ = ctaylor.render("th", m, SlotLayout(3, 3, 1), 2)
    (tmp_path / "th_mlp.h").write_text(head)
    (tmp_path / "th_mlp.c").write_text(src)
    (tmp_path / "t.c").write_text(r"""#include "th_mlp.c"
#include <stdio.h>
int main(void)
{
    double worst = 0.0, at = 0.0;
    int i, odd = 1, bounded = 1;
    for (i = -1100000; i <= 1100000; ++i) {
        const float x = (float)i * 1e-5f, y = th_mlp_tanh(x);
        const double t = tanh((double)x), ulp = nextafterf((float)fabs(t), 2.0f) - (float)fabs(t);
        const double e = fabs((double)y - t) / ulp;
        if (e > worst) { worst = e; at = x; }
        odd &= th_mlp_tanh(-x) == -y;
        bounded &= y <= 1.0f && y >= -1.0f;
    }
    printf("%g %g %d %d %g %g %g\n", worst, at, odd, bounded, (double)th_mlp_tanh(0.0f), (double)th_mlp_tanh(30.0f),
           (double)th_mlp_tanh(-1e30f));
    return 0;
}
""")
    exe = tmp_path / "t"
    subprocess.run(
        [
            "gcc",
            "-O2",
            "-std=c99",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-I",
            str(tmp_path),
            str(tmp_path / "t.c"),
            "-o",
            str(exe),
            "-lm",
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    worst, at, odd, bounded, t0, tbig, tneg = subprocess.run(
        [str(exe)], capture_output=True, text=True, check=True
    ).stdout.split()
    assert float(worst) <= 7.0, f"{worst} ulp at x = {at}"
    assert odd == "1" and bounded == "1" and float(t0) == 0.0 and float(tbig) == 1.0 and float(tneg) == -1.0


@pytest.mark.slow  # a study behind docs/design.md's explanation; c-exact's exactness and the frozen-slot point stay
def test_order2_sits_farther_from_the_exact_optimum_than_order1(gen_dir, net):
    """Why the Taylor backends' order 2 lies farther from the exact-network optimum than order 1 on an aggressive
    start (docs/design.md, "c-exact"): along the exact optimum, the Taylor model of node k (expanded at its RK4
    stage 1, z_1) is evaluated at the other stage points z_2..z_4.  Near z_1 the quadratic term helps, but the
    tanh network flattens away from it while a quadratic keeps growing with |dz|^2 (and its derivative,
    J + H dz, with |dz|), so at the stage points far from the expansion point order 2 errs more than order 1, and
    those points decide the fixed point's distance.  Prints the measurement."""
    import casadi as ca

    from nmpcgen.model import features
    from nmpcgen.ocp import continuous_dynamics, parameter_dict, rk4_stage_points

    model, path = net
    got = {}
    for be, order in (("casadi", 1), ("c-taylor", 1), ("c-taylor", 2)):
        cfg = Config(name=f"far{order}{be[2]}", residual=ResidualConfig(order=order), ocp=OcpConfig(N=8))
        _, X, U = _converged(gen_dir, cfg, path, be)
        got[(be, order)] = (X, U)
    Xe, Ue = got[("casadi", 1)]
    dist = {
        o: max(np.abs(got[("c-taylor", o)][0] - Xe).max(), np.abs(got[("c-taylor", o)][1] - Ue).max()) for o in (1, 2)
    }
    x, u = ca.SX.sym("x", 13), ca.SX.sym("u", 4)
    f = continuous_dynamics(cfg, lambda z: to_casadi(model, z))
    _, points = rk4_stage_points([f] * 4, x, u, cfg.ocp.dt)
    par = parameter_dict(cfg)
    zf = ca.Function("z", [x, u], [ca.horzcat(*[features(P, u, cfg.residual, cfg, par) for P in points])])
    g = lambda v: model(v[None])[0]  # noqa: E731
    rows = []  # |dz|, value error order 1 and 2, Jacobian error order 1 and 2
    for k in range(cfg.ocp.N):
        Z = torch.tensor(np.asarray(zf(Xe[k], Ue[k])))
        z1 = Z[:, 0]
        J = torch.autograd.functional.jacobian(g, z1)
        H = torch.stack([torch.autograd.functional.hessian(lambda v: g(v)[i], z1) for i in range(3)])
        for i in (1, 2, 3):
            dz = Z[:, i] - z1
            lin = g(z1) + J @ dz
            quad = lin + 0.5 * torch.einsum("ijl,j,l->i", H, dz, dz)
            exact, Jx = g(Z[:, i]), torch.autograd.functional.jacobian(g, Z[:, i])
            J2 = J + torch.einsum("ijl,l->ij", H, dz)
            rows.append(
                [float(dz.norm()), *(float((t - exact).detach().abs().max()) for t in (lin, quad))]
                + [float((Jt - Jx).detach().abs().max()) for Jt in (J, J2)]
            )
    r = np.array(rows)
    print(f"\n  distance of the RTI fixed point to the exact optimum: order 1 {dist[1]:.2e}, order 2 {dist[2]:.2e}")
    print("  |z_i - z_1| [m/s]   stage points   max value error o1 / o2   max Jacobian error o1 / o2")
    bins = ((0.0, 1.0), (1.0, 2.0), (2.0, np.inf))
    for lo, hi in bins:
        sel = (r[:, 0] >= lo) & (r[:, 0] < hi)
        if sel.any():
            e = r[sel].max(axis=0)
            print(
                f"  [{lo:g}, {hi:g})            {sel.sum():>3}            {e[1]:.1e} / {e[2]:.1e}          {e[3]:.1e} / {e[4]:.1e}"
            )
    near, far = r[r[:, 0] < 1.0], r[np.argmax(r[:, 0])]
    assert dist[2] > dist[1] > 1e-3
    assert near[:, 2].max() < near[:, 1].max()  # near the expansion point order 2 is the better model
    assert far[0] > 2.0 and far[2] > far[1] and far[4] > far[3]  # at the farthest stage point it is the worse one


@pytest.mark.parametrize("backend", ["taylor", "c-exact", "casadi"])
def test_two_node_linearisation_is_the_scalar_ones_bit_for_bit(gen_dir, net, backend, monkeypatch):
    """<name>_casadi_lin2 (prepare's node loop takes the nodes in pairs, in the lanes of a vector) returns for
    nodes k and k + 1 exactly the bits of two <name>_casadi_lin calls: x_next, A and B, the structural zeros
    included, with the slots (taylor), the stage points' slots (c-exact) and run-time parameters (mass,
    f_ext), and the exact network's tanh per lane (casadi: a graph above codegen.LANES_MAX_INSTRUCTIONS, the
    limit raised here); an N = 10 solver has none (codegen.LANES_MIN_N)."""
    import re

    from nmpcgen.config import ParametersConfig

    from nmpcgen import codegen

    _, path = net
    if backend == "casadi":  # the exact network's graph is above the limit: raised for this test
        path = models.save(models.tanh_mlp(3, 3, width=4, layers=1, seed=2), gen_dir / "lanes_net.pt")
        monkeypatch.setattr(codegen, "LANES_MAX_INSTRUCTIONS", 40000)
    cfg = Config(name=f"lanes_{backend.replace('-', '_')}", parameters=ParametersConfig(runtime=("mass", "f_ext")))
    cfg = cfg.replace(ocp=OcpConfig(N=codegen.LANES_MIN_N))
    s = nmpcgen.load(nmpcgen.build(cfg, path, gen_dir / cfg.name, backend=backend))
    header = (s.dir / f"{cfg.name}_casadi.h").read_text()
    proto = re.search(rf"void {cfg.name}_casadi_lin2\(([^)]*)\)", header)
    assert proto, header
    names = re.findall(r"\*restrict (\w+)", proto.group(1))
    nslot = int(np.asarray(s.slots).shape[-1]) if backend != "casadi" else 1  # the casadi backend: no slots
    size = {"in_x": cfg.nx, "in_u": cfg.nu, "in_par": cfg.npar, "out_x_next": cfg.nx}
    size.update(out_A=cfg.nx * cfg.nx, out_B=cfg.nx * cfg.nu)
    assert names[:2] == ["in_x", "in_u"] and names[-3:] == ["out_x_next", "out_A", "out_B"], names
    rng = np.random.default_rng(7)
    ins = {}
    for n in names[:-3]:
        m = size.get(n, nslot)
        v = rng.normal(scale=0.3, size=2 * m)
        if n == "in_x":
            v[: cfg.nx] += np.array(cfg.x_rest)
            v[cfg.nx :] += np.array(cfg.x_rest)
            for j in (0, cfg.nx):
                v[j + 3 : j + 7] /= np.linalg.norm(v[j + 3 : j + 7])
        if n == "in_u":
            v = rng.uniform(0.2, 0.8, 2 * m)
        if n == "in_par":
            v = np.tile(np.array([1.2, 0.3, -0.2, 0.4]), 2) * rng.uniform(0.9, 1.1, 2 * m)
        ins[n] = v
    c = s.ffi.cast
    two = {n: np.full(2 * size[n], np.nan) for n in names[-3:]}
    one = {n: np.full(2 * size[n], np.nan) for n in names[-3:]}
    getattr(s.lib, f"{cfg.name}_casadi_lin2")(*(c("double *", a.ctypes.data) for a in [*ins.values(), *two.values()]))
    for lane in (0, 1):
        args = [c("double *", a.ctypes.data) + lane * (a.size // 2) for a in ins.values()]
        args += [c("double *", a.ctypes.data) + lane * size[n] for n, a in one.items()]
        getattr(s.lib, f"{cfg.name}_casadi_lin")(*args)
    for n in names[-3:]:
        assert np.isfinite(two[n]).all() and two[n].tobytes() == one[n].tobytes(), n
    assert not np.array_equal(two["out_A"][: size["out_A"]], two["out_A"][size["out_A"] :])  # two different nodes
    if backend == "taylor":
        short = nmpcgen.generate(cfg.replace(name="lanes_short", ocp=OcpConfig(N=10)), path, gen_dir / "lanes_short")
        assert "_casadi_lin2" not in (short / "lanes_short_casadi.c").read_text()


def test_odd_horizon_with_pairs_flies_as_one_node_at_a_time(gen_dir, net, monkeypatch):
    """N = 21 (ten pairs and a last node alone): 30 closed-loop steps of a 2 m waypoint step give the commands
    and iterates of the same solver built without the two-node function, bit for bit."""
    from nmpcgen import codegen

    _, path = net
    cfg = Config(name="lanes_odd", ocp=OcpConfig(N=21))
    pairs = nmpcgen.load(nmpcgen.build(cfg, path, gen_dir / "lanes_odd"))
    monkeypatch.setattr(codegen, "LANES_MIN_N", 1000)
    single = nmpcgen.load(nmpcgen.build(cfg.replace(name="lanes_odd1"), path, gen_dir / "lanes_odd1"))
    assert "_casadi_lin2(" in (pairs.dir / "lanes_odd_nmpc.c").read_text()
    assert "_casadi_lin2(" not in (single.dir / "lanes_odd1_nmpc.c").read_text()
    yref = constant_reference(cfg, (2.0, 0.0, 1.0))
    x = hover_state(p=(0.0, 0.0, 1.0))
    for s in (pairs, single):
        s.reset(x)
    for _ in range(30):
        u = [s.step(x, yref, shift=True) for s in (pairs, single)]
        assert u[0].tobytes() == u[1].tobytes()
        a, b = pairs.iterate(), single.iterate()
        assert all(p.tobytes() == q.tobytes() for p, q in zip(a, b))
        x = a[0][0].copy()  # after the shift, node 0 is the prediction of the next state: the plant
        x[3:7] /= np.linalg.norm(x[3:7])
    assert abs(x[0]) > 0.2  # it flew toward the waypoint
