"""``nmpcgen build``: config + TorchScript residual in, artefact folder (and compiled module) out.

Generation and compilation are separate steps (:func:`generate`, then
:func:`nmpcgen.build.build_module`); :func:`build` chains them.  Everything that can fail on bad
input (config, model) fails before anything is written; the rest happens in a staging folder that
is moved into place at the end, manifest last (:mod:`nmpcgen.outdir`), so no failed or killed build
leaves a folder looking like a valid artefact.
"""

from __future__ import annotations

import io
import shutil
from pathlib import Path

from . import artefact, backends, deploy, outdir
from .build import build_module
from .config import Config, load_config
from .errors import ConfigError, ModelError

DEFAULT_OUT = Path("generated")


def _config(config) -> Config:
    if isinstance(config, Config):
        return config
    return load_config(config)


#: Graph size (CasADi SX nodes of one stage Jacobian) above which the casadi backend refuses:
#: the straight-line C would take minutes to compile.
CASADI_BACKEND_MAX_OPS = 300_000


def probe_rows(cfg: Config) -> tuple[int, ...]:
    """The batch sizes the network sees: the solver's N nodes at once (the Python runtime and the
    C++ runner), one row (the runner's and the test vectors' plant) and the load-time probe."""
    from .residual import PROBE_BATCH

    return (1, PROBE_BATCH, cfg.ocp.N)


def _model_files(cfg: Config, model_path, backend: str = "taylor"):
    """Load and check the model, export the linearizer; returns ({name: bytes}, sha256, model)."""
    desc = backends.get(backend)
    if model_path is None:
        if desc.needs_model:
            raise ConfigError(f"backend: {backend!r} needs a model (--model)")
        return {}, None, None
    from . import residual  # torch is only needed with a model

    model_path = Path(model_path)
    if not model_path.is_file():
        raise ModelError(f"{model_path}: model file not found")
    raw = model_path.read_bytes()
    model = residual.load_model(model_path, cfg.residual.n_in, cfg.residual.n_out)
    what = f"model file {model_path}"
    rows = probe_rows(cfg)
    residual.probe_batches(model, what, cfg.residual.n_in, cfg.residual.n_out, rows)
    if desc.network_in_c:
        residual.check_translatable(model, f"{model_path} (backend {backend!r})")
    if not desc.torch_at_runtime:
        return {"model.pt": raw}, artefact.sha256_bytes(raw), model
    try:
        lin = residual.make_linearizer(model, cfg.residual.order, cfg.residual.n_in, cfg.residual.n_out)
    except ModelError as exc:
        raise ModelError(f"{what}: {exc}") from None
    buf = io.BytesIO()
    import torch

    torch.jit.save(lin, buf)
    lin_bytes = deploy.portable_torchscript(buf.getvalue())  # reproducible, no host paths
    # probe the file the artefact will hold, as the runtime loads it (and the saved bytes do not depend
    # on what running the module first may leave in it)
    residual.probe_linearizer(torch.jit.load(io.BytesIO(lin_bytes), map_location="cpu"), what, rows)
    return ({"model.pt": raw, f"{cfg.name}_linearizer.pt": lin_bytes}, artefact.sha256_bytes(raw), model)


def _render(cfg: Config, model, backend: str, tunable: bool = True) -> tuple[dict, dict]:
    """Every file of the artefact and its manifest, in memory: all checks of the config and the
    model run here, before anything is written."""
    from . import codegen  # the compiler (CasADi, jinja2): imported here, so `import nmpcgen` stays light
    from .ocp import layout_of

    desc = backends.get(backend)
    model_files, model_sha, net = _model_files(cfg, model, backend)
    layout = layout_of(cfg, model is not None and desc.slots)
    if (
        desc.stage_points
    ):  # c-exact: order-1 slots (value and Jacobian) at each stage point, whatever the config's order
        from .layout import SlotLayout

        layout = SlotLayout(layout.n_in, layout.n_out, 1)
    if desc.network_in_c and not desc.slots:  # the exact network in every RK4 stage
        _check_casadi_size(cfg, net, model)
    files = codegen.render(cfg, layout, backend, net, tunable=tunable)
    files.update(model_files)
    if cfg.model_file is not None:  # the user's model file travels with the artefact (self-contained)
        files[artefact.model_file_name(cfg)] = cfg.model_file.read_bytes()
    return files, artefact.make_manifest(cfg, layout, files, model_sha, backend=backend)


def _produce(config, model, out_dir, backend: str, compile: bool, tunable: bool = True) -> Path:
    cfg = _config(config)
    backends.get(backend)  # an unknown backend is a ConfigError before anything else
    out_dir = Path(out_dir) if out_dir is not None else DEFAULT_OUT / cfg.name
    outdir.check_output(out_dir)  # refuses foreign folders before any work
    files, manifest = _render(cfg, model, backend, tunable)
    with outdir.build_lock(out_dir) as created:
        owned = outdir.check_output(out_dir)  # again, now that no other build can change it
        staging = outdir.new_staging(out_dir)
        try:
            artefact.write_artefact(staging, files, manifest)
            if compile:
                build_module(staging, cfg.name)
                deploy.write_vectors(staging)
            outdir.commit(out_dir, staging, owned)
        except BaseException:
            outdir.discard(out_dir, created)
            raise
        outdir.discard(out_dir, False)
    return out_dir


def generate(config, model=None, out_dir=None, backend: str = "taylor", tunable: bool = True) -> Path:
    """Render the artefact of ``config`` (a path or a :class:`Config`) with the optional
    TorchScript ``model`` into ``out_dir`` (default ``generated/<name>``).  ``backend`` is one of
    :data:`nmpcgen.backends.BACKENDS`.  The folder must be new, empty or an nmpcgen artefact
    (:mod:`nmpcgen.outdir`); the artefact is staged and moved into place with its manifest last.
    ``tunable=False``: weights and bounds as compiled-in constants (no set_weights / set_bounds;
    the benchmark's baseline)."""
    return _produce(config, model, out_dir, backend, compile=False, tunable=tunable)


def _check_casadi_size(cfg: Config, net, model_path) -> None:
    """The casadi backend prints the exact network's RK4 Jacobian as straight-line C; refuse a
    network whose graph would take minutes to compile."""
    n_params = sum(p.numel() for p in net.parameters())
    est = 4 * 2 * (1 + 17) * n_params  # 4 RK4 stages, mult+add, value and 17 directions
    if est > CASADI_BACKEND_MAX_OPS:
        raise ModelError(
            f"{model_path}: network too large for backend 'casadi' ({n_params} parameters, about "
            f"{est} operations per stage Jacobian, limit {CASADI_BACKEND_MAX_OPS}); use backend "
            f"'c-exact' (the exact network's linearisation, in C), 'taylor' or 'c-taylor'"
        )


def build(
    config, model=None, out_dir=None, compile: bool = True, backend: str = "taylor", tunable: bool = True
) -> Path:
    """Generate, then compile the Python module and record the test vectors (``vectors.txt``, the
    Python runtime's commands over a short closed loop, see :mod:`nmpcgen.deploy`); returns the
    artefact folder.  All of it happens in a staging folder: a build that fails or is killed leaves
    no artefact that ``inspect``, ``load`` or ``pack`` would accept, and an earlier artefact in the
    folder stays as it was until the new one is complete."""
    return _produce(config, model, out_dir, backend, compile=compile, tunable=tunable)


def clean(out_dir) -> None:
    """Remove an output folder and everything in it (no error if it is absent)."""
    shutil.rmtree(out_dir, ignore_errors=True)
