"""``nmpcgen bench qp``: one RTI step of the generated solver against CasADi-based RTI steps (qrqp, HPIPM,
OSQP) on the same recorded sequence of QPs, all timed in one C++ harness.  What is timed, the problems and the
statistics: benchmarks/README.md.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..lab.experiment import CONTROL_DT, command_alternation
from ..templating import render_template
from .reporting import pyplot, save_figure, table
from .machine import cpu_model, pin_single_core
from .robust import tilt_deg

SOLVERS = ("nmpcgen", "casadi+qrqp", "casadi+hpipm", "casadi+osqp", "nmpcgen (dense)")
DENSE_ROW = "nmpcgen (dense)"
PY_ROW = "nmpcgen (Python API)"
SCENARIOS = ("hover", "circle")
CIRCLE_V_AVG = 7.0  # m/s
TARGETS = {  # the targets (nominal solver, the default qp.solver)
    "step_median_us": {10: 25.0, 20: 60.0, 40: 130.0, 80: 300.0},
    "feedback_median_us": {10: 20.0, 40: 10.0},
    "step_ratio_N80_N20": 6.0,  # linear growth: the N = 80 step at most 6x the N = 20 step
    "speedup_vs_hpipm": 3.0,
    "regression_vs_dense": 1.10,  # the default solver's step at most 1.1x the dense path's
}

# QP solver options of the CasADi pipelines: tolerances that reach about the accuracy of the
# dense active-set solve (see the max |du| column of the report), warm starts where supported.
QRQP_OPTS = {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False, "max_iter": 1000}
HPIPM_OPTS = {
    "mode": "robust",
    "iter_max": 100,
    "res_g_max": 1e-8,
    "res_b_max": 1e-8,
    "res_d_max": 1e-8,
    "res_m_max": 1e-8,
}
OSQP_OPTS = {"eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 20000, "polish": False, "verbose": False}


# ---------------------------------------------------------------------------------------------
# Single core, single thread
# ---------------------------------------------------------------------------------------------
# Recording the problems
@dataclass
class Problems:
    """The QPs of one closed loop: iterate (X, U) before prepare, reference Y, measured x0."""

    X: np.ndarray  # (P, N+1, 13)
    U: np.ndarray  # (P, N, 4)
    Y: np.ndarray  # (P, N+1, 17)
    x0: np.ndarray  # (P, 13)
    python_us: dict = field(default_factory=dict)  # nmpcgen Python API timings, (P,) each
    tracking_mm: float = float("nan")  # mean position error of the loop
    failures: int = 0
    commands: np.ndarray | None = None  # (P, 4): the command each step sent

    def __len__(self) -> int:
        return len(self.x0)

    def write(self, path: Path) -> None:
        """Binary file of the harness: int32 N, int32 P, then per problem X, U, Y, x0 (double)."""
        P, N1, _ = self.X.shape
        with open(path, "wb") as fh:
            np.array([N1 - 1, P], dtype=np.int32).tofile(fh)
            flat = np.concatenate(
                [self.X.reshape(P, -1), self.U.reshape(P, -1), self.Y.reshape(P, -1), self.x0], axis=1
            )
            np.ascontiguousarray(flat, dtype=np.float64).tofile(fh)


def _plant(cfg):
    """The simplified simulator (drag and noise)."""
    from ..lab.sim import SimplifiedSim

    return SimplifiedSim(cfg.airframe, seed=0)


def scenario_reference(name: str, cfg, quick: bool):
    """(reference object with sample_grid, number of control steps, start state)."""
    if name == "hover":
        duration = 1.0 if quick else 4.0
        from ..lab.trajectories import hover

        ref = hover((0.0, 0.0, 1.0), duration, cfg.airframe)
    elif name == "circle":
        from ..lab.trajectories import circle

        ref = circle(v_avg=CIRCLE_V_AVG, airframe=cfg.airframe)
        duration = 3.0 if quick else ref.duration
    else:
        raise ValueError(f"unknown scenario {name!r}; expected one of {SCENARIOS}")
    X0, _ = ref.sample_grid(0.0, 1.0, 1)
    return ref, int(round(duration / CONTROL_DT)), X0[0]


def record_closed_loop(solver, cfg, scenario: str, quick: bool) -> Problems:
    """Fly the scenario with ``solver`` on the plant and record every step's QP data."""
    ref, steps, x = scenario_reference(scenario, cfg, quick)
    plant = _plant(cfg)
    N = cfg.ocp.N
    solver.reset(x)
    raise_before = solver.raise_on_error
    solver.raise_on_error = False
    Xs, Us, Ys, x0s, prep, fb, err, cmd = [], [], [], [], [], [], [], []
    failures = 0
    try:
        for i in range(steps):
            t = i * CONTROL_DT
            Xr, Ur = ref.sample_grid(t, cfg.ocp.dt, N + 1)
            Y = np.hstack([Xr, Ur])
            solver.set_reference(Y)
            X, U = solver.iterate()
            solver.prepare()
            u = solver.feedback(x)
            failures += int(solver.last_status != 0)
            Xs.append(X)
            Us.append(U)
            Ys.append(Y)
            x0s.append(x.copy())
            cmd.append(np.array(u, dtype=float))
            prep.append(solver.timings["prepare_us"])
            fb.append(solver.timings["feedback_us"])
            err.append(np.linalg.norm(x[0:3] - Xr[0, 0:3]))
            x = plant.step(x, u, CONTROL_DT)
    finally:
        solver.raise_on_error = raise_before
    prep, fb = np.array(prep), np.array(fb)
    return Problems(
        np.array(Xs),
        np.array(Us),
        np.array(Ys),
        np.array(x0s),
        {"prepare": prep, "feedback": fb, "step": prep + fb},
        1000.0 * float(np.mean(err)),
        failures,
        np.array(cmd),
    )


# ---------------------------------------------------------------------------------------------
# The CasADi pipelines
def casadi_pipeline(cfg, prefix: str = "bench"):
    """(prep, qrqp, hpipm, osqp) CasADi functions of the sparse QP of ``cfg`` (nominal).

    ``prep(X (13 x N+1), U (4 x N), Y (17 x N+1)) -> (g, a, b, lbx, ubx)``: gradient, constraint
    matrix, right-hand side of ``a w = b`` (minus the defects) and the input bounds, in the
    variables ``w = [dx_0, du_0, ..., dx_N]``; the x0 bound (entries 0..12) is set per call.
    """
    import casadi as ca

    from ..config import NU, NX
    from ..ocp import layout_of, stage_functions

    N = cfg.ocp.N
    NZ = NX + NU
    nw = (N + 1) * NX + N * NU
    lin = stage_functions(cfg, layout_of(cfg, False), prefix).lin
    X = ca.MX.sym("X", NX, N + 1)
    U = ca.MX.sym("U", NU, N)
    Y = ca.MX.sym("Y", NZ, N + 1)
    xn, A, B = lin.map(N, "serial")(X[:, :N], U, ca.DM.zeros(1, N))
    eye = ca.DM.eye(NX)
    rows = []
    for k in range(N):
        blocks = [ca.MX(NX, k * NZ)] if k else []
        blocks += [A[:, k * NX : (k + 1) * NX], B[:, k * NU : (k + 1) * NU], -eye]
        rest = nw - (k + 1) * NZ - NX
        if rest:
            blocks.append(ca.MX(NX, rest))
        rows.append(ca.horzcat(*blocks))
    a = ca.vertcat(*rows)
    Q, R, QN = ca.DM(cfg.ocp.Q), ca.DM(cfg.ocp.R), ca.DM(cfg.ocp.Q_terminal)
    g, lbx, ubx = [], [], []
    inf = ca.inf * ca.DM.ones(NX)
    umin, umax = ca.DM(cfg.ocp.u_min), ca.DM(cfg.ocp.u_max)
    for k in range(N):
        g += [Q * (X[:, k] - Y[:NX, k]), R * (U[:, k] - Y[NX:, k])]
        lbx += [-inf, umin - U[:, k]]
        ubx += [inf, umax - U[:, k]]
    g.append(QN * (X[:, N] - Y[:NX, N]))
    lbx.append(-inf)
    ubx.append(inf)
    b = ca.vec(X[:, 1:] - xn)
    prep = ca.Function(
        f"{prefix}_prep",
        [X, U, Y],
        [ca.vertcat(*g), a, b, ca.vertcat(*lbx), ca.vertcat(*ubx)],
        ["X", "U", "Y"],
        ["g", "a", "b", "lbx", "ubx"],
    )
    st = {"h": ca.Sparsity.diag(nw), "a": a.sparsity()}
    qrqp = ca.conic(f"{prefix}_qrqp", "qrqp", st, dict(QRQP_OPTS))
    structure = {"N": N, "nx": [NX] * (N + 1), "nu": [NU] * N + [0], "ng": [0] * (N + 1)}
    with _quiet_fd(1):  # the HPIPM interface prints the structure it was given
        hpipm = ca.conic(
            f"{prefix}_hpipm", "hpipm", st, {**structure, "error_on_fail": False, "hpipm": dict(HPIPM_OPTS)}
        )
    osqp = ca.conic(f"{prefix}_osqp", "osqp", st, {"error_on_fail": False, "osqp": dict(OSQP_OPTS)})
    return prep, qrqp, hpipm, osqp


