"""Compile a generated artefact into a Python extension through cffi and gcc.

cffi writes the binding module's C (API mode); gcc is called directly (argument list, never a
shell) so that a failed compile raises :class:`BuildError` with the command, the exit code and
the compiler's output.  The module is named after the solver and the hash of every input, so two
different solvers load side by side in one process and nothing is rebuilt when nothing changed.

Each source is compiled on its own (``-c``), as many at once as the machine has cores, then linked
with the binding; the CasADi stage functions' file gets its own optimisation flags
(:data:`STRAIGHT_LINE_FLAGS`).

Only the files the manifest lists are compiled, and not where they lie: their bytes are copied
into a private folder of the module cache (:func:`cache_dir`; owned by the user, mode 0700) and
compiled there without any ``-I`` of a folder the artefact controls, so a header placed beside the
sources (a ``math.h`` with a constructor, say) is never seen, and the compiled module lives in the
cache, not in the artefact folder, where someone else's prebuilt ``.so`` could wait.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import importlib.machinery
import importlib.util
import os
import shutil
import stat
import subprocess
import sys
import sysconfig
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cffi

from .artefact import artefact_sources, c_headers
from .errors import BuildError

DEFAULT_CFLAGS = ("-O3",)
#: The solver module's floating point as in the artefact's Makefile and runner, which compile ISO C99:
#: no implicit contraction of a * b + c into FMAs (gcc's GNU modes contract), so the Python runtime, the
#: C example and the runner compute bit for bit the same on one host (the float c-taylor network
#: included; its explicit fmaf calls are not affected).
MODULE_FP_FLAGS = ("-ffp-contract=off",)
#: Extra flags for the host build; override with the environment variable NMPCGEN_ARCH_FLAGS.
DEFAULT_ARCH_FLAGS = ("-march=native",)
#: The optimisation flags of ``<name>_casadi.c`` in the module when it is straight-line (:func:`straight_line`)
#: and the compiler is gcc (otherwise DEFAULT_CFLAGS); the environment variable NMPCGEN_CASADI_CFLAGS (e.g.
#: "-O3") overrides them.  The straight-line file is CasADi's RK4 step and its Jacobian (some 9000 statements
#: in one function for an order-1 hexa), where gcc -O3 spends most of its time in the register allocator's
#: hard register assignment (5.9 s of a 10 s hexa compile); at -O1 with the priority colouring allocator it
#: compiles in 2.4 s, the same bits come out and the step is no slower (benchmarks/results/buildsize_before_after.md).
STRAIGHT_LINE_FLAGS = ("-O1", "-fira-algorithm=priority")
#: The optimisation flags of the cffi binding's C (argument conversion, no arithmetic of the solver): 1.65 s
#: at -O3, 0.87 s at -O1 for hexa's 92 KB.
BINDING_CFLAGS = ("-O1",)
BUILD_DIR = "_build"


def _arch_flags() -> list[str]:
    env = os.environ.get("NMPCGEN_ARCH_FLAGS")
    if env is not None:
        return env.split()
    return list(DEFAULT_ARCH_FLAGS)


def compiler() -> str:
    return os.environ.get("CC", "gcc")


@functools.lru_cache(maxsize=8)
def _is_gcc(cc: str) -> bool:
    """``cc`` is gcc (it defines __GNUC__ and not __clang__): it takes :data:`STRAIGHT_LINE_FLAGS`."""
    try:
        r = subprocess.run([cc, "-dM", "-E", "-x", "c", os.devnull], capture_output=True, text=True, check=False)
    except OSError:
        return False
    return r.returncode == 0 and "#define __GNUC__ " in r.stdout and "__clang__" not in r.stdout


def straight_line(src: str, data: bytes) -> bool:
    """``src`` holds CasADi's straight-line stage functions: the ``_casadi.c`` file without a loop (an order-2
    node's RK4 stage loop, templates/casadi_rk4_stages.c.j2, keeps -O3: 1.26x slower prepare at -O1)."""
    return src.endswith("_casadi.c") and b"for (" not in data


def source_flags(name: str, src: str, data: bytes | None = None) -> list[str]:
    """The compile flags of source ``src`` (content ``data``) of solver ``name`` in the module (besides -fPIC)."""
    opt = list(DEFAULT_CFLAGS)
    if src == f"{name}_casadi.c":
        env = os.environ.get("NMPCGEN_CASADI_CFLAGS")
        if env is not None:
            opt = env.split()
        elif data is not None and straight_line(src, data) and _is_gcc(compiler()):
            opt = list(STRAIGHT_LINE_FLAGS)
    return opt + list(MODULE_FP_FLAGS) + _arch_flags()


