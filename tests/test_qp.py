"""The QP of one RTI feedback against an independent solver of the same sparse QP.

The generated C condenses the QP onto the input increments and solves the dense QP with a dual
active-set method.  Here the primal step (dX, dU) of one ``feedback()`` is compared with the
solution of the *sparse* (multiple-shooting) QP in the variables w = [dx_0, du_0, ..., dx_N]:

    min  sum_k 1/2 |xbar_k + dx_k - xref_k|^2_Q + 1/2 |ubar_k + du_k - uref_k|^2_R
         + 1/2 |xbar_N + dx_N - xref_N|^2_QN
    s.t. dx_0 = x0 - xbar_0,  dx_{k+1} = A_k dx_k + B_k du_k + c_k,
         u_min <= ubar_k + du_k <= u_max,  |(xbar_k + dx_k)[10:13]| <= rate_bound (k = 1..N)

built here from the CasADi stage function (A_k, B_k, c_k at the iterate).  Two references:

* exact: the equality constraints are removed by a QR null-space basis, the reduced QP becomes a
  least-distance problem that Lawson and Hanson's NNLS active-set method (scipy) solves exactly,
  and the result is polished on its active set.  Our step must match it to 1e-7 (the input
  increments absolutely; the whole step relative to 1 + |step|, since dx_N moves by up to ~1000
  per unit of du), and satisfy the KKT conditions itself to 1e-8: stationarity (multipliers of
  the constraints active at our point by least squares), primal feasibility, non-negative
  multipliers, complementarity by construction.
* HPIPM through ``casadi.conic`` at tight tolerances (every 4th QP): where HPIPM's own result
  passes the same KKT check, our step must match it to an interior point's accuracy (1e-6).
  HPIPM alone cannot be the 1e-7 reference: it stalls short of its tolerance on some of these
  QPs (degenerate active sets), returning points up to 1e1 away.

Also here: the error statuses (QP_INFEASIBLE, NONFINITE_INPUT, NOT_PREPARED) and a C harness that
counts heap allocations around prepare/feedback/shift on the artefact's static library.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import warnings
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg
from scipy.optimize import lsq_linear, nnls

import nmpcgen
from nmpcgen.bench.machine import limit_blas_threads
from nmpcgen.codegen import qp_solver_of
from nmpcgen.config import NU, NX, Config, OcpConfig, QpConfig, RobustConfig
from nmpcgen.bench.robust import PLAIN as _PLAIN
from nmpcgen.errors import SolverError
from nmpcgen.ocp import layout_of, stage_functions

#: these tests check the QP and the constraint rows against references of the plain cost; the
#: [robust] safeguards' terms have their own oracle (tests/test_robust.py)
PLAIN_ROBUST = RobustConfig(**_PLAIN)

NZ = NX + NU
RATE = (0.6, 0.6, 0.6)  # rad/s: tight enough to be active in many of the random QPs
RATE_LONG = (2.0, 2.0, 2.0)  # rad/s, at N = 80
QPS_PER_SOLVER = 87  # 6 solvers -> 522 QPs
QPS_LONG = 30  # per long-horizon solver without rate bounds (N = 40 and 80)
PRIMAL_TOL = 1e-7  # our step against the exact reference: du absolute, the whole step
# relative to 1 + |step| (dx_N moves by up to ~1000 per unit of du)
HPIPM_TOL = 1e-6  # against HPIPM where its result passes the KKT check (interior point)
KKT_TOL = 1e-8  # our step's own KKT residuals
#: The test solvers allow more QP iterations than the default config: cold starts of random QPs
#: with 70+ active constraints (N = 20 with rate bounds) need up to about 350, at N = 80 up to 1500.
MAX_ITER = 3000

CASES = [  # (name, N, rate_bound, qp.solver): both solvers on both short horizons (riccati: no rows)
    ("qpt10", 10, None, "dense"),
    ("qpt10r", 10, RATE, "dense"),
    ("qpt20", 20, None, "dense"),
    ("qpt20r", 20, RATE, "dense"),
    ("qpt10s", 10, None, "riccati"),
    ("qpt20s", 20, None, "riccati"),
]
LONG_CASES = [  # the long horizons with the default (auto: riccati there)
    ("qpt40", 40, None, "auto"),
    ("qpt80", 80, None, "auto"),
]


class QpSummary(UserWarning):
    """Carries the comparison's counts to the end of the test report (a warning, so that
    pytest-xdist workers forward it)."""


# ---------------------------------------------------------------------------------------------
# The sparse reference QP
@dataclass
class SparseQP:
    """Numeric data of one sparse QP: 1/2 w^T diag(h) w + g^T w, Aeq w = beq, lbx <= w <= ubx."""

    h: np.ndarray
    g: np.ndarray
    Aeq: sp.csc_matrix
    beq: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    a_nz: np.ndarray = field(repr=False)  # Aeq's nonzeros in the fixed CCS pattern of the conic

    @property
    def fixed(self) -> np.ndarray:
        return self.lbx == self.ubx

    def active(self, w, tol):
        """Boolean masks of the (non-fixed, finite) lower and upper bounds within tol of w."""
        free = ~self.fixed
        with np.errstate(invalid="ignore"):
            lo = free & np.isfinite(self.lbx) & (w - self.lbx <= tol * (1.0 + np.abs(self.lbx)))
            hi = free & np.isfinite(self.ubx) & (self.ubx - w <= tol * (1.0 + np.abs(self.ubx)))
        return lo, hi

    def normals(self, lo, hi) -> sp.csc_matrix:
        """Columns: gradients of the equality rows, the fixed variables, then the active bounds
        written as n^T w <= b (lower: -e_i, upper: +e_i)."""
        n = len(self.h)
        eye = sp.identity(n, format="csc")
        return sp.hstack([self.Aeq.T, eye[:, self.fixed], -eye[:, lo], eye[:, hi]], format="csc")

    def n_eq(self) -> int:
        return self.Aeq.shape[0] + int(self.fixed.sum())

    def feasibility(self, w) -> float:
        r = np.abs(self.Aeq @ w - self.beq).max()
        return max(r, np.max(self.lbx - w, initial=0.0), np.max(w - self.ubx, initial=0.0))


class ReferenceQP:
    """Builds the sparse QP of one feedback from CasADi's stage function and solves it with
    HPIPM, then makes the result exact with a KKT active-set loop."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.N = N = cfg.ocp.N
        self.nw = (N + 1) * NX + N * NU
        self.lin = stage_functions(cfg, layout_of(cfg, False), "ref").lin
        self.Q = np.asarray(cfg.ocp.Q)
        self.R = np.asarray(cfg.ocp.R)
        self.QN = np.asarray(cfg.ocp.Q_terminal)
        # the fixed pattern of Aeq: dense [A_k B_k] and -I per gap constraint, in CCS order
        rows, cols = [], []
        for k in range(N):
            for j in range(NZ):
                rows += range(k * NX, (k + 1) * NX)
                cols += [k * NZ + j] * NX
            rows += range(k * NX, (k + 1) * NX)
            cols += range((k + 1) * NZ, (k + 1) * NZ + NX)
        rows, cols = np.asarray(rows), np.asarray(cols)
        self._order = np.lexsort((rows, cols))
        self._rows, self._cols = rows, cols
        colind = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=self.nw))])
        self.a_sp = ca.Sparsity(N * NX, self.nw, colind.tolist(), rows[self._order].tolist())
        self.h_sp = ca.Sparsity.diag(self.nw)
        opts = {
            "N": N,
            "nx": [NX] * (N + 1),
            "nu": [NU] * N + [0],
            "ng": [0] * (N + 1),
            "error_on_fail": False,
            "hpipm": {
                "mode": "robust",
                "iter_max": 100,
                "res_g_max": 1e-10,
                "res_b_max": 1e-10,
                "res_d_max": 1e-10,
                "res_m_max": 1e-10,
            },
        }
        with _quiet_stdout():  # the HPIPM interface prints its detected structure
            self.hpipm = ca.conic(f"hpipm_{cfg.name}", "hpipm", {"h": self.h_sp, "a": self.a_sp}, opts)

    def assemble(self, X, U, yref, x0) -> SparseQP:
        N, ocp = self.N, self.cfg.ocp
        h = np.zeros(self.nw)
        g = np.zeros(self.nw)
        beq = np.zeros(N * NX)
        lbx = np.full(self.nw, -np.inf)
        ubx = np.full(self.nw, np.inf)
        vals = []
        p = np.zeros(1)
        for k in range(N):
            xn, A, B = (np.asarray(v) for v in self.lin(X[k], U[k], p))
            ix, iu = k * NZ, k * NZ + NX
            h[ix : ix + NX] = self.Q
            g[ix : ix + NX] = self.Q * (X[k] - yref[k, :NX])
            h[iu : iu + NU] = self.R
            g[iu : iu + NU] = self.R * (U[k] - yref[k, NX:])
            vals.append(np.hstack([A, B]).T.ravel())  # column by column, as the pattern
            vals.append(-np.ones(NX))
            beq[k * NX : (k + 1) * NX] = X[k + 1] - xn.ravel()  # -c_k
            lbx[iu : iu + NU] = np.asarray(ocp.u_min) - U[k]
            ubx[iu : iu + NU] = np.asarray(ocp.u_max) - U[k]
        h[N * NZ :] = self.QN
        g[N * NZ :] = self.QN * (X[N] - yref[N, :NX])
        lbx[:NX] = ubx[:NX] = x0 - X[0]
        if ocp.rate_bound is not None:
            rb = np.asarray(ocp.rate_bound)
            for k in range(1, N + 1):
                lbx[k * NZ + 10 : k * NZ + 13] = -rb - X[k, 10:13]
                ubx[k * NZ + 10 : k * NZ + 13] = rb - X[k, 10:13]
        vals = np.concatenate(vals)
        Aeq = sp.csc_matrix((vals, (self._rows, self._cols)), shape=(N * NX, self.nw))
        return SparseQP(h, g, Aeq, beq, lbx, ubx, vals[self._order])

    def hpipm_solve(self, qp: SparseQP):
        """HPIPM's primal solution and whether it reports convergence."""
        r = self.hpipm(
            h=ca.DM(self.h_sp, qp.h),
            g=qp.g,
            a=ca.DM(self.a_sp, qp.a_nz),
            lba=qp.beq,
            uba=qp.beq,
            lbx=qp.lbx,
            ubx=qp.ubx,
        )
        return np.asarray(r["x"]).ravel(), self.hpipm.stats()["return_status"] == 0

    @staticmethod
    def exact(qp: SparseQP) -> np.ndarray:
        """Exact solution of the sparse QP, independent of the C solver's condensing and method.

        1. Null space of the equality constraints (dynamics and dx_0) by a dense QR:
           w = w_p + Z v with E w_p = b_e and E Z = 0.
        2. The reduced QP min 1/2 v^T Hr v + gr^T v s.t. G v <= d (the bounds), with
           Hr = L L^T, becomes a least-distance problem in u = L^T v + L^-1 gr, solved exactly
           by Lawson and Hanson's NNLS active-set method (scipy.optimize.nnls).
        3. Polish: the equality-constrained QP on an independent subset of the bounds that carry
           a positive multiplier, kept if it is at least as feasible.
        """
        free = ~qp.fixed
        E = sp.vstack([qp.Aeq, sp.identity(len(qp.h), format="csr")[qp.fixed]]).toarray()
        b_e = np.concatenate([qp.beq, qp.lbx[qp.fixed]])
        m_e = E.shape[0]
        Qf, Rf = scipy.linalg.qr(E.T)
        w_p = Qf[:, :m_e] @ scipy.linalg.solve_triangular(Rf[:m_e], b_e, trans="T")
        Z = Qf[:, m_e:]
        Hr = Z.T @ (qp.h[:, None] * Z)
        gr = Z.T @ (qp.h * w_p + qp.g)
        lo_idx = np.flatnonzero(free & np.isfinite(qp.lbx))
        hi_idx = np.flatnonzero(free & np.isfinite(qp.ubx))
        G = np.vstack([-Z[lo_idx], Z[hi_idx]])
        d = np.concatenate([w_p[lo_idx] - qp.lbx[lo_idx], qp.ubx[hi_idx] - w_p[hi_idx]])
        n = Z.shape[1]
        L = np.linalg.cholesky(Hr)
        Gh = scipy.linalg.solve_triangular(L, G.T, lower=True).T  # G L^-T
        c = scipy.linalg.solve_triangular(L, gr, lower=True)  # L^-1 gr
        e = d + Gh @ c  # Gh u <= e
        # least distance: min |u| s.t. -Gh u >= -e  <=>  NNLS min |[-Gh^T; -e^T] y - e_{n+1}|
        A_nnls = np.vstack([-Gh.T, -e[None, :]])
        rhs = np.zeros(n + 1)
        rhs[n] = 1.0
        y, _ = nnls(A_nnls, rhs, maxiter=50 * A_nnls.shape[1])
        r = A_nnls @ y - rhs
        if not r[n] < 0.0:
            raise AssertionError("reference: the QP's bounds are inconsistent (infeasible QP)")
        v = scipy.linalg.solve_triangular(L.T, -r[:n] / r[n] - c, lower=False)
        lam = y / -r[n]  # multipliers of G v <= d
        S = np.flatnonzero(lam > 1e-12 * max(1.0, lam.max(initial=0.0)))
        if S.size:
            S = S[_independent_rows(G[S])]
            K = np.block([[Hr, G[S].T], [G[S], np.zeros((S.size, S.size))]])
            sol = np.linalg.solve(K, np.concatenate([-gr, d[S]]))
            if np.max(G @ sol[:n] - d, initial=0.0) <= max(np.max(G @ v - d, initial=0.0), 1e-12) and np.min(
                sol[n:], initial=0.0
            ) >= -1e-9 * max(1.0, np.abs(sol[n:]).max()):
                v = sol[:n]
        return w_p + Z @ v


