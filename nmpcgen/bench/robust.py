"""``nmpcgen bench robust``: the closed-loop robustness matrix (waypoint steps, large initial errors,
recovery, kicks) flown by the shipped configs' solvers in the simplified simulator.  The loop and when a case
succeeds: benchmarks/README.md.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..lab.trajectories import Trajectory

CONTROL_DT = 0.02  #: control period [s] (50 Hz)
HOLD_S = 1.0  #: a target counts as reached once held this long [s]
HOVER_TOL = 0.1  #: position tolerance of hover targets [m]
YAW_TOL = 0.1  #: attitude tolerance of the yaw steps [rad]
TRACK_TOL = 1.0  #: position tolerance on a tracked trajectory [m]
DEFAULT_TILT_LIMIT_DEG = 90.0  #: tilt limit when the config sets none [deg]: never past horizontal
SEED = 1700


def tilt_limit(cfg) -> float:
    """The tilt limit [deg] of ``cfg``: its ``[[constraints]]`` of kind ``tilt`` (the smallest
    ``max_deg``) when it has one, else :data:`DEFAULT_TILT_LIMIT_DEG`."""
    limits = [
        float(c.param("max_deg"))
        for c in getattr(cfg, "constraints", ()) or ()
        if getattr(c, "kind", None) == "tilt" and c.param("max_deg") is not None
    ]
    return min(limits) if limits else DEFAULT_TILT_LIMIT_DEG


# --------------------------------------------------------------------------------------------
# States and references


def quat_axis_angle(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def state(p=(0.0, 0.0, 1.0), q=(1.0, 0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0)) -> np.ndarray:
    return np.concatenate([p, q, v, w]).astype(float)


def tilt_deg(x) -> np.ndarray:
    """Angle between body z and world z [deg] of states (..., 13)."""
    x = np.asarray(x)
    qx, qy = x[..., 4], x[..., 5]
    return np.degrees(np.arccos(np.clip(1.0 - 2.0 * (qx * qx + qy * qy), -1.0, 1.0)))


def attitude_error(q, q_ref) -> np.ndarray:
    """Rotation angle [rad] between attitudes (q and -q are the same attitude)."""
    d = np.abs(np.sum(np.asarray(q) * np.asarray(q_ref), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


class SteadyCircle(Trajectory):
    """A circle of radius ``radius`` at height ``z`` flown at constant speed ``speed`` from t = 0
    (no ramp: the reference starts at full speed), ``x = r sin(w t)``, ``y = r cos(w t)``."""

    def __init__(
        self,
        speed: float,
        duration: float,
        radius: float = 5.0,
        z: float = 1.0,
        airframe=None,
        heading: str = "zero_rate",
    ):
        self.speed_ms, self.radius, self.z = float(speed), float(radius), float(z)
        self.omega = self.speed_ms / self.radius
        super().__init__(duration, airframe, heading)

    def _flat(self, t):
        r, w = self.radius, self.omega
        s, c = np.sin(w * t), np.cos(w * t)
        d = np.zeros((5, len(t), 3))
        d[0] = np.stack([r * s, r * c, np.full_like(t, self.z)], axis=-1)
        d[1] = np.stack([r * w * c, -r * w * s, 0 * t], axis=-1)
        d[2] = np.stack([-r * w**2 * s, -r * w**2 * c, 0 * t], axis=-1)
        d[3] = np.stack([-r * w**3 * c, r * w**3 * s, 0 * t], axis=-1)
        d[4] = np.stack([r * w**4 * s, r * w**4 * c, 0 * t], axis=-1)
        return d

    def flat_outputs(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return self._flat(np.maximum(t, 0.0))  # keeps going past `duration` (windows look ahead)


# --------------------------------------------------------------------------------------------
# The matrix


@dataclass
class Case:
    name: str
    what: str  #: one line for the table
    duration: float  #: flight time [s]
    x0: np.ndarray
    target: np.ndarray | None = None  #: hover target (p (3), yaw [rad]) or None (tracking)
    track: Callable | None = None  #: airframe -> Trajectory (tracking cases)
    kicks: tuple = ()  #: (t, dv (3), dw (3)) impulses
    tol: float = HOVER_TOL
    yaw_check: bool = False
    tilt_grace_s: float = 0.0  #: time allowed to come back inside the tilt limit


def _random_start(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    dv = rng.normal(size=3)
    dw = rng.normal(size=3)
    return state(v=5.0 * dv / np.linalg.norm(dv), w=5.0 * dw / np.linalg.norm(dw))


def _kicks(seed: int, times=(2.0, 4.0, 6.0, 8.0)) -> tuple:
    """Velocity impulses of 3 m/s and body-rate impulses of 10 rad/s, alternating, random directions."""
    rng = np.random.default_rng(seed)
    out = []
    for i, t in enumerate(times):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        if i % 2 == 0:
            out.append((t, 3.0 * d, np.zeros(3)))
        else:
            out.append((t, np.zeros(3), 10.0 * d))
    return tuple(out)


def _cases() -> list[Case]:
    c = []
    home = np.array([0.0, 0.0, 1.0])
    diag = np.array([1.0, 1.0, 0.0]) / math.sqrt(2.0)
    for d in (1, 2, 5, 10):
        dur = 5.0 if d <= 2 else (6.0 if d == 5 else 8.0)
        c.append(
            Case(f"step_x_{d}m", f"hover step {d} m along x", dur, state(), np.concatenate([home + [d, 0, 0], [0.0]]))
        )
        c.append(
            Case(
                f"step_xy_{d}m",
                f"hover step {d} m along the x-y diagonal",
                dur,
                state(),
                np.concatenate([home + d * diag, [0.0]]),
            )
        )
    c.append(Case("step_up_3m", "hover step 3 m up", 5.0, state(), np.array([0, 0, 4.0, 0])))
    c.append(
        Case("step_down_3m", "hover step 3 m down (from z = 4 m)", 5.0, state(p=(0, 0, 4.0)), np.array([0, 0, 1.0, 0]))
    )
    for deg in (90, 180):
        c.append(
            Case(
                f"yaw_{deg}",
                f"yaw step {deg} deg in place",
                8.0,
                state(),
                np.array([0, 0, 1.0, math.radians(deg)]),
                yaw_check=True,
            )
        )
    for deg in (60, 120, 180):
        c.append(
            Case(
                f"tilt_{deg}",
                f"start at rest tilted {deg} deg (roll), hold the start point",
                5.0,
                state(q=quat_axis_angle((1, 0, 0), math.radians(deg))),
                np.array([0, 0, 1.0, 0]),
                tilt_grace_s=1.0 if deg > 60 else 0.0,
            )
        )
    for s in (0, 1):
        c.append(
            Case(
                f"spin_{s}",
                f"start at 5 m/s and 5 rad/s, random directions (seed {s})",
                5.0,
                _random_start(SEED + s),
                np.array([0, 0, 1.0, 0]),
            )
        )
    c.append(
        Case(
            "circle_12",
            "12 m/s circle (r 5 m) entered from hover at full reference speed",
            6.0,
            state(p=(0.0, 5.0, 1.0)),
            track=lambda af: SteadyCircle(12.0, 6.0, airframe=af),
            tol=TRACK_TOL,
        )
    )
    c.append(
        Case(
            "kicks_circle_7",
            "7 m/s circle, kicks of 3 m/s and 10 rad/s every 2 s",
            10.0,
            None,
            track=lambda af: SteadyCircle(7.0, 10.0, airframe=af),
            kicks=_kicks(SEED + 7),
            tol=TRACK_TOL,
        )
    )
    return c


CASES = _cases()
#: the quick matrix of the test suite
QUICK = ("step_x_2m", "tilt_180", "kicks_circle_7")


def cases(quick: bool = False, names: Sequence[str] | None = None) -> list[Case]:
    if names:
        byname = {c.name: c for c in CASES}
        missing = [n for n in names if n not in byname]
        if missing:
            from ..errors import ConfigError

            raise ConfigError(f"--cases: unknown case(s) {', '.join(missing)}; expected names from {', '.join(byname)}")
        return [byname[n] for n in names]
    return [c for c in CASES if c.name in QUICK] if quick else list(CASES)


def hover_rows(cfg, target) -> np.ndarray:
    """(N+1, 17) reference: hover at target (p (3), yaw) with the hover thrust."""
    q = quat_axis_angle((0, 0, 1), float(target[3]))
    x = np.concatenate([target[:3], q, np.zeros(6)])
    u = np.asarray(cfg.u_rest, dtype=float)  # the model's rest input: hover thrust, or CTBR's thrust and zero rates
    return np.tile(np.concatenate([x, u]), (cfg.ocp.N + 1, 1))


# --------------------------------------------------------------------------------------------
# Flying one case


@dataclass
class Result:
    config: str
    model: str
    case: str
    success: bool
    reason: str
    time_to_target_s: float | None
    max_tilt_deg: float
    max_error_m: float
    final_error_m: float
    failures: dict = field(default_factory=dict)  #: status name -> steps
    bad_commands: int = 0
    step_mean_us: float = 0.0
    step_max_us: float = 0.0


def _hold_time(ok: np.ndarray, t: np.ndarray, hold: float) -> float | None:
    """First time from which ``ok`` holds for ``hold`` seconds."""
    n = int(round(hold / CONTROL_DT))
    run = 0
    for i, good in enumerate(ok):
        run = run + 1 if good else 0
        if run > n:
            return float(t[i - n])
    return None


def fly_case(solver, cfg, case: Case, seed: int = SEED, plant=None, step: Callable | None = None) -> Result:
    """Fly one case with ``solver`` (built for ``cfg``); ``step(solver, x, yref)`` overrides the
    control step (default: set_reference, prepare, feedback, as :func:`nmpcgen.lab.experiment.fly`)."""
    from ..lab.learn import lab_reference, make_plant

    # the simulator with drag and noise; for a CTBR config behind its body-rate loop, along the CTBR
    # form of the reference
    plant = plant if plant is not None else make_plant("simplified", cfg.airframe, seed, cfg)
    plant.seed(seed)
    traj = lab_reference(case.track(cfg.airframe), cfg) if case.track is not None else None
    N, dtn = solver.N, solver.dt
    if case.x0 is None:
        xr, _ = traj.sample(0.0)
        x = xr.copy()
    else:
        x = case.x0.copy()
    x = plant.reset(x)
    fixed = hover_rows(cfg, case.target) if traj is None else None
    solver.reset(x)
    umin, umax = np.asarray(cfg.ocp.u_min), np.asarray(cfg.ocp.u_max)
    steps = int(round(case.duration / CONTROL_DT))
    kicks = {int(round(k[0] / CONTROL_DT)): k for k in case.kicks}
    ts, errs, atts, tilts, steps_us = [], [], [], [], []
    failures: dict = {}
    bad = 0
    raise_before = solver.raise_on_error
    solver.raise_on_error = False
    try:
        for i in range(steps + 1):
            t = i * CONTROL_DT
            if i in kicks:
                _, dv, dw = kicks[i]
                x = x.copy()
                x[7:10] += dv
                x[10:13] += dw
            if traj is None:
                ref_p, ref_q = case.target[:3], quat_axis_angle((0, 0, 1), float(case.target[3]))
                yref = fixed
            else:
                X, U = traj.sample_grid(t, dtn, N + 1)
                yref = np.hstack([X, U])
                ref_p, ref_q = X[0, :3], X[0, 3:7]
            ts.append(t)
            errs.append(float(np.linalg.norm(x[:3] - ref_p)))
            atts.append(float(attitude_error(x[3:7], ref_q)))
            tilts.append(float(tilt_deg(x)))
            if i == steps:
                break
            t0 = time.perf_counter_ns()
            if step is None:
                solver.set_reference(yref)
                solver.prepare()
                u = solver.feedback(x)
            else:
                u = step(solver, x, yref)
            steps_us.append((time.perf_counter_ns() - t0) * 1e-3)
            if solver.last_status != 0:
                name = solver.status_name(solver.last_status)
                failures[name] = failures.get(name, 0) + 1
            if not np.all(np.isfinite(u)) or np.any(u < umin - 1e-9) or np.any(u > umax + 1e-9):
                bad += 1
                u = np.clip(np.nan_to_num(u, nan=0.0), umin, umax)
            x = plant.step(x, u, CONTROL_DT)
            if not np.all(np.isfinite(x)) or np.linalg.norm(x[:3]) > 1e4:
                break
    finally:
        solver.raise_on_error = raise_before
    t = np.array(ts)
    err, att, tilt = np.array(errs), np.array(atts), np.array(tilts)
    ok = err < case.tol
    if case.yaw_check:
        ok &= att < YAW_TOL
    limit = tilt_limit(cfg)
    reasons = []
    t_hit = _hold_time(ok, t, HOLD_S)
    if t_hit is None:
        reasons.append(
            f"never within {case.tol} m" + (f" and {YAW_TOL} rad" if case.yaw_check else "") + f" for {HOLD_S:g} s"
        )
    if not ok[-1]:
        reasons.append(
            f"off target at the end ({err[-1]:.2f} m" + (f", {att[-1]:.2f} rad" if case.yaw_check else "") + ")"
        )
    for k in range(len(case.kicks)):  # after each kick: back on the reference before the next one
        t_end = case.kicks[k + 1][0] if k + 1 < len(case.kicks) else case.duration
        win = (t > t_end - HOLD_S - 1e-9) & (t < t_end - 1e-9)
        if not ok[win].all():
            reasons.append(f"not back within {case.tol} m before t = {t_end:g} s")
    judged = tilt[t >= case.tilt_grace_s]
    if judged.size and judged.max() > limit:
        reasons.append(f"tilted {judged.max():.0f} deg > limit {limit:g}")
    if bad:
        reasons.append(f"{bad} commands non-finite or out of bounds")
    if len(ts) < steps + 1:
        reasons.append("state diverged")
    su = np.array(steps_us) if steps_us else np.zeros(1)
    return Result(
        config=cfg.name,
        model="",
        case=case.name,
        success=not reasons,
        reason="; ".join(reasons),
        time_to_target_s=t_hit,
        max_tilt_deg=float(tilt.max()),
        max_error_m=float(err.max()),
        final_error_m=float(err[-1]),
        failures=failures,
        bad_commands=bad,
        step_mean_us=float(su.mean()),
        step_max_us=float(su.max()),
    )


# --------------------------------------------------------------------------------------------
# Solvers of the matrix


@dataclass
class Entry:
    label: str  #: "quad_paper / nominal"
    config_path: str
    model_path: str | None


def default_entries(root: Path) -> list[Entry]:
    """The shipped multirotor configs with rotor-thrust inputs, nominal, and quad_paper with the
    example residual (quad_ctbr's collective-thrust + body-rate inputs need another plant and
    reference: not in the matrix yet)."""
    root = Path(root)
    out = [
        Entry("quad_paper / nominal", str(root / "configs/quad_paper.toml"), None),
        Entry("quad_paper / N-3-32", str(root / "configs/quad_paper.toml"), str(root / "examples/residual_n3_32.pt")),
        Entry("race_quad / nominal", str(root / "configs/race_quad.toml"), None),
        Entry("hexa / nominal", str(root / "configs/hexa.toml"), None),
        Entry("quad_ctbr / nominal", str(root / "configs/quad_ctbr.toml"), None),
    ]
    return [e for e in out if Path(e.config_path).is_file() and (e.model_path is None or Path(e.model_path).is_file())]


def build_entry(entry: Entry, work: Path):
    import nmpcgen
    from ..config import load_config

    cfg = load_config(entry.config_path)
    tag = entry.label.replace(" / ", "_").replace("-", "").lower()
    out = nmpcgen.build(cfg, entry.model_path, out_dir=Path(work) / tag)
    return cfg, nmpcgen.load(out)


def run_matrix(
    entries: Sequence[Entry], work: Path, quick: bool = False, names=None, progress: bool = True
) -> list[Result]:
    results = []
    for e in entries:
        cfg, solver = build_entry(e, work)
        for case in cases(quick, names):
            r = fly_case(solver, cfg, case)
            r.model = e.label
            results.append(r)
            if progress:
                print(line(r), flush=True)
    return results


def line(r: Result) -> str:
    ttt = f"{r.time_to_target_s:5.2f} s" if r.time_to_target_s is not None else "   -   "
    fails = ", ".join(f"{k} {v}" for k, v in sorted(r.failures.items())) or "-"
    return (
        f"{r.model:<22} {r.case:<15} {'ok  ' if r.success else 'FAIL'} target {ttt} tilt "
        f"{r.max_tilt_deg:5.1f} deg  max err {r.max_error_m:7.2f} m  failures {fails}"
        + (f"  ({r.reason})" if r.reason else "")
    )


def markdown(results: Sequence[Result], meta: dict) -> str:
    out = [
        "# Closed-loop robustness matrix",
        "",
        f"Generated by `{meta['command']}` with nmpcgen {meta['version']} ({meta['seconds']:.0f} s). "
        f"Simulator: SimplifiedSim with drag, force/torque and motor noise; 50 Hz; every step "
        f"`set_reference` (a hover at the target, or the trajectory's window), `prepare`, `feedback`. "
        f"Success: within {HOVER_TOL} m of a hover target (yaw steps: also within {YAW_TOL} rad) or "
        f"{TRACK_TOL} m of a tracked reference, held {HOLD_S:g} s (after every kick) and at the end; "
        f"tilt within the config's limit; every command finite and inside its bounds.",
        "",
    ]
    ok = sum(r.success for r in results)
    out.append(f"**{ok} of {len(results)} cases succeed.**")
    out.append("")
    out.append(
        "| solver | case | success | time to target [s] | max tilt [deg] | max error [m] | "
        "failed steps by status | why not |"
    )
    out.append("|---|---|---|---|---|---|---|---|")
    for r in results:
        ttt = f"{r.time_to_target_s:.2f}" if r.time_to_target_s is not None else "–"
        fails = ", ".join(f"{k} {v}" for k, v in sorted(r.failures.items())) or "–"
        out.append(
            f"| {r.model} | {r.case} | {'yes' if r.success else '**no**'} | {ttt} | "
            f"{r.max_tilt_deg:.0f} | {r.max_error_m:.2f} | {fails} | {r.reason or '–'} |"
        )
    out.append("")
    out.append("Cases:")
    for c in CASES:
        out.append(f"- `{c.name}`: {c.what}")
    return "\n".join(out) + "\n"


def main(a) -> int:
    import sys
    from ..version import __version__

    from ..resources import config_file

    # the folder that holds configs/ and examples/: the checkout, or the installed package
    root = config_file("quad_paper").parent.parent
    work = Path(getattr(a, "work", None) or "generated/robust")
    names = getattr(a, "cases", None)
    names = [n for n in names.split(",") if n] if names else None
    t0 = time.perf_counter()
    results = run_matrix(default_entries(root), work, quick=a.quick, names=names)
    secs = time.perf_counter() - t0
    cmd = "nmpcgen bench robust" + (" --quick" if a.quick else "") + (f" --cases {','.join(names)}" if names else "")
    meta = {"command": cmd, "version": __version__, "seconds": secs}
    ok = sum(r.success for r in results)
    print(f"robustness matrix: {ok} of {len(results)} cases succeed ({secs:.0f} s)")
    data = {"meta": meta, "results": [asdict(r) for r in results]}
    if not a.quick and not names:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "robust.md").write_text(markdown(results, meta))
        print(f"wrote {out / 'robust.md'}", file=sys.stderr)
        costs = step_costs(root / "configs" / "quad_paper.toml", work / "costs")
        head = (
            "# Step time of the safeguards (nominal quad_paper, median prepare+feedback, interleaved rounds)\n\n"
            f"Generated by `{cmd}` with nmpcgen {__version__}; ratios are to the plain solver's calm flight "
            "in the same run. `solve`: one `Solver.solve(x0, max_iter=50, tol=1e-8)` from hover towards a "
            "2 m waypoint (not a control step: start-up and replanning).\n\n"
        )
        (out / "robust_costs.md").write_text(head + costs_markdown(costs))
        print(f"wrote {out / 'robust_costs.md'}", file=sys.stderr)
        cells = tracking_cells(root, work / "cells")
        head = (
            "# The paper's tracking cells before and with the [robust] safeguards\n\n"
            f"Generated by `{cmd}` with nmpcgen {__version__}: quad_paper, flown by the tracking table's "
            "`fly_cell` (speed labels, seeds, simulator with drag and noise). before: no safeguard and the "
            "paper's attitude weights; shipped: configs/quad_paper.toml as shipped. N-3-32: "
            "examples/residual_n3_32.pt.\n\n"
        )
        (out / "robust_tracking.md").write_text(head + tracking_markdown(cells))
        print(f"wrote {out / 'robust_tracking.md'}", file=sys.stderr)
        data["tracking_cells"] = cells
        data["step_costs"] = costs
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(data, indent=1) + "\n")
    return 0 if ok == len(results) else 1


# --------------------------------------------------------------------------------------------
# What the safeguards cost

#: the closed loop without any safeguard (nmpcgen before the [robust] table)
PLAIN = dict(
    attitude_error="components",
    position_clamp=0.0,
    jump_iterations=0,
    attitude_first=None,
    replan_tilt=None,
    tilt_max=0.0,
    approach_speed=0.0,
    lm=0.0,
    iterate_step=1.0,
)


def step_costs(config_path, work: Path, rounds: int = 5, steps: int = 150) -> list[dict]:
    """Median prepare + feedback time [us] of the nominal solver of ``config_path`` per variant,
    measured in interleaved rounds in one process: the shipped defaults against the plain solver
    on a well-behaved flight (the 5 m circle at 2 m/s, tracked within cm: no safeguard acts), and
    each safeguard where it acts (``jump_iterations``: every step's x0 off the prediction by 1 m/s;
    ``tilt_max``: a reference tilted 89 deg; ``lm``: always; ``solve``: one call)."""
    import dataclasses
    import gc

    import nmpcgen
    from ..config import load_config

    base = load_config(config_path)
    variants = {
        "plain (no safeguards)": PLAIN,
        "shipped defaults": {},
        "defaults + lm = 1e-3": {"lm": 1e-3},
    }
    solvers = {}
    for i, (label, rb) in enumerate(variants.items()):
        cfg = base.replace(name=f"cost{i}", robust=dataclasses.replace(base.robust, **rb))
        solvers[label] = (cfg, nmpcgen.load(nmpcgen.build(cfg, None, out_dir=Path(work) / f"cost{i}")))
    circle = SteadyCircle(2.0, 10.0, airframe=base.airframe)
    N = base.ocp.N

    def flight(solver, cfg, kind):
        X, U = circle.sample_grid(0.0, cfg.ocp.dt, N + 1)
        x = X[0].copy()
        solver.reset(x)
        ts = []
        for i in range(steps):
            t = i * CONTROL_DT
            X, U = circle.sample_grid(t, cfg.ocp.dt, N + 1)
            yref = np.hstack([X, U])
            if kind == "tilt":  # a reference tilted 89 deg about x: the tilt penalty (85 deg) acts at every node
                yref[:, 3:7] = quat_axis_angle((1, 0, 0), math.radians(89.0))
            xm = x.copy()
            if kind == "jump":
                xm[7] += 1.0 if i % 2 else -1.0
            t0 = time.perf_counter_ns()
            solver.set_reference(yref)
            solver.prepare()
            solver.feedback(xm)
            ts.append((time.perf_counter_ns() - t0) * 1e-3)
            x = solver.iterate()[0][1] if kind == "jump" else X[1]
        return float(np.median(ts))

    def solve_once(solver, cfg, kind):
        x = state()
        solver.reset(x)
        solver.set_reference(hover_rows(cfg, np.array([2.0, 0.0, 1.0, 0.0])))
        t0 = time.perf_counter_ns()
        solver.solve(x, max_iter=50, tol=1e-8)
        return (time.perf_counter_ns() - t0) * 1e-3

    kinds = ("calm", "jump", "tilt", "solve")
    rows = {(label, kind): [] for label in variants for kind in kinds}
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for _ in range(rounds):
            for label, kind in rows:
                cfg, s = solvers[label]
                s.raise_on_error = False
                rows[(label, kind)].append((solve_once if kind == "solve" else flight)(s, cfg, kind))
    finally:
        if gc_was:
            gc.enable()
    ref = float(np.median(rows[("plain (no safeguards)", "calm")]))
    out = []
    for (label, kind), v in rows.items():
        med = float(np.median(v))
        out.append({"variant": label, "flight": kind, "step_median_us": med, "ratio_to_plain_calm": med / ref})
    return out


#: the paper's attitude weights (configs/quad_paper.toml before the yaw-step fix raised q_w and q_z)
PAPER_Q = (10, 10, 10, 0.1, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05)
TRACKING_CELLS = (("circle", 7.0), ("circle", 12.0), ("lemniscate", 7.0), ("lemniscate", 12.0))


def tracking_cells(root: Path, work: Path) -> list[dict]:
    """The paper's tracking cells (evaluate.fly_cell: speed labels, seeds and simulator of the
    table) flown by quad_paper nominal and with the example residual, before the safeguards (no
    [robust] safeguard, the paper's attitude weights) and with the shipped config, in one run."""
    import dataclasses

    import nmpcgen
    from ..config import RobustConfig, load_config
    from ..lab.evaluate import fly_cell

    shipped = load_config(root / "configs" / "quad_paper.toml")
    before = shipped.replace(robust=RobustConfig(**PLAIN), ocp=dataclasses.replace(shipped.ocp, Q=PAPER_Q))
    models = {"nominal": None, "N-3-32": str(root / "examples" / "residual_n3_32.pt")}
    out = []
    for label, cfg in (("before", before), ("shipped", shipped)):
        for mname, mpath in models.items():
            c = cfg.replace(name=f"cell{label}{'n' if mpath is None else 'r'}")
            solver = nmpcgen.load(nmpcgen.build(c, mpath, out_dir=Path(work) / c.name))
            for track, speed in TRACKING_CELLS:
                cell, _ = fly_cell(solver, mname, track, speed, airframe=c.airframe)
                out.append(
                    {"config": label, "model": mname, "track": track, "speed": speed, "mean_mm": cell.mean_error_mm}
                )
            solver.close()
    return out


def tracking_markdown(rows) -> str:
    by = {(r["config"], r["model"], r["track"], r["speed"]): r["mean_mm"] for r in rows}
    lines = [
        "| model | track | speed | before: mean error [mm] | shipped: mean error [mm] | shipped / before |",
        "|---|---|---|---|---|---|",
    ]
    for m in ("nominal", "N-3-32"):
        for track, speed in TRACKING_CELLS:
            b, a = by[("before", m, track, speed)], by[("shipped", m, track, speed)]
            lines.append(f"| {m} | {track} | {speed:g} | {b:.1f} | {a:.1f} | {a / b:.2f} |")
    return "\n".join(lines) + "\n"


def costs_markdown(rows) -> str:
    what = {
        "calm": "calm (2 m/s circle)",
        "jump": "x0 off by 1 m/s every step",
        "tilt": "reference tilted 89 deg",
        "solve": "solve, hover to a 2 m waypoint (one call)",
    }
    lines = ["| solver | flight | step median [us] | / plain, calm |", "|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['variant']} | {what[r['flight']]} | {r['step_median_us']:.1f} | {r['ratio_to_plain_calm']:.2f} |"
        )
    return "\n".join(lines) + "\n"
