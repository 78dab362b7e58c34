"""Constraint tasks as `ConstraintSchedule`s.

The paper's tasks (Appendix B), `keep_straight` and `intermediate_station`, expect the particle
state `[px, py, vx, vy]` of `adrctl.models.particle`; `quadrotor_altitude` the planar quadrotor of
`adrctl.models.quadrotor` and `cartpole_upright` the cart-pole of `adrctl.models.cartpole`.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from adrctl._validation import check_array, check_number
from adrctl.errors import ModelError
from adrctl.models.constraints import ConstraintSchedule
from adrctl.models.symbolic import SymbolicModel

EPISODE_LENGTH = 26


def _check_model(model: Any, what: str) -> None:
    if not isinstance(model, SymbolicModel):
        raise ModelError(f"model: expected a {what} SymbolicModel, got {type(model).__name__}")


def _add(
    schedule: ConstraintSchedule, expr: Any, at: Any, name: str, argument: str
) -> ConstraintSchedule:
    """`schedule.add(expr, at=at, name=name)`; an error about `at` names the task's `argument`."""
    try:
        return schedule.add(expr, at=at, name=name)
    except ModelError as exc:
        text = str(exc)
        if argument == "at" or not text.startswith("at: "):
            raise
        raise ModelError(f"{argument}: {text[4:]}") from None


def _check_particle(model: SymbolicModel) -> None:
    _check_model(model, "particle")
    if model.nx != 4:
        raise ModelError(
            f"model: expected a particle model with state [px, py, vx, vy], got nx={model.nx}"
        )


def keep_straight(
    model: SymbolicModel, horizon: int = EPISODE_LENGTH, steps: Iterable[int] = range(1, 6)
) -> ConstraintSchedule:
    """Keep it straight: `v_y = 0` at the given steps (default t = 1…5, the first five moves)."""
    _check_particle(model)
    return _add(ConstraintSchedule(model, horizon), model.x[3], steps, "keep_straight", "steps")


def intermediate_station(
    model: SymbolicModel,
    goal: Any,
    offset: Any = (0.3, 0.3),
    at: int = 12,
    horizon: int = EPISODE_LENGTH,
) -> ConstraintSchedule:
    """Passing the intermediate station: `p − p_goal = offset` at step `at` only."""
    _check_particle(model)
    goal = check_array("goal", goal, (2,))
    offset = check_array("offset", offset, (2,))
    target = np.asarray(goal + offset)
    return ConstraintSchedule(model, horizon).add(
        model.x[0:2] - target, at=at, name="intermediate_station"
    )


QUADROTOR_HORIZON = 20
CARTPOLE_HORIZON = 50


def quadrotor_altitude(
    model: SymbolicModel,
    altitude: float = 1.0,
    level: Iterable[int] = range(5, 11),
    horizon: int = QUADROTOR_HORIZON,
) -> ConstraintSchedule:
    """Planar quadrotor task: `pz = altitude` at the terminal step, `theta = 0` at steps `level`.

    Defaults: reach 1 m at t = 20 (1 s with dt = 0.05 s) and fly level at t = 5…10.
    """
    _check_model(model, "planar quadrotor")
    if model.nx != 6 or model.nu != 2:
        raise ModelError(
            "model: expected a planar quadrotor with state [px, pz, theta, vx, vz, omega] and "
            f"two thrusts, got nx={model.nx}, nu={model.nu}"
        )
    altitude = check_number("altitude", altitude, error=ModelError, expected="a real number [m]")
    schedule = _add(ConstraintSchedule(model, horizon), model.x[2], level, "level", "level")
    return schedule.add(model.x[1] - altitude, at="terminal", name="altitude")


def cartpole_upright(model: SymbolicModel, horizon: int = CARTPOLE_HORIZON) -> ConstraintSchedule:
    """Cart-pole task: the cart at 0 with the pole upright (`x = 0`, `theta = 0`) at step T.

    Meant for starts near upright; the default T = 50 is 1 s with dt = 0.02 s.
    """
    _check_model(model, "cart-pole")
    if model.nx != 4 or model.nu != 1:
        raise ModelError(
            "model: expected a cart-pole with state [x, theta, xdot, thetadot] and one force, "
            f"got nx={model.nx}, nu={model.nu}"
        )
    return ConstraintSchedule(model, horizon).add(model.x[0:2], at="terminal", name="upright")
