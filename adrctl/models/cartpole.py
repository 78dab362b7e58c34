"""A nonlinear cart-pole (continuous ODE, `rk4`), to exercise linearisation along trajectories."""

from __future__ import annotations

from typing import Literal

import casadi as cs

from adrctl._validation import check_number
from adrctl.errors import ModelError
from adrctl.models.symbolic import SymbolicModel

POSITIVE = "a finite positive value"


def cartpole_ode(
    x: cs.SX,
    u: cs.SX,
    cart_mass: float = 1.0,
    pole_mass: float = 0.1,
    pole_length: float = 0.5,
    gravity: float = 9.81,
) -> cs.SX:
    """Cart-pole ODE right-hand side (Barto et al. 1983 equations, as in gymnasium's CartPole).

    State `[x, theta, xdot, thetadot]` (theta = 0 upright), action: horizontal force [N] (1).
    `pole_length` is the half-length [m].
    """
    theta, xdot, thetadot = x[1], x[2], x[3]
    total = cart_mass + pole_mass
    temp = (u[0] + pole_mass * pole_length * thetadot**2 * cs.sin(theta)) / total
    thetaacc = (gravity * cs.sin(theta) - cs.cos(theta) * temp) / (
        pole_length * (4.0 / 3.0 - pole_mass * cs.cos(theta) ** 2 / total)
    )
    xacc = temp - pole_mass * pole_length * thetaacc * cs.cos(theta) / total
    return cs.vertcat(xdot, thetadot, xacc, thetaacc)


def cartpole(
    dt: float = 0.02,
    method: Literal["euler", "rk4"] = "rk4",
    cart_mass: float = 1.0,
    pole_mass: float = 0.1,
    pole_length: float = 0.5,
    gravity: float = 9.81,
) -> SymbolicModel:
    """Nonlinear cart-pole discretised with `method` over `dt` [s]; see `cartpole_ode`."""
    cart_mass = check_number(
        "cart_mass", cart_mass, low=0.0, low_open=True, error=ModelError, expected=POSITIVE
    )
    pole_mass = check_number(
        "pole_mass", pole_mass, low=0.0, low_open=True, error=ModelError, expected=POSITIVE
    )
    pole_length = check_number(
        "pole_length", pole_length, low=0.0, low_open=True, error=ModelError, expected=POSITIVE
    )
    gravity = check_number("gravity", gravity, error=ModelError, expected="a finite value")
    dt = check_number("dt", dt, low=0.0, low_open=True, error=ModelError, expected=POSITIVE)
    x = cs.SX.sym("x", 4)
    u = cs.SX.sym("u", 1)
    xdot = cartpole_ode(x, u, cart_mass, pole_mass, pole_length, gravity)
    return SymbolicModel.continuous(x, u, xdot, dt=dt, method=method, name="cartpole")
