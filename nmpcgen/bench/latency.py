"""Step-time tails of a generated solver for the soak benchmark (``python -m nmpcgen.soak --latency``): the
C control loop, the Python runtime and the first steps after ``nmpcgen.load``, with and without an added CPU
load.  What each measurement does: benchmarks/README.md.
"""

from __future__ import annotations

import contextlib
import gc
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..templating import render_template


def stats(times_us) -> dict:
    t = np.asarray(times_us, dtype=np.float64)
    p50 = float(np.percentile(t, 50))
    p99 = float(np.percentile(t, 99))
    return {
        "n": int(t.size),
        "p50_us": p50,
        "p99_us": p99,
        "p999_us": float(np.percentile(t, 99.9)),
        "max_us": float(t.max()),
        "p99_over_p50": p99 / p50,
    }


def loadavg() -> float:
    with contextlib.suppress(OSError):
        return float(os.getloadavg()[0])
    return float("nan")


@contextlib.contextmanager
def competing_load(k: int):
    """``k`` busy processes (pure-Python spin loops) for the duration of the block; ended by their ids."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(max(0, k))]
    try:
        time.sleep(0.5 if procs else 0.0)
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


def build_c_loop(art_dir: Path, work: Path) -> tuple[Path, Path]:
    """Compile the harness against the artefact's sources; returns (executable, binary vectors)."""
    from .. import deploy
    from ..solver import read_manifest

    man = read_manifest(art_dir)
    name, d = man["name"], man["dims"]
    nslot = man["residual"]["nslot"] if man.get("residual") else 0
    flight = deploy.parse_vectors(art_dir / deploy.VECTORS, d["N"], nslot, d["nx"], d["nu"])
    work.mkdir(parents=True, exist_ok=True)
    vec = work / "vectors.bin"
    with open(vec, "wb") as f:
        f.write(struct.pack("ii", flight.steps, 0))
        parts = [flight.x_init]
        for t in range(flight.steps):
            parts += [flight.yref[t].ravel(), flight.slots[t].ravel(), flight.x0[t]]
        np.concatenate(parts).astype(np.float64).tofile(f)
    src = work / "soak_loop.c"
    src.write_text(render_template("bench/latency_harness.c.j2", p=name, P=name.upper()))
    exe = work / "soak_loop"
    from ..build import MODULE_FP_FLAGS, _arch_flags, compiler

    cmd = [
        compiler(),
        "-std=c99",
        "-O3",
        *MODULE_FP_FLAGS,
        *_arch_flags(),
        f"-I{art_dir}",
        str(src),
        *[str(art_dir / s) for s in man["sources"]],
        "-o",
        str(exe),
        "-lm",
    ]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return exe, vec


def rt_prefix(cpu: int, priority: int = 10) -> list[str] | None:
    """``chrt -f PRIORITY taskset -c CPU`` when both tools exist and SCHED_FIFO is permitted, else None."""
    if not (shutil.which("chrt") and shutil.which("taskset")):
        return None
    ok = subprocess.run(["chrt", "-f", str(priority), "true"], capture_output=True).returncode == 0
    return ["chrt", "-f", str(priority), "taskset", "-c", str(cpu)] if ok else None


def c_loop(exe: Path, vec: Path, steps: int, prefix: list[str] | None = None) -> np.ndarray:
    out = exe.with_suffix(".times")
    subprocess.run([*(prefix or []), str(exe), str(vec), str(steps), str(out)], check=True, timeout=600)
    return np.fromfile(out, dtype=np.float64)


