"""The artefact folder and its manifest: the one module that writes, reads and checks them.

``manifest.json`` records the solver's name, versions, dims, slot layout, backend, C sources,
status codes, config and the sha256 of the model and of every file (see ``docs/design.md``,
"The artefact").  :mod:`nmpcgen.codegen` writes it through :func:`write_artefact`; the build,
the runtime, ``deploy`` and ``inspect`` read it through :func:`read_manifest` and
:func:`verify_artefact`.  Nothing here imports the compiler (CasADi, jinja2): the runtime uses it.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path

from .backends import backend_of
from .errors import ArtefactError

#: File name of the manifest inside the artefact folder.
MANIFEST = "manifest.json"
#: The manifest's format version.
FORMAT = 1
#: Keys a manifest must have to be read.
REQUIRED_KEYS = ("name", "dims", "sha256", "statuses")
_HEX64 = re.compile(r"[0-9a-f]{64}\Z")

#: (name, value, meaning) of every status code the generated C returns; the header's macros and
#: the manifest's "statuses" come from this list.
STATUSES = [
    ("OK", 0, "success"),
    ("QP_MAXITER", 1, "QP iteration cap reached; fallback command returned"),
    (
        "QP_INFEASIBLE",
        2,
        "a hard constraint cannot be met (e.g. already violated at x0 beyond what the inputs can "
        "repair): the QP is infeasible; fallback command returned",
    ),
    ("QP_NONCONVEX", 3, "condensed Hessian not positive definite"),
    ("NONFINITE_INPUT", 4, "NaN or Inf in x0, reference or iterate"),
    ("NONFINITE_SLOTS", 5, "NaN or Inf in the network slots"),
    ("NONFINITE_RESULT", 6, "NaN or Inf produced by linearisation or solve"),
    ("BAD_QUATERNION", 7, "x0's quaternion norm differs from 1 by more than the tolerance"),
    ("NOT_PREPARED", 8, "feedback called without a prepare since the last change"),
    ("BAD_ARGUMENT", 9, "NULL pointer argument"),
    ("NOMEM", 10, "allocation failed in create"),
    (
        "NOT_CONVERGED",
        11,
        "solve: max_iter SQP iterations without reaching the step tolerance; the iterate is the last one",
    ),
]


# ------------------------------------------------------------------------------------------------
# hashes and file writing


def sha256_bytes(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def sha256_file(path) -> str:
    return sha256_bytes(Path(path).read_bytes())


def write_if_changed(path: Path, data: bytes) -> bool:
    """Write ``data`` to ``path`` (atomically) unless it already holds exactly that; so ``make``
    stays incremental.  Returns whether it wrote."""
    path = Path(path)
    if path.is_file() and path.read_bytes() == data:
        return False
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return True


# ------------------------------------------------------------------------------------------------
# source lists


def c_sources(name: str, backend: str | None = "taylor") -> list[str]:
    """C sources of the solver library of backend ``backend`` (the cffi module and the example add
    their own)."""
    return [
        f"{name}_nmpc.c",
        f"{name}_qp.c",
        f"{name}_casadi.c",
        *(s.format(name=name) for s in backend_of(backend).extra_sources),
    ]


def c_headers(name: str, sources: list[str]) -> list[str]:
    """The headers of the library sources ``sources``: one per source, and the cffi declarations."""
    return [s[:-2] + ".h" for s in sources] + [f"{name}_cffi.h"]


def artefact_sources(art_dir, name: str) -> list[str]:
    """The solver's C sources as the artefact's manifest lists them (older manifests without the
    list, or no manifest yet: the default list)."""
    mpath = Path(art_dir) / MANIFEST
    if mpath.is_file():
        try:
            srcs = json.loads(mpath.read_text()).get("sources")
        except ValueError:
            srcs = None
        if srcs:
            return list(srcs)
    return c_sources(name)


# ------------------------------------------------------------------------------------------------
# the manifest


def make_manifest(cfg, layout, files: dict, model_sha: str | None, backend: str = "taylor") -> dict:
    """The manifest of an artefact of config ``cfg`` with slot layout ``layout`` whose files are
    ``files`` ({relative name: bytes}, the manifest itself not among them)."""
    import platform

    import casadi as ca  # versions only (the compiler's side: the runtime never calls this)
    import numpy as np
    import torch

    from .codegen import qp_solver_of
    from .constraints import layout as constraint_layout
    from .version import __version__

    cons = constraint_layout(cfg)

    return {
        "format": FORMAT,
        "name": cfg.name,
        "versions": {
            "nmpcgen": __version__,
            "casadi": ca.__version__,
            "torch": torch.__version__,
            "numpy": np.__version__,
            "python": platform.python_version(),
        },
        "model": cfg.model,
        "dims": {
            "nx": cfg.nx,
            "nu": cfg.nu,
            "ny": cfg.nx + cfg.nu,
            "N": cfg.ocp.N,
            "dt": cfg.ocp.dt,
            "nv": cfg.ocp.N * cfg.nu,
            "ng": cons.ng,
            "ns": cons.ns,
            "ncp": cons.ncp,
        },
        "qp_solver": qp_solver_of(cfg),
        # the fraction of each RTI step the iterate takes ([robust] iterate_step, resolved)
        "iterate_step": cfg.robust.iterate_step_for(cons.ng > 0),
        "constraints": cons.to_dict(),
        "residual": {"inputs": list(cfg.residual.inputs), "outputs": list(cfg.residual.outputs), **layout.to_dict()}
        if layout.order
        else None,
        "backend": backend if model_sha else None,
        "parameters": {
            "npar": cfg.npar,
            "runtime": [
                {"name": n, "size": size, "offset": off, "nominal": vals, "positive": n in cfg.positive_parameters}
                for n, size, off, vals in cfg.runtime_parameters
            ],
        },
        "sources": c_sources(cfg.name, backend),
        "statuses": {name: value for name, value, _ in STATUSES},
        "config": _portable_config(cfg),
        "sha256": {
            "config": cfg.sha256(),
            "model": model_sha,
            "files": {k: sha256_bytes(v) for k, v in sorted(files.items())},
        },
    }


def model_file_name(cfg) -> str | None:
    """Name of the copy of a user's model file in the artefact (``model = "file:PATH"``)."""
    return None if cfg.model_file is None else f"vehicle_{cfg.model_file.name}"


