"""Command line: ``nmpcgen init | build | inspect | pack | demo | bench | collect | train | eval`` (also ``python -m nmpcgen``).

Exit codes: 0 success, 2 bad config or arguments, 3 bad model, 4 bad artefact, 5 build failure,
6 solver failure, 1 anything unexpected.  Every error is one line on stderr; ``--debug`` (anywhere
on the command line) adds the traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
import traceback
from pathlib import Path

from .errors import ConfigError, NmpcgenError


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # bad arguments are bad input: exit code 2 like ConfigError
        self.print_usage(sys.stderr)
        print(f"nmpcgen: error: {message}", file=sys.stderr)
        raise SystemExit(ConfigError.exit_code)


def _cmd_init(a) -> int:
    from . import resources

    files = resources.init_project(a.dir, config=a.config, with_model=not a.no_model)
    print(f"wrote {', '.join(str(f) for f in files)}")
    cfg = files[0]
    model = f" --model {files[1]}" if len(files) > 1 else ""
    print(f"next: edit {cfg}, then  nmpcgen build {cfg}{model} -o {Path(a.dir) / 'generated'}")
    return 0


def _cmd_build(a) -> int:
    from .pipeline import build
    from .config import load_config
    import time

    t0 = time.perf_counter()
    cfg = load_config(a.config)
    out = build(cfg, a.model, a.output, compile=not a.no_compile, backend=a.backend)
    dt = time.perf_counter() - t0
    size = sum(f.stat().st_size for f in out.iterdir() if f.suffix in (".c", ".h"))
    print(f"built solver {cfg.name!r} in {out} ({dt:.2f} s, {size / 1024:.0f} KiB of C)")
    return 0


def _cmd_inspect(a) -> int:
    from .solver import read_manifest, verify_artefact

    man = read_manifest(a.dir)
    verify_artefact(a.dir, man)
    if a.json:
        print(json.dumps(man, indent=2, sort_keys=True))
        return 0
    d = man["dims"]
    print(f"solver     {man['name']}  ({a.dir})")
    print(f"model      {man.get('model', 'quadrotor')}")
    print(
        f"dims       nx={d['nx']} nu={d['nu']} N={d['N']} dt={d['dt']} nv={d['nv']} "
        f"constraint rows={d.get('ng', 0)} slacks={d.get('ns', 0)}"
    )
    if "qp_solver" in man:
        step = man.get("iterate_step", 1.0)
        print(
            f"rti        qp solver {man['qp_solver']}; the iterate takes "
            + ("the whole step" if step >= 1.0 else f"{step:g} of each step, the command all of it")
            + " ([robust] iterate_step)"
        )
    res = man.get("residual")
    if res:
        print(
            f"residual   inputs={','.join(res['inputs'])} outputs={','.join(res['outputs'])} "
            f"order={res['order']} n_in={res['n_in']} n_out={res['n_out']} nslot={res['nslot']}"
        )
        print(f"slots      {json.dumps(res['offsets'])}; {res.get('J_order', '')}")
    else:
        print("residual   none (nominal solver)")
    print("versions   " + " ".join(f"{k}={v}" for k, v in sorted(man["versions"].items())))
    print(f"model.pt   sha256 {man['sha256']['model'] or '- (no residual model)'}")
    print(f"files      {len(man['sha256']['files'])} verified against the manifest")
    from .artefact import describe_unlisted, unlisted

    extra = unlisted(a.dir, man)
    if extra:
        print(f"unlisted   {describe_unlisted(extra)}")
    return 0


def _cmd_pack(a) -> int:
    from . import deploy

    out = Path(a.output) if a.output else Path(f"{Path(a.dir).resolve().name}.tar.gz")
    deploy.check_bundle_path(a.dir, out)
    for note in deploy.pack_warnings(a.dir):
        print(f"nmpcgen: note: {note}", file=sys.stderr)
    deploy.pack(a.dir, out, prefix=a.prefix)
    print(f"packed {len(deploy.bundle_files(a.dir))} files of {a.dir} into {out} ({out.stat().st_size / 1024:.0f} KiB)")
    return 0


def _cmd_demo(a) -> int:
    from .lab.demo import run_demo

    return run_demo(a)


#: ``nmpcgen bench`` options that only ``bench qp`` reads.
QP_BENCH_OPTIONS = ("models_only", "rows_only", "constraints_only", "before")


def _cmd_bench(a) -> int:
    if a.what != "qp":
        given = [o for o in QP_BENCH_OPTIONS if getattr(a, o, None)]
        if given:
            flag = "--" + given[0].replace("_", "-")
            raise ConfigError(f"bench {a.what}: {flag} applies to bench qp only")
    if a.out is None:
        a.out = f"bench_{a.what}"
    if a.what == "scaling":
        from .bench import scaling

        return scaling.main(a)
    if a.what == "robust":
        from .bench import robust

        return robust.main(a)
    from .bench import qp

    return qp.main(a)


def _cmd_collect(a) -> int:
    from .lab import learn

    return learn.main_collect(a)


def _cmd_train(a) -> int:
    from .lab import learn

    return learn.main_train(a)


def _cmd_eval(a) -> int:
    from .lab import evaluate

    return evaluate.main(a)


def _cmd_import(a) -> int:
    from .lab import logs
    from .lab.learn import _cli_config

    if not a.config:
        raise ConfigError("import: give --config, the config whose residual the dataset labels")
    cfg = _cli_config(a.config)
    motors = None
    if a.motors is not None:
        try:
            motors = [int(v) for v in a.motors.split(",")]
        except ValueError:
            raise ConfigError(
                f"--motors: expected 4 comma-separated integers, e.g. 0,1,2,3, got {a.motors!r}"
            ) from None
    opts = {"motors": motors}
    if a.format == "ulog":
        opts.update(pwm_min=a.pwm_min, pwm_max=a.pwm_max)
    elif a.format == "rosbag2":
        opts.update(odom_topic=a.odom_topic, command_topic=a.command_topic, twist_frame=a.twist_frame)
    out = Path(a.output)
    ds = logs.import_logs(cfg, a.logs, a.format, out, control_dt=a.control_dt, window=a.window, **opts)
    p = ds.provenance
    print(
        f"imported {len(ds)} samples ({len(ds) * a.control_dt:.1f} s of flight from {len(a.logs)} log(s), peak "
        f"speed {p['speed_max']:.1f} m/s) -> {out} ({out.stat().st_size / 1e6:.2f} MB)"
    )
    return 0


def _add_import_parser(sub) -> None:
    m = sub.add_parser("import", help="a residual dataset (.npz) from recorded flight logs (PX4 ULog, ROS 2 bag, CSV)")
    m.add_argument("logs", nargs="+", metavar="LOG", help="log file(s) (a ROS 2 bag: its folder); each is a segment")
    m.add_argument(
        "--format",
        required=True,
        choices=["ulog", "rosbag2", "csv"],
        help="log format: ulog (PX4), rosbag2 (a ROS 2 bag folder) or csv",
    )
    m.add_argument("--config", help="TOML config whose residual (features, outputs, airframe) the labels are for")
    m.add_argument("-o", "--output", required=True, help="dataset file (.npz)")
    m.add_argument(
        "--control-dt",
        type=float,
        default=0.02,
        help="control period of the labels [s] (default 0.02, as nmpcgen collect flies)",
    )
    m.add_argument(
        "--window",
        type=float,
        default=0.05,
        help="Savitzky-Golay window [s] (default 0.05: longer smooths noisy logs more, and blurs the "
        "thrust steps of each control period)",
    )
    m.add_argument("--motors", metavar="I,J,K,L", help="the log's motor index of each of the config's rotors")
    m.add_argument("--pwm-min", type=float, default=1000.0, help="ulog actuator_outputs: PWM of zero thrust")
    m.add_argument("--pwm-max", type=float, default=2000.0, help="ulog actuator_outputs: PWM of full thrust")
    m.add_argument("--odom-topic", default="/odom", help="rosbag2: nav_msgs/msg/Odometry topic (default /odom)")
    m.add_argument(
        "--command-topic",
        default="/command",
        help="rosbag2: std_msgs/msg/Float32MultiArray or Float64MultiArray of normalised rotor "
        "thrusts (default /command)",
    )
    m.add_argument(
        "--twist-frame",
        choices=["child", "world"],
        default="child",
        help="rosbag2: frame of the odometry twist (default child, the body, as REP 147)",
    )
    m.set_defaults(func=_cmd_import)


#: help of collect's and eval's --heading (the reference generators' yaw profile)
_HEADING_HELP = (
    "the references' yaw: zero_rate (default; no rotation about body z), yaw0 (yaw 0), velocity "
    "(facing the direction of travel), a constant yaw in degrees (e.g. 90), or your yaw function "
    "FILE.py:FUNC / package.module:FUNC of the time t [s] (an array) returning the yaw [rad], or "
    "(yaw, yaw', yaw'')"
)


def _add_learning_parsers(sub) -> None:
    """collect / train / eval (nmpcgen.lab.learn, nmpcgen.lab.evaluate)."""
    c = sub.add_parser(
        "collect",
        help="fly the nominal solver to random targets in the simulator; write a labelled residual dataset (.npz)",
    )
    c.add_argument("--config", help="TOML config (default configs/quad_paper.toml)")
    c.add_argument("-o", "--output", default="generated/residual_data.npz", help="dataset file (.npz)")
    c.add_argument("--samples", type=int, default=20000, help="control steps to record (50 Hz; default 20000)")
    c.add_argument("--seed", type=int, default=0, help="seed of the targets and the plant's noise")
    c.add_argument(
        "--plant",
        default="simplified",
        metavar="PLANT",
        help="simplified: the built-in simulator with drag and noise (default); drag: drag only; "
        "perfect: neither; or your own plant: FILE.py:FACTORY or package.module:FACTORY, "
        "called as FACTORY(config, seed) (see examples/plants/rotor_lag.py)",
    )
    c.add_argument(
        "--targets",
        choices=["pass", "stop"],
        default="pass",
        help="fly through the targets (default) or come to rest at each",
    )
    c.add_argument("--heading", default="zero_rate", metavar="YAW", help=_HEADING_HELP)
    c.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="parts collected at once, one process each (default 1; "
        "needs --save-every); the dataset does not depend on it",
    )
    c.add_argument(
        "--save-every",
        type=int,
        default=None,
        metavar="N",
        help="collect in parts of N samples, each flying its own targets and saved to <output>.parts/ "
        "as it completes (default: one part, the single flight of earlier versions)",
    )
    c.add_argument(
        "--solver-dir",
        metavar="DIR",
        help="build the nominal solver here and keep it (a later collect reuses it when up to date); "
        "default: a temporary folder, removed at the end",
    )
    c.add_argument(
        "--resume",
        action="store_true",
        help="keep the parts an interrupted collection left in <output>.parts/ and fly only the rest",
    )
    c.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    c.set_defaults(func=_cmd_collect)
    t = sub.add_parser(
        "train",
        help="train a residual model (N-L-W tanh MLP, user factory, or sparse GP) on a dataset; export TorchScript",
    )
    t.add_argument("data", nargs="+", help="dataset(s) from nmpcgen collect or nmpcgen import (several are merged)")
    t.add_argument(
        "--config", help="TOML config whose residual spec the model serves (default: the config the datasets record)"
    )
    t.add_argument(
        "--allow-other-config",
        action="store_true",
        help="train on datasets collected for another config than --config, relabelling their flights",
    )
    t.add_argument("-o", "--output", default="generated/residual.pt", help="model file (TorchScript)")
    t.add_argument("--layers", type=int, default=3, help="hidden layers L of an N-L-W MLP (default 3)")
    t.add_argument("--width", type=int, default=32, help="hidden width W (default 32)")
    t.add_argument("--activation", default="tanh", help="hidden activation of the MLP (default tanh)")
    t.add_argument("--factory", help="module:function (or file.py:function) returning an nn.Module for (n_in, n_out)")
    t.add_argument("--gp", type=int, metavar="M", help="a sparse-GP baseline with M inducing points per output axis")
    t.add_argument(
        "--gp-inputs",
        choices=["axis", "all"],
        default="axis",
        help="GP i sees feature i only (default) or all features",
    )
    t.add_argument("--lr", type=float, default=1e-4, help="Adam learning rate (default 1e-4)")
    t.add_argument("--batch", type=int, default=64, help="minibatch size (default 64)")
    t.add_argument("--max-epochs", type=int, default=1000, help="training epochs at most (default 1000)")
    t.add_argument("--patience", type=int, default=50, help="epochs without validation improvement before stopping")
    t.add_argument(
        "--loss-weights",
        metavar="W,W,...",
        help="one weight per output for its term of the MSE (default: equal), e.g. 1,1,0.1 to "
        "weight a noisy body-z label down",
    )
    t.add_argument(
        "--val-fraction",
        type=float,
        default=0.2,
        help="share of the dataset held out for validation, in whole blocks of flight (default 0.2)",
    )
    t.add_argument("--seed", type=int, default=0, help="seed of the split, the initial weights and the batches")
    t.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    t.add_argument("--report", help="training report JSON (default <output>.json, plot beside it)")
    t.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    t.set_defaults(func=_cmd_train)
    e = sub.add_parser(
        "eval",
        help="closed-loop tracking error and step time (paper Table III); one configuration "
        "or, with --table, the whole table",
    )
    e.add_argument(
        "--model",
        action="append",
        help="nominal, perfect (the nominal controller in the disturbance-free simulator, as in the "
        "paper), exact (the simulator's exact disturbance as the residual), gp20, gp20_all, n3_32, "
        "n4_64, n5_128, or a .pt file (repeat or comma-separate); NAME@BACKEND builds that model's solver "
        "with another backend (e.g. n3_32@c-exact: the exact network's linearisation)",
    )
    e.add_argument(
        "--track",
        action="append",
        choices=["circle", "lemniscate"],
        help="reference track(s) (repeat; default circle, with --table both)",
    )
    e.add_argument("--speed", action="append", help="speed label(s) [m/s] (repeat or comma-separate)")
    e.add_argument("--table", action="store_true", help="all models, tracks and speeds; write eval.md/json/png")
    e.add_argument("--quick", action="store_true", help="a reduced table: less data and training, speeds 2, 7, 12")
    e.add_argument(
        "--speed-def",
        choices=["paper", "peak"],
        default="paper",
        help="paper: the paper's code's v_max (default); peak: the reference's true peak speed",
    )
    e.add_argument("--heading", default="zero_rate", metavar="YAW", help=_HEADING_HELP)
    e.add_argument("--duration", type=float, help="fly only the first seconds of each reference")
    e.add_argument(
        "--trajectory",
        metavar="FILE.csv",
        help="fly this tabulated reference instead of the circle/lemniscate: CSV with columns t,x,y,z "
        "and optionally vx,vy,vz, ax,ay,az, yaw (see nmpcgen.lab.tabulated)",
    )
    e.add_argument(
        "--plant",
        default="simplified",
        metavar="PLANT",
        help="the plant every model flies (the 'perfect' row excepted) and named models' data is "
        "collected in: simplified (default), drag, or FILE.py:FACTORY / package.module:FACTORY "
        "called as FACTORY(config, seed)",
    )
    e.add_argument("--config", help="TOML config (default configs/quad_paper.toml)")
    e.add_argument("--data", help="dataset for training named models (default <work>/data.npz, collected if missing)")
    e.add_argument("--work", help="folder for data, trained models and solvers (default generated/eval)")
    e.add_argument("--samples", type=int, help="samples to collect when the dataset is missing")
    e.add_argument("--max-epochs", type=int, help="training epochs at most for named MLPs")
    e.add_argument("--retrain", action="store_true", help="train named models again even if present")
    e.add_argument(
        "--mlp-inputs",
        metavar="F,F,...",
        help="residual inputs of the named MLPs (default: v_body,u where the config's residual is "
        "v_body -> a_body, as the paper's code; 'config': the config's inputs)",
    )
    e.add_argument(
        "--jobs",
        type=int,
        help="models trained at once, one process and torch thread each "
        "(default: 2, or 1 on a one-core machine); the results do not depend on it",
    )
    e.add_argument("--seed", type=int, default=0, help="seed of data collection and training")
    e.add_argument("--out", default="eval", help="folder of the table's files (with --table; default ./eval)")
    e.add_argument("--json", help="write every cell as JSON here")
    e.add_argument("--md", help="write the markdown table here")
    e.add_argument("--plot", help="folder for one top-view PNG per flight")
    e.add_argument(
        "--log-csv", metavar="DIR", help="folder for one CSV flight log per flight (eval_<model>_<track>_<speed>.csv)"
    )
    e.add_argument(
        "--log-bag", metavar="DIR", help="folder for one ROS 2 bag per flight (eval_<model>_<track>_<speed>)"
    )
    e.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    e.set_defaults(func=_cmd_eval)


DESCRIPTION = (
    "Compile a trained residual network (TorchScript) and a vehicle config (TOML)\n"
    "into an embedded real-time-iteration NMPC solver in C."
)
EPILOG = """\
start here:
  nmpcgen init myquad                       a starter config and the example model in ./myquad
  nmpcgen build myquad/quad_paper.toml --model myquad/residual_n3_32.pt -o myquad/generated
  nmpcgen demo                              nominal and learned controller on a lemniscate

