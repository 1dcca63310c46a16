"""Shared helpers of the tests: RTI to convergence at a fixed x0."""

import numpy as np


def rti_converge(solver, x0, yref, max_iter=300, tol=1e-12):
    """Iterate prepare/feedback at a fixed x0 and reference (no shift) until the iterate stops
    moving; returns (X, U, iterations)."""
    solver.set_reference(yref)
    X_old, U_old = solver.iterate()
    for it in range(1, max_iter + 1):
        solver.prepare()
        solver.feedback(x0)
        X, U = solver.iterate()
        step = max(np.abs(X - X_old).max(), np.abs(U - U_old).max())
        X_old, U_old = X, U
        if step < tol:
            return X, U, it
    raise AssertionError(f"RTI did not converge in {max_iter} iterations (last step {step:.2e})")
