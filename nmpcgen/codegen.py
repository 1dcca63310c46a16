"""Render a solver's self-contained C artefact (DESIGN §6).

The artefact is the list of files in :data:`TEMPLATES` (template -> output, every output named
after the solver) plus the stage functions emitted from CasADi's graph and ``manifest.json``.
Rendering is deterministic (sorted keys, no timestamps, no host paths) and a file is written only
when its content changed, so ``make`` stays incremental.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import jinja2
import numpy as np

from . import __version__
from .checkflight import template_context as check_flight_context
from .config import Config
from .emit import emit_function
from .errors import ArtefactError, BuildError, ConfigError
from .layout import SlotLayout
from .ocp import layout_of, stage_functions

#: (template, output name pattern): the declarative list of rendered files.
TEMPLATES = [
    ("nmpc.h.j2", "{name}_nmpc.h"),
    ("nmpc.c.j2", "{name}_nmpc.c"),
    ("qp.h.j2", "{name}_qp.h"),
    ("qp.c.j2", "{name}_qp.c"),
    ("cffi.h.j2", "{name}_cffi.h"),
    ("Makefile.j2", "Makefile"),
    ("main.c.j2", "main_{name}.c"),
    ("README.md.j2", "README.md"),
    # the libtorch C++ runner (nmpcgen.deploy; README "Deploying on the board")
    ("runner/CMakeLists.txt.j2", "runner/CMakeLists.txt"),
    ("runner/runner.cpp.j2", "runner/runner_{name}.cpp"),
]
#: How the residual network reaches the C solver.
BACKENDS = {
    "taylor": "Taylor slots filled by torch (the linearizer) before prepare; any TorchScript model",
    "c-taylor": "Taylor slots of an MLP computed in the generated C inside prepare; no torch at run time",
    "casadi": "the exact MLP inside every RK4 stage (the 'naive' approach); no slots, no torch at run time",
}


def c_sources(name: str, backend: str = "taylor") -> list[str]:
    """C sources of the solver library (the cffi module and the example add their own)."""
    extra = [f"{name}_mlp.c"] if backend == "c-taylor" else []
    return [f"{name}_nmpc.c", f"{name}_qp.c", f"{name}_casadi.c", *extra]


STATUSES = [
    ("OK", 0, "success"),
    ("QP_MAXITER", 1, "QP iteration cap reached; fallback command returned"),
    ("QP_INFEASIBLE", 2, "QP infeasible (state bounds cannot be met); fallback command returned"),
    ("QP_NONCONVEX", 3, "condensed Hessian not positive definite"),
    ("NONFINITE_INPUT", 4, "NaN or Inf in x0, reference or iterate"),
    ("NONFINITE_SLOTS", 5, "NaN or Inf in the network slots"),
    ("NONFINITE_RESULT", 6, "NaN or Inf produced by linearisation or solve"),
    ("BAD_QUATERNION", 7, "x0's quaternion norm differs from 1 by more than the tolerance"),
    ("NOT_PREPARED", 8, "feedback called without a prepare since the last change"),
    ("BAD_ARGUMENT", 9, "NULL pointer argument"),
    ("NOMEM", 10, "allocation failed in create"),
]


def prototypes(p: str, tunable: bool = True) -> list[tuple[str, str]]:
    """(doc, prototype) of every exported function, in header order (``tunable``: with the run-time
    weights and bounds)."""
    s = f"{p}_nmpc_t"
    tune = [
        ("Set the cost weights at run time: the diagonals of Q (NX), R (NU) and Q_terminal (NX); a NULL "
         "pointer keeps that part. Q, Q_terminal >= 0 and R > 0, else BAD_ARGUMENT (nothing changed).",
         f"int {p}_nmpc_set_weights({s} *s, const double *q, const double *r, const double *q_terminal)"),
        ("Set the input bounds at run time (NU each; NULL keeps that side); u_min < u_max, else "
         "BAD_ARGUMENT (nothing changed). Clears the warm start.",
         f"int {p}_nmpc_set_bounds({s} *s, const double *u_min, const double *u_max)"),
        ("Copy out the current weights and bounds; any pointer may be NULL.",
         f"int {p}_nmpc_get_weights(const {s} *s, double *q, double *r, double *q_terminal, double *u_min, "
         f"double *u_max)"),
    ] if tunable else []
    return [
        ("Allocate and initialise a solver (iterate: at rest at the origin). The only allocation.",
         f"int {p}_nmpc_create({s} **s)"),
        ("Release a solver created by create (NULL is allowed).", f"void {p}_nmpc_free({s} *s)"),
        ("Reset the iterate to x0 at every node (NULL: at rest at the origin) and the rest input (hover thrust); "
         "clears the warm start.",
         f"int {p}_nmpc_reset({s} *s, const double *x0)"),
        ("Set the iterate: x (N+1) x NX, u N x NU.", f"int {p}_nmpc_set_iterate({s} *s, const double *x, const double *u)"),
        ("Copy out the iterate (predicted states and inputs); either pointer may be NULL.",
         f"int {p}_nmpc_get_iterate(const {s} *s, double *x, double *u)"),
        ("Set the reference: (N+1) x NY, row k = [xref_k, uref_k] (row N: only xref is used).",
         f"int {p}_nmpc_set_reference({s} *s, const double *yref)"),
        ("Network inputs z_k = phi(xbar_k, ubar_k) of the current iterate: N x NIN.",
         f"int {p}_nmpc_features(const {s} *s, double *z)"),
        ("Copy the network slots of all nodes: N x NSLOT (see the slot macros).",
         f"int {p}_nmpc_set_residual({s} *s, const double *slots)"),
        ("Pointer to the N x NSLOT slot buffer, to be filled in place before prepare.",
         f"double *{p}_nmpc_residual_buffer({s} *s)"),
        ("Set the run-time parameters of every node: NPAR values (see the NPAR macro for their layout).",
         f"int {p}_nmpc_set_parameters({s} *s, const double *par)"),
        ("Set the run-time parameters of node k (0 <= k < N): NPAR values, for time-varying ones.",
         f"int {p}_nmpc_set_stage_parameters({s} *s, int k, const double *par)"),
        ("Copy out the run-time parameters of all nodes: N x NPAR.",
         f"int {p}_nmpc_get_parameters(const {s} *s, double *par)"),
        *tune,
        ("Preparation phase: linearise, condense and factorise at the current iterate (prepare_start, then "
         "prepare_finish).", f"int {p}_nmpc_prepare({s} *s)"),
        ("First part of prepare, independent of the network: checks the iterate and computes the cost "
         "gradients. It may run while the network phase fills the slot buffer.",
         f"int {p}_nmpc_prepare_start({s} *s)"),
        ("Rest of prepare, once the slots are in: linearise, condense and factorise (runs prepare_start's "
         "part itself if the iterate or reference changed since).", f"int {p}_nmpc_prepare_finish({s} *s)"),
        ("Feedback phase: solve for the measured state x0 (NX), write the command u0 (NU).",
         f"int {p}_nmpc_feedback({s} *s, const double *x0, double *u0)"),
        ("Shift the iterate (and, with warm_start = shift, the working set) one node ahead.",
         f"int {p}_nmpc_shift({s} *s)"),
        ("Status and QP statistics of the last feedback.",
         f"int {p}_nmpc_get_info(const {s} *s, {p}_nmpc_info_t *info)"),
        ("Name of a status code.", f"const char *{p}_nmpc_status_string(int status)"),
    ]


def template_dir() -> Path:
    """Templates live in ``templates/`` at the repository top; the wheel maps them into
    ``nmpcgen/templates``."""
    here = Path(__file__).resolve().parent
    for cand in (here / "templates", here.parent / "templates"):
        if (cand / "nmpc.c.j2").is_file():
            return cand
    raise ArtefactError(f"nmpcgen templates not found next to {here}")


def _env() -> jinja2.Environment:
    return jinja2.Environment(loader=jinja2.FileSystemLoader(str(template_dir())),
                              undefined=jinja2.StrictUndefined, autoescape=False,
                              keep_trailing_newline=True, trim_blocks=True, lstrip_blocks=True)


def _fmt(v: float) -> str:
    return repr(float(v))


def sha256_bytes(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def sha256_file(path) -> str:
    return sha256_bytes(Path(path).read_bytes())


@dataclass
class Artefact:
    """What :func:`generate` produced: the folder, the files and the manifest."""

    out_dir: Path
    files: dict  # relative name -> bytes
    manifest: dict


def _casadi_source(cfg: Config, layout: SlotLayout, exact=None) -> tuple[str, str, list[str]]:
    p = cfg.name
    sf = stage_functions(cfg, layout, p, exact=exact)
    protos, defs = [], []
    for f, cname, doc in (
        (sf.dyn, f"{p}_casadi_dyn", "x_next = RK4(x, u; slots p)"),
        (sf.lin, f"{p}_casadi_lin", "x_next, A = dx_next/dx, B = dx_next/du (column-major)"),
        (sf.feat, f"{p}_casadi_feat", "z = phi(x, u), the network's input features"),
    ):
        proto, d = emit_function(f, cname, doc)
        protos.append(proto)
        defs.append(d)
    head = (f"/* {p}_casadi.h - per-node functions of solver \"{p}\", emitted by nmpcgen {__version__}\n"
            f" * from CasADi {ca.__version__} SX graphs (RK4 with the Taylor residual, its Jacobians, the\n"
            f" * feature map).  Inputs and outputs are dense column-major arrays. */\n"
            f"#ifndef {p.upper()}_CASADI_H\n#define {p.upper()}_CASADI_H\n\n"
            + "\n".join(protos) + f"\n\n#endif /* {p.upper()}_CASADI_H */\n")
    body = (f"/* {p}_casadi.c - per-node functions of solver \"{p}\", emitted by nmpcgen {__version__}\n"
            f" * from CasADi {ca.__version__} SX graphs with common-subexpression elimination. */\n"
            f"#include \"{p}_casadi.h\"\n\n#include <math.h>\n\n" + "\n".join(defs))
    return head, body, protos


def render(cfg: Config, layout: SlotLayout, backend: str = "taylor", model=None, tunable: bool = True) -> dict:
    """Render every file of the artefact in memory: returns {relative name: bytes}.

    ``model`` (a loaded TorchScript module) is needed by the ``c-taylor`` and ``casadi`` backends,
    which put the network itself into the C.  ``tunable=False`` compiles the weights and bounds in as
    constants, without set_weights / set_bounds (the code path before they existed, kept for the
    benchmark's comparison)."""
    if backend not in BACKENDS:
        raise ConfigError(f"backend: unknown backend {backend!r}; expected one of {sorted(BACKENDS)}")
    p = cfg.name
    mlp_files: dict[str, bytes] = {}
    mlp_work, mlp_real = 0, None
    exact = None
    if backend == "c-taylor":
        from . import ctaylor
        mh, mc, mlp_work = ctaylor.render(p, model, layout, cfg.ocp.N)
        mlp_real = ctaylor.precision(model)
        mlp_files = {f"{p}_mlp.h": mh.encode(), f"{p}_mlp.c": mc.encode()}
    elif backend == "casadi":
        from .residual import to_casadi
        exact = lambda z: to_casadi(model, z)  # noqa: E731
    ocp = cfg.ocp
    ng = 3 * ocp.N if ocp.rate_bound is not None else 0
    ctx = dict(
        p=p, P=p.upper(), version=__version__, nx=cfg.nx, nu=cfg.nu, N=ocp.N, dt=_fmt(ocp.dt),
        nv=ocp.N * cfg.nu, model=cfg.model, model_doc=cfg.spec.doc, x_rest=[_fmt(v) for v in cfg.x_rest],
        u_rest=[_fmt(v) for v in cfg.u_rest], v_index=cfg.spec.v_index, quat_index=cfg.spec.quaternion,
        rate_index=cfg.spec.rates, rest_input=cfg.spec.rest_input,
        ng=ng, order=layout.order, nin=layout.n_in, nout=layout.n_out,
        nslot=layout.nslot, slot_defines=layout.c_defines(p), statuses=STATUSES,
        prototypes=prototypes(p, tunable), tunable=tunable, npar=cfg.npar,
        runtime_parameters=cfg.runtime_parameters, par_names=[r[0] for r in cfg.runtime_parameters],
        par_nominal=[_fmt(v) for r in cfg.runtime_parameters for v in r[3]], Q=[_fmt(v) for v in ocp.Q], R=[_fmt(v) for v in ocp.R],
        QN=[_fmt(v) for v in ocp.Q_terminal], u_min=[_fmt(v) for v in ocp.u_min],
        u_max=[_fmt(v) for v in ocp.u_max],
        rate_bound=[_fmt(v) for v in ocp.rate_bound] if ocp.rate_bound is not None else [],
        max_iter=cfg.qp.max_iter,
        warm_start=cfg.qp.warm_start, quat_tol=_fmt(cfg.qp.quat_tol), fallback=cfg.qp.fallback,
        sources=c_sources(p, backend), backend=backend, mlp_work=mlp_work, mlp_real=mlp_real,
        residual=cfg.residual, layout=layout.to_dict(),
        # the runner: the network in libtorch (taylor), in the C (c-taylor: no libtorch), or none
        torch_net=bool(layout.order) and backend != "c-taylor", c_net=backend == "c-taylor",
        inputs=list(cfg.residual.inputs) if layout.order else [],
        outputs=list(cfg.residual.outputs) if layout.order else [],
        has_model=bool(layout.order),
        deploy=check_flight_context(),  # the runner's reference flight
    )
    h, c, casadi_protos = _casadi_source(cfg, layout, exact)
    ctx["casadi_prototypes"] = [pr.replace("restrict ", "") for pr in casadi_protos]
    env = _env()
    files: dict[str, bytes] = {}
    for tmpl, pattern in TEMPLATES:
        files[pattern.format(name=p)] = env.get_template(tmpl).render(**ctx).encode()
    files[f"{p}_casadi.h"] = h.encode()
    files[f"{p}_casadi.c"] = c.encode()
    files.update(mlp_files)
    return files


def make_manifest(cfg: Config, layout: SlotLayout, files: dict, model_sha: str | None,
                  extra: dict | None = None, backend: str = "taylor") -> dict:
    import torch  # versions only
    man = {
        "format": 1,
        "name": cfg.name,
        "versions": {"nmpcgen": __version__, "casadi": ca.__version__, "torch": torch.__version__,
                     "numpy": np.__version__, "python": platform.python_version()},
        "model": cfg.model,
        "dims": {"nx": cfg.nx, "nu": cfg.nu, "ny": cfg.nx + cfg.nu, "N": cfg.ocp.N, "dt": cfg.ocp.dt,
                 "nv": cfg.ocp.N * cfg.nu, "n_rate_bounds": 3 * cfg.ocp.N if cfg.ocp.rate_bound else 0},
        "residual": {"inputs": list(cfg.residual.inputs), "outputs": list(cfg.residual.outputs),
                     **layout.to_dict()} if layout.order else None,
        "backend": backend if model_sha else None,
        "parameters": {"npar": cfg.npar, "runtime": [
            {"name": n, "size": size, "offset": off, "nominal": vals} for n, size, off, vals in cfg.runtime_parameters]},
        "sources": c_sources(cfg.name, backend),
        "statuses": {name: value for name, value, _ in STATUSES},
        "config": _portable_config(cfg),
        "sha256": {"config": cfg.sha256(), "model": model_sha,
                   "files": {k: sha256_bytes(v) for k, v in sorted(files.items())}},
    }
    if extra:
        man.update(extra)
    return man


def model_file_name(cfg: Config) -> str | None:
    """Name of the copy of a user's model file in the artefact (``model = "file:PATH"``)."""
    return None if cfg.model_file is None else f"vehicle_{cfg.model_file.name}"


def _portable_config(cfg: Config) -> dict:
    """The config as the manifest records it: a user's model file names the artefact's copy."""
    d = cfg.to_dict()
    if cfg.model_file is not None:
        d["model"] = "file:" + model_file_name(cfg)
    return d


def write_if_changed(path: Path, data: bytes) -> bool:
    if path.is_file() and path.read_bytes() == data:
        return False
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return True


def write_artefact(out_dir: Path, files: dict, manifest: dict) -> None:
    """Write all files; the manifest last, so a folder without a valid manifest is never taken
    for a finished artefact."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, data in sorted(files.items()):
        (out_dir / name).parent.mkdir(parents=True, exist_ok=True)  # runner/
        write_if_changed(out_dir / name, data)
    write_if_changed(out_dir / "manifest.json",
                     (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode())
