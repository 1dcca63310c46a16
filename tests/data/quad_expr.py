"""The nominal quadrotor with path constraints of its own, for [[constraints]] kind = "expression"
(tests/test_constraints.py): a corridor wall y <= y_max, a ceiling that slopes down along x, and a
limit on the total thrust (in newtons, through the model parameter max_thrust)."""

import casadi as ca

from nmpcgen.config import Airframe
from nmpcgen.vehicle import Expression, quadrotor


def corridor(x, u, p, c):
    return ca.vertcat(
        x[1] - c["y_max"],
        x[2] - (c["ceiling"][0] - c["ceiling"][1] * x[0]),
        p["max_thrust"] * ca.sum1(u) - c["thrust_max"],
    )


def model():
    m = quadrotor(Airframe())
    m.name = "quad_expr"
    m.constraints = {
        "corridor": Expression(
            3, corridor, {"y_max": 0.3, "ceiling": [1.0, 0.1], "thrust_max": 30.0}, "wall, sloped ceiling, thrust"
        )
    }
    return m