def _independent_rows(M, rtol=1e-10) -> np.ndarray:
    """Indices (sorted) of a maximal linearly independent subset of the rows of M."""
    _, R, piv = scipy.linalg.qr(M.T, mode="economic", pivoting=True)
    diag = np.abs(np.diag(R))
    if diag.size == 0 or diag[0] == 0.0:
        return np.zeros(0, dtype=int)
    return np.sort(piv[: int(np.sum(diag > rtol * diag[0]))])


def kkt_multipliers(M: sp.spmatrix, grad, ne: int):
    """Multipliers y that minimise |M y + grad| (columns of M: the ne equality gradients, then the
    active inequality normals, whose multipliers must be >= 0).

    Fast path: the sparse semi-normal equations (M^T M) y = -M^T grad by a sparse LU, with two
    steps of iterative refinement; kept only when it proves the KKT conditions outright
    (stationarity, unscaled, and signs within KKT_TOL / 10: a y that does is a certificate however
    it was found). Otherwise, and where M^T M is singular (dependent constraints), the dense least squares
    and, if that gives a negative multiplier, bounded least squares decide, as before."""
    try:
        lu = scipy.sparse.linalg.splu((M.T @ M).tocsc())
        y = lu.solve(-(M.T @ grad))
        for _ in range(2):
            y += lu.solve(M.T @ (-grad - M @ y))
        if (
            np.all(np.isfinite(y))
            and np.abs(M @ y + grad).max() <= 0.1 * KKT_TOL
            and (y.size == ne or y[ne:].min() >= -0.1 * KKT_TOL)
        ):
            return y
    except RuntimeError:  # singular: dependent active constraints
        pass
    Md = M.toarray()
    y = scipy.linalg.lstsq(Md, -grad, lapack_driver="gelsd")[0]
    if y.size > ne and y[ne:].min() < -KKT_TOL:
        lb = np.r_[np.full(ne, -np.inf), np.zeros(Md.shape[1] - ne)]
        y = lsq_linear(Md, -grad, bounds=(lb, np.inf), method="bvls", tol=1e-14).x
    return y


def kkt_residuals(qp: SparseQP, w, act_tol=1e-9) -> dict:
    """KKT conditions of w: multipliers of the constraints active at w by least squares
    (bounded least squares if that gives a negative one: dependent constraints)."""
    lo, hi = qp.active(w, act_tol)
    M = qp.normals(lo, hi)
    grad = qp.h * w + qp.g
    ne = qp.n_eq()
    y = kkt_multipliers(M, grad, ne)
    stat = np.abs(M @ y + grad).max()
    scale = 1.0 + np.abs(qp.g).max()
    return {
        "stationarity": stat / scale,
        "feasibility": qp.feasibility(w),
        "min_multiplier": float(y[ne:].min()) if y.size > ne else 0.0,
        "n_active": int(lo.sum() + hi.sum()),
    }


class _quiet_stdout:
    """Silence C-level stdout (file descriptor 1) inside the block."""

    def __enter__(self):
        self._saved = os.dup(1)
        self._null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(self._null, 1)

    def __exit__(self, *exc):
        os.dup2(self._saved, 1)
        os.close(self._saved)
        os.close(self._null)


# ---------------------------------------------------------------------------------------------
# Random problems
def random_quaternion(rng, max_tilt):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0.0, max_tilt)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def random_state(rng, cfg, gentle=False):
    x = np.zeros(NX)
    x[0:3] = rng.uniform(-2, 2, 3)
    x[3:7] = random_quaternion(rng, 0.05 if gentle else 0.5)  # near level: up to ~30 degrees
    x[7:10] = rng.uniform(-1, 1, 3) * (0.1 if gentle else 4.0)  # several m/s
    w_max = np.array([1.0, 1.0, 0.3]) * (0.1 if gentle else 1.0)
    if cfg.ocp.rate_bound is not None:  # node 0 is not bounded, but keep it reachable
        w_max = np.minimum(w_max, 0.9 * np.asarray(cfg.ocp.rate_bound))
    x[10:13] = rng.uniform(-1, 1, 3) * w_max
    return x


def random_reference(rng, cfg, x0, gentle=False):
    """Hover targets near and far, moving references that ask for full thrust, tilted ones."""
    N, dt, hover = cfg.ocp.N, cfg.ocp.dt, cfg.airframe.hover_thrust
    y = np.zeros((N + 1, NZ))
    y[:, 3] = 1.0
    y[:, 13:] = hover
    kind = rng.integers(4)
    if gentle:  # a small correction: usually no bound active
        y[:, 0:3] = x0[0:3] + rng.uniform(-0.05, 0.05, 3)
    elif kind == 0:
        y[:, 0:3] = x0[0:3] + rng.uniform(-1.5, 1.5, 3)
    elif kind == 1:  # far away: saturates thrust
        y[:, 0:3] = x0[0:3] + rng.uniform(-5, 5, 3)
    elif kind == 2:  # moving fast, with reference inputs up to and beyond full thrust
        v = rng.uniform(-6, 6, 3)
        t = np.arange(N + 1) * dt
        y[:, 0:3] = x0[0:3] + rng.uniform(-1, 1, 3) + t[:, None] * v
        y[:, 7:10] = v
        y[:, 13:] = rng.uniform(0.0, 1.2, (N + 1, NU))
    else:  # tilted, rotating reference attitude
        for k in range(N + 1):
            y[k, 3:7] = random_quaternion(rng, 0.5)
        y[:, 10:13] = rng.uniform(-1.5, 1.5, 3)
        y[:, 0:3] = x0[0:3] + rng.uniform(-2, 2, 3)
    return y


def random_iterate(rng, cfg, x0, noise=1.0):
    """A perturbed guess: x0 at every node or a rollout of noisy hover thrust, plus noise."""
    N, hover = cfg.ocp.N, cfg.airframe.hover_thrust
    U = np.clip(hover + rng.normal(size=(N, NU)) * rng.uniform(0.0, 0.05 * noise), *_bounds(cfg))
    if rng.random() < 0.5:
        X = np.tile(x0, (N + 1, 1))
    else:
        from nmpcgen.lab.sim import rk4_step

        X = np.empty((N + 1, NX))
        X[0] = x0
        for k in range(N):
            X[k + 1] = rk4_step(X[k], U[k], cfg.ocp.dt, cfg.airframe)
    X = X + rng.normal(size=X.shape) * rng.uniform(0.0, 0.1 * noise)
    X[:, 3:7] /= np.linalg.norm(X[:, 3:7], axis=1, keepdims=True)
    U = U + rng.normal(size=U.shape) * rng.uniform(0.0, 0.02 * noise)  # may leave the bounds a little
    return X, U


