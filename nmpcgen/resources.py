"""Package data: the shipped configs and the example residual model.

They live in the repository's ``configs/`` and ``examples/`` folders and are installed as the
packages ``nmpcgen.configs`` and ``nmpcgen.examples`` (see ``pyproject.toml``), so an installed copy
reads them through :mod:`importlib.resources`, never from a path built from the source tree.
``nmpcgen init DIR`` copies a starter config and the example model into a folder a user owns.
"""

from __future__ import annotations

import shutil
from importlib import resources
from pathlib import Path

from .errors import ConfigError, ModelError

__all__ = ["DEFAULT_CONFIG", "EXAMPLE_MODEL", "config_names", "config_file", "example_model", "init_project"]

DEFAULT_CONFIG = "quad_paper.toml"  #: the config every command uses when none is given
EXAMPLE_MODEL = "residual_n3_32.pt"  #: the example residual (N-3-32 MLP) for :data:`DEFAULT_CONFIG`


_SOURCE_FOLDERS = {"nmpcgen.configs": "configs", "nmpcgen.examples": "examples"}


def _data_dir(package: str) -> Path:
    """The folder of the data package ``package`` (installed wheels and editable installs are plain
    folders).  Run from a source checkout without an install (``nmpcgen`` imported from the current
    folder, which hides an editable install's mapping), the package data is the checkout's own
    ``configs/`` or ``examples/`` folder."""
    try:
        return Path(str(resources.files(package)))
    except ModuleNotFoundError:
        return Path(__file__).resolve().parents[1] / _SOURCE_FOLDERS[package]


def _data_file(package: str, name: str) -> Path:
    return _data_dir(package) / name


def config_names() -> list[str]:
    """File names of the configs shipped with nmpcgen (``quad_paper.toml``, ...), sorted."""
    folder = _data_dir("nmpcgen.configs")
    return sorted(p.name for p in folder.glob("*.toml")) if folder.is_dir() else []


def config_file(name: str = DEFAULT_CONFIG) -> Path:
    """Path of a shipped config (``"quad_paper.toml"`` or ``"quad_paper"``).

    Raises :class:`ConfigError` naming the shipped configs if there is no such file."""
    fname = name if name.endswith(".toml") else f"{name}.toml"
    path = _data_file("nmpcgen.configs", fname)
    if not path.is_file():
        raise ConfigError(
            f"config {name!r}: not shipped with nmpcgen; expected one of "
            f"{', '.join(config_names()) or '(none installed)'}"
        )
    return path


def example_model() -> Path:
    """Path of the example residual model (TorchScript, for :data:`DEFAULT_CONFIG`).

    Raises :class:`ModelError` if the installed package lacks it (a broken or partial install)."""
    path = _data_file("nmpcgen.examples", EXAMPLE_MODEL)
    if not path.is_file():
        raise ModelError(
            f"{path}: the example residual model is missing from this nmpcgen install "
            f"(expected package data nmpcgen.examples/{EXAMPLE_MODEL}); reinstall nmpcgen or "
            f"give --model"
        )
    return path


def init_project(folder, config: str = DEFAULT_CONFIG, with_model: bool = True) -> list[Path]:
    """Copy a starter config (and the example model) into ``folder`` for a user to edit.

    Creates ``folder`` if needed; never overwrites a file there (:class:`ConfigError` naming it).
    Returns the files written."""
    folder = Path(folder)
    sources = [config_file(config)]
    if with_model:
        sources.append(example_model())
    targets = [folder / s.name for s in sources]
    existing = [str(t) for t in targets if t.exists()]
    if existing:
        raise ConfigError(
            f"init: {', '.join(existing)} already exist; nmpcgen init does not overwrite "
            f"files, choose another folder or remove them"
        )
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"init: {folder} exists and is not a folder")
    folder.mkdir(parents=True, exist_ok=True)
    for s, t in zip(sources, targets):
        shutil.copyfile(s, t)
    return targets
