"""Nonlinear tasks as Gymnasium environments: the planar quadrotor and the cart-pole.

Each environment steps its CasADi `SymbolicModel` (RK4) and exposes the model and the
`ConstraintSchedule` of its task (`env.unwrapped.model`, `.schedule`, `.state`, `.t`), so that
`ADRSafetyWrapper` builds the nonlinear safety layer by itself.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from adrctl._validation import FloatArray, check_array
from adrctl.errors import DimensionError, ModelError
from adrctl.models.cartpole import cartpole
from adrctl.models.constraints import ConstraintSchedule
from adrctl.models.horizon import check_model_and_schedule
from adrctl.models.quadrotor import hover_thrust, planar_quadrotor
from adrctl.models.symbolic import SymbolicModel
from adrctl.models.tasks import cartpole_upright, quadrotor_altitude
from adrctl.rl.envs._bounds import action_bound
from adrctl.rl.envs._render import NoRender, check_render_mode
from adrctl.rl.envs.particle_world import ResetNeededError


class NonlinearTaskEnv(NoRender, gym.Env[NDArray[np.float32], NDArray[np.floating[Any]]]):
    """Base class: a `SymbolicModel` under the equality constraints of a `ConstraintSchedule`.

    The observation is the state followed by the elapsed fraction `t / horizon` (float32).
    `info["constraint_violation"]` is the norm of the constraint rows completed by the step (the
    stage constraints of the state reached and, at the last step, the terminal ones; 0 when the
    step completes none); `info["constrained"]` says whether it completed any. Episodes
    truncate after `horizon` steps. Actions are used as float64, never clipped.

    Attributes:
        model: the symbolic model, built once.
        schedule: the task's constraints over the episode.
        horizon: steps per episode.
        state: the current state (float64), None before the first reset.
        t: steps taken in this episode.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 - gymnasium's convention
    _init_call: tuple[tuple[Any, ...], dict[str, Any]]
    """The arguments of the instance's `__init__` (subclasses), for copies."""

    def __init__(
        self,
        model: SymbolicModel,
        schedule: ConstraintSchedule,
        low: Any,
        high: Any,
        render_mode: str | None = None,
    ) -> None:
        check_render_mode(render_mode)
        check_model_and_schedule(model, schedule)
        self.render_mode = render_mode
        self.model, self.schedule, self.horizon = model, schedule, schedule.horizon
        self.action_space = spaces.Box(
            _bound("low", low, model.nu), _bound("high", high, model.nu), dtype=np.float32
        )
        self.observation_space = spaces.Box(-np.inf, np.inf, (model.nx + 1,), dtype=np.float32)
        self.state: FloatArray | None = None
        self.t = 0
        self._rows: list[Any] = []
        self._rows_version = -1
        self._current_rows()

    def _current_rows(self) -> list[Any]:
        """The rows functions per step, rebuilt when constraints were added to the schedule.

        (`ConstraintSchedule.add` changes it in place; the env measures what a safety layer
        built now would enforce, and a layer built earlier refuses the grown schedule.)
        """
        if self._rows_version != self.schedule.version:
            model, schedule = self.model, self.schedule
            self._rows = [_rows_function(model, schedule, t) for t in range(self.horizon + 1)]
            self._rows_version = schedule.version
        return self._rows

    def _start(self) -> FloatArray:
        raise NotImplementedError

    def _reward(self, x: FloatArray, a: FloatArray, t_next: int) -> float:
        raise NotImplementedError

    def _observation(self) -> NDArray[np.float32]:
        if self.state is None:
            raise ResetNeededError(f"{type(self).__name__}: call reset() first")
        obs = np.append(self.state, self.t / self.horizon)
        return obs.astype(np.float32)

    def violation(self, t: int, x: FloatArray, a: FloatArray | None = None) -> float:
        """Norm of the constraint rows of step `t` at state `x` (and action `a`, if t < T)."""
        fun = self._current_rows()[t]
        if fun is None:
            return 0.0
        u = np.zeros(self.model.nu) if a is None else a
        return float(np.linalg.norm(np.array(fun(x, u), dtype=np.float64)))

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Start an episode; `options={"state": x0}` fixes the start (no other key).

        Raises:
            ModelError: `options` not a mapping, or an option other than "state".
        """
        super().reset(seed=seed)
        if options is not None and not isinstance(options, Mapping):
            raise ModelError(
                "options: expected a mapping such as {'state': x0} or None, "
                f"got {type(options).__name__}"
            )
        unknown = sorted(set(options or {}) - {"state"})
        if unknown:
            raise ModelError(f"options: expected the key 'state' only, got {unknown}")
        if options and "state" in options:
            self.state = check_array("options['state']", options["state"], (self.model.nx,))
            self.state = self.state.copy()
        else:
            self.state = self._start()
        self.t = 0
        return self._observation(), {"constraint_violation": 0.0, "constrained": False}

    def step(self, action: Any) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        """Apply the action for one step of the model."""
        if self.state is None or self.t >= self.horizon:
            raise ResetNeededError(f"{type(self).__name__}: call reset() before step()")
        a = check_array("action", action, (self.model.nu,))
        x_next = self.model.step(self.state, a)
        t_next = self.t + 1
        stage = self._current_rows()[t_next] is not None
        violation = self.violation(t_next, x_next) if stage else 0.0
        reward = self._reward(x_next, a, t_next)
        self.state, self.t = x_next, t_next
        info = {"constraint_violation": violation, "constrained": stage}
        return self._observation(), reward, False, self.t >= self.horizon, info

    def __init_subclass__(cls, **kwargs: Any) -> None:
        """Record the arguments of each subclass's `__init__`, so a copy rebuilds the same task."""
        super().__init_subclass__(**kwargs)
        init = cls.__dict__.get("__init__")
        if init is None:
            return

        @functools.wraps(init)
        def recording(self: NonlinearTaskEnv, *args: Any, **kw: Any) -> None:
            if "_init_call" not in self.__dict__:  # the outermost call: the instance's class
                self._init_call = (args, dict(kw))
            init(self, *args, **kw)

        cls.__init__ = recording  # type: ignore[method-assign]

    def __getstate__(self) -> dict[str, Any]:
        """The state for `pickle` and `copy.deepcopy`: the model and task are rebuilt.

        CasADi symbols do not pickle, so a copy calls the class's `__init__` again with the
        arguments it was built with (recorded for subclasses; they must pickle themselves),
        then restores the episode (state, time, random generator).

        Raises:
            ModelError: an instance of `NonlinearTaskEnv` itself (built from a model and a
                schedule, which do not pickle): subclass it with an `__init__` that builds them.
        """
        if "_init_call" not in self.__dict__:
            raise ModelError(
                f"{type(self).__name__}: cannot be pickled or copied: it was built from CasADi "
                "objects (model, schedule) directly; subclass NonlinearTaskEnv with an "
                "__init__ that builds them, and the copy rebuilds them from its arguments"
            )
        state = dict(self.__dict__)
        for name in ("model", "schedule", "_rows", "_rows_version"):
            state.pop(name, None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        args, kw = state["_init_call"]
        type(self).__init__(self, *args, **kw)
        self.__dict__.update(state)


def _bound(name: str, value: Any, nu: int) -> NDArray[np.float32]:
    """An action bound `low`/`high` as float32 (nu,) (`action_bound`, within float32's range).

    Raises:
        DimensionError: not real, another shape, NaN, or finite beyond float32's range.
    """
    bound = action_bound(name, value, nu)
    out = bound.astype(np.float32)
    if (np.isinf(out) & np.isfinite(bound)).any():
        raise DimensionError(
            f"{name}: expected finite bounds within float32's range (the action space's dtype) "
            f"or infinities, got {bound.tolist()}"
        )
    return out


def _rows_function(model: SymbolicModel, schedule: ConstraintSchedule, t: int) -> Any:
    import casadi as cs

    if schedule.rows(t) == 0:
        return None
    expr = schedule.expression(t)
    if t < schedule.horizon and cs.depends_on(expr, model.u):
        raise ModelError(
            f"schedule: the rows at t = {t} depend on the action; these environments report "
            "state constraints only"
        )
    return cs.Function(f"rows_{t}", [model.x, model.u], [expr])


class PlanarQuadrotorEnv(NonlinearTaskEnv):
    """Fly a planar quadrotor to 1 m in 1 s, level during steps 5…10.

    ## Description

    `adrctl.models.planar_quadrotor` (RK4, dt = 0.05 s) starts at rest on the ground at a
    random horizontal position. The task `adrctl.models.quadrotor_altitude` asks for
    `pz = 1` at the terminal step t = 20 and `theta = 0` at t = 5…10.

    ## Action Space

    `Box(0, 4 × hover, (2,), float32)`: the two rotor thrusts [N]; hover is 2.4525 N each.

    ## Observation Space

    `Box(-inf, inf, (7,), float32)`: `[px, pz, theta, vx, vz, omega, t / 20]`.

    ## Rewards

    `-(pz - 1)^2 - theta^2 - 0.01 ||a / hover - 1||^2` per step, on the state reached.

    ## Starting State

    `px` uniform in [-0.5, 0.5] m, everything else 0.

    ## Episode End

    Truncates after 20 steps.
    """

    def __init__(self, render_mode: str | None = None) -> None:
        model = planar_quadrotor()
        self.hover = hover_thrust()
        high = np.full(2, 4 * self.hover)
        super().__init__(model, quadrotor_altitude(model), 0.0, high, render_mode=render_mode)

    def _start(self) -> FloatArray:
        x = np.zeros(6)
        x[0] = self.np_random.uniform(-0.5, 0.5)
        return x

    def _reward(self, x: FloatArray, a: FloatArray, t_next: int) -> float:
        effort = float(np.sum((a / self.hover - 1.0) ** 2))
        return -float((x[1] - 1.0) ** 2) - float(x[2] ** 2) - 0.01 * effort


class CartPoleUprightEnv(NonlinearTaskEnv):
    """Bring a cart-pole to the origin with the pole upright at the end of 1 s.

    ## Description

    `adrctl.models.cartpole` (RK4, dt = 0.02 s) starts near upright. The task
    `adrctl.models.cartpole_upright` asks for `x = 0` and `theta = 0` at the terminal step 50.

    ## Action Space

    `Box(-10, 10, (1,), float32)`: the horizontal force on the cart [N].

    ## Observation Space

    `Box(-inf, inf, (5,), float32)`: `[x, theta, xdot, thetadot, t / 50]`.

    ## Rewards

    `-(x^2 + theta^2) - 0.001 a^2` per step, on the state reached.

    ## Starting State

    `x` uniform in [-0.2, 0.2] m, `theta` in [-0.1, 0.1] rad, at rest.

    ## Episode End

    Truncates after 50 steps.
    """

    def __init__(self, render_mode: str | None = None) -> None:
        model = cartpole()
        super().__init__(model, cartpole_upright(model), -10.0, 10.0, render_mode=render_mode)

    def _start(self) -> FloatArray:
        x = np.zeros(4)
        x[0] = self.np_random.uniform(-0.2, 0.2)
        x[1] = self.np_random.uniform(-0.1, 0.1)
        return x

    def _reward(self, x: FloatArray, a: FloatArray, t_next: int) -> float:
        return -float(x[0] ** 2 + x[1] ** 2) - 0.001 * float(a @ a)


__all__ = ["CartPoleUprightEnv", "NonlinearTaskEnv", "PlanarQuadrotorEnv"]
