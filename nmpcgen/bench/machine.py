"""The machine under a benchmark: one core, one thread, and what the report says about it."""

from __future__ import annotations

import ctypes
import os
import platform
import sys
import time
from pathlib import Path

#: Environment variables that cap the thread pools of OpenMP, OpenBLAS, MKL and friends.
THREAD_ENV = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "BLIS_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)


def single_thread_env() -> None:
    """Cap the thread pools of libraries loaded from now on and of child processes."""
    for var in THREAD_ENV:
        os.environ[var] = "1"


def limit_blas_threads(n: int = 1) -> list[str]:
    """Cap every OpenBLAS already loaded in this process (numpy's and scipy's bundled copies) to
    ``n`` threads, and set the environment for libraries loaded later and for child processes.
    Returns the libraries that were capped.  Linux only (reads /proc/self/maps); elsewhere it
    only sets the environment."""
    for var in THREAD_ENV:
        os.environ[var] = str(n)
    done = []
    try:
        with open("/proc/self/maps") as fh:
            paths = {ln.split()[-1] for ln in fh if "openblas" in ln.lower() and ".so" in ln}
    except OSError:
        return done
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for sym in (
            "scipy_openblas_set_num_threads64_",
            "scipy_openblas_set_num_threads",
            "openblas_set_num_threads64_",
            "openblas_set_num_threads",
        ):
            fn = getattr(lib, sym, None)
            if fn is not None:
                fn(ctypes.c_int(n))
                done.append(path)
                break
    return done


def pin_single_core() -> dict:
    """One thread everywhere (the environment, every loaded OpenBLAS, torch if loaded) and this
    thread (and the processes it starts) on one CPU: the idlest one allowed (:func:`idlest_cpu`).
    Returns {"cpu", "torch_threads", "previous"}; :func:`unpin` undoes it."""
    single_thread_env()
    limit_blas_threads(1)
    torch = sys.modules.get("torch")
    previous = {"threads": torch.get_num_threads() if torch else None, "cpus": None}
    if torch:
        torch.set_num_threads(1)
    cpu = None
    if hasattr(os, "sched_setaffinity"):
        cpus = sorted(os.sched_getaffinity(0))
        previous["cpus"] = set(cpus)
        cpu = idlest_cpu(cpus)
        os.sched_setaffinity(0, {cpu})
    return {"cpu": cpu, "torch_threads": torch.get_num_threads() if torch else None, "previous": previous}


def idlest_cpu(cpus, window_s: float = 0.3) -> int:
    """The CPU of ``cpus`` with the least busy time over ``window_s`` (from /proc/stat; on a shared
    machine other processes may be pinned to a core); the last one where that cannot be read."""

    def busy() -> dict:
        out = {}
        for line in Path("/proc/stat").read_text().splitlines():
            f = line.split()
            if f[0].startswith("cpu") and f[0] != "cpu":
                vals = list(map(int, f[1:]))
                out[int(f[0][3:])] = sum(vals) - vals[3] - (vals[4] if len(vals) > 4 else 0)  # minus idle, iowait
        return out

    try:
        b0 = busy()
        time.sleep(window_s)
        b1 = busy()
        return min(cpus, key=lambda c: (b1.get(c, 0) - b0.get(c, 0), -c))
    except (OSError, ValueError, IndexError):
        return cpus[-1]


def unpin(pin: dict) -> None:
    """Restore the CPU set and torch thread count that :func:`pin_single_core` changed."""
    torch = sys.modules.get("torch")
    prev = pin.get("previous") or {}
    if prev.get("cpus"):
        os.sched_setaffinity(0, prev["cpus"])
    if prev.get("threads") and torch:
        torch.set_num_threads(prev["threads"])


def cpu_model() -> str:
    try:
        for ln in Path("/proc/cpuinfo").read_text().splitlines():
            if ln.startswith("model name"):
                return ln.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()
