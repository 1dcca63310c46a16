"""Python runtime of a generated solver: ``nmpcgen.load(dir)``.

Per control step::

    solver.set_reference(yref)   # (N+1) x (nx+nu)
    solver.prepare()             # network slots (torch, one batched call) + QP preparation (C)
    u0 = solver.feedback(x0)     # QP solve for the measured state; SolverError on failure
    solver.shift()

``solver.timings`` holds the last step's per-phase wall times in microseconds.
"""

from __future__ import annotations

import re
import functools
import threading
import time
from pathlib import Path

import numpy as np

from .artefact import read_manifest, verify_artefact
from .backends import backend_of
from .build import build_module, import_module
from .errors import ArtefactError, ConcurrentUseError, InputError, SolverError

_NS = 1e-3  # ns -> us


def check_device(device) -> str:
    """Validate a torch device string (``"cpu"``, ``"cuda"``, ``"cuda:N"``, or another type torch
    parses) and return it; :class:`InputError` naming the value otherwise.  A CUDA device that torch
    cannot see is an error too (checked only then, so nominal solvers never import torch)."""
    if not isinstance(device, str):
        device = str(device)  # a torch.device
    if re.fullmatch(r"cpu|cuda(:\d+)?", device) is None:
        try:
            import torch

            torch.device(device)
        except (RuntimeError, ValueError, ImportError):
            raise InputError(f"device: expected 'cpu', 'cuda' or 'cuda:N', got {device!r}") from None
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise InputError(
                f"device {device!r}: torch {torch.__version__} sees no CUDA device on this machine; use device='cpu'"
            )
        idx = int(device.split(":")[1]) if ":" in device else 0
        if idx >= torch.cuda.device_count():
            raise InputError(
                f"device {device!r}: only {torch.cuda.device_count()} CUDA device(s) "
                f"(cuda:0 ... cuda:{torch.cuda.device_count() - 1})"
            )
    return device


def check_module(lib, ffi, man: dict, art_dir) -> None:
    """Compare the compiled module's own name, dims and slot layout with the manifest's; a mismatch
    (an edited manifest: the C would read or write past its buffers) is an :class:`ArtefactError`."""
    from .build import module_layout

    got = module_layout(lib, ffi)
    d = man["dims"]
    res = man.get("residual") or {}
    offs = res.get("offsets") or {}
    cons = man.get("constraints") or {}
    want = {
        "name": man["name"],
        "NX": d["nx"],
        "NU": d["nu"],
        "NY": d["ny"],
        "N": d["N"],
        "DT": d["dt"],
        "NG": cons.get("ng", 0),
        "NS": cons.get("ns", 0),
        "NCP": cons.get("ncp", 0),
        "RESIDUAL_ORDER": res.get("order", 0),
        "NIN": res.get("n_in", 0),
        "NOUT": res.get("n_out", 0),
        "NSLOT": res.get("nslot", 0),
    }
    for key, macro in (("zbar", "SLOT_ZBAR"), ("gbar", "SLOT_GBAR"), ("J", "SLOT_J"), ("H", "SLOT_H")):
        if res:
            want[macro] = -1 if offs.get(key) is None else offs[key]
    names = {
        "name": "name",
        "NX": "dims.nx",
        "NU": "dims.nu",
        "NY": "dims.ny",
        "N": "dims.N",
        "DT": "dims.dt",
        "NG": "constraints.ng",
        "NS": "constraints.ns",
        "NCP": "constraints.ncp",
        "RESIDUAL_ORDER": "residual.order",
        "NIN": "residual.n_in",
        "NOUT": "residual.n_out",
        "NSLOT": "residual.nslot",
        "SLOT_ZBAR": "residual.offsets.zbar",
        "SLOT_GBAR": "residual.offsets.gbar",
        "SLOT_J": "residual.offsets.J",
        "SLOT_H": "residual.offsets.H",
    }
    for key, value in want.items():
        if got[key] != value:
            g = got[key]
            g = int(g) if isinstance(g, float) and g.is_integer() and key != "DT" else g
            raise ArtefactError(
                f"{Path(art_dir) / 'manifest.json'}: {names[key]} is {value!r} but the compiled "
                f"solver has {g!r}; the manifest does not describe these sources "
                f"(regenerate with nmpcgen build)"
            )


_F64 = np.dtype(np.float64)


def _as_array(value, shape, name: str) -> np.ndarray:
    if type(value) is np.ndarray and value.dtype is _F64 and value.shape == shape and value.flags.c_contiguous:
        return value  # the common case, in a few attribute reads
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(
            f"{name}: expected a float array of shape {tuple(shape)}, got "
            f"{type(value).__name__} of {np.asarray(value).dtype}"
        ) from None
    if arr.shape != tuple(shape):
        raise InputError(f"{name}: expected shape {tuple(shape)}, got {arr.shape}")
    return np.ascontiguousarray(arr)


