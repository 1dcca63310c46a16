"""The numpy feature map of the lab (labels, datasets) against the CasADi one the solver uses: every
block the quadrotor offers (a block added to the model but not to the numpy map fails here)."""

import casadi as ca
import numpy as np
import pytest

from nmpcgen.config import MODELS, ResidualConfig
from nmpcgen.lab.learn import features as np_features
from nmpcgen.model import features as ca_features

QUAD_BLOCKS = MODELS["quadrotor"].features


def _random_states(n, rng):
    x = rng.normal(size=(n, 13))
    x[:, 3:7] /= np.linalg.norm(x[:, 3:7], axis=1, keepdims=True)  # unit quaternions
    return x, rng.uniform(0.0, 1.0, size=(n, 4))


@pytest.mark.parametrize("inputs", [(b,) for b in QUAD_BLOCKS] + [tuple(QUAD_BLOCKS), ("u", "w", "v_body")])
def test_numpy_features_match_casadi(inputs):
    res = ResidualConfig(inputs=inputs, outputs=("a_body",))
    xs, us = ca.SX.sym("x", 13), ca.SX.sym("u", 4)
    phi = ca.Function("phi", [xs, us], [ca_features(xs, us, res)])
    x, u = _random_states(50, np.random.default_rng(len(inputs)))
    want = np.array([np.asarray(phi(x[i], u[i])).ravel() for i in range(len(x))])
    got = np_features(x, u, res)
    assert got.shape == want.shape == (50, res.n_in)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
