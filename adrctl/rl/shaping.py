"""The reward-shaping baseline of the paper (Section 6.2.2, Appendix B.2).

The station penalty r_pass (paid on the step that reaches x_12 only) is replaced by the
potential-based reward of Ng et al. (1999), `r_F,t = r_pass(s_t) − r_pass(s_{t−1})` for
t = 1…12 with `φ(s_0) = 0`, and 0 afterwards; s_t is the state after t steps. The sum of r_F
over t = 1…12 telescopes to r_pass(s_12), the original penalty: the undiscounted return is
unchanged, only its timing is.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from adrctl.errors import ModelError

Potential = Callable[[np.ndarray], float]


class RewardShapingWrapper(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Replace a reward term by its potential-based shaping `φ(s_t) − φ(s_{t−1})`, φ(s_0) = 0.

    Defaults fit `IntermediateStationEnv`: φ = `station_reward` (r_pass of the state), shaped on
    the steps t = 1…`at` (12), replacing the term `info["reward_terms"]["pass"]`. The state s_t is
    read from `env.unwrapped.state` after each step. `info` adds `"original_reward"` (the
    unshaped reward) and `"shaping_reward"` (r_F,t).

    Args:
        env: the environment; its `info["reward_terms"]` must hold `term`.
        potential: φ of an unwrapped state (float64 array); default `env.unwrapped.station_reward`.
        until: the last step t that is shaped; default `env.unwrapped.at`.
        term: the key of the reward term that the shaping replaces.

    Raises:
        ModelError: no potential or no last step given and the environment has none.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        potential: Potential | None = None,
        until: int | None = None,
        term: str = "pass",
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, potential=potential, until=until, term=term)
        gym.Wrapper.__init__(self, env)
        base = env.unwrapped
        if potential is None and not callable(getattr(base, "station_reward", None)):
            raise ModelError(
                f"potential: expected a callable, or an environment with station_reward(x); "
                f"{type(base).__name__} has none"
            )
        if until is None:
            until = getattr(base, "at", None)
        if isinstance(until, bool) or not isinstance(until, int | np.integer) or until < 1:
            raise ModelError(
                f"until: expected a step t >= 1 (or an environment with `at`), got {until!r}"
            )
        self._potential = potential
        self.until = int(until)
        self.term = term
        self._phi_prev = 0.0

    def potential(self, x: np.ndarray) -> float:
        """φ(x) of an unwrapped state."""
        if self._potential is not None:
            return float(self._potential(x))
        return float(self.env.unwrapped.station_reward(x))  # type: ignore[attr-defined]

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the environment; φ(s_0) = 0."""
        self._phi_prev = 0.0
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Step, then swap the reward term for r_F,t (t = steps taken, shaped for t <= until)."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        terms = info.get("reward_terms", {})
        if self.term not in terms:
            raise ModelError(
                f"term: expected info['reward_terms'][{self.term!r}], found keys {sorted(terms)}"
            )
        base = self.env.unwrapped
        t = int(base.t)  # type: ignore[attr-defined]
        shaping = 0.0
        if 1 <= t <= self.until:
            phi = self.potential(base.state)  # type: ignore[attr-defined]
            shaping = phi - self._phi_prev
            self._phi_prev = phi
        info = dict(info)
        info["original_reward"] = float(reward)
        info["shaping_reward"] = shaping
        return obs, float(reward) - float(terms[self.term]) + shaping, terminated, truncated, info


__all__ = ["RewardShapingWrapper"]
