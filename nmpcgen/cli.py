"""Command line: ``nmpcgen build | inspect | pack | demo | bench | collect | train | eval ...`` (also ``python -m nmpcgen``).

Exit codes: 0 success, 2 bad config or arguments, 3 bad model, 4 bad artefact, 5 build failure,
6 solver failure, 1 anything unexpected.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .errors import ConfigError, NmpcgenError


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # bad arguments are bad input: exit code 2 like ConfigError
        self.print_usage(sys.stderr)
        print(f"nmpcgen: error: {message}", file=sys.stderr)
        raise SystemExit(ConfigError.exit_code)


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
    print(f"dims       nx={d['nx']} nu={d['nu']} N={d['N']} dt={d['dt']} nv={d['nv']} "
          f"rate bounds={d['n_rate_bounds']}")
    res = man.get("residual")
    if res:
        print(f"residual   inputs={','.join(res['inputs'])} outputs={','.join(res['outputs'])} "
              f"order={res['order']} n_in={res['n_in']} n_out={res['n_out']} nslot={res['nslot']}")
        print(f"slots      {json.dumps(res['offsets'])}; {res['J_order']}")
    else:
        print("residual   none (nominal solver)")
    print("versions   " + " ".join(f"{k}={v}" for k, v in sorted(man["versions"].items())))
    print(f"model      sha256 {man['sha256']['model'] or '-'}")
    print(f"files      {len(man['sha256']['files'])} verified against the manifest")
    return 0


def _cmd_pack(a) -> int:
    from . import deploy
    out = Path(a.output) if a.output else Path(f"{Path(a.dir).resolve().name}.tar.gz")
    for note in deploy.pack_warnings(a.dir):
        print(f"nmpcgen: note: {note}", file=sys.stderr)
    deploy.pack(a.dir, out, prefix=a.prefix)
    print(f"packed {len(deploy.bundle_files(a.dir))} files of {a.dir} into {out} ({out.stat().st_size / 1024:.0f} KiB)")
    return 0


def _cmd_demo(a) -> int:
    from .demo import run_demo
    return run_demo(a)


def _cmd_bench(a) -> int:
    if a.what == "scaling":
        from . import scaling
        return scaling.main(a)
    from . import bench
    return bench.main(a)


def _cmd_collect(a) -> int:
    from . import learn
    return learn.main_collect(a)


def _cmd_train(a) -> int:
    from . import learn
    return learn.main_train(a)


def _cmd_eval(a) -> int:
    from . import evaluate
    return evaluate.main(a)


def _add_learning_parsers(sub) -> None:
    """collect / train / eval (nmpcgen.learn, nmpcgen.evaluate)."""
    c = sub.add_parser("collect", help="fly the nominal solver to random targets in the simulator; write a "
                                       "labelled residual dataset (.npz)")
    c.add_argument("--config", help="TOML config (default configs/quad_paper.toml)")
    c.add_argument("-o", "--output", default="generated/residual_data.npz", help="dataset file (.npz)")
    c.add_argument("--samples", type=int, default=20000, help="control steps to record (50 Hz; default 20000)")
    c.add_argument("--seed", type=int, default=0, help="seed of the targets and the plant's noise")
    c.add_argument("--plant", choices=["simplified", "drag", "perfect"], default="simplified",
                   help="simplified: drag and noise (default); drag: drag only; perfect: neither")
    c.add_argument("--targets", choices=["pass", "stop"], default="pass",
                   help="fly through the targets (default) or come to rest at each")
    c.add_argument("--no-progress", action="store_true")
    c.set_defaults(func=_cmd_collect)
    t = sub.add_parser("train", help="train a residual model (N-L-W tanh MLP, user factory, or sparse GP) on a "
                                     "dataset; export TorchScript")
    t.add_argument("data", help="dataset from nmpcgen collect")
    t.add_argument("--config", help="TOML config whose residual spec the model serves (default configs/quad_paper.toml)")
    t.add_argument("-o", "--output", default="generated/residual.pt", help="model file (TorchScript)")
    t.add_argument("--layers", type=int, default=3, help="hidden layers L of an N-L-W MLP (default 3)")
    t.add_argument("--width", type=int, default=32, help="hidden width W (default 32)")
    t.add_argument("--activation", default="tanh")
    t.add_argument("--factory", help="module:function (or file.py:function) returning an nn.Module for (n_in, n_out)")
    t.add_argument("--gp", type=int, metavar="M", help="a sparse-GP baseline with M inducing points per output axis")
    t.add_argument("--gp-inputs", choices=["axis", "all"], default="axis",
                   help="GP i sees feature i only (default) or all features")
    t.add_argument("--lr", type=float, default=1e-4)
    t.add_argument("--batch", type=int, default=64)
    t.add_argument("--max-epochs", type=int, default=1000)
    t.add_argument("--patience", type=int, default=50, help="epochs without validation improvement before stopping")
    t.add_argument("--loss-weights", metavar="W,W,...",
                   help="one weight per output for its term of the MSE (default: equal), e.g. 1,1,0.1 to "
                        "weight a noisy body-z label down")
    t.add_argument("--val-fraction", type=float, default=0.2)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    t.add_argument("--report", help="training report JSON (default <output>.json, plot beside it)")
    t.add_argument("--no-progress", action="store_true")
    t.set_defaults(func=_cmd_train)
    e = sub.add_parser("eval", help="closed-loop tracking error and step time (paper Table III); one configuration "
                                    "or, with --table, the whole table")
    e.add_argument("--model", action="append",
                   help="nominal, perfect (the nominal controller in the disturbance-free simulator, as in the "
                        "paper), exact (the simulator's exact disturbance as the residual), gp20, gp20_all, n3_32, "
                        "n4_64, n5_128, or a .pt file (repeat or comma-separate)")
    e.add_argument("--track", action="append", choices=["circle", "lemniscate"])
    e.add_argument("--speed", action="append", help="speed label(s) [m/s] (repeat or comma-separate)")
    e.add_argument("--table", action="store_true", help="all models, tracks and speeds; write eval.md/json/png")
    e.add_argument("--quick", action="store_true", help="a reduced table: less data and training, speeds 2, 7, 12")
    e.add_argument("--speed-def", choices=["paper", "peak"], default="paper",
                   help="paper: the paper's code's v_max (default); peak: the reference's true peak speed")
    e.add_argument("--duration", type=float, help="fly only the first seconds of each reference")
    e.add_argument("--config", help="TOML config (default configs/quad_paper.toml)")
    e.add_argument("--data", help="dataset for training named models (default <work>/data.npz, collected if missing)")
    e.add_argument("--work", help="folder for data, trained models and solvers (default generated/eval)")
    e.add_argument("--samples", type=int, help="samples to collect when the dataset is missing")
    e.add_argument("--max-epochs", type=int, help="training epochs at most for named MLPs")
    e.add_argument("--retrain", action="store_true", help="train named models again even if present")
    e.add_argument("--mlp-inputs", metavar="F,F,...",
                   help="residual inputs of the named MLPs (default: v_body,u where the config's residual is "
                        "v_body -> a_body, as the paper's code; 'config': the config's inputs)")
    e.add_argument("--jobs", type=int, help="models trained at once, one process and torch thread each "
                                           "(default: 2, or 1 on a one-core machine); the results do not depend on it")
    e.add_argument("--seed", type=int, default=0, help="seed of data collection and training")
    e.add_argument("--out", default="benchmarks/results", help="folder of the table's files (with --table)")
    e.add_argument("--json", help="write every cell as JSON here")
    e.add_argument("--md", help="write the markdown table here")
    e.add_argument("--plot", help="folder for one top-view PNG per flight")
    e.add_argument("--no-progress", action="store_true")
    e.set_defaults(func=_cmd_eval)


def make_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="nmpcgen", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    b = sub.add_parser("build", help="generate and compile a solver from a config and a TorchScript model")
    b.add_argument("config", help="TOML config file")
    b.add_argument("--model", help="TorchScript residual model (torch.jit.save); without it a nominal solver")
    b.add_argument("-o", "--output", help="output folder (default generated/<name>)")
    b.add_argument("--no-compile", action="store_true", help="only generate the C artefact")
    b.add_argument("--backend", default="taylor", choices=["taylor", "c-taylor", "casadi"],
                   help="taylor: slots from torch (default); c-taylor: MLP slots computed in the C; "
                        "casadi: the exact MLP in every RK4 stage (the naive approach)")
    b.set_defaults(func=_cmd_build)
    i = sub.add_parser("inspect", help="print dims, slot layout and versions of a generated solver")
    i.add_argument("dir")
    i.add_argument("--json", action="store_true", help="print the whole manifest")
    i.set_defaults(func=_cmd_inspect)
    pk = sub.add_parser("pack", help="bundle an artefact's sources (C, Makefile, runner, vectors, models) as a .tar.gz")
    pk.add_argument("dir", help="artefact folder (from nmpcgen build)")
    pk.add_argument("-o", "--output", help="bundle file (default <dir name>.tar.gz)")
    pk.add_argument("--prefix", help="top folder inside the bundle (default: the solver's name)")
    pk.set_defaults(func=_cmd_pack)
    d = sub.add_parser("demo", help="build the default example solver and fly it")
    d.add_argument("--config", default=None)
    d.add_argument("--model", default=None)
    d.add_argument("-o", "--output", default=None)
    d.set_defaults(func=_cmd_demo)
    be = sub.add_parser("bench", help="benchmarks (see nmpcgen bench --help)")
    be.add_argument("what", choices=["qp", "scaling"], help="qp: RTI step against CasADi QP solvers; "
                                                            "scaling: control rate against network size")
    be.add_argument("--quick", action="store_true")
    be.add_argument("--models-only", action="store_true",
                    help="qp: only the vehicle models' step side by side (compiled-in weights, run-time "
                         "parameters, CTBR); writes models.md")
    be.add_argument("--json", default=None, help="also write the figures as JSON to this path")
    be.add_argument("--out", default="benchmarks/results")
    be.set_defaults(func=_cmd_bench)
    _add_learning_parsers(sub)
    return p


def main(argv=None) -> int:
    args = make_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except NmpcgenError as exc:
        print(f"nmpcgen: {type(exc).__name__}: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
