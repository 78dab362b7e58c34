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

from adrctl._validation import check_number
from adrctl.errors import ModelError
from adrctl.models.symbolic import SymbolicModel

MASS = 0.5
ARM = 0.2
INERTIA = 0.01
GRAVITY = 9.81
DT = 0.05

POSITIVE = "a finite positive value"
GRAVITY_RANGE = "a finite value >= 0 [m/s^2]"


def _mass(mass: float) -> float:
    return check_number("mass", mass, low=0.0, low_open=True, error=ModelError, expected=POSITIVE)


def _gravity(gravity: float) -> float:
    return check_number("gravity", gravity, low=0.0, error=ModelError, expected=GRAVITY_RANGE)


def hover_thrust(mass: float = MASS, gravity: float = GRAVITY) -> float:
    """Thrust per rotor [N] that holds the quadrotor level at rest: `m g / 2`.

    Raises:
        ModelError: `mass` not a finite positive number, or `gravity` not finite and >= 0.
    """
    return _mass(mass) * _gravity(gravity) / 2.0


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
    """Nonlinear planar quadrotor discretised with `method` over `dt` [s] (thrusts held).

    Raises:
        ModelError: `mass`, `arm` or `inertia` not a finite positive number, `gravity` not
            finite and >= 0, or a bad `dt` or `method`.
    """
    mass, gravity = _mass(mass), _gravity(gravity)
    arm = check_number("arm", arm, low=0.0, low_open=True, error=ModelError, expected=POSITIVE)
    inertia = check_number(
        "inertia", inertia, low=0.0, low_open=True, error=ModelError, expected=POSITIVE
    )
    x = cs.SX.sym("x", 6)
    u = cs.SX.sym("u", 2)
    xdot = planar_quadrotor_ode(x, u, mass, arm, inertia, gravity)
    return SymbolicModel.continuous(x, u, xdot, dt=dt, method=method, name="planar_quadrotor")


__all__ = ["hover_thrust", "planar_quadrotor", "planar_quadrotor_ode"]
