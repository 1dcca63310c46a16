"""The paper's "naive" approach for networks the ``casadi`` backend refuses: the exact network's
linearisation as CasADi MX code, compiled with a C timing harness (``templates/bench/naive_harness.c.j2``).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...templating import render_template
from ...config import Config
from .exact import ExactDynamics
from .spec import NAIVE_COMPILE_LIMIT_S

# ------------------------------------------------------------------------------------------------
# the naive linearisation as CasADi MX code


def naive_function(cfg: Config, model, name: str = "naive_lin"):
    """``name(X (nx x N), U (nu x N)) -> (X_next (nx x N), A (nx x nx N), B (nx x nu N))``: RK4 with
    the exact network in every stage (the config's nominal model and residual blocks, through
    :func:`nmpcgen.ocp.continuous_dynamics`) and its Jacobians, for all N nodes (a serial map of
    one node)."""
    import casadi as ca
    from ...ocp import continuous_dynamics, rk4
    from ...residual import to_casadi

    N, NX, NU = cfg.ocp.N, cfg.nx, cfg.nu
    x = ca.MX.sym("x", NX)
    u = ca.MX.sym("u", NU)
    xn = rk4(continuous_dynamics(cfg, lambda z: to_casadi(model, z)), x, u, cfg.ocp.dt)
    node = ca.Function(f"{name}_node", [x, u], [xn, ca.jacobian(xn, x), ca.jacobian(xn, u)])
    mapped = node.map(N, "serial")
    X = ca.MX.sym("X", NX, N)
    U = ca.MX.sym("U", NU, N)
    return ca.Function(name, [X, U], mapped(X, U), ["X", "U"], ["X_next", "A", "B"])


#: The timing harness of the naive linearisation (C99 + POSIX clock_gettime).
@dataclass
class NaiveBuild:
    """A compiled naive linearisation (or why there is none)."""

    dir: Path
    name: str
    function: object = None  # the CasADi Function (sparsities of the outputs)
    exe: Path | None = None
    gen_s: float = 0.0
    compile_s: float | None = None
    compile_cpu_s: float | None = None
    c_bytes: int = 0
    cached: bool = False
    error: str | None = None
    stride1: bool = False  # casadi_mtimes_dense's loops interchanged (generate_naive)


def _naive_cflags() -> list[str]:
    from ...build import DEFAULT_ARCH_FLAGS, DEFAULT_CFLAGS

    arch = os.environ.get("NMPCGEN_ARCH_FLAGS")
    return list(DEFAULT_CFLAGS) + (arch.split() if arch is not None else list(DEFAULT_ARCH_FLAGS))


def mtimes_loops(stride1: bool) -> str:
    """The loops of CasADi's dense product helper ``casadi_mtimes_dense`` as CasADi prints them, or (``stride1``)
    interchanged: ``templates/bench/casadi_mtimes_dense.c.j2``."""
    return render_template("bench/casadi_mtimes_dense.c.j2", stride1=stride1)


def patch_mtimes(text: str) -> tuple[str, bool]:
    """The one post-processing step of CasADi's generated C: its ``casadi_mtimes_dense`` loops interchanged
    (:func:`mtimes_loops`).  Returns (text, whether the helper was found once and replaced); a CasADi that
    prints the helper differently leaves the text as it is (and ``False``)."""
    casadi, stride1 = mtimes_loops(False), mtimes_loops(True)
    if text.count(casadi) != 1:
        return text, False
    return text.replace(casadi, stride1), True


def generate_naive(cfg: Config, model, out_dir: Path, name: str = "naive_lin", stride1: bool = True) -> NaiveBuild:
    """Print :func:`naive_function` and the harness as C into ``out_dir`` (not compiled yet).

    With ``stride1`` the loops of CasADi's dense matrix-vector helper ``casadi_mtimes_dense`` are
    interchanged (:func:`patch_mtimes`): the same arithmetic in the same order per output, so
    bitwise the same results, but a stride-1 inner loop.  gcc -O3 interchanges these loops itself
    in some generated files (the quadrotor's, measured) and not in others (the double
    integrator's: 6x slower at 5x128), so without the patch the naive baseline would depend on a
    compiler heuristic.  ``nb.stride1`` tells whether the helper was found and patched."""
    import casadi as ca

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    F = naive_function(cfg, model, name)
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": True})
    cg.add(F)
    cg.generate(str(out_dir) + os.sep)
    src = out_dir / f"{name}.c"
    patched = False
    if stride1:
        text, patched = patch_mtimes(src.read_text())
        if patched:
            src.write_text(text)
    (out_dir / "harness.c").write_text(render_template("bench/naive_harness.c.j2", name=name))
    nb = NaiveBuild(out_dir, name, F, gen_s=time.perf_counter() - t0, stride1=patched)
    nb.c_bytes = src.stat().st_size
    return nb


#: Runs a command under a CPU-time limit and reports its children's CPU time (``times``) on stderr.
_LIMITED = 'ulimit -t "$1"; shift; "$@"; rc=$?; times >&2; exit $rc'


def _children_cpu_s(stderr: str) -> float | None:
    """User + system seconds of the children from the last line of ``times`` output."""
    import re

    lines = [ln for ln in stderr.strip().splitlines() if re.fullmatch(r"\s*\d+m[\d.]+s\s+\d+m[\d.]+s\s*", ln)]
    if not lines:
        return None
    return sum(int(m) * 60 + float(sec) for m, sec in re.findall(r"(\d+)m([\d.]+)s", lines[-1]))


def compile_naive(
    nb: NaiveBuild, cflags: list[str] | None = None, limit_s: float = NAIVE_COMPILE_LIMIT_S
) -> NaiveBuild:
    """gcc the generated C and the harness into one program (cached by the hash of sources and
    flags); sets ``exe``, ``compile_s`` (wall) and ``compile_cpu_s``, or ``error`` when gcc fails
    or needs more than ``limit_s`` of CPU time (a CPU-time limit, ``ulimit -t``: on a shared
    machine the wall time of a compile depends on the other processes)."""
    import signal

    flags = list(cflags) if cflags is not None else _naive_cflags()
    srcs = [nb.dir / f"{nb.name}.c", nb.dir / "harness.c"]
    h = hashlib.sha256(" ".join(flags).encode())
    for s in srcs + [nb.dir / f"{nb.name}.h"]:
        h.update(s.read_bytes())
    digest = h.hexdigest()[:16]
    exe = nb.dir / f"harness_{digest}"
    meta = nb.dir / f"harness_{digest}.json"
    if exe.is_file() and meta.is_file():
        m = json.loads(meta.read_text())
        nb.exe, nb.compile_s, nb.compile_cpu_s, nb.cached = exe, m["compile_s"], m.get("compile_cpu_s"), True
        return nb
    cc = os.environ.get("CC", "gcc")
    if shutil.which(cc) is None:
        nb.error = f"not run: C compiler {cc!r} not found"
        return nb
    cmd = [
        "sh",
        "-c",
        _LIMITED,
        "sh",
        str(int(limit_s)),
        cc,
        *flags,
        f"-I{nb.dir}",
        *map(str, srcs),
        "-o",
        str(exe) + ".tmp",
        "-lm",
    ]
    t0 = time.perf_counter()
    # own process group: on a timeout the compiler proper (cc1) is killed too, not only the driver
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=8 * limit_s)  # a safety net; the CPU limit acts first
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
    wall = time.perf_counter() - t0
    cpu = _children_cpu_s(err)
    nb.compile_cpu_s = cpu
    if proc.returncode != 0:
        if (cpu is not None and cpu >= 0.95 * limit_s) or proc.returncode < 0:
            nb.error = (
                f"not run: gcc {' '.join(flags)} needed more than {limit_s:.0f} s of CPU time on "
                f"{nb.c_bytes / 1e6:.0f} MB of CasADi-generated C (stopped after {wall:.0f} s)"
            )
        else:
            nb.error = f"not run: gcc failed ({proc.returncode}): {(out + err).strip()[-500:]}"
        Path(str(exe) + ".tmp").unlink(missing_ok=True)
        return nb
    nb.compile_s = wall
    os.replace(str(exe) + ".tmp", exe)
    meta.write_text(json.dumps({"compile_s": wall, "compile_cpu_s": cpu, "flags": flags}))
    for old in nb.dir.glob("harness_*"):
        if old.name not in (exe.name, meta.name) and old.name != "harness.c":
            old.unlink(missing_ok=True)
    nb.exe = exe
    return nb


def run_naive(
    nb: NaiveBuild, X: np.ndarray, U: np.ndarray, min_reps: int, max_reps: int, budget_s: float
) -> tuple[np.ndarray, dict]:
    """Run the harness at the iterate (X (N, nx), U (N, nu)): a first call, then at least
    ``min_reps`` and at most ``max_reps`` more, until ``budget_s`` has passed.  Returns (times,
    outputs): times (calls, 2) of [wall µs, thread CPU µs] per call, outputs {"X_next" (N, nx),
    "A" (N, nx, nx), "B" (N, nx, nu)}.  A first call slower than 1 s counts as a timed call;
    otherwise it is a warm-up and dropped."""
    d = nb.dir
    # column-major X (nx x N) and U (nu x N): node k's state is contiguous, i.e. X (N, nx) row by row
    data = [np.asarray(X, dtype=np.float64).ravel(), np.asarray(U, dtype=np.float64).ravel()]
    np.concatenate(data).tofile(d / "in.bin")
    res = subprocess.run(
        [
            str(nb.exe),
            str(d / "in.bin"),
            str(d / "out.bin"),
            str(d / "times.txt"),
            str(min_reps),
            str(max_reps),
            repr(float(budget_s)),
        ],
        capture_output=True,
        text=True,
    )
    if res.returncode != 0:
        raise RuntimeError(f"naive harness failed ({res.returncode}): {res.stderr.strip()}")
    times = np.loadtxt(d / "times.txt", ndmin=2)
    times = times if times[0, 0] > 1e6 or times.shape[0] == 1 else times[1:]
    raw = np.fromfile(d / "out.bin", dtype=np.float64)
    import casadi as ca

    F = nb.function
    outs, off = {}, 0
    for i, key in enumerate(("X_next", "A", "B")):
        sp = F.sparsity_out(i)
        n = sp.nnz()
        outs[key] = np.asarray(ca.DM(sp, raw[off : off + n]).full())
        off += n
    N, NX, NU = X.shape[0], X.shape[1], U.shape[1]
    outs["X_next"] = outs["X_next"].T
    outs["A"] = outs["A"].reshape(NX, N, NX).transpose(1, 0, 2)
    outs["B"] = outs["B"].reshape(NX, N, NU).transpose(1, 0, 2)
    return times, outs


def check_naive(outs: dict, exact: ExactDynamics, X: np.ndarray, U: np.ndarray) -> dict:
    """Max abs errors of the naive outputs against the float64 RK4 of the exact network (x_next)
    and its central differences (A, B)."""
    xn = exact.rk4(X, U)
    errA = errB = 0.0
    for k in range(X.shape[0]):
        A, B = exact.jacobians(X[k], U[k])
        errA = max(errA, float(np.abs(outs["A"][k] - A).max()))
        errB = max(errB, float(np.abs(outs["B"][k] - B).max()))
    return {"x_next": float(np.abs(outs["X_next"] - xn).max()), "A": errA, "B": errB}
