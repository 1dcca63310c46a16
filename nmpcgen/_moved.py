"""Old import paths of the modules that moved into :mod:`nmpcgen.lab` and :mod:`nmpcgen.bench`.

``import nmpcgen.sim`` still works and gives the very module object of ``nmpcgen.lab.sim`` (one
module, two names), with a :class:`DeprecationWarning` naming the new path.  Only for code written
against the flat layout; new code imports the new paths.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

#: old module name -> new module name
MOVED = {
    **{
        f"nmpcgen.{m}": f"nmpcgen.lab.{m}"
        for m in ("sim", "plant", "trajectories", "experiment", "learn", "evaluate", "demo")
    },
    "nmpcgen.scaling": "nmpcgen.bench.scaling",
    "nmpcgen.robust": "nmpcgen.bench.robust",
}


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, name, path=None, target=None):
        if name in MOVED:
            return importlib.util.spec_from_loader(name, self)
        return None

    def create_module(self, spec):
        warnings.warn(
            f"{spec.name} moved to {MOVED[spec.name]}; import it from there", DeprecationWarning, stacklevel=2
        )
        module = importlib.import_module(MOVED[spec.name])
        spec.loader_state = module.__spec__  # the import machinery sets __spec__ to this alias spec
        return module

    def exec_module(self, module):  # the real module is executed; give it back its own spec
        module.__spec__ = module.__spec__.loader_state


def install() -> None:
    if not any(isinstance(f, _Alias) for f in sys.meta_path):
        sys.meta_path.append(_Alias())
