"""A planar quadrotor (continuous ODE, `rk4`): the nonlinear model of the nonlinear safety layer.

State `[px, pz, theta, vx, vz, omega]` (position [m], pitch [rad], velocities [m/s], pitch rate
[rad/s]); action: the two rotor thrusts `[f1, f2]` [N]. With mass `m`, arm `l` (rotor to centre)
and pitch inertia `J`:

    px'' = -(f1 + f2) sin(theta) / m,   pz'' = (f1 + f2) cos(theta) / m - g,
    theta'' = l (f1 - f2) / J.

Defaults: m = 0.5 kg, l = 0.2 m, J = 0.01 kg m^2 (about a 0.4 m rod of 0.5 kg plus rotors),
g = 9.81 m/s^2, dt = 0.05 s; hover needs `m g / 2 = 2.4525 N` per rotor (`hover_thrust`).
"""

from __future__ import annotations

from typing import Literal

import casadi as cs

from adrctl.errors import ModelError
from adrctl.models.symbolic import SymbolicModel

MASS = 0.5
ARM = 0.2
INERTIA = 0.01
GRAVITY = 9.81
DT = 0.05


def hover_thrust(mass: float = MASS, gravity: float = GRAVITY) -> float:
    """Thrust per rotor [N] that holds the quadrotor level at rest: `m g / 2`."""
    return mass * gravity / 2.0


def planar_quadrotor_ode(
    x: cs.SX,
    u: cs.SX,
    mass: float = MASS,
    arm: float = ARM,
    inertia: float = INERTIA,
    gravity: float = GRAVITY,
) -> cs.SX:
    """Planar quadrotor ODE right-hand side; see the module docstring for the equations."""
    theta, vx, vz, omega = x[2], x[3], x[4], x[5]
    thrust = u[0] + u[1]
    return cs.vertcat(
        vx,
        vz,
        omega,
        -thrust * cs.sin(theta) / mass,
        thrust * cs.cos(theta) / mass - gravity,
        arm * (u[0] - u[1]) / inertia,
    )


def planar_quadrotor(
    dt: float = DT,
    method: Literal["euler", "rk4"] = "rk4",
    mass: float = MASS,
    arm: float = ARM,
    inertia: float = INERTIA,
    gravity: float = GRAVITY,
) -> SymbolicModel:
    """Nonlinear planar quadrotor discretised with `method` over `dt` [s] (thrusts held)."""
    for name, value in (("mass", mass), ("arm", arm), ("inertia", inertia)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
            raise ModelError(f"{name}: expected a positive value, got {value!r}")
    x = cs.SX.sym("x", 6)
    u = cs.SX.sym("u", 2)
    xdot = planar_quadrotor_ode(x, u, float(mass), float(arm), float(inertia), float(gravity))
    return SymbolicModel.continuous(x, u, xdot, dt=dt, method=method, name="planar_quadrotor")


__all__ = ["hover_thrust", "planar_quadrotor", "planar_quadrotor_ode"]