def build_jobs() -> int:
    """How many sources are compiled at once: the cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def module_name(name: str, digest: str) -> str:
    return f"_nmpcgen_{name}_{digest[:12]}"


#: Cached modules unused for this long are removed when another module is compiled.
CACHE_MAX_AGE_S = 30 * 24 * 3600


def cache_dir() -> Path:
    """The private module cache: ``$NMPCGEN_CACHE_DIR``, else ``$XDG_CACHE_HOME/nmpcgen``, else
    ``~/.cache/nmpcgen``.  Created with mode 0700; a folder that another user owns or that others
    may write is refused (:class:`BuildError`)."""
    env = os.environ.get("NMPCGEN_CACHE_DIR")
    if env:
        d = Path(env)
    else:
        base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        d = Path(base) / "nmpcgen"
    try:
        d.mkdir(parents=True, exist_ok=True, mode=0o700)
        st = d.stat()
    except OSError as exc:
        raise BuildError(f"module cache {d}: cannot create it ({exc.strerror}); set NMPCGEN_CACHE_DIR") from None
    if st.st_uid != os.getuid() or st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise BuildError(
            f"module cache {d}: owned by another user or writable by others (mode "
            f"{stat.S_IMODE(st.st_mode):o}); expected a private folder (chmod 700) or set "
            f"NMPCGEN_CACHE_DIR"
        )
    return d


def _sources(art_dir: Path, name: str, expected: dict | None) -> dict[str, bytes]:
    """{file: bytes} of the C sources and headers the module is compiled from, read once; with
    ``expected`` ({file: sha256}, the manifest's) every file must match its digest."""
    srcs = artefact_sources(art_dir, name)
    out = {}
    for f in sorted(set(srcs + c_headers(name, srcs))):
        try:
            data = (art_dir / f).read_bytes()
        except OSError as exc:
            raise BuildError(f"{art_dir / f}: cannot read a source of solver {name!r} ({exc.strerror})") from None
        if expected is not None:
            from .errors import ArtefactError

            if f not in expected:
                raise ArtefactError(f"{art_dir / f}: compiled into the module but not listed in the manifest")
            if hashlib.sha256(data).hexdigest() != expected[f]:
                raise ArtefactError(f"{art_dir / f}: content changed since generation; regenerate with nmpcgen build")
        out[f] = data
    return out


#: What the module reports about itself (:func:`module_layout`): the values of these macros of the
#: header it was compiled with, in this order (-1: not defined, e.g. the slot offsets of a nominal
#: solver).
LAYOUT_MACROS = (
    "NX",
    "NU",
    "NY",
    "N",
    "DT",
    "NG",
    "NS",
    "NCP",
    "RESIDUAL_ORDER",
    "NIN",
    "NOUT",
    "NSLOT",
    "SLOT_ZBAR",
    "SLOT_GBAR",
    "SLOT_J",
    "SLOT_H",
)


def _wrapper(name: str, headers: list[str]) -> tuple[str, str]:
    """(cdef, C) of the binding: ``headers`` (the API header and those of the functions the module
    exports besides it) and the solver's name and layout as the header it was compiled with defines
    them, so ``load`` can compare them with the manifest; the build stops (#error) unless the header
    is solver ``name``'s."""
    P = name.upper()
    lines = [f'#include "{h}"' for h in headers]
    lines += [
        f"#ifndef {P}_NMPC_H",
        f'#error "{name}_nmpc.h is not the header of solver {name}"',
        "#endif",
        f'static const char *_nmpcgen_name(void) {{ return "{name}"; }}',
        "static void _nmpcgen_layout(double *out)",
        "{",
    ]
    for i, m in enumerate(LAYOUT_MACROS):
        lines += [f"#ifdef {P}_{m}", f"    out[{i}] = (double)({P}_{m});", "#else", f"    out[{i}] = -1.0;", "#endif"]
    lines.append("}")
    cdef = "const char *_nmpcgen_name(void);\nvoid _nmpcgen_layout(double *out);\n"
    return cdef, "\n".join(lines) + "\n"


def module_layout(lib, ffi) -> dict:
    """{macro: value} of :data:`LAYOUT_MACROS` and ``"name"`` as a compiled module reports them."""
    buf = ffi.new("double[]", len(LAYOUT_MACROS))
    lib._nmpcgen_layout(buf)
    out = {m: buf[i] for i, m in enumerate(LAYOUT_MACROS)}
    out["name"] = ffi.string(lib._nmpcgen_name()).decode()
    return out


def _digest(files: dict[str, bytes], flags: list[str]) -> str:
    h = hashlib.sha256()
    h.update("".join(_wrapper("x", ["x.h"])).encode())  # a change of the binding's own C rebuilds
    for f, data in sorted(files.items()):
        h.update(f.encode())
        h.update(data)
    h.update(" ".join(flags).encode())
    h.update(compiler().encode())
    h.update(sys.version.encode())
    return h.hexdigest()


def _prune(cache: Path, keep: Path) -> None:
    now = time.time()
    for old in cache.glob("_nmpcgen_*"):
        try:
            st = old.stat()  # last use: the access time (importing reads it), else the compile
            if old != keep and now - max(st.st_atime, st.st_mtime) > CACHE_MAX_AGE_S:
                old.unlink()
        except OSError:
            pass
    for work in cache.glob("build-*"):  # left by a killed compile
        with contextlib.suppress(OSError):
            if now - work.stat().st_mtime > 24 * 3600:
                shutil.rmtree(work, ignore_errors=True)


def build_module(art_dir, name: str, expected: dict | None = None) -> Path:
    """Compile (if needed) and return the path of the extension module of solver ``name``.

    ``expected`` ({file: sha256}, the manifest's ``sha256.files``) makes every compiled file match
    its digest (:class:`ArtefactError` otherwise)."""
    art_dir = Path(art_dir)
    flags = list(DEFAULT_CFLAGS) + list(MODULE_FP_FLAGS) + _arch_flags()
    files = _sources(art_dir, name, expected)
    srcs = artefact_sources(art_dir, name)
    src_flags = {s: source_flags(name, s, files[s]) for s in srcs}
    digest = _digest(files, flags + list(BINDING_CFLAGS) + [f"{s}:{' '.join(f)}" for s, f in src_flags.items()])
    mod = module_name(name, digest)
    suffix = importlib.machinery.EXTENSION_SUFFIXES[0]
    cache = cache_dir()
    target = cache / (mod + suffix)
    if target.is_file():
        return target
    work = Path(tempfile.mkdtemp(prefix=f"build-{name}-", dir=cache))
    try:
        for f, data in files.items():
            (work / f).write_bytes(data)
        ffi = cffi.FFI()
        # the API header and the headers of the functions the module exports besides it (not the QP's)
        cdef, wrapper = _wrapper(name, c_headers(name, [f for f in srcs if f != f"{name}_qp.c"])[:-1])
        ffi.cdef(files[f"{name}_cffi.h"].decode() + cdef)
        ffi.set_source(mod, wrapper)
        csrc = work / f"{mod}.c"
        with contextlib.redirect_stdout(io.StringIO()):  # cffi announces the file it writes
            ffi.emit_c_code(str(csrc))
        inc = sysconfig.get_paths()["include"]
        tmp = work / (mod + suffix)
        # quoted includes resolve in the sources' own (private) folder; no -I of the artefact's; the
        # biggest sources first, so the last one to finish is a small one
        binding = [*BINDING_CFLAGS, *MODULE_FP_FLAGS, *_arch_flags(), "-fvisibility=default", f"-I{inc}"]
        units = [(csrc.name, binding)]
        units += [(s, src_flags[s]) for s in srcs]
        units.sort(key=lambda u: -len(files.get(u[0], b"")))
        cmds = [[compiler(), "-fPIC", *f, "-c", s, "-o", s[:-2] + ".o"] for s, f in units]
        with ThreadPoolExecutor(max_workers=min(len(cmds), build_jobs())) as pool:
            results = list(pool.map(lambda c: _run_compiler(c, work), cmds))
        for cmd, res in zip(cmds, results):
            if res.returncode != 0:
                raise BuildError(
                    f"compiling solver {name!r} failed", cmd, res.returncode, (res.stdout + res.stderr).strip()
                )
        cmd = [compiler(), "-shared", "-fPIC", *flags, *(c[-1] for c in cmds), "-o", tmp.name, "-lm"]
        res = _run_compiler(cmd, work)
        if res.returncode != 0:
            raise BuildError(f"linking solver {name!r} failed", cmd, res.returncode, (res.stdout + res.stderr).strip())
        os.replace(tmp, target)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    _prune(cache, target)
    return target


def _run_compiler(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(cmd, capture_output=True, text=True, check=False, cwd=cwd)
    except FileNotFoundError:
        raise BuildError(f"C compiler {compiler()!r} not found (set CC)", cmd) from None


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
