"""Building every solver and naive harness of a run, in parallel, before anything is timed."""

from __future__ import annotations

import json
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path


from ...config import Config
from .loop import LoopRunner
from .naive import NaiveBuild, compile_naive, generate_naive
from .spec import C_TAYLOR_MAX_PARAMS, METHODS, MX, MX_CASADI, NOMINAL, NOMINAL_MODELS, NetworkSpec, Settings, _log

# ------------------------------------------------------------------------------------------------
# building everything


@dataclass
class Job:
    """One method for one model: what was built and, after timing, its record."""

    spec: NetworkSpec | None
    method: str
    variant: str
    dir: Path | None = None
    build: Future | None = None
    gen_s: float = 0.0
    build_s: float | None = None
    build_cached: bool = False
    error: str | None = None
    naive: NaiveBuild | None = None
    solver: object = None
    runner: LoopRunner | None = None
    record: dict = field(default_factory=dict)  # the mx-codegen naive's timings
    extra: dict = field(default_factory=dict)  # profiles measured in the timing phase
    cfg: Config | None = None  # the plant's config

    @property
    def plant(self) -> str:
        return self.cfg.model

    @property
    def key(self) -> tuple:
        """(plant, model name): models are told apart by plant and name."""
        return self.plant, (self.spec.name if self.spec else NOMINAL)


def _timed_build(art_dir: Path, name: str) -> tuple[float | None, bool]:
    """Compile a solver; returns (seconds, cached).  A module that was already built (same
    inputs; nothing compiles in under half a second) keeps the compile time recorded beside its
    folder when it was built (None if there is no record)."""
    from ...build import build_module

    t0 = time.perf_counter()
    build_module(art_dir, name)
    dt = time.perf_counter() - t0
    side = art_dir.parent / f"{art_dir.name}.build.json"
    if dt < 0.5:
        return (float(json.loads(side.read_text())["build_s"]) if side.is_file() else None), True
    side.write_text(json.dumps({"build_s": dt}))
    return dt, False


def _timed_naive_compile(nb: NaiveBuild, cflags) -> NaiveBuild:
    return compile_naive(nb, cflags)


def prepare_jobs(
    cfgs: dict,
    specs,
    methods,
    work: Path,
    st: Settings,
    pool: ThreadPoolExecutor,
    output_scale: float,
    naive_cflags=None,
) -> tuple[list[Job], dict]:
    """Generate every artefact (here, serially) and queue its compilation in ``pool``; returns the
    jobs (the nominal solvers first, in :data:`NOMINAL_MODELS` order) and {(plant, model name): torch
    model}.  ``cfgs``: {plant: config} of the plants of ``specs``; artefacts go to
    ``work/<plant>/<model>/<backend>``."""
    from ... import nets
    from ...errors import ModelError
    from ...pipeline import generate

    jobs: list[Job] = []
    for plant in (p for p in NOMINAL_MODELS if p in cfgs):
        cfg = cfgs[plant]
        nominal = Job(None, NOMINAL, "backend taylor, no network", work / plant / "nominal", cfg=cfg)
        generate(cfg, None, nominal.dir)
        nominal.build = pool.submit(_timed_build, nominal.dir, cfg.name)
        jobs.append(nominal)
    models = {}
    for spec in sorted(specs, key=lambda m: -m.params):  # the longest compiles start first
        cfg = cfgs[spec.plant]
        model = nets.mlp(spec.n_in, spec.n_out, spec.layers, spec.width, seed=0, output_scale=output_scale)
        models[(spec.plant, spec.name)] = model
        mdir = work / spec.plant / spec.name
        mdir.mkdir(parents=True, exist_ok=True)
        pt = nets.save(model, mdir / "model.pt")
        for method in methods:
            if method == "ours-torch":
                jobs.append(_solver_job(cfg, spec, method, "backend taylor", "taylor", pt, mdir, pool))
            elif method in ("c-taylor", "c-exact"):
                if spec.params > C_TAYLOR_MAX_PARAMS:
                    jobs.append(
                        Job(
                            spec,
                            method,
                            f"backend {method}",
                            cfg=cfg,
                            error=(
                                f"skipped: {spec.params} parameters > {C_TAYLOR_MAX_PARAMS}; {method} prints every weight "
                                f"as a literal into the C (about {spec.params * 24 / 1e6:.0f} MB here), and gcc's time and "
                                f"memory on it grow with the network"
                            ),
                        )
                    )
                else:
                    jobs.append(_solver_job(cfg, spec, method, f"backend {method}", method, pt, mdir, pool))
            elif method == "naive":
                mx = True
                try:
                    jobs.append(_solver_job(cfg, spec, method, "casadi-backend", "casadi", pt, mdir, pool))
                    mx = st.naive_mx_always
                except ModelError as exc:
                    _log(f"{spec.plant}/{spec.name}: casadi backend refuses ({exc}); naive via MX codegen")
                variants = [(MX, "naive_mx", True)] if mx else []
                if spec.name in st.naive_casadi_order:
                    variants.append((MX_CASADI, "naive_mx_casadi_order", False))
                for variant, sub, stride1 in variants:
                    job = Job(spec, method, variant, mdir / sub, cfg=cfg)
                    _log(f"{spec.plant}/{spec.name}: generating the naive MX linearisation ({variant})")
                    job.naive = generate_naive(cfg, model, job.dir, stride1=stride1)
                    job.gen_s = job.naive.gen_s
                    job.build = pool.submit(_timed_naive_compile, job.naive, naive_cflags)
                    jobs.append(job)
            else:
                raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    return jobs, models


def _solver_job(cfg, spec, method, variant, backend, pt, mdir, pool) -> Job:
    from ...pipeline import generate

    job = Job(spec, method, variant, mdir / backend, cfg=cfg)
    t0 = time.perf_counter()
    generate(cfg, pt, job.dir, backend=backend)
    job.gen_s = time.perf_counter() - t0
    job.build = pool.submit(_timed_build, job.dir, cfg.name)
    return job


def finish_builds(jobs: list[Job]) -> None:
    """Wait for every compile; record its time or error."""
    for job in jobs:
        if job.build is None:
            continue
        try:
            res = job.build.result()
        except Exception as exc:  # a failed build is reported, not fatal
            job.error = f"not run: build failed: {type(exc).__name__}: {str(exc)[:300]}"
            continue
        if isinstance(res, NaiveBuild):
            job.build_s, job.build_cached = res.compile_s, res.cached
            if res.error:
                job.error = res.error
        else:
            job.build_s, job.build_cached = res