def _bounds(cfg):
    return np.asarray(cfg.ocp.u_min), np.asarray(cfg.ocp.u_max)


def shift_reference(yref):
    return np.vstack([yref[1:], yref[-1:]])


# ---------------------------------------------------------------------------------------------
def _solvers(gen_dir, cases):
    limit_blas_threads(1)  # the reference's dense linear algebra is small: threads only cost here
    out = []
    for name, N, rb, qp_solver in cases:
        cfg = Config(
            robust=PLAIN_ROBUST,
            name=name,
            ocp=OcpConfig(N=N, rate_bound=rb),
            qp=QpConfig(max_iter=MAX_ITER, solver=qp_solver),
        )
        art = nmpcgen.build(cfg, out_dir=gen_dir / name)
        assert json.loads((art / "manifest.json").read_text())["qp_solver"] == qp_solver_of(cfg)
        out.append((cfg, nmpcgen.load(art), ReferenceQP(cfg)))
    return out


@pytest.fixture(scope="module")
def solvers(gen_dir):
    return _solvers(gen_dir, CASES)


@pytest.fixture(scope="module")
def long_solvers(gen_dir):
    return _solvers(gen_dir, LONG_CASES)


def _step_vector(X0, U0, X1, U1):
    N = U0.shape[0]
    parts = []
    for k in range(N):
        parts += [X1[k] - X0[k], U1[k] - U0[k]]
    parts.append(X1[N] - X0[N])
    return np.concatenate(parts)


def compare_feedback_steps(solvers, rng, per_solver: int, hpipm_every: int = 4):
    """Run ``per_solver`` random QPs on each (cfg, solver, reference) and compare every feedback
    step with the exact reference.  Returns (stats, failures)."""
    from nmpcgen.lab.sim import rk4_step

    stats = {
        "compared": 0,
        "input_active": 0,
        "rate_active": 0,
        "cold": 0,
        "chained": 0,
        "max_err": 0.0,
        "max_stat": 0.0,
        "max_iter": 0,
        "over_default_max_iter": 0,
        "max_rel_err": 0.0,
        "max_du_err": 0.0,
        "hpipm_runs": 0,
        "hpipm_converged": 0,
        "hpipm_err": 0.0,
    }
    failures = []
    for cfg, s, ref in solvers:
        N = cfg.ocp.N
        n = 0
        while n < per_solver:
            gentle = rng.random() < 0.15
            x0 = random_state(rng, cfg, gentle)
            yref = random_reference(rng, cfg, x0, gentle)
            X, U = random_iterate(rng, cfg, x0, 0.1 if gentle else 1.0)
            if rng.random() < 0.25:  # cold start (clears the working set guess) ...
                s.reset(x0)
                stats["cold"] += 1
            s.set_iterate(X, U)  # ... else warm-started from an unrelated QP's working set
            chain = int(rng.integers(1, 4))  # then a few closed-loop steps on shifted iterates
            for step in range(min(chain, per_solver - n)):
                s.set_reference(yref)
                s.prepare()
                X0, U0 = s.iterate()
                s.feedback(x0)
                X1, U1 = s.iterate()
                info = s.info()
                w = _step_vector(X0, U0, X1, U1)
                qp = ref.assemble(X0, U0, yref, x0)
                w_ref = ref.exact(qp)
                err = np.abs(w - w_ref).max()
                scale = 1.0 + np.abs(w_ref).max()
                kkt = kkt_residuals(qp, w)
                lo, hi = qp.active(w_ref, 1e-9)
                act = lo | hi
                n_u = sum(int(act[k * NZ + NX : (k + 1) * NZ].sum()) for k in range(N))
                stats["compared"] += 1
                stats["input_active"] += int(n_u > 0)
                stats["rate_active"] += int(act.sum() > n_u)
                stats["chained"] += int(step > 0)
                stats["max_err"] = max(stats["max_err"], err)
                stats["max_rel_err"] = max(stats["max_rel_err"], err / scale)
                stats["max_stat"] = max(stats["max_stat"], kkt["stationarity"])
                stats["max_iter"] = max(stats["max_iter"], info["qp_iterations"])
                stats["over_default_max_iter"] += int(info["qp_iterations"] > QpConfig().max_iter)
                du_err = max(np.abs(w - w_ref)[k * NZ + NX : (k + 1) * NZ].max() for k in range(N))
                stats["max_du_err"] = max(stats["max_du_err"], du_err)
                hpipm_bad = False
                if stats["compared"] % hpipm_every == 0:
                    # the CasADi solver: where its own result passes the KKT check, ours must agree
                    # to an interior point's accuracy
                    w_h, _ = ref.hpipm_solve(qp)
                    stats["hpipm_runs"] += 1
                    k_h = kkt_residuals(qp, w_h)
                    if max(k_h["stationarity"], k_h["feasibility"], -k_h["min_multiplier"]) <= KKT_TOL:
                        stats["hpipm_converged"] += 1
                        e_h = np.abs(w - w_h).max() / scale
                        stats["hpipm_err"] = max(stats["hpipm_err"], e_h)
                        hpipm_bad = e_h > HPIPM_TOL
                bad = (
                    err > PRIMAL_TOL * scale
                    or du_err > PRIMAL_TOL
                    or hpipm_bad
                    or kkt["stationarity"] > KKT_TOL
                    or kkt["feasibility"] > KKT_TOL
                    or kkt["min_multiplier"] < -KKT_TOL
                )
                if bad:
                    failures.append(
                        f"{cfg.name} QP {n} (step {step} of a chain, {info['qp_iterations']} QP "
                        f"iterations, {info['n_active']} active): |dw - ref| = {err:.2e} (du: {du_err:.2e}) with "
                        f"|ref| = {scale - 1:.3g}; our KKT residuals {kkt}; the reference's "
                        f"{kkt_residuals(qp, w_ref)}"
                    )
                n += 1
                # the next closed-loop step: nominal plant, shifted reference and iterate
                x0 = rk4_step(x0, U1[0], cfg.ocp.dt, cfg.airframe)
                yref = shift_reference(yref)
                s.shift()
    return stats, failures


def test_feedback_step_matches_sparse_qp(solvers, capsys):
    """>= 500 QPs: the primal step of one feedback equals the exact solution of the sparse QP, for
    both QP solvers (dense and riccati) at N = 10 and 20."""
    _check_steps(solvers, QPS_PER_SOLVER, 500, 150, 50, "N = 10 and 20, dense and riccati", capsys)


def test_long_horizon_steps_match_sparse_qp(long_solvers, capsys):
    """N = 40 and 80 (the default solver there: riccati): the same check, the same tolerances."""
    _check_steps(long_solvers, QPS_LONG, 60, 20, 0, "N = 40 and 80, riccati", capsys)


def _check_steps(solvers, per_solver, n_min, input_min, rate_min, what, capsys):
    stats, failures = compare_feedback_steps(solvers, np.random.default_rng(20240611), per_solver)
    summary = (
        f"test_qp: compared {stats['compared']} QPs ({what}, with and without rate bounds; "
        f"{stats['cold']} cold starts, {stats['chained']} after a shift): {stats['input_active']} with "
        f"active input bounds, {stats['rate_active']} with active rate bounds; max |dw - ref| = "
        f"{stats['max_err']:.1e} ({stats['max_rel_err']:.1e} relative to 1 + |ref|; du alone "
        f"{stats['max_du_err']:.1e}), max stationarity {stats['max_stat']:.1e}; HPIPM's result passed "
        f"the KKT check on {stats['hpipm_converged']} of {stats['hpipm_runs']} and we agree with it "
        f"there to {stats['hpipm_err']:.1e} relative; QP iterations up to "
        f"{stats['max_iter']} "
        f"({stats['over_default_max_iter']} above the default cap {QpConfig().max_iter})"
    )
    with capsys.disabled():  # shown in a serial run ...
        print("\n" + summary)
    warnings.warn(QpSummary(summary))  # ... and, through the warnings summary, under pytest-xdist
    assert stats["compared"] >= n_min
    assert stats["input_active"] >= input_min and stats["rate_active"] >= rate_min, summary
    assert not failures, (
        f"{len(failures)} of {stats['compared']} QPs disagree:\n" + "\n".join(failures[:20]) + "\n" + summary
    )


# ---------------------------------------------------------------------------------------------
# Error statuses
@pytest.fixture(scope="module")
def tight(gen_dir):
    cfg = Config(robust=PLAIN_ROBUST, name="qptight", ocp=OcpConfig(N=10, rate_bound=(0.1, 0.1, 0.1)))
    return cfg, nmpcgen.build(cfg, out_dir=gen_dir / cfg.name)


def _spinning(cfg):
    x0 = np.zeros(NX)
    x0[2] = 1.0
    x0[3] = 1.0
    x0[10:13] = (20.0, -20.0, 20.0)
    yref = np.zeros((cfg.ocp.N + 1, NZ))
    yref[:, 2] = 1.0
    yref[:, 3] = 1.0
    yref[:, 13:] = cfg.airframe.hover_thrust
    return x0, yref


def test_infeasible_qp_raises(tight):
    cfg, art = tight
    s = nmpcgen.load(art)
    x0, yref = _spinning(cfg)
    s.reset(x0)
    s.set_reference(yref)
    s.prepare()
    with pytest.raises(SolverError) as exc:
        s.feedback(x0)
    assert exc.value.status_name == "QP_INFEASIBLE"
    assert s.info()["status_name"] == "QP_INFEASIBLE"