def python_loop(solver, steps: int, seed: int = 0, realtime: bool = False, rt_cpu: int | None = None) -> dict:
    """Closed loop through the Python runtime; returns step times (us) and the top-1 % attribution.
    ``realtime``: ``gc.freeze()`` first, then the collector off for the loop (on again after).
    ``rt_cpu``: the loop inside :func:`nmpcgen.realtime.realtime` on that CPU (SCHED_FIFO 10)."""
    if rt_cpu is not None:
        from ..realtime import realtime as rt

        with rt(cpu=rt_cpu, priority=10, threads=1, gc_off=False) as applied:
            out = python_loop(solver, steps, seed, realtime=True)
        out["applied"] = applied
        return out
    from ..config import Config
    from ..lab.sim import SimplifiedSim

    cfg = Config(name=solver.name)
    plant = SimplifiedSim(cfg.airframe, seed=seed)
    rng = np.random.default_rng(seed)
    x = np.zeros(13)
    x[2] = x[3] = 1.0
    solver.reset(x)
    yref = np.zeros((solver.N + 1, solver.ny))
    yref[:, 2] = 1.0
    yref[:, 3] = 1.0
    yref[:, 13:] = cfg.airframe.hover_thrust
    times = np.empty(steps)
    phases = np.empty((steps, 4))
    gc_in_step = np.zeros(steps, dtype=bool)
    gc_events = []
    cb = lambda phase, info: gc_events.append(phase)  # noqa: E731
    gc.callbacks.append(cb)
    was_enabled = gc.isenabled()
    if realtime:
        gc.collect()
        gc.freeze()
        gc.disable()
    try:
        for i in range(steps):
            if i % 200 == 0:
                yref[:, 0:3] = np.clip(yref[0, 0:3] + rng.normal(0, 0.5, 3), [-3, -3, 0.5], [3, 3, 3])
            n_gc = len(gc_events)
            t0 = time.perf_counter_ns()
            solver.set_reference(yref)
            t1 = time.perf_counter_ns()
            solver.prepare()
            u = solver.feedback(x)
            t2 = time.perf_counter_ns()
            times[i] = (t2 - t0) * 1e-3
            tm = solver.timings
            phases[i] = ((t1 - t0) * 1e-3, tm["network_us"], tm["prepare_us"], tm["feedback_us"])
            gc_in_step[i] = len(gc_events) > n_gc
            x = plant.step(x, u, 0.02)
            x[7:10] += rng.normal(0, 0.02, 3)
    finally:
        gc.callbacks.remove(cb)
        if realtime:
            gc.unfreeze()
        if was_enabled:
            gc.enable()
    cut = np.percentile(times, 99)
    top = times > cut
    med = np.median(phases, axis=0)
    excess = phases[top] - med
    names = ["reference", "network", "prepare", "feedback"]
    blame = {n: 0 for n in names + ["gc"]}
    for j, row in enumerate(np.flatnonzero(top)):
        blame["gc" if gc_in_step[row] else names[int(np.argmax(excess[j]))]] += 1
    return {
        "times": times,
        "top1_blame": blame,
        "gc_steps": int(gc_in_step.sum()),
        "phase_p50_us": dict(zip(names, map(float, med))),
        "phase_p99_us": dict(zip(names, map(float, np.percentile(phases, 99, axis=0)))),
    }


FIRST_STEP_CHILD = r"""
import json, sys, time
import numpy as np
import torch
torch.set_num_threads(1)
import nmpcgen
art, warm = sys.argv[1], sys.argv[2] == "1"
t0 = time.perf_counter()
s = nmpcgen.load(art, warmup=warm, threads=1)
load_ms = (time.perf_counter() - t0) * 1e3
x = np.zeros(s.nx); x[2] = 1.0; x[3] = 1.0
y = np.zeros((s.N + 1, s.ny)); y[:, 2] = 1.0; y[:, 3] = 1.0; y[:, s.nx:] = 0.1226
s.reset(x)
out = []
for i in range(300):
    t = time.perf_counter_ns()
    s.set_reference(y); s.prepare(); s.feedback(x); s.shift()
    out.append((time.perf_counter_ns() - t) * 1e-3)
print(json.dumps({"load_ms": load_ms, "warmup_ms": s.warmup_ms, "steps_us": out}))
"""


