"""Python runtime of a generated solver: ``nmpcgen.load(dir)``.

Per control step::

    solver.set_reference(yref)   # (N+1) x (nx+nu)
    solver.prepare()             # network slots (torch, one batched call) + QP preparation (C)
    u0 = solver.feedback(x0)     # QP solve for the measured state; SolverError on failure
    solver.shift()

``solver.timings`` holds the last step's per-phase wall times in microseconds.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .build import build_module, import_module
from .codegen import sha256_file
from .errors import ArtefactError, InputError, SolverError

_NS = 1e-3  # ns -> us


def read_manifest(art_dir) -> dict:
    art_dir = Path(art_dir)
    mpath = art_dir / "manifest.json"
    if not art_dir.is_dir():
        raise ArtefactError(f"{art_dir}: artefact folder not found")
    if not mpath.is_file():
        raise ArtefactError(f"{mpath}: manifest not found; is {art_dir} a complete nmpcgen artefact?")
    try:
        man = json.loads(mpath.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise ArtefactError(f"{mpath}: not valid JSON ({exc})") from None
    for key in ("name", "dims", "sha256", "statuses"):
        if key not in man:
            raise ArtefactError(f"{mpath}: missing key {key!r}")
    return man


def verify_artefact(art_dir, man: dict | None = None) -> dict:
    """Check that every file listed in the manifest exists with its recorded sha256."""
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


def _as_array(value, shape, name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a float array of shape {tuple(shape)}, got "
                         f"{type(value).__name__} of {np.asarray(value).dtype}") from None
    if arr.shape != tuple(shape):
        raise InputError(f"{name}: expected shape {tuple(shape)}, got {arr.shape}")
    return np.ascontiguousarray(arr)


class Solver:
    """A loaded solver.  Use :func:`nmpcgen.load`."""

    def __init__(self, art_dir, device: str = "cpu", raise_on_error: bool = True, threads: int | None = None,
                 verify: bool = True, overlap: bool | None = None):
        self.dir = Path(art_dir)
        man = verify_artefact(self.dir) if verify else read_manifest(self.dir)
        self.manifest = man
        self.name = man["name"]
        d = man["dims"]
        self.nx, self.nu, self.ny, self.N = d["nx"], d["nu"], d["ny"], d["N"]
        self.dt = d["dt"]
        self.statuses = {v: k for k, v in man["statuses"].items()}
        self.raise_on_error = raise_on_error
        mod = import_module(build_module(self.dir, self.name))
        self.ffi, self.lib = mod.ffi, mod.lib
        self._fn = lambda n: getattr(self.lib, f"{self.name}_nmpc_{n}")  # noqa: E731
        pp = self.ffi.new(f"{self.name}_nmpc_t **")
        self._check(self._fn("create")(pp), "create")
        self._s = self.ffi.gc(pp[0], self._fn("free"))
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
            if self.backend != "c-taylor":  # c-taylor: the C computes the slots in prepare()
                from .residual import Linearizer, set_threads
                if threads is not None:
                    set_threads(threads)
                lin_path = self.dir / f"{self.name}_linearizer.pt"
                self.linearizer = Linearizer.load(lin_path, device=device)
                if self.linearizer.layout != self.layout:
                    raise ArtefactError(f"{lin_path}: linearizer layout {self.linearizer.layout} does not "
                                        f"match the manifest's {self.layout}")
            buf = self._fn("residual_buffer")(self._s)
            self.slots = np.frombuffer(self.ffi.buffer(buf, 8 * self.N * self.nslot),
                                       dtype=np.float64).reshape(self.N, self.nslot)
            self._z = np.zeros((self.N, self.nin))
            self._zp = self.ffi.cast("double *", self._z.ctypes.data)
        self.device = device
        #: Run the network phase on a worker thread while the C computes the network-independent
        #: part of the preparation (see :meth:`prepare`); default: on when the network runs on a GPU.
        self.overlap = (str(device).startswith("cuda") if overlap is None else bool(overlap)) \
            and self.linearizer is not None
        self._worker = None
        self._u0 = np.zeros(self.nu)
        self._u0p = self.ffi.cast("double *", self._u0.ctypes.data)
        self._x0 = np.zeros(self.nx)
        self._x0p = self.ffi.cast("double *", self._x0.ctypes.data)
        self._info = self.ffi.new(f"{self.name}_nmpc_info_t *")
        params = man.get("parameters") or {"npar": 0, "runtime": []}
        #: run-time parameters: name -> (offset, size) in one node's parameter vector
        self.parameters = {r["name"]: (r["offset"], r["size"]) for r in params["runtime"]}
        self.npar = int(params["npar"])
        self._par = np.tile(np.array([v for r in params["runtime"] for v in r["nominal"]], dtype=float),
                            (self.N, 1)).reshape(self.N, self.npar)
        self.tunable = hasattr(self.lib, f"{self.name}_nmpc_set_weights")
        self.timings = {"network_us": 0.0, "prepare_us": 0.0, "feedback_us": 0.0}
        self.last_status = 0

    # ---------------------------------------------------------------------------------------
    def status_name(self, status: int) -> str:
        return self.statuses.get(int(status), "UNKNOWN")

    def _check(self, status: int, what: str) -> int:
        self.last_status = status
        if status != 0 and self.raise_on_error:
            raise SolverError(f"{self.name}_nmpc_{what} failed", status, self.status_name(status))
        return status

    def _ptr(self, arr):
        return self.ffi.cast("double *", arr.ctypes.data)

    def reset(self, x0=None) -> None:
        """Iterate = x0 at every node (default: the origin, level) and hover thrust."""
        if x0 is None:
            self._check(self._fn("reset")(self._s, self.ffi.NULL), "reset")
        else:
            x = _as_array(x0, (self.nx,), "x0")
            self._check(self._fn("reset")(self._s, self._ptr(x)), "reset")

    def set_reference(self, yref) -> None:
        y = _as_array(yref, (self.N + 1, self.ny), "yref")
        self._check(self._fn("set_reference")(self._s, self._ptr(y)), "set_reference")

    def set_iterate(self, X, U) -> None:
        Xa = _as_array(X, (self.N + 1, self.nx), "X")
        Ua = _as_array(U, (self.N, self.nu), "U")
        self._check(self._fn("set_iterate")(self._s, self._ptr(Xa), self._ptr(Ua)), "set_iterate")

    def iterate(self) -> tuple[np.ndarray, np.ndarray]:
        """Predicted states (N+1, nx) and inputs (N, nu) of the current iterate."""
        X = np.zeros((self.N + 1, self.nx))
        U = np.zeros((self.N, self.nu))
        self._fn("get_iterate")(self._s, self._ptr(X), self._ptr(U))
        return X, U

    @property
    def x_pred(self) -> np.ndarray:
        return self.iterate()[0]

    @property
    def u_pred(self) -> np.ndarray:
        return self.iterate()[1]

    def features(self) -> np.ndarray:
        """Network inputs z_k = phi(xbar_k, ubar_k) of the current iterate, (N, n_in)."""
        self._fn("features")(self._s, self._zp)
        return self._z.copy()

    # run-time parameters, weights and bounds -------------------------------------------------
    def set_parameters(self, stage: int | None = None, **values) -> None:
        """Set run-time parameters by name (the config's ``[parameters] runtime``), e.g.
        ``set_parameters(mass=1.3)``: every node, or only node ``stage`` (0 <= stage < N).  A value
        is a number or an array of the parameter's size; for all nodes it may also be an (N, size)
        array (one row per node, for time-varying parameters).  Parameters not named keep their
        values.  Raises InputError for an unknown name, a wrong shape or a non-finite value, and
        then changes nothing."""
        if stage is not None and (isinstance(stage, bool) or not isinstance(stage, (int, np.integer))
                                  or not 0 <= stage < self.N):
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
                raise InputError(f"{name}: expected a number or an array of {n}, got {type(value).__name__} "
                                 f"{value!r}") from None
            shapes = [(), (n,), (1, n)] if n == 1 else [(n,)]
            per_node = stage is None and arr.shape in ((self.N, n),) + (((self.N,),) if n == 1 else ())
            if arr.shape not in shapes and not per_node:
                allowed = " or ".join(str(s) for s in shapes + ([(self.N, n)] if stage is None else []))
                raise InputError(f"{name}: expected shape {allowed}, got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise InputError(f"{name}: expected finite values, got {arr.tolist()!r}")
            rows = slice(None) if stage is None else slice(stage, stage + 1)
            new[rows, off:off + n] = arr.reshape(self.N, n) if per_node else arr.reshape(n)
        for k in (range(self.N) if stage is None else (stage,)):
            row = np.ascontiguousarray(new[k])
            self._check(self._fn("set_stage_parameters")(self._s, k, self._ptr(row)), "set_stage_parameters")
        self._par = new

    def get_parameters(self) -> dict:
        """The run-time parameters of every node: name -> (N, size) array."""
        P = np.zeros((self.N, max(self.npar, 1)))
        self._check(self._fn("get_parameters")(self._s, self._ptr(P)), "get_parameters")
        return {name: P[:, off:off + n].copy() for name, (off, n) in self.parameters.items()}

    def _tunable(self, what):
        if not self.tunable:
            raise InputError(f"{what}: this solver was generated with its weights and bounds compiled in "
                             f"(tunable=False); regenerate it to set them at run time")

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

    def set_weights(self, Q=None, R=None, Q_terminal=None) -> None:
        """Set the cost weights at run time (diagonals: Q and Q_terminal of nx values >= 0, R of nu
        values > 0); a part left None keeps its value."""
        self._tunable("set_weights")
        q = self._vec(Q, self.nx, "Q", nonneg=True)
        r = self._vec(R, self.nu, "R", positive=True)
        qn = self._vec(Q_terminal, self.nx, "Q_terminal", nonneg=True)
        ptr = lambda a: self.ffi.NULL if a is None else self._ptr(a)  # noqa: E731
        self._check(self._fn("set_weights")(self._s, ptr(q), ptr(r), ptr(qn)), "set_weights")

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

    def weights(self) -> dict:
        """The current weights and bounds: Q, R, Q_terminal, u_min, u_max."""
        self._tunable("weights")
        out = {"Q": np.zeros(self.nx), "R": np.zeros(self.nu), "Q_terminal": np.zeros(self.nx),
               "u_min": np.zeros(self.nu), "u_max": np.zeros(self.nu)}
        self._fn("get_weights")(self._s, *(self._ptr(out[k]) for k in ("Q", "R", "Q_terminal", "u_min", "u_max")))
        return out

    def set_slots(self, slots) -> None:
        """Write the network slots directly (N, nslot), e.g. from another runtime."""
        s = _as_array(slots, (self.N, self.nslot), "slots")
        self._check(self._fn("set_residual")(self._s, self._ptr(s)), "set_residual")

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
        if not self.overlap:
            t0 = time.perf_counter_ns()
            self.update_slots()
            t1 = time.perf_counter_ns()
            st = self._fn("prepare")(self._s)
            t2 = time.perf_counter_ns()
        else:
            if self._worker is None:
                from concurrent.futures import ThreadPoolExecutor
                self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"{self.name}-network")
            t0 = time.perf_counter_ns()
            self._fn("features")(self._s, self._zp)
            pending = self._worker.submit(self.linearizer, self._z, self.slots)
            st = self._fn("prepare_start")(self._s)
            pending.result()   # re-raises the network's error, if any
            t1 = time.perf_counter_ns()
            if st == 0:
                st = self._fn("prepare_finish")(self._s)
            t2 = time.perf_counter_ns()
        self.timings["network_us"] = (t1 - t0) * _NS
        self.timings["prepare_us"] = (t2 - t1) * _NS
        return self._check(st, "prepare")

    def close(self) -> None:
        """Stop the overlap worker thread, if one was started (also done when the solver is collected)."""
        if self._worker is not None:
            self._worker.shutdown(wait=True)
            self._worker = None

    def __del__(self):
        worker = getattr(self, "_worker", None)
        if worker is not None:
            worker.shutdown(wait=False)

    def feedback(self, x0) -> np.ndarray:
        """Solve for the measured state; returns u0.  On failure raises SolverError (or, with
        raise_on_error=False, returns the fallback command and sets ``last_status``)."""
        self._x0[:] = _as_array(x0, (self.nx,), "x0")
        t0 = time.perf_counter_ns()
        st = self._fn("feedback")(self._s, self._x0p, self._u0p)
        self.timings["feedback_us"] = (time.perf_counter_ns() - t0) * _NS
        self._check(st, "feedback")
        return self._u0.copy()

    def shift(self) -> None:
        self._check(self._fn("shift")(self._s), "shift")

    def info(self) -> dict:
        self._fn("get_info")(self._s, self._info)
        return {"status": self._info.status, "status_name": self.status_name(self._info.status),
                "qp_iterations": self._info.qp_iterations, "n_active": self._info.n_active}

    def step(self, x0, yref) -> np.ndarray:
        """One whole control step: set_reference, prepare, feedback, shift."""
        self.set_reference(yref)
        self.prepare()
        u0 = self.feedback(x0)
        self.shift()
        return u0


def load(art_dir, device: str = "cpu", raise_on_error: bool = True, threads: int | None = None,
         overlap: bool | None = None) -> Solver:
    """Load a generated solver folder: checks the manifest, builds the module if needed.  ``overlap``
    (default: on for a ``cuda`` device) runs the network phase beside the network-independent C
    preparation (:meth:`Solver.prepare`)."""
    return Solver(art_dir, device=device, raise_on_error=raise_on_error, threads=threads, overlap=overlap)
