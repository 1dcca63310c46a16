"""A small car with tyre slip (dynamic bicycle model, linear tyres), described through the public
model interface nmpcgen.vehicle.Model; configs name this file as ``model = "file:car.py"``.

State x = [X, Y, psi, vx, vy, r]: position (m) and heading (rad) in the world, the body-frame
velocity (m/s: vx forward, vy left) and the yaw rate (rad/s).  Input u = [delta, a]: the front
steering angle (rad) and the longitudinal acceleration command (m/s^2).

Tyres: lateral force F = C alpha with the slip angles alpha_f = delta - (vy + lf r) / v_e,
alpha_r = -(vy - lr r) / v_e, where v_e = sqrt(vx^2 + v0^2) keeps the slip finite and smooth at a
standstill (v0 = 0.5 m/s).
"""

import casadi as ca

from nmpcgen.vehicle import Feature, Model, Output

V0 = 0.5  # m/s, regularisation of the slip angles at low speed


def dynamics(x, u, p):
    psi, vx, vy, r = x[2], x[3], x[4], x[5]
    delta, a = u[0], u[1]
    m, Iz, lf, lr = p["mass"], p["yaw_inertia"], p["lf"], p["lr"]
    ve = ca.sqrt(vx * vx + V0 * V0)
    ff = p["cf"] * (delta - (vy + lf * r) / ve)  # front lateral tyre force (N)
    fr = p["cr"] * (-(vy - lr * r) / ve)  # rear lateral tyre force (N)
    return ca.vertcat(
        vx * ca.cos(psi) - vy * ca.sin(psi),
        vx * ca.sin(psi) + vy * ca.cos(psi),
        r,
        a - ff * ca.sin(delta) / m + vy * r,
        (fr + ff * ca.cos(delta)) / m - vx * r,
        (lf * ff * ca.cos(delta) - lr * fr) / Iz,
    )


def model() -> Model:
    return Model(
        name="car",
        doc="x = [X, Y, psi, vx, vy, r] (world pose, body velocity, yaw rate), u = [steering angle, acceleration]",
        states=(("pose", 3), ("v", 3)),
        inputs=(("delta", 1), ("a", 1)),
        dynamics=dynamics,
        parameters={"mass": 3.0, "yaw_inertia": 0.06, "lf": 0.14, "lr": 0.16, "cf": 60.0, "cr": 70.0},
        positive=("mass", "yaw_inertia", "lf", "lr", "cf", "cr"),
        features={
            "v_body": Feature(3, lambda x, u, p: x[3:6], "body velocity and yaw rate [vx, vy, r]"),
            "u": Feature(2, lambda x, u, p: u, "steering angle and acceleration"),
        },
        outputs={"a_body": Output(3, "v", "world", "residual of [vx', vy', r'] (the state's own frame)")},
        x_rest=(0.0,) * 6,
        u_rest=(0.0, 0.0),
        Q=(5.0, 5.0, 1.0, 1.0, 0.1, 0.1),
        R=(1.0, 0.1),
        u_min=(-0.4, -4.0),
        u_max=(0.4, 4.0),
        residual=(("v_body", "u"), ("a_body",)),
        position="pose",
        velocity="v",
        rest_input="standstill, wheels straight",
    )