def test_infeasible_qp_fallback(tight):
    """raise_on_error=False: the fallback command (the plan's first input, within the bounds), and,
    as the C header documents, the iterate restarted from x0 (inputs kept where admissible, else
    hover) so that the next prepare does not repeat the failure."""
    cfg, art = tight
    s = nmpcgen.load(art, raise_on_error=False)
    x0, yref = _spinning(cfg)
    s.reset(x0)
    X, U = s.iterate()
    U = U + np.linspace(-0.3, 1.2, U.size).reshape(U.shape)  # partly outside the bounds
    s.set_iterate(X, U)
    s.set_reference(yref)
    s.prepare()
    u0 = s.feedback(x0)
    assert s.status_name(s.last_status) == "QP_INFEASIBLE"
    lo, hi = _bounds(cfg)
    assert np.all(u0 >= lo) and np.all(u0 <= hi)
    np.testing.assert_array_equal(u0, np.clip(U[0], lo, hi))
    X1, U1 = s.iterate()
    np.testing.assert_array_equal(X1, np.tile(x0, (cfg.ocp.N + 1, 1)))
    admissible = (U >= lo) & (U <= hi)
    np.testing.assert_array_equal(U1, np.where(admissible, U, cfg.airframe.hover_thrust))
    assert not admissible.all() and admissible.any()


def test_nonfinite_x0_and_not_prepared(tight):
    cfg, art = tight
    s = nmpcgen.load(art)
    x0 = np.zeros(NX)
    x0[3] = 1.0
    s.reset(x0)
    s.prepare()
    before = s.iterate()
    for bad in (np.nan, np.inf):
        x = x0.copy()
        x[7] = bad
        with pytest.raises(SolverError) as exc:
            s.feedback(x)
        assert exc.value.status_name == "NONFINITE_INPUT"
        for a, b in zip(s.iterate(), before):  # an invalid x0 leaves the iterate alone
            np.testing.assert_array_equal(a, b)
    s.feedback(x0)  # still prepared: the bad calls changed nothing
    with pytest.raises(SolverError) as exc:
        s.feedback(x0)  # a second feedback needs a new prepare
    assert exc.value.status_name == "NOT_PREPARED"
    s.prepare()
    s.set_reference(np.tile(np.r_[x0, [cfg.airframe.hover_thrust] * NU], (cfg.ocp.N + 1, 1)))
    with pytest.raises(SolverError) as exc:
        s.feedback(x0)  # a new reference also needs a new prepare
    assert exc.value.status_name == "NOT_PREPARED"
    fresh = nmpcgen.load(art, raise_on_error=False)
    u0 = fresh.feedback(x0)  # never prepared
    assert fresh.status_name(fresh.last_status) == "NOT_PREPARED"
    assert np.all(np.isfinite(u0))


# ---------------------------------------------------------------------------------------------
# No heap allocation after create
HARNESS = r"""
/* Counts heap calls made by the solver library (linked with -Wl,--wrap=...) around a closed loop
 * of prepare / feedback / shift.  argv[1] = steps, argv[2] = 1 to allocate on purpose inside the
 * loop (proves the counter works).  Prints "create <n> loop <n> active <n> ok <n>". */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "@P@_nmpc.h"
#include "@P@_casadi.h"

static long n_calls;
void *__real_malloc(size_t n);
void *__real_calloc(size_t m, size_t n);
void *__real_realloc(void *p, size_t n);
void __real_free(void *p);
int __real_posix_memalign(void **p, size_t a, size_t n);
void *__real_aligned_alloc(size_t a, size_t n);
void *__wrap_malloc(size_t n) { ++n_calls; return __real_malloc(n); }
void *__wrap_calloc(size_t m, size_t n) { ++n_calls; return __real_calloc(m, n); }
void *__wrap_realloc(void *p, size_t n) { ++n_calls; return __real_realloc(p, n); }
void __wrap_free(void *p) { if (p) ++n_calls; __real_free(p); }
int __wrap_posix_memalign(void **p, size_t a, size_t n) { ++n_calls; return __real_posix_memalign(p, a, n); }
void *__wrap_aligned_alloc(size_t a, size_t n) { ++n_calls; return __real_aligned_alloc(a, n); }

#define NX @PU@_NX
#define NU @PU@_NU
#define NY @PU@_NY
#define N @PU@_N

int main(int argc, char **argv)
{
    static double yref[(N + 1) * NY], x0[NX], xn[NX], u0[NU], p[1];
    @P@_nmpc_t *s = NULL;
    @P@_nmpc_info_t info;
    const int steps = argc > 1 ? atoi(argv[1]) : 200, leak = argc > 2 ? atoi(argv[2]) : 0;
    long after_create, after_loop;
    int t, k, i, n_active = 0, n_ok = 0;
    double bad[NX];
    if (@P@_nmpc_create(&s) != @PU@_OK)
        return 2;
    after_create = n_calls;
    memset(x0, 0, sizeof(x0));
    x0[3] = 1.0;
    x0[10] = 0.5; /* some body rate, and a target far away: thrust and rate bounds active */
    for (t = 0; t < steps; ++t) {
        const double tt = 0.1 * t;
        for (k = 0; k <= N; ++k) {
            double *y = yref + k * NY;
            const double tk = tt + 0.1 * k;
            memset(y, 0, sizeof(double) * NY);
            y[0] = 5.0 * sin(0.9 * tk);
            y[1] = 5.0 * cos(0.9 * tk);
            y[2] = 2.0 + (t / 50 % 2 ? 3.0 : -1.0);
            y[3] = 1.0;
            for (i = 0; i < NU; ++i)
                y[NX + i] = t % 7 == 0 ? 1.0 : 0.12;
        }
        @P@_nmpc_set_reference(s, yref);
        if (@P@_nmpc_prepare(s) != @PU@_OK)
            return 3;
        if (leak) { /* volatile: the compiler may not elide the pair */
            void *volatile v = malloc(16);
            free(v);
        }
        if (@P@_nmpc_feedback(s, x0, u0) == @PU@_OK)
            ++n_ok;
        @P@_nmpc_get_info(s, &info);
        if (info.n_active > 0)
            ++n_active;
        /* error paths must not allocate either */
        memcpy(bad, x0, sizeof(bad));
        bad[0] = NAN;
        @P@_nmpc_feedback(s, bad, u0);
        @P@_nmpc_feedback(s, x0, u0); /* NOT_PREPARED */
        /* plant: the OCP's own RK4 model over one node (0.1 s); the iterate shifts along */
        @P@_casadi_dyn(x0, u0, p, xn);
        memcpy(x0, xn, sizeof(x0));
        { /* a plant keeps its attitude a unit quaternion (RK4 alone drifts off it) */
            const double qn = sqrt(x0[3] * x0[3] + x0[4] * x0[4] + x0[5] * x0[5] + x0[6] * x0[6]);
            for (i = 3; i < 7; ++i)
                x0[i] /= qn;
        }
        @P@_nmpc_shift(s);
        if (t % 97 == 0)
            @P@_nmpc_reset(s, x0);
    }
    after_loop = n_calls;
    @P@_nmpc_free(s);
    printf("create %ld loop %ld active %d ok %d free %ld\n", after_create, after_loop - after_create,
           n_active, n_ok, n_calls - after_loop);
    return 0;
}
"""