class _quiet_fd:
    """Redirect a C-level file descriptor to /dev/null inside the block."""

    def __init__(self, fd: int):
        self.fd = fd

    def __enter__(self):
        sys.stdout.flush()
        self.saved = os.dup(self.fd)
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, self.fd)
        os.close(null)

    def __exit__(self, *exc):
        os.dup2(self.saved, self.fd)
        os.close(self.saved)


def _cpp(value) -> str:
    """A Python option value as a C++ casadi::GenericType initializer."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return f"(casadi_int){value}"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return f'std::string("{value}")'
    if isinstance(value, (list, tuple)):
        return "ivec{" + ", ".join(str(int(v)) for v in value) + "}"
    if isinstance(value, dict):
        return "Dict{" + ", ".join(f'{{"{k}", {_cpp(v)}}}' for k, v in value.items()) + "}"
    raise TypeError(f"cannot write option value {value!r} as C++")


@dataclass
class Harness:
    exe: Path
    N: int
    compile_s: float


def build_harness(cfg, art_dir: Path, work: Path, dense_cfg, dense_dir: Path, prefix: str = "bench") -> Harness:
    """Generate the CasADi pipelines' C (prepare and qrqp), write the C++ harness that also
    builds the HPIPM and OSQP plugins, and compile it with the nmpcgen solvers' sources (the
    default one, ``art_dir``, and the same problem with qp.solver = dense, ``dense_dir``), all with
    the same optimisation and architecture flags."""
    import casadi as ca

    from ..build import DEFAULT_CFLAGS, _arch_flags, compiler
    from ..artefact import c_sources
    from ..config import NU, NX

    prep, qrqp, _, _ = casadi_pipeline(cfg, prefix)
    work.mkdir(parents=True, exist_ok=True)
    cg = ca.CodeGenerator(f"{prefix}_casadi.c", {"with_header": True})
    cg.add(prep)
    cg.add(qrqp)
    cg.generate(str(work) + os.sep)
    N = cfg.ocp.N
    a_sp = prep.sparsity_out("a")
    fmt = lambda v: ", ".join(repr(float(x)) for x in v)  # noqa: E731
    structure = {"N": N, "nx": [NX] * (N + 1), "nu": [NU] * N + [0], "ng": [0] * (N + 1)}
    src = render_template(
        "bench/qp_harness.cpp.j2",
        p=cfg.name,
        P=cfg.name.upper(),
        dp=dense_cfg.name,
        DP=dense_cfg.name.upper(),
        prefix=prefix,
        nnz=str(a_sp.nnz()),
        Q=fmt(cfg.ocp.Q),
        R=fmt(cfg.ocp.R),
        QN=fmt(cfg.ocp.Q_terminal),
        a_colind=", ".join(map(str, a_sp.colind())),
        a_row=", ".join(map(str, a_sp.row())),
        hpipm_opts=_cpp({**structure, "error_on_fail": False, "hpipm": HPIPM_OPTS}),
        osqp_opts=_cpp({"error_on_fail": False, "osqp": OSQP_OPTS}),
    )
    (work / "harness.cpp").write_text(src)
    cdir = Path(ca.__file__).resolve().parent
    flags = [*DEFAULT_CFLAGS, *_arch_flags()]
    t0 = time.perf_counter()
    objs = []
    for c in [
        work / f"{prefix}_casadi.c",
        *[art_dir / s for s in c_sources(cfg.name)],
        *[dense_dir / s for s in c_sources(dense_cfg.name)],
    ]:
        o = work / (c.stem + ".o")
        _run([compiler(), *flags, "-I", str(c.parent), "-c", str(c), "-o", str(o)])
        objs.append(str(o))
    exe = work / "harness"
    _run(
        [
            os.environ.get("CXX", "g++"),
            *flags,
            "-std=c++17",
            "-I",
            str(art_dir),
            "-I",
            str(dense_dir),
            "-I",
            str(work),
            "-I",
            str(cdir / "include"),
            str(work / "harness.cpp"),
            *objs,
            "-L",
            str(cdir),
            "-lcasadi",
            f"-Wl,-rpath,{cdir}",
            "-lm",
            "-o",
            str(exe),
        ]
    )
    return Harness(exe, N, time.perf_counter() - t0)


def _run(cmd) -> None:
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        from ..errors import BuildError

        raise BuildError(
            "compiling the benchmark harness failed", cmd, res.returncode, (res.stdout + res.stderr)[-4000:]
        )


def run_harness(h: Harness, problems: Problems, work: Path, repeats: int) -> dict:
    """Replay ``problems`` through every solver ``repeats`` times; returns {solver: {prepare,
    feedback, step: (P,) µs, the best of the replays per step; replay_step_medians: the median step
    of each replay; status (P,), du (P, NV) of the last replay}}."""
    pfile, rfile = work / "problems.bin", work / "results.bin"
    problems.write(pfile)
    env = dict(os.environ)
    res = subprocess.run([str(h.exe), str(pfile), str(rfile), str(repeats)], capture_output=True, text=True, env=env)
    if res.returncode != 0:
        raise RuntimeError(f"benchmark harness failed ({res.returncode}):\n{res.stdout}\n{res.stderr}")
    S, R, P, NV = len(SOLVERS), repeats, len(problems), h.N * 4
    with open(rfile, "rb") as fh:
        t_prep = np.fromfile(fh, dtype=np.int64, count=S * R * P).reshape(S, R, P)
        t_fb = np.fromfile(fh, dtype=np.int64, count=S * R * P).reshape(S, R, P)
        status = np.fromfile(fh, dtype=np.int32, count=S * R * P).reshape(S, R, P)
        du = np.fromfile(fh, dtype=np.float64, count=S * P * NV).reshape(S, P, NV)
    out = {}
    for i, name in enumerate(SOLVERS):
        step = (t_prep[i] + t_fb[i]) * 1e-3
        out[name] = {
            "prepare": t_prep[i].min(axis=0) * 1e-3,
            "feedback": t_fb[i].min(axis=0) * 1e-3,
            "step": step.min(axis=0),
            "replay_step_medians": np.median(step, axis=1).tolist(),
            "status": status[i, -1],
            "du": du[i],
        }
    return out


# ---------------------------------------------------------------------------------------------
# Summaries and the report
def _stats(v: np.ndarray) -> dict:
    return {"median": float(np.median(v)), "p99": float(np.percentile(v, 99))}


def summarize(results: dict, problems: Problems, scenario: str, N: int) -> list[dict]:
    """One record per solver (and the Python API row) for a scenario and horizon."""
    ours = results["nmpcgen"]
    records = []
    for name in SOLVERS:
        r = results[name]
        diff = np.abs(r["du"] - ours["du"]).max(axis=1)
        records.append(
            {
                "solver": name,
                "scenario": scenario,
                "N": N,
                "problems": len(problems),
                "prepare_us": _stats(r["prepare"]),
                "feedback_us": _stats(r["feedback"]),
                "step_us": _stats(r["step"]),
                "failures": int(np.count_nonzero(r["status"])),
                "max_du_diff": float(diff.max()),
                "median_du_diff": float(np.median(diff)),
                "off_1e-4": int(np.count_nonzero(diff > 1e-4)),
                "replay_step_medians_us": [float(v) for v in r["replay_step_medians"]],
            }
        )
    py = problems.python_us
    records.append(
        {
            "solver": PY_ROW,
            "scenario": scenario,
            "N": N,
            "problems": len(problems),
            "prepare_us": _stats(py["prepare"]),
            "feedback_us": _stats(py["feedback"]),
            "step_us": _stats(py["step"]),
            "failures": problems.failures,
            "max_du_diff": 0.0,
            "median_du_diff": 0.0,
            "off_1e-4": 0,
            "tracking_mm": problems.tracking_mm,
        }
    )
    return records


def _find(records, solver, scenario, N):
    for r in records:
        if r["solver"] == solver and r["scenario"] == scenario and r["N"] == N:
            return r
    return None


def targets_table(records: list[dict]) -> list[str]:
    lines = table(["target", "hover", "circle", "met"], [])

    def row(label, key, N, limit, solver="nmpcgen", fmt="{:.1f} µs"):
        vals = [_find(records, solver, sc, N) for sc in SCENARIOS]
        if any(v is None for v in vals):
            return
        got = [v[key]["median"] for v in vals]
        lines.append(
            f"| {label} | " + " | ".join(fmt.format(g) for g in got) + f" | {'yes' if max(got) <= limit else 'no'} |"
        )

    for N, limit in TARGETS["step_median_us"].items():
        row(f"whole RTI step, median, N = {N}: ≤ {limit:g} µs", "step_us", N, limit)
    for N, limit in TARGETS["feedback_median_us"].items():
        row(f"feedback alone, median, N = {N}: ≤ {limit:g} µs", "feedback_us", N, limit)
    ratio = []
    for sc in SCENARIOS:
        a, b = _find(records, "nmpcgen", sc, 80), _find(records, "nmpcgen", sc, 20)
        if a and b:
            ratio.append(a["step_us"]["median"] / b["step_us"]["median"])
    if len(ratio) == len(SCENARIOS):
        lim = TARGETS["step_ratio_N80_N20"]
        lines.append(
            f"| step at N = 80 / step at N = 20 (same run): ≤ {lim:g} | "
            + " | ".join(f"{v:.2f}" for v in ratio)
            + f" | {'yes' if max(ratio) <= lim else 'no'} |"
        )
    Ns = sorted({r["N"] for r in records})
    lim = TARGETS["regression_vs_dense"]
    for N in Ns:
        sp = _step_ratios(records, "casadi+hpipm", "nmpcgen", N)
        if sp:
            lines.append(
                f"| ≥ 3x faster than CasADi + HPIPM (whole step, median), N = {N} | "
                + " | ".join(f"{v:.1f}x" for v in sp)
                + f" | {'yes' if min(sp) >= 3 else 'no'} |"
            )
    for N in Ns:
        sp = _step_ratios(records, "nmpcgen", DENSE_ROW, N)
        if sp:
            lines.append(
                f"| not regressed against qp.solver = dense (step / dense step, same run): ≤ {lim:g}, N = {N} | "
                + " | ".join(f"{v:.2f}x" for v in sp)
                + f" | {'yes' if max(sp) <= lim else 'no'} |"
            )
    return lines


def _step_ratios(records, num: str, den: str, N: int) -> list | None:
    """Median whole step of solver ``num`` over solver ``den``'s at horizon N, one per scenario, or
    None unless both were measured in every scenario."""
    sp = []
    for sc in SCENARIOS:
        a, b = _find(records, num, sc, N), _find(records, den, sc, N)
        if a and b:
            sp.append(a["step_us"]["median"] / b["step_us"]["median"])
    return sp if len(sp) == len(SCENARIOS) else None


def results_table(records: list[dict]) -> list[str]:
    lines = table(
        ["scenario", "N", "solver", "prepare med", "prepare p99", "feedback med", "feedback p99", "step med"]
        + ["step p99", "step vs nmpcgen", "max \\|Δdu\\| vs nmpcgen", "steps off > 1e-4", "failed"],
        [],
    )
    for sc in SCENARIOS:
        for N in sorted({r["N"] for r in records}):
            ours = _find(records, "nmpcgen", sc, N)
            for name in SOLVERS + (PY_ROW,):
                r = _find(records, name, sc, N)
                if r is None:
                    continue
                ratio = r["step_us"]["median"] / ours["step_us"]["median"]
                ratio_s = "1" if name == "nmpcgen" else f"{ratio:.1f}x"
                diff = "-" if name in ("nmpcgen", PY_ROW) else f"{r['max_du_diff']:.1e}"
                off = "-" if name in ("nmpcgen", PY_ROW) else str(r["off_1e-4"])
                lines.append(
                    f"| {sc} | {N} | {name} | {r['prepare_us']['median']:.1f} | {r['prepare_us']['p99']:.1f} | "
                    f"{r['feedback_us']['median']:.1f} | {r['feedback_us']['p99']:.1f} | "
                    f"{r['step_us']['median']:.1f} | {r['step_us']['p99']:.1f} | {ratio_s} | {diff} | {off} | "
                    f"{r['failures']}/{r['problems']} |"
                )
    return lines


def write_plot(records: list[dict], path: Path) -> None:
    plt = pyplot()

    fig, axes = plt.subplots(1, len(SCENARIOS), figsize=(11, 4.2), sharey=True)
    colors = {"nmpcgen": "C0", "casadi+qrqp": "C1", "casadi+hpipm": "C2", "casadi+osqp": "C3", DENSE_ROW: "C4"}
    for ax, sc in zip(axes, SCENARIOS):
        for name in SOLVERS:
            rs = sorted((r for r in records if r["solver"] == name and r["scenario"] == sc), key=lambda r: r["N"])
            if not rs:
                continue
            Ns = [r["N"] for r in rs]
            ax.plot(Ns, [r["step_us"]["median"] for r in rs], "o-", color=colors[name], label=f"{name} median")
            ax.plot(Ns, [r["step_us"]["p99"] for r in rs], "x--", color=colors[name], alpha=0.6, label=f"{name} p99")
        tN = sorted(TARGETS["step_median_us"])
        ax.plot(tN, [TARGETS["step_median_us"][n] for n in tN], "k*", ms=10, label="target (median)")
        ax.set_yscale("log")
        ax.set_xticks(sorted({r["N"] for r in records}))
        ax.set_xlabel("horizon N")
        ax.set_title(f"{sc}: one RTI step (prepare + feedback)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("time per step [µs]")
    axes[-1].legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    save_figure(fig, path)


def time_cli_build(N: int, work: Path) -> dict:
    """Wall time of ``nmpcgen build`` (a fresh process, a fresh output folder: the compile is
    included) for the default config at horizon N."""
    cfg_file = work / f"bench_build_{N}.toml"
    cfg_file.write_text(f'name = "buildtime{N}"\n\n[ocp]\nN = {N}\n')
    out = work / f"buildtime{N}"
    shutil.rmtree(out, ignore_errors=True)
    cache = work / f"module-cache-{N}"  # an empty module cache: the compile is timed
    shutil.rmtree(cache, ignore_errors=True)
    env = {**os.environ, "NMPCGEN_CACHE_DIR": str(cache)}
    t0 = time.perf_counter()
    res = subprocess.run(
        [sys.executable, "-m", "nmpcgen", "build", str(cfg_file), "-o", str(out)],
        capture_output=True,
        text=True,
        cwd=str(work),
        env=env,
    )
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"nmpcgen build failed:\n{res.stdout}\n{res.stderr}")
    c_kib = sum(f.stat().st_size for f in out.iterdir() if f.suffix in (".c", ".h")) / 1024
    # the results are committed: the temporary folder's path is the host's, not the result's
    return {"N": N, "wall_s": wall, "c_kib": c_kib, "cli_output": res.stdout.strip().replace(str(work), "<work>")}


def profile_step(art_dir: Path, name: str, problems: Problems, work: Path, callgrind: bool = True) -> dict | None:
    """Where an nmpcgen RTI step's time goes, on the recorded problems, in a small C program:
    the median time of the N stage-function calls alone (the linearisation inside prepare), of
    prepare and of feedback; and, if valgrind is installed, callgrind's instruction counts per
    function (self cost) over a few steps."""
    from ..build import DEFAULT_CFLAGS, _arch_flags, compiler
    from ..artefact import c_sources

    N = problems.X.shape[1] - 1
    src = work / "prof.c"
    src.write_text(render_template("bench/qp_profile.c.j2", p=name, P=name.upper()))
    exe = work / "prof"

    def gcc(arch: list[str], out: Path) -> list[str]:  # the profile program with the artefact's sources
        return [compiler(), *DEFAULT_CFLAGS, *arch, "-g", "-I", str(art_dir), str(src)] + [
            *[str(art_dir / s) for s in c_sources(name)],
            "-lm",
            "-o",
            str(out),
        ]

    if subprocess.run(gcc(_arch_flags(), exe), capture_output=True).returncode != 0:
        return None
    pfile = work / "prof_problems.bin"
    problems.write(pfile)
    res = subprocess.run([str(exe), str(pfile), "3", str(len(problems))], capture_output=True, text=True)
    if res.returncode != 0:
        return None
    out = {k: float(v) for k, v in (w.split("=") for w in res.stdout.split())}
    out["N"] = N
    if callgrind and shutil.which("valgrind") and shutil.which("callgrind_annotate"):
        # valgrind does not decode AVX-512: the callgrind build targets AVX2 on x86-64
        cg_exe = work / "prof_cg"
        arch = ["-march=x86-64-v3"] if platform.machine() in ("x86_64", "AMD64") else _arch_flags()
        cg_out = work / "callgrind.out"
        n = min(len(problems), 40)
        r = subprocess.run(gcc(arch, cg_exe), capture_output=True)
        if r.returncode == 0:
            r = subprocess.run(
                [
                    "valgrind",
                    "--tool=callgrind",
                    "--compress-strings=no",
                    "--compress-pos=no",
                    f"--callgrind-out-file={cg_out}",
                    str(cg_exe),
                    str(pfile),
                    "1",
                    str(n),
                    "0",
                ],
                capture_output=True,
                text=True,
            )
        if r.returncode == 0:
            out["callgrind"] = callgrind_breakdown(cg_out, art_dir, name)
    return out


def _callgrind_self_costs(path: Path) -> tuple[dict, dict]:
    """Self cost (Ir) per (file, line) and per function from an uncompressed callgrind file
    (``--compress-strings=no --compress-pos=no``); the cost lines after ``calls=`` are inclusive
    costs of calls and are skipped."""
    by_line, by_fn = {}, {}
    fl = fn = None
    skip = False
    for ln in path.read_text(errors="replace").splitlines():
        if ln.startswith("fl="):
            fl = ln[3:].strip()
        elif ln.startswith(("fi=", "fe=")):
            fl = ln[3:].strip()
        elif ln.startswith("fn="):
            fn = ln[3:].strip()
        elif ln.startswith("calls="):
            skip = True
        elif ln[:1].isdigit():
            if skip:
                skip = False
                continue
            parts = ln.split()
            if len(parts) >= 2:
                line, ir = int(parts[0]), int(parts[1])
                by_line[(fl, line)] = by_line.get((fl, line), 0) + ir
                by_fn[fn] = by_fn.get(fn, 0) + ir
    return by_line, by_fn


#: Static functions of the riccati QP solver (templates/riccati.c.j2) -> the part they belong to.
RICCATI_PARTS = {
    "factor": "factorisation",
    "backward": "backward passes",
    "forward": "forward passes",
    "column": "working-set change solves",
    "schur_correct": "Schur complement",
    "schur_factor": "Schur complement",
    "add_column": "Schur complement",
    "remove_column": "Schur complement",
    "multipliers": "active-set logic",
    "working_point": "active-set logic",
    "direction": "active-set logic",
    "drop_entry": "active-set logic",
    "add_entry": "active-set logic",
    "refactor": "active-set logic",
    "con_val": "active-set logic",
}


def callgrind_breakdown(path: Path, art_dir: Path, name: str) -> list[tuple[str, float]]:
    """Share of the instructions of one RTI step by part: prepare's sections (the numbered
    comments of the generated <name>_nmpc.c: linearisation, backward recursion, condensing,
    factorisation), the stage function, the QP factorisation and solve, feedback's own work
    and the libc copies/fills the solver calls."""
    by_line, by_fn = _callgrind_self_costs(path)
    src = (Path(art_dir) / f"{name}_nmpc.c").read_text().splitlines()
    marks = {}
    for i, ln in enumerate(src, start=1):
        t = ln.strip()
        for key, label in (
            ("/* 1.", "prepare: linearise loop, defects, gradients"),
            ("/* 2.", "prepare: backward recursion (P_k, W_k)"),
            ("/* 3.", "prepare: condensed Hessian (G propagation)"),
            ("/* 4.", "prepare: factorise call"),
        ):
            if t.startswith(key) and key not in marks:
                marks[key] = (i, label)
        if t.startswith("static void fallback") and "end" not in marks:
            marks["end"] = (i, "")
    parts: dict[str, float] = {}
    keys = [k for k in ("/* 1.", "/* 2.", "/* 3.", "/* 4.", "end") if k in marks]
    if len(keys) == 5:
        bounds = [marks[k][0] for k in keys]
        for (fl, line), ir in by_line.items():
            if fl and fl.endswith(f"{name}_nmpc.c"):
                for j in range(4):
                    if bounds[j] <= line < bounds[j + 1]:
                        lab = marks[keys[j]][1]
                        parts[lab] = parts.get(lab, 0) + ir
    for fn, ir in by_fn.items():
        if fn is None:
            continue
        if fn == f"{name}_casadi_lin":
            parts["stage function (CasADi C, RK4 + Jacobians)"] = (
                parts.get("stage function (CasADi C, RK4 + Jacobians)", 0) + ir
            )
        elif fn == f"{name}_qp_factor" or fn.split(".")[0] == "qp_add_guess":
            lab = "qp_factor (Cholesky, L^-1, the guessed working set)"
            parts[lab] = parts.get(lab, 0) + ir
        elif fn == f"{name}_qp_solve":
            parts["qp_solve (dual active set)"] = parts.get("qp_solve (dual active set)", 0) + ir
        elif fn == f"{name}_nmpc_feedback":
            parts["feedback: recursions, bounds, expansion"] = (
                parts.get("feedback: recursions, bounds, expansion", 0) + ir
            )
        elif fn.startswith(("__memset", "__memcpy", "__memmove", "memset", "memcpy", "memmove")):
            parts["libc memset/memcpy"] = parts.get("libc memset/memcpy", 0) + ir
        elif fn.split(".")[0] in RICCATI_PARTS or fn == f"{name}_qp_prepare":
            lab = "qp (riccati): " + RICCATI_PARTS.get(fn.split(".")[0], "active-set logic")
            parts[lab] = parts.get(lab, 0) + ir
    total = sum(parts.values()) or 1.0
    return sorted(((k, v / total) for k, v in parts.items()), key=lambda kv: -kv[1])


# ---------------------------------------------------------------------------------------------
def run(
    quick: bool = False,
    out_dir="benchmarks/results",
    json_path=None,
    repeats: int | None = None,
    horizons=None,
    log=print,
) -> dict:
    """The whole benchmark; returns the report as a dict (also written to ``out_dir``)."""
    from .. import __version__
    from ..codegen import qp_solver_of
    from ..config import Config, OcpConfig, QpConfig
    from ..pipeline import build, generate
    from ..solver import load
    import casadi as ca

    pin = pin_single_core()
    horizons = tuple(horizons or ((10, 20, 40) if quick else (10, 20, 40, 80)))
    repeats = repeats or (2 if quick else 5)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="nmpcgen_bench_"))
    records, profiles, qp_solvers = [], [], {}
    t_start = time.perf_counter()
    try:
        log(
            f"nmpcgen bench qp: {'quick' if quick else 'full'} run, N = {horizons}, {repeats} repeats, "
            f"CPU {pin['cpu']} of {os.cpu_count()}, work folder {work}"
        )
        build_info = time_cli_build(20, work)
        log(f"  nmpcgen build (N = 20, fresh process and folder, compile included): {build_info['wall_s']:.2f} s")
        for N in horizons:
            cfg = Config(name=f"bench{N}", ocp=OcpConfig(N=N))
            art = build(cfg, out_dir=work / f"bench{N}")
            dcfg = Config(name=f"bench{N}d", ocp=OcpConfig(N=N), qp=QpConfig(solver="dense"))
            dart = generate(dcfg, out_dir=work / f"bench{N}d")
            solver = load(art, raise_on_error=False, threads=1)
            qp_solvers[N] = qp_solver_of(cfg)
            harness = build_harness(cfg, art, work / f"harness{N}", dcfg, dart)
            log(f"  N = {N}: built; harness compiled in {harness.compile_s:.1f} s")
            for sc in SCENARIOS:
                problems = record_closed_loop(solver, cfg, sc, quick)
                t0 = time.perf_counter()
                results = run_harness(harness, problems, work / f"harness{N}", repeats)
                recs = summarize(results, problems, sc, N)
                records += recs
                ours = recs[0]
                log(
                    f"    {sc:<6} {len(problems)} steps (tracking {problems.tracking_mm:.0f} mm, "
                    f"{problems.failures} failed): nmpcgen step median {ours['step_us']['median']:.1f} µs; "
                    + ", ".join(f"{r['solver']} {r['step_us']['median']:.0f} µs" for r in recs[1:5])
                    + f" [{time.perf_counter() - t0:.1f} s]"
                )
                if sc == "circle":
                    prof = profile_step(art, cfg.name, problems, work / f"harness{N}", callgrind=not quick)
                    if prof:
                        profiles.append(prof)
        constrained = constraint_overhead(tuple(n for n in horizons if n in (10, 20)), quick, work, log=log)
        presolve = presolve_effect(tuple(n for n in horizons if n >= 40), quick, work / "presolve", log=log)
        rows = hard_rows_solvers(tuple(n for n in horizons if n <= 40), quick, work / "rows", log=log)
        log("  vehicle models (side by side):")
        models = bench_models(quick, log=log, work=work / "models")
        report = {
            "constraints": constrained,
            "presolve": presolve,
            "hard_rows": rows,
            "models": models,
            "meta": {
                "nmpcgen": __version__,
                "casadi": ca.__version__,
                "python": platform.python_version(),
                "cpu": cpu_model(),
                "cpu_pinned": pin["cpu"],
                "threads": 1,
                "quick": quick,
                "repeats": repeats,
                "compiler_flags": _flags_string(),
                "control_dt": CONTROL_DT,
                "circle_v_avg": CIRCLE_V_AVG,
                "hpipm_options": HPIPM_OPTS,
                "osqp_options": OSQP_OPTS,
                "qrqp_options": QRQP_OPTS,
                "qrqp_mode": "CasADi-generated C, gcc " + " ".join(_flags_list()),
                "hpipm_mode": "CasADi plugin (the casadi wheel's HPIPM), called from C++ (Function::call)",
                "osqp_mode": "CasADi plugin (the casadi wheel's OSQP), called from C++ (FunctionBuffer)",
                "wall_s": time.perf_counter() - t_start,
                "qp_solver": qp_solvers,
            },
            "build": build_info,
            "prepare_profile": profiles,
            "records": records,
        }
        md = render_markdown(report)
        (out_dir / "qp.md").write_text(md)
        write_plot(records, out_dir / "qp.png")
        if json_path:
            Path(json_path).parent.mkdir(parents=True, exist_ok=True)
            Path(json_path).write_text(json.dumps(report, indent=2) + "\n")
        log("")
        log(md)
        return report
    finally:
        if os.environ.get("NMPCGEN_BENCH_KEEP"):
            log(f"kept the work folder {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)


#: The constrained problem of ``nmpcgen bench qp``: tilt + speed + two soft obstacles (4 rows a node)
#: on the circle, where all of them bind at times.
BENCH_CONSTRAINTS = [
    {"kind": "tilt", "max_deg": 30.0},
    {"kind": "speed", "max": 6.0},
    {
        "kind": "sphere",
        "centre": [5.0, 0.0, 1.0],
        "radius": 0.6,
        "soft": True,
        "l1": 1000.0,
        "l2": 10.0,
        "name": "obstacle1",
    },
    {
        "kind": "sphere",
        "centre": [0.0, -5.0, 1.0],
        "radius": 0.6,
        "soft": True,
        "l1": 1000.0,
        "l2": 10.0,
        "name": "obstacle2",
    },
]
CONSTRAINT_TARGET = 2.0  # constrained RTI step / unconstrained RTI step, same run
CONSTRAINTS_TEXT = (
    "Nominal solver with a 30° tilt limit, a 6 m/s speed limit and two soft spheres (radius 0.6 m, "
    "l1 = 1000, l2 = 10) on the circle: 4 rows a node. Both solvers replay the same problems (the "
    "circle flown with the constrained one) in the C profile program, taking turns; step = the median "
    "over the problems of prepare + feedback (prepare and feedback: their own medians), best of the rounds."
)


def _best_of_rounds(variants: dict, problems: Problems, work: Path, rounds: int) -> dict:
    """{key: (artefact, cfg)} timed by the C profile program on the same problems, taking turns for
    ``rounds`` rounds: per key the profile of its best round (smallest median whole step, ``step_us``: the
    median over the problems of prepare + feedback, not the sum of the two medians)."""
    best = dict.fromkeys(variants)
    for _ in range(rounds):
        for key, (art, cfg) in variants.items():
            (work / f"prof_{cfg.name}").mkdir(parents=True, exist_ok=True)
            prof = profile_step(art, cfg.name, problems, work / f"prof_{cfg.name}", callgrind=False)
            if prof is None:
                raise RuntimeError(f"bench: the profile program of {cfg.name} failed")
            if best[key] is None or prof["step_us"] < best[key]["step_us"]:
                best[key] = prof
    return best


def presolve_effect(horizons, quick: bool, work: Path, rounds: int = 3, log=print) -> list[dict]:
    """The nominal Riccati solver with ``qp.presolve`` on and off, timed on the same recorded circle
    problems (flown with the presolve off), taking turns for ``rounds`` rounds."""
    from ..config import Config, OcpConfig, QpConfig
    from ..pipeline import build
    from ..solver import load

    out = []
    for N in horizons:
        arts = {}
        for pre in ("off", "on"):
            cfg = Config(name=f"pre{pre}{N}", ocp=OcpConfig(N=N), qp=QpConfig(solver="riccati", presolve=pre))
            arts[pre] = (build(cfg, out_dir=work / cfg.name), cfg)
        problems = record_closed_loop(
            load(arts["off"][0], raise_on_error=False, threads=1), arts["off"][1], "circle", quick
        )
        best = _best_of_rounds(arts, problems, work, rounds)
        rec = {"N": N, "problems": len(problems), "off": best["off"], "on": best["on"]}
        log(
            f"  presolve N = {N}: feedback {best['off']['feedback_us']:.1f} -> {best['on']['feedback_us']:.1f} µs, "
            f"step {best['off']['step_us']:.1f} -> {best['on']['step_us']:.1f} µs"
        )
        out.append(rec)
    return out


def presolve_table(recs: list[dict]) -> list[str]:
    lines = table(["N", "presolve", "prepare", "feedback", "step", "step / off"], [])
    for r in recs:
        for key in ("off", "on"):
            b = r[key]
            lines.append(
                f"| {r['N']} | {key} | {b['prepare_us']:.1f} µs | {b['feedback_us']:.1f} µs | {b['step_us']:.1f} µs "
                f"| {b['step_us'] / r['off']['step_us']:.2f}x |"
            )
    return lines


def _flight_figures(problems: Problems) -> dict:
    """Max tilt [deg], max speed [m/s] and command alternation (mean |u_k - u_k-1| over mean
    |u_k - u_k-2|: about 0.5 for a smooth command, above 1 where it alternates between two plans at
    every step) of a recorded closed loop."""
    return {
        "max_tilt_deg": float(tilt_deg(problems.x0).max()),
        "max_speed": float(np.linalg.norm(problems.x0[:, 7:10], axis=1).max()),
        "alternation": command_alternation(problems.commands),
    }


#: The unconstrained step against the tree before the constraints (``--before``): now / before, same run.
UNCONSTRAINED_REGRESSION_TARGET = 1.1

_BUILD_IN_TREE = """
import sys
from pathlib import Path
from nmpcgen.config import Config, OcpConfig, QpConfig
from nmpcgen.pipeline import build
try:
    qp = QpConfig(solver="dense")