exit codes: 0 success, 1 unexpected error, 2 bad config or arguments, 3 bad model,
4 bad artefact, 5 build failure, 6 solver failure.
--debug (any position): print the traceback of an error as well.
"nmpcgen COMMAND --help" describes each command's options."""


def make_parser() -> argparse.ArgumentParser:
    """The argparse parser of every command (used by :func:`main` and by the docs)."""
    from . import __version__

    p = _Parser(
        prog="nmpcgen", description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--version", action="version", version=f"nmpcgen {__version__}", help="print the version and exit")
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Parser, metavar="COMMAND")
    n = sub.add_parser("init", help="copy a starter config and the example residual model into a folder")
    n.add_argument("dir", help="folder to write into (created if missing; existing files are never overwritten)")
    n.add_argument(
        "--config",
        default="quad_paper",
        help="which shipped config: quad_paper (default; the example model fits it), race_quad, double_integrator",
    )
    n.add_argument("--no-model", action="store_true", help="copy only the config, not the example model")
    n.set_defaults(func=_cmd_init)
    b = sub.add_parser("build", help="generate and compile a solver from a config and a TorchScript model")
    b.add_argument("config", help="TOML config file")
    b.add_argument("--model", help="TorchScript residual model (torch.jit.save); without it a nominal solver")
    b.add_argument("-o", "--output", help="output folder (default generated/<name>)")
    b.add_argument("--no-compile", action="store_true", help="only generate the C artefact")
    b.add_argument(
        "--backend",
        default="taylor",
        choices=["taylor", "c-taylor", "c-exact", "casadi"],
        help="taylor: slots from torch (default); c-taylor: MLP slots computed in the C; "
        "c-exact: the MLP's value and Jacobian at every RK4 stage point, in the C (exact, no Taylor order); "
        "casadi: the exact MLP in every RK4 stage (the naive approach)",
    )
    b.set_defaults(func=_cmd_build)
    i = sub.add_parser("inspect", help="print dims, slot layout and versions of a generated solver")
    i.add_argument("dir", help="artefact folder (from nmpcgen build)")
    i.add_argument("--json", action="store_true", help="print the whole manifest")
    i.set_defaults(func=_cmd_inspect)
    pk = sub.add_parser("pack", help="bundle an artefact's sources (C, Makefile, runner, vectors, models) as a .tar.gz")
    pk.add_argument("dir", help="artefact folder (from nmpcgen build)")
    pk.add_argument("-o", "--output", help="bundle file (default <dir name>.tar.gz)")
    pk.add_argument("--prefix", help="top folder inside the bundle (default: the solver's name)")
    pk.set_defaults(func=_cmd_pack)
    d = sub.add_parser(
        "demo",
        help="build the nominal and the learned example solver and fly both on a lemniscate; plot the comparison",
    )
    d.add_argument("--config", default=None, help="TOML config (default: the shipped quad_paper.toml)")
    d.add_argument(
        "--model",
        default=None,
        help="TorchScript residual for the learned controller (default: the shipped example model)",
    )
    d.add_argument("--nominal", action="store_true", help="fly only the nominal controller (no residual model)")
    d.add_argument(
        "-o", "--output", default=None, help="folder of the two solvers and the plot (default generated/demo)"
    )
    d.add_argument("--log-csv", metavar="FILE.csv", help="write the flight as CSV (see nmpcgen.lab.logs)")
    d.add_argument("--log-bag", metavar="DIR", help="write the flight as a ROS 2 bag (a new folder)")
    d.set_defaults(func=_cmd_demo)
    be = sub.add_parser("bench", help="benchmarks (see nmpcgen bench --help)")
    be.add_argument(
        "what",
        choices=["qp", "scaling", "robust"],
        help="qp: RTI step against CasADi QP solvers; scaling: control rate against network size; "
        "robust: closed-loop robustness matrix (waypoint steps, large errors, kicks)",
    )
    be.add_argument("--quick", action="store_true", help="a shorter run: fewer horizons, repeats, models or cases")
    be.add_argument(
        "--models-only",
        action="store_true",
        help="qp: only the vehicle models' step side by side (compiled-in weights, run-time "
        "parameters, CTBR); writes models.md",
    )
    be.add_argument(
        "--rows-only",
        action="store_true",
        help="qp: only the dense and Riccati solvers side by side on hard constraint rows (a floor that "
        "never binds, a binding tilt and speed limit); writes rows.md",
    )
    be.add_argument(
        "--constraints-only",
        action="store_true",
        help="qp: only the RTI step with and without constraint rows (tilt, speed, two soft spheres) and "
        "the constrained flights with and without the iterate step; writes constraints.md",
    )
    be.add_argument(
        "--before",
        type=Path,
        default=None,
        metavar="TREE",
        help="qp --constraints-only: also time the unconstrained solver built by this source tree (a folder with "
        "the nmpcgen and templates packages, e.g. git archive REV | tar -x -C TREE): the regression check",
    )
    be.add_argument("--json", default=None, help="also write the figures as JSON to this path")
    be.add_argument(
        "--out",
        default=None,
        help="folder of the results (markdown table, plot; default ./bench_qp, ./bench_scaling or ./bench_robust)",
    )
    be.add_argument(
        "--work",
        default=None,
        help="scaling, robust: folder of the solver builds (default generated/scaling, generated/robust); "
        "bench qp builds in a temporary folder it removes",
    )
    be.add_argument("--cases", default=None, help="robust: comma-separated case names (default: all)")
    be.add_argument(
        "--models",
        default=None,
        help="scaling: comma-separated network names of the study (e.g. N-3-32,N-4-64,N-5-128; default: all, or "
        "the quick set with --quick)",
    )
    be.set_defaults(func=_cmd_bench)
    _add_learning_parsers(sub)
    _add_import_parser(sub)
    return p


