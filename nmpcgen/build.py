"""Compile a generated artefact into a Python extension through cffi and gcc.

cffi writes the binding module's C (API mode); gcc is called directly (argument list, never a
shell) so that a failed compile raises :class:`BuildError` with the command, the exit code and
the compiler's output.  The module is named after the solver and the hash of every input, so two
different solvers load side by side in one process and nothing is rebuilt when nothing changed.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import importlib.machinery
import importlib.util
import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import cffi

from .codegen import c_sources
from .errors import BuildError

DEFAULT_CFLAGS = ("-O3",)
#: The solver module's floating point as in the artefact's Makefile and runner, which compile ISO C99:
#: no implicit contraction of a * b + c into FMAs (gcc's GNU modes contract), so the Python runtime, the
#: C example and the runner compute bit for bit the same on one host (the float c-taylor network
#: included; its explicit fmaf calls are not affected).
MODULE_FP_FLAGS = ("-ffp-contract=off",)
#: Extra flags for the host build; override with the environment variable NMPCGEN_ARCH_FLAGS.
DEFAULT_ARCH_FLAGS = ("-march=native",)
BUILD_DIR = "_build"


def _arch_flags() -> list[str]:
    env = os.environ.get("NMPCGEN_ARCH_FLAGS")
    if env is not None:
        return env.split()
    return list(DEFAULT_ARCH_FLAGS)


def compiler() -> str:
    return os.environ.get("CC", "gcc")


def module_name(name: str, digest: str) -> str:
    return f"_nmpcgen_{name}_{digest[:12]}"


def artefact_sources(art_dir, name: str) -> list[str]:
    """The solver's C sources as the manifest lists them (older manifests: the default list)."""
    import json

    mpath = Path(art_dir) / "manifest.json"
    if mpath.is_file():
        try:
            srcs = json.loads(mpath.read_text()).get("sources")
        except ValueError:
            srcs = None
        if srcs:
            return list(srcs)
    return c_sources(name)


def _digest(art_dir: Path, name: str, flags: list[str]) -> str:
    h = hashlib.sha256()
    srcs = artefact_sources(art_dir, name)
    headers = [s[:-2] + ".h" for s in srcs if s != f"{name}_nmpc.c"] + [f"{name}_nmpc.h", f"{name}_cffi.h"]
    for f in sorted(srcs + headers):
        h.update(f.encode())
        h.update((art_dir / f).read_bytes())
    h.update(" ".join(flags).encode())
    h.update(compiler().encode())
    h.update(sys.version.encode())
    return h.hexdigest()


def build_module(art_dir, name: str) -> Path:
    """Compile (if needed) and return the path of the extension module of solver ``name``."""
    art_dir = Path(art_dir)
    flags = list(DEFAULT_CFLAGS) + list(MODULE_FP_FLAGS) + _arch_flags()
    digest = _digest(art_dir, name, flags)
    mod = module_name(name, digest)
    suffix = importlib.machinery.EXTENSION_SUFFIXES[0]
    bdir = art_dir / BUILD_DIR
    target = bdir / (mod + suffix)
    if target.is_file():
        return target
    bdir.mkdir(exist_ok=True)
    ffi = cffi.FFI()
    ffi.cdef((art_dir / f"{name}_cffi.h").read_text())
    mlp = f'#include "{name}_mlp.h"\n' if f"{name}_mlp.c" in artefact_sources(art_dir, name) else ""
    ffi.set_source(mod, f'#include "{name}_nmpc.h"\n#include "{name}_casadi.h"\n' + mlp)
    csrc = bdir / f"{mod}.c"
    with contextlib.redirect_stdout(io.StringIO()):  # cffi announces the file it writes
        ffi.emit_c_code(str(csrc))
    inc = sysconfig.get_paths()["include"]
    tmp = bdir / (mod + suffix + ".tmp")
    cmd = [
        compiler(),
        "-shared",
        "-fPIC",
        *flags,
        "-fvisibility=default",
        f"-I{inc}",
        f"-I{art_dir}",
        str(csrc),
        *[str(art_dir / s) for s in artefact_sources(art_dir, name)],
        "-o",
        str(tmp),
        "-lm",
    ]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    except FileNotFoundError:
        raise BuildError(f"C compiler {compiler()!r} not found (set CC)", cmd) from None
    if res.returncode != 0:
        raise BuildError(f"compiling solver {name!r} failed", cmd, res.returncode, (res.stdout + res.stderr).strip())
    os.replace(tmp, target)
    # remove stale modules of earlier inputs
    for old in bdir.glob(f"_nmpcgen_{name}_*"):
        if old.name not in (target.name, csrc.name):
            try:
                old.unlink()
            except OSError:
                pass
    return target


def import_module(path: Path):
    """Import a built extension module by file path (its name is unique per input hash)."""
    name = path.name.split(".")[0]
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, str(path))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    sys.modules[name] = module
    return module


def compile_strict(art_dir, name: str, out=None, extra=()) -> subprocess.CompletedProcess:
    """Compile the solver sources alone with ``-std=c99 -Wall -Wextra -Werror -pedantic``."""
    art_dir = Path(art_dir)
    cmd = [compiler(), "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2", *extra, "-c"]
    results = []
    for s in artefact_sources(art_dir, name) + [f"main_{name}.c"]:
        o = Path(out or art_dir / BUILD_DIR) / (s[:-2] + ".strict.o")
        o.parent.mkdir(exist_ok=True, parents=True)
        r = subprocess.run(cmd + [str(art_dir / s), "-o", str(o)], capture_output=True, text=True)
        if r.returncode != 0:
            raise BuildError(f"strict compile of {s} failed", cmd + [s], r.returncode, r.stdout + r.stderr)
        results.append(r)
    return results