def first_steps(art_dir: Path, warmup: bool, repeats: int = 3) -> dict:
    """The first control steps after ``load`` in fresh processes: per repeat the first three steps and
    the median of steps 100-300; the figures are the medians over the repeats."""
    runs = []
    for _ in range(repeats):
        r = subprocess.run(
            [sys.executable, "-c", FIRST_STEP_CHILD, str(art_dir), "1" if warmup else "0"],
            capture_output=True,
            text=True,
            check=True,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
        runs.append(json.loads(r.stdout.strip().splitlines()[-1]))
    steps = np.array([r["steps_us"] for r in runs])
    return {
        "warmup": warmup,
        "repeats": repeats,
        "load_ms": float(np.median([r["load_ms"] for r in runs])),
        "warmup_ms": float(np.median([r["warmup_ms"] for r in runs])),
        "step1_us": float(np.median(steps[:, 0])),
        "step2_us": float(np.median(steps[:, 1])),
        "step3_us": float(np.median(steps[:, 2])),
        "median_us": float(np.median(steps[:, 100:])),
        "step1_over_median": float(np.median(steps[:, 0]) / np.median(steps[:, 100:])),
    }


def run(
    art_dir, steps: int = 10_000, load: int = 2, work=None, pin: int | None = None, py_steps: int | None = None
) -> dict:
    """All three measurements on the artefact ``art_dir`` (built with test vectors).  ``pin``: the CPU
    of the real-time rows (default: the last one this process may use); ``py_steps``: steps of the
    Python rows (default ``steps``)."""
    from ..solver import load as load_solver

    art_dir = Path(art_dir)
    work = Path(work or tempfile.mkdtemp(prefix="nmpcgen-latency-"))
    py_steps = py_steps or steps
    cpu = max(os.sched_getaffinity(0)) if pin is None else pin
    exe, vec = build_c_loop(art_dir, work / "c")
    prefix = rt_prefix(cpu)
    rows = []
    first = [first_steps(art_dir, False), first_steps(art_dir, True)]
    solver = load_solver(art_dir, raise_on_error=False, threads=1)
    c_loop(exe, vec, min(steps, 2000))  # warm the caches and the CPU's clock
    python_loop(solver, min(py_steps, 500))
    for k in (0, load):
        with competing_load(k):
            c_variants = [("example loop", None)] + ([(f"example loop, {' '.join(prefix)}", prefix)] if prefix else [])
            for variant, pre in c_variants:
                la0 = loadavg()
                rows.append(
                    {
                        "loop": "C",
                        "variant": variant,
                        "added_load": k,
                        "loadavg": la0,
                        **stats(c_loop(exe, vec, steps, pre)),
                    }
                )
            for variant, kw in (
                ("gc as is", {}),
                ("gc.freeze + gc off", {"realtime": True}),
                (f"nmpcgen.realtime(cpu={cpu}, priority=10)", {"rt_cpu": cpu}),
            ):
                la0 = loadavg()
                r = python_loop(solver, py_steps, **kw)
                rows.append(
                    {
                        "loop": "Python",
                        "variant": variant,
                        "added_load": k,
                        "loadavg": la0,
                        **stats(r["times"]),
                        "gc_steps": r["gc_steps"],
                        "top1_blame": r["top1_blame"],
                        "phase_p50_us": r["phase_p50_us"],
                        "phase_p99_us": r["phase_p99_us"],
                        **({"applied": r["applied"]} if "applied" in r else {}),
                    }
                )
    return {
        "steps": steps,
        "py_steps": py_steps,
        "added_load_processes": load,
        "cpus": os.cpu_count(),
        "rt_cpu": cpu,
        "rows": rows,
        "first_steps": first,
    }


def table(res: dict) -> str:
    """Markdown tables of :func:`run`'s result."""
    lines = [
        "| loop | variant | added load | load avg | p50 us | p99 us | p99.9 us | max us | p99/p50 | top-1 % blame |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        blame = ", ".join(f"{k} {v}" for k, v in r.get("top1_blame", {}).items() if v) or "-"
        lines.append(
            f"| {r['loop']} | {r['variant']} | {r['added_load']} busy | {r['loadavg']:.1f} | "
            f"{r['p50_us']:.1f} | {r['p99_us']:.1f} | {r['p999_us']:.1f} | {r['max_us']:.0f} | "
            f"{r['p99_over_p50']:.2f} | {blame} |"
        )
    lines += [
        "",
        "| first steps after load | load ms | warm-up ms | step 1 us | step 2 us | step 3 us | median us | "
        "step 1 / median |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for f in res["first_steps"]:
        lines.append(
            f"| warmup={'on' if f['warmup'] else 'off'} | {f['load_ms']:.0f} | {f['warmup_ms']:.1f} | "
            f"{f['step1_us']:.0f} | {f['step2_us']:.0f} | {f['step3_us']:.0f} | {f['median_us']:.0f} | "
            f"{f['step1_over_median']:.1f} |"
        )
    lines += [
        "",
        f"{res['cpus']} CPUs; load avg: the 1-minute load average when the row started (every process on "
        f"the machine, the added busy ones included); real-time rows on CPU {res['rt_cpu']}; C rows "
        f"{res['steps']} steps, Python rows {res['py_steps']} steps; top-1 % blame: the phase that overran "
        f"its median most in each step above p99 (gc: a collection ran in the step).",
    ]
    return "\n".join(lines) + "\n"