except TypeError:  # a tree from before qp.solver: the dense solver is the only one
    qp = QpConfig()
build(Config(name=sys.argv[1], ocp=OcpConfig(N=int(sys.argv[2])), qp=qp), out_dir=Path(sys.argv[3]))
"""


def _build_unconstrained_in_tree(tree: Path, name: str, N: int, out: Path) -> Path:
    """The unconstrained nominal dense solver at horizon N, built by the nmpcgen of the source tree
    ``tree`` (a folder with the ``nmpcgen`` and ``templates`` packages, ``git archive REV | tar -x``)
    in a fresh process with that folder first on ``PYTHONPATH`` and as its working directory (``python -c``
    puts the working directory before ``PYTHONPATH``: run from this repository, it would build with this
    tree's nmpcgen)."""
    tree = Path(tree).resolve()
    env = {**os.environ, "PYTHONPATH": str(tree)}
    res = subprocess.run(
        [sys.executable, "-c", _BUILD_IN_TREE, name, str(N), str(Path(out).resolve())],
        capture_output=True,
        text=True,
        env=env,
        cwd=tree,
    )
    if res.returncode != 0:
        raise RuntimeError(f"bench: building {name} with the tree {tree} failed:\n{res.stderr[-3000:]}")
    return out


def constraint_overhead(
    horizons, quick: bool, work: Path, rounds: int = 3, log=print, before: Path | None = None
) -> list[dict]:
    """Whole RTI step (prepare + feedback, medians over the steps, C profile program) of the nominal
    solver with and without :data:`BENCH_CONSTRAINTS`, on the same recorded problems (the circle
    flown with the constrained solver); the two take turns for ``rounds`` rounds, the best round of
    each counts.  Beside them the constrained solver with full RTI steps (``[robust] iterate_step =
    1``), timed on the problems of its own flight (whose plans alternate between two solutions), and
    each flight's tilt, speed and command alternation.  With ``before`` (a source tree), the
    unconstrained solver built by that tree takes its turns too: the regression check."""
    import dataclasses

    from ..config import Config, OcpConfig, QpConfig
    from ..pipeline import build
    from ..solver import load

    out = []
    for N in horizons:
        # the same QP solver on both sides (auto takes dense with soft rows): the overhead of the rows
        free_cfg = Config(name=f"cfree{N}", ocp=OcpConfig(N=N), qp=QpConfig(solver="dense"))
        con_cfg = Config(name=f"ccon{N}", ocp=OcpConfig(N=N), constraints=BENCH_CONSTRAINTS)
        full_cfg = dataclasses.replace(
            con_cfg, name=f"cfull{N}", robust=dataclasses.replace(con_cfg.robust, iterate_step=1.0)
        )
        arts = {
            k: build(c, out_dir=work / c.name) for k, c in (("free", free_cfg), ("con", con_cfg), ("full", full_cfg))
        }
        con = load(arts["con"], raise_on_error=False, threads=1)
        problems = record_closed_loop(con, con_cfg, "circle", quick)
        act = int(sum(np.count_nonzero(v["values"]) for v in con.active_constraints().values()))
        full_problems = record_closed_loop(
            load(arts["full"], raise_on_error=False, threads=1), full_cfg, "circle", quick
        )
        variants = {"free": (arts["free"], free_cfg), "con": (arts["con"], con_cfg)}
        if before is not None:
            before_cfg = dataclasses.replace(free_cfg, name=f"cbefore{N}")
            variants["before"] = (
                _build_unconstrained_in_tree(before, before_cfg.name, N, work / before_cfg.name),
                before_cfg,
            )
        best = _best_of_rounds(variants, problems, work, rounds)
        best_full = _best_of_rounds({"full": (arts["full"], full_cfg)}, full_problems, work, rounds)["full"]
        ratio = best["con"]["step_us"] / best["free"]["step_us"]
        rec = {
            "N": N,
            "problems": len(problems),
            "failures": problems.failures,
            "tracking_mm": problems.tracking_mm,
            "rows": con.ng,
            "slacks": con.ns,
            "iterate_step": con_cfg.robust.iterate_step_for(True),
            "active_rows_last_step": act,
            "unconstrained": best["free"],
            "constrained": best["con"],
            "flight": _flight_figures(problems),
            "full_step": {
                "profile": best_full,
                "failures": full_problems.failures,
                "tracking_mm": full_problems.tracking_mm,
                "flight": _flight_figures(full_problems),
                "ratio": best_full["step_us"] / best["free"]["step_us"],
            },
            "ratio": ratio,
            "target": CONSTRAINT_TARGET,
            "met": ratio <= CONSTRAINT_TARGET,
        }
        if before is not None:
            reg = best["free"]["step_us"] / best["before"]["step_us"]
            rec["before"] = {
                "tree": Path(before).name,
                "profile": best["before"],
                "ratio": reg,
                "target": UNCONSTRAINED_REGRESSION_TARGET,
                "met": reg <= UNCONSTRAINED_REGRESSION_TARGET,
            }
            log(
                f"  unconstrained N = {N}: {best['free']['step_us']:.1f} µs now, {best['before']['step_us']:.1f} µs before"
            )
        log(
            f"  constraints N = {N}: {con.ng} rows ({con.ns} soft), step {best['con']['step_us']:.1f} µs vs "
            f"unconstrained {best['free']['step_us']:.1f} µs: {ratio:.2f}x (target <= {CONSTRAINT_TARGET:g}x), "
            f"{problems.failures} failed steps; full RTI steps: {best_full['step_us']:.1f} µs "
            f"({rec['full_step']['ratio']:.2f}x), command alternation {rec['full_step']['flight']['alternation']:.2f} "
            f"against {rec['flight']['alternation']:.2f}"
        )
        out.append(rec)
    return out


def constraints_table(recs: list[dict]) -> list[str]:
    lines = table(
        ["N", "rows (soft)", "unconstrained step", "prepare / feedback", "constrained step", "prepare / feedback"]
        + ["ratio", "target"],
        [],
    )
    for r in recs:
        f, c = r["unconstrained"], r["constrained"]
        lines.append(
            f"| {r['N']} | {r['rows']} ({r['slacks']}) | {f['step_us']:.1f} µs | {f['prepare_us']:.1f} / "
            f"{f['feedback_us']:.1f} | {c['step_us']:.1f} µs | {c['prepare_us']:.1f} / {c['feedback_us']:.1f} "
            f"| {r['ratio']:.2f}x | <= {r['target']:g}x {'met' if r['met'] else 'MISSED'} |"
        )
    if recs and "before" in recs[0]:
        lines += [
            "",
            f"The unconstrained step against an older source tree (`--before {recs[0]['before']['tree']}`): the "
            "same dense solver without rows, built by that tree, taking its turns on the same problems:",
            "",
        ]
        lines += table(["N", "before", "now", "now / before", "target"], [])
        for r in recs:
            b = r["before"]
            lines.append(
                f"| {r['N']} | {b['profile']['step_us']:.1f} µs | {r['unconstrained']['step_us']:.1f} µs | "
                f"{b['ratio']:.2f}x | <= {b['target']:g}x {'met' if b['met'] else 'MISSED'} |"
            )
    if recs and "full_step" in recs[0]:
        lines += [
            "",
            "The constrained flights, with the default iterate step (0.4 of each QP step into the iterate, the "
            "whole step into the command) and with full RTI steps (`[robust] iterate_step = 1`; its step "
            "timed on the problems of its own flight). Alternation: mean |u_k - u_k-1| over mean |u_k - u_k-2| "
            "of the commands, about 0.5 when smooth, above 1 when they alternate between two plans.",
            "",
        ]
        lines += table(
            [
                "N",
                "iterate step",
                "step",
                "step / unconstrained",
                "max tilt",
                "max speed",
                "alternation",
                "failed steps",
            ],
            [],
        )
        for r in recs:
            fs = r["full_step"]
            for label, step, ratio, fl, fails in (
                (f"{r['iterate_step']:g}", r["constrained"]["step_us"], r["ratio"], r["flight"], r["failures"]),
                ("1 (full)", fs["profile"]["step_us"], fs["ratio"], fs["flight"], fs["failures"]),
            ):
                lines.append(
                    f"| {r['N']} | {label} | {step:.1f} µs | {ratio:.2f}x | {fl['max_tilt_deg']:.2f}° | "
                    f"{fl['max_speed']:.2f} m/s | {fl['alternation']:.2f} | {fails} |"
                )
    return lines


#: Hard rows for the solver comparison: a floor that never binds, and a tilt and a speed limit that
#: bind on the circle (its reference needs about 36° and 7 m/s).
HARD_ROWS = {
    "floor (never binds)": [{"kind": "state", "states": ["pz"], "min": [-50.0], "name": "floor"}],
    "tilt 30° + speed 6 m/s": [{"kind": "tilt", "max_deg": 30.0}, {"kind": "speed", "max": 6.0}],
}


def hard_rows_solvers(horizons, quick: bool, work: Path, rounds: int = 3, log=print) -> list[dict]:
    """The dense and the Riccati solver (and the Riccati solver without rows) on hard constraint rows
    (:data:`HARD_ROWS`), timed by the C profile program on the same recorded problems (the circle
    flown with the Riccati solver), taking turns for ``rounds`` rounds: what ``qp.solver = "auto"``
    chooses for hard rows rests on this."""
    from ..config import Config, OcpConfig, QpConfig
    from ..pipeline import build
    from ..solver import load

    out = []
    for N in horizons:
        for i, (label, cons) in enumerate(HARD_ROWS.items()):
            arts = {}
            for key, solver, rows in (("riccati", "riccati", cons), ("dense", "dense", cons), ("free", "riccati", [])):
                cfg = Config(name=f"hr{i}{key}{N}", ocp=OcpConfig(N=N), qp=QpConfig(solver=solver), constraints=rows)
                arts[key] = (build(cfg, out_dir=work / cfg.name), cfg)
            lead = load(arts["riccati"][0], raise_on_error=False, threads=1)
            problems = record_closed_loop(lead, arts["riccati"][1], "circle", quick)
            best = _best_of_rounds(arts, problems, work, rounds)
            ratio = best["riccati"]["step_us"] / best["dense"]["step_us"]
            rec = {
                "N": N,
                "rows": label,
                "problems": len(problems),
                "failures": problems.failures,
                "tracking_mm": problems.tracking_mm,
                "dense": best["dense"],
                "riccati": best["riccati"],
                "riccati_without_rows": best["free"],
                "riccati_over_dense": ratio,
            }
            log(
                f"  hard rows N = {N}, {label}: riccati {best['riccati']['step_us']:.1f} µs, dense "
                f"{best['dense']['step_us']:.1f} µs ({ratio:.2f}x), riccati without rows {best['free']['step_us']:.1f} µs"
            )
            out.append(rec)
    return out


def hard_rows_table(recs: list[dict]) -> list[str]:
    lines = table(
        ["N", "hard rows", "dense step", "riccati step", "riccati / dense", "riccati, no rows", "failed steps"], []
    )
    for r in recs:
        lines.append(
            f"| {r['N']} | {r['rows']} | {r['dense']['step_us']:.1f} µs | {r['riccati']['step_us']:.1f} µs "
            f"| {r['riccati_over_dense']:.2f}x | {r['riccati_without_rows']['step_us']:.1f} µs | {r['failures']} |"
        )
    return lines


HARD_ROWS_TEXT = (
    "Hard rows on the circle, the dense and the Riccati solver side by side (and the Riccati solver without the "
    "rows) on the same recorded problems (the circle flown with the Riccati solver) in the C profile program, "
    "taking turns; step = the median over the problems of prepare + feedback, best of the rounds. "
    '`qp.solver = "auto"` takes the Riccati solver for hard rows above N = 4 on this measurement.'
)


def _flags_list() -> list[str]:
    from ..build import DEFAULT_CFLAGS, _arch_flags

    return [*DEFAULT_CFLAGS, *_arch_flags()]


def _flags_string() -> str:
    return " ".join(_flags_list())


def _quality_notes(records: list[dict]) -> list[str]:
    """Sentences on solvers that failed or returned another solution than nmpcgen's."""
    notes = []
    for name in SOLVERS[1:]:
        rs = [r for r in records if r["solver"] == name]
        if not rs:
            continue
        off = sum(r["off_1e-4"] for r in rs)
        fail = sum(r["failures"] for r in rs)
        steps = sum(r["problems"] for r in rs)
        if off or fail:
            worst = max(rs, key=lambda r: r["max_du_diff"])
            notes.append(
                f"{name}: {fail} of {steps} steps reported no success, {off} differ from nmpcgen's "
                f"input increments by more than 1e-4 (worst {worst['max_du_diff']:.2g}, "
                f"{worst['scenario']} N = {worst['N']})."
            )
    return ["", "Solution quality: " + " ".join(notes)] if notes else []


# ---------------------------------------------------------------------------------------------
# Vehicle models: the step of the model variants side by side

#: (label, config changes, build options) of the variants; "compiled-in" is the code path before
#: run-time weights and bounds existed (tunable=False), the baseline of the no-regression target.
MODEL_VARIANTS = (
    ("quadrotor, weights compiled in", {}, {"tunable": False}),
    ("quadrotor", {}, {}),
    ("quadrotor, runtime mass + f_ext", {"parameters": {"runtime": ["mass", "f_ext"]}}, {}),
    ("quadrotor_ctbr", {"model": "quadrotor_ctbr"}, {}),
)


def bench_models(quick: bool = False, horizons=(10, 20), log=print, work: Path | None = None) -> dict:
    """Whole RTI step (C prepare + feedback, timed around the calls) of every :data:`MODEL_VARIANTS`
    entry on the same closed loop (the 5 m circle at 2 m/s with eval's ``"zero_rate"`` heading in
    the simplified simulator; the CTBR model in its CTBR mode), the variants taking turns round after round; per variant the median
    over all steps, and per pair the median of the per-round ratios."""
    from ..config import from_dict
    from ..lab.experiment import fly, reference_window
    from ..pipeline import build
    from ..lab.sim import CtbrSim, SimplifiedSim
    from ..solver import load
    from ..lab import trajectories as tr

    pin_single_core()
    rounds = 3 if quick else 7
    duration = 2.0 if quick else 5.0
    own = work is None
    work = Path(tempfile.mkdtemp(prefix="nmpcgen_models_")) if own else Path(work)
    out = {"rounds": rounds, "duration_s": duration, "rows": []}
    try:
        for N in horizons:
            solvers = []
            for label, changes, opts in MODEL_VARIANTS:
                if changes.get("model") == "quadrotor_ctbr" and N != 10:
                    continue
                data = {"name": f"m{len(solvers)}n{N}", "ocp": {"N": N}, **changes}
                cfg = from_dict(data)
                art = build(cfg, out_dir=work / data["name"], **opts)
                solvers.append((label, cfg, load(art, raise_on_error=False, threads=1)))
            times = {label: [] for label, _, _ in solvers}
            per_round = {label: [] for label, _, _ in solvers}
            # each variant's closed loop is flown once and recorded (states, reference windows); the
            # rounds replay the recordings, so that no plant runs between the timed calls (the CTBR
            # plant's 1 kHz Python rate loop between steps cost the CTBR solver about 9 µs of cold
            # caches per step, 41 against 32 µs of prepare in the closed loop, 26 against 30 µs replayed)
            recorded = {}
            for label, cfg, s in solvers:
                if cfg.model == "quadrotor_ctbr":
                    tau = cfg.ctbr.rate_time_constant
                    plant = CtbrSim(cfg.airframe, tau, seed=0)
                    traj = tr.CtbrReference(
                        tr.circle(v_avg=2.0, airframe=cfg.airframe, heading="zero_rate"), rate_time_constant=tau
                    )
                else:
                    plant = SimplifiedSim(cfg.airframe, seed=0)
                    traj = tr.circle(v_avg=2.0, airframe=cfg.airframe, heading="zero_rate")
                f = fly(s, plant, traj, duration=duration)
                windows = [reference_window(traj, t, s.dt, s.N) for t in f.t]
                recorded[label] = (f.x, windows)
            for r in range(rounds):
                for label, cfg, s in solvers:
                    xs, windows = recorded[label]
                    s.reset(xs[0])
                    step = np.empty(len(windows))
                    for k, yref in enumerate(windows):
                        s.set_reference(yref)
                        s.prepare()
                        s.feedback(xs[k])
                        step[k] = s.timings["prepare_us"] + s.timings["feedback_us"]
                    times[label].append(step)
                    per_round[label].append(float(np.median(step)))
            base = solvers[0][0]
            for label, cfg, s in solvers:
                allt = np.concatenate(times[label])
                ratio = float(np.median(np.array(per_round[label]) / np.array(per_round[base])))
                row = {
                    "N": N,
                    "variant": label,
                    "nx": cfg.nx,
                    "nu": cfg.nu,
                    "npar": cfg.npar,
                    "step_median_us": float(np.median(allt)),
                    "step_p90_us": float(np.percentile(allt, 90)),
                    "ratio_to_compiled_in": ratio,
                }
                out["rows"].append(row)
                log(
                    f"  models N = {N}: {label:<34} step median {row['step_median_us']:.1f} µs "
                    f"(p90 {row['step_p90_us']:.1f}), x{ratio:.3f} of '{base}'"
                )
    finally:
        if own:
            shutil.rmtree(work, ignore_errors=True)
    return out


def models_markdown(models: dict) -> list[str]:
    rows = models["rows"]
    lines = [
        "## Vehicle models",
        "",
        f"Whole RTI step (prepare + feedback, C) on the 5 m circle at 2 m/s (heading zero_rate) in the simplified simulator "
        f"({models['duration_s']:g} s at 50 Hz; each variant's closed loop flown once and recorded, then replayed "
        f"without the plant between the calls), {models['rounds']} rounds with the variants taking turns; "
        "medians over all steps; the ratio is the median of the per-round ratios to the variant with the "
        "weights compiled in (the code path before run-time weights and bounds).",
        "",
        "| N | variant | nx | nu | run-time parameters | step median (µs) | p90 (µs) | ratio |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['N']} | {r['variant']} | {r['nx']} | {r['nu']} | {r['npar']} | "
            f"{r['step_median_us']:.1f} | {r['step_p90_us']:.1f} | {r['ratio_to_compiled_in']:.3f} |"
        )
    get = {(r["N"], r["variant"]): r for r in rows}
    lines += ["", "Targets:"]
    for N in sorted({r["N"] for r in rows}):
        q = get.get((N, "quadrotor"))
        if q:
            lines.append(
                f"- N = {N}: nominal quadrotor within 10 % of the compiled-in path: x{q['ratio_to_compiled_in']:.3f} "
                f"({'met' if q['ratio_to_compiled_in'] <= 1.10 else 'NOT met'})"
            )
        p = get.get((N, "quadrotor, runtime mass + f_ext"))
        if q and p:
            extra = p["ratio_to_compiled_in"] / q["ratio_to_compiled_in"] - 1
            lines.append(
                f"- N = {N}: run-time parameters cost {100 * extra:+.1f} % of the step "
                f"({'met' if extra <= 0.05 else 'NOT met'}, target <= 5 %)"
            )
    c, q = get.get((10, "quadrotor_ctbr")), get.get((10, "quadrotor"))
    if c and q:
        lines.append(
            f"- N = 10: CTBR step {c['step_median_us']:.1f} µs vs rotor-thrust {q['step_median_us']:.1f} µs "
            f"({'met' if c['step_median_us'] <= q['step_median_us'] else 'NOT met'}, target <=)"
        )
    return lines


def render_markdown(report: dict) -> str:
    m, b, records = report["meta"], report["build"], report["records"]
    lines = [
        "# RTI step: nmpcgen against CasADi QP solvers",
        "",
        f"`nmpcgen bench qp{' --quick' if m['quick'] else ''}`; nmpcgen {m['nmpcgen']}, CasADi {m['casadi']}, "
        f"Python {m['python']}; {m['cpu']}, pinned to CPU {m['cpu_pinned']}, one thread; C compiled with "
        f"`{m['compiler_flags']}`; {m['repeats']} replays per sequence, solvers taking turns (per step the "
        f"best of the replays, then median / p99 over the steps); "
        f"run took {m['wall_s']:.0f} s.",
        "",
        "Problems: closed loops at 50 Hz with the nmpcgen solver in the simplified simulator (drag and "
        f"noise): `hover` holds (0, 0, 1); `circle` flies the 5 m circle at {m['circle_v_avg']:g} m/s average "
        "speed. Every solver is timed on the same recorded sequence of iterates, references and states. "
        "Times in µs. See benchmarks/README.md for the columns. `nmpcgen` is the default generated solver "
        "(qp.solver = auto: "
        + ", ".join(f"N = {n}: {v}" for n, v in sorted((int(k), v) for k, v in m.get("qp_solver", {}).items()))
        + f"); `{DENSE_ROW}` the same problem with qp.solver = dense (condensing and the dense dual active set).",
        "",
        "## Targets",
        "",
        *targets_table(records),
        "",
        "## Results",
        "",
        *results_table(records),
        "",
        f"qrqp: {m['qrqp_mode']}. HPIPM: {m['hpipm_mode']}. OSQP: {m['osqp_mode']}. "
        f"HPIPM options {m['hpipm_options']}; OSQP options {m['osqp_options']}.",
        *_quality_notes(records),
        "",
        "## Build time",
        "",
        f"`nmpcgen build` of the default config at N = {b['N']} (a fresh process and output folder, so code "
        f"generation, the C compile and the Python module are all included): **{b['wall_s']:.2f} s** wall "
        f"({b['c_kib']:.0f} KiB of C). CLI output: `{b['cli_output']}`",
    ]
    if report.get("prepare_profile"):
        lines += [
            "",
            "## Where the time goes (nmpcgen, circle problems)",
            "",
            "Medians from a separate C profile program on the same problems; the stage function is "
            "timed alone, called N times as prepare does.",
            "",
            "| N | stage function x N (linearisation) | whole prepare | rest of prepare (the QP's preparation: "
            "condensing and factorisation, or the Riccati factorisation; warm working set) | feedback |",
            "|---|---|---|---|---|",
        ]
        for p in report["prepare_profile"]:
            lines.append(
                f"| {p['N']} | {p['linearise_us']:.1f} µs | {p['prepare_us']:.1f} µs | "
                f"{p['prepare_us'] - p['linearise_us']:.1f} µs | {p['feedback_us']:.1f} µs |"
            )
        cg = [p for p in report["prepare_profile"] if p.get("callgrind")]
        if cg:
            lines += [
                "",
                "callgrind (valgrind; the same C built with `-O3 -march=x86-64-v3`, since valgrind "
                "does not decode AVX-512): share of the instructions of prepare + feedback over the "
                "first 40 circle problems, by part (prepare's own loops split at the numbered "
                "comments of the generated C):",
                "",
            ]
            for p in cg:
                lines.append(
                    f"- N = {p['N']}: "
                    + ", ".join(f"`{fn}` {100 * sh:.0f}%" for fn, sh in p["callgrind"] if sh >= 0.005)
                )
    if report.get("constraints"):
        lines += [
            "",
            "## Constraints",
            "",
            CONSTRAINTS_TEXT,
            "",
            *constraints_table(report["constraints"]),
        ]
    if report.get("hard_rows"):
        lines += ["", "## Hard rows: dense or Riccati", "", HARD_ROWS_TEXT, "", *hard_rows_table(report["hard_rows"])]
    if report.get("presolve"):
        lines += [
            "",
            "## Pre-solve",
            "",
            'The Riccati solver with `qp.presolve` off and on (`"auto"` is on from N = 40) on the same '
            "recorded circle problems in the C profile program, taking turns; medians (step: of prepare + "
            "feedback per problem, which is not the sum of the two medians: the work moves between them), "
            "best of the rounds. "
            "With it prepare solves for node 0 of the iterate (dx0 = 0) when the last QP changed its working "
            "set, and feedback starts from that working set.",
            "",
            *presolve_table(report["presolve"]),
        ]
    if report.get("models"):
        lines += ["", *models_markdown(report["models"])]
    track = [r for r in records if r["solver"] == PY_ROW]
    if track:
        lines += [
            "",
            "Closed-loop tracking of the recorded flights (mean position error): "
            + ", ".join(f"{r['scenario']} N = {r['N']}: {r['tracking_mm']:.0f} mm" for r in track)
            + ".",
        ]
    return "\n".join(lines) + "\n"


def _partial_report(args, stem: str, title: str, body: list, data) -> int:
    """Write one section's report (``--models-only``, ``--rows-only``, ``--constraints-only``): ``<out>/<stem>.md``, the JSON
    with ``--json``, and print it."""
    md = "\n".join([title, "", *body]) + "\n"
    out = Path(args.out or "benchmarks/results")
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.md").write_text(md)
    if args.json:
        Path(args.json).write_text(json.dumps(data, indent=2) + "\n")
    print(md)
    return 0


def _pinned_section(args, stem: str, title: str, text: str, to_table, measure) -> int:
    """``--constraints-only``, ``--rows-only``: ``measure(work)`` on one pinned core in a temporary work
    folder, then its report (the command, version, CPU and core; ``text``; ``to_table`` of the records)."""
    from .. import __version__

    pin = pin_single_core()
    with tempfile.TemporaryDirectory(prefix=f"nmpcgen_{stem}_") as tmp:
        recs = measure(Path(tmp))
    before = f" --before {Path(args.before).name}" if getattr(args, "before", None) else ""
    head = (
        f"`nmpcgen bench qp --{stem}-only{' --quick' if args.quick else ''}{before}`; nmpcgen {__version__}, "
        f"{cpu_model()}, one thread (CPU {pin['cpu']})."
    )
    return _partial_report(args, stem, title, [head, "", text, "", *to_table(recs)], recs)


def main(args) -> int:
    """Entry point of ``nmpcgen bench``: ``args.what`` ('qp'), ``args.quick``, ``args.json``,
    ``args.out``."""
    if getattr(args, "what", "qp") != "qp":
        from ..errors import ConfigError

        raise ConfigError(f"bench: unknown benchmark {args.what!r}; expected 'qp'")
    if getattr(args, "models_only", False):
        models = bench_models(bool(args.quick))
        head = f"`nmpcgen bench qp --models-only{' --quick' if args.quick else ''}`; {cpu_model()}, one thread."
        return _partial_report(
            args, "models", "# RTI step of the vehicle models", [head, "", *models_markdown(models)], models
        )
    before = getattr(args, "before", None)
    if before is not None:
        from ..errors import ConfigError

        if not getattr(args, "constraints_only", False):
            raise ConfigError("bench: --before applies to bench qp --constraints-only")
        if not (Path(before) / "nmpcgen" / "__init__.py").is_file() or not (Path(before) / "templates").is_dir():
            raise ConfigError(
                f"bench --before: {before} is not an nmpcgen source tree (expected a folder with the nmpcgen "
                "and templates packages, e.g. git archive REV | tar -x -C DIR)"
            )
    if getattr(args, "constraints_only", False):
        return _pinned_section(
            args,
            "constraints",
            "# Constraint rows: the RTI step",
            CONSTRAINTS_TEXT,
            constraints_table,
            lambda work: constraint_overhead(
                (10, 20), bool(args.quick), work, rounds=3 if args.quick else 7, before=before
            ),
        )
    if getattr(args, "rows_only", False):
        return _pinned_section(
            args,
            "rows",
            "# Hard constraint rows: dense or Riccati",
            HARD_ROWS_TEXT,
            hard_rows_table,
            lambda work: hard_rows_solvers((10, 20) if args.quick else (10, 20, 40), bool(args.quick), work),
        )
    run(quick=bool(args.quick), out_dir=args.out or "benchmarks/results", json_path=args.json)
    return 0
