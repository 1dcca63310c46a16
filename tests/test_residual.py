"""Tests of the torch side of the residual: nets, loading checks, batched Taylor slots, CasADi translation."""

import subprocess
import sys
import textwrap

import casadi as ca
import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st
from torch import nn
from torch.autograd.functional import hessian, jacobian

from nmpcgen import nets
from nmpcgen.errors import ModelError
from nmpcgen.layout import SlotLayout
from nmpcgen.residual import Linearizer, load_model, make_linearizer, set_threads, to_casadi

METHODS = ("chain", "autograd")
CHAIN_MODES = ("forward", "reverse")
ACTIVATIONS = tuple(nets.ACTIVATIONS)


def cuda(test):
    """The project's ``cuda`` marker, and a skip (not a failure) without a CUDA device."""
    return pytest.mark.cuda(pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")(test))


def normalised_mlp(n_in, n_out, activation="tanh", layers=2, width=16, seed=0, dtype=torch.float64):
    """A random MLP with a non-trivial normalisation, so that its folding into the layers is tested too."""
    model = nets.mlp(n_in, n_out, layers, width, activation, seed=seed, dtype=dtype)
    gen = torch.Generator().manual_seed(seed + 100)
    model.set_normalisation(
        torch.randn(n_in, generator=gen),
        0.5 + torch.rand(n_in, generator=gen),
        torch.randn(n_out, generator=gen),
        0.5 + torch.rand(n_out, generator=gen),
    )
    return model


def points(N, n_in, seed=1, scale=1.0):
    return scale * torch.randn(N, n_in, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def per_node_reference(model, z):
    """(g, J, H) at every row of z from torch.autograd.functional, one node at a time."""
    g = model(z).detach()
    J = torch.stack([jacobian(lambda x: model(x[None])[0], zk) for zk in z])
    H = torch.stack(
        [torch.stack([hessian(lambda x, i=i: model(x[None])[0, i], zk) for i in range(g.shape[1])]) for zk in z]
    )
    return g.numpy(), J.numpy(), H.numpy()


def taylor_from_flat_slots(slots, layout, z):
    """Evaluate the Taylor model at z from ONE node's flat slot vector, reading the offsets the C code uses
    (SlotLayout's docstring) element by element: independent of SlotLayout.pack / unpack."""
    n_in, n_out = layout.n_in, layout.n_out
    dz = z - slots[layout.off_zbar : layout.off_zbar + n_in]
    y = np.array(slots[layout.off_gbar : layout.off_gbar + n_out], dtype=float)
    for i in range(n_out):
        for j in range(n_in):
            y[i] += slots[layout.off_J + i + n_out * j] * dz[j]
            if layout.order == 2:
                for l in range(n_in):
                    y[i] += 0.5 * slots[layout.off_H + i * n_in * n_in + j + n_in * l] * dz[j] * dz[l]
    return y


def torch_expansion(model, zbar, dz, order):
    """g(zbar) + g'(zbar) dz [+ 1/2 g''(zbar)[dz, dz]] by nested forward-mode directional derivatives."""

    def f(x):
        return model(x[None])[0]

    value, d1 = torch.func.jvp(f, (zbar,), (dz,))
    if order == 1:
        return (value + d1).detach().numpy()
    _, d2 = torch.func.jvp(lambda x: torch.func.jvp(f, (x,), (dz,))[1], (zbar,), (dz,))
    return (value + d1 + 0.5 * d2).detach().numpy()


# ----------------------------------------------------------------------------------------------------------------
# nets


def test_mlp_is_seeded_and_leaves_global_rng_alone():
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    a, b = nets.mlp(3, 3, 2, 8, seed=5), nets.mlp(3, 3, 2, 8, seed=5)
    assert torch.equal(torch.rand(1), before)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
    assert not torch.equal(a.net[0].weight, nets.mlp(3, 3, 2, 8, seed=6).net[0].weight)


def test_mlp_structure_output_scale_and_dtype():
    base = nets.mlp(3, 2, 3, 8, "silu", seed=1)
    tiny = nets.mlp(3, 2, 3, 8, "silu", seed=1, output_scale=1e-6, dtype=torch.float64)
    assert [type(m) for m in base.net] == [nn.Linear, nn.SiLU] * 3 + [nn.Linear]
    assert tiny.net[-1].weight.dtype == torch.float64
    assert torch.allclose(tiny.net[-1].weight, 1e-6 * base.net[-1].weight.double())
    assert bool((tiny.net[-1].weight != 0).all())
    assert torch.equal(tiny.net[0].weight, base.net[0].weight.double())


def test_residual_mlp_normalisation_and_scripting():
    model = nets.mlp(2, 2, 1, 4, dtype=torch.float64)
    z = points(5, 2)
    raw = model.net(z)
    model.set_normalisation([1.0, -1.0], [2.0, 4.0], [0.5, 0.0], [3.0, 0.1])
    expected = torch.tensor([0.5, 0.0]) + torch.tensor([3.0, 0.1]) * model.net(
        (z - torch.tensor([1.0, -1.0])) / torch.tensor([2.0, 4.0])
    )
    assert torch.allclose(model(z), expected.double())
    assert not torch.allclose(model(z), raw)
    assert torch.equal(nets.script(model)(z), model(z))
    with pytest.raises(ValueError, match="x_std must be positive"):
        model.set_normalisation([0, 0], [1, 0], [0, 0], [1, 1])
    with pytest.raises(ValueError, match="y_mean must have 2 entries"):
        model.set_normalisation([0, 0], [1, 1], [0, 0, 0], [1, 1])
    with pytest.raises(ValueError, match="unknown activation 'gelu'.*tanh"):
        nets.ResidualMLP(2, 2, 1, 4, "gelu")


# ----------------------------------------------------------------------------------------------------------------
# batched slots against per-node autograd


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("order", (1, 2))
@pytest.mark.parametrize("n_in,n_out", ((3, 3), (4, 2)))
def test_slots_equal_per_node_jacobian_and_hessian(method, order, n_in, n_out):
    model = normalised_mlp(n_in, n_out)
    layout = SlotLayout(n_in, n_out, order)
    z = points(10, n_in)
    lin = make_linearizer(model, order, n_in, n_out, method=method)
    assert lin.method == method and lin.nslot == layout.nslot
    slots = lin(z)
    assert slots.dtype == torch.float64 and slots.shape == (10, layout.nslot)

    g, J, H = per_node_reference(model, z)
    zbar, gbar, Js, Hs = layout.unpack(slots.numpy())
    assert np.array_equal(zbar, z.numpy())
    np.testing.assert_allclose(gbar, g, rtol=0, atol=1e-10)
    np.testing.assert_allclose(Js, J, rtol=0, atol=1e-10)
    if order == 2:
        assert np.abs(H).max() > 1e-3  # the Hessians are not trivially zero
        np.testing.assert_allclose(Hs, H, rtol=0, atol=1e-10)
    else:
        assert Hs is None
    np.testing.assert_allclose(
        slots.numpy(), layout.pack(z.numpy(), g, J, H if order == 2 else None), rtol=0, atol=1e-10
    )


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("order", (1, 2))
@pytest.mark.parametrize("n_in,n_out", ((3, 3), (4, 2), (2, 5)))
def test_taylor_model_away_from_zbar_matches_torch_expansion(method, order, n_in, n_out):
    model = normalised_mlp(n_in, n_out, seed=3)
    layout = SlotLayout(n_in, n_out, order)
    zbar = points(6, n_in, seed=4)
    dz = points(6, n_in, seed=5, scale=0.3)
    slots = make_linearizer(model, order, n_in, n_out, method=method)(zbar).numpy()
    for k in range(6):
        expected = torch_expansion(model, zbar[k], dz[k], order)
        got = taylor_from_flat_slots(slots[k], layout, (zbar[k] + dz[k]).numpy())
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-10)
        # the point is away from zbar: the expansion differs from the value there
        assert np.abs(expected - slots[k, layout.off_gbar : layout.off_J]).max() > 1e-2


@pytest.mark.parametrize("activation", ACTIVATIONS)
def test_chain_formulas_of_every_activation(activation):
    """The chain path's hand-written derivatives against autograd, inputs wide enough to reach ELU's negative
    branch, ReLU's kinks being away from the points, and Softplus' linear region (beta 2, threshold 3)."""
    act = {"elu": nn.ELU(alpha=0.7), "softplus": nn.Softplus(beta=2.0, threshold=3.0)}.get(
        activation, nets.ACTIVATIONS[activation]()
    )
    torch.manual_seed(7)
    model = nn.Sequential(nn.Linear(3, 12), act, nn.Linear(12, 12), act, nn.Linear(12, 2)).double()
    z = points(10, 3, seed=8, scale=3.0)
    slots = make_linearizer(model, 2, 3, 2, method="chain")(z).numpy()
    g, J, H = per_node_reference(model, z)
    np.testing.assert_allclose(slots, SlotLayout(3, 2, 2).pack(z.numpy(), g, J, H), rtol=0, atol=1e-10)
    for mode in CHAIN_MODES:
        lin = make_linearizer(model, 1, 3, 2, method="chain", chain_mode=mode)
        assert lin.mode == mode
        np.testing.assert_allclose(lin(z).numpy(), SlotLayout(3, 2, 1).pack(z.numpy(), g, J), rtol=0, atol=1e-10)
    if activation == "softplus":  # both branches were hit
        h = 2.0 * model[0](z)
        assert bool((h > 3.0).any()) and bool((h < 3.0).any())


@settings(max_examples=12, deadline=None)
@given(
    n_in=st.integers(1, 4),
    n_out=st.integers(1, 4),
    N=st.integers(1, 12),
    order=st.sampled_from((1, 2)),
    layers=st.integers(0, 2),
    seed=st.integers(0, 1000),
)
def test_chain_and_autograd_agree(n_in, n_out, N, order, layers, seed):
    model = normalised_mlp(n_in, n_out, layers=layers, width=5, seed=seed)
    z = points(N, n_in, seed=seed)
    chain = make_linearizer(model, order, n_in, n_out, method="chain")(z)
    auto = make_linearizer(model, order, n_in, n_out, method="autograd")(z)
    assert chain.shape == (N, SlotLayout(n_in, n_out, order).nslot)
    torch.testing.assert_close(chain, auto, rtol=0, atol=1e-10)


def _irregular_chains():
    """Chains off the usual Linear/activation alternation, as (name, model, n_in, n_out)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(5)
        return [pytest.param(*case, id=case[0]) for case in _irregular_chain_models()]


def _irregular_chain_models():
    yield (
        "deep-uniform",
        nn.Sequential(
            nn.Linear(4, 6), nn.Tanh(), *[m for _ in range(3) for m in (nn.Linear(6, 6), nn.SiLU())], nn.Linear(6, 2)
        ).double(),
        4,
        2,
    )
    yield (
        "widths-differ",
        nn.Sequential(
            nn.Linear(4, 7),
            nn.ELU(0.5),
            nn.Linear(7, 5),
            nn.Sigmoid(),
            nn.Linear(5, 5, bias=False),
            nn.Softplus(2.0, 3.0),
            nn.Linear(5, 2),
        ).double(),
        4,
        2,
    )
    yield (
        "two-activations",
        nn.Sequential(
            nn.Linear(4, 6),
            nn.Tanh(),
            nn.SiLU(),
            nn.Linear(6, 6),
            nn.ReLU(),
            nn.Sigmoid(),
            nn.Linear(6, 6),
            nn.Tanh(),
            nn.Linear(6, 1),
        ).double(),
        4,
        1,
    )
    yield (
        "starts-with-activation",
        nn.Sequential(nn.Tanh(), nn.Linear(3, 5), nn.Sigmoid(), nn.Linear(5, 2)).double(),
        3,
        2,
    )
    yield "ends-with-activation", nn.Sequential(nn.Linear(4, 5), nn.Tanh(), nn.Linear(5, 2), nn.Tanh()).double(), 4, 2
    yield "activation-only", nn.Sequential(nn.Softplus()).double(), 3, 3
    yield "empty", nn.Sequential().double(), 2, 2


@pytest.mark.parametrize("order", (1, 2))
@pytest.mark.parametrize("name,model,n_in,n_out", _irregular_chains())
def test_chain_modes_of_irregular_chains(name, model, n_in, n_out, order):
    """Both chain modes (where available) against per-node autograd: consecutive activations, differing widths
    (no shared work buffers), a Linear without bias, chains starting or ending with an activation, no Linear."""
    z = points(9, n_in, seed=2, scale=2.0)
    g, J, H = per_node_reference(model, z)
    layout = SlotLayout(n_in, n_out, order)
    expected = layout.pack(z.numpy(), g, J, H if order == 2 else None)
    tol = 1e-10 if any(True for _ in model.parameters()) else 1e-6  # no tensors: the linearizer uses float32
    for mode in CHAIN_MODES:
        try:
            lin = make_linearizer(model, order, n_in, n_out, method="chain", chain_mode=mode)
        except ValueError as err:
            assert mode == "reverse" and "needs order 1 and one activation" in str(err)
            assert order == 2 or name in ("two-activations", "activation-only", "empty")
            continue
        np.testing.assert_allclose(lin(z).numpy(), expected, rtol=0, atol=tol)


@pytest.mark.parametrize("N", (1, 2, 37))
@pytest.mark.parametrize("mode", CHAIN_MODES)
def test_chain_modes_for_any_batch_size(N, mode):
    model = normalised_mlp(5, 2, layers=4, width=8, seed=4)  # several equal layers: shared work buffers
    z = points(N, 5, seed=N)
    lin = make_linearizer(model, 1, 5, 2, method="chain", chain_mode=mode)
    auto = make_linearizer(model, 1, 5, 2, method="autograd")
    torch.testing.assert_close(lin(z), auto(z), rtol=0, atol=1e-10)
    assert lin(z[:0]).shape == (0, SlotLayout(5, 2, 1).nslot)


def test_chain_mode_choice_and_errors():
    """ "auto" picks reverse mode only where the cost model expects it to pay: fewer outputs than inputs and
    enough arithmetic saved (not for tiny networks), never for order 2."""

    def mode(n_in, layers, width, order=1):
        return make_linearizer(nets.mlp(n_in, 3, layers, width), order, n_in, 3).mode

    assert mode(3, 5, 128) == "forward" and mode(6, 5, 128) == "reverse" and mode(9, 2, 16) == "forward"
    assert mode(6, 5, 128, order=2) == "forward"
    model = nets.mlp(6, 3, 2, 8)
    assert make_linearizer(model, 1, 6, 3, chain_mode="reverse").mode == "reverse"
    assert make_linearizer(model, 1, 6, 3, method="autograd", chain_mode="reverse").method == "autograd"
    with pytest.raises(ValueError, match="chain_mode must be"):
        make_linearizer(model, 1, 6, 3, chain_mode="backward")
    with pytest.raises(ValueError, match="'reverse' needs order 1"):
        make_linearizer(model, 2, 6, 3, chain_mode="reverse")


@pytest.mark.parametrize("mode", CHAIN_MODES)
def test_chain_input_requiring_grad(mode):
    model = normalised_mlp(4, 2, seed=6)
    z = points(5, 4)
    lin = make_linearizer(model, 1, 4, 2, method="chain", chain_mode=mode)
    torch.testing.assert_close(lin(z.clone().requires_grad_(True)), lin(z), rtol=0, atol=0)


@pytest.mark.parametrize("method,mode", [("chain", "forward"), ("chain", "reverse"), ("autograd", "forward")])
@pytest.mark.parametrize("order", (1, 2))
def test_float32_models(method, mode, order):
    if mode == "reverse" and order == 2:
        pytest.skip("reverse mode is first order only")
    model32 = normalised_mlp(3, 2, dtype=torch.float32)
    model64 = normalised_mlp(3, 2, dtype=torch.float64)  # the same weights, in float64
    z = points(10, 3)
    lin32 = make_linearizer(model32, order, 3, 2, method=method, chain_mode=mode)
    slots = lin32(z)
    assert slots.dtype == torch.float64
    assert torch.equal(slots[:, :3], z)  # zbar is the float64 input itself, not a float32 round trip
    exact = make_linearizer(model64, order, 3, 2, method=method, chain_mode=mode)(z)
    torch.testing.assert_close(slots, exact, rtol=1e-4, atol=1e-5)
    assert not torch.equal(slots, exact)  # it really computed in float32


def test_affine_residual_is_reproduced_exactly_away_from_zbar():
    model = nets.AffineResidual(3, 2, seed=1)
    layout = SlotLayout(3, 2, 1)
    zbar, far = points(5, 3, seed=2), points(5, 3, seed=3, scale=10.0)
    slots = make_linearizer(model, 1, 3, 2)(zbar).numpy()
    for k in range(5):
        np.testing.assert_allclose(
            taylor_from_flat_slots(slots[k], layout, far[k].numpy()),
            model(far[k : k + 1])[0].detach().numpy(),
            rtol=1e-12,
            atol=1e-11,
        )


@pytest.mark.parametrize("method", METHODS)
def test_affine_chain_is_reproduced_exactly(method):
    """A ResidualMLP without hidden layers is affine; the chain path folds its normalisation into one layer."""
    model = normalised_mlp(4, 2, layers=0)
    layout = SlotLayout(4, 2, 2)
    zbar, far = points(3, 4, seed=2), points(3, 4, seed=3, scale=10.0)
    slots = make_linearizer(model, 2, 4, 2, method=method)(zbar).numpy()
    assert np.abs(slots[:, layout.off_H :]).max() == 0
    for k in range(3):
        np.testing.assert_allclose(
            taylor_from_flat_slots(slots[k], layout, far[k].numpy()),
            model(far[k : k + 1])[0].detach().numpy(),
            rtol=1e-12,
            atol=1e-11,
        )


def test_quadratic_residual_is_reproduced_exactly_away_from_zbar():
    model = nets.QuadraticResidual(4, 3, seed=2)
    layout = SlotLayout(4, 3, 2)
    zbar, far = points(5, 4, seed=2), points(5, 4, seed=3, scale=5.0)
    lin = make_linearizer(model, 2, 4, 3)
    assert lin.method == "autograd"
    slots = lin(zbar).numpy()
    for k in range(5):
        np.testing.assert_allclose(
            taylor_from_flat_slots(slots[k], layout, far[k].numpy()),
            model(far[k : k + 1])[0].detach().numpy(),
            rtol=1e-12,
            atol=1e-10,
        )
    # first order only is not exact for it
    first = make_linearizer(model, 1, 4, 3)(zbar).numpy()
    assert (
        np.abs(
            taylor_from_flat_slots(first[0], SlotLayout(4, 3, 1), far[0].numpy()) - model(far[:1])[0].detach().numpy()
        ).max()
        > 1e-2
    )


def test_linearizer_snapshots_the_model():
    model = normalised_mlp(3, 3)
    z = points(4, 3)
    lins = [make_linearizer(model, 1, 3, 3, method=m) for m in METHODS]
    for lin in lins:  # TorchScript's profiling runs of the autograd graph may round differently in the last bit
        lin(z), lin(z)
    before = [lin(z) for lin in lins]
    with torch.no_grad():
        model.net[0].weight.mul_(2.0)
    for lin, b in zip(lins, before):
        assert torch.equal(lin(z), b)


def test_make_linearizer_argument_errors():
    model = normalised_mlp(3, 3)
    with pytest.raises(ValueError, match="order must be 1 or 2"):
        make_linearizer(model, 3, 3, 3)
    with pytest.raises(ValueError, match="order must be 1 or 2"):
        make_linearizer(model, 0, 3, 3)
    with pytest.raises(ValueError, match="method must be"):
        make_linearizer(model, 1, 3, 3, method="vmap")
    with pytest.raises(ModelError, match="expected input size n_in=4"):
        make_linearizer(model, 1, 4, 3)
    with pytest.raises(ModelError, match=r"expected output of shape \(7, 2\), got \(7, 3\)"):
        make_linearizer(model, 1, 3, 2)


# ----------------------------------------------------------------------------------------------------------------
# Linearizer wrapper, saving, loading


@pytest.mark.parametrize("method", METHODS)
def test_linearizer_writes_into_a_buffer_view(method):
    model = normalised_mlp(3, 2)
    lin = Linearizer(make_linearizer(model, 2, 3, 2, method=method))
    assert lin.layout == SlotLayout(3, 2, 2) and lin.device == torch.device("cpu")
    z = points(10, 3).numpy()
    raw = bytearray(10 * lin.nslot * 8)  # stands in for the C solver's slot buffer
    out = np.frombuffer(raw, dtype=np.float64).reshape(10, lin.nslot)
    for _ in range(2):  # TorchScript's profiling runs of the autograd graph may round differently in the last bit
        lin(z)
    with torch.no_grad():  # the wrapper works under no_grad, even for autograd
        result = lin(z, out=out)
    assert result is out
    np.testing.assert_array_equal(np.frombuffer(raw, dtype=np.float64).reshape(10, -1), lin(z))
    assert isinstance(lin(z), np.ndarray) and lin(z).shape == (10, lin.nslot)


@pytest.mark.parametrize("method", METHODS)
def test_linearizer_follows_changes_of_the_same_arrays(method):
    """The wrapper keeps torch views of the arrays of the last call: it sees new contents of the same z (a
    non-contiguous z is copied every call), writes into a new out, and checks a z given a new shape again."""
    lin = Linearizer(make_linearizer(normalised_mlp(3, 2), 1, 3, 2, method=method))
    module = lin.module
    z = points(6, 3).numpy().copy()
    out = np.empty((6, lin.nslot))
    for k in range(3):
        z[:] = points(6, 3, seed=10 + k).numpy()
        lin(z, out=out)
        np.testing.assert_allclose(out, module(torch.from_numpy(z)).numpy(), rtol=0, atol=1e-14)
    wide = np.zeros((6, 6))  # wide[:, ::2]: a non-contiguous z
    for k in range(2):
        wide[:, ::2] = points(6, 3, seed=20 + k).numpy()
        np.testing.assert_allclose(
            lin(wide[:, ::2]), module(torch.from_numpy(wide[:, ::2].copy())).numpy(), rtol=0, atol=1e-14
        )
    other = np.empty_like(out)
    assert lin(z, out=other) is other and np.array_equal(other, out)
    z.shape = (3, 6)  # same array, new shape: refused, not misread
    with pytest.raises(ValueError, match=r"z must have shape \(N, 3\)"):
        lin(z)


def test_linearizer_rejects_bad_arrays():
    lin = Linearizer(make_linearizer(normalised_mlp(3, 2), 1, 3, 2))
    z = points(4, 3).numpy()
    with pytest.raises(ValueError, match=r"z must have shape \(N, 3\)"):
        lin(z[:, :2])
    with pytest.raises(ValueError, match="float64 array of shape"):
        lin(z, out=np.empty((4, lin.nslot), dtype=np.float32))
    with pytest.raises(ValueError, match="float64 array of shape"):
        lin(z, out=np.empty((5, lin.nslot)))
    with pytest.raises(ValueError, match="C-contiguous"):
        lin(z, out=np.empty((lin.nslot, 4)).T)
    with pytest.raises(ValueError, match="does not match"):
        Linearizer(lin.module, layout=SlotLayout(3, 2, 2))


def test_autograd_module_refuses_no_grad_mode():
    lin = make_linearizer(nets.QuadraticResidual(2, 2), 2, 2, 2)
    with torch.no_grad(), pytest.raises(torch.jit.Error, match="needs grad mode"):
        lin(points(3, 2))


@pytest.mark.parametrize("method,mode", [("chain", "forward"), ("chain", "reverse"), ("autograd", "forward")])
@pytest.mark.parametrize("order", (1, 2))
def test_saved_linearizer_reloads_identically(tmp_path, method, mode, order):
    """Identical from the second call on: TorchScript's first (profiling) run of the autograd graph may round
    differently in the last bit."""
    if mode == "reverse" and order == 2:
        pytest.skip("reverse mode is first order only")
    lin = Linearizer(make_linearizer(normalised_mlp(3, 3, layers=3), order, 3, 3, method=method, chain_mode=mode))
    z = points(10, 3).numpy()
    path = lin.save(tmp_path / "lin.pt")
    again, plain = Linearizer.load(path), torch.jit.load(str(path))
    assert again.layout == lin.layout and again.module.method == method
    if method == "chain":
        assert again.module.mode == mode
    for _ in range(2):
        expected, reloaded, direct = lin(z), again(z), plain(torch.from_numpy(z)).numpy()
    np.testing.assert_array_equal(reloaded, expected)
    np.testing.assert_array_equal(direct, expected)


def test_saved_linearizer_needs_neither_nmpcgen_nor_python_code(tmp_path):
    """What libtorch C++ does with the file: load it without nmpcgen and call forward (here from a fresh
    interpreter that never imports nmpcgen)."""
    z = points(10, 3)
    expected = []
    for k, (method, order, mode) in enumerate(
        (("chain", 2, "forward"), ("chain", 1, "reverse"), ("autograd", 2, "forward"))
    ):
        lin = make_linearizer(normalised_mlp(3, 3), order, 3, 3, method=method, chain_mode=mode)
        torch.jit.save(lin, str(tmp_path / f"lin{k}.pt"))
        lin(z)
        expected.append(lin(z))
    torch.save({"z": z, "expected": expected}, str(tmp_path / "data.pt"))
    script = textwrap.dedent(f"""
        import sys, torch
        data = torch.load({str(tmp_path / "data.pt")!r})
        for k, want in enumerate(data["expected"]):
            m = torch.jit.load({str(tmp_path)!r} + f"/lin{{k}}.pt")
            first = m.forward(data["z"])            # the profiling run may round differently in the last bit
            torch.testing.assert_close(first, want, rtol=0, atol=1e-14)
            assert torch.equal(m.forward(data["z"]), want)
        assert not any(name.startswith("nmpcgen") for name in sys.modules)
        print("ok")
    """)
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert run.returncode == 0 and run.stdout.strip() == "ok", run.stderr


def test_linearizer_load_errors(tmp_path):
    with pytest.raises(ModelError, match="not found"):
        Linearizer.load(tmp_path / "nope.pt")
    nets.save(normalised_mlp(3, 3), tmp_path / "model.pt")
    with pytest.raises(ModelError, match="not a linearizer"):
        Linearizer.load(tmp_path / "model.pt")


def test_set_threads():
    before = torch.get_num_threads()
    try:
        set_threads(1)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    with pytest.raises(ValueError):
        set_threads(0)


# ----------------------------------------------------------------------------------------------------------------
# load_model


def test_load_model_accepts_torchscript_and_probes_in_its_dtype(tmp_path):
    for dtype in (torch.float32, torch.float64):
        path = nets.save(normalised_mlp(3, 2, dtype=dtype), tmp_path / f"m{dtype}.pt")
        model = load_model(path, 3, 2)
        assert isinstance(model, torch.jit.ScriptModule) and not model.training
        assert model(torch.zeros(1, 3, dtype=dtype)).dtype == dtype


def test_load_model_missing_file(tmp_path):
    with pytest.raises(ModelError, match=r"model file .*absent\.pt not found"):
        load_model(tmp_path / "absent.pt", 3, 3)


def test_load_model_refuses_state_dict_and_eager_pickles(tmp_path):
    model = normalised_mlp(3, 3)
    for name, obj in (("state.pt", model.state_dict()), ("eager.pt", model)):
        torch.save(obj, str(tmp_path / name))
        with pytest.raises(
            ModelError,
            match=rf"{name} is not a TorchScript file: expected a module saved with "
            r"torch\.jit\.save",
        ):
            load_model(tmp_path / name, 3, 3)


def test_load_model_refuses_garbage(tmp_path):
    (tmp_path / "junk.pt").write_bytes(bytes(range(256)) * 8)
    with pytest.raises(ModelError, match=r"junk\.pt is not a TorchScript file.*torch\.jit\.save"):
        load_model(tmp_path / "junk.pt", 3, 3)


def test_load_model_wrong_input_size(tmp_path):
    path = nets.save(normalised_mlp(4, 3), tmp_path / "four.pt")
    with pytest.raises(
        ModelError,
        match=r"four\.pt: expected input size n_in=3, the model fails .*"
        r"first weight matrix takes 4 inputs",
    ):
        load_model(path, 3, 3)


def test_load_model_wrong_output_size(tmp_path):
    path = nets.save(normalised_mlp(3, 3), tmp_path / "three.pt")
    with pytest.raises(ModelError, match=r"three\.pt: expected output of shape \(7, 2\), got \(7, 3\)"):
        load_model(path, 3, 2)


class _NaNModel(nn.Module):
    def __init__(self):
        super().__init__()
        self.w = nn.Parameter(torch.ones(3, 3))

    def forward(self, z):
        return z @ self.w / (z.sum(1, keepdim=True) * 0.0)  # 0/0 on the zero batch, inf/nan elsewhere


class _TupleModel(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(3, 3)

    def forward(self, z):
        return self.lin(z), z


class _IntOutputModel(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(3, 3)

    def forward(self, z):
        return self.lin(z).round().long()


class _IntModel(nn.Module):
    def __init__(self):
        super().__init__()
        self.register_buffer("w", torch.ones(3, 3, dtype=torch.int64))

    def forward(self, z):
        return z @ self.w.to(z.dtype)


@pytest.mark.parametrize(
    "model,message",
    [
        (_NaNModel(), r"bad\.pt: the model returns non-finite values \(NaN or Inf\)"),
        (_TupleModel(), r"bad\.pt: expected output of shape \(7, 3\), got tuple"),
        (_IntOutputModel(), r"bad\.pt: output dtype int64 is not floating point"),
        (_IntModel(), r"bad\.pt has tensors of dtype int64; a residual model must be float32 or float64"),
        (nets.mlp(3, 3, 1, 4).half(), r"bad\.pt has dtype float16; supported are float32 and float64"),
    ],
    ids=["nan", "tuple", "int-output", "int-dtype", "float16"],
)
def test_load_model_rejects_bad_models(tmp_path, model, message):
    path = nets.save(model, tmp_path / "bad.pt")
    with pytest.raises(ModelError, match=message):
        load_model(path, 3, 3)


# ----------------------------------------------------------------------------------------------------------------
# to_casadi


def casadi_eval(model, z, symbol=ca.SX):
    zs = symbol.sym("z", z.shape[1])
    f = ca.Function("f", [zs], [to_casadi(model, zs)])
    return np.stack([np.asarray(f(zk)).ravel() for zk in z])


@pytest.mark.parametrize("scripted", (False, True), ids=("eager", "scripted"))
@pytest.mark.parametrize("activation", ACTIVATIONS)
def test_to_casadi_matches_torch(activation, scripted):
    model = normalised_mlp(3, 2, activation, seed=11)
    z = points(20, 3, seed=12, scale=3.0).numpy()
    expected = model(torch.from_numpy(z)).detach().numpy()
    got = casadi_eval(nets.script(model) if scripted else model, z)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("symbol", (ca.SX, ca.MX), ids=("SX", "MX"))
def test_to_casadi_sequential_with_module_parameters(symbol, tmp_path):
    """ELU's alpha and Softplus' beta/threshold come from the modules; also a reloaded TorchScript file, a
    nested Sequential, an Identity and a Linear without bias."""
    torch.manual_seed(3)
    model = nn.Sequential(
        nn.Linear(2, 8),
        nn.ELU(alpha=0.4),
        nn.Sequential(nn.Linear(8, 8, bias=False), nn.Softplus(beta=3.0, threshold=2.0)),
        nn.Identity(),
        nn.Linear(8, 2),
    ).double()
    reloaded = load_model(nets.save(model, tmp_path / "seq.pt"), 2, 2)
    z = points(30, 2, seed=4, scale=4.0).numpy()
    h = 3.0 * model[2][0](model[1](model[0](torch.from_numpy(z))))
    assert bool((h > 2.0).any()) and bool((h < 2.0).any())  # both softplus branches
    expected = model(torch.from_numpy(z)).detach().numpy()
    for m in (model, reloaded):
        np.testing.assert_allclose(casadi_eval(m, z, symbol), expected, rtol=0, atol=1e-12)


def test_to_casadi_softplus_is_safe_for_large_inputs():
    model = nn.Sequential(nn.Softplus()).double()
    z = np.array([[-800.0], [-30.0], [0.0], [19.9], [20.1], [800.0]])
    got = casadi_eval(model, z)
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, model(torch.from_numpy(z)).numpy(), rtol=1e-15, atol=0)
    zs = ca.SX.sym("z")
    slope = ca.Function("slope", [zs], [ca.jacobian(to_casadi(model, zs), zs)])
    expected = torch.sigmoid(torch.from_numpy(z)).where(torch.from_numpy(z) <= 20, torch.tensor(1.0)).numpy()
    np.testing.assert_allclose([float(slope(v)) for v in z.ravel()], expected.ravel(), rtol=1e-14, atol=0)


@pytest.mark.parametrize("scripted", (False, True), ids=("eager", "scripted"))
@pytest.mark.parametrize(
    "layer,name,kind",
    [
        (nn.Conv1d(1, 1, 1), "1", "Conv1d"),
        (nn.LayerNorm(4), "1", "LayerNorm"),
        (nn.Sequential(nn.Tanh(), nn.Dropout(0.1)), r"1\.1", "Dropout"),
    ],
)
def test_unsupported_layers_raise_model_error_naming_them(layer, name, kind, scripted):
    model = nn.Sequential(nn.Linear(3, 4), layer, nn.Linear(4, 3))
    if scripted:
        model = torch.jit.script(model)
    z = ca.SX.sym("z", 3)
    match = rf"layer '{name}' of type torch\.nn\.modules\.\w+\.{kind}; supported are Linear, .*Tanh"
    with pytest.raises(ModelError, match=match):
        to_casadi(model, z)
    with pytest.raises(ModelError, match=match):
        make_linearizer(model, 1, 3, 3, method="chain")


def test_unsupported_model_falls_back_to_autograd_and_is_refused_by_to_casadi():
    model = nn.Sequential(nn.Linear(3, 4), nn.LayerNorm(4), nn.Linear(4, 3)).double()
    lin = make_linearizer(model, 1, 3, 3)
    assert lin.method == "autograd"
    z = points(5, 3)
    g, J, _ = per_node_reference(model, z)
    np.testing.assert_allclose(lin(z).numpy(), SlotLayout(3, 3, 1).pack(z.numpy(), g, J), atol=1e-10, rtol=0)
    with pytest.raises(ModelError, match=r"model of type .*QuadraticResidual; supported are"):
        to_casadi(nets.QuadraticResidual(3, 3), ca.SX.sym("z", 3))


def test_to_casadi_checks_the_input_size():
    with pytest.raises(ModelError, match="the model takes 3 inputs, but z is 4x1"):
        to_casadi(normalised_mlp(3, 2), ca.SX.sym("z", 4))


# ----------------------------------------------------------------------------------------------------------------
# CUDA


@cuda
@pytest.mark.parametrize("method,mode", [("chain", "forward"), ("chain", "reverse"), ("autograd", "forward")])
@pytest.mark.parametrize("order", (1, 2))
def test_cuda_linearizer_matches_cpu(method, mode, order, tmp_path):
    if mode == "reverse" and order == 2:
        pytest.skip("reverse mode is first order only")
    model = normalised_mlp(3, 2, layers=3)
    z = points(10, 3)
    cpu = make_linearizer(model, order, 3, 2, method=method, chain_mode=mode)(z)
    gpu_module = make_linearizer(model.to("cuda"), order, 3, 2, method=method, chain_mode=mode)
    out = gpu_module(z)  # CPU input, computed on the GPU, returned on the CPU
    assert out.device.type == "cpu"
    torch.testing.assert_close(out, cpu, rtol=0, atol=1e-10)
    torch.testing.assert_close(gpu_module(z.cuda()).cpu(), cpu, rtol=0, atol=1e-10)
    lin = Linearizer(gpu_module)
    assert lin.device.type == "cuda"
    path = lin.save(tmp_path / "gpu.pt")
    np.testing.assert_allclose(Linearizer.load(path, device="cpu")(z.numpy()), cpu.numpy(), rtol=0, atol=1e-10)
    np.testing.assert_allclose(Linearizer.load(path, device="cuda")(z.numpy()), cpu.numpy(), rtol=0, atol=1e-10)
