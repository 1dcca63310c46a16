"""Soak benchmark: many closed-loop steps with random disturbances, reference jumps and injected
faults; reports failures, recoveries, the worst step time and resident memory at start and end.

    python -m nmpcgen.soak [--steps 100000] [--json PATH]

Control at 50 Hz; the plant is the simplified simulator with drag and noise (``SimplifiedSim``)
plus random velocity and body-rate kicks; the reference jumps to a new hover target up to 2 m away
every 4 s.  Every ~1000 steps a fault is injected (NaN state, non-unit quaternion, NaN network
slots): that step must fail with its status and a finite, admissible command, and the next
fault-free step must succeed again ("recovered").  Any other non-OK step counts as unrecovered.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def rss_kib() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return -1


def run(steps: int = 100_000, seed: int = 0, out_dir=None, realtime_cpu: int | None = None) -> dict:
    """The soak; ``realtime_cpu``: run the loop inside :func:`nmpcgen.realtime.realtime` on that CPU
    (pinned, SCHED_FIFO 10 where permitted, gc frozen and off)."""
    import torch

    from .. import nets
    from ..config import Config
    from ..pipeline import build
    from ..realtime import realtime
    from ..lab.sim import SimplifiedSim
    from ..solver import load

    torch.set_num_threads(1)
    rng = np.random.default_rng(seed)
    tmp = Path(out_dir or tempfile.mkdtemp(prefix="nmpcgen-soak-"))
    model = nets.mlp(3, 3, 3, 32, seed=seed, output_scale=0.3)
    nets.save(model, tmp / "soak.pt")
    cfg = Config(name="soak")
    s = load(build(cfg, tmp / "soak.pt", tmp / "soak"), raise_on_error=False, threads=1)
    lib = s.lib
    plant = SimplifiedSim(cfg.airframe, seed=seed)
    control_dt = 0.02
    x = np.zeros(13)
    x[2] = 1.0
    x[3] = 1.0
    s.reset(x)
    u = np.zeros(4)
    yref = np.zeros((cfg.ocp.N + 1, 17))
    yref[:, 3] = 1.0
    yref[:, 13:] = cfg.airframe.hover_thrust
    target = np.array([0.0, 0.0, 1.0])
    stats = {
        "steps": steps,
        "fault_steps": 0,
        "faults_handled": 0,
        "failures_unrecovered": 0,
        "nonfinite_commands": 0,
        "inadmissible_commands": 0,
    }
    times = np.empty(steps)
    pending_fault = False
    rss0 = None
    t_start = time.perf_counter()
    loop_ctx = contextlib.nullcontext({}) if realtime_cpu is None else realtime(cpu=realtime_cpu, priority=10)
    with loop_ctx as applied:
        for i in range(steps):
            if i % 200 == 0:  # reference jump: a new hover target up to 2 m away
                step = rng.normal(size=3)
                step *= rng.uniform(0.2, 2.0) / np.linalg.norm(step)
                target = np.clip(target + step, [-10, -10, 0.5], [10, 10, 6])
                yref[:, 0:3] = target
            fault = None
            if i > 0 and i % 997 == 0:
                fault = ("x0_nan", "quaternion", "slots_nan")[(i // 997) % 3]
            x_in = x.copy()
            if fault == "x0_nan":
                x_in[8] = np.nan
            elif fault == "quaternion":
                x_in[3:7] *= 1.5
            t0 = time.perf_counter_ns()
            s.set_reference(yref)
            s.update_slots()
            if fault == "slots_nan":
                s.slots[3, 1] = np.nan
            st_prep = lib.soak_nmpc_prepare(s._s)
            u[:] = s.feedback(x_in)
            times[i] = (time.perf_counter_ns() - t0) * 1e-3
            st = s.last_status
            if not np.all(np.isfinite(u)):
                stats["nonfinite_commands"] += 1
            if u.min() < 0 or u.max() > 1:
                stats["inadmissible_commands"] += 1
            if fault is not None:
                stats["fault_steps"] += 1
                if st != 0:
                    stats["faults_handled"] += 1
                pending_fault = True
            elif st != 0 or st_prep != 0:
                stats["failures_unrecovered"] += 1
            else:
                pending_fault = False
            # plant: drag and noise, plus a random kick of velocity and body rates
            x = plant.step(x, u, control_dt)
            x[7:10] += rng.normal(0, 0.02, 3)
            x[10:13] += rng.normal(0, 0.05, 3)
            if i == 1000:
                rss0 = rss_kib()
    stats.update(
        {
            "pending_fault_at_end": pending_fault,
            "wall_s": round(time.perf_counter() - t_start, 1),
            "step_us_median": float(np.median(times)),
            "step_us_p99": float(np.percentile(times, 99)),
            "step_us_p999": float(np.percentile(times, 99.9)),
            "step_us_max": float(times.max()),
            "rss_kib_after_1000_steps": rss0,
            "rss_kib_end": rss_kib(),
            "realtime": applied or None,
        }
    )
    return stats


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m nmpcgen.soak", description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    p.add_argument(
        "--realtime",
        action="store_true",
        help="run the soak loop inside nmpcgen.realtime() (pinned to --pin or the last CPU, SCHED_FIFO "
        "10 where permitted, gc off)",
    )
    p.add_argument(
        "--latency",
        action="store_true",
        help="also measure step-time tails (C loop, Python runtime, first steps; nmpcgen.bench.latency)",
    )
    p.add_argument("--latency-steps", type=int, default=10_000, help="steps per latency row (default 10000)")
    p.add_argument("--load", type=int, default=2, help="busy processes of the competing load (default 2)")
    p.add_argument(
        "--latency-py-steps", type=int, default=None, help="steps per Python latency row (default: --latency-steps)"
    )
    p.add_argument("--pin", type=int, default=None, help="CPU of the real-time rows (default: the last one)")
    p.add_argument("--md", default=None, help="write the latency tables (markdown) here")
    a = p.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    work = Path(tempfile.mkdtemp(prefix="nmpcgen-soak-"))
    r = run(
        a.steps,
        a.seed,
        out_dir=work,
        realtime_cpu=(max(os.sched_getaffinity(0)) if a.pin is None else a.pin) if a.realtime else None,
    )
    for k, v in r.items():
        print(f"{k:<26} {v}")
    if a.latency:
        from . import latency

        lat = latency.run(
            work / "soak",
            steps=a.latency_steps,
            load=a.load,
            work=work / "latency",
            pin=a.pin,
            py_steps=a.latency_py_steps,
        )
        md = latency.table(lat)
        print(md)
        r["latency"] = lat
        if a.md:
            Path(a.md).parent.mkdir(parents=True, exist_ok=True)
            Path(a.md).write_text(
                f"# Soak: step-time tails\n\n`{' '.join(['python -m nmpcgen.soak', *(argv or sys.argv[1:])])}`\n\n{md}"
            )
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(r, indent=2) + "\n")
    ok = (
        r["failures_unrecovered"] == 0
        and r["nonfinite_commands"] == 0
        and r["inadmissible_commands"] == 0
        and r["faults_handled"] == r["fault_steps"]
    )
    return 0 if ok else 6


if __name__ == "__main__":
    raise SystemExit(main())