@pytest.fixture(scope="module", params=["dense", "riccati", "riccati-N20"])
def alloc_harness(gen_dir, tmp_path_factory, request):
    # rate bounds, and soft and hard constraints of every other kind (far away / loose: the rate and
    # thrust bounds stay what the loop hits; the rows are condensed and checked all the same); the
    # riccati solver takes no soft rows: its harness flies the input and rate bounds alone
    cons = []
    if request.param == "dense":
        cons += [
            {"kind": "tilt", "max_deg": 170},
            {"kind": "speed", "max": 1000.0},
            {"kind": "sphere", "centre": [50, 50, 50], "radius": 1, "soft": True, "l1": 100, "l2": 1},
            {"kind": "cylinder", "centre": [-50, 50], "radius": 1, "soft": True, "l1": 100, "l2": 1},
        ]
    # the riccati variant (no rows) flies the [robust] defaults with the rate bounds: without them this
    # loop loses the vehicle (100 m below the reference within 400 steps, with either solver), and which
    # of the feedbacks of a tumbling vehicle's QPs fail then turns on the last digits of the
    # factorisation (OK ones out of 400, measured: 400 with one order of the passes' sums, 75 with
    # another); with them it stays between z = -1.4 and 5.4 m and every feedback is OK
    # (riccati-N20: the column pairs and the two-node linearisation of the long horizons)
    solver, _, horizon = request.param.partition("-N")
    cfg = Config(
        robust=PLAIN_ROBUST if solver == "dense" else RobustConfig(),
        name=f"qpalloc{solver[0]}{horizon}",
        ocp=OcpConfig(N=int(horizon or 10), rate_bound=(1.0, 1.0, 1.0)),
        constraints=cons,
        qp=QpConfig(solver=solver),
    )
    art = nmpcgen.generate(cfg, out_dir=gen_dir / cfg.name)
    r = subprocess.run(["make", "-s", "-C", str(art), "static"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    tmp = tmp_path_factory.mktemp("alloc")
    src = tmp / "alloc.c"
    src.write_text(HARNESS.replace("@PU@", cfg.name.upper()).replace("@P@", cfg.name))
    exe = tmp / "alloc"
    wrap = ",".join(f"--wrap={f}" for f in ("malloc", "calloc", "realloc", "free", "posix_memalign", "aligned_alloc"))
    cmd = [
        os.environ.get("CC", "gcc"),
        "-std=c99",
        "-O2",
        "-Wall",
        "-fno-builtin-malloc",
        "-fno-builtin-free",
        f"-I{art}",
        str(src),
        str(art / f"lib{cfg.name}_nmpc.a"),
        f"-Wl,{wrap}",
        "-lm",
        "-o",
        str(exe),
    ]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, " ".join(cmd) + "\n" + r.stdout + r.stderr
    return exe, 300 if solver == "dense" else 390


def _run_harness(exe, *args) -> dict:
    r = subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    words = r.stdout.split()
    return {words[i]: int(words[i + 1]) for i in range(0, len(words), 2)}


def test_no_heap_allocation_after_create(alloc_harness):
    exe, min_ok = alloc_harness
    res = _run_harness(exe, 400, 0)
    assert res["create"] == 1, res  # the counter sees create's one allocation ...
    assert res["free"] == 1, res  # ... and free's release
    assert res["loop"] == 0, res  # prepare / feedback / shift / reset: none
    assert res["active"] > 50 and res["ok"] > min_ok, res  # the loop did hit active constraints
    # the counter is not blind: one malloc/free per step inside the loop is seen
    leak = _run_harness(exe, 50, 1)
    assert leak["loop"] == 100, leak


# ---------------------------------------------------------------------------------------------
# General inequalities: the [[constraints]] rows (hard and soft) in the same reference QP
GENERAL_CASES = [  # (name, N, constraints, rate_bound)
    (
        "qpg10",
        10,
        [
            {"kind": "tilt", "max_deg": 25.0},
            {"kind": "speed", "max": 2.5},
            {"kind": "state", "states": ["pz"], "min": -1.5, "name": "floor"},
            {"kind": "sphere", "centre": [0.5, 0.5, 0.0], "radius": 1.0, "soft": True, "l1": 20.0, "l2": 2.0},
        ],
        RATE,
    ),
    (
        "qpg20",
        20,
        [
            {"kind": "tilt", "max_deg": 30.0, "nodes": [2, 20]},
            {"kind": "cylinder", "centre": [0.0, 0.0], "radius": 1.2, "soft": True, "l1": 5.0, "l2": 1.0},
            {
                "kind": "state",
                "states": ["vz", "pz"],
                "min": [-2.0, -1.5],
                "max": [2.0, 3.0],
                "soft": True,
                "l1": 10.0,
                "l2": 1.0,
                "name": "band",
            },
        ],
        None,
    ),
]
#: A long horizon with constraint rows (auto: the dense solver there).  N = 80 with rows is left out:
#: measured, the condensed QP is not exact there (README, "The QP solver").
GENERAL_LONG_CASES = [
    (
        "qpg40",
        40,
        [
            {"kind": "tilt", "max_deg": 25.0},
            {"kind": "state", "states": ["pz"], "min": -1.5, "name": "floor"},
            {"kind": "sphere", "centre": [0.5, 0.5, 0.0], "radius": 1.0, "soft": True, "l1": 20.0, "l2": 2.0},
        ],
        RATE_LONG,
    ),
]
BIG_BOUND = 1e299


@dataclass
class GeneralQP:
    """A SparseQP (variables w = [dx_0, du_0, ..., dx_N, s]) plus rows glo <= Cg w <= ghi."""

    base: SparseQP
    Cg: np.ndarray
    glo: np.ndarray
    ghi: np.ndarray

    def row_active(self, w, tol):
        r = self.Cg @ w
        lo = (self.glo > -BIG_BOUND) & (r - self.glo <= tol * (1.0 + np.abs(self.glo)))
        hi = (self.ghi < BIG_BOUND) & (self.ghi - r <= tol * (1.0 + np.abs(self.ghi)))
        return lo, hi

    def feasibility(self, w) -> float:
        r = self.Cg @ w
        viol = np.concatenate(
            [np.where(self.glo > -BIG_BOUND, self.glo - r, 0.0), np.where(self.ghi < BIG_BOUND, r - self.ghi, 0.0)]
        )
        return max(self.base.feasibility(w), np.max(viol, initial=0.0))


class GeneralReferenceQP(ReferenceQP):
    """The sparse QP of one feedback with the solver's constraint rows, slacks and the multipliers'
    curvature (from the multipliers the solver's prepare used, read back from the C)."""

    def __init__(self, cfg: Config):
        super().__init__(cfg)
        from nmpcgen.constraints import layout as constraint_layout

        sf = stage_functions(cfg, layout_of(cfg, False), "gref")
        self.con, self.hess = sf.con, sf.con_hess
        self.lay = constraint_layout(cfg)

    def assemble_general(self, X, U, yref, x0, mu, cp) -> GeneralQP:
        N, lay = self.N, self.lay
        base = self.assemble(X, U, yref, x0)
        nw0 = self.nw
        ns = lay.ns
        h = np.concatenate([base.h, np.zeros(ns)])
        g = np.concatenate([base.g, np.zeros(ns)])
        for j, (l1, l2) in enumerate(lay.slack_weights()):
            h[nw0 + j], g[nw0 + j] = l2, l1 / 2.0
        lbx = np.concatenate([base.lbx, np.zeros(ns)])
        ubx = np.concatenate([base.ubx, np.full(ns, np.inf)])
        Aeq = sp.hstack([base.Aeq, sp.csc_matrix((base.Aeq.shape[0], ns))], format="csc")
        lin = {}
        for k in range(1, N + 1):
            uk = U[k] if k < N else np.zeros(NU)
            lin[k] = [np.asarray(v) for v in self.con(X[k], uk, cp)]
            if self.hess is not None:  # the multipliers' curvature on x_k (diagonal for tilt and speed)
                mur = np.zeros(lay.nr)
                for gi, (kk, r, _, _) in enumerate(lay.rows):
                    if kk == k:
                        mur[r] = mu[gi]
                M = np.asarray(self.hess(X[k], uk, cp, mur))
                assert np.abs(M - np.diag(np.diag(M))).max() == 0.0
                h[k * NZ : k * NZ + NX] += np.diag(M)
        Cg = np.zeros((lay.ng, nw0 + ns))
        glo, ghi = np.zeros(lay.ng), np.zeros(lay.ng)
        for gi, (k, r, si, side) in enumerate(lay.rows):
            rlo, rhi, Cx, Cu = lin[k]
            Cg[gi, k * NZ : k * NZ + NX] = Cx[r]
            if k < N:
                Cg[gi, k * NZ + NX : (k + 1) * NZ] = Cu[r]
            if si >= 0:
                Cg[gi, nw0 + si] = 1.0 if side > 0 else -1.0
            glo[gi], ghi[gi] = rlo[r, 0], rhi[r, 0]
        return GeneralQP(SparseQP(h, g, Aeq, base.beq, lbx, ubx, base.a_nz), Cg, glo, ghi)


def exact_general(q: GeneralQP) -> np.ndarray:
    """exact() of ReferenceQP with the general rows among the inequalities."""
    qp = q.base
    free = ~qp.fixed
    E = sp.vstack([qp.Aeq, sp.identity(len(qp.h), format="csr")[qp.fixed]]).toarray()
    b_e = np.concatenate([qp.beq, qp.lbx[qp.fixed]])
    m_e = E.shape[0]
    Qf, Rf = scipy.linalg.qr(E.T)
    w_p = Qf[:, :m_e] @ scipy.linalg.solve_triangular(Rf[:m_e], b_e, trans="T")
    Z = Qf[:, m_e:]
    Hr = Z.T @ (qp.h[:, None] * Z)
    gr = Z.T @ (qp.h * w_p + qp.g)
    lo_idx = np.flatnonzero(free & np.isfinite(qp.lbx))
    hi_idx = np.flatnonzero(free & np.isfinite(qp.ubx))
    CZ, Cw = q.Cg @ Z, q.Cg @ w_p
    glo_i, ghi_i = np.flatnonzero(q.glo > -BIG_BOUND), np.flatnonzero(q.ghi < BIG_BOUND)
    G = np.vstack([-Z[lo_idx], Z[hi_idx], -CZ[glo_i], CZ[ghi_i]])
    d = np.concatenate(
        [w_p[lo_idx] - qp.lbx[lo_idx], qp.ubx[hi_idx] - w_p[hi_idx], Cw[glo_i] - q.glo[glo_i], q.ghi[ghi_i] - Cw[ghi_i]]
    )
    n = Z.shape[1]
    L = np.linalg.cholesky(Hr)
    Gh = scipy.linalg.solve_triangular(L, G.T, lower=True).T
    c = scipy.linalg.solve_triangular(L, gr, lower=True)
    e = d + Gh @ c
    A_nnls = np.vstack([-Gh.T, -e[None, :]])
    rhs = np.zeros(n + 1)
    rhs[n] = 1.0
    y, _ = nnls(A_nnls, rhs, maxiter=50 * A_nnls.shape[1])
    r = A_nnls @ y - rhs
    if not r[n] < 0.0:
        raise AssertionError("reference: infeasible QP")
    v = scipy.linalg.solve_triangular(L.T, -r[:n] / r[n] - c, lower=False)
    lam = y / -r[n]
    S = np.flatnonzero(lam > 1e-12 * max(1.0, lam.max(initial=0.0)))
    if S.size:
        S = S[_independent_rows(G[S])]
        K = np.block([[Hr, G[S].T], [G[S], np.zeros((S.size, S.size))]])
        sol = np.linalg.solve(K, np.concatenate([-gr, d[S]]))
        if np.max(G @ sol[:n] - d, initial=0.0) <= max(np.max(G @ v - d, initial=0.0), 1e-12) and np.min(
            sol[n:], initial=0.0
        ) >= -1e-9 * max(1.0, np.abs(sol[n:]).max()):
            v = sol[:n]
    return w_p + Z @ v


def kkt_general(q: GeneralQP, w, act_tol=1e-9) -> dict:
    qp = q.base
    lo, hi = qp.active(w, act_tol)
    rlo, rhi = q.row_active(w, act_tol)
    M = sp.hstack([qp.normals(lo, hi), sp.csc_matrix(-q.Cg[rlo].T), sp.csc_matrix(q.Cg[rhi].T)], format="csc")
    grad = qp.h * w + qp.g
    ne = qp.n_eq()
    y = kkt_multipliers(M, grad, ne)
    return {
        "stationarity": np.abs(M @ y + grad).max() / (1.0 + np.abs(qp.g).max()),
        "feasibility": q.feasibility(w),
        "min_multiplier": float(y[ne:].min()) if y.size > ne else 0.0,
        "n_rows_active": int(rlo.sum() + rhi.sum()),
    }


def _general_solvers(gen_dir, cases, solver="dense"):
    limit_blas_threads(1)
    out = []
    for name, N, cons, rb in cases:
        cfg = Config(
            robust=PLAIN_ROBUST,
            name=name,
            ocp=OcpConfig(N=N, rate_bound=rb),
            qp=QpConfig(max_iter=MAX_ITER, solver=solver),
            constraints=cons,
        )
        assert qp_solver_of(cfg) == solver
        out.append((cfg, nmpcgen.load(nmpcgen.build(cfg, out_dir=gen_dir / name)), GeneralReferenceQP(cfg)))
    return out


@pytest.fixture(scope="module")
def general_solvers(gen_dir):
    return _general_solvers(gen_dir, GENERAL_CASES)


@pytest.mark.slow
def test_feedback_step_matches_sparse_qp_general_rows(general_solvers):
    """The same check with constraint rows: tilt, speed, floor, soft sphere, soft cylinder, a soft
    two-sided band, on part of the horizon too; the step (slacks included) equals the exact
    reference to 1e-7 and passes the KKT check to 1e-8."""
    _check_general(general_solvers, 60, 150, 50, 10)


#: Hard constraint rows on the riccati solver (asked for) at N = 10 and 40.
RICCATI_ROW_CASES = [
    (
        "qpr10",
        10,
        [
            {"kind": "tilt", "max_deg": 25.0},
            {"kind": "speed", "max": 2.5},
            {"kind": "state", "states": ["pz"], "min": -1.5, "name": "floor"},
        ],
        RATE,
    ),
]
RICCATI_ROW_LONG = [("qpr40", 40, [{"kind": "state", "states": ["pz"], "min": -1.5, "name": "floor"}], RATE_LONG)]


def test_riccati_steps_match_sparse_qp_hard_rows(gen_dir):
    """The riccati solver with hard rows (tilt, speed, floor, rate bounds) at N = 10 and a floor and
    rate bounds at N = 40: the same check, the same tolerances."""
    solvers = _general_solvers(gen_dir, RICCATI_ROW_CASES + RICCATI_ROW_LONG, solver="riccati")
    _check_general(solvers, 24, 30, 20, 0)


def test_long_horizon_steps_match_sparse_qp_general_rows(gen_dir):
    """N = 40 with constraint rows (hard and soft) and rate bounds: the same check, the same tolerances."""
    _check_general(_general_solvers(gen_dir, GENERAL_LONG_CASES), 20, 16, 12, 4)


def _check_general(general_solvers, per_solver, min_total, min_rows, min_soft):
    from nmpcgen.lab.sim import rk4_step

    rng = np.random.default_rng(7)
    n_total, n_rows_active, n_soft_active, worst, worst_kkt, failures = 0, 0, 0, 0.0, 0.0, []
    n_infeasible = 0
    for cfg, s, ref in general_solvers:
        cp = np.asarray(ref.lay.cp_default())
        for n in range(per_solver):
            x0 = random_state(rng, cfg)
            x0[0:3] = rng.uniform(-1.0, 1.0, 3)
            x0[7:10] = np.clip(x0[7:10], -1.2, 1.2)
            yref = random_reference(rng, cfg, x0)
            X, U = random_iterate(rng, cfg, x0, 0.5)
            if n % 4 == 0:
                s.reset(x0)
            s.set_iterate(X, U)
            for step in range(2):
                s.set_reference(yref)
                s.prepare()
                X0, U0 = s.iterate()
                mu = np.zeros(max(s.ng, 1))
                s._fn("get_multipliers")(s._s, s._ptr(mu))
                st = s._fn("feedback")(s._s, s._ptr(np.ascontiguousarray(x0)), s._u0p)
                q = ref.assemble_general(X0, U0, yref, x0, mu[: s.ng], cp)
                try:
                    w_ref = exact_general(q)
                    feasible = q.feasibility(w_ref) <= 1e-6
                except AssertionError:
                    feasible = False
                if not feasible:  # hard rows that cannot be met: the solver must say so
                    assert s.status_name(st) == "QP_INFEASIBLE", (cfg.name, n, s.status_name(st))
                    n_infeasible += 1
                    break
                assert s.status_name(st) == "OK", (cfg.name, n, s.status_name(st))
                X1, U1 = s.iterate()
                slack = np.zeros(max(s.ns, 1))
                s._fn("get_slacks")(s._s, s._ptr(slack))
                w = np.concatenate([_step_vector(X0, U0, X1, U1), slack[: s.ns]])
                scale = 1.0 + np.abs(w_ref).max()
                err = np.abs(w - w_ref).max()
                kkt = kkt_general(q, w, act_tol=1e-9 * scale)  # activity on the solution's scale, as the step check
                n_total += 1
                n_rows_active += int(kkt["n_rows_active"] > 0)
                n_soft_active += int(slack[: s.ns].max(initial=0.0) > 1e-9)
                worst = max(worst, err / scale)
                worst_kkt = max(worst_kkt, kkt["stationarity"])
                if (
                    err > PRIMAL_TOL * scale
                    or kkt["stationarity"] > KKT_TOL
                    or kkt["feasibility"] > KKT_TOL
                    or kkt["min_multiplier"] < -KKT_TOL
                ):
                    failures.append(f"{cfg.name} QP {n}.{step}: |dw - ref| {err:.2e} (|ref| {scale - 1:.3g}), {kkt}")
                x0 = rk4_step(x0, U1[0], cfg.ocp.dt, cfg.airframe)
                yref = shift_reference(yref)
                s.shift()
    print(
        f"\n  general rows: {n_total} QPs, {n_rows_active} with active constraint rows, {n_soft_active} with "
        f"positive slacks, {n_infeasible} infeasible (both agree); max |dw - ref| / (1 + |ref|) {worst:.1e}, max stationarity {worst_kkt:.1e}"
    )
    assert n_total >= min_total and n_rows_active >= min_rows and n_soft_active >= min_soft, (
        n_total,
        n_rows_active,
        n_soft_active,
    )
    assert not failures, f"{len(failures)} of {n_total} disagree:\n" + "\n".join(failures[:10])


# ---------------------------------------------------------------------------------------------
# qp.solver: the choice and its errors
def test_qp_solver_choice_and_errors():
    from nmpcgen.errors import ConfigError

    def solver_of(**kw):
        ocp = OcpConfig(N=kw.pop("N", 10), rate_bound=kw.pop("rate_bound", None))
        return qp_solver_of(Config(robust=PLAIN_ROBUST, ocp=ocp, **kw))

    assert solver_of() == "riccati"  # auto, N = 10, no rows
    assert solver_of(N=QpConfig.DENSE_MAX_N) == "dense"  # short horizons: dense
    assert solver_of(N=QpConfig.DENSE_MAX_N + 1) == "riccati"
    assert solver_of(rate_bound=RATE) == "riccati"  # hard constraint rows: riccati as well
    assert solver_of(constraints=[{"kind": "tilt", "max_deg": 30.0}]) == "riccati"
    assert solver_of(N=QpConfig.DENSE_MAX_N, rate_bound=RATE) == "dense"
    assert solver_of(N=3, qp=QpConfig(solver="riccati")) == "riccati"  # explicit choices stand
    assert solver_of(N=80, qp=QpConfig(solver="dense")) == "dense"
    with pytest.raises(ConfigError, match=r"qp\.solver.*'sparse'"):
        QpConfig(solver="sparse")
    soft = [{"kind": "sphere", "centre": [1, 1, 0], "radius": 0.5, "soft": True, "l1": 10.0, "l2": 1.0}]
    with pytest.raises(ConfigError, match=r"qp\.solver: 'riccati' has no slack variables.*sphere"):
        Config(robust=PLAIN_ROBUST, qp=QpConfig(solver="riccati"), constraints=soft)
    assert solver_of(constraints=soft) == "dense"  # auto serves them on the dense solver
    with pytest.raises(ConfigError, match=r"qp\.solver"):
        nmpcgen.config.from_dict({"name": "x", "qp": {"solver": "riccati"}, "constraints": soft})
    # hard rows: dense when asked for
    tilt = [{"kind": "tilt", "max_deg": 30.0}]
    assert solver_of(qp=QpConfig(solver="dense"), constraints=tilt) == "dense"
    assert solver_of(N=80, constraints=tilt) == "riccati"
    assert solver_of(N=80, constraints=tilt + soft) == "dense"  # any soft row: dense


# ---------------------------------------------------------------------------------------------
# The Riccati factorisation over the structural nonzeros of A and B
def test_riccati_products_follow_the_stage_function_pattern(tmp_path):
    """The quadrotor's A has 88 structural nonzeros of 169 (identity in position, no velocity in
    attitude): the generated factorisation multiplies over exactly those, read from the CasADi
    stage function; every entry outside them is an exact zero of the stage function's C, at random
    points."""
    import casadi as ca

    from nmpcgen.codegen import jacobian_pattern
    from nmpcgen.layout import SlotLayout
    from nmpcgen.ocp import stage_functions

    cfg = Config(name="pat", ocp=OcpConfig(N=12))
    sf = stage_functions(cfg, SlotLayout.none(), "pat")
    pat = jacobian_pattern(sf.lin, stage_loop=False)
    assert pat["a_nnz"] == 88 and pat["b_nnz"] == 52
    assert jacobian_pattern(sf.lin, stage_loop=True)["a_cols"] is None  # the order-2 stage loop: generic
    art = nmpcgen.generate(cfg, out_dir=tmp_path / "pat")
    src = " ".join((art / "pat_qp.c").read_text().split())
    assert "nonzeros of A (88 of 169) and B (52 of 52)" in src and "#define mm_a_lower mm_a" not in src
    # the passes' A x and A^T pi run over the same nonzeros, a loop per run of consecutive rows: attitude
    # moves position, attitude and velocity (rows 0-9), the rates every state, velocity only p and v;
    # A^T pi as the dot products of A's columns (no transposed copy of A)
    assert pat["a_spans"][3] == [(0, 10)] and pat["a_spans"][10] == [(0, 13)]
    assert pat["a_spans"][7] == [(0, 1), (7, 8)]
    assert "for (i = 0; i < 10; ++i) xa[i] += Ak[39 + i] * xk[3];" in src
    assert "xa[7] += Ak[98] * xk[7];" in src
    assert "double acc_ = pk[7]; acc_ += Ak[91] * pi[0]; acc_ += Ak[98] * pi[7]; pk[7] = acc_;" in src
    assert "double acc_ = pk[10]; for (i = 0; i < 13; ++i) acc_ += Ak[130 + i] * pi[i]; pk[10] = acc_;" in src
    assert "qp->At" not in src and re.search(r"\bAt\[", src) is None
    rng = np.random.default_rng(3)
    mask = np.zeros((13, 13), bool)
    for j, rows in enumerate(pat["a_cols"]):
        mask[rows, j] = True
    for _ in range(5):
        x = rng.standard_normal(13)
        x[3:7] /= np.linalg.norm(x[3:7])
        A = np.array(ca.DM(sf.lin(x, rng.uniform(0, 1, 4), 0)[1]))
        assert np.all(A[~mask] == 0.0) and np.count_nonzero(A[mask]) > 60


# ---------------------------------------------------------------------------------------------
# qp.presolve: prepare solves for the predicted state
def test_presolve_choice():
    assert not QpConfig().presolve_for(QpConfig.PRESOLVE_MIN_N - 1, "riccati")  # auto: short horizons off
    assert QpConfig().presolve_for(QpConfig.PRESOLVE_MIN_N, "riccati")
    assert not QpConfig(presolve="on").presolve_for(80, "dense")  # the dense solver has none
    assert QpConfig(presolve="on").presolve_for(10, "riccati")
    assert not QpConfig(presolve="off").presolve_for(80, "riccati")


def test_presolve_moves_the_working_set_changes_to_prepare(gen_dir):
    """With presolve on, a measurement equal to the prediction (x0 = node 0 of the prepared iterate)
    after a working-set change needs no active-set iteration in feedback; the step equals the one
    without presolve (the same QP, solved exactly by both)."""
    rng = np.random.default_rng(11)
    sol = {}
    for pre in ("on", "off"):
        cfg = Config(robust=PLAIN_ROBUST, name=f"qpp{pre}", ocp=OcpConfig(N=12), qp=QpConfig(presolve=pre))
        sol[pre] = nmpcgen.load(nmpcgen.build(cfg, out_dir=gen_dir / cfg.name))
    fb_iters = {"on": 0, "off": 0}
    for n in range(30):
        x0 = random_state(rng, cfg)
        yref = random_reference(rng, cfg, x0)
        X, U = random_iterate(rng, cfg, x0, 0.5)
        steps = {}
        for pre, s in sol.items():
            if n == 0:
                s.reset(x0)
            s.set_iterate(X, U)
            s.set_reference(yref)
            s.prepare()
            s.feedback(x0)  # a first QP: its working-set changes switch the presolve on
            s.set_reference(shift_reference(yref))
            s.prepare()
            X1, U1 = s.iterate()
            s.feedback(X1[0])  # the measurement is the prediction
            fb_iters[pre] += s.info()["qp_iterations"]
            steps[pre] = s.iterate()[1]
        assert np.abs(steps["on"] - steps["off"]).max() < 1e-8, n
    assert fb_iters["on"] == 0 and fb_iters["off"] > 0, fb_iters


def test_bench_flight_figures_tell_an_alternating_command_from_a_smooth_one():
    """`nmpcgen bench qp`'s constraint section: the command alternation of a recorded flight (mean
    change a step over the mean change across two steps) is about 0.5 for a smooth command and above 1
    for one that alternates between two plans at every step; tilt and speed come from the states."""
    from nmpcgen.bench.qp import Problems, _flight_figures

    P = 200
    t = np.arange(P) * 0.02
    x0 = np.zeros((P, 13))
    x0[:, 3] = 1.0
    tilt = np.radians(20.0)
    x0[:, 3], x0[:, 4] = np.cos(tilt / 2), np.sin(tilt / 2)
    x0[:, 7] = 3.0 * np.sin(t)
    smooth = np.stack([0.5 + 0.1 * np.sin(t)] * 4, axis=1)
    chatter = smooth + 0.05 * (-1.0) ** np.arange(P)[:, None]

    def figures(u):
        z = np.zeros((P, 2, 13))
        return _flight_figures(Problems(z, np.zeros((P, 1, 4)), np.zeros((P, 2, 17)), x0, commands=u))

    f = figures(smooth)
    assert 0.4 < f["alternation"] < 0.6
    assert abs(f["max_tilt_deg"] - 20.0) < 1e-9 and abs(f["max_speed"] - 3.0) < 1e-3
    assert figures(chatter)["alternation"] > 5.0


def test_bench_before_tree_builds_the_unconstrained_solver_and_flags_a_regression(tmp_path, capsys):
    """`nmpcgen bench qp --constraints-only --before TREE`: a folder that is not a source tree is refused
    naming it; a source tree (this one) builds the unconstrained dense solver in a fresh process; the
    report's regression row says met at 1.02x and MISSED at 1.2x the step before."""
    from pathlib import Path

    from nmpcgen.bench.qp import UNCONSTRAINED_REGRESSION_TARGET, _build_unconstrained_in_tree, constraints_table
    from nmpcgen.cli import main

    assert main(["bench", "qp", "--constraints-only", "--before", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path) in err and "not an nmpcgen source tree" in err
    assert main(["bench", "qp", "--before", str(tmp_path)]) == 2
    assert "--before applies to bench qp --constraints-only" in capsys.readouterr().err
    assert main(["bench", "scaling", "--before", str(tmp_path)]) == 2
    assert "bench scaling: --before applies to bench qp only" in capsys.readouterr().err
    assert main(["bench", "robust", "--rows-only"]) == 2
    assert "bench robust: --rows-only applies to bench qp only" in capsys.readouterr().err

    # the tree's own code builds it, not the nmpcgen of the working directory (this repository, from
    # which the tests run): a copy of this tree whose dense QP template carries a marker
    import shutil

    root = Path(__file__).resolve().parents[1]
    tree = tmp_path / "tree"
    for part in ("nmpcgen", "templates"):
        shutil.copytree(root / part, tree / part, ignore=shutil.ignore_patterns("__pycache__"))
    qp_tpl = tree / "templates" / "qp.c.j2"
    qp_tpl.write_text("/* built-by-the-older-tree */\n" + qp_tpl.read_text())
    art = _build_unconstrained_in_tree(tree, "tree5", 5, tmp_path / "tree5")
    from nmpcgen.artefact import read_manifest

    assert read_manifest(art)["name"] == "tree5" and "#define TREE5_QP_NG 0" in (art / "tree5_qp.h").read_text()
    assert (art / "tree5_qp.c").read_text().startswith("/* built-by-the-older-tree */")

    prof = {"step_us": 100.0, "prepare_us": 90.0, "feedback_us": 10.0}

    def rec(now):
        return {
            "N": 10,
            "rows": 40,
            "slacks": 20,
            "unconstrained": {**prof, "step_us": now},
            "constrained": prof,
            "ratio": 1.5,
            "target": 2.0,
            "met": True,
            "before": {
                "tree": "before-x",
                "profile": prof,
                "ratio": now / 100.0,
                "target": UNCONSTRAINED_REGRESSION_TARGET,
                "met": now / 100.0 <= UNCONSTRAINED_REGRESSION_TARGET,
            },
        }

    rows = [ln for ln in constraints_table([rec(102.0), rec(120.0)]) if ln.startswith("| 10 | 100.0 µs")]
    assert len(rows) == 2 and rows[0].endswith("1.02x | <= 1.1x met |") and rows[1].endswith("1.20x | <= 1.1x MISSED |")


# ---------------------------------------------------------------------------------------------
# Column lanes: several working-set changes' Riccati solves in one sweep (N >= codegen.COLUMN_LANES_MIN_N)
LANES_HARNESS = r"""
/* Flies a few SQP steps toward a waypoint 2 m away (bounds and rows active), prepares the QP with
 * the solver's working set, then solves the columns of candidate working-set changes one at a
 * time (column, nothing kept, no hints) and in sweeps of two and four lanes (column_sweep with one and
 * with two or three more changes) and counts the entries that differ.
 * Prints "pairs <n> quads <n> differ <n> adds <n> releases <n> rows <n> stages <n> last <n>" (last: changes at
 * the last stage, N for a terminal row). */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "@P@_nmpc.c"
#undef NX
#undef NU
#undef N
#undef NG
#undef NV
#undef NW
#include "@P@_qp.c"

#define NYR @PU@_NY
#define MAXC 64
#define SLOTS ((int)(sizeof(((@P@_qp_t *)0)->pc_c) / sizeof(int)))

static double W1[MAXC][NW], G1[MAXC][NV];

static void forget(@P@_qp_t *qp) /* nothing kept, no hints */
{
    int j;
    for (j = 0; j < SLOTS; ++j)
        qp->pc_c[j] = -1;
    qp->n_hint = 0;
}

/* entries of the sweep's lanes (its own into wa, ga; the others in their kept slots) that differ from
 * the single columns of changes ids[0 .. 1 + m) */
static int sweep_differs(@P@_qp_t *qp, const int *kind, const int *con, const int *ids, int m)
{
    static double wa[NW], ga[NV];
    int hk[SLOTS], hc[SLOTS], l, j, k, d = 0;
    for (l = 0; l < m; ++l) {
        hk[l] = kind[ids[l + 1]];
        hc[l] = con[ids[l + 1]];
    }
    forget(qp);
    column_sweep(qp, kind[ids[0]], con[ids[0]], wa, ga, m, hk, hc, 0);
    for (k = 0; k < NW; ++k) /* == : an exact zero may come out as -0.0 in a lane above its stage */
        d += wa[k] != W1[ids[0]][k];
    for (k = 0; k < NV; ++k)
        d += ga[k] != G1[ids[0]][k];
    for (l = 0; l < m; ++l) {
        for (j = 0; j < SLOTS && !(qp->pc_c[j] == hc[l] && qp->pc_kind[j] == hk[l]); ++j)
            ;
        if (j == SLOTS)
            return 1000000; /* not kept */
        for (k = 0; k < NW; ++k)
            d += qp->pcw[j * NW + k] != W1[ids[l + 1]][k];
        for (k = 0; k < NV; ++k)
            d += qp->pcg[j * NV + k] != G1[ids[l + 1]][k];
    }
    return d;
}

int main(int argc, char **argv)
{
    static double yref[(N + 1) * NYR], x0[NX], u0[NU];
    static double w1[NW], g1[NV], w2[NW], g2[NV];
    int kind[MAXC], con[MAXC], nc = 0, i, j, t, k, pairs = 0, quads = 0, differ = 0, adds = 0, releases = 0, rows = 0;
    const int maxc = argc > 1 && atoi(argv[1]) > 8 && atoi(argv[1]) <= MAXC ? atoi(argv[1]) : MAXC;
    int seen[N + 1], stages = 0, last = 0;
    @P@_nmpc_t *s;
    @P@_qp_t *qp;
    if (@P@_nmpc_create(&s) != @PU@_OK)
        return 2;
    memset(x0, 0, sizeof(x0));
    x0[2] = 1.0;
    x0[3] = 1.0;
    for (k = 0; k <= N; ++k) {
        double *y = yref + k * NYR;
        y[0] = 2.0;
        y[2] = 1.0;
        y[3] = 1.0;
    }
    @P@_nmpc_reset(s, x0);
    @P@_nmpc_set_reference(s, yref);
    for (t = 0; t < 6; ++t)
        if (@P@_nmpc_prepare(s) != @PU@_OK || @P@_nmpc_feedback(s, x0, u0) != @PU@_OK)
            return 3;
    qp = &s->qp;
    { /* the base: the solver's working set and more fixed inputs (every third input at a bound) */
        static int ids[2 * (NV + NG) + NV];
        int n = s->n_ws;
        memcpy(ids, s->ws, sizeof(int) * n);
        for (i = 0; i < NV; i += 3)
            ids[n++] = 2 * i + (i / 3 & 1);
        if (@P@_qp_prepare(qp, ids, n) != @PU@_QPST_OK)
            return 4;
    }
    for (i = 0; i < NV && nc < maxc; i += 7) { /* input bounds: releases of the base's, additions of others */
        const int c = qp->fix[i] >= 0 ? qp->fix[i] : 2 * i + (i & 1);
        kind[nc] = qp->fix[i] >= 0;
        con[nc++] = c;
    }
    for (i = 0; i < NV && nc < maxc - 8; ++i)
        if (qp->fix[i] >= 0 && i % 7 != 0) {
            kind[nc] = 1;
            con[nc++] = qp->fix[i];
        }
    for (i = 0; i < 2 * NG && nc < maxc - 2; i += 5) { /* general rows, both sides */
        kind[nc] = 0;
        con[nc++] = 2 * NV + i;
    }
    for (i = 2 * NG - 2; i >= 0 && i < 2 * NG; ++i) /* and the last two (the terminal stage's, if it has rows) */
        if (i % 5 != 0) {
            kind[nc] = 0;
            con[nc++] = 2 * NV + i;
        }
    memset(seen, 0, sizeof(seen));
    for (i = 0; i < nc; ++i) {
        const int st = kind[i] == 1 || con[i] < 2 * NV ? (con[i] >> 1) / NU : qp->gstage[(con[i] - 2 * NV) >> 1];
        adds += kind[i] == 0 && con[i] < 2 * NV;
        releases += kind[i] == 1;
        rows += con[i] >= 2 * NV;
        stages += !seen[st];
        seen[st] = 1;
        last += st == N;
        forget(qp);
        column(qp, kind[i], con[i], W1[i], G1[i]);
    }
    for (i = 0; i < nc; ++i)
        for (j = 0; j < nc; ++j) {
            int ids[4];
            if (i == j)
                continue;
            ids[0] = i;
            ids[1] = j;
            differ += sweep_differs(qp, kind, con, ids, 1);
            ++pairs;
            if (SLOTS >= 3) { /* four lanes: two and three more changes */
                ids[2] = (j + 5) % nc;
                ids[3] = (j + 11) % nc;
                if (ids[2] != i && ids[2] != j && ids[3] != i && ids[3] != j && ids[3] != ids[2]) {
                    differ += sweep_differs(qp, kind, con, ids, 2) + sweep_differs(qp, kind, con, ids, 3);
                    quads += 2;
                }
            }
        }
    /* the kept columns answer later calls for them; the hints are used once */
    forget(qp);
    qp->hint_kind[0] = kind[1];
    qp->hint_c[0] = con[1];
    qp->n_hint = 1;
    column(qp, kind[0], con[0], w1, g1);
    for (j = 0; j < SLOTS && qp->pc_c[j] != con[1]; ++j)
        ;
    if (j == SLOTS || qp->n_hint != 0)
        return 5;
    memset(w1, 0, sizeof(w1));
    column(qp, kind[1], con[1], w1, g1);
    column(qp, kind[1], con[1], w2, g2); /* kept, not hinted: the same */
    differ += memcmp(w1, w2, sizeof(w1)) != 0 || memcmp(w1, W1[1], sizeof(w1)) != 0;
    @P@_qp_prepare(qp, s->ws, 0); /* a new base (no guessed rows to solve): the kept columns are gone */
    for (j = 0; j < SLOTS; ++j)
        if (qp->pc_c[j] >= 0)
            return 6;
    printf("pairs %d quads %d differ %d adds %d releases %d rows %d stages %d last %d\n", pairs, quads, differ, adds,
           releases, rows, stages, last);
    @P@_nmpc_free(s);
    return 0;
}
"""


def test_column_lanes_are_the_single_columns(gen_dir, tmp_path):
    """The two- and four-lane passes (column_sweep with one, two and three more changes) give each
    working-set change's column as the one-at-a-time solve does, entry by entry: additions of input
    bounds and of general rows, releases of the base's fixed inputs, at different stages (a lane below
    another's stage starts from zeros), and a four-lane sweep with a lane left empty; the kept columns
    answer the next calls for them and a new base drops them.  Built (-O2) for this machine and for
    the board (aarch64, NEON, under qemu); the module's -O3 build is the flight test's below."""
    from nmpcgen.codegen import COLUMN_LANES, COLUMN_LANES_MIN_N

    cfg = Config(
        robust=PLAIN_ROBUST,
        name="qpcol2",
        ocp=OcpConfig(N=COLUMN_LANES_MIN_N, rate_bound=RATE),
        qp=QpConfig(solver="riccati"),
        constraints=[{"kind": "tilt", "max_deg": 20.0}, {"kind": "speed", "max": 1.5}],
    )
    art = nmpcgen.generate(cfg, out_dir=gen_dir / cfg.name)
    text = (art / "qpcol2_qp.c").read_text()
    assert "column_sweep(" in text and "forward2(" in text and f"forward{COLUMN_LANES}(" in text
    src = tmp_path / "lanes.c"
    src.write_text(LANES_HARNESS.replace("@PU@", cfg.name.upper()).replace("@P@", cfg.name))
    builds = {  # this machine's vectors, and the board's (NEON) under qemu
        "native": (["gcc", "-O2", "-march=native"], [], 64),
        "aarch64": (["aarch64-linux-gnu-gcc", "-O2"], ["qemu-aarch64", "-L", "/usr/aarch64-linux-gnu"], 40),
    }
    for what, (cc, run, n_changes) in builds.items():
        if shutil.which(cc[0]) is None or (run and shutil.which(run[0]) is None):
            pytest.fail(f"{cc[0]} / {run[:1]} not found on PATH: run `make setup` (gcc-aarch64-linux-gnu, qemu-user)")
        exe, lin = tmp_path / f"lanes_{what}", tmp_path / f"casadi_{what}.o"
        # the stage functions unoptimised (their compile's time; their numbers feed both sides alike)
        r = subprocess.run(
            [cc[0], "-std=c99", "-O0", "-c", str(art / "qpcol2_casadi.c"), "-o", str(lin)],
            capture_output=True,
            text=True,
        )
        assert r.returncode == 0, (what, r.stderr)
        cmd = [*cc, "-std=c99", f"-I{art}", str(src), str(lin), "-lm", "-o", str(exe)]
        r = subprocess.run(cmd, capture_output=True, text=True)
        assert r.returncode == 0, (what, r.stderr)
        r = subprocess.run([*run, str(exe), str(n_changes)], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, (what, r.returncode, r.stdout, r.stderr)
        words = r.stdout.split()
        got = {words[i]: int(words[i + 1]) for i in range(0, len(words), 2)}
        assert got["differ"] == 0, (what, got)
        assert got["pairs"] > 1000 and got["quads"] > 1000, (what, got)
        assert got["adds"] > 0 and got["releases"] > 3 and got["rows"] > 3, (what, got)
        assert got["stages"] > 8 and got["last"] > 0, (what, got)


def test_column_lanes_fly_as_one_column_at_a_time(gen_dir, monkeypatch):
    """A 2 m waypoint step at N = 20 with a tilt limit and a speed limit, 80 closed-loop steps (50 Hz): the
    solver that solves columns in sweeps of several lanes gives the commands and iterates of the one
    built without them, bit for bit, through dozens of working-set changes."""
    from nmpcgen import codegen
    from nmpcgen.lab.sim import rk4_step

    cons = [{"kind": "tilt", "max_deg": 15.0}, {"kind": "speed", "max": 1.0}]
    cfg = Config(name="qpfly2", ocp=OcpConfig(N=codegen.COLUMN_LANES_MIN_N), constraints=cons)
    assert qp_solver_of(cfg) == "riccati"
    pairs = nmpcgen.load(nmpcgen.build(cfg, out_dir=gen_dir / cfg.name))
    monkeypatch.setattr(codegen, "COLUMN_LANES_MIN_N", 1000)
    single = nmpcgen.load(nmpcgen.build(cfg.replace(name="qpfly1"), out_dir=gen_dir / "qpfly1"))
    assert "column_sweep(" in (pairs.dir / "qpfly2_qp.c").read_text()
    assert "column_sweep(" not in (single.dir / "qpfly1_qp.c").read_text()
    x = np.zeros(NX)
    x[2] = x[3] = 1.0
    yref = np.zeros((cfg.ocp.N + 1, NX + NU))
    yref[:, 0], yref[:, 2], yref[:, 3] = 2.0, 1.0, 1.0
    yref[:, NX:] = cfg.airframe.hover_thrust
    for s in (pairs, single):
        s.reset(x)
    iterations = 0
    for _ in range(80):
        u = [s.step(x, yref) for s in (pairs, single)]
        assert u[0].tobytes() == u[1].tobytes()
        a, b = pairs.iterate(), single.iterate()
        assert all(p.tobytes() == q.tobytes() for p, q in zip(a, b))
        iterations += pairs.info()["qp_iterations"]
        x = rk4_step(x, u[0], 0.02, cfg.airframe)
    assert iterations > 50 and x[0] > 0.3, (iterations, x[0:3])
