"""``nmpcgen bench scaling``: the run (build, time, record) and the command."""

from __future__ import annotations

import gc
import hashlib
import json
import os
import platform
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ..machine import cpu_model, pin_single_core, single_thread_env, unpin
from ...config import Config
from .efficiency import idle_probe, matmul_profile, matmul_rate, minimal_network_us
from .exact import ExactDynamics
from .jobs import Job, finish_builds, prepare_jobs
from .loop import LoopRunner
from .naive import _naive_cflags, check_naive, run_naive
from .report import largest_at, render_markdown, target_checks, write_plot
from .spec import (
    C_NETWORK,
    EFFICIENCY_MIN_PARAMS,
    METHODS,
    MM_ROWS,
    MM_WIDTH,
    NETWORKS,
    NOMINAL,
    NOMINAL_MODELS,
    OUTPUT_SCALE,
    PLANT_LABEL,
    QUICK_NETWORKS,
    Settings,
    _log,
    plant_config,
    settings,
    start_state,
)

# ------------------------------------------------------------------------------------------------
# the run


def _residual_label(cfg: Config) -> str:
    n_in, n_out = cfg.residual.n_in, cfg.residual.n_out
    return f"{' + '.join(cfg.residual.inputs)} ({n_in}) -> {' + '.join(cfg.residual.outputs)} ({n_out})"


def plant_meta(cfg: Config) -> dict:
    """The facts of one plant's config that the report states."""
    o = cfg.ocp
    return {
        "model": cfg.model,
        "name": cfg.name,
        "nx": cfg.nx,
        "nu": cfg.nu,
        "N": o.N,
        "dt": o.dt,
        "integrator": "RK4",
        "residual": _residual_label(cfg),
        "Q": list(o.Q),
        "R": list(o.R),
        "u_min": list(o.u_min),
        "u_max": list(o.u_max),
        "x_rest": list(cfg.x_rest),
        "u_rest": list(cfg.u_rest),
    }


