"""`ADRSafetyWrapper`: the model-based ADR safety layer between any policy and the environment.

The safety layer knows the model and reads the true state: it takes `dynamics`, `constraints`,
`state` and `t` from `env.unwrapped` (the particle environments of `adrctl.rl.envs` provide
them), not from the observation. It is a `gym.Wrapper`, not a `gym.ActionWrapper`, because it
needs that state and reports into `info`.

Per step: the policy's action is cast to float64 (a new array, the caller's is never touched),
corrected by the plan (`ADRPlan.correct`, or with a bounded action space `correct_bounded`, the
lexicographic projection of paper Section 5.2) and sent as float64 to the environment below.
The common steps are short cuts of exactly that: at a stage the plan leaves unconstrained
(rank 0) the action passes unchanged without calling the plan, and with bounds an ADR action
that already lies in them (within the projector's `tol`, the fast path of `project`) is executed
without building a QP.
The plan is built at reset and rebuilt, from the current step on (`t0 = t`), whenever the
environment posts new constraints (its `constraints_version` changes).
An environment that exposes `model` (a `SymbolicModel`) and `schedule` (a `ConstraintSchedule`)
instead of `dynamics` and `constraints` gets the nonlinear layer (`NonlinearSafetyLayer`, with
the action space's bounds as its set when bounded): `adr_residual` is then its predicted
nonlinear residual and `qp_status` its status ("exact", "infeasible", "not converged", ...).

It must be the last action transform before the base environment: an action wrapper below it
(`ClipAction`, `RescaleAction`, any `gym.ActionWrapper`) would change the corrected action and
re-break the equality, so construction raises `WrapperOrderError`. Put such wrappers above it.

It works per environment inside vector environments (gymnasium's `SyncVectorEnv` and
`AsyncVectorEnv`, Stable-Baselines3's `DummyVecEnv` and `SubprocVecEnv`): its `info` values are
scalars, strings or fixed-shape arrays, and it pickles (the plan and projector are plain data).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from time import perf_counter
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from adrctl._validation import FloatArray, check_array
from adrctl.errors import DimensionError, ModelError, SolverError
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.rl.envs.particle_world import ResetNeededError
from adrctl.rl.envs.timeline import constraints_tail
from adrctl.solvers.adr import ADRPlan
from adrctl.solvers.lexqp import Box, LexicographicProjector, correct_bounded
from adrctl.solvers.nonlinear import NonlinearSafetyLayer

_REQUIRED = ("dynamics", "constraints", "state", "t")
_F64 = np.dtype(np.float64)
_ndarray = np.ndarray
_sqrt = math.sqrt
_isfinite = math.isfinite


class WrapperOrderError(ModelError):
    """An action-transforming wrapper sits between `ADRSafetyWrapper` and the base environment."""


class ADRSafetyWrapper(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Correct every action with ADR so that the environment's linear equality constraints hold.

    `info` adds, per step:

    - `"policy_action"`: the action received, as float64, shape (nu,) (a new array);
    - `"corrected_action"`: the action executed by the environment below, float64, shape (nu,)
      (the very array sent to it, new at every step; nothing inside the wrapper refers to it);
    - `"adr_residual"`: `||Na a + Ns x + n1||` at the executed action `a`, the stacked residual
      of the current stage's constraints and the constraint-to-go (0 outside the plan and at
      stages without rows; > 0 when the constraints cannot be met any more, e.g. out of reach
      with bounded actions). When the executed action is ADR's own (status "unbounded",
      "inside", or "failed" under `on_failure="unbounded"`), that residual is the
      least-squares minimum over actions, which the correction attains, and it is reported
      from the plan as the value of `plan.expected_residual(t, x) = ||H_t x + h_t||` (exactly
      0.0 where `H_t` has no rows, e.g. when the stage's stacked `Na` has full row rank; else
      the compressed rows the action cannot remove); it equals the measured value up to
      round-off and the rank tolerance `rtol`.
      After a projection ("optimal", "fallback:<solver>", "failed" with the level-1 point) it
      is measured at the executed action (`BoundedCorrection.residual`). The environment's
      own `"constraint_violation"` is always measured on the states and actions;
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
        self._base = base  # read at every step: cached, not looked up through the chain
        # Nonlinear environments expose a SymbolicModel and a ConstraintSchedule instead.
        nonlinear = not hasattr(base, "dynamics") and all(
            hasattr(base, name) for name in ("model", "schedule", "state", "t")
        )
        missing = [name for name in _REQUIRED if not hasattr(base, name)]
        if missing and not nonlinear:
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
        self._shape: tuple[int, ...] = (self.nu,)
        low = np.asarray(space.low, dtype=np.float64)
        high = np.asarray(space.high, dtype=np.float64)
        finite = bool(np.isfinite(low).any() or np.isfinite(high).any())
        self.bounded = finite if bounded is None else bool(bounded)
        self.projector: LexicographicProjector | None = None
        self.nonlinear: NonlinearSafetyLayer | None = None
        if nonlinear:
            self.nonlinear = NonlinearSafetyLayer(
                base.model,  # type: ignore[attr-defined]
                base.schedule,  # type: ignore[attr-defined]
                Box(low, high) if self.bounded else None,
                solver=solver,
            )
        elif self.bounded:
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
        # Per stage of the plan, what `correct` needs (see `_stage_data`).
        self._stages: list[_StageData | None] = []
        self._xshape: tuple[int, ...] = ()

    # -- the plan ------------------------------------------------------------------------------

    def _build_plan(self) -> None:
        """Plan the remaining constraints from the current step t (stage 0 = absolute t)."""
        base = self._base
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
        plan = ADRPlan(dynamics, constraints_tail(constraints, t), rtol=self.rtol, t0=t)
        self.plan = plan
        self._stages = [_stage_data(plan, k) for k in range(plan.horizon)]
        self._xshape = (plan.nx,)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the environment and build the plan of the episode's constraints."""
        out = self.env.reset(seed=seed, options=options)
        if self.nonlinear is not None:
            self.nonlinear.reset()
            self._version = 0  # the nonlinear layer needs no plan
            return out
        self._build_plan()
        return out

    # -- one step ------------------------------------------------------------------------------

    def correct(self, action: Any) -> tuple[FloatArray, FloatArray, float, str]:
        """The action that `step` would execute now: (policy, corrected, residual, status)."""
        if self.nonlinear is not None:
            return self._correct_nonlinear(action, self.nonlinear)
        plan = self.plan
        if plan is None:
            raise ResetNeededError("ADRSafetyWrapper: call reset() before step()")
        base = self._base
        if getattr(base, "constraints_version", None) != self._version:
            self._build_plan()
            plan = self.plan
            if plan is None:  # pragma: no cover - set by _build_plan
                raise ResetNeededError("ADRSafetyWrapper: no plan")
        # The policy's action as a new float64 array (never the caller's).
        if type(action) is _ndarray and action.dtype.kind in "fiu":
            a = action.astype(_F64)  # always a copy
            if a.shape != self._shape:
                check_array("action", action, self._shape)  # raises the standard message
        else:
            a = check_array("action", action, self._shape, copy=True)
        x = base.state  # type: ignore[attr-defined]
        if type(x) is not _ndarray or x.dtype is not _F64:
            x = np.asarray(x, dtype=_F64)
        t = base.t  # type: ignore[attr-defined]
        if type(t) is not int:
            t = int(t)
        k = t - plan.t0
        stages = self._stages
        stage = stages[k] if 0 <= k < len(stages) else None
        if stage is None or stage[0]:
            # Rank 0 or outside the plan: ADRPlan.correct returns the action unchanged, bit for
            # bit, as a new array; so does this shortcut, after the same checks of x and a.
            corrected = a.copy()
            done = x.shape == self._xshape and _isfinite(sum(a.tolist()) + sum(x.tolist()))
        else:
            done = False
        if not done:  # a constrained stage, or a bad input (or sums that overflowed)
            try:
                corrected = plan.correct(t, x, a)
            except DimensionError:
                check_array("action", a, self._shape)  # name the action if it is the culprit
                raise
        # ||H_k x + h_k||, what ADR's action leaves (see the class docstring).
        if stage is None or stage[1] is None:
            residual = 0.0
        elif stage[3]:  # one row: a dot product
            residual = abs(float(stage[1].dot(x)) + stage[2])
        else:
            r = stage[1].dot(x)
            r += stage[2]
            residual = _sqrt(r.dot(r))
        projector = self.projector
        if projector is None:
            return a, corrected, residual, "unbounded"
        if projector._gap(corrected) <= projector.tol:  # in the bounds: executed as is, no QP
            return a, corrected, residual, "inside"
        try:
            bc = correct_bounded(plan, t, x, a, projector)
        except SolverError:
            if self.on_failure == "raise":
                raise
            return a, corrected, residual, "failed"
        proj = bc.projection
        if not proj.found:
            status = "failed"
        elif proj.inside:
            status = "inside"
        elif proj.fell_back:
            status = f"fallback:{proj.solver}"
        else:
            status = "optimal"
        return a, bc.action, bc.residual, status

    def _correct_nonlinear(
        self, action: Any, layer: NonlinearSafetyLayer
    ) -> tuple[FloatArray, FloatArray, float, str]:
        """(policy, corrected, predicted nonlinear residual, status) from the nonlinear layer."""
        if self._version is None:
            raise ResetNeededError("ADRSafetyWrapper: call reset() before step()")
        a = check_array("action", action, self._shape, copy=True)
        base = self._base
        c = layer.correct(int(base.t), base.state, a)  # type: ignore[attr-defined]
        return a, c.action, c.nonlinear_residual, c.status

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        """Correct `action` (never modified) and step the environment with the float64 result."""
        start = perf_counter()
        policy, corrected, residual, status = self.correct(action)
        self.safety_seconds += perf_counter() - start
        self.safety_calls += 1
        obs, reward, terminated, truncated, info = self.env.step(corrected)
        info = dict(info)
        info["policy_action"] = policy
        info["corrected_action"] = corrected
        info["adr_residual"] = residual
        info["qp_status"] = status
        return obs, reward, terminated, truncated, info


# (passes, H_k, h_k, one_row) of stage k: whether it passes actions unchanged (rank 0), and the
# rows of the residual ||H_k x + h_k|| that ADR's action leaves there (H_k None when that is
# identically 0; a single row is kept as a vector and a float, the cheapest to evaluate).
_StageData = tuple[bool, FloatArray | None, Any, bool]


def _stage_data(plan: ADRPlan, k: int) -> _StageData | None:
    """The per-stage data of `correct`; None for a rank-0 stage without residual rows."""
    passes = plan.rank[k] == 0
    H, h = plan.H[k], plan.h[k]
    if H.shape[0] == 0:
        return None if passes else (False, None, None, False)
    if H.shape[0] == 1:
        return (passes, H[0], float(h[0]), True)
    return (passes, H, h, False)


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