class UnlistedFilesWarning(UserWarning):
    """The artefact folder holds files its manifest does not list (``Solver.unlisted``)."""


_get_ident = threading.get_ident
_now_ns = time.perf_counter_ns


class _Functions(dict):
    """The C functions of one solver by short name (``"prepare"`` -> ``<name>_nmpc_prepare``), looked up in
    the cffi module once: an attribute lookup of a formatted name on every call cost 0.2 µs, a few per step."""

    def __init__(self, lib, name: str):
        super().__init__()
        self.lib, self.prefix = lib, f"{name}_nmpc_"

    def __missing__(self, short: str):
        fn = self[short] = getattr(self.lib, self.prefix + short)
        return fn


def _exclusive(method):
    """One thread at a time per solver: a call while another thread is inside a method of the same
    solver raises :class:`ConcurrentUseError` instead of letting two threads share the C workspace
    (the C API is not re-entrant per solver instance).  Calls from within a method of the same thread
    (``step`` calls ``prepare``) pass."""

    @functools.wraps(method)
    def guarded(self, *args, **kwargs):
        busy = self._busy  # an RLock: the thread inside a call may enter again, another may not
        if not busy.acquire(False):
            _concurrent(self, method.__name__)
        try:
            return method(self, *args, **kwargs)
        finally:
            busy.release()

    return guarded


def _concurrent(solver, what: str):
    raise ConcurrentUseError(
        f"solver {solver.name!r}: {what}() called from thread {_get_ident()} while "
        f"another thread is inside a call of the same solver; one Solver serves "
        f"one thread at a time (load one solver per thread, or serialise the calls)"
    )


