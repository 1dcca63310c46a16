"""Residual models for the tests, saved as TorchScript, and their exact CasADi expressions."""

import casadi as ca
import torch

from nmpcgen import nets


def affine(n_in, n_out, seed=0, scale=0.3):
    m = nets.AffineResidual(n_in, n_out, seed=seed)
    with torch.no_grad():
        m.A.mul_(scale)
        m.b.mul_(scale)
    A = m.A.detach().numpy().copy()
    b = m.b.detach().numpy().copy()
    return m, (lambda z: ca.mtimes(ca.DM(A), z) + ca.DM(b))


def quadratic(n_in, n_out, seed=0, scale=0.1):
    m = nets.QuadraticResidual(n_in, n_out, seed=seed)
    with torch.no_grad():
        for p in m.parameters():
            p.mul_(scale)
    b = m.b.detach().numpy().copy()
    a = m.a.detach().numpy().copy()
    M = m.M.detach().numpy().copy()

    def exact(z):
        return ca.vertcat(
            *[
                b[i] + ca.mtimes(ca.DM(a[i : i + 1]), z) + ca.mtimes(z.T, ca.mtimes(ca.DM(M[i]), z))
                for i in range(len(b))
            ]
        )

    return m, exact


def tanh_mlp(n_in, n_out, width=16, layers=1, seed=0, output_scale=1.0):
    m = nets.mlp(
        n_in, n_out, layers, width, activation="tanh", seed=seed, output_scale=output_scale, dtype=torch.float64
    )
    return m


def save(model, path):
    nets.save(model, path)
    return path
