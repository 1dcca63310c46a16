"""``make demo`` / ``nmpcgen demo``: build the default solver and fly a lemniscate.

Builds ``configs/quad_paper.toml`` with the example residual in ``examples/`` if there is one
(otherwise the nominal solver), flies the lemniscate at 3 m/s average speed (the fastest whose reference thrusts stay in [0, 1]
for the paper's airframe) in the simplified
simulator (drag and noise on) at 50 Hz, prints the tracking error and the per-phase step times and
writes a top-view plot; ``--log-csv FILE`` / ``--log-bag DIR`` also write the flight as a log
(:mod:`nmpcgen.lab.logs`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def run_demo(args) -> int:
    from . import trajectories as tr
    from ..config import load_config
    from .experiment import fly, plot_flight
    from ..pipeline import build
    from .sim import SimplifiedSim
    from ..solver import load

    cfg_path = Path(args.config) if args.config else ROOT / "configs" / "quad_paper.toml"
    model = args.model
    if model is None and (ROOT / "examples" / "residual_n3_32.pt").is_file():
        model = ROOT / "examples" / "residual_n3_32.pt"
    out = Path(args.output) if args.output else Path("generated") / "demo"
    cfg = load_config(cfg_path)
    print(f"building {cfg_path.name} {'with ' + str(model) if model else '(nominal, no residual model)'} -> {out}")
    build(cfg, model, out)
    solver = load(out, threads=1)
    traj = tr.lemniscate(v_avg=3.0, heading="zero_rate")  # feasible thrusts; see trajectories
    plant = SimplifiedSim(seed=0)
    print(
        f"flying a lemniscate (r = 5 m, v_avg = {traj.v_avg:.1f} m/s, {traj.duration:.0f} s) at 50 Hz "
        f"in the simplified simulator with drag and noise ..."
    )
    f = fly(solver, plant, traj)
    print(f"  {f.summary()}")
    for k, v in f.phase_us.items():
        print(f"  {k:<12} median {np.median(v):7.1f} us   p99 {np.percentile(v, 99):7.1f} us")
    if getattr(args, "log_csv", None):
        print(f"  flight log (CSV): {f.to_csv(args.log_csv)}")
    if getattr(args, "log_bag", None):
        print(f"  flight log (ROS 2 bag): {f.to_rosbag2(args.log_bag)}")
    png = out / "demo_lemniscate.png"
    plot_flight(f, png, title=f"{cfg.name}: lemniscate {traj.v_avg:.1f} m/s")
    print(f"  plot: {png}")
    return 0 if f.failures == 0 else 6
