"""``nmpcgen build``: config + TorchScript residual in, artefact folder (and compiled module) out.

Generation and compilation are separate steps (:func:`generate`, then
:func:`nmpcgen.build.build_module`); :func:`build` chains them.  Everything that can fail on bad
input (config, model) fails before anything is written; the manifest is written last and removed
again if compiling fails, so no folder is left looking like a valid artefact.
"""
from __future__ import annotations

import io
import shutil
from pathlib import Path

from . import codegen, deploy
from .build import build_module
from .config import Config, load_config
from .errors import BuildError, ConfigError, ModelError
from .ocp import layout_of

DEFAULT_OUT = Path("generated")


def _config(config) -> Config:
    if isinstance(config, Config):
        return config
    return load_config(config)


def _check_out_dir(out_dir: Path) -> Path:
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"output folder {out_dir}: exists and is not a folder")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not (out_dir / "manifest.json").is_file() \
            and not any(out_dir.glob("*_nmpc.h")):
        raise ConfigError(f"output folder {out_dir}: not empty and not an nmpcgen artefact; "
                          f"refusing to write into it")
    return out_dir


#: Graph size (CasADi SX nodes of one stage Jacobian) above which the casadi backend refuses:
#: the straight-line C would take minutes to compile.
CASADI_BACKEND_MAX_OPS = 300_000


def _model_files(cfg: Config, model_path, backend: str = "taylor"):
    """Load and check the model, export the linearizer; returns ({name: bytes}, sha256, model)."""
    if model_path is None:
        if backend != "taylor":
            raise ConfigError(f"backend: {backend!r} needs a model (--model)")
        return {}, None, None
    from . import residual  # torch is only needed with a model
    model_path = Path(model_path)
    if not model_path.is_file():
        raise ModelError(f"{model_path}: model file not found")
    raw = model_path.read_bytes()
    model = residual.load_model(model_path, cfg.residual.n_in, cfg.residual.n_out)
    if backend in ("c-taylor", "casadi"):
        residual.check_translatable(model, f"{model_path} (backend {backend!r})")
        return {"model.pt": raw}, codegen.sha256_bytes(raw), model
    lin = residual.make_linearizer(model, cfg.residual.order, cfg.residual.n_in, cfg.residual.n_out)
    buf = io.BytesIO()
    import torch
    torch.jit.save(lin, buf)
    lin_bytes = deploy.portable_torchscript(buf.getvalue())  # reproducible, no host paths
    return ({"model.pt": raw, f"{cfg.name}_linearizer.pt": lin_bytes}, codegen.sha256_bytes(raw), model)


def generate(config, model=None, out_dir=None, backend: str = "taylor", tunable: bool = True) -> Path:
    """Render the artefact of ``config`` (a path or a :class:`Config`) with the optional
    TorchScript ``model`` into ``out_dir`` (default ``generated/<name>``).  ``backend`` is one of
    :data:`nmpcgen.codegen.BACKENDS`.  ``tunable=False``: weights and bounds as compiled-in constants
    (no set_weights / set_bounds; the benchmark's baseline)."""
    cfg = _config(config)
    if backend not in codegen.BACKENDS:
        raise ConfigError(f"backend: unknown backend {backend!r}; expected one of {sorted(codegen.BACKENDS)}")
    out_dir = _check_out_dir(Path(out_dir) if out_dir is not None else DEFAULT_OUT / cfg.name)
    model_files, model_sha, net = _model_files(cfg, model, backend)
    layout = layout_of(cfg, model is not None and backend != "casadi")
    if backend == "casadi":
        _check_casadi_size(cfg, net, model)
    files = codegen.render(cfg, layout, backend, net, tunable=tunable)
    files.update(model_files)
    if cfg.model_file is not None:  # the user's model file travels with the artefact (self-contained)
        files[codegen.model_file_name(cfg)] = cfg.model_file.read_bytes()
    manifest = codegen.make_manifest(cfg, layout, files, model_sha, backend=backend)
    if (out_dir / "manifest.json").is_file():
        (out_dir / "manifest.json").unlink()
    # drop files of an earlier generation that this one does not produce (e.g. a removed model)
    if out_dir.is_dir():
        for stale in ("model.pt", deploy.VECTORS, f"{cfg.name}_mlp.c", f"{cfg.name}_mlp.h"):  # vectors: build()
            if stale not in files and (out_dir / stale).is_file():
                (out_dir / stale).unlink()
        for lin in out_dir.glob("*_linearizer.pt"):
            if lin.name not in files:
                lin.unlink()
    codegen.write_artefact(out_dir, files, manifest)
    return out_dir


def _check_casadi_size(cfg: Config, net, model_path) -> None:
    """The casadi backend prints the exact network's RK4 Jacobian as straight-line C; refuse a
    network whose graph would take minutes to compile."""
    n_params = sum(p.numel() for p in net.parameters())
    est = 4 * 2 * (1 + 17) * n_params  # 4 RK4 stages, mult+add, value and 17 directions
    if est > CASADI_BACKEND_MAX_OPS:
        raise ModelError(f"{model_path}: network too large for backend 'casadi' ({n_params} parameters, about "
                         f"{est} operations per stage Jacobian, limit {CASADI_BACKEND_MAX_OPS}); use backend "
                         f"'taylor' or 'c-taylor'")


def build(config, model=None, out_dir=None, compile: bool = True, backend: str = "taylor",
          tunable: bool = True) -> Path:
    """Generate, then compile the Python module and record the test vectors (``vectors.txt``, the
    Python runtime's commands over a short closed loop, see :mod:`nmpcgen.deploy`); returns the
    artefact folder."""
    cfg = _config(config)
    out = generate(cfg, model, out_dir, backend, tunable=tunable)
    if compile:
        try:
            build_module(out, cfg.name)
            deploy.write_vectors(out)
        except BuildError:
            (out / "manifest.json").unlink(missing_ok=True)
            raise
    return out


def clean(out_dir) -> None:
    shutil.rmtree(out_dir, ignore_errors=True)
