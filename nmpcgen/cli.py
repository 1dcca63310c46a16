"""Command line: ``nmpcgen build | inspect | demo | bench ...`` (also ``python -m nmpcgen``).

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
    out = build(cfg, a.model, a.output, compile=not a.no_compile)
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


def _cmd_demo(a) -> int:
    from .demo import run_demo
    return run_demo(a)


def _cmd_bench(a) -> int:
    from . import bench
    return bench.main(a)


def make_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="nmpcgen", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    b = sub.add_parser("build", help="generate and compile a solver from a config and a TorchScript model")
    b.add_argument("config", help="TOML config file")
    b.add_argument("--model", help="TorchScript residual model (torch.jit.save); without it a nominal solver")
    b.add_argument("-o", "--output", help="output folder (default generated/<name>)")
    b.add_argument("--no-compile", action="store_true", help="only generate the C artefact")
    b.set_defaults(func=_cmd_build)
    i = sub.add_parser("inspect", help="print dims, slot layout and versions of a generated solver")
    i.add_argument("dir")
    i.add_argument("--json", action="store_true", help="print the whole manifest")
    i.set_defaults(func=_cmd_inspect)
    d = sub.add_parser("demo", help="build the default example solver and fly it")
    d.add_argument("--config", default=None)
    d.add_argument("--model", default=None)
    d.add_argument("-o", "--output", default=None)
    d.set_defaults(func=_cmd_demo)
    be = sub.add_parser("bench", help="benchmarks (see nmpcgen bench --help)")
    be.add_argument("what", choices=["qp"], help="qp: RTI step against CasADi QP solvers")
    be.add_argument("--quick", action="store_true")
    be.add_argument("--json", default=None, help="also write the figures as JSON to this path")
    be.add_argument("--out", default="benchmarks/results")
    be.set_defaults(func=_cmd_bench)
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
