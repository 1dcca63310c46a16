"""Deploying an artefact on a board: test vectors, portable TorchScript files, source bundles.

Three pieces let a generated solver be checked away from the build host:

``vectors.txt``
    At build time the Python runtime flies a short, deterministic closed loop (:func:`fly_check`) and
    :func:`write_vectors` records, per step, the reference, the network slots it used, the measured
    state and the command it returned (``%.17g``, so every double round-trips exactly).  The C
    example replays the file (``make check``) and the libtorch runner flies the same loop against
    it (``runner/``); both must reproduce the commands to 1e-9, natively, cross-compiled under
    qemu or on the board.

:func:`portable_torchscript`
    ``torch.jit.save`` archives carry debug records naming the absolute paths of the Python
    sources a module was scripted from, a random serialisation id, and class constants in hash-set
    order.  The rewrite drops the debug records, derives the id from the content and sorts the
    constant declarations, so a linearizer file is byte-identical for the same input and holds no
    host path.  ``torch.jit.load`` and libtorch read it as before.

:func:`pack`
    ``nmpcgen pack DIR -o name.tar.gz``: the sources of an artefact (every file its manifest lists,
    and the manifest) in a reproducible tarball: sorted names, fixed mtime, uid/gid 0, no build
    products and no host paths.

The closed loop (shared with the runner, which repeats it in C++ bit for bit on the same host)::

    x = hover at rest at (r, 0, h - 0.2)
    for each step t:
        yref  = circle(t)            node k at time (t + k) dt: radius r, height h, period T
        prepare (network slots at the iterate), feedback(x) -> u
        x     = dyn(x, u, slots of the network at z = phi(x, u))     the solver's own RK4 node
        shift

with ``dyn`` = ``<name>_casadi_dyn``: the plant is the solver's model with the network evaluated
at the true state and input (for a nominal solver, the nominal model).
"""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import math
import re
import tarfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .artefact import MANIFEST, add_file, verify_artefact, write_if_changed
from .backends import backend_of
from .errors import ArtefactError

#: Name of the test-vector file in the artefact.
VECTORS = "vectors.txt"
#: First line of a vector file: magic, format version, number of steps.
MAGIC = "nmpcgen-vectors"
FORMAT = 1

#: Steps of the build-time flight, unless the file would exceed :data:`VECTOR_BUDGET` bytes; never
#: fewer than :data:`MIN_STEPS` (the first step from the reset, then steps from a shifted iterate and
#: working set).  A wide order-2 layout (race_quad: 10 inputs, 6 outputs, N = 20, 13 520 slots a
#: step) gets the fewest.
DEFAULT_STEPS = 60
MIN_STEPS = 3
VECTOR_BUDGET = 1_000_000
#: Rough size of one ``%.17g`` number with its separator, for the budget.
_BYTES_PER_NUMBER = 24

from .checkflight import CIRCLE_HEIGHT, CIRCLE_PERIOD, CIRCLE_RADIUS, START_DROP, template_context  # noqa: F401

#: The quadrotor's sizes (x = [p, q, v, w], u = 4 rotor thrusts): the defaults of the functions below
#: that take nx, nu (constants: the runtime imports no CasADi, which building the model needs).
NX, NU = 13, 4
#: The quadrotor at rest at the origin (level attitude).
QUAD_X_REST = (0.0, 0.0, 0.0, 1.0) + (0.0,) * 9

#: mtime of every member of a bundle (1 January 2000, UTC): fixed, so bundles are reproducible.
PACK_MTIME = 946684800
#: Suffixes and folders that are build products, never packed.
_BUILD_SUFFIXES = (".o", ".so", ".a", ".pyc", ".tmp")
_BUILD_DIRS = ("_build", "build", "__pycache__")


# ------------------------------------------------------------------------------------------------
# the reference and the closed loop