#: Packages of the optional extras (pyproject.toml), so a missing one names the extra to install.
_EXTRAS = {"matplotlib": "experiments", "tqdm": "experiments"}


#: Operating-system errors the CLI reports as bad input (exit 2): a path that is not what the
#: command needs.  Any other unexpected exception is an internal error (exit 1).
_INPUT_OS_ERRORS = (FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError, FileExistsError)


def main(argv=None) -> int:
    """Run one command; returns its exit code.  Errors print one line (``nmpcgen: Class: message``) and
    a hint; ``--debug`` prints the traceback as well."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    if debug:
        argv.remove("--debug")
    args = make_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except NmpcgenError as exc:
        if debug:
            traceback.print_exc()
        print(f"nmpcgen: {type(exc).__name__}: {exc}", file=sys.stderr)
        return exc.exit_code
    except ModuleNotFoundError as exc:
        extra = _EXTRAS.get((exc.name or "").split(".")[0])
        if extra is None:
            raise
        print(
            f"nmpcgen: {args.cmd} needs the Python package {exc.name!r}, which is not installed; install "
            f"the extra: pip install 'nmpcgen[{extra}]'",
            file=sys.stderr,
        )
        return 1
    except KeyboardInterrupt:
        return 130
    except _INPUT_OS_ERRORS as exc:
        if debug:
            traceback.print_exc()
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"nmpcgen: ConfigError: {where}{exc.strerror or exc}", file=sys.stderr)
        return ConfigError.exit_code
    except Exception as exc:  # noqa: BLE001 - the CLI never shows a traceback unless asked
        if debug:
            traceback.print_exc()
        first = (str(exc).strip().splitlines() or [""])[0]
        print(f"nmpcgen: internal error: {type(exc).__name__}: {first}", file=sys.stderr)
        print(
            "nmpcgen: hint: this is a bug in nmpcgen or an input it does not check yet; rerun with --debug "
            "for the traceback and report it",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