def run(
    quick: bool = False,
    out_dir="benchmarks/results",
    json_path=None,
    work_dir=None,
    models=None,
    methods=METHODS,
    st: Settings | None = None,
    output_scale: float = OUTPUT_SCALE,
    naive_cflags=None,
    write: bool = True,
    jobs_parallel: int = 2,
) -> dict:
    """Build, time and report; returns the report {"meta", "records", "targets", "largest"}.

    ``models``: ModelSpecs or names of :data:`NETWORKS` (default all, or :data:`QUICK_NETWORKS` with
    ``quick``); each runs on its ``plant``, and every plant present gets its nominal solver.
    ``work_dir`` holds the artefacts (default ``generated/scaling``; builds are cached there).
    Compiles run ``jobs_parallel`` at a time before any timing; the timings run pinned to one core
    (the pinning is undone afterwards).  With ``write`` the markdown table and the plot go to
    ``out_dir`` (``scaling.md`` and ``scaling.png``, or ``scaling_quick.*``) and, if given, the
    JSON to ``json_path``."""
    import torch

    t_start = time.perf_counter()
    single_thread_env()
    torch.set_num_threads(1)
    # which linearizer was timed (nmpcgen/residual.py is being tuned): its source's digest, at the start
    lin_src = hashlib.sha256((Path(__file__).resolve().parents[2] / "residual.py").read_bytes()).hexdigest()[:16]
    st = st or settings(quick)
    by_name = {m.name: m for m in NETWORKS}
    custom = models is not None
    if models is None:
        models = QUICK_NETWORKS if quick else [m.name for m in NETWORKS]
    specs = [by_name[m] if isinstance(m, str) else m for m in models]
    keys = [(m.plant, m.name) for m in specs]
    if len(set(keys)) != len(keys):
        raise ValueError(f"duplicate models: {keys}")
    cfgs = {p: plant_config(p) for p in NOMINAL_MODELS if any(m.plant == p for m in specs)}
    work = Path(work_dir) if work_dir is not None else Path("generated") / "scaling"
    work.mkdir(parents=True, exist_ok=True)

    _log(f"generating {len(specs)} models x {list(methods)} on {list(cfgs)} in {work}")
    with ThreadPoolExecutor(max_workers=max(1, jobs_parallel)) as pool:
        jobs, torch_models = prepare_jobs(cfgs, specs, methods, work, st, pool, output_scale, naive_cflags)
        _log("waiting for the compilers")
        finish_builds(jobs)
    t_built = time.perf_counter()
    _log(f"built in {t_built - t_start:.0f} s; timing on one core")

    pin = pin_single_core()
    # no garbage collection while timing (as timeit does): with the naive CasADi graphs and the
    # models alive, Python's collector ran through the first round's steps and made every in-process
    # solver's median about 1.5x slower in that round only (measured; the naive harnesses run in
    # processes of their own)
    gc.collect()
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        meta = time_jobs(jobs, torch_models, st)
    finally:
        if gc_was_enabled:
            gc.enable()
        unpin(pin)
    records = make_records(
        jobs, meta["mm_rate_gflops"] * 1e9, st.rounds, [v * 1e9 for v in meta["mm_rate_rounds_gflops"]]
    )
    order = {m: i for i, m in enumerate((NOMINAL,) + METHODS)}
    records.sort(key=lambda r: (NOMINAL_MODELS.index(r["plant"]), r["params"], order[r["method"]], r["variant"]))
    for job in jobs:  # free the solvers (the large ones hold tens of MB)
        job.solver = job.runner = None

    first = next(iter(cfgs.values()))
    meta.update(
        {
            "quick": quick,
            "custom": custom,
            "date": time.strftime("%Y-%m-%d %H:%M:%S"),
            "cpu": cpu_model(),
            "machine": platform.machine(),
            "python": platform.python_version(),
            "torch": torch.__version__,
            "casadi": _casadi_version(),
            "gcc": _gcc_version(),
            "pinned_cpu": pin["cpu"],
            "torch_threads": pin["torch_threads"],
            "plants": {p: plant_meta(c) for p, c in cfgs.items()},
            "residual_py_sha256": lin_src,
            "N": first.ocp.N,
            "dt": first.ocp.dt,
            "n_in": 3,
            "n_out": 3,
            "output_scale": output_scale,
            "settings": dict(st.__dict__),
            "naive_cflags": list(naive_cflags or _naive_cflags()),
            "mm_shape": [MM_ROWS, MM_WIDTH, MM_WIDTH],
            "gpu": "none available in this run (the runtime's cuda path is untested here)",
            "build_s": t_built - t_start,
            "builds": sum(1 for j in jobs if j.build is not None),
            "builds_cached": sum(1 for j in jobs if j.build_cached),
        }
    )
    report = {"meta": meta, "records": records}
    report["targets"] = target_checks(records, meta)
    report["largest"] = largest_at(records)
    meta["total_s"] = time.perf_counter() - t_start
    if write:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        stem = "scaling_quick" if quick else "scaling"
        write_plot(report, out / f"{stem}.png")
        meta["total_s"] = time.perf_counter() - t_start
        (out / f"{stem}.md").write_text(render_markdown(report, f"{stem}.png"))
        if json_path:
            Path(json_path).parent.mkdir(parents=True, exist_ok=True)
            Path(json_path).write_text(json.dumps(report, indent=1, default=_json_default) + "\n")
    return report


def time_c_network(solver, reps: int) -> float:
    """Median wall time (µs) of ``<name>_nmpc_network`` at the solver's current iterate: the network phase that
    prepare_finish of a c-taylor or c-exact solver runs first (the MLP in C), called back to back ``reps``
    times."""
    fn, s = getattr(solver.lib, f"{solver.name}_nmpc_network"), solver._s
    times = np.empty(reps)
    for i in range(reps):
        t0 = time.perf_counter_ns()
        st = fn(s)
        times[i] = (time.perf_counter_ns() - t0) * 1e-3
        if st != 0:
            raise RuntimeError(f"{solver.name}_nmpc_network returned {st}")
    return float(np.median(times))