def _portable_config(cfg) -> dict:
    """The config as the manifest records it: a user's model file names the artefact's copy."""
    d = cfg.to_dict()
    if cfg.model_file is not None:
        d["model"] = "file:" + model_file_name(cfg)
    return d


def manifest_bytes(manifest: dict) -> bytes:
    """The manifest as ``manifest.json`` holds it (sorted keys, two-space indent, final newline)."""
    return (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode()


def write_artefact(out_dir, files: dict, manifest: dict) -> None:
    """Write all files, the manifest last, so a folder without a valid manifest is never taken for
    a finished artefact."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, data in sorted(files.items()):
        (out_dir / name).parent.mkdir(parents=True, exist_ok=True)  # runner/
        write_if_changed(out_dir / name, data)
    write_if_changed(out_dir / MANIFEST, manifest_bytes(manifest))


def add_file(art_dir, name: str, data: bytes) -> Path:
    """Write file ``name`` into a finished artefact and record its sha256 in the manifest (the test
    vectors, written after the build)."""
    art_dir = Path(art_dir)
    path = art_dir / name
    write_if_changed(path, data)
    man = json.loads((art_dir / MANIFEST).read_text())
    man["sha256"]["files"][name] = sha256_bytes(data)
    man["sha256"]["files"] = dict(sorted(man["sha256"]["files"].items()))
    write_if_changed(art_dir / MANIFEST, manifest_bytes(man))
    return path


def read_manifest(art_dir) -> dict:
    """The manifest of the artefact in ``art_dir``; :class:`ArtefactError` if the folder, the file
    or one of :data:`REQUIRED_KEYS` is missing, the file is not JSON or breaks the schema
    (:func:`schema_problem`: keys and types), so no caller meets a KeyError or a TypeError."""
    art_dir = Path(art_dir)
    mpath = art_dir / MANIFEST
    if not art_dir.is_dir():
        raise ArtefactError(f"{art_dir}: artefact folder not found")
    if not mpath.is_file():
        hint = (
            " (an interrupted build left it half-moved; run nmpcgen build again)"
            if (art_dir / ".nmpcgen-build.json").is_file()
            else ""
        )
        raise ArtefactError(f"{mpath}: manifest not found; is {art_dir} a complete nmpcgen artefact?{hint}")
    try:
        man = json.loads(mpath.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise ArtefactError(f"{mpath}: not valid JSON ({exc})") from None
    for key in REQUIRED_KEYS:
        if not isinstance(man, dict) or key not in man:
            raise ArtefactError(f"{mpath}: missing key {key!r}")
    problem = schema_problem(man)
    if problem is not None:
        raise ArtefactError(f"{mpath}: {problem}")
    return man


def verify_artefact(art_dir, man: dict | None = None) -> dict:
    """Check that every file listed in the manifest exists with its recorded sha256; returns the
    manifest."""
    art_dir = Path(art_dir)
    man = man or read_manifest(art_dir)
    for rel, digest in sorted(man["sha256"]["files"].items()):
        f = art_dir / rel
        if not f.is_file():
            raise ArtefactError(f"{f}: listed in the manifest but missing")
        got = sha256_file(f)
        if got != digest:
            raise ArtefactError(
                f"{f}: content changed since generation (sha256 {got[:12]}..., "
                f"manifest records {digest[:12]}...); regenerate with nmpcgen build"
            )
    return man


# ------------------------------------------------------------------------------------------------
# the manifest's schema, and files beside it


def safe_relative(rel) -> bool:
    """``rel`` is a relative path that stays inside its folder (no ``..``, not absolute, not empty)."""
    if not isinstance(rel, str) or not rel or "\\" in rel or "\x00" in rel:
        return False
    p = Path(rel)
    return not p.is_absolute() and ".." not in p.parts and "." not in rel.split("/") and rel == p.as_posix()


def manifest_problem(man) -> str | None:
    """Why ``man`` (parsed JSON) is not an nmpcgen manifest that may claim files, or None.  The
    full schema check is :func:`nmpcgen.solver.read_manifest`'s; this one asks only what the build
    needs to trust the file list: format 1, a solver name and ``sha256.files`` naming relative
    paths with sha256 digests."""
    from .config import NAME_RE

    if not isinstance(man, dict):
        return f"expected a JSON object, got {type(man).__name__}"
    if man.get("format") != 1:
        return f"format: expected 1, got {man.get('format')!r}"
    name = man.get("name")
    if not isinstance(name, str) or not NAME_RE.match(name):
        return f"name: expected a solver name, got {name!r}"
    files = man.get("sha256", {}).get("files") if isinstance(man.get("sha256"), dict) else None
    if not isinstance(files, dict) or not files:
        return "sha256.files: expected an object of file names and digests"
    for rel, digest in files.items():
        if not safe_relative(rel):
            return f"sha256.files: {rel!r} is not a relative path inside the folder"
        if not isinstance(digest, str) or not _HEX64.match(digest):
            return f"sha256.files[{rel!r}]: expected a sha256 hex digest, got {digest!r}"
    return None


def _is_int(v, lo=0) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= lo


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and v == v and abs(v) != float("inf")


def schema_problem(man) -> str | None:
    """The first way ``man`` (parsed ``manifest.json``) breaks the manifest's schema, as
    "field: expected ..., got ...", or None."""

    def got(v):
        return f"got {type(v).__name__} {v!r}"[:120]

    problem = manifest_problem(man)
    if problem is not None:
        return problem
    name = man["name"]
    req = {"versions": dict, "dims": dict, "statuses": dict, "sha256": dict, "sources": list}
    for key, typ in req.items():
        if not isinstance(man.get(key), typ):
            return f"{key}: expected {'an object' if typ is dict else 'a list'}, {got(man.get(key))}"
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in man["versions"].items()):
        return "versions: expected names and version strings"
    d = man["dims"]
    for key in ("nx", "nu", "ny", "N", "nv"):
        if not _is_int(d.get(key), 1 if key in ("nx", "nu", "ny", "N") else 0):
            return (
                f"dims.{key}: expected a {'positive' if key in ('nx', 'nu', 'ny', 'N') else 'non-negative'} "
                f"integer, {got(d.get(key))}"
            )
    if not _is_num(d.get("dt")) or d["dt"] <= 0:
        return f"dims.dt: expected a positive number, {got(d.get('dt'))}"
    if not all(isinstance(k, str) and _is_int(v) for k, v in man["statuses"].items()):
        return "statuses: expected status names and non-negative integers"
    cons = man.get("constraints")
    if cons is not None:
        if not isinstance(cons, dict):
            return f"constraints: expected an object or null, {got(cons)}"
        for key in ("ng", "ns", "ncp"):
            if not _is_int(cons.get(key), 0):
                return f"constraints.{key}: expected a non-negative integer, {got(cons.get(key))}"
    res = man.get("residual")
    if res is not None:
        if not isinstance(res, dict):
            return f"residual: expected an object or null, {got(res)}"
        for key in ("inputs", "outputs"):
            if not isinstance(res.get(key), list) or not all(isinstance(v, str) for v in res[key]):
                return f"residual.{key}: expected a list of block names, {got(res.get(key))}"
        if res.get("order") not in (1, 2) or isinstance(res.get("order"), bool):
            return f"residual.order: expected 1 or 2, {got(res.get('order'))}"
        for key in ("n_in", "n_out", "nslot"):
            if not _is_int(res.get(key), 1):
                return f"residual.{key}: expected a positive integer, {got(res.get(key))}"
        offs = res.get("offsets")
        if not isinstance(offs, dict):
            return f"residual.offsets: expected an object, {got(offs)}"
        for key in ("zbar", "gbar", "J"):
            if not _is_int(offs.get(key)):
                return f"residual.offsets.{key}: expected a non-negative integer, {got(offs.get(key))}"
        if offs.get("H") is not None and not _is_int(offs["H"]):
            return f"residual.offsets.H: expected a non-negative integer or null, {got(offs['H'])}"
    if man.get("backend") is not None and not isinstance(man["backend"], str):
        return f"backend: expected a backend name or null, {got(man['backend'])}"
    files = man["sha256"]["files"]
    for src in man["sources"]:
        if (
            not isinstance(src, str)
            or not safe_relative(src)
            or not src.endswith(".c")
            or not src.startswith(f"{name}_")
            or "/" in src
        ):
            return f"sources: {src!r} is not a C source of solver {name!r}"
        if src not in files:
            return f"sources: {src!r} is not listed in sha256.files"
    if not man["sources"]:
        return "sources: expected the solver's C sources, got an empty list"
    for h in (f"{name}_nmpc.h", f"{name}_cffi.h"):
        if h not in files:
            return f"sha256.files: the solver's header {h!r} is not listed (is name {name!r} right?)"
    model = man["sha256"].get("model")
    if model is not None and not (isinstance(model, str) and _HEX64.match(model)):
        return f"sha256.model: expected a sha256 hex digest or null, {got(model)}"
    return None


def unlisted(art_dir, man: dict) -> list[str]:
    """Files in an artefact folder that its manifest does not list (besides the manifest): never
    verified and never compiled; ``inspect`` and ``load`` name them."""
    from .outdir import listing

    listed = set(man["sha256"]["files"]) | {MANIFEST}
    return [f for f in listing(art_dir) if f not in listed]


def describe_unlisted(names: list[str], limit: int = 8) -> str:
    shown = ", ".join(names[:limit]) + (f" and {len(names) - limit} more" if len(names) > limit else "")
    return f"{len(names)} file(s) not in the manifest (not verified, never compiled): {shown}"
