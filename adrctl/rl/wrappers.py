"""`ADRSafetyWrapper`: a thin gymnasium adapter of `adrctl.solvers.SafetyLayer`.

The safety layer knows the model and reads the true state: it takes `dynamics`, `constraints`,
`state` and `t` from `env.unwrapped` (any environment providing them, such as the particle
environments of `adrctl.rl.envs`), not from the observation. It is a `gym.Wrapper`, not a
`gym.ActionWrapper`, because it needs that state and reports into `info`.

Per step the policy's action is cast to float64 (a new array, the caller's is never touched),
corrected by `SafetyLayer.correct` and sent as float64 to the environment below. The layer is
built at reset from the remaining constraints (`t0 = t`) and rebuilt whenever the environment
posts new ones (its `constraints_version` changes); a task that only moves its target between
episodes shares the lookahead matrices of the previous layer.

An environment that exposes `model` (a `SymbolicModel`) and `schedule` (a `ConstraintSchedule`)
instead of `dynamics` and `constraints` gets the nonlinear layer, `SafetyLayer.from_model`
(`adrctl.solvers.nonlinear`), with the action space's bounds as its set when bounded and
`spread = adrctl.solvers.nonlinear.DEFAULT_SPREAD` unless given. Its reset info reports
`violation_to_go` as NaN (not computed before the first correction). The nonlinear layer holds
CasADi symbols and does not pickle (`pickle` and `copy.deepcopy` of such a wrapper raise
`ModelError`): vector environments build it in each worker (their `env_fns`), which
gymnasium's and SB3's subprocess vector envs do.

It must be the last action transform before the base environment: an action wrapper below it
(`ClipAction`, `RescaleAction`, any `gym.ActionWrapper`) would change the corrected action and
re-break the equality, and a wrapper that repeats actions (`RepeatAction`,
`MaxAndSkipObservation`, `Autoreset`) would execute it for steps it was not planned for, so
construction raises `WrapperOrderError`. Put such wrappers above it. `info["corrected_action"]`
is then in this wrapper's action space, not the agent's: a learner that stores it (adrctl's
DDPG does) must act in this wrapper's space, and adrctl's DDPG refuses a changed action.

It works per environment inside vector environments (gymnasium's `SyncVectorEnv` and
`AsyncVectorEnv`, Stable-Baselines3's `DummyVecEnv` and `SubprocVecEnv`): its `info` values are
scalars, strings or fixed-shape arrays, reset info carries the wrapper's own keys (those of
the env's step info, such as the particle envs' `reward_terms`, are the env's), and with a
linear layer it pickles.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from time import perf_counter
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from adrctl._validation import FloatArray, check_array, check_flag, check_time
from adrctl.errors import (
    ConfigError,
    ConstraintMissWarning,
    DimensionError,
    ModelError,
    ResetNeededError,
    SolverError,
    WrapperOrderError,
)
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.models.timeline import constraints_tail
from adrctl.solvers.action_sets import Box
from adrctl.solvers.lexqp import LexicographicProjector
from adrctl.solvers.nonlinear import NonlinearSafetyLayer
from adrctl.solvers.safety import Correction, SafetyLayer

_REQUIRED = ("dynamics", "constraints", "state", "t")
_F64 = np.dtype(np.float64)
#: Options of the nonlinear layer that `ADRSafetyWrapper(nonlinear_options=...)` passes on.
_NONLINEAR_KEYS = frozenset({"iterations", "step_tol", "trust", "compile"})
_PROJECTOR_KEYS = frozenset({"fallback", "tol", "metric", "solver_options"})

#: Deprecated `qp_status` values per `safety_status` (the QP's outcome, as in 0.1).
QP_STATUS = {
    "pass": "inside",
    "exact": "unbounded",
    "inside": "inside",
    "projected": "optimal",
    "lookahead": "optimal",
    "infeasible": "optimal",
    "failed": "failed",
    "not converged": "failed",
    "reset": "inside",
}


@dataclass(frozen=True)
class SafetySettings:
    """A safety wrapper's checked options (`safety_settings`), shared by the single and vector ones.

    Attributes:
        bounded: whether actions are bounded (projected onto the action space's Box).
        action_set: that Box, None when unbounded.
        on_failure: "raise" or "unbounded" (see `ADRSafetyWrapper`).
        warn_on_miss: warn once per episode when the constraints will be missed.
        layer_options: keyword arguments of `SafetyLayer` (lookahead, spread, solver, rtol,
            tol, fallback and, when given, solver_options).
    """

    bounded: bool
    action_set: Box | None
    on_failure: Literal["raise", "unbounded"]
    warn_on_miss: bool
    layer_options: Mapping[str, Any]


def _check_keys(name: str, value: Any, keys: frozenset[str]) -> None:
    """Refuse an options argument that is not a mapping with keys among `keys` (`ConfigError`)."""
    if not isinstance(value, Mapping):
        raise ConfigError(f"{name}: expected a mapping, got {type(value).__name__}")
    unknown = sorted(set(value) - keys)
    if unknown:
        raise ConfigError(f"{name}: expected keys among {sorted(keys)}, got {unknown}")


def safety_settings(
    space: gym.spaces.Box,
    *,
    lookahead: bool,
    spread: float | None,
    solver: str,
    on_failure: Literal["raise", "unbounded"],
    bounded: bool | None,
    rtol: float | None,
    tol: float,
    fallback: Sequence[str] | None,
    solver_options: Mapping[str, Mapping[str, Any]] | None,
    warn_on_miss: bool,
) -> SafetySettings:
    """Check a safety wrapper's options against its (1-D Box) action space, the one home.

    `spread=None` becomes 0 here (the linear layers' default; the nonlinear layer picks its
    own); `rtol=None` is left out, so that each layer takes its own default. The
    `SafetyLayer` options themselves are checked when the first layer is built.

    Raises:
        ConfigError: a bad `on_failure`, `bounded` or `warn_on_miss`, or `bounded=True` for
            an action space without a finite bound.
    """
    if on_failure not in ("raise", "unbounded"):
        raise ConfigError(f"on_failure: expected 'raise' or 'unbounded', got {on_failure!r}")
    if bounded is not None and not isinstance(bounded, (bool, np.bool_)):
        raise ConfigError(f"bounded: expected None, True or False, got {bounded!r}")
    check_flag("warn_on_miss", warn_on_miss)
    low = np.asarray(space.low, dtype=np.float64)
    high = np.asarray(space.high, dtype=np.float64)
    finite = bool(np.isfinite(low).any() or np.isfinite(high).any())
    is_bounded = finite if bounded is None else bool(bounded)
    if is_bounded and not finite:
        raise ConfigError(f"bounded: True, but the action space {space} has no bound")
    options: dict[str, Any] = {
        "lookahead": lookahead,
        "spread": 0.0 if spread is None else spread,
        "solver": solver,
        "tol": tol,
        "fallback": fallback,
    }
    if rtol is not None:  # None: each layer's own default (ADR plans 1e-12, nonlinear 1e-10)
        options["rtol"] = rtol
    if solver_options is not None:
        options["solver_options"] = solver_options
    return SafetySettings(
        is_bounded,
        Box(low, high) if is_bounded else None,
        on_failure,
        bool(warn_on_miss),
        options,
    )


class ADRSafetyWrapper(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Correct every action so that the environment's linear equality constraints hold.

    With a bounded action space the default is the lookahead correction (`lookahead=True`):
    two QPs over the remaining moves, so that a constraint ahead is approached early enough
    inside the bounds; `lookahead=False` is the paper's one-step correction (Section 5.2).
    Without bounds it is ADR itself (exact, no QP). The QP paths keep the executed action in
    the bounds to the QP backends' tolerance, not exactly: on the quadrotor, thrusts of -3e-12
    on `Box(0, .)` in 15 of 800 steps of saturated policies, and of -4.8e-9 under thrusts of
    ±1e6 (`adrctl.solvers.nonlinear`); they are executed as they are, since clipping would
    move the constraints by as much.

    `info` adds, at every step and at reset:

    - `"policy_action"`: the action received, float64, shape (nu,) (a new array; zeros at reset);
    - `"corrected_action"`: the action executed by the environment below, float64, shape (nu,)
      (the very array sent to it, new at every step; zeros at reset);
    - `"constraint_violation"`: the environment's own measured value when it reports one (the
      particle environments do: the rows completed by this step, measured on the states and
      actions), kept unchanged; otherwise the layer's `Correction.violation`;
    - `"violation_to_go"`: `Correction.violation_to_go`, the smallest total violation of the
      remaining constraints reachable from the state (within the bounds in lookahead mode);
      at reset the same from the initial state (NaN with the nonlinear layer, which knows it
      only after a correction);
    - `"safety_status"`: `Correction.status` ("pass", "exact", "inside", "projected",
      "lookahead", "infeasible", "failed"), "reset" in the reset info;
    - deprecated, kept for 0.1 code: `"adr_residual"` (`Correction.violation`, the plan's
      stacked residual `||Na a + Ns x + n1||` at the executed action) and `"qp_status"` (the
      QP's outcome: "unbounded", "inside", "optimal", "fallback:<solver>", "failed").

    When the constraints will be missed (status "infeasible" or "failed") the wrapper warns
    once per episode (`ConstraintMissWarning`), naming the reachable residual and whether the
    action bounds force the miss.

    `safety_seconds` and `safety_calls` count the wall time [s] of the wrapper's own work in
    `step` (the correction and the `info` entries; not the wrapped env's step) and the number
    of corrections, so the layer's own cost can be measured inside a training run.

    Args:
        env: the environment; `env.unwrapped` must provide `dynamics` (a `LinearDynamics` or one
            per step), `constraints` (`LinearConstraints` on the episode's time line), `state`,
            `t` and, for sudden constraints, `constraints_version`.
        lookahead: with bounds, plan the remaining moves (default) or correct one step at a time.
        spread: lookahead only, weight of the future moves' distance to the policy's action.
        solver: the primary qpsolvers backend.
        on_failure: when no QP backend can give an action in the bounds, "raise" a
            `SolverError`, or "unbounded": execute ADR's unbounded action (outside the bounds)
            with status "failed" (with the nonlinear layer: its last plan, which has no
            unbounded counterpart, with status "failed").
        bounded: keep actions in the action space's bounds; default: when it has a finite bound.
        rtol: rank tolerance of the layer's plan; None (default): the layer's own (1e-12 for
            the linear ADR plan, 1e-10 for the nonlinear layer).
        tol: feasibility tolerance of the layer (`SafetyLayer`); for the nonlinear layer its
            residual tolerance `||c|| <= tol` ("exact"). 1e-9 for both here (the nonlinear
            layer's own default, used directly, is 1e-10).
        fallback: backends tried after `solver` (None: the installed defaults; (): none).
        solver_options: per-backend settings merged over the defaults.
        projector_options: deprecated spelling of `fallback`, `tol`, `metric`, `solver_options`
            as one mapping.
        warn_on_miss: warn (once per episode) when the constraints will be missed; training
            loops that log `safety_status` may turn it off.
        nonlinear_options: for an environment with a nonlinear model only, options of the
            `NonlinearSafetyLayer` the wrapper builds: `iterations`, `step_tol`, `trust`,
            `compile` (e.g. `{"compile": True}`: its CasADi functions compiled to C once and
            cached, `adrctl.models.codegen`).

    Raises:
        WrapperOrderError: an action wrapper below this one.
        ModelError: the environment provides no model data, or its action space is not a Box.
        ConfigError: a bad option value (each is checked here, not at reset).
        SolverError: an unknown backend name.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        *,
        lookahead: bool = True,
        spread: float | None = None,
        solver: str = "daqp",
        on_failure: Literal["raise", "unbounded"] = "raise",
        bounded: bool | None = None,
        rtol: float | None = None,
        tol: float = 1e-9,
        fallback: Sequence[str] | None = None,
        solver_options: Mapping[str, Mapping[str, Any]] | None = None,
        projector_options: Mapping[str, Any] | None = None,
        warn_on_miss: bool = True,
        nonlinear_options: Mapping[str, Any] | None = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self,
            lookahead=lookahead,
            spread=spread,
            solver=solver,
            on_failure=on_failure,
            bounded=bounded,
            rtol=rtol,
            tol=tol,
            fallback=fallback,
            solver_options=solver_options,
            projector_options=projector_options,
            warn_on_miss=warn_on_miss,
            nonlinear_options=nonlinear_options,
        )
        if not isinstance(env, gym.Env):
            raise ModelError(
                f"env: expected a gymnasium Env, got {type(env).__name__} (for vector envs use "
                "adrctl.rl.ADRVectorSafetyWrapper or adrctl.rl.sb3.ADRVecEnvWrapper)"
            )
        gym.Wrapper.__init__(self, env)
        check_no_action_wrapper_below(env)
        if safety_wrapper_in_chain(env):
            raise ConfigError(
                "env: expected no ADRSafetyWrapper below this one (every action would be "
                "corrected twice, and info['corrected_action'] would not be the executed "
                "action); wrap the env once"
            )
        base = env.unwrapped
        self._base = base  # read at every step: cached, not looked up through the chain
        model_data = _nonlinear_model(base)
        missing = [name for name in _REQUIRED if not hasattr(base, name)]
        if missing and model_data is None:
            if hasattr(base, "model") or hasattr(base, "schedule"):  # meant as a nonlinear env
                needed = ("model", "schedule", "state", "t")
                missing = [name for name in needed if not hasattr(base, name)]
            else:
                needed = _REQUIRED
            raise ModelError(
                f"env: expected env.unwrapped to provide {', '.join(needed)} (the model-based "
                "safety layer reads them; a nonlinear env gives model and schedule instead of "
                f"dynamics and constraints); {type(base).__name__} lacks {', '.join(missing)}"
            )
        space = env.action_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ModelError(f"env: expected a 1-D Box action space, got {space}")
        settings = safety_settings(
            space, lookahead=lookahead, spread=spread, solver=solver, on_failure=on_failure,
            bounded=bounded, rtol=rtol, tol=tol, fallback=fallback,
            solver_options=solver_options, warn_on_miss=warn_on_miss,
        )  # fmt: skip
        self.warn_on_miss = settings.warn_on_miss
        self.on_failure = settings.on_failure
        self.nu = int(space.shape[0])
        self._shape: tuple[int, ...] = (self.nu,)
        self.bounded = settings.bounded
        self.action_set: Box | None = settings.action_set
        options: dict[str, Any] = dict(settings.layer_options)
        if projector_options is not None:
            _check_keys("projector_options", projector_options, _PROJECTOR_KEYS)
            if not self.bounded:
                raise ConfigError("projector_options: given, but the wrapper is not bounded")
            options.update(projector_options)
        self._options: dict[str, Any] = options
        self.layer: SafetyLayer | NonlinearSafetyLayer | None = None
        self.nonlinear: NonlinearSafetyLayer | None = None
        self.safety_seconds = 0.0  # cumulative wall time of the own work in step [s]
        self.safety_calls = 0
        self._version: Any = None
        self._planned: tuple[Any, Any, int] | None = None  # (constraints, dynamics, t) planned
        self._warned = False
        if nonlinear_options is not None:
            _check_keys("nonlinear_options", nonlinear_options, _NONLINEAR_KEYS)
            if model_data is None:
                raise ConfigError(
                    "nonlinear_options: given, but the environment's model is linear "
                    "(no `model` and `schedule` on env.unwrapped)"
                )
        if model_data is not None:
            check_action_size(space, getattr(model_data[0], "nu", self.nu), "env.unwrapped.model's")
            if projector_options is not None and "metric" in projector_options:
                raise ConfigError(
                    "projector_options: 'metric' is an option of the linear layer's projection; "
                    "the nonlinear layer (an environment with `model` and `schedule`) has none"
                )
            layer_options = {**self._options, **(nonlinear_options or {})}
            if spread is None:
                layer_options.pop("spread")
            self._nonlinear_options = layer_options
            self.nonlinear = SafetyLayer.from_model(*model_data, self.action_set, **layer_options)
            return
        # Every option is checked now, by the layer itself, on the model without constraints.
        dynamics = base.dynamics  # type: ignore[attr-defined]
        probe = dynamics_probe("env.unwrapped.dynamics", dynamics)
        check_action_size(space, probe.nu, "env.unwrapped.dynamics'")
        none = LinearConstraints([], [], [], nx=probe.nx, nu=probe.nu)
        self._make_layer(probe, none, 0)

    # -- the layer -----------------------------------------------------------------------------

    def _make_layer(
        self,
        dynamics: LinearDynamics | Sequence[LinearDynamics],
        constraints: LinearConstraints,
        t0: int,
        reuse: SafetyLayer | None = None,
    ) -> SafetyLayer:
        return SafetyLayer(
            dynamics, constraints, self.action_set, t0=t0, reuse=reuse, **self._options
        )

    @property
    def plan(self) -> Any:
        """The current layer's `ADRPlan` (None before the first reset)."""
        return None if self.layer is None else self.layer.plan

    @property
    def projector(self) -> LexicographicProjector | None:
        """The current layer's one-step projector (None without bounds or before reset)."""
        return None if self.layer is None else self.layer.projector

    def _build_layer(self) -> None:
        """Plan the remaining constraints from the current step t (stage 0 = absolute t)."""
        base = self._base
        previous, self._version = self._version, getattr(base, "constraints_version", None)
        if self.nonlinear is not None:  # one layer for every episode; it forgets its plan
            if self._stale_schedule():
                self._rebuild_nonlinear()
            self.nonlinear.reset()
            self.layer = self.nonlinear
            return
        t = int(base.t)  # type: ignore[attr-defined]
        constraints: LinearConstraints = base.constraints  # type: ignore[attr-defined]
        dynamics: LinearDynamics | Sequence[LinearDynamics] = base.dynamics  # type: ignore[attr-defined]
        planned = self._planned
        if (
            self.layer is not None
            and planned is not None
            and planned[0] is constraints
            and planned[1] is dynamics
            and planned[2] == t
            and self._version == previous  # a new version: changed in place, re-plan
        ):
            return  # the same constraints from the same step (a new episode of a fixed task)
        self._planned = (constraints, dynamics, t)
        if not isinstance(dynamics, LinearDynamics):
            dynamics_probe("env.unwrapped.dynamics", dynamics)
            dynamics = list(dynamics)[t:]
        tail = constraints_tail(constraints, t)
        previous = self.layer if isinstance(self.layer, SafetyLayer) else None
        self.layer = self._make_layer(dynamics, tail, t, reuse=previous)

    def _stale_schedule(self) -> bool:
        """Whether constraints were added to the env's schedule after the nonlinear layer."""
        functions = getattr(self.nonlinear, "functions", None)
        return functions is not None and functions.version != functions.schedule.version

    def _rebuild_nonlinear(self) -> None:
        """A new nonlinear layer from the env's model and schedule (rows added since)."""
        model_data = _nonlinear_model(self._base)
        if model_data is None:  # pragma: no cover - the env was nonlinear at construction
            raise ModelError("env: the nonlinear env no longer provides model and schedule")
        self.nonlinear = SafetyLayer.from_model(
            *model_data, self.action_set, **self._nonlinear_options
        )
        self.layer = self.nonlinear

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the environment, build the layer, and report the reachable violation."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._build_layer()
        self._warned = False
        layer = self.layer
        info = dict(info)
        x = np.asarray(self._base.state, dtype=_F64)  # type: ignore[attr-defined]
        t = int(self._base.t)  # type: ignore[attr-defined]
        if layer is not None:
            _check_state(x, layer.nx)
        togo = 0.0 if layer is None else layer.violation_to_go(t, x)
        zeros = np.zeros(self.nu)
        info["policy_action"] = zeros
        info["corrected_action"] = zeros.copy()
        info.setdefault("constraint_violation", 0.0)
        info["violation_to_go"] = togo
        info["safety_status"] = "reset"
        info["adr_residual"] = 0.0
        info["qp_status"] = "inside"
        return obs, info

    # -- one step ------------------------------------------------------------------------------

    def __getstate__(self) -> dict[str, Any]:
        """The wrapper's state for `pickle` and `copy.deepcopy` (linear layers only).

        Raises:
            ModelError: the wrapper holds the nonlinear layer, whose CasADi functions do not
                pickle; wrap a copy of the environment anew instead.
        """
        if self.nonlinear is not None:
            raise ModelError(
                "ADRSafetyWrapper: a wrapper with the nonlinear layer cannot be pickled or "
                "copied (its CasADi functions do not pickle); wrap a copy of the environment "
                "anew, which starts a new episode: w = ADRSafetyWrapper("
                "copy.deepcopy(wrapper.env)); w.reset()"
            )
        return dict(self.__dict__)

    def correct(self, action: Any) -> tuple[FloatArray, Correction]:
        """What `step` would do now: the policy's action as float64 and the `Correction`."""
        layer = self.layer
        if layer is None:
            raise ResetNeededError("ADRSafetyWrapper: call reset() before step()")
        base = self._base
        if self.nonlinear is not None and self._stale_schedule():  # rows added: plan them
            self._rebuild_nonlinear()
            layer = self.nonlinear
        version = getattr(base, "constraints_version", None)
        planned = self._planned
        if version != self._version or (
            planned is not None  # a new constraints or dynamics object re-plans, version or not
            and (base.constraints is not planned[0] or base.dynamics is not planned[1])  # type: ignore[attr-defined]
        ):
            self._build_layer()
            layer = self.layer
            if layer is None:  # pragma: no cover - set by _build_layer
                raise ResetNeededError("ADRSafetyWrapper: no layer")
        # The policy's action as a new float64 array (never the caller's).
        if type(action) is np.ndarray and action.dtype.kind in "fiu":
            a = action.astype(_F64)  # always a copy
            if a.shape != self._shape:
                check_array("action", action, self._shape)  # raises the standard message
        else:
            a = check_array("action", action, self._shape, copy=True)
        x = base.state  # type: ignore[attr-defined]
        t = base.t  # type: ignore[attr-defined]
        try:
            c = layer.correct(t, x, a)
        except DimensionError:
            check_array("action", a, self._shape)  # name the action if it is the culprit
            _check_state(x, layer.nx)  # or the env's state
            check_time("env.unwrapped.t", t, -(2**62), 2**62)  # or its time
            raise
        except SolverError:
            if self.on_failure == "raise" or not isinstance(layer, SafetyLayer):
                raise
            unbounded = layer.plan.correct(t, x, a)
            violation = layer.plan.residual_to_go(t, np.asarray(x, dtype=_F64))
            return a, Correction(unbounded, "failed", violation, violation, None, True)
        if c.status == "failed" and self.on_failure == "raise" and layer is self.nonlinear:
            # The nonlinear layer reports a failed QP as a status (its last plan, in the set).
            raise SolverError(
                f"ADRSafetyWrapper: the nonlinear layer's QPs failed on every backend at t = {t} "
                f"(attempts: {list(c.attempts)}); on_failure='unbounded' executes its last plan "
                "with status 'failed' instead"
            )
        return a, c

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        """Correct `action` (never modified) and step the environment with the float64 result."""
        start = perf_counter()
        policy, c = self.correct(action)
        self.safety_calls += 1
        if (
            c.status in ("infeasible", "failed", "not converged")
            and not self._warned
            and self.warn_on_miss
        ):
            self._warn(c)
        own = perf_counter() - start
        obs, reward, terminated, truncated, info = self.env.step(c.action)
        start = perf_counter()
        info = dict(info)
        info["policy_action"] = policy
        info["corrected_action"] = c.action
        info.setdefault("constraint_violation", c.violation)
        info["violation_to_go"] = c.violation_to_go
        info["safety_status"] = c.status
        info["adr_residual"] = c.violation
        qp = QP_STATUS[c.status]
        if qp == "optimal" and c.fell_back and c.solver is not None:
            qp = f"fallback:{c.solver}"
        info["qp_status"] = qp if self.bounded else "unbounded"
        self.safety_seconds += own + (perf_counter() - start)
        return obs, reward, terminated, truncated, info

    def _warn(self, c: Correction) -> None:
        """Warn once per episode that the constraints will be missed, and by how much."""
        self._warned = True
        layer = self.layer
        base = self._base
        t = int(base.t)  # type: ignore[attr-defined]
        x = np.asarray(base.state, dtype=_F64)  # type: ignore[attr-defined]
        if not isinstance(layer, SafetyLayer):
            warnings.warn(
                f"ADRSafetyWrapper: the nonlinear layer says {c.status!r} at t={t}: predicted "
                f"residual {c.violation:.3g}, smallest reachable on its linearisation "
                f"{c.violation_to_go:.3g}. Warned once per episode",
                ConstraintMissWarning,
                stacklevel=3,
            )
            return
        free = layer.plan.residual_to_go(t, x)
        if c.status == "failed":
            cause = "a QP failed on every backend (see Correction.attempts)"
        elif self.bounded and layer is not None and free <= layer.threshold(t, x):
            cause = "the action bounds force it (reachable without them)"
        else:
            cause = "it cannot be met even without action bounds"
        warnings.warn(
            f"ADRSafetyWrapper: the constraints will be missed from t={t}: smallest reachable "
            f"violation {c.violation_to_go:.3g} (without bounds {free:.3g}); {cause}. "
            "Warned once per episode",
            ConstraintMissWarning,
            stacklevel=3,
        )


def _check_state(x: Any, nx: int) -> None:
    """Refuse an env state of the wrong shape or non-finite, naming `env.unwrapped.state`."""
    check_array("env.unwrapped.state", x, (nx,))


def _nonlinear_model(base: Any) -> tuple[Any, Any] | None:
    """(model, schedule) of an environment that exposes a nonlinear model, else None."""
    if hasattr(base, "dynamics") or not all(
        hasattr(base, name) for name in ("model", "schedule", "state", "t")
    ):
        return None
    return base.model, base.schedule


def dynamics_probe(name: str, dynamics: Any) -> LinearDynamics:
    """The first step of `dynamics` (one `LinearDynamics` or a sequence of them, one per step).

    Raises:
        ModelError: naming `name`: neither, or a sequence that is empty or holds another type.
    """
    if isinstance(dynamics, LinearDynamics):
        return dynamics
    try:
        steps = list(dynamics)
    except TypeError:
        found = type(dynamics).__name__
    else:
        other = [type(d).__name__ for d in steps if not isinstance(d, LinearDynamics)]
        if steps and not other:
            return steps[0]
        found = f"a sequence holding {other[0]}" if other else "an empty sequence"
    raise ModelError(
        f"{name}: expected LinearDynamics or a sequence of them (one per step), got {found}"
    )


def check_no_action_wrapper_below(
    env: gym.Env[Any, Any], wrapper: str = "ADRSafetyWrapper", where: str = "env"
) -> None:
    """Raise `WrapperOrderError` if an action wrapper sits between here and the base env.

    `wrapper` names the safety wrapper above `env` in the message, `where` the argument (for
    a vector env's sub-env: "env: sub-env 2").
    """
    chain: list[str] = []
    current: Any = env
    while isinstance(current, gym.Wrapper):
        chain.append(type(current).__name__)
        found = changes_actions(current)
        if found is not None:
            raise WrapperOrderError(
                f"{where}: expected no action wrapper between {wrapper} and the base "
                f"environment, found {type(current).__name__} in the chain "
                f"{' -> '.join(chain)} -> {type(current.unwrapped).__name__}; {found} and "
                f"re-break the constraints. Apply it above {wrapper} instead"
            )
        current = current.env


def safety_wrapper_in_chain(env: Any) -> bool:
    """Whether an `ADRSafetyWrapper` is in `env`'s wrapper chain (actions corrected twice)."""
    current: Any = env
    while isinstance(current, gym.Wrapper):
        if isinstance(current, ADRSafetyWrapper):
            return True
        current = current.env
    return False


def check_action_size(space: gym.spaces.Box, nu: int, source: str) -> None:
    """Raise `ModelError` if the 1-D Box `space` has not the `nu` entries of `source`'s model."""
    if int(space.shape[0]) != nu:
        raise ModelError(
            f"env: expected an action space of {source} nu = {nu} entries, got {space} "
            f"({space.shape[0]} entries)"
        )


#: Wrappers that step the base env more than once per action or reset it inside `step`; the
#: class names also catch SB3's Atari wrappers without importing them.
_MULTI_STEP = frozenset({"RepeatAction", "MaxAndSkipObservation", "Autoreset", "MaxAndSkipEnv"})


def changes_actions(wrapper: Any) -> str | None:
    """Why `wrapper` cannot sit below a safety wrapper (what it would do), or None.

    Action wrappers change the corrected action; `RepeatAction`, `MaxAndSkipObservation`
    (gymnasium), `MaxAndSkipEnv` (SB3) and `Autoreset` execute it for several steps, or reset
    the base env inside `step`, while it was planned for one step from the state read.
    """
    if isinstance(wrapper, gym.ActionWrapper):
        return "it would change the corrected action"
    if any(cls.__name__ in _MULTI_STEP for cls in type(wrapper).__mro__):
        return (
            "it steps (or resets) the base environment more than once per action, which the "
            "safety layer planned for one step"
        )
    return None


__all__ = [
    "QP_STATUS",
    "ADRSafetyWrapper",
    "SafetySettings",
    "WrapperOrderError",
    "changes_actions",
    "check_action_size",
    "check_no_action_wrapper_below",
    "dynamics_probe",
    "safety_settings",
    "safety_wrapper_in_chain",
]
