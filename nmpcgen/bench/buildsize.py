"""Build cost of every shipped config with an MLP of its residual sizes, two source trees side by side (or one:
without ``--before``): ``python -m nmpcgen.bench.buildsize [--before DIR] [--after DIR] [--out benchmarks/results]``
writes ``buildsize.md`` and ``buildsize.json``.

Per config and tree, ``--repeat`` rounds in which the trees build in turn: the wall time of ``nmpcgen build
--no-compile`` (code generation) and of ``nmpcgen build`` (generation, the compile with an empty module cache, the
test vectors), its CPU time and peak memory (``/usr/bin/time -v``) and the load average, the best build kept; the
emitted C (every ``.c`` and ``.h``), the stage functions' file ``<name>_casadi.c`` and ``vectors.txt``.  Then the
RTI step of both trees' artefacts, each with the module its own tree compiled, loaded in this one process, taking
turns on the test vectors' closed loop (:func:`nmpcgen.deploy.fly_check`): medians of prepare and feedback and
their ratio.  A tree is a
folder holding the ``nmpcgen`` and ``templates`` packages (``git archive REV | tar -x -C DIR``); each build runs in
a fresh process with that folder first on ``PYTHONPATH``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

from .reporting import table

ROOT = Path(__file__).resolve().parents[2]
#: The MLP of every config: hidden layers, width (tanh), untrained, seed 0.
LAYERS, WIDTH = 2, 32
#: The targets of the build (per config): seconds, bytes of C, bytes of vectors.txt.
TARGET_BUILD_S, TARGET_C_BYTES, TARGET_VECTOR_BYTES = 10.0, 500_000, 1_000_000


def _run_build(tree: Path, args: list[str], work: Path, cache: Path) -> dict:
    shutil.rmtree(cache, ignore_errors=True)  # an empty module cache: the compile is timed
    load = os.getloadavg()[0]  # the 1-minute load average as the build starts (the machine is shared)
    env = {**os.environ, "PYTHONPATH": str(tree), "NMPCGEN_CACHE_DIR": str(cache)}
    timer = ["/usr/bin/time", "-v"] if Path("/usr/bin/time").exists() else []
    t0 = time.perf_counter()
    res = subprocess.run(
        [*timer, sys.executable, "-m", "nmpcgen", "build", *args], capture_output=True, text=True, cwd=work, env=env
    )
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"nmpcgen build {' '.join(args)} failed in {tree}:\n{res.stdout}\n{res.stderr[-3000:]}")
    m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", res.stderr)
    cpu = [re.search(rf"{k} time \(seconds\): ([0-9.]+)", res.stderr) for k in ("User", "System")]
    return {
        "wall_s": wall,
        "cpu_s": sum(float(c.group(1)) for c in cpu) if all(cpu) else None,
        "peak_mb": int(m.group(1)) / 1024 if m else None,
        "load": load,
    }


def _best(runs: list[dict]) -> dict:
    """The fastest of ``runs`` (the least disturbed by the other users of the machine)."""
    return min(runs, key=lambda r: r["wall_s"])


def measure_config(path: Path, trees: dict[str, Path], work: Path, repeat: int = 1) -> list[dict]:
    """Build config ``path`` with each tree's code (label -> tree) into ``work/<label>/``, ``repeat`` rounds in
    which every tree builds once in turn (so a change of the machine's load meets all trees alike); the best
    build is reported, every wall time and load average kept.  One record per tree."""
    from .. import nets
    from ..config import load_config

    cfg = load_config(path)
    runs = {label: ([], []) for label in trees}
    for _ in range(repeat):
        for label, tree in trees.items():
            base = work / label
            base.mkdir(parents=True, exist_ok=True)
            model = base / f"{path.stem}_mlp.pt"
            nets.save(nets.mlp(cfg.residual.n_in, cfg.residual.n_out, LAYERS, WIDTH, seed=0), model)
            out = base / path.stem
            cache = base / f"cache-{path.stem}"  # after the last build: the module this tree compiled
            gens, fulls = runs[label]
            shutil.rmtree(out, ignore_errors=True)
            gens.append(
                _run_build(tree, [str(path), "--model", str(model), "-o", str(out), "--no-compile"], base, cache)
            )
            shutil.rmtree(out, ignore_errors=True)
            fulls.append(_run_build(tree, [str(path), "--model", str(model), "-o", str(out)], base, cache))
    rows = []
    for label, (gens, fulls) in runs.items():
        out, cache = work / label / path.stem, work / label / f"cache-{path.stem}"
        gen, full = _best(gens), _best(fulls)
        c_bytes = sum(f.stat().st_size for f in out.iterdir() if f.suffix in (".c", ".h"))
        rows.append(
            {
                "tree": label,
                "config": path.stem,
                "n_in": cfg.residual.n_in,
                "n_out": cfg.residual.n_out,
                "order": cfg.residual.order,
                "N": cfg.ocp.N,
                "generate_s": gen["wall_s"],
                "build_s": full["wall_s"],
                "build_load": full["load"],
                "build_cpu_s": min((r["cpu_s"] for r in fulls if r["cpu_s"] is not None), default=None),
                "build_runs_s": [r["wall_s"] for r in fulls],
                "build_runs_load": [r["load"] for r in fulls],
                "generate_runs_s": [r["wall_s"] for r in gens],
                "peak_mb": max(r["peak_mb"] or 0 for r in fulls) or None,
                "c_bytes": c_bytes,
                "casadi_c_bytes": (out / f"{cfg.name}_casadi.c").stat().st_size,
                "vectors_bytes": (out / "vectors.txt").stat().st_size,
                "dir": str(out),
                "module": str(_one_module(cache, cfg.name)),
            }
        )
    return rows


def _one_module(cache: Path, name: str) -> Path:
    found = sorted(cache.glob(f"_nmpcgen_{name}_*"))
    if len(found) != 1:
        raise RuntimeError(f"{cache}: expected the one module of solver {name!r}, found {[f.name for f in found]}")
    return found[0]


def _load_with_module(art_dir: Path, module: Path):
    """The artefact in ``art_dir`` with the extension ``module`` its own tree compiled (each tree's compile
    flags), not one this process would compile; the module is still checked against the manifest."""
    from .. import solver

    saved = solver.build_module
    solver.build_module = lambda *a, **k: module
    try:
        return solver.load(art_dir, threads=1)
    finally:
        solver.build_module = saved


def step_times(dirs: dict[str, tuple[Path, Path]], rounds: int, steps: int) -> dict[str, dict]:
    """Median prepare and feedback (µs) of each artefact in ``dirs`` (label -> (folder, module)), loaded side by
    side, the check flight of ``steps`` steps flown ``rounds`` times by each in turn (one torch thread)."""
    import numpy as np

    from ..deploy import fly_check

    solvers = {k: _load_with_module(d, m) for k, (d, m) in dirs.items()}
    times = {k: {"prepare_us": [], "feedback_us": []} for k in dirs}
    for _ in range(rounds):
        for k, s in solvers.items():
            rec = fly_check(s, steps)
            for key in ("prepare_us", "feedback_us"):
                times[k][key] += list(rec.timings[key][1:])  # the first step after a reset left out
    for s in solvers.values():
        s.close()
    out = {}
    for k, t in times.items():
        pr, fb = np.array(t["prepare_us"]), np.array(t["feedback_us"])
        out[k] = {
            "prepare_us": float(np.median(pr)),
            "feedback_us": float(np.median(fb)),
            "step_us": float(np.median(pr + fb)),
        }
    return out


def markdown(report: dict) -> str:
    rows = report["builds"]
    by = {(r["config"], r["tree"]): r for r in rows}
    configs = sorted({r["config"] for r in rows})
    lines = [
        "# Build cost of the shipped configs",
        "",
        f"`python -m nmpcgen.bench.buildsize` on {report['machine']}; every config with an untrained tanh MLP of its "
        f"residual sizes ({LAYERS} hidden layers of {WIDTH}), backend taylor, a fresh module cache per build. "
        + (
            f"before: {report['before']}, after: {report['after']}"
            if report.get("before")
            else f"tree: {report['after']}"
        )
        + ". Build = `nmpcgen build` (generation, compile, test "
        f"vectors), the best of {report.get('repeat', 1)} builds (every build's seconds in `builds s`); CPU = the "
        "least CPU time of a build, its own and its compilers' (what the load of the machine changes least); load = "
        "the 1-minute load average of the shared machine as the best build started; generate = `--no-compile` (best); "
        "C = every .c and .h of the artefact; peak = the builds' maximum resident set. Targets: build <= 10 s, "
        "C <= 500 KB, vectors.txt <= 1 MB.",
        "",
    ]
    cells = []
    for c in configs:
        for t in ("before", "after"):
            r = by.get((c, t))
            if r is None:
                continue
            ok = (
                r["build_s"] <= TARGET_BUILD_S
                and r["c_bytes"] <= TARGET_C_BYTES
                and r["vectors_bytes"] <= TARGET_VECTOR_BYTES
            )
            cells.append(
                [
                    c,
                    f"{r['n_in']}-{r['n_out']}, order {r['order']}, N {r['N']}",
                    t if report.get("before") else report["after"],  # one tree: its name
                    f"{r['generate_s']:.1f}",
                    f"{r['build_s']:.1f}",
                    f"{r['build_cpu_s']:.1f}" if r.get("build_cpu_s") is not None else "-",
                    f"{r['build_load']:.1f}" if r.get("build_load") is not None else "-",
                    " / ".join(f"{v:.1f}" for v in r.get("build_runs_s", [r["build_s"]])),
                    f"{r['peak_mb']:.0f}" if r["peak_mb"] is not None else "-",
                    f"{r['c_bytes'] / 1000:.0f}",
                    f"{r['casadi_c_bytes'] / 1000:.0f}",
                    f"{r['vectors_bytes'] / 1000:.0f}",
                    "yes" if ok else "no",
                ]
            )
    lines += table(
        [
            "config",
            "residual",
            "tree",
            "generate s",
            "build s",
            "CPU s",
            "load",
            "builds s",
            "peak MB",
            "C KB",
            "casadi.c KB",
            "vectors KB",
            "targets",
        ],
        cells,
        "lllrrrrlrrrrl",
    )
    if report.get("steps"):
        lines += [
            "",
            f"RTI step of the two artefacts in one process, taking turns ({report['step_rounds']} rounds of the "
            f"{report['step_steps']}-step check flight each, medians in µs; ratio = after / before):",
            "",
        ]
        srows = []
        for c, st in sorted(report["steps"].items()):
            b, a = st["before"], st["after"]
            for key in ("prepare_us", "feedback_us", "step_us"):
                srows.append([c, key[:-3], f"{b[key]:.1f}", f"{a[key]:.1f}", f"{a[key] / b[key]:.2f}"])
        lines += table(["config", "phase", "before µs", "after µs", "ratio"], srows, "llrrr")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m nmpcgen.bench.buildsize", description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--before", type=Path, help="source tree of the revision before (default: none, the after tree alone)"
    )
    ap.add_argument("--after", type=Path, default=ROOT, help="source tree after (default: this checkout)")
    ap.add_argument("--names", default="before,after", help="what the two trees are, for the report (e.g. revisions)")
    ap.add_argument("--configs", default="", help="comma-separated config names (default: every configs/*.toml)")
    ap.add_argument("--repeat", type=int, default=3, help="builds per config and tree (the best is reported)")
    ap.add_argument("--step-configs", default="", help="configs whose RTI step is timed (default: every one built)")
    ap.add_argument("--rounds", type=int, default=5, help="rounds of the step timing")
    ap.add_argument("--work", type=Path, default=Path("generated") / "buildsize")
    ap.add_argument("--out", type=Path, default=Path("benchmarks") / "results")
    a = ap.parse_args(argv)
    names = [n for n in a.configs.split(",") if n]
    configs = (
        sorted((ROOT / "configs").glob("*.toml")) if not names else [ROOT / "configs" / f"{n}.toml" for n in names]
    )
    work = a.work.resolve()
    rows = []
    trees = {"before": a.before.resolve(), "after": a.after.resolve()} if a.before else {"after": a.after.resolve()}
    for path in configs:
        rows += measure_config(path, trees, work, a.repeat)
        for r in rows[-len(trees) :]:
            print(json.dumps({k: v for k, v in r.items() if k not in ("dir", "module")}), flush=True)
    steps, step_steps = {}, 20
    for c in [n for n in a.step_configs.split(",") if n] or [p.stem for p in configs]:
        dirs = {r["tree"]: (Path(r["dir"]), Path(r["module"])) for r in rows if r["config"] == c}
        if len(dirs) == 2:
            steps[c] = step_times(dirs, a.rounds, step_steps)
            print(c, json.dumps(steps[c]), flush=True)
    report = {
        "machine": f"{platform.machine()} {os.cpu_count()} cores",
        "before": a.names.split(",")[0] if a.before else None,
        "after": a.names.split(",")[-1],
        "builds": [{k: v for k, v in r.items() if k not in ("dir", "module")} for r in rows],
        "steps": steps,
        "step_rounds": a.rounds,
        "step_steps": step_steps,
        "repeat": a.repeat,
    }
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "buildsize.json").write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
    (a.out / "buildsize.md").write_text(markdown(report))
    print(markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
