"""`ADRSafetyWrapper`: the model-based ADR safety layer between any policy and the environment.

The safety layer knows the model and reads the true state: it takes `dynamics`, `constraints`,
`state` and `t` from `env.unwrapped` (the particle environments of `adrctl.rl.envs` provide
them), not from the observation. It is a `gym.Wrapper`, not a `gym.ActionWrapper`, because it
needs that state and reports into `info`.

Per step: the policy's action is cast to float64 (a new array, the caller's is never touched),
corrected by the plan (`ADRPlan.correct`, or with a bounded action space `correct_bounded`, the
lexicographic projection of paper Section 5.2) and sent as float64 to the environment below.
The plan is built at reset and rebuilt, from the current step on (`t0 = t`), whenever the
environment posts new constraints (its `constraints_version` changes).

It must be the last action transform before the base environment: an action wrapper below it
(`ClipAction`, `RescaleAction`, any `gym.ActionWrapper`) would change the corrected action and
re-break the equality, so construction raises `WrapperOrderError`. Put such wrappers above it.

It works per environment inside vector environments (gymnasium's `SyncVectorEnv` and
`AsyncVectorEnv`, Stable-Baselines3's `DummyVecEnv` and `SubprocVecEnv`): its `info` values are
scalars, strings or fixed-shape arrays, and it pickles (the plan and projector are plain data).
"""

from __future__ import annotations

from collections.abc import Sequence
from time import perf_counter
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from adrctl._validation import FloatArray, check_array
from adrctl.errors import ModelError, SolverError
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.rl.envs.particle_world import ResetNeededError
from adrctl.rl.envs.timeline import constraints_tail
from adrctl.solvers.adr import ADRPlan
from adrctl.solvers.lexqp import Box, LexicographicProjector, correct_bounded

_REQUIRED = ("dynamics", "constraints", "state", "t")


class WrapperOrderError(ModelError):
    """An action-transforming wrapper sits between `ADRSafetyWrapper` and the base environment."""


