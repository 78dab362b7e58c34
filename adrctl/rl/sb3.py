"""`ADRVecEnvWrapper`: the vector safety wrapper for Stable-Baselines3 `VecEnv`s.

The only adrctl module that imports stable_baselines3. The batching, the layers and the
reading of the model data are `adrctl.rl.vector.VectorSafety`'s; this module adapts it to
SB3's `step_async`/`step_wait` protocol, its list-of-dicts `info` and its resets inside
`step_wait`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from adrctl.errors import ModelError
from adrctl.rl.vector import Reader, VectorCorrection, VectorSafety, check_sub_env, local_reader


def _remote_reader(venv: VecEnv) -> Reader:
    """A `Reader` through `get_attr`, each name first looked for with `has_attr`.

    A failed `get_attr` would end a `SubprocVecEnv`'s workers.
    """
    present: dict[str, bool] = {}

    def read(name: str, indices: Sequence[int] | None) -> list[Any]:
        if name not in present:
            present[name] = venv.has_attr(name)
        if not present[name]:
            raise AttributeError(f"a sub-env has no attribute {name!r}")
        return list(venv.get_attr(name, indices=None if indices is None else list(indices)))

    return read


class ADRVecEnvWrapper(VecEnvWrapper):
    """`ADRSafetyWrapper` for an SB3 `VecEnv`: one batched correction per step.

    Every sub-env must provide, on its `unwrapped` env, what the single wrapper reads
    (`dynamics`, `constraints`, `state`, `t`, optional `constraints_version`). Each env
    executes the single wrapper's action, with its statuses and violations (see
    `adrctl.rl.vector`). `DummyVecEnv`s are read in-process, others (`SubprocVecEnv`) through
    `get_attr`.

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
        WrapperOrderError: an action wrapper inside a `DummyVecEnv`'s sub-env.
        ModelError: the sub-envs provide no model data, or their action space is not a Box.
        ConfigError: a bad option value, or an `ADRSafetyWrapper` inside a `DummyVecEnv`'s
            sub-env.
        SolverError: an unknown backend name.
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
        base = venv.unwrapped
        if isinstance(base, DummyVecEnv) and base is venv:
            for sub in base.envs:
                check_sub_env(sub)
            read: Reader = local_reader([sub.unwrapped for sub in base.envs])
        else:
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
        infos = list(getattr(self.venv, "reset_infos", [{} for _ in range(n)]))
        self.reset_infos = []
        for i in range(n):
            info = dict(infos[i])
            info.update(self._reset_info(togo[i]))
            info.setdefault("constraint_violation", 0.0)
            self.reset_infos.append(info)
        return obs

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
            reset_infos = list(getattr(self.venv, "reset_infos", [{} for _ in infos]))
            if len(getattr(self, "reset_infos", [])) != self.num_envs:
                self.reset_infos = [{} for _ in infos]
            for i, value in zip(done, togo, strict=True):
                info = dict(reset_infos[i])
                info.update(self._reset_info(value))
                info.setdefault("constraint_violation", 0.0)
                self.reset_infos[i] = info
        return obs, rewards, dones, infos


__all__ = ["ADRVecEnvWrapper"]