def circle_reference(
    N: int,
    dt: float,
    u_rest,
    step: int,
    x_rest=None,
    v_index: int = 7,
    *,
    radius: float = CIRCLE_RADIUS,
    height: float = CIRCLE_HEIGHT,
    period: float = CIRCLE_PERIOD,
) -> np.ndarray:
    """(N+1, nx+nu) reference window of control step ``step``: row k = [x_ref, u_ref] at time
    (step + k) dt on the circle: the rest state ``x_rest`` (default: the quadrotor's, level and with
    zero body rates) with the circle's position and world velocity (at ``x[v_index:]``), and the rest
    input ``u_rest`` (hover thrust; a scalar is repeated for the quadrotor's 4 rotors).

    The runner (``runner/runner_<name>.cpp``) evaluates the same expressions in the same order for
    the default circle (:mod:`nmpcgen.checkflight`); other circles are for the benchmarks."""
    x_rest = np.asarray(QUAD_X_REST if x_rest is None else x_rest, dtype=float)
    u_rest = np.broadcast_to(np.asarray(u_rest, dtype=float), (NU,) if np.ndim(u_rest) == 0 else np.shape(u_rest))
    nx = x_rest.size
    omega = 2.0 * math.pi / period
    rw = radius * omega
    y = np.zeros((N + 1, nx + u_rest.size))
    for k in range(N + 1):
        th = omega * (float(step + k) * dt)
        c, s = math.cos(th), math.sin(th)
        y[k, :nx] = x_rest
        y[k, 0] = radius * c
        y[k, 1] = radius * s
        y[k, 2] = height
        y[k, v_index] = -rw * s
        y[k, v_index + 1] = rw * c
        y[k, nx:] = u_rest
    return y


def initial_state(
    x_rest=None, *, radius: float = CIRCLE_RADIUS, height: float = CIRCLE_HEIGHT, drop: float = START_DROP
) -> np.ndarray:
    """At rest (level, for the quadrotor), ``drop`` (0.2 m) below the circle's start point."""
    x = np.array(QUAD_X_REST if x_rest is None else x_rest, dtype=float)
    x[0] = radius
    x[2] = height - drop
    return x


@dataclass
class CheckFlight:
    """A recorded closed loop: what :func:`format_vectors` writes and :func:`parse_vectors` reads.

    ``yref`` (T, N+1, 17), ``slots`` (T, N, nslot), ``x0`` (T, 13) the measured states, ``u0``
    (T, 4) the commands; ``status`` (T,) the feedback statuses and ``timings`` the per-step phase
    times in microseconds (neither is written to the file)."""

    x_init: np.ndarray
    yref: np.ndarray
    slots: np.ndarray
    x0: np.ndarray
    u0: np.ndarray
    status: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    timings: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        """Number of recorded control steps."""
        return int(self.u0.shape[0])


class _Plant:
    """The solver's own RK4 node ``<name>_casadi_dyn`` as the plant, with the network's slots taken
    at the true z = phi(x, u): from the linearizer (backend taylor), from the generated C's
    ``<name>_mlp_slots`` (c-taylor: the C runner does the same), zero for a nominal solver."""

    def __init__(self, solver):
        self.s = solver
        ffi, lib, name = solver.ffi, solver.lib, solver.name
        self._dyn = getattr(lib, f"{name}_casadi_dyn")
        self._feat = getattr(lib, f"{name}_casadi_feat")
        self._x = np.zeros(solver.nx)
        self._u = np.zeros(solver.nu)
        self._xn = np.zeros(solver.nx)
        self._z = np.zeros((1, max(solver.nin, 1)))
        self._p = np.zeros((1, max(solver.nslot, 1)))
        self._ptr = {
            k: ffi.cast("double *", a.ctypes.data)
            for k, a in (("x", self._x), ("u", self._u), ("xn", self._xn), ("z", self._z), ("p", self._p))
        }
        # run-time parameters: the plant flies with their nominal values
        self._par = (getattr(lib, f"{name}_nmpc_par_nominal"),) if solver.npar else ()
        self._mlp = None
        if backend_of(solver.backend).slots_in_c:
            # the C function fills all N nodes: every row gets the same z, row 0's slots are taken
            self._mlp = getattr(lib, f"{name}_mlp_slots")
            self._zn = np.zeros((solver.N, solver.nin))
            self._pn = np.zeros((solver.N, solver.nslot))
            self._work = ffi.new(f"{name}_mlp_real[]", getattr(lib, f"{name.upper()}_MLP_WORK"))
            self._ptr.update(
                zn=ffi.cast("double *", self._zn.ctypes.data), pn=ffi.cast("double *", self._pn.ctypes.data)
            )

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        P = self._ptr
        self._x[:] = x
        self._u[:] = u
        if self.s.linearizer is not None:
            self._feat(P["x"], P["u"], *self._par, P["z"])
            self.s.linearizer(self._z, out=self._p)
        elif self._mlp is not None:
            self._feat(P["x"], P["u"], *self._par, P["z"])
            self._zn[:] = self._z
            self._mlp(P["zn"], P["pn"], self._work)
            self._p[0] = self._pn[0]
        self._dyn(P["x"], P["u"], P["p"], *self._par, P["xn"])
        return self._xn.copy()


