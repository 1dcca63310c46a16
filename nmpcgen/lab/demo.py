"""``make demo`` / ``nmpcgen demo``: build the nominal and the learned solver and fly both.

Builds the shipped ``quad_paper.toml`` (package data, :mod:`nmpcgen.resources`) twice, without a
residual and with the shipped example residual (``residual_n3_32.pt``), flies the lemniscate at
3 m/s average speed (the fastest whose reference thrusts stay in [0, 1] for the paper's airframe)
in the simplified simulator (drag and noise on) at 50 Hz with each, prints the tracking errors and
the per-phase step times and writes one plot: the reference with both flown paths (top view) and
both position errors over time.  A missing example model is a :class:`~nmpcgen.errors.ModelError`,
never a silent nominal-only demo; ``--nominal`` flies the nominal solver alone on purpose.
``--log-csv FILE`` / ``--log-bag DIR`` also write the last flight (the learned controller's) as a log
(:mod:`nmpcgen.lab.logs`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_comparison(flights: dict, path, title: str = "") -> Path:
    """One PNG: the reference and every flown path (top view), and every flight's position error
    over time.  ``flights`` maps a label to a :class:`nmpcgen.lab.experiment.Flight` (same reference)."""
    from ..bench.reporting import pyplot, save_figure

    plt = pyplot()

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.5))
    first = next(iter(flights.values()))
    styles = ["C3", "C0", "C2", "C1"]
    # a wide grey band under the flown paths, so it stays visible where a path tracks it closely
    a.plot(
        first.x_ref[:, 0], first.x_ref[:, 1], color="0.75", lw=5, solid_capstyle="round", label="reference", zorder=1
    )
    for (label, f), c in zip(flights.items(), styles):
        a.plot(f.x[:, 0], f.x[:, 1], c, lw=1.2, label=f"{label} (mean {1000 * f.mean_error:.0f} mm)", zorder=2)
    a.set_xlabel("x [m]")
    a.set_ylabel("y [m]")
    a.set_aspect("equal", adjustable="datalim")
    a.legend(fontsize=8, loc="upper center", ncol=3, bbox_to_anchor=(0.5, -0.13))
    a.set_title(title or "top view")
    a.grid(True, alpha=0.3)
    for (label, f), c in zip(flights.items(), styles):
        dt = f.t[1] - f.t[0] if len(f.t) > 1 else 0.02
        tt = np.arange(len(f.position_error)) * dt
        b.plot(tt, 1000 * f.position_error, c, lw=1.1, label=label)
    b.set_xlabel("t [s]")
    b.set_ylabel("position error [mm]")
    b.set_ylim(bottom=0)
    b.grid(True, alpha=0.3)
    b.legend(fontsize=8)
    b.set_title("position error over time")
    fig.tight_layout()
    path = save_figure(fig, path, dpi=90)
    return path


def run_demo(args) -> int:
    from .. import resources
    from . import trajectories as tr
    from ..config import load_config
    from .experiment import fly
    from ..pipeline import build
    from .learn import check_lab_model, lab_reference, make_plant
    from ..solver import load

    cfg_path = Path(args.config) if args.config else resources.config_file()
    nominal_only = bool(getattr(args, "nominal", False))
    if nominal_only and args.model:
        from ..errors import ConfigError

        raise ConfigError("demo: give either --model or --nominal, not both")
    model = None if nominal_only else (Path(args.model) if args.model else resources.example_model())
    out = Path(args.output) if args.output else Path("generated") / "demo"
    cfg = load_config(cfg_path)
    check_lab_model(cfg, "demo")
    variants = {"nominal": None} if nominal_only else {"nominal": None, "learned": model}
    traj = tr.lemniscate(v_avg=3.0, heading="zero_rate")  # feasible thrusts; see trajectories
    flights, failures = {}, 0
    for label, m in variants.items():
        folder = out / label
        print(f"building {cfg_path.name} {'with ' + str(m) if m else '(nominal, no residual model)'} -> {folder}")
        build(cfg, m, folder)
        solver = load(folder, threads=1)
        plant = make_plant("simplified", cfg.airframe, 0, cfg)  # a CTBR config: the body-rate loop too
        print(
            f"flying a lemniscate (r = 5 m, v_avg = {traj.v_avg:.1f} m/s, {traj.duration:.0f} s) at 50 Hz "
            f"in the simplified simulator with drag and noise, {label} controller ..."
        )
        f = fly(solver, plant, lab_reference(traj, cfg))
        print(f"  {label}: {f.summary()}")
        for k, v in f.phase_us.items():
            print(f"  {k:<12} median {np.median(v):7.1f} us   p99 {np.percentile(v, 99):7.1f} us")
        flights[label] = f
        failures += f.failures
    if len(flights) == 2:
        n, lrn = flights["nominal"].mean_error, flights["learned"].mean_error
        print(
            f"  the learned residual cuts the mean position error from {1000 * n:.1f} mm to {1000 * lrn:.1f} mm "
            f"({n / max(lrn, 1e-12):.1f}x)"
        )
    if getattr(args, "log_csv", None):  # the last flight: the learned controller's, or the nominal alone
        print(f"  flight log (CSV): {f.to_csv(args.log_csv)}")
    if getattr(args, "log_bag", None):
        print(f"  flight log (ROS 2 bag): {f.to_rosbag2(args.log_bag)}")
    png = plot_comparison(flights, out / "demo_lemniscate.png", title=f"{cfg.name}: lemniscate {traj.v_avg:.1f} m/s")
    print(f"  plot: {png}")
    return 0 if failures == 0 else 6
