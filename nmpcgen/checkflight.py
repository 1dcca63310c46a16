"""The build-time check flight's constants: shared by the vector recorder (:mod:`nmpcgen.deploy`)
and the C++ runner's template (:mod:`nmpcgen.codegen`), so both fly the same reference."""

from __future__ import annotations

#: The reference circle: radius (m), height (m), period (s); the start lies 0.2 m below it.
CIRCLE_RADIUS = 0.5
CIRCLE_HEIGHT = 1.0
CIRCLE_PERIOD = 8.0
START_DROP = 0.2


def template_context() -> dict:
    """The flight's constants for the runner template (exact reprs)."""
    return {
        "circle_radius": repr(CIRCLE_RADIUS),
        "circle_height": repr(CIRCLE_HEIGHT),
        "circle_period": repr(CIRCLE_PERIOD),
        "start_drop": repr(START_DROP),
    }
