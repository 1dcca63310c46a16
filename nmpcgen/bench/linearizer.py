"""Micro-benchmark of the chain linearizer: the implementation it replaced (a copy, classes ``_Old*``) against
:func:`nmpcgen.residual.make_linearizer`, side by side in one process (``python -m nmpcgen.bench.linearizer
[--quick]`` writes benchmarks/results/linearizer.md).  The columns and the ratios: benchmarks/README.md.
"""

import argparse
import contextlib
import functools
import itertools
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Final, Tuple

import numpy as np
import torch
from torch import Tensor, nn

from .. import nets
from ..layout import SlotLayout
from ..residual import (
    _AFFINE_KINDS,
    _TAYLOR_ACTIVATIONS,
    Linearizer,
    _Op,
    _affine,
    _chain,
    _compose,
    checked_call,
    make_linearizer,
    model_device,
    model_dtype,
)

SIZES = ((2, 16), (3, 32), (5, 128), (12, 128), (20, 512))
RESULTS = Path("benchmarks") / "results" / "linearizer.md"
#: Time per variant and repetition (s): short, so that the variants alternate often.
TARGET_S = 0.001


# ----------------------------------------------------------------------------------------------------------------
# the old implementation: nmpcgen/residual.py at commit a79f9ea, but for the class names and the activations'
# functions (f, f', f''), which are nmpcgen.residual's (the same functions)