def fly_check(solver, steps: int) -> CheckFlight:
    """Fly the module docstring's closed loop with a loaded :class:`nmpcgen.solver.Solver` for
    ``steps`` control steps, from a fresh ``reset``; the recorded slots are the ones the solver's
    linearizer wrote before each ``prepare``."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps!r}")
    from .config import from_dict

    # a user's model file is the artefact's copy (see nmpcgen.codegen.model_file_name)
    cfg = from_dict(solver.manifest["config"], source=str(Path(solver.dir) / "manifest.json"))
    N, dt = solver.N, float(solver.dt)
    plant = _Plant(solver)
    nslot = solver.nslot
    x = initial_state(cfg.x_rest)
    rec = CheckFlight(
        x_init=x.copy(),
        yref=np.zeros((steps, N + 1, cfg.nx + cfg.nu)),
        slots=np.zeros((steps, N, nslot)),
        x0=np.zeros((steps, cfg.nx)),
        u0=np.zeros((steps, cfg.nu)),
        status=np.zeros(steps, dtype=int),
        timings={k: np.zeros(steps) for k in ("network_us", "prepare_us", "feedback_us")},
    )
    raise_on_error = solver.raise_on_error
    solver.raise_on_error = False  # record fallback commands instead of stopping the flight
    try:
        solver.reset(x)
        for t in range(steps):
            yref = circle_reference(N, dt, cfg.u_rest, t, cfg.x_rest, cfg.spec.v_index)
            solver.set_reference(yref)
            solver.prepare()
            if nslot:
                rec.slots[t] = solver.slots
            u = solver.feedback(x)
            rec.status[t] = solver.last_status
            rec.yref[t], rec.x0[t], rec.u0[t] = yref, x, u
            for k, v in solver.timings.items():
                rec.timings[k][t] = v
            x = plant.step(x, u)
            solver.shift()
    finally:
        solver.raise_on_error = raise_on_error
    return rec


# ------------------------------------------------------------------------------------------------
# the vector file


def _line(values) -> str:
    return " ".join("%.17g" % v for v in np.asarray(values, dtype=np.float64).ravel())


def format_vectors(flight: CheckFlight) -> bytes:
    """The ``nmpcgen-vectors 1`` text of a flight: header, x_init, then per step the (N+1) rows of
    the reference, the N rows of slots, x0 and the expected u0; one row per line, ``%.17g``."""
    out = [f"{MAGIC} {FORMAT} {flight.steps}", _line(flight.x_init)]
    for t in range(flight.steps):
        out += [_line(row) for row in flight.yref[t]]
        out += [_line(row) for row in flight.slots[t]] if flight.slots.shape[2] else []
        out += [_line(flight.x0[t]), _line(flight.u0[t])]
    return ("\n".join(out) + "\n").encode()


def parse_vectors(data, N: int, nslot: int, nx: int = NX, nu: int = NU) -> CheckFlight:
    """Read back a vector file (bytes, str or path) for a solver of N nodes, nslot slots, nx states
    and nu inputs."""
    if isinstance(data, (str, Path)) and Path(data).is_file():
        data = Path(data).read_bytes()
    text = data.decode() if isinstance(data, bytes) else str(data)
    tok = text.split()
    if len(tok) < 3 or tok[0] != MAGIC or tok[1] != str(FORMAT):
        raise ArtefactError(f"not an {MAGIC} {FORMAT} file")
    steps = int(tok[2])
    ny = nx + nu
    per = (N + 1) * ny + N * nslot + nx + nu
    vals = np.array(tok[3:], dtype=np.float64)
    if vals.size != nx + steps * per:
        raise ArtefactError(f"vector file: expected {nx + steps * per} numbers for {steps} steps, got {vals.size}")
    body = vals[nx:].reshape(steps, per)
    a, b, c = (N + 1) * ny, (N + 1) * ny + N * nslot, (N + 1) * ny + N * nslot + nx
    return CheckFlight(
        x_init=vals[:nx].copy(),
        yref=body[:, :a].reshape(steps, N + 1, ny),
        slots=body[:, a:b].reshape(steps, N, nslot),
        x0=body[:, b:c].copy(),
        u0=body[:, c:].copy(),
    )


def vector_steps(N: int, nslot: int, nx: int = NX, nu: int = NU) -> int:
    """Steps of the build-time flight: :data:`DEFAULT_STEPS`, fewer for big layouts (so the file
    stays under :data:`VECTOR_BUDGET`), never fewer than :data:`MIN_STEPS`."""
    per = ((N + 1) * (nx + nu) + N * nslot + nx + nu) * _BYTES_PER_NUMBER
    return max(MIN_STEPS, min(DEFAULT_STEPS, VECTOR_BUDGET // per))


def write_vectors(art_dir, steps: int | None = None) -> Path:
    """Load the (compiled) artefact in ``art_dir``, fly :func:`fly_check` and write ``vectors.txt``, then
    record the file's sha256 in the manifest.  Returns the file's path."""
    from .solver import Solver

    art_dir = Path(art_dir)
    solver = Solver(art_dir)
    if steps is None:
        steps = vector_steps(solver.N, solver.nslot, solver.nx, solver.nu)
    return add_file(art_dir, VECTORS, format_vectors(fly_check(solver, steps)))


# ------------------------------------------------------------------------------------------------
# portable TorchScript archives

#: A class constant declaration in TorchScript's serialised code, e.g. "  n_in : Final[int] = 3".
_FINAL_DECL = re.compile(rb"^  \w+ : Final\[[^\n]*\] = [^\n]*$")
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
_ALIGN = 64  # torch's writer aligns record data to 64 bytes; keep that, so mmap loading still works


def _sort_constant_runs(code: bytes) -> bytes:
    """Sort each run of consecutive constant declarations (torch emits them in set order)."""
    out: list[bytes] = []
    run: list[bytes] = []
    for line in code.split(b"\n"):
        if _FINAL_DECL.match(line):
            run.append(line)
            continue
        out += sorted(run)
        run = []
        out.append(line)
    out += sorted(run)
    return b"\n".join(out)


def portable_torchscript(data: bytes) -> bytes:
    """Rewrite a ``torch.jit.save`` archive so that it is reproducible and free of host paths.

    Drops the ``*.debug_pkl`` records (source ranges naming absolute paths of Python files; torch
    loads without them, only error messages lose their source lines), sorts the class constant
    declarations in the serialised code, replaces the random ``.data/serialization_id`` by one
    derived from the content, and writes the records in their order, stored, with fixed dates and
    64-byte aligned data.  Anything that is not a single-folder zip is returned unchanged."""
    try:
        src = zipfile.ZipFile(io.BytesIO(data))
        names = src.namelist()
    except zipfile.BadZipFile:
        return data
    roots = {n.split("/", 1)[0] for n in names}
    if len(roots) != 1 or any("/" not in n for n in names):
        return data
    (root,) = roots
    records = []
    for name in names:
        rel = name.split("/", 1)[1]
        if rel.endswith(".debug_pkl") or rel == ".data/serialization_id":
            continue
        body = src.read(name)
        if rel.startswith("code/") and rel.endswith(".py"):
            body = _sort_constant_runs(body)
        records.append((rel, body))
    h = hashlib.sha256()
    for rel, body in records:
        h.update(rel.encode() + b"\0" + hashlib.sha256(body).digest())
    had_id = f"{root}/.data/serialization_id" in names
    if had_id:  # 40 decimal digits, like torch's own ids
        records.append((".data/serialization_id", str(int(h.hexdigest(), 16) % 10**40).zfill(40).encode()))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zout:
        for rel, body in records:
            info = zipfile.ZipInfo(f"{root}/{rel}", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_STORED
            info.create_system = 3
            info.external_attr = 0o644 << 16
            start = buf.tell() + 30 + len(info.filename.encode()) + 4  # local header + "FB" field head
            pad = (-start) % _ALIGN
            info.extra = b"FB" + pad.to_bytes(2, "little") + b"Z" * pad
            zout.writestr(info, body)
    return buf.getvalue()


def torchscript_debug_records(data: bytes) -> list[str]:
    """Names of the debug records in a TorchScript archive (empty for a portable one)."""
    try:
        return [n for n in zipfile.ZipFile(io.BytesIO(data)).namelist() if n.endswith(".debug_pkl")]
    except zipfile.BadZipFile:
        return []


# ------------------------------------------------------------------------------------------------
# source bundles


def bundle_files(art_dir) -> list[str]:
    """Relative paths of what :func:`pack` puts into a bundle: every file the manifest lists, and
    the manifest; sorted.  Raises :class:`ArtefactError` when the artefact does not verify or the
    manifest lists a build product."""
    man = verify_artefact(art_dir)
    names = sorted(set(man["sha256"]["files"]) | {MANIFEST})
    for n in names:
        p = Path(n)
        if p.is_absolute() or ".." in p.parts:
            raise ArtefactError(f"manifest lists {n!r}: not a relative path inside the artefact")
        if p.suffix in _BUILD_SUFFIXES or any(part in _BUILD_DIRS for part in p.parts[:-1]):
            raise ArtefactError(f"manifest lists {n!r}: a build product, not a source")
    return names


def _tarinfo(name: str, size: int | None) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.mtime = PACK_MTIME
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    if size is None:
        info.type = tarfile.DIRTYPE
        info.mode = 0o755
    else:
        info.size = size
        info.mode = 0o644
    return info


def pack_bytes(art_dir, prefix: str | None = None) -> bytes:
    """The bundle of ``art_dir`` as gzip-compressed tar bytes, every member under ``prefix/``
    (default: the solver's name)."""
    art_dir = Path(art_dir)
    names = bundle_files(art_dir)
    if prefix is None:
        prefix = json.loads((art_dir / MANIFEST).read_text())["name"]
    prefix = prefix.strip("/")
    if not prefix or "/" in prefix or prefix in (".", ".."):
        raise ArtefactError(f"bundle prefix {prefix!r}: expected one folder name")
    dirs = {prefix}
    for n in names:
        parts = Path(n).parts
        for i in range(1, len(parts)):
            dirs.add("/".join((prefix,) + parts[:i]))
    entries = sorted([(d, None) for d in dirs] + [(f"{prefix}/{n}", n) for n in names])
    raw = io.BytesIO()
    with tarfile.open(fileobj=raw, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for member, rel in entries:
            if rel is None:
                tar.addfile(_tarinfo(member, None))
            else:
                data = (art_dir / rel).read_bytes()
                tar.addfile(_tarinfo(member, len(data)), io.BytesIO(data))
    gz = io.BytesIO()
    # no file name and mtime 0 in the gzip header; fixed compression level
    with gzip.GzipFile(filename="", mode="wb", fileobj=gz, mtime=0, compresslevel=9) as f:
        f.write(raw.getvalue())
    return gz.getvalue()


def check_bundle_path(art_dir, out) -> None:
    """Refuse (:class:`ConfigError`) a bundle path that is a folder, lies under a file, or lies inside the
    artefact folder (the bundle would overwrite or join what it packs)."""
    from .errors import ConfigError

    out, art = Path(out), Path(art_dir)
    if out.is_dir():
        raise ConfigError(
            f"bundle {out}: is a folder; expected a file name such as {out / (art.resolve().name + '.tar.gz')}"
        )
    anc = out.parent
    while not anc.exists() and anc.parent != anc:
        anc = anc.parent
    if not anc.is_dir():
        raise ConfigError(f"bundle {out}: {anc} is a file, not a folder")
    try:
        inside = art.is_dir() and out.resolve().is_relative_to(art.resolve())
    except OSError:
        inside = False
    if inside:
        raise ConfigError(
            f"bundle {out}: inside the artefact folder {art_dir}; write it elsewhere (the bundle "
            f"must not replace or join the files it packs)"
        )


def pack(art_dir, out, prefix: str | None = None) -> Path:
    """Write the source bundle of ``art_dir`` to ``out`` (a ``.tar.gz``); see :func:`pack_bytes`.
    ``out`` must not be a folder nor lie inside the artefact (:func:`check_bundle_path`)."""
    out = Path(out)
    check_bundle_path(art_dir, out)
    data = pack_bytes(art_dir, prefix)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_if_changed(out, data)
    return out


def pack_warnings(art_dir) -> list[str]:
    """Notes on a bundle that would still work but is not all it could be."""
    art_dir = Path(art_dir)
    notes = []
    names = bundle_files(art_dir)
    if VECTORS not in names:
        notes.append(
            f"{VECTORS} missing (artefact generated without compiling): `make check` in the "
            f"bundle cannot run; rebuild with `nmpcgen build` to record test vectors"
        )
    for n in names:
        if n.endswith(".pt") and torchscript_debug_records((art_dir / n).read_bytes()):
            notes.append(
                f"{n} holds TorchScript debug records, which may name paths of the host it was "
                f"saved on; it is packed as given (nmpcgen.deploy.portable_torchscript strips them)"
            )
    return notes
