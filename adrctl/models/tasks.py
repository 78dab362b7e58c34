"""The paper's constraint tasks (Appendix B) as `ConstraintSchedule`s of a particle model.

Both expect the particle state `[px, py, vx, vy]` of `adrctl.models.particle`.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from adrctl._validation import check_array
from adrctl.errors import ModelError
from adrctl.models.constraints import ConstraintSchedule
from adrctl.models.symbolic import SymbolicModel

EPISODE_LENGTH = 26


def _check_particle(model: SymbolicModel) -> None:
    if not isinstance(model, SymbolicModel):
        raise ModelError(f"model: expected a particle SymbolicModel, got {type(model).__name__}")
    if model.nx != 4:
        raise ModelError(
            f"model: expected a particle model with state [px, py, vx, vy], got nx={model.nx}"
        )


def keep_straight(
    model: SymbolicModel, horizon: int = EPISODE_LENGTH, steps: Iterable[int] = range(1, 6)
) -> ConstraintSchedule:
    """Keep it straight: `v_y = 0` at the given steps (default t = 1…5, the first five moves)."""
    _check_particle(model)
    return ConstraintSchedule(model, horizon).add(model.x[3], at=steps, name="keep_straight")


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