class ADRSafetyWrapper(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Correct every action with ADR so that the environment's linear equality constraints hold.

    `info` adds, per step:

    - `"policy_action"`: the action received, as float64, shape (nu,);
    - `"corrected_action"`: the action executed by the environment below, float64, shape (nu,);
    - `"adr_residual"`: `||Na a + Ns x + n1||` at the executed action, the stacked residual of
      the current stage's constraints and the constraint-to-go (0 when no constraint is ahead;
      > 0 when the constraints cannot be met any more, e.g. out of reach with bounded actions);
    - `"qp_status"`: "unbounded" (no action bounds, no QP), "inside" (the ADR action lay in the
      bounds), "optimal" (lexicographic QP solved by the primary backend), "fallback:<solver>"
      (solved by a fallback backend) or "failed" (see `on_failure`).

    `safety_seconds` and `safety_calls` count the wall time [s] and the number of corrections
    made by `step`, so the layer's own cost can be measured inside a training run.

    Args:
        env: the environment; `env.unwrapped` must provide `dynamics` (a `LinearDynamics` or one
            per step), `constraints` (`LinearConstraints` on the episode's time line), `state`,
            `t` and, for sudden constraints, `constraints_version`.
        bounded: project onto the action space's bounds; default: when the Box has a finite bound.
        solver: the qpsolvers backend of the lexicographic projector.
        rtol: rank tolerance of the ADR plan.
        projector_options: more keyword arguments of `LexicographicProjector` (metric, fallback,
            tol, ...).
        on_failure: when the projection fails on every backend, "raise" a `SolverError`, or
            "unbounded": execute the unbounded ADR action (outside the bounds) with status
            "failed". When only level 2 fails, the level-1 point (in the bounds) is executed and
            the status is "failed" in both modes.

    Raises:
        WrapperOrderError: an action wrapper below this one.
        ModelError: the environment provides no model data, or its action space is not a Box.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        *,
        bounded: bool | None = None,
        solver: str = "daqp",
        rtol: float = 1e-10,
        projector_options: dict[str, Any] | None = None,
        on_failure: Literal["raise", "unbounded"] = "raise",
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self,
            bounded=bounded,
            solver=solver,
            rtol=rtol,
            projector_options=projector_options,
            on_failure=on_failure,
        )
        gym.Wrapper.__init__(self, env)
        _check_no_action_wrapper_below(env)
        base = env.unwrapped
        missing = [name for name in _REQUIRED if not hasattr(base, name)]
        if missing:
            raise ModelError(
                f"env: expected env.unwrapped to provide {', '.join(_REQUIRED)} "
                f"(the model-based safety layer reads them); {type(base).__name__} lacks "
                f"{', '.join(missing)}"
            )
        space = env.action_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ModelError(f"env: expected a 1-D Box action space, got {space}")
        if on_failure not in ("raise", "unbounded"):
            raise ModelError(f"on_failure: expected 'raise' or 'unbounded', got {on_failure!r}")
        self.on_failure = on_failure
        self.rtol = float(rtol)
        self.nu = int(space.shape[0])
        low = np.asarray(space.low, dtype=np.float64)
        high = np.asarray(space.high, dtype=np.float64)
        finite = bool(np.isfinite(low).any() or np.isfinite(high).any())
        self.bounded = finite if bounded is None else bool(bounded)
        self.projector: LexicographicProjector | None = None
        if self.bounded:
            if not finite:
                raise ModelError(f"bounded: True, but the action space {space} has no bound")
            self.projector = LexicographicProjector(
                Box(low, high), solver, **(projector_options or {})
            )
        elif projector_options:
            raise ModelError("projector_options: given, but the wrapper is not bounded")
        self.plan: ADRPlan | None = None
        self.safety_seconds = 0.0  # cumulative wall time inside the correction [s]
        self.safety_calls = 0
        self._version: Any = None
        self._planned: tuple[Any, Any, int] | None = None  # (constraints, dynamics, t) planned

    # -- the plan ------------------------------------------------------------------------------

    def _build_plan(self) -> None:
        """Plan the remaining constraints from the current step t (stage 0 = absolute t)."""
        base = self.env.unwrapped
        t = int(base.t)  # type: ignore[attr-defined]
        constraints: LinearConstraints = base.constraints  # type: ignore[attr-defined]
        dynamics: LinearDynamics | Sequence[LinearDynamics] = base.dynamics  # type: ignore[attr-defined]
        self._version = getattr(base, "constraints_version", None)
        planned = self._planned
        if (
            self.plan is not None
            and planned is not None
            and planned[0] is constraints
            and planned[1] is dynamics
            and planned[2] == t
        ):
            return  # the same constraints from the same step (a new episode of a fixed task)
        self._planned = (constraints, dynamics, t)
        if not isinstance(dynamics, LinearDynamics):
            dynamics = list(dynamics)[t:]
        self.plan = ADRPlan(dynamics, constraints_tail(constraints, t), rtol=self.rtol, t0=t)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the environment and build the plan of the episode's constraints."""
        out = self.env.reset(seed=seed, options=options)
        self._build_plan()
        return out

    # -- one step ------------------------------------------------------------------------------

    def correct(self, action: Any) -> tuple[FloatArray, FloatArray, float, str]:
        """The action that `step` would execute now: (policy, corrected, residual, status)."""
        base = self.env.unwrapped
        if self.plan is None:
            raise ResetNeededError("ADRSafetyWrapper: call reset() before step()")
        if getattr(base, "constraints_version", None) != self._version:
            self._build_plan()
        plan = self.plan
        if plan is None:  # pragma: no cover - set by _build_plan
            raise ResetNeededError("ADRSafetyWrapper: no plan")
        a = check_array("action", action, (self.nu,), copy=True)
        x = np.asarray(base.state, dtype=np.float64)  # type: ignore[attr-defined]
        t = int(base.t)  # type: ignore[attr-defined]
        if self.projector is None:
            corrected = plan.correct(t, x, a)
            return a, corrected, _stage_residual(plan, t, x, corrected), "unbounded"
        try:
            bc = correct_bounded(plan, t, x, a, self.projector)
        except SolverError:
            if self.on_failure == "raise":
                raise
            corrected = plan.correct(t, x, a)
            return a, corrected, _stage_residual(plan, t, x, corrected), "failed"
        proj = bc.projection
        if not proj.found:
            status = "failed"
        elif proj.inside:
            status = "inside"
        elif proj.fell_back:
            status = f"fallback:{proj.solver}"
        else:
            status = "optimal"
        return a, np.array(bc.action, dtype=np.float64), float(bc.residual), status

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        """Correct `action` (never modified) and step the environment with the float64 result."""
        start = perf_counter()
        policy, corrected, residual, status = self.correct(action)
        self.safety_seconds += perf_counter() - start
        self.safety_calls += 1
        obs, reward, terminated, truncated, info = self.env.step(corrected)
        info = dict(info)
        info["policy_action"] = policy
        info["corrected_action"] = corrected.copy()
        info["adr_residual"] = residual
        info["qp_status"] = status
        return obs, reward, terminated, truncated, info


def _stage_residual(plan: ADRPlan, t: int, x: FloatArray, a: FloatArray) -> float:
    k = t - plan.t0
    if not 0 <= k < plan.horizon or plan.Na[k].shape[0] == 0:
        return 0.0
    return float(np.linalg.norm(plan.Na[k] @ a + plan.Ns[k] @ x + plan.n1[k]))


def _check_no_action_wrapper_below(env: gym.Env[Any, Any]) -> None:
    """Raise `WrapperOrderError` if an action wrapper sits between here and the base env."""
    chain: list[str] = []
    current: Any = env
    while isinstance(current, gym.Wrapper):
        chain.append(type(current).__name__)
        if isinstance(current, gym.ActionWrapper):
            raise WrapperOrderError(
                f"env: expected no action wrapper between ADRSafetyWrapper and the base "
                f"environment, found {type(current).__name__} in the chain "
                f"{' -> '.join(chain)} -> {type(current.unwrapped).__name__}; it would change "
                "the corrected action and re-break the constraints. Apply it above "
                "ADRSafetyWrapper instead"
            )
        current = current.env


__all__ = ["ADRSafetyWrapper", "WrapperOrderError"]
