"""`ADRVecEnvWrapper`: the vector safety wrapper for Stable-Baselines3 `VecEnv`s.

The only adrctl module that imports stable_baselines3. The batching, the layers and the
reading of the model data are `adrctl.rl.vector.VectorSafety`'s; this module adapts it to
SB3's `step_async`/`step_wait` protocol, its list-of-dicts `info` and its resets inside
`step_wait`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, VecCheckNan, VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

from adrctl.errors import ConfigError, ModelError, WrapperOrderError
from adrctl.rl.vector import (
    READ_NAMES,
    Reader,
    RemoteReader,
    VectorCorrection,
    VectorSafety,
    check_sub_env,
    local_reader,
    shadow_message,
    shadowing_wrapper,
)
from adrctl.rl.wrappers import ADRSafetyWrapper, changes_actions

#: SB3 wrappers that override `step_async` without changing the actions.
_ACTION_NEUTRAL: tuple[type[VecEnvWrapper], ...] = (VecCheckNan,)


class _Probe(type):
    """Metaclass of the chain probes: `isinstance(wrapper, probe)` runs the probe's test.

    SB3's `env_is_wrapped(cls)` walks each sub-env's wrapper chain with `isinstance(w, cls)`,
    in the worker process for a `SubprocVecEnv` (the class travels by reference), so a probe
    class checks every wrapper of every sub-env where it lives.
    """

    def __instancecheck__(cls, obj: Any) -> bool:
        return bool(cls.test(obj))  # type: ignore[attr-defined]


class _ActionWrapperProbe(metaclass=_Probe):
    """A gymnasium action wrapper in the chain, or one that repeats actions (`changes_actions`)."""

    @staticmethod
    def test(wrapper: Any) -> bool:
        return changes_actions(wrapper) is not None


class _SafetyWrapperProbe(metaclass=_Probe):
    """An `ADRSafetyWrapper` in the chain (every action would be corrected twice)."""

    @staticmethod
    def test(wrapper: Any) -> bool:
        return isinstance(wrapper, ADRSafetyWrapper)


class _ShadowProbe(metaclass=_Probe):
    """A wrapper that defines an attribute the safety layer reads (hiding the base env's)."""

    @staticmethod
    def test(wrapper: Any) -> bool:
        return isinstance(wrapper, gym.Wrapper) and shadowing_wrapper(wrapper) is not None


def _remote_reader(venv: VecEnv) -> RemoteReader:
    """A `RemoteReader` of an SB3 VecEnv (`get_attr` takes indices)."""

    def get(name: str, indices: Sequence[int] | None) -> list[Any]:
        return list(venv.get_attr(name, indices=None if indices is None else list(indices)))

    return RemoteReader(lambda name: venv.env_method("has_wrapper_attr", name), get, partial=True)


def _check_chain(venv: VecEnv) -> None:
    """Refuse VecEnv wrappers below ours that may change actions (they override `step_async`).

    Raises:
        WrapperOrderError: naming the wrapper.
    """
    current: Any = venv
    while isinstance(current, VecEnvWrapper):
        own = type(current).step_async is not VecEnvWrapper.step_async
        if own and not isinstance(current, _ACTION_NEUTRAL):
            raise WrapperOrderError(
                f"venv: expected no VecEnvWrapper below ADRVecEnvWrapper that handles the "
                f"actions (overrides step_async), found {type(current).__name__}; it could "
                "change the corrected actions. Apply it above ADRVecEnvWrapper instead"
            )
        current = current.venv


def _check_remote_sub_envs(venv: VecEnv) -> None:
    """The checks of `check_sub_env` and `check_remote_sub_env`, through `env_is_wrapped`."""
    checks: tuple[tuple[type, Callable[[int], Exception]], ...] = (
        (_ActionWrapperProbe, lambda i: WrapperOrderError(
            f"venv: sub-env {i}: an action wrapper in its chain would change the corrected "
            "actions, or a wrapper repeats them (RepeatAction, MaxAndSkip*, Autoreset); apply "
            "it above ADRVecEnvWrapper instead")),
        (_SafetyWrapperProbe, lambda i: ConfigError(
            f"venv: sub-env {i}: expected no ADRSafetyWrapper in its chain (the vector wrapper "
            "corrects every action itself); wrap the vector env or its sub-envs, not both")),
        (_ShadowProbe, lambda i: ModelError(
            shadow_message(i, "a wrapper in its chain defines one of them"))),
    )  # fmt: skip
    for probe, error in checks:
        hits = [i for i, v in enumerate(venv.env_is_wrapped(probe)) if v]
        if hits:
            raise error(hits[0])


def _check_action_spaces(venv: VecEnv, spaces: Sequence[Any]) -> None:
    """Every sub-env's action space must be the VecEnv's (one set of bounds for all rows)."""
    for i, space in enumerate(spaces):
        if space != venv.action_space:
            raise ModelError(
                f"venv: expected every sub-env to have the VecEnv's action space "
                f"{venv.action_space}, sub-env {i} has {space}"
            )


class ADRVecEnvWrapper(VecEnvWrapper):
    """`ADRSafetyWrapper` for an SB3 `VecEnv`: one batched correction per step.

    Every sub-env must provide, on its `unwrapped` env, what the single wrapper reads
    (`dynamics`, `constraints`, `state`, `t`, optional `constraints_version`). Each env
    executes the single wrapper's action, with its statuses and violations (see
    `adrctl.rl.vector`). A `DummyVecEnv` (also behind `VecEnvWrapper`s such as `VecNormalize`)
    is read in-process on the sub-envs' `unwrapped` objects, others (`SubprocVecEnv`) through
    `get_attr`. The sub-envs' chains are checked in their own processes (`env_is_wrapped`
    with probe classes): no action wrapper, no `ADRSafetyWrapper`, and, where `get_attr`
    reads, no wrapper that defines a read attribute. Every sub-env must have the VecEnv's
    action space (one set of bounds for all rows).

    Each step's `infos[i]` gets the single wrapper's keys: `policy_action`, `corrected_action`
    (float64, shape (nu,)), `constraint_violation` (the env's own value where it reports one),
    `violation_to_go`, `safety_status`, `adr_residual`, `qp_status`. An env that ends its
    episode is reset inside `step_wait` (SB3's convention): its step info is the terminal
    step's, and `reset_infos[i]` gets the single wrapper's reset keys (status "reset").

    Args:
        venv: the SB3 `VecEnv`, with no action-transforming wrapper below this one.
        lookahead, spread, solver, on_failure, bounded, rtol, tol, fallback, solver_options,
            warn_on_miss: as `ADRSafetyWrapper`.

    Attributes:
        safety: the `VectorSafety` engine (its `layers`, `safety_seconds`, ...).

    Raises:
        WrapperOrderError: an action wrapper inside a sub-env, or a `VecEnvWrapper` below
            this one that overrides `step_async` (it could change the actions; SB3's
            `VecCheckNan` is allowed).
        ModelError: the sub-envs provide no model data, their action spaces differ or are
            not a Box, or a wrapper that hides a read attribute from `get_attr` (other
            processes).
        ConfigError: a bad option value, or an `ADRSafetyWrapper` inside a sub-env.
        SolverError: an unknown backend name.
        DimensionError: at a step, a non-finite action or state, or a sub-env time `t` that
            is not an integer (naming the sub-env).
    """

    def __init__(
        self,
        venv: VecEnv,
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
        warn_on_miss: bool = True,
    ) -> None:
        if not isinstance(venv, VecEnv):
            raise ModelError(f"venv: expected an SB3 VecEnv, got {type(venv).__name__}")
        super().__init__(venv)
        _check_chain(venv)
        base = venv.unwrapped
        if isinstance(base, DummyVecEnv):  # in this process: read on `unwrapped`
            for i, sub in enumerate(base.envs):
                check_sub_env(sub, i, "ADRVecEnvWrapper", "venv")
            _check_action_spaces(venv, [sub.action_space for sub in base.envs])
            read: Reader = local_reader([sub.unwrapped for sub in base.envs])
        else:
            _check_remote_sub_envs(venv)
            _check_action_spaces(venv, venv.get_attr("action_space"))
            read = _remote_reader(venv)
        self.safety = VectorSafety(
            venv.num_envs, venv.action_space, read, lookahead=lookahead, spread=spread,
            solver=solver, on_failure=on_failure, bounded=bounded, rtol=rtol, tol=tol,
            fallback=fallback, solver_options=solver_options, warn_on_miss=warn_on_miss,
        )  # fmt: skip
        self._correction: VectorCorrection | None = None

    @property
    def safety_seconds(self) -> float:
        """Cumulative wall time inside the wrapper's own work (reads, builds, corrections) [s]."""
        return self.safety.safety_seconds

    def _reset_info(self, togo: float) -> dict[str, Any]:
        nu = self.safety.nu
        return {
            "policy_action": np.zeros(nu),
            "corrected_action": np.zeros(nu),
            "violation_to_go": togo,
            "safety_status": "reset",
            "adr_residual": 0.0,
            "qp_status": "inside",
        }

    def reset(self) -> VecEnvObs:
        """Reset every env, build their layers, and add the reset keys to `reset_infos`."""
        obs = self.venv.reset()
        n = self.num_envs
        _, togo = self.safety.after_reset(list(range(n)))
        infos = list(getattr(self.venv.unwrapped, "reset_infos", [{} for _ in range(n)]))
        self.reset_infos = []
        for i in range(n):
            info = dict(infos[i])
            info.update(self._reset_info(togo[i]))
            info.setdefault("constraint_violation", 0.0)
            self.reset_infos.append(info)
        return obs

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """SB3's `set_attr`, except for the names the safety layer reads, on wrapped sub-envs.

        SB3 sets the attribute on each sub-env's outermost wrapper, while the layer reads
        `state`, `t`, `dynamics`, `constraints` and `constraints_version` from the base env:
        in other processes the wrapper's copy would then hide the base env's value from every
        later read. Change them on the base env (e.g. through `env_method`).
        """
        if attr_name in READ_NAMES and any(self.venv.env_is_wrapped(gym.Wrapper, indices)):
            raise ModelError(
                f"set_attr: {attr_name!r} is read by the safety layer from each sub-env's base "
                "env; set_attr would put a copy on the sub-env's outermost wrapper, ignored here "
                "and hiding the base env's value in other processes. Change it on the base env "
                "(a method called through env_method)"
            )
        self.venv.set_attr(attr_name, value, indices)

    def step_async(self, actions: np.ndarray) -> None:
        """Correct `actions` (never modified) and send the float64 result to the envs."""
        self._correction = c = self.safety.correct(actions)
        self.venv.step_async(c.corrected_action)

    def step_wait(self) -> VecEnvStepReturn:
        """Wait for the envs; add the safety keys to each info, the reset ones where done."""
        c = self._correction
        if c is None:
            raise ModelError("step_wait: call step_async first")
        obs, rewards, dones, infos = self.venv.step_wait()
        self._correction = None
        infos = list(infos)
        for i, info in enumerate(infos):
            info["policy_action"] = c.policy_action[i].copy()
            info["corrected_action"] = c.corrected_action[i].copy()
            info.setdefault("constraint_violation", float(c.violation[i]))
            info["violation_to_go"] = float(c.violation_to_go[i])
            info["safety_status"] = c.status[i]
            info["adr_residual"] = float(c.violation[i])
            info["qp_status"] = c.qp_status[i]
        done = np.flatnonzero(dones).tolist()
        if done:
            _, togo = self.safety.after_reset(done)
            # the vec env's own: SB3's VecEnvWrappers (VecMonitor, ...) never update theirs
            reset_infos = list(getattr(self.venv.unwrapped, "reset_infos", [{} for _ in infos]))
            if len(getattr(self, "reset_infos", [])) != self.num_envs:
                self.reset_infos = [{} for _ in infos]
            for i, value in zip(done, togo, strict=True):
                info = dict(reset_infos[i])
                info.update(self._reset_info(value))
                info.setdefault("constraint_violation", 0.0)
                self.reset_infos[i] = info
        return obs, rewards, dones, infos


__all__ = ["ADRVecEnvWrapper"]
