"""The paper's "keep it straight" task (Section 6.1, Appendix B.1)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, Literal

import numpy as np

from adrctl._validation import FloatArray
from adrctl.errors import ModelError
from adrctl.models.linear import LinearConstraints
from adrctl.models.tasks import keep_straight
from adrctl.rl.envs.particle_world import (
    ActionBounds,
    ParticleWorldEnv,
    control_reward,
    goal_reward,
)


class KeepStraightEnv(ParticleWorldEnv):
    """Go to a random goal, but move straight along the y axis (v_y = 0) during the first moves.

    ## Description

    One particle agent of the multi-agent particle world ("simple" scenario physics, from
    `adrctl.models.particle`) travels from a random start to a random goal in 26 steps. At the
    start of each episode it must move in a straight line, "similar to walking out of a parking
    space": the constraint `v_y = 0` holds for the states x_1 … x_5 reached by the first five
    moves (`adrctl.models.tasks.keep_straight`, stages t = 1…5). The constraints are known from
    reset (`constraints`).

    ## Action Space

    `Box(0, 1, (5,), float32)` as MPE's continuous actions (`Box(-inf, inf)` with
    `action_bounds=None`). Float64 actions are accepted and used exactly (the safety wrapper
    sends float64; `action_space.contains` is dtype-strict and says False for them, `step` does
    not use it). Actions are applied as given, never clipped.

    | Num | Action | Effect (variant "openai"; "mpe2" has the opposite signs) |
    |-----|--------|--------|
    | 0   | no-op  | none |
    | 1   | a1     | force +5·a1 along x |
    | 2   | a2     | force −5·a2 along x |
    | 3   | a3     | force +5·a3 along y |
    | 4   | a4     | force −5·a4 along y |

    ## Observation Space

    `Box(-inf, inf, (4,), float32)`:

    | Num | Observation | Unit |
    |-----|-------------|------|
    | 0   | v_x                  | m/s |
    | 1   | v_y                  | m/s |
    | 2   | p_goal,x − p_x       | m |
    | 3   | p_goal,y − p_y       | m |

    ## Rewards

    Every term uses the new state x_{t+1} reached by the step and the executed action a_t:

    - r_goal = −‖p − p_goal‖² at every step;
    - r_keep = −1e4·v_y² on the steps that reach a constrained state (x_1 … x_5, i.e. the
      first five steps), 0 afterwards;
    - r_control = −0.01·‖a‖² at every step.

    `info["reward_terms"]` holds `{"goal", "keep", "control"}`; the reward is their sum.
    `info["constraint_violation"]` is |v_y| of the new state on those same five steps and 0
    elsewhere; `info["constrained"]` says whether the step completed a constraint.

    ## Starting State

    Agent and goal positions uniform in [−1, 1]² (`np_random`), zero velocity;
    `reset(options={"agent": ..., "goal": ...})` fixes either.

    ## Episode End

    Never terminates; truncates after 26 steps.

    ## Arguments

    - `variant`: "openai" (the paper's original integrator) or "mpe2".
    - `action_bounds`: `(low, high)` of the action Box (numbers or 5 of them; infinities
      allowed, e.g. `(0, inf)`), or None for unbounded actions.
    - `steps`: the constrained states (stage indices) of `v_y = 0`.
    - `keep_weight`, `control_weight`: weights of r_keep and r_control.
    - `render_mode`: only None.
    """

    def __init__(
        self,
        *,
        variant: Literal["openai", "mpe2"] = "openai",
        action_bounds: ActionBounds = (0.0, 1.0),
        steps: Iterable[int] = range(1, 6),
        keep_weight: float = 1e4,
        control_weight: float = 0.01,
        render_mode: str | None = None,
    ) -> None:
        super().__init__(variant=variant, action_bounds=action_bounds, render_mode=render_mode)
        try:
            given = list(steps)
        except TypeError:
            raise ModelError(
                f"steps: expected the constrained states, e.g. range(1, 6), got {steps!r}"
            ) from None
        if not all(isinstance(s, (int, np.integer)) and not isinstance(s, bool) for s in given):
            raise ModelError(f"steps: expected integer states 1..{self.horizon}, got {given!r}")
        self.steps = tuple(sorted({int(s) for s in given}))
        if not self.steps or not all(1 <= s <= self.horizon for s in self.steps):
            raise ModelError(
                f"steps: expected states 1..{self.horizon} (reached by a move), got {self.steps}"
            )
        self.keep_weight = float(keep_weight)
        self.control_weight = float(control_weight)
        # The constraints do not depend on the episode: linearise the schedule once.
        self._task = keep_straight(self.model, self.horizon, self.steps).linearize()

    def _task_constraints(self) -> LinearConstraints:
        return self._task

    def _reward_terms(self, x_next: FloatArray, a: FloatArray, t_next: int) -> dict[str, Any]:
        vy = float(x_next[3])
        return {
            "goal": goal_reward(x_next, self.goal),
            "keep": -self.keep_weight * vy * vy if t_next in self.steps else 0.0,
            "control": control_reward(a, self.control_weight),
        }


__all__ = ["KeepStraightEnv"]
