"""The paper's "passing the intermediate station" task (Section 6.2, Appendix B.2)."""

from __future__ import annotations

from typing import Any, Literal

import numpy as np

from adrctl._validation import FloatArray, check_array
from adrctl.errors import ModelError
from adrctl.models.linear import LinearConstraints
from adrctl.models.tasks import intermediate_station
from adrctl.models.timeline import constraints_tail
from adrctl.rl.envs.particle_world import (
    ActionBounds,
    ParticleWorldEnv,
    control_reward,
    goal_reward,
)


class IntermediateStationEnv(ParticleWorldEnv):
    """Go to a random goal, passing an intermediate station at (0.3, 0.3) from it at t = 12.

    ## Description

    One particle agent of the multi-agent particle world ("simple" scenario physics, from
    `adrctl.models.particle`) travels from a random start to a random goal in 26 steps. At the
    intermediate moment it must be at the station: the constraint `p − p_goal = (0.3, 0.3)`
    holds for the state x_12 only (`adrctl.models.tasks.intermediate_station`, stage 12).
    With bounded actions the station can be out of reach in 12 steps; then a safety layer can
    only come as close as possible (the paper's "sudden constraint that exceeds its physical
    limit").

    By default the constraint is known from reset (`constraints`). With `announce_at=k` it is
    posted as a sudden constraint after step k (`constraints` is empty until then and
    `constraints_version` changes when it arrives), as in the paper's description.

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
    - r_pass = −1e4·‖(0.3, 0.3) − (p − p_goal)‖² on the step that reaches x_12 only, else 0
      (`station_reward(x)` evaluates it on any state; the env declares it as its
      `shaping_potential`, shaped until `at`, replacing the term "pass");
    - r_control = −0.01·‖a‖² at every step.

    `info["reward_terms"]` holds `{"goal", "pass", "control"}`; the reward is their sum.
    `info["constraint_violation"]` is ‖(p − p_goal) − (0.3, 0.3)‖ of x_12 on that step and 0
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
    - `offset`: the station's position relative to the goal [m].
    - `at`: the constrained state (stage index) of the station.
    - `announce_at`: the step after which the constraint is posted (0: known from reset); at
      most `at − 1`.
    - `pass_weight`, `control_weight`: weights of r_pass and r_control.
    - `render_mode`: only None.
    """

    def __init__(
        self,
        *,
        variant: Literal["openai", "mpe2"] = "openai",
        action_bounds: ActionBounds = (0.0, 1.0),
        offset: Any = (0.3, 0.3),
        at: int = 12,
        announce_at: int = 0,
        pass_weight: float = 1e4,
        control_weight: float = 0.01,
        render_mode: str | None = None,
    ) -> None:
        super().__init__(variant=variant, action_bounds=action_bounds, render_mode=render_mode)
        self.offset = check_array("offset", offset, (2,), copy=True)
        if isinstance(at, bool) or not isinstance(at, int | np.integer):
            raise ModelError(f"at: expected an integer step, got {at!r}")
        if not 1 <= int(at) <= self.horizon:
            raise ModelError(f"at: expected a state 1..{self.horizon}, got {at!r}")
        self.at = int(at)
        if isinstance(announce_at, bool) or not isinstance(announce_at, int | np.integer):
            raise ModelError(f"announce_at: expected an integer step, got {announce_at!r}")
        if not 0 <= int(announce_at) <= self.at - 1:
            raise ModelError(
                f"announce_at: expected a step in 0..{self.at - 1} (before the station), "
                f"got {announce_at!r}"
            )
        self.announce_at = int(announce_at)
        self.pass_weight = float(pass_weight)
        self.control_weight = float(control_weight)
        self._task: LinearConstraints | None = None
        # The station constraint p - (goal + offset) = 0 is affine in the goal, which enters g1
        # only: linearise the schedule once at goal = 0 and shift g1 at each reset (a CasADi
        # rebuild per reset would cost about 0.5 ms).
        self._task0 = intermediate_station(
            self.model, np.zeros(2), offset=self.offset, at=self.at, horizon=self.horizon
        ).linearize()

    shaping_term = "pass"
    """The reward term `RewardShapingWrapper` replaces (its declared-shaping contract)."""

    @property
    def shaping_until(self) -> int:
        """The last shaped step: the station step `at` (shaping contract)."""
        return self.at

    def shaping_potential(self, x: Any) -> float:
        """φ(x) = `station_reward(x)`, for `RewardShapingWrapper` (shaping contract)."""
        return self.station_reward(x)

    def station_reward(self, x: Any) -> float:
        """r_pass(x) = −pass_weight·‖offset − (p − p_goal)‖² of any state `x` of this episode."""
        x = check_array("x", x, (4,))
        d = self.offset - (x[0:2] - self.goal)
        return -self.pass_weight * float(d @ d)

    def _task_constraints(self) -> LinearConstraints | None:
        # The station depends on the goal: new constraints at every reset, g1 = g1(0) - goal.
        base = self._task0
        g1, g1T = list(base.g1), base.g1T
        if self.at < self.horizon:
            g1[self.at] = base.g1[self.at] - base.Gs[self.at][:, 0:2] @ self.goal
        else:
            g1T = base.g1T - base.GsT[:, 0:2] @ self.goal
        self._task = LinearConstraints(base.Gs, base.Ga, g1, base.GsT, g1T, nx=base.nx, nu=base.nu)
        return self._task if self.announce_at == 0 else None

    def _on_step(self) -> None:
        if self.announce_at and self.t == self.announce_at and self._task is not None:
            self.post_constraints(constraints_tail(self._task, self.t), self.t)

    def _reward_terms(self, x_next: FloatArray, a: FloatArray, t_next: int) -> dict[str, Any]:
        return {
            "goal": goal_reward(x_next, self.goal),
            "pass": self.station_reward(x_next) if t_next == self.at else 0.0,
            "control": control_reward(a, self.control_weight),
        }


__all__ = ["IntermediateStationEnv"]
