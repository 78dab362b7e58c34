"""The shared particle world of the paper's tasks: one agent, one goal, MPE 'simple' physics.

The symbolic model `adrctl.models.particle` is the single source of truth for the physics. It is
built once per environment; since it is linear, its exact `LinearDynamics` is taken once and each
step is two numpy mat-vecs (a CasADi call per step would cost more than the whole step).
"""

from __future__ import annotations

from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from adrctl._validation import FloatArray, check_array, check_time
from adrctl.errors import DimensionError, ModelError, ResetNeededError
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.models.particle import VARIANTS, particle
from adrctl.models.symbolic import SymbolicModel
from adrctl.models.tasks import EPISODE_LENGTH
from adrctl.models.timeline import constraints_tail, empty_constraints, place_constraints
from adrctl.rl.envs._bounds import action_bound
from adrctl.rl.envs._render import NoRender, check_render_mode

ActionBounds = tuple[Any, Any] | None

NX, NU = 4, 5


def _split_rows(Ga: FloatArray) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Masks of the rows that involve the action and of the state-only rows (Ga row == 0)."""
    state_only = ~np.any(Ga != 0.0, axis=1)
    return ~state_only, state_only


class ParticleWorldEnv(NoRender, gym.Env[NDArray[np.float32], NDArray[np.floating[Any]]]):
    """Base class: one particle agent going to a goal for 26 steps, under linear constraints.

        Subclasses give the episode's task constraints (`_task_constraints`) and the reward terms
        (`_reward_terms`). See `KeepStraightEnv` and `IntermediateStationEnv` for the full
        description. Only `render_mode=None` is supported (no rendering: `render()` warns and
    returns None; another mode is a `RenderModeError`, also a `TypeError`).

    Attributes:
            model: the symbolic particle model (`SymbolicModel`), built once.
            dynamics: its exact `LinearDynamics` (Fs, Fa, f1), used for every step.
            horizon: steps per episode (26).
            state: the current state `[px, py, vx, vy]` (float64), None before the first reset.
            t: steps taken in this episode.
            goal: the goal position (float64, shape (2,)).
            constraints: the episode's constraints posted so far, on the absolute time line
                (horizon 26); `info["constraint_violation"]` is measured against them.
            constraints_version: incremented whenever `constraints` becomes another object (a
                reset with other constraints, or a post), so a safety layer knows when to
                rebuild its plan; a reset to the same read-only constraints leaves it.
            constraints_posted_at: the step `t` at which `constraints` last changed.
    """

    metadata: dict[str, Any] = {"render_modes": [], "render_fps": 10}  # noqa: RUF012

    def __init__(
        self,
        *,
        variant: Literal["openai", "mpe2"] = "openai",
        action_bounds: ActionBounds = (0.0, 1.0),
        render_mode: str | None = None,
    ) -> None:
        if variant not in VARIANTS:
            raise ModelError(f"variant: expected one of {VARIANTS}, got {variant!r}")
        check_render_mode(render_mode)
        self.render_mode = render_mode
        self.variant = variant
        self.horizon = EPISODE_LENGTH
        self.model: SymbolicModel = particle(variant)
        self.dynamics: LinearDynamics = self.model.linearize()
        if action_bounds is None:
            low, high = np.full(NU, -np.inf), np.full(NU, np.inf)
        else:
            if not isinstance(action_bounds, tuple | list) or len(action_bounds) != 2:
                raise ModelError(
                    f"action_bounds: expected None or a pair (low, high), got {action_bounds!r}"
                )
            low, high = (action_bound(f"action_bounds[{i}]", action_bounds[i], NU) for i in (0, 1))
            if not np.all(low < high):
                raise ModelError(f"action_bounds: expected low < high, got low={low}, high={high}")
        self.action_bounds = action_bounds
        self.action_space = spaces.Box(
            low.astype(np.float32), high.astype(np.float32), (NU,), np.float32
        )
        self.observation_space = spaces.Box(-np.inf, np.inf, (4,), np.float32)
        self.state: FloatArray | None = None
        self.goal: FloatArray = np.zeros(2)
        self.t = 0
        self.constraints: LinearConstraints = empty_constraints(self.horizon, NX, NU)
        self.constraints_version = 0
        self.constraints_posted_at = 0
        self._check_rows: list[tuple[FloatArray, FloatArray]] = []
        self._index_rows()

    # -- subclass hooks ------------------------------------------------------------------------

    def _task_constraints(self) -> LinearConstraints | None:
        """The constraints known at reset, on the absolute time line (None: none)."""
        return None

    def _reward_terms(self, x_next: FloatArray, a: FloatArray, t_next: int) -> dict[str, float]:
        """Reward terms of the step that reached `x_next` (t_next = steps taken) with action a."""
        raise NotImplementedError

    def _on_step(self) -> None:
        """Called after each step, once `t` and `state` are updated (e.g. to post constraints)."""

    # -- constraints ---------------------------------------------------------------------------

    def _index_rows(self) -> None:
        """Per step t, the rows it completes as one map `M @ [x_t, a_t, x_{t+1}] + c`.

        Step t completes the rows of stage t that involve a_t and the state-only rows of stage
        t+1 (the terminal ones at t+1 = T) on the new state; step 0 also takes stage 0's
        state-only rows, on x_0.
        """
        lc, T = self.constraints, self.horizon
        rows: list[tuple[FloatArray, FloatArray]] = []
        none = (np.zeros((0, NX + NU + NX)), np.zeros(0))
        counts = [lc.count(t) for t in range(T + 1)]
        for t in range(T):
            if counts[t] == 0 and counts[t + 1] == 0:
                rows.append(none)
                continue
            act, state_only = _split_rows(lc.Ga[t])
            if t == 0:
                act = act | state_only
            if t + 1 < T:
                _, nxt = _split_rows(lc.Ga[t + 1])
                Gn, gn = lc.Gs[t + 1][nxt], lc.g1[t + 1][nxt]
            else:
                Gn, gn = lc.GsT, lc.g1T
            r_act, r_n = int(act.sum()), Gn.shape[0]
            M = np.zeros((r_act + r_n, NX + NU + NX))
            M[:r_act, :NX] = lc.Gs[t][act]
            M[:r_act, NX : NX + NU] = lc.Ga[t][act]
            M[r_act:, NX + NU :] = Gn
            rows.append((M, np.concatenate([lc.g1[t][act], gn])))
        self._check_rows = rows

    def _set_constraints(self, constraints: LinearConstraints) -> None:
        reuse = constraints is self.constraints and bool(self._check_rows)
        if constraints is not self.constraints:  # the same read-only object is no change
            self.constraints_version += 1
        self.constraints = constraints
        self.constraints_posted_at = self.t
        if not reuse:  # the same (read-only) constraints as before: keep their row index
            self._index_rows()

    def post_constraints(self, constraints: LinearConstraints, t0: int | None = None) -> None:
        """Post new constraints mid-episode (a "sudden constraint"); stage 0 applies at `t0`.

        They are stacked onto `constraints` and `constraints_version` is incremented, so
        `ADRSafetyWrapper` rebuilds its plan before the next action. `t0` defaults to the
        current step `t`; earlier steps cannot be constrained any more.

        Raises:
            ResetNeededError: before the first reset.
            DimensionError: `t0` in the past or beyond the horizon, sizes that do not match, or
                a state-only row on the current state (already determined) after step 0.
        """
        if self.state is None:
            raise ResetNeededError("post_constraints: call reset() first")
        if not isinstance(constraints, LinearConstraints):
            raise DimensionError(
                f"constraints: expected LinearConstraints, got {type(constraints).__name__}"
            )
        t0 = self.t if t0 is None else check_time("t0", t0, self.t, self.horizon)
        if self.t > 0 and t0 == self.t:
            rows = constraints.GsT if constraints.horizon == 0 else constraints.Ga[0]
            state_only = (
                rows.shape[0] if constraints.horizon == 0 else int(_split_rows(rows)[1].sum())
            )
            if state_only:
                raise DimensionError(
                    f"constraints: {state_only} state-only row(s) at t0={t0} act on the current "
                    "state, which is already determined; post them from t0 + 1"
                )
        self._set_constraints(place_constraints(self.constraints, constraints, t0))

    def remaining_constraints(self) -> LinearConstraints:
        """The stages t..T-1 and the terminal one of `constraints` (stage 0 = current step t)."""
        return constraints_tail(self.constraints, min(self.t, self.horizon))

    # -- gymnasium API -------------------------------------------------------------------------

    def _observation(self) -> NDArray[np.float32]:
        x = self.state
        if x is None:  # pragma: no cover - guarded by callers
            raise ResetNeededError("call reset() first")
        return np.concatenate([x[2:4], self.goal - x[0:2]]).astype(np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Start an episode: agent and goal uniform in [-1, 1]^2, zero velocity.

        `options` may fix `{"agent": (px, py), "goal": (gx, gy)}` (either or both).
        """
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"agent", "goal"}
        if unknown:
            raise ModelError(f"options: expected keys 'agent', 'goal', got {sorted(unknown)}")
        p = self.np_random.uniform(-1.0, 1.0, size=2)
        goal = self.np_random.uniform(-1.0, 1.0, size=2)
        if "agent" in options:
            p = check_array("options['agent']", options["agent"], (2,), copy=True)
        if "goal" in options:
            goal = check_array("options['goal']", options["goal"], (2,), copy=True)
        self.goal = goal
        self.state = np.concatenate([p, np.zeros(2)])
        self.t = 0
        task = self._task_constraints()
        self._set_constraints(task if task is not None else empty_constraints(self.horizon, NX, NU))
        return self._observation(), {}

    def step(self, action: Any) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        """Apply `action` (any real array of 5 entries, float64 kept exact) for one step.

        The action is applied as given (no clipping): the bounds of `action_space` tell the policy
        what is allowed, and a safety layer in front keeps the executed action inside them.
        """
        if self.state is None:
            raise ResetNeededError("step: call reset() before the first step")
        if self.t >= self.horizon:
            raise ResetNeededError(
                f"step: the episode ended after {self.horizon} steps; call reset()"
            )
        a = check_array("action", action, (NU,))
        x, t = self.state, self.t
        d = self.dynamics
        x_next = d.Fs @ x + d.Fa @ a + d.f1
        M, c = self._check_rows[t]
        constrained = M.shape[0] > 0
        violation = (
            float(np.linalg.norm(M @ np.concatenate([x, a, x_next]) + c)) if constrained else 0.0
        )
        self.state = x_next
        self.t = t + 1
        terms = self._reward_terms(x_next, a, self.t)
        reward = float(sum(terms.values()))
        info: dict[str, Any] = {
            "reward_terms": terms,
            "constraint_violation": violation,
            "constrained": constrained,
        }
        truncated = self.t >= self.horizon
        self._on_step()
        return self._observation(), reward, False, truncated, info

    # -- pickling (CasADi symbols do not pickle; the model is rebuilt from `variant`) ----------

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.pop("model", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.model = particle(self.variant)


def goal_reward(x: FloatArray, goal: FloatArray) -> float:
    """r_goal = −‖p − p_goal‖² of the state `x`."""
    dp = x[0:2] - goal
    return -float(dp @ dp)


def control_reward(a: FloatArray, weight: float) -> float:
    """r_control = −weight·‖a‖²."""
    return -weight * float(a @ a)


__all__ = ["ParticleWorldEnv", "ResetNeededError", "control_reward", "goal_reward"]
