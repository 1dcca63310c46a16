"""The network phase against the least arithmetic the slots need (the machine's single-core
float32 matrix-multiply rate, the per-layer profile of a network) and the solver's idle call cost.
"""

from __future__ import annotations

import time

import numpy as np

from .spec import MM_ROWS, MM_WIDTH, NetworkSpec

# ------------------------------------------------------------------------------------------------
# one core, one thread


def matmul_rate(rows: int = MM_ROWS, width: int = MM_WIDTH, repeats: int = 15, inner: int = 40) -> float:
    """Best single-thread float32 ``torch.mm`` rate in flop/s for (rows x width) @ (width x width)."""
    import torch

    gen = torch.Generator().manual_seed(0)
    a = torch.randn(rows, width, generator=gen)
    b = torch.randn(width, width, generator=gen)
    out = torch.empty(rows, width)
    for _ in range(inner):  # warm up
        torch.mm(a, b, out=out)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(inner):
            torch.mm(a, b, out=out)
        best = min(best, (time.perf_counter_ns() - t0) / inner)
    return 2.0 * rows * width * width / (best * 1e-9)


def idle_probe(solver, calls: int = 200, sleep_us: float = 50.0) -> dict:
    """Median network phase (``solver.update_slots()``) back to back and after a short sleep."""

    def median(gap: float) -> float:
        ts = []
        for _ in range(calls):
            if gap:
                time.sleep(gap)
            t0 = time.perf_counter_ns()
            solver.update_slots()
            ts.append((time.perf_counter_ns() - t0) * 1e-3)
        return float(np.median(ts[calls // 10 :]))

    return {"back_to_back_us": median(0.0), "after_sleep_us": median(sleep_us * 1e-6), "sleep_us": sleep_us}


def minimal_network_us(spec: NetworkSpec, N: int, rate: float) -> float:
    """The least time the first-order slots need: N (1 + min(n_in, n_out)) rows through every weight
    matrix, 2 flops per weight and row, at ``rate`` flop/s."""
    rows = N * (1 + min(spec.n_in, spec.n_out))
    return 2.0 * rows * spec.weights / rate * 1e6


def matmul_profile(spec: NetworkSpec, N: int, repeats: int = 7) -> dict:
    """A profile of the network phase: the best time of the first-order slots' arithmetic for
    ``spec`` as bare float32 matrix products and nothing else: values (N x in) and tangents
    (n_in N x in) through each weight as two products (``separate_us``), and stacked into one
    product per weight (``fused_us``: (N (1 + n_in)) x in), as the chain linearizer does.  Distinct weight matrices, as in the network,
    so weights that do not fit the caches are streamed like in the real call."""
    import torch

    gen = torch.Generator().manual_seed(1)
    mats = [
        (
            torch.randn(N, i, generator=gen),
            torch.randn(spec.n_in * N, i, generator=gen),
            torch.randn((1 + spec.n_in) * N, i, generator=gen),
            torch.randn(i, o, generator=gen),
        )
        for i, o in spec.weight_shapes()
    ]

    def best(fn) -> float:
        b = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter_ns()
            fn()
            b = min(b, time.perf_counter_ns() - t0)
        return b * 1e-3

    def separate():
        for a, T, _, W in mats:
            torch.mm(a, W)
            torch.mm(T, W)

    def fused():
        for _, _, X, W in mats:
            torch.mm(X, W)

    return {"separate_us": best(separate), "fused_us": best(fused)}