class Solver:
    """A loaded solver: the compiled C module of one artefact and, for the ``taylor`` backend, its
    TorchScript linearizer.  Create it with :func:`nmpcgen.load`.

    Attributes: ``name``, ``nx``, ``nu``, ``ny`` (= nx + nu), ``N``, ``dt``, ``backend``, ``device``,
    ``manifest`` (the artefact's manifest as a dict), ``timings`` (per-phase wall times of the last
    step in microseconds), ``last_status`` (status of the last C call), ``slots`` (the C's network
    slot buffer as an (N, nslot) array; valid until :meth:`close`).

    The C memory is freed by :meth:`close`, at the end of a ``with`` block, or when the object is
    collected::

        with nmpcgen.load("generated/quad") as solver:
            u0 = solver.step(x0, yref)

    Not thread-safe, but guarded: a Solver is used by one thread at a time, and a call that overlaps
    another thread's call on the same solver raises :class:`~nmpcgen.errors.ConcurrentUseError`
    (nothing is computed).  Separate solvers, even of one artefact, run in parallel."""

    def __init__(
        self,
        art_dir,
        device: str = "cpu",
        raise_on_error: bool = True,
        threads: int | None = None,
        verify: bool = True,
        overlap: bool | None = None,
        warmup: bool = True,
    ):
        device = check_device(device)
        self._busy = threading.RLock()
        self.dir = Path(art_dir)
        man = verify_artefact(self.dir) if verify else read_manifest(self.dir)
        self.manifest = man
        self.name = man["name"]
        d = man["dims"]
        self.nx, self.nu, self.ny, self.N = d["nx"], d["nu"], d["ny"], d["N"]
        self.dt = d["dt"]
        self.statuses = {v: k for k, v in man["statuses"].items()}
        self.raise_on_error = raise_on_error
        mod = import_module(build_module(self.dir, self.name, man["sha256"]["files"] if verify else None))
        self.ffi, self.lib = mod.ffi, mod.lib
        check_module(self.lib, self.ffi, man, self.dir)
        from .artefact import describe_unlisted, unlisted

        #: Files in the folder that the manifest does not list (never compiled or loaded; see inspect).
        self.unlisted = unlisted(self.dir, man)
        if self.unlisted:
            import warnings

            warnings.warn(f"{self.dir}: {describe_unlisted(self.unlisted)}", UnlistedFilesWarning, stacklevel=3)
        self._fn = _Functions(self.lib, self.name).__getitem__
        pp = self.ffi.new(f"{self.name}_nmpc_t **")
        self._check(self._fn("create")(pp), "create")
        self._s = self.ffi.gc(pp[0], self._fn("free"))
        # the two C calls of every step, bound once (close() replaces them by the closed solver's error)
        self._c_prepare, self._c_feedback = self._fn("prepare"), self._fn("feedback")
        res = man.get("residual")
        self.backend = man.get("backend")
        self.layout = None
        self.linearizer = None
        self.nslot = 0
        self.nin = 0
        if res:
            from .layout import SlotLayout

            self.layout = SlotLayout(res["n_in"], res["n_out"], res["order"])
            self.nslot, self.nin = self.layout.nslot, self.layout.n_in
            if backend_of(self.backend).torch_at_runtime:  # else the C computes the slots in prepare()
                from .residual import Linearizer, set_threads

                if threads is not None:
                    set_threads(threads)
                lin_path = self.dir / f"{self.name}_linearizer.pt"
                self.linearizer = Linearizer.load(lin_path, device=device)
                if self.linearizer.layout != self.layout:
                    raise ArtefactError(
                        f"{lin_path}: linearizer layout {self.linearizer.layout} does not "
                        f"match the manifest's {self.layout}"
                    )
            buf = self._fn("residual_buffer")(self._s)
            self.slots = np.frombuffer(self.ffi.buffer(buf, 8 * self.N * self.nslot), dtype=np.float64).reshape(
                self.N, self.nslot
            )
            self._z = np.zeros((self.N, self.nin))
            self._zp = self.ffi.cast("double *", self._z.ctypes.data)
        self.device = device
        #: Run the network phase on a worker thread while the C computes the network-independent
        #: part of the preparation (see :meth:`prepare`); default: on when the network runs on a GPU.
        self.overlap = (
            str(device).startswith("cuda") if overlap is None else bool(overlap)
        ) and self.linearizer is not None
        self._worker = None
        self._u0 = np.zeros(self.nu)
        self._u0p = self.ffi.cast("double *", self._u0.ctypes.data)
        self._x0 = np.zeros(self.nx)
        self._xshape = self._x0.shape
        self._x0p = self.ffi.cast("double *", self._x0.ctypes.data)
        self._info = self.ffi.new(f"{self.name}_nmpc_info_t *")
        self._sqp_iterations = None  # a taylor artefact's solve: the iterations of its Python loop
        # constraints: the layout of rows, slacks and parameters (nmpcgen.constraints)
        self.constraints = man.get("constraints") or {
            "ng": 0,
            "ns": 0,
            "ncp": 0,
            "items": [],
            "rows": [],
            "func_rows": [],
            "params": [],
        }
        c = self.constraints
        self.ng, self.ns, self.ncp = c["ng"], c["ns"], c["ncp"]
        self._cp = np.zeros(max(self.ncp, 1))
        self._slack = np.zeros(max(self.ns, 1))
        self._active = self.ffi.new("int[]", max(self.ng, 1))
        params = man.get("parameters") or {"npar": 0, "runtime": []}
        #: run-time parameters: name -> (offset, size) in one node's parameter vector
        self.parameters = {r["name"]: (r["offset"], r["size"]) for r in params["runtime"]}
        #: run-time parameters whose values must be > 0 (a mass, an inertia, a time constant)
        self.positive_parameters = tuple(r["name"] for r in params["runtime"] if r.get("positive"))
        self.npar = int(params["npar"])
        self._par = np.tile(
            np.array([v for r in params["runtime"] for v in r["nominal"]], dtype=float), (self.N, 1)
        ).reshape(self.N, self.npar)
        self.tunable = hasattr(self.lib, f"{self.name}_nmpc_set_weights")
        self.timings = {"network_us": 0.0, "prepare_us": 0.0, "feedback_us": 0.0}
        self.last_status = 0
        #: Wall time of the warm-up in load, in milliseconds (0 without it).
        self.warmup_ms = 0.0
        if warmup:
            self._warm_up()

    #: Control steps the warm-up runs on a scratch instance of the C solver.
    WARMUP_STEPS = 4

    def _warm_up(self) -> None:
        """Run the network and the C through a few whole steps before the first real one, so the
        first control step is not cold: TorchScript's profiling executor compiles its graph on the
        first calls (tens of milliseconds), the module's code and the workspaces fault into memory.
        The steps run on a second, scratch instance of the C solver (created and freed here) with the
        rest state as iterate and reference, so this solver's own state is as ``create`` left it."""
        t0 = time.perf_counter()
        pp = self.ffi.new(f"{self.name}_nmpc_t **")
        if self._fn("create")(pp) != 0:
            return
        scratch = self.ffi.gc(pp[0], self._fn("free"))
        self._fn("reset")(scratch, self.ffi.NULL)
        X, _ = self._iterate_of(scratch)
        x0 = np.ascontiguousarray(X[0])
        u = np.zeros(self.nu)
        z = np.zeros((self.N, self.nin)) if self.nslot else None
        slots = None
        if self.linearizer is not None:
            slots = np.frombuffer(
                self.ffi.buffer(self._fn("residual_buffer")(scratch), 8 * self.N * self.nslot), dtype=np.float64
            ).reshape(self.N, self.nslot)
        for _ in range(self.WARMUP_STEPS):
            if slots is not None:
                self._fn("features")(scratch, self._ptr(z))
                self.linearizer(z, out=slots)
            self._fn("prepare")(scratch)
            self._fn("feedback")(scratch, self._ptr(x0), self._ptr(u))
            self._fn("shift")(scratch)
        if self.overlap:  # start the worker thread now rather than in the first step
            from concurrent.futures import ThreadPoolExecutor

            self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"{self.name}-network")
            self._worker.submit(lambda: None).result()
        if self.linearizer is not None:  # the next call brings this solver's arrays back into the cache
            self.linearizer(self._z, out=self.slots)
            self.slots[:] = 0.0
        del scratch
        self.warmup_ms = (time.perf_counter() - t0) * 1e3

    def _iterate_of(self, handle) -> tuple[np.ndarray, np.ndarray]:
        X = np.zeros((self.N + 1, self.nx))
        U = np.zeros((self.N, self.nu))
        self._fn("get_iterate")(handle, self._ptr(X), self._ptr(U))
        return X, U

    # ---------------------------------------------------------------------------------------
    def __repr__(self) -> str:
        state = ", closed" if self.closed else ""
        return (
            f"<nmpcgen.Solver {self.name!r} nx={self.nx} nu={self.nu} N={self.N} dt={self.dt} "
            f"backend={self.backend or 'nominal'} device={self.device!r}{state}>"
        )

    def __enter__(self) -> "Solver":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has freed the C memory."""
        return getattr(self, "_s", None) is None

    def status_name(self, status: int) -> str:
        """Symbolic name of a C status code (``"OK"``, ``"QP_MAXITER"``, ...; ``"UNKNOWN"`` if not one)."""
        return self.statuses.get(int(status), "UNKNOWN")

    def _check(self, status: int, what: str) -> int:
        self.last_status = status
        if status != 0 and self.raise_on_error:
            raise SolverError(f"{self.name}_nmpc_{what} failed", status, self.status_name(status))
        return status

    def _ptr(self, arr):
        return self.ffi.cast("double *", arr.ctypes.data)

    @_exclusive
    def reset(self, x0=None) -> None:
        """Iterate = x0 at every node (default: the origin, level) and hover thrust."""
        if x0 is None:
            self._check(self._fn("reset")(self._s, self.ffi.NULL), "reset")
        else:
            x = _as_array(x0, (self.nx,), "x0")
            self._check(self._fn("reset")(self._s, self._ptr(x)), "reset")

    @_exclusive
    def set_reference(self, yref) -> None:
        """Set the reference of every node: ``yref`` is (N+1, nx+nu), rows ``[x_ref, u_ref]`` (the
        last row's ``u_ref`` is unused)."""
        y = _as_array(yref, (self.N + 1, self.ny), "yref")
        self._check(self._fn("set_reference")(self._s, self._ptr(y)), "set_reference")

    @_exclusive
    def set_iterate(self, X, U) -> None:
        """Replace the iterate (the linearisation point of the next :meth:`prepare`): states ``X``
        (N+1, nx) and inputs ``U`` (N, nu), e.g. a warm start from another solver or a plan."""
        Xa = _as_array(X, (self.N + 1, self.nx), "X")
        Ua = _as_array(U, (self.N, self.nu), "U")
        self._check(self._fn("set_iterate")(self._s, self._ptr(Xa), self._ptr(Ua)), "set_iterate")

    @_exclusive
    def iterate(self) -> tuple[np.ndarray, np.ndarray]:
        """Predicted states (N+1, nx) and inputs (N, nu) of the current iterate."""
        X = np.zeros((self.N + 1, self.nx))
        U = np.zeros((self.N, self.nu))
        self._fn("get_iterate")(self._s, self._ptr(X), self._ptr(U))
        return X, U

    @property
    def x_pred(self) -> np.ndarray:
        """Predicted states (N+1, nx) of the current iterate (a copy)."""
        return self.iterate()[0]

    @property
    def u_pred(self) -> np.ndarray:
        """Predicted inputs (N, nu) of the current iterate (a copy)."""
        return self.iterate()[1]

    @_exclusive
    def features(self) -> np.ndarray:
        """Network inputs z_k = phi(xbar_k, ubar_k) of the current iterate, (N, n_in)."""
        self._fn("features")(self._s, self._zp)
        return self._z.copy()

    # run-time parameters, weights and bounds -------------------------------------------------
    @_exclusive
    def set_parameters(self, stage: int | None = None, **values) -> None:
        """Set run-time parameters by name (the config's ``[parameters] runtime``), e.g.
        ``set_parameters(mass=1.3)``: every node, or only node ``stage`` (0 <= stage < N).  A value
        is a number or an array of the parameter's size; for all nodes it may also be an (N, size)
        array (one row per node, for time-varying parameters).  Parameters not named keep their
        values.  Raises InputError for an unknown name, a wrong shape, a non-finite value or a value
        <= 0 of a positive parameter (the model's ``positive``: mass, inertia, ...), and then changes
        nothing."""
        if stage is not None and (
            isinstance(stage, bool) or not isinstance(stage, (int, np.integer)) or not 0 <= stage < self.N
        ):
            raise InputError(f"stage: expected a node index 0 <= stage < {self.N} or None (every node), got {stage!r}")
        new = self._par.copy()
        for name, value in values.items():
            if name not in self.parameters:
                allowed = sorted(self.parameters) or "none (the config's [parameters] runtime is empty)"
                raise InputError(f"set_parameters: unknown run-time parameter {name!r}; this solver has {allowed}")
            off, n = self.parameters[name]
            try:
                arr = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError):
                raise InputError(
                    f"{name}: expected a number or an array of {n}, got {type(value).__name__} {value!r}"
                ) from None
            shapes = [(), (n,), (1, n)] if n == 1 else [(n,)]
            per_node = stage is None and arr.shape in ((self.N, n),) + (((self.N,),) if n == 1 else ())
            if arr.shape not in shapes and not per_node:
                allowed = " or ".join(str(s) for s in shapes + ([(self.N, n)] if stage is None else []))
                raise InputError(f"{name}: expected shape {allowed}, got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise InputError(f"{name}: expected finite values, got {arr.tolist()!r}")
            if name in self.positive_parameters and not np.all(arr > 0):
                raise InputError(f"{name}: expected values > 0 (a positive model parameter), got {arr.tolist()!r}")
            rows = slice(None) if stage is None else slice(stage, stage + 1)
            new[rows, off : off + n] = arr.reshape(self.N, n) if per_node else arr.reshape(n)
        for k in range(self.N) if stage is None else (stage,):
            row = np.ascontiguousarray(new[k])
            self._check(self._fn("set_stage_parameters")(self._s, k, self._ptr(row)), "set_stage_parameters")
        self._par = new

    @_exclusive
    def get_parameters(self) -> dict:
        """The run-time parameters of every node: name -> (N, size) array."""
        P = np.zeros((self.N, max(self.npar, 1)))
        self._check(self._fn("get_parameters")(self._s, self._ptr(P)), "get_parameters")
        return {name: P[:, off : off + n].copy() for name, (off, n) in self.parameters.items()}

    def _tunable(self, what):
        if not self.tunable:
            raise InputError(
                f"{what}: this solver was generated with its weights and bounds compiled in "
                f"(tunable=False); regenerate it to set them at run time"
            )

    def _vec(self, value, n, name, positive=False, nonneg=False):
        if value is None:
            return None
        arr = _as_array(value, (n,), name)
        if not np.all(np.isfinite(arr)):
            raise InputError(f"{name}: expected finite values, got {arr.tolist()!r}")
        if positive and not np.all(arr > 0):
            raise InputError(f"{name}: expected values > 0, got {arr.tolist()!r}")
        if nonneg and not np.all(arr >= 0):
            raise InputError(f"{name}: expected values >= 0, got {arr.tolist()!r}")
        return arr

    @_exclusive
    def set_weights(self, Q=None, R=None, Q_terminal=None) -> None:
        """Set the cost weights at run time (diagonals: Q and Q_terminal of nx values >= 0, R of nu
        values > 0); a part left None keeps its value."""
        self._tunable("set_weights")
        q = self._vec(Q, self.nx, "Q", nonneg=True)
        r = self._vec(R, self.nu, "R", positive=True)
        qn = self._vec(Q_terminal, self.nx, "Q_terminal", nonneg=True)
        ptr = lambda a: self.ffi.NULL if a is None else self._ptr(a)  # noqa: E731
        self._check(self._fn("set_weights")(self._s, ptr(q), ptr(r), ptr(qn)), "set_weights")

    @_exclusive
    def set_bounds(self, u_min=None, u_max=None) -> None:
        """Set the input bounds at run time (nu values each, u_min < u_max); None keeps a side."""
        self._tunable("set_bounds")
        lo = self._vec(u_min, self.nu, "u_min")
        hi = self._vec(u_max, self.nu, "u_max")
        cur = self.weights()
        lo_ = cur["u_min"] if lo is None else lo
        hi_ = cur["u_max"] if hi is None else hi
        if not np.all(lo_ < hi_):
            i = int(np.argmin(hi_ - lo_))
            raise InputError(f"u_max[{i}]: value {float(hi_[i])!r} must be greater than u_min[{i}] = {float(lo_[i])!r}")
        ptr = lambda a: self.ffi.NULL if a is None else self._ptr(a)  # noqa: E731
        self._check(self._fn("set_bounds")(self._s, ptr(lo), ptr(hi)), "set_bounds")

    @_exclusive
    def weights(self) -> dict:
        """The current weights and bounds: Q, R, Q_terminal, u_min, u_max."""
        self._tunable("weights")
        out = {
            "Q": np.zeros(self.nx),
            "R": np.zeros(self.nu),
            "Q_terminal": np.zeros(self.nx),
            "u_min": np.zeros(self.nu),
            "u_max": np.zeros(self.nu),
        }
        self._fn("get_weights")(self._s, *(self._ptr(out[k]) for k in ("Q", "R", "Q_terminal", "u_min", "u_max")))
        return out

    @_exclusive
    def set_slots(self, slots) -> None:
        """Write the network slots directly (N, nslot), e.g. from another runtime."""
        s = _as_array(slots, (self.N, self.nslot), "slots")
        self._check(self._fn("set_residual")(self._s, self._ptr(s)), "set_residual")

    @_exclusive
    def update_slots(self) -> None:
        """Network phase: one batched torch call fills every node's slots in the C buffer (with
        the c-taylor backend the C does this inside prepare)."""
        if self.linearizer is None:
            return
        self._fn("features")(self._s, self._zp)
        self.linearizer(self._z, out=self.slots)

    def prepare(self) -> int:
        """Network phase, then the C preparation (linearise, condense, factorise).

        With :attr:`overlap` the network runs on a worker thread (torch releases the GIL; on a GPU the
        thread mostly waits for the device) while this thread runs ``prepare_start``, the part of the
        C preparation that does not need the slots (the iterate's checks and the cost gradients);
        ``prepare_finish`` (the linearisation with the Taylor residual, the condensing and the
        factorisation: everything else) starts once the slots are in, since every node's dynamics
        Jacobian depends on them.  ``timings["network_us"]`` is then the wall time until the slots
        were in (``prepare_start`` ran inside it) and ``prepare_us`` that of ``prepare_finish``."""
        # @_exclusive's guard, written out: prepare and feedback are the calls of every step, and the
        # decorator's argument forwarding cost 0.5 us of each on the development machine (with the
        # other lookups saved here, prepare + feedback took 5.0 instead of 7.5 us besides the C).
        busy = self._busy
        if not busy.acquire(False):
            _concurrent(self, "prepare")
        try:
            if self.overlap:
                return self._prepare_overlapped()
            lin = self.linearizer
            tm = self.timings
            if lin is not None:  # update_slots, inside this call's guard
                t0 = _now_ns()
                self._fn("features")(self._s, self._zp)
                lin(self._z, out=self.slots)
                t1 = _now_ns()
                tm["network_us"] = (t1 - t0) * _NS
            else:  # the C computes or holds the slots: no network phase of its own (c-taylor's is in prepare_us)
                t1 = _now_ns()
                tm["network_us"] = 0.0
            st = self._c_prepare(self._s)
            tm["prepare_us"] = (_now_ns() - t1) * _NS
            self.last_status = st
            return self._check(st, "prepare") if st != 0 else st  # _check raises, if it is to
        finally:
            busy.release()

    def _prepare_overlapped(self) -> int:
        if self._worker is None:
            from concurrent.futures import ThreadPoolExecutor

            self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"{self.name}-network")
        t0 = time.perf_counter_ns()
        self._fn("features")(self._s, self._zp)
        pending = self._worker.submit(self.linearizer, self._z, self.slots)
        st = self._fn("prepare_start")(self._s)
        pending.result()  # re-raises the network's error, if any
        t1 = time.perf_counter_ns()
        if st == 0:
            st = self._fn("prepare_finish")(self._s)
        t2 = time.perf_counter_ns()
        self.timings["network_us"] = (t1 - t0) * _NS
        self.timings["prepare_us"] = (t2 - t1) * _NS
        return self._check(st, "prepare")

    def close(self) -> None:
        """Stop the overlap worker thread and free the C memory now (also done at the end of a
        ``with`` block, or when the solver is collected).  Any later call raises
        :class:`SolverError`; arrays taken from :attr:`slots` before must not be used after.
        Closing twice is harmless."""
        if self._worker is not None:
            self._worker.shutdown(wait=True)
            self._worker = None
        if getattr(self, "_s", None) is not None:
            name = self.name

            def closed(n):
                raise SolverError(
                    f"{name}_nmpc_{n}: the solver is closed (close() or a with block freed "
                    f"its C memory); load it again",
                    -1,
                    "CLOSED",
                )

            self._fn = closed
            self._c_prepare = lambda *_: closed("prepare")
            self._c_feedback = lambda *_: closed("feedback")
            if getattr(self, "slots", None) is not None:
                self.slots = self.slots.copy()  # the C buffer it viewed goes away
            self.ffi.release(self._s)
            self._s = None

    def __del__(self):
        worker = getattr(self, "_worker", None)
        if worker is not None:
            worker.shutdown(wait=False)

    def feedback(self, x0) -> np.ndarray:
        """Solve for the measured state; returns u0.  On failure raises SolverError (or, with
        raise_on_error=False, returns the fallback command and sets ``last_status``)."""
        busy = self._busy  # @_exclusive's guard, written out as in prepare
        if not busy.acquire(False):
            _concurrent(self, "feedback")
        try:
            if type(x0) is np.ndarray and x0.dtype is _F64 and x0.shape == self._xshape:
                self._x0[...] = x0  # the common case, in a few attribute reads: feedback is on the latency path
            else:
                self._x0[...] = _as_array(x0, self._xshape, "x0")
            t0 = _now_ns()
            st = self._c_feedback(self._s, self._x0p, self._u0p)
            self.timings["feedback_us"] = (_now_ns() - t0) * _NS
            self.last_status = st
            if st != 0:
                self._check(st, "feedback")  # raises, if it is to
            return self._u0.copy()
        finally:
            busy.release()

    @_exclusive
    def solve(self, x0, max_iter: int = 50, tol: float = 1e-8) -> np.ndarray:
        """Solve the OCP at the measured state ``x0`` to convergence (initialisation, replanning
        after a jump): SQP iterations, each a prepare (the network phase included) and a feedback
        whose step is globalised by a merit line search, until the full step is below ``tol`` in
        every component of the iterate.  Returns u0; :meth:`info` reports ``sqp_iterations``,
        ``step`` and ``alpha`` of the last iteration.  When ``max_iter`` iterations do not reach
        ``tol`` the status is ``NOT_CONVERGED`` (SolverError, or with raise_on_error=False the last
        iterate's first input and ``last_status``).  The C twin is ``<name>_nmpc_solve``."""
        self._x0[:] = _as_array(x0, (self.nx,), "x0")
        if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
            raise InputError(f"solve: max_iter must be a positive integer, got {max_iter!r}")
        if not (isinstance(tol, (int, float, np.floating)) and np.isfinite(tol) and tol > 0):
            raise InputError(f"solve: tol must be a finite number > 0, got {tol!r}")
        it = self.ffi.new("int *")
        fn = self._fn("solve")
        self._sqp_iterations = None
        if self.linearizer is None:  # the C holds or computes everything the iterations need
            st = fn(self._s, self._x0p, int(max_iter), float(tol), self._u0p, it)
        else:  # the network phase at every iterate, then one C iteration
            st = 0
            for n in range(1, int(max_iter) + 1):
                self.update_slots()
                st = fn(self._s, self._x0p, 1, float(tol), self._u0p, it)
                self._sqp_iterations = n
                if self.status_name(st) != "NOT_CONVERGED":  # converged (OK) or failed
                    break
        self._check(st, "solve")
        return self._u0.copy()

    @_exclusive
    def shift(self) -> None:
        """Move the iterate one node ahead (node k takes node k+1's values, the last node is kept):
        the warm start of the next step."""
        self._check(self._fn("shift")(self._s), "shift")

    @_exclusive
    def info(self) -> dict:
        """Status and QP statistics of the last feedback: ``{"status", "status_name",
        "qp_iterations", "n_active"}`` (``qp_iterations``: the active-set iterations of feedback's QP;
        with ``[qp] presolve`` those that ``prepare`` ran for the predicted state are not counted) and
        ``"replans"`` (plans that ``[robust] replan_tilt`` dropped since the last :meth:`reset`); of the last :meth:`solve`: ``"sqp_iterations"``, ``"step"``
        (the largest component of its last full step) and ``"alpha"`` (the step length taken)."""
        self._fn("get_info")(self._s, self._info)
        return {
            "status": self._info.status,
            "status_name": self.status_name(self._info.status),
            "qp_iterations": self._info.qp_iterations,
            "n_active": self._info.n_active,
            "sqp_iterations": self._info.sqp_iterations if self._sqp_iterations is None else self._sqp_iterations,
            "step": self._info.step,
            "alpha": self._info.alpha,
            "replans": self._info.replans,
        }

    # ---------------------------------------------------------------------------------------
    # constraints
    def _item(self, name: str) -> tuple[int, dict]:
        for i, it in enumerate(self.constraints["items"]):
            if it["name"] == name:
                return i, it
        raise InputError(
            f"constraint {name!r}: no such constraint; the solver has "
            f"{[it['name'] for it in self.constraints['items']] or 'none'}"
        )

    def constraint_params(self, name: str | None = None) -> dict:
        """The run-time constraint parameters, per constraint name and field (a tilt limit as
        ``max_deg`` besides the stored ``cos_max``); with ``name``, that constraint's only."""
        self._fn("get_constraint_params")(self._s, self._ptr(self._cp))
        out: dict = {}
        for p in self.constraints["params"]:
            v = self._cp[p["offset"] : p["offset"] + p["size"]].copy()
            d = out.setdefault(p["constraint"], {})
            d[p["field"]] = v
            if p["field"] == "cos_max":
                d["max_deg"] = np.degrees(np.arccos(np.clip(v, -1.0, 1.0)))
        return out[name] if name is not None else out

    def set_constraint_params(self, name: str, **fields) -> None:
        """Change a constraint's parameters at run time, e.g. ``set_constraint_params("sphere",
        centre=(1, 2, 1), radius=0.8)`` or ``set_constraint_params("tilt", max_deg=25)``; takes
        effect at the next ``prepare``.  A field the constraint lacks, a wrong size, a value out of
        range (negative radius) or min >= max is an :class:`InputError` and changes nothing."""
        _, it = self._item(name)
        self._fn("get_constraint_params")(self._s, self._ptr(self._cp))
        cp = self._cp.copy()
        mine = {p["field"]: p for p in self.constraints["params"] if p["constraint"] == name}
        if "max_deg" in fields and "cos_max" in mine:
            deg = fields.pop("max_deg")
            if isinstance(deg, bool) or not isinstance(deg, (int, float)) or not 0 < deg < 180:
                raise InputError(f"constraint {name!r}.max_deg: expected a number in (0, 180), got {deg!r}")
            fields["cos_max"] = float(np.cos(np.radians(deg)))
        for fld, val in fields.items():
            if fld not in mine:
                raise InputError(
                    f"constraint {name!r} ({it['kind']}): no parameter {fld!r}; expected one of "
                    f"{sorted(mine) + (['max_deg'] if 'cos_max' in mine else [])}"
                )
            p = mine[fld]
            arr = np.atleast_1d(np.asarray(val, dtype=float)).ravel()
            if arr.size != p["size"]:
                raise InputError(f"constraint {name!r}.{fld}: expected {p['size']} value(s), got {arr.size}")
            lo = -np.inf if p["range"][0] is None else p["range"][0]
            hi = np.inf if p["range"][1] is None else p["range"][1]
            if not np.all(np.isfinite(arr)) or np.any(arr < lo) or np.any(arr > hi):
                raise InputError(
                    f"constraint {name!r}.{fld}: value {arr.tolist()} is out of range; expected "
                    f"finite values in [{lo}, {hi}]"
                )
            cp[p["offset"] : p["offset"] + p["size"]] = arr
        if "min" in mine and "max" in mine:
            a, b = mine["min"], mine["max"]
            lo, hi = cp[a["offset"] : a["offset"] + a["size"]], cp[b["offset"] : b["offset"] + b["size"]]
            if np.any(lo >= hi):
                raise InputError(f"constraint {name!r}: min {lo.tolist()} must be below max {hi.tolist()}")
        self._check(self._fn("set_constraint_params")(self._s, self._ptr(cp)), "set_constraint_params")

    def slacks(self) -> dict:
        """Slacks of the soft constraints after the last successful feedback: per name an array
        (nodes, soft rows of that constraint at a node) with the node numbers; 0 where it holds."""
        self._fn("get_slacks")(self._s, self._ptr(self._slack))
        return self._per_constraint(lambda g, row: self._slack[row[2]] if row[2] >= 0 else None)

    def active_constraints(self) -> dict:
        """Active rows after the last successful feedback, per constraint name: an int array
        (nodes, rows) with -1 at the lower bound, +1 at the upper, 0 inactive, and the nodes."""
        self._fn("get_active")(self._s, self._active)
        return self._per_constraint(lambda g, row: self._active[g])

    def _per_constraint(self, value) -> dict:
        c = self.constraints
        out: dict = {}
        for g, row in enumerate(c["rows"]):
            v = value(g, row)
            if v is None:
                continue
            name = c["items"][c["func_rows"][row[1]][0]]["name"]
            out.setdefault(name, {}).setdefault(row[0], []).append(v)
        res = {}
        for n, d in out.items():  # a row a node lacks (a tilt's ``between`` rows at node N) reads 0
            width = max(len(v) for v in d.values())
            vals = np.array([list(d[k]) + [0] * (width - len(d[k])) for k in sorted(d)])
            res[n] = {"nodes": np.array(sorted(d)), "values": vals}
        return res

    @_exclusive
    def step(self, x0, yref, shift: bool = False) -> np.ndarray:
        """One whole control step: set_reference, prepare, feedback; returns u0.

        ``shift=True`` then moves the iterate one node (``dt``) ahead: right only when the control
        period equals ``dt``.  At a faster control rate (50 Hz with ``dt = 0.1 s``) a shift per step
        runs the warm start ahead of the vehicle, five nodes per node of flight, and a large
        manoeuvre (a 2 m waypoint step) then diverges; without it the iterate lags by one control
        period, which the next RTI step absorbs."""
        self.set_reference(yref)
        self.prepare()
        u0 = self.feedback(x0)
        if shift:
            self.shift()
        return u0


def load(
    art_dir,
    device: str = "cpu",
    raise_on_error: bool = True,
    threads: int | None = None,
    overlap: bool | None = None,
    warmup: bool = True,
) -> Solver:
    """Load a generated solver folder: checks the manifest, builds the module if needed.

    ``device``: where the network runs (``"cpu"``, ``"cuda"``, ``"cuda:N"``; checked first, an
    :class:`InputError` names a bad one).  ``raise_on_error``: raise :class:`SolverError` on a failed
    step (default) or return the fallback command and set ``last_status``.  ``threads``: torch's
    intra-op threads.  ``overlap`` (default: on for a ``cuda`` device) runs the network phase beside
    the network-independent C preparation (:meth:`Solver.prepare`).  ``warmup`` (default on) runs a few steps on a scratch
    instance before returning, so that the first real control step is not slowed by TorchScript's
    graph compilation and first-touch page faults (``solver.warmup_ms`` says how long it took)."""
    return Solver(
        art_dir, device=device, raise_on_error=raise_on_error, threads=threads, overlap=overlap, warmup=warmup
    )