class _OldTaylorAffine(nn.Module):
    """h = W a + b; the derivatives pass through W alone.  The weight is stored transposed for addmm/matmul."""

    def __init__(self, weight: Tensor, bias: Tensor):
        super().__init__()
        self.register_buffer("weight_t", weight.t().contiguous())
        self.register_buffer("bias", bias)

    def first(self, a: Tensor, T: Tensor) -> Tuple[Tensor, Tensor]:
        return torch.addmm(self.bias, a, self.weight_t), torch.matmul(T, self.weight_t)

    def second(self, a: Tensor, T: Tensor, S: Tensor, pj: Tensor, pl: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        return (
            torch.addmm(self.bias, a, self.weight_t),
            torch.matmul(T, self.weight_t),
            torch.matmul(S, self.weight_t),
        )


class _OldTaylorActivation(nn.Module):
    """Elementwise s = f(h): T' = f'(h) T and S'_(jl) = f'(h) S_(jl) + f''(h) T_j T_l, the old updates (new
    tensors per op) around the activation ``act`` of :mod:`nmpcgen.residual`, whose ``value``, ``scale`` and
    ``curvature`` (f, g f', f'') are the same functions the old classes had."""

    def __init__(self, act: nn.Module):
        super().__init__()
        self.act = act

    def first(self, a: Tensor, T: Tensor) -> Tuple[Tensor, Tensor]:
        s = self.act.value(a)
        return s, self.act.scale(T, a, s)

    def second(self, a: Tensor, T: Tensor, S: Tensor, pj: Tensor, pl: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        s = self.act.value(a)
        TT = T.index_select(0, pj) * T.index_select(0, pl)
        return s, self.act.scale(T, a, s), torch.addcmul(self.act.scale(S, a, s), self.act.curvature(a, s), TT)


class _OldTaylorTanh(_OldTaylorActivation):
    def second(self, a: Tensor, T: Tensor, S: Tensor, pj: Tensor, pl: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        # f'' = -2 s f', so f' S + f'' TT = f' (S - 2 s TT): fewer kernels than the generic form
        s = torch.tanh(a)
        TT = T.index_select(0, pj) * T.index_select(0, pl)
        return s, self.act.scale(T, a, s), self.act.scale(torch.addcmul(S, s, TT, value=-2.0), a, s)


class _OldTaylorSigmoid(_OldTaylorActivation):
    def second(self, a: Tensor, T: Tensor, S: Tensor, pj: Tensor, pl: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        # f'' = (1 - 2 s) f', so f' S + f'' TT = f' (S + (1 - 2 s) TT)
        s = torch.sigmoid(a)
        TT = T.index_select(0, pj) * T.index_select(0, pl)
        return s, self.act.scale(T, a, s), self.act.scale(torch.addcmul(S, 1.0 - 2.0 * s, TT), a, s)


class _OldTaylorReLU(_OldTaylorActivation):
    def second(self, a: Tensor, T: Tensor, S: Tensor, pj: Tensor, pl: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        s = self.act.value(a)  # no curvature term
        return s, self.act.scale(T, a, s), self.act.scale(S, a, s)


#: the old update of each activation (tanh, sigmoid and ReLU had their own second-order forms)
_OLD_UPDATES = {"tanh": _OldTaylorTanh, "sigmoid": _OldTaylorSigmoid, "relu": _OldTaylorReLU}


def _old_taylor_modules(ops: list[_Op], dtype: torch.dtype, device: torch.device) -> list[nn.Module]:
    """Taylor-propagation modules for ``ops``; each run of consecutive affine ops (the normalisation next to
    the first and last Linear) is merged into one, in float64, before casting to ``dtype``."""
    modules: list[nn.Module] = []
    for affine, group in itertools.groupby(ops, key=lambda op: op.kind in _AFFINE_KINDS):
        if affine:
            W, b = functools.reduce(_compose, map(_affine, group))
            modules.append(_OldTaylorAffine(W.to(device, dtype), b.to(device, dtype)))
        else:
            modules += [
                _OLD_UPDATES.get(op.kind, _OldTaylorActivation)(_TAYLOR_ACTIVATIONS[op.kind](**op.params))
                for op in group
            ]
    return modules


def _old_pairs(n_in: int) -> tuple[list[int], list[int], list[int]]:
    """The pairs (j, l), j <= l, as index lists pj, pl, and for every m = j + n_in * l the pair's index."""
    pairs = [(j, l) for j in range(n_in) for l in range(j, n_in)]
    index = {p: k for k, p in enumerate(pairs)}
    full = [index[(min(j, l), max(j, l))] for l in range(n_in) for j in range(n_in)]  # m = j + n_in * l
    return [p[0] for p in pairs], [p[1] for p in pairs], full


class _OldChainLinearizer(nn.Module):
    """Slots of a feed-forward chain by forward-mode Taylor propagation (see the module docstring)."""

    n_in: Final[int]
    n_out: Final[int]
    order: Final[int]
    nslot: Final[int]
    method: Final[str]

    def __init__(self, modules: list[nn.Module], layout: SlotLayout, dtype: torch.dtype, device: torch.device):
        super().__init__()
        self.n_in, self.n_out, self.order, self.nslot = layout.n_in, layout.n_out, layout.order, layout.nslot
        self.method = "chain"
        self.ops = nn.ModuleList(modules)
        pj, pl, full = _old_pairs(layout.n_in)
        eye = torch.eye(layout.n_in, dtype=dtype, device=device)
        self.register_buffer("t0", eye.unsqueeze(1))  # (n_in, 1, n_in)
        self.register_buffer("s0", torch.zeros(len(pj), 1, layout.n_in, dtype=dtype, device=device))
        self.register_buffer("pj", torch.tensor(pj, dtype=torch.long, device=device))
        self.register_buffer("pl", torch.tensor(pl, dtype=torch.long, device=device))
        self.register_buffer("h_index", torch.tensor(full, dtype=torch.long, device=device))

    def forward(self, z: Tensor) -> Tensor:
        zd = z.to(device=self.t0.device, dtype=torch.float64)
        a = zd.to(self.t0.dtype)
        N = a.shape[0]
        T = self.t0
        if self.order == 1:
            for op in self.ops:
                a, T = op.first(a, T)
            J = T.expand(self.n_in, N, self.n_out).transpose(0, 1).reshape(N, self.n_in * self.n_out)
            slots = torch.cat([a, J], 1)
        else:
            S = self.s0
            for op in self.ops:
                a, T, S = op.second(a, T, S, self.pj, self.pl)
            J = T.expand(self.n_in, N, self.n_out).transpose(0, 1).reshape(N, self.n_in * self.n_out)
            H = S.expand(S.shape[0], N, self.n_out).index_select(0, self.h_index)  # (n_in^2, N, n_out)
            slots = torch.cat([a, J, H.permute(1, 2, 0).reshape(N, self.n_out * self.n_in * self.n_in)], 1)
        return torch.cat([zd, slots.to(torch.float64)], 1).to(z.device)


def old_linearizer(model: nn.Module, order: int, n_in: int, n_out: int) -> torch.jit.ScriptModule:
    """The old ``make_linearizer(model, order, n_in, n_out, method="chain")`` (without its checks)."""
    dtype, device = model_dtype(model), model_device(model)
    modules = _old_taylor_modules(_chain(model), dtype, device)
    return torch.jit.script(_OldChainLinearizer(modules, SlotLayout(n_in, n_out, order), dtype, device))


class _OldLinearizer:
    """The old ``Linearizer.__call__`` (its checks are nmpcgen.residual's, the same code): the module in grad mode, new torch views of
    the arrays every call."""

    def __init__(self, module, layout: SlotLayout):
        self.module, self.layout, self.nslot = module, layout, layout.nslot

    def __call__(self, z: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        z = checked_call(z, out, self.layout.n_in, self.nslot)
        with torch.enable_grad():
            slots = self.module(torch.from_numpy(np.ascontiguousarray(z)))
        if out is None:
            return slots.numpy()
        torch.from_numpy(out).copy_(slots)
        return out


# ----------------------------------------------------------------------------------------------------------------
# timing


def _clock(kind: str):
    return time.thread_time_ns if kind == "cpu" else time.perf_counter_ns


def interleaved(variants: dict, reps: int, target_s: float, clock) -> tuple[dict, dict]:
    """variants: name -> (callable, context factory).  Each repetition runs every variant ``inner`` times in
    turn (alternating the order); returns (median us per call, median ratio first variant / each)."""
    names = list(variants)
    for fn, ctx in variants.values():
        with ctx():
            for _ in range(5):
                fn()
    fn, ctx = variants[names[0]]
    with ctx():
        t0 = time.perf_counter()
        for _ in range(5):
            fn()
        per_call = (time.perf_counter() - t0) / 5
    inner = max(1, int(target_s / per_call))
    times = {k: [] for k in names}
    for r in range(reps):
        for k in names if r % 2 == 0 else names[::-1]:
            fn, ctx = variants[k]
            with ctx():
                t0 = clock()
                for _ in range(inner):
                    fn()
                times[k].append((clock() - t0) / inner / 1e3)
    med = {k: statistics.median(v) for k, v in times.items()}
    return med, times


def paired_ratio(times: dict, a: str, b: str) -> float:
    return statistics.median(x / y for x, y in zip(times[a], times[b]))


def mm_rate(clock, repeats: int = 15, inner: int = 20) -> float:
    """Best single-thread float32 torch.mm rate (flop/s) of (40 x 512) @ (512 x 512)."""
    gen = torch.Generator().manual_seed(0)
    A, B = torch.randn(40, 512, generator=gen), torch.randn(512, 512, generator=gen)
    best = float("inf")
    for _ in range(repeats):
        t0 = clock()
        for _ in range(inner):
            torch.mm(A, B)
        best = min(best, (clock() - t0) / inner)
    return 2.0 * 40 * 512 * 512 / (best * 1e-9)


def run(sizes, n_ins, n_out: int, N: int, reps: int, target_s: float, clock_kind: str, activation: str, order: int = 1):
    clock = _clock(clock_kind)
    rate = mm_rate(clock)
    rows = []
    for layers, width in sizes:
        for n_in in n_ins:
            model = nets.mlp(n_in, n_out, layers, width, activation, seed=0, output_scale=1e-3)
            params = sum(p.numel() for p in model.parameters())
            weights = sum(p.numel() for name, p in model.named_parameters() if name.endswith("weight"))
            old = old_linearizer(model, order, n_in, n_out)
            new = make_linearizer(model, order, n_in, n_out)
            z = torch.randn(N, n_in, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
            zn = z.numpy()
            buf_old, buf_new = np.empty((N, new.nslot)), np.empty((N, new.nslot))
            wrap_old, wrap_new = _OldLinearizer(old, SlotLayout(n_in, n_out, order)), Linearizer(new)
            with torch.inference_mode():
                diff = float((old(z) - new(z)).abs().max())
            variants = {
                "old grad": (lambda: old(z), torch.enable_grad),
                "new grad": (lambda: new(z), torch.enable_grad),
                "new inf": (lambda: new(z), torch.inference_mode),
                "old inf": (lambda: old(z), torch.inference_mode),
                "lin old": (lambda: wrap_old(zn, buf_old), contextlib.nullcontext),
                "lin new": (lambda: wrap_new(zn, buf_new), contextlib.nullcontext),
            }
            r = reps if width < 512 else max(5, reps // 3)
            med, times = interleaved(variants, r, target_s, clock)
            np.testing.assert_allclose(buf_old, buf_new, rtol=0, atol=1e-5)
            minimal = 2.0 * N * (1 + min(n_in, n_out)) * weights / rate * 1e6
            row = dict(
                model=f"{layers}x{width}",
                n_in=n_in,
                params=params,
                mode=new.mode,
                med=med,
                r_grad=paired_ratio(times, "old grad", "new grad"),
                r_inf=paired_ratio(times, "old grad", "new inf"),
                r_lin=paired_ratio(times, "lin old", "lin new"),
                vs_min=med["new inf"] / minimal if params >= 1_000_000 and order == 1 else None,
                diff=diff,
            )
            rows.append(row)
            print(format_row(row), flush=True)
    return rows, rate


HEADER = (
    "| model | n_in | mode | old grad µs | new grad µs | old/new | new inf µs | old grad/new inf | "
    "old inf µs | Linearizer old µs | new µs | old/new | new inf vs min | max abs(new-old) |\n"
    "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
)


def format_row(row) -> str:
    m = row["med"]
    vs_min = f"{row['vs_min']:.2f}x" if row["vs_min"] is not None else ""
    return (
        f"| {row['model']} | {row['n_in']} | {row['mode']} | {m['old grad']:.1f} | {m['new grad']:.1f} | "
        f"{row['r_grad']:.2f} | {m['new inf']:.1f} | **{row['r_inf']:.2f}** | {m['old inf']:.1f} | "
        f"{m['lin old']:.1f} | {m['lin new']:.1f} | **{row['r_lin']:.2f}** | {vs_min} | {row['diff']:.1e} |"
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-in", default="3,6", help="comma-separated input sizes (default 3,6)")
    ap.add_argument("--n-out", type=int, default=3)
    ap.add_argument("--N", type=int, default=10, help="nodes per call (default 10)")
    ap.add_argument("--sizes", default=",".join(f"{l}x{w}" for l, w in SIZES), help="layers x width list")
    ap.add_argument("--activation", default="tanh")
    ap.add_argument("--order", type=int, choices=(1, 2), default=1)
    ap.add_argument("--reps", type=int, default=151, help="repetitions per variant (a third at width 512)")
    ap.add_argument(
        "--clock",
        choices=("wall", "cpu"),
        default="cpu",
        help="cpu (default): this thread's CPU time, which leaves out the time other processes hold "
        "the core (a shared machine); wall: perf_counter",
    )
    ap.add_argument("--quick", action="store_true", help="21 repetitions, results not written")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    n_ins = [int(v) for v in args.n_in.split(",")]
    reps = 21 if args.quick else args.reps
    load0 = os.getloadavg()[0]
    t0 = time.time()
    print(HEADER)
    rows, rate = run(sizes, n_ins, args.n_out, args.N, reps, TARGET_S, args.clock, args.activation, args.order)
    load1 = os.getloadavg()[0]
    if args.quick:
        return rows
    cpu = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    text = [
        "# Chain linearizer: old against new (`python -m nmpcgen.bench.linearizer`)",
        "",
        f"Run of {time.strftime('%Y-%m-%d %H:%M:%S')}: {cpu}, torch {torch.__version__}, one thread, float32 "
        f"{args.activation} MLPs (untrained, output layer scaled by 1e-3), order {args.order}, "
        f"n_out = {args.n_out}, N = {args.N}, "
        f"{reps} repetitions ({max(5, reps // 3)} at width 512), clock: {args.clock}, "
        f"{time.time() - t0:.0f} s. Shared machine: 1-minute load average {load0:.2f} before, {load1:.2f} after; "
        f"float32 mm rate {rate / 1e9:.0f} Gflop/s (40 x 512 @ 512 x 512, best).",
        "",
        "Times are medians of one call in µs; ratios are old/new, paired per repetition (see the script's "
        "docstring). `mode`: the new module's chain mode (forward: derivatives stacked with the values, one "
        "matrix product per layer; reverse: values forward, the n_out cotangents backward).",
        "",
        HEADER,
        *[format_row(r) for r in rows],
        "",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(text))
    print(f"wrote {args.out}")
    return rows


if __name__ == "__main__":
    main()