def time_jobs(jobs: list[Job], torch_models: dict, st: Settings) -> dict:
    """The timing phase (call it pinned to one core): the matrix-multiply rate, the closed loops of
    every solver, then interleaved rounds of their replays and of the naive harnesses (every round
    times every method, so ours and naive are measured side by side under the same load).  Fills
    ``job.runner`` / ``job.record``; returns the run's measured metadata.  ``torch_models``:
    {(plant, name): model}."""
    import nmpcgen

    load_before = os.getloadavg() if hasattr(os, "getloadavg") else None
    rate_before = matmul_rate(repeats=st.mm_repeats)
    nominals = {j.plant: j for j in jobs if j.spec is None}
    plants = {(p, NOMINAL): ExactDynamics(j.cfg) for p, j in nominals.items()}
    plants.update({key: ExactDynamics(nominals[key[0]].cfg, m) for key, m in torch_models.items()})
    loopers = [j for j in jobs if not j.error and j.naive is None]
    total = st.warmup + st.rounds * st.steps
    sample_at = st.warmup + st.steps // 2
    _log(f"closed loop with the plant: {len(loopers)} solvers x {total} steps")
    for job in loopers:
        job.solver = nmpcgen.load(job.dir, threads=1)
        job.runner = LoopRunner(job.solver, plants[job.key], job.cfg)
        job.runner.fly(total, counted_from=st.warmup, sample_at=sample_at)
    for job in loopers:
        job.runner.replay(st.warmup, record=False)
    ours = {j.key: j for j in loopers if j.method == "ours-torch"}
    naive: dict[int, tuple] = {}  # id(job) -> (job, X, U, [times per round])
    for job in jobs:
        if job.naive is None or job.error:
            continue
        if job.plant not in nominals or nominals[job.plant].runner is None:
            job.error = "not run: the nominal solver of this plant did not run (its QP part is missing)"
            continue
        ref = ours.get(job.key)
        if ref is not None and ref.runner.iterate is not None:  # an iterate of ours' closed loop
            Xs, Us = ref.runner.iterate
            X, U = Xs[: job.cfg.ocp.N], Us
        else:
            X = np.tile(start_state(job.cfg.x_rest), (job.cfg.ocp.N, 1))
            U = np.tile(np.asarray(job.cfg.u_rest, dtype=float), (job.cfg.ocp.N, 1))
        naive[id(job)] = (job, X, U, [])
    round_rates, outputs = [], {}
    for r in range(st.rounds):
        _log(f"round {r + 1}/{st.rounds}: {len(loopers)} solvers x {st.steps} steps, {len(naive)} naive linearisations")
        # the reference rate next to every round: the core's speed drifts on a shared machine
        round_rates.append(matmul_rate(repeats=st.mm_repeats))
        for job in loopers:
            job.runner.replay(st.steps)
            if job.method in C_NETWORK:
                job.extra.setdefault("network_c", []).append(time_c_network(job.solver, st.steps))
        for key, (job, X, U, per_round) in list(naive.items()):
            try:
                times, outputs[key] = run_naive(
                    job.naive,
                    X,
                    U,
                    -(-st.naive_min_reps // st.rounds),
                    max(1, st.naive_max_reps // st.rounds),
                    st.naive_budget_s / st.rounds,
                )
            except RuntimeError as exc:
                job.error = f"not run: {exc}"
                del naive[key]
                continue
            per_round.append(times)
    nom_stats = {p: j.runner.stats(st.rounds) for p, j in nominals.items() if j.runner is not None}
    for job in ours.values():
        job.extra["matmul"] = matmul_profile(job.spec, job.cfg.ocp.N, repeats=7 if job.spec.params > 1e6 else 15)
    for key, (job, X, U, per_round) in naive.items():
        _log(
            f"{job.plant}/{job.spec.name}: the naive linearisation, {job.variant} ({job.naive.c_bytes / 1e6:.1f} MB "
            "of C): checking its outputs"
        )
        outs, times = outputs[key], np.concatenate(per_round)
        # thread CPU time: a call of milliseconds spans scheduler slices on a shared core, and its
        # wall time would then count other processes' time (which flatters ours)
        lin = float(np.median(times[:, 1]))
        nom = nom_stats[job.plant]
        nom_rounds = nom.get("round_step_us") or [nom["step_us"]] * len(per_round)
        job.record = {
            "steps": int(times.shape[0]),
            "step_us": lin + nom["step_us"],
            "step_p90_us": float(np.percentile(times[:, 1], 90)) + nom["step_us"],
            "round_step_us": [float(np.median(t[:, 1])) + n for t, n in zip(per_round, nom_rounds)],
            "network_us": lin,
            "network_wall_us": float(np.median(times[:, 0])),
            "prepare_us": nom["prepare_us"],
            "feedback_us": nom["feedback_us"],
            "failures": 0,
            "lin_check": check_naive(outs, plants[job.key], X, U),
            "stride1": job.naive.stride1,
            "outputs_sha256": hashlib.sha256(
                b"".join(np.ascontiguousarray(outs[k]).tobytes() for k in ("X_next", "A", "B"))
            ).hexdigest()[:16],
            "qp_from": f"nominal {PLANT_LABEL[job.plant]} solver (same run, same closed loop)",
        }
    probe = None
    if ours:
        first = min(ours.values(), key=lambda j: (j.spec.params, NOMINAL_MODELS.index(j.plant)))
        probe = {"model": first.spec.name, "plant": first.plant, **idle_probe(first.solver)}
    rate_after = matmul_rate(repeats=st.mm_repeats)
    return {
        "idle_probe": probe,
        "mm_rate_gflops": float(np.median(round_rates)) / 1e9,
        "mm_rate_rounds_gflops": [v / 1e9 for v in round_rates],
        "mm_rate_before_gflops": rate_before / 1e9,
        "mm_rate_after_gflops": rate_after / 1e9,
        "loadavg_before_timing": load_before,
        "loadavg_after_timing": os.getloadavg() if load_before is not None else None,
    }


def make_records(jobs: list[Job], rate: float, rounds: int = 1, round_rates=None) -> list[dict]:
    """One JSON-ready record per job (model, plant and method); ``rate``: matrix-multiply flop/s;
    ``rounds``: replay rounds (for the per-round medians); ``round_rates``: the reference rate
    measured before each round (flop/s)."""
    ours = {j.key: j for j in jobs if j.method == "ours-torch" and j.runner is not None}
    nominals = {j.plant: j for j in jobs if j.spec is None}
    records = []
    for job in jobs:
        spec, N = job.spec, job.cfg.ocp.N
        nominal = nominals.get(job.plant)
        rec = {
            "model": spec.name if spec else NOMINAL,
            "plant": job.plant,
            "aliases": list(spec.aliases) if spec else [],
            "layers": spec.layers if spec else 0,
            "width": spec.width if spec else 0,
            "params": spec.params if spec else 0,
            "method": job.method,
            "variant": job.variant,
            "status": "ok",
            "reason": None,
            "gen_s": round(job.gen_s, 3),
            "build_s": None if job.build_s is None else round(job.build_s, 3),
            "build_cached": job.build_cached,
        }
        if job.naive is not None:
            rec["c_mb"] = round(job.naive.c_bytes / 1e6, 2)
            cpu = job.naive.compile_cpu_s
            rec["build_cpu_s"] = None if cpu is None else round(cpu, 3)
        if job.error:
            rec.update(status="skipped" if job.error.startswith("skipped") else "not run", reason=job.error)
        elif job.runner is not None:
            rec.update(job.runner.stats(rounds))
        elif job.record:
            rec.update(job.record)
        else:
            rec.update(status="not run", reason="not run: not timed")
        if rec["status"] == "ok":
            rec["hz"] = 1e6 / rec["step_us"]
            if job.runner is not None and spec is not None:
                u_me = np.asarray(job.runner.u)
                # the network's effect on the commands (the nominal solver flies the nominal plant)
                if nominal is not None and nominal.runner is not None:
                    rec["max_du_vs_nominal"] = float(np.abs(u_me - np.asarray(nominal.runner.u)).max())
                if job.method != "ours-torch" and job.key in ours:
                    rec["max_du_vs_ours"] = float(np.abs(u_me - np.asarray(ours[job.key].runner.u)).max())
            if job.extra.get("network_c"):
                # the network phase inside prepare, timed on its own (per round; the median of the rounds)
                rec["network_c_rounds_us"] = job.extra["network_c"]
                rec["network_c_us"] = float(np.median(job.extra["network_c"]))
            if job.method == "c-exact" and job.runner is not None:
                u_me = np.asarray(job.runner.u)
                naive_be = next(
                    (j for j in jobs if j.key == job.key and j.variant == "casadi-backend" and j.runner is not None),
                    None,
                )
                if naive_be is not None:  # both fly the exact network: the same commands up to rounding
                    rec["max_du_vs_casadi"] = float(np.abs(u_me - np.asarray(naive_be.runner.u)).max())
            if "matmul" in job.extra:
                rec["matmul_separate_us"] = job.extra["matmul"]["separate_us"]
                rec["matmul_fused_us"] = job.extra["matmul"]["fused_us"]
            if spec is not None and job.method == "ours-torch" and spec.params >= EFFICIENCY_MIN_PARAMS:
                tmin = minimal_network_us(spec, N, rate)
                rec["network_min_us"] = tmin
                rates = round_rates or [rate]
                nets_r = rec.get("round_network_us") or [rec["network_us"]]
                if len(nets_r) != len(rates):
                    nets_r, rates = [rec["network_us"]], [rate]
                # per round: that round's network median against that round's reference rate
                ratios = [n / minimal_network_us(spec, N, r) for n, r in zip(nets_r, rates)]
                rec["network_vs_min_rounds"] = ratios
                rec["network_vs_min"] = float(np.median(ratios))
        records.append(rec)
    return records


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


# ------------------------------------------------------------------------------------------------
# machine description


def _casadi_version() -> str:
    import casadi

    return casadi.__version__


def _gcc_version() -> str:
    try:
        out = subprocess.run([os.environ.get("CC", "gcc"), "--version"], capture_output=True, text=True).stdout
        return out.splitlines()[0] if out else "gcc ?"
    except (OSError, IndexError):
        return "gcc ?"


def summary_lines(report: dict) -> list[str]:
    """A few lines for the terminal."""
    out = []
    for t in report["targets"]:
        v = t["measured"]
        meas = "-" if v is None else (f"{v:.2f}x" if "x" in t["limit"] else f"{v:.1f} us")
        res = "not measured" if t["ok"] is None else ("met" if t["ok"] else "MISSED")
        out.append(f"{t['target']}: {meas} (limit {t['limit'].replace('µ', 'u')}) {res}")
    return out


def main(args) -> int:
    """``nmpcgen bench scaling [--quick] [--json PATH] [--out DIR]``."""
    models = None
    if getattr(args, "models", None):
        from ...errors import ConfigError

        models = [m.strip() for m in args.models.split(",") if m.strip()]
        known = [m.name for m in NETWORKS]
        bad = [m for m in models if m not in known]
        if bad or not models:
            raise ConfigError(
                f"models: unknown network {', '.join(map(repr, bad)) or '(none)'}; expected some of {known}"
            )
    report = run(
        quick=bool(getattr(args, "quick", False)),
        out_dir=getattr(args, "out", "benchmarks/results"),
        json_path=getattr(args, "json", None),
        work_dir=getattr(args, "work", None),
        models=models,
    )
    stem = "scaling_quick" if report["meta"]["quick"] else "scaling"
    for line in summary_lines(report):
        print(line)
    out = Path(getattr(args, "out", "benchmarks/results"))
    print(f"wrote {out / (stem + '.md')} in {report['meta']['total_s']:.0f} s")
    return 0
