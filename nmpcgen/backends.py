"""How the residual network reaches the C solver: one description per backend.

The command line's choices, the pipeline, the code generator, the manifest's source list, the
build and the runtime all read :data:`BACKENDS` (see ``docs/design.md``, "Backends").
"""

from __future__ import annotations

from dataclasses import dataclass

from .errors import ConfigError


@dataclass(frozen=True)
class Backend:
    name: str
    doc: str  #: one line for ``--help`` and the docs
    needs_model: bool  #: refuses to build without ``--model``
    slots: bool  #: the solver has network slots (Taylor terms per node)
    torch_at_runtime: bool  #: the runtime fills the slots with torch (the exported linearizer)
    network_in_c: bool  #: the network itself is translated into C (it must be a plain chain)
    extra_sources: tuple[str, ...] = ()  #: C sources beyond nmpc/qp/casadi, ``{name}`` = the solver's name
    #: the network is evaluated at every RK4 stage point (value and Jacobian, order-1 slots per stage): the
    #: linearisation is the exact network's, the config's Taylor order is not used
    stage_points: bool = False

    @property
    def slots_in_c(self) -> bool:
        """The generated C computes the slots itself (inside ``prepare``)."""
        return self.slots and self.network_in_c


BACKENDS: dict[str, Backend] = {
    b.name: b
    for b in (
        Backend(
            "taylor",
            "Taylor slots filled by torch (the linearizer) before prepare; any TorchScript model",
            needs_model=False,
            slots=True,
            torch_at_runtime=True,
            network_in_c=False,
        ),
        Backend(
            "c-taylor",
            "Taylor slots of an MLP computed in the generated C inside prepare; no torch at run time",
            needs_model=True,
            slots=True,
            torch_at_runtime=False,
            network_in_c=True,
            extra_sources=("{name}_mlp.c",),
        ),
        Backend(
            "c-exact",
            "the exact MLP (value and Jacobian) at every RK4 stage point, batched over the nodes in the generated C; "
            "no Taylor order, no torch at run time",
            needs_model=True,
            slots=True,
            torch_at_runtime=False,
            network_in_c=True,
            extra_sources=("{name}_mlp.c",),
            stage_points=True,
        ),
        Backend(
            "casadi",
            "the exact MLP inside every RK4 stage (the 'naive' approach); no slots, no torch at run time",
            needs_model=True,
            slots=False,
            torch_at_runtime=False,
            network_in_c=True,
        ),
    )
}
#: The default backend (a nominal solver, without a model, is built with it).
DEFAULT = "taylor"


def get(name: str) -> Backend:
    """The description of backend ``name``; :class:`ConfigError` naming the choices otherwise."""
    try:
        return BACKENDS[name]
    except (KeyError, TypeError):
        raise ConfigError(f"backend: unknown backend {name!r}; expected one of {sorted(BACKENDS)}") from None


def backend_of(name: str | None) -> Backend:
    """Like :func:`get`, with ``None`` (a nominal artefact's manifest) meaning the default."""
    return get(DEFAULT if name is None else name)
