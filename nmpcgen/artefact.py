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
from pathlib import Path

from .backends import backend_of
from .errors import ArtefactError

#: File name of the manifest inside the artefact folder.
MANIFEST = "manifest.json"
#: The manifest's format version.
FORMAT = 1
#: Keys a manifest must have to be read.
REQUIRED_KEYS = ("name", "dims", "sha256", "statuses")

#: (name, value, meaning) of every status code the generated C returns; the header's macros and
#: the manifest's "statuses" come from this list.
STATUSES = [
    ("OK", 0, "success"),
    ("QP_MAXITER", 1, "QP iteration cap reached; fallback command returned"),
    ("QP_INFEASIBLE", 2, "a hard constraint cannot be met (e.g. already violated at x0 beyond what the inputs can "
     "repair): the QP is infeasible; fallback command returned"),
    ("QP_NONCONVEX", 3, "condensed Hessian not positive definite"),
    ("NONFINITE_INPUT", 4, "NaN or Inf in x0, reference or iterate"),
    ("NONFINITE_SLOTS", 5, "NaN or Inf in the network slots"),
    ("NONFINITE_RESULT", 6, "NaN or Inf produced by linearisation or solve"),
    ("BAD_QUATERNION", 7, "x0's quaternion norm differs from 1 by more than the tolerance"),
    ("NOT_PREPARED", 8, "feedback called without a prepare since the last change"),
    ("BAD_ARGUMENT", 9, "NULL pointer argument"),
    ("NOMEM", 10, "allocation failed in create"),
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
    return [f"{name}_nmpc.c", f"{name}_qp.c", f"{name}_casadi.c",
            *(s.format(name=name) for s in backend_of(backend).extra_sources)]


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

    from .constraints import layout as constraint_layout
    from .version import __version__
    return {
        "format": FORMAT,
        "name": cfg.name,
        "versions": {"nmpcgen": __version__, "casadi": ca.__version__, "torch": torch.__version__,
                     "numpy": np.__version__, "python": platform.python_version()},
        "model": cfg.model,
        "dims": {"nx": cfg.nx, "nu": cfg.nu, "ny": cfg.nx + cfg.nu, "N": cfg.ocp.N, "dt": cfg.ocp.dt,
                 "nv": cfg.ocp.N * cfg.nu, "ng": constraint_layout(cfg).ng, "ns": constraint_layout(cfg).ns,
                 "ncp": constraint_layout(cfg).ncp},
        "constraints": constraint_layout(cfg).to_dict(),
        "residual": {"inputs": list(cfg.residual.inputs), "outputs": list(cfg.residual.outputs),
                     **layout.to_dict()} if layout.order else None,
        "backend": backend if model_sha else None,
        "sources": c_sources(cfg.name, backend),
        "statuses": {name: value for name, value, _ in STATUSES},
        "config": cfg.to_dict(),
        "sha256": {"config": cfg.sha256(), "model": model_sha,
                   "files": {k: sha256_bytes(v) for k, v in sorted(files.items())}},
    }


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
    or one of :data:`REQUIRED_KEYS` is missing or the file is not JSON."""
    art_dir = Path(art_dir)
    mpath = art_dir / MANIFEST
    if not art_dir.is_dir():
        raise ArtefactError(f"{art_dir}: artefact folder not found")
    if not mpath.is_file():
        raise ArtefactError(f"{mpath}: manifest not found; is {art_dir} a complete nmpcgen artefact?")
    try:
        man = json.loads(mpath.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise ArtefactError(f"{mpath}: not valid JSON ({exc})") from None
    for key in REQUIRED_KEYS:
        if key not in man:
            raise ArtefactError(f"{mpath}: missing key {key!r}")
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
            raise ArtefactError(f"{f}: content changed since generation (sha256 {got[:12]}..., "
                                f"manifest records {digest[:12]}...); regenerate with nmpcgen build")
    return man
