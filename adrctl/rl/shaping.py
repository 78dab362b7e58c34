"""Potential-based reward shaping, and the paper's baseline (Section 6.2.2, Appendix B.2).

On the intermediate-station task the env declares its shaping (see `RewardShapingWrapper`):

The station penalty r_pass (paid on the step that reaches x_12 only) is replaced by the
potential-based reward in the paper's form (after Ng et al., 1999, without their discount),
`r_F,t = r_pass(s_t) − r_pass(s_{t−1})` for t = 1…12 with `φ(s_0) = 0`, and 0 afterwards;
s_t is the state after t steps. The sum of r_F over t = 1…12 telescopes to r_pass(s_12), the
original penalty: the undiscounted return is unchanged, only its timing is. The discounted
return DDPG optimises (γ = 0.95) is not: on one station episode the discounted sum of r_F was
-10,008 against -6,125 for the discounted r_pass it replaces.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from adrctl.errors import ModelError

Potential = Callable[[np.ndarray], float]


class RewardShapingWrapper(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Potential-based shaping `φ(s_t) − φ(s_{t−1})`, φ(s_0) = 0, optionally replacing a term.

    The potential φ is `potential` when given, else the environment's declared one: an env
    declares shaping by providing, on `env.unwrapped`,

    - ``shaping_potential(x) -> float``: φ of a state (float64 array) [reward units];
    - ``shaping_until`` (optional int): the last step t that is shaped (default: every step);
    - ``shaping_term`` (optional str): the key of ``info["reward_terms"]`` that the shaping
      replaces (default: none, the shaping is added to the reward).

    This is the paper's form (Appendix B.2): undiscounted differences, φ(s_0) = 0, no reset of
    φ at termination. Over an episode it sums to φ of the last shaped state. It is not Ng et
    al.'s policy-invariant `γ φ(s') − φ(s)` for a learner that discounts (γ < 1, DDPG's 0.95):
    added to a reward, it can change which policy is optimal (the first step's φ(s_1) alone,
    say, weighs more than later ones).

    `IntermediateStationEnv` declares φ = r_pass of the state, until = 12 (the station step)
    and the term "pass": the paper's baseline. The state s_t is read from
    `env.unwrapped.state` after each step, t from `env.unwrapped.t`. `info` adds
    `"original_reward"` (the unshaped reward) and `"shaping_reward"` (r_F,t).

    Args:
        env: the environment.
        potential: φ of an unwrapped state; default `env.unwrapped.shaping_potential`.
        until: the last step t that is shaped; default `env.unwrapped.shaping_until`, else
            no limit.
        term: the reward term replaced; default `env.unwrapped.shaping_term`, else none.

    Raises:
        ModelError: no potential given and the environment declares none; a bad `until`.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        potential: Potential | None = None,
        until: int | None = None,
        term: str | None = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, potential=potential, until=until, term=term)
        gym.Wrapper.__init__(self, env)
        base = env.unwrapped
        if potential is None:
            declared = getattr(base, "shaping_potential", None)
            if not callable(declared):
                raise ModelError(
                    "potential: expected a callable φ(x), or an environment that declares "
                    f"shaping_potential(x); {type(base).__name__} declares none"
                )
            potential = declared
        if until is None:
            until = getattr(base, "shaping_until", None)
        if until is not None and (
            isinstance(until, bool) or not isinstance(until, int | np.integer) or until < 1
        ):
            raise ModelError(f"until: expected a step t >= 1 or None, got {until!r}")
        if term is None:
            term = getattr(base, "shaping_term", None)
        self._potential: Potential = potential
        self.until = None if until is None else int(until)
        self.term = term
        self._phi_prev = 0.0

    def potential(self, x: np.ndarray) -> float:
        """φ(x) of an unwrapped state."""
        return float(self._potential(x))

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the environment; φ(s_0) = 0."""
        self._phi_prev = 0.0
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Step, then swap the reward term for r_F,t (t = steps taken, shaped for t <= until)."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        replaced = 0.0
        if self.term is not None:
            terms = info.get("reward_terms", {})
            if self.term not in terms:
                raise ModelError(
                    f"term: expected info['reward_terms'][{self.term!r}], "
                    f"found keys {sorted(terms)}"
                )
            replaced = float(terms[self.term])
        base = self.env.unwrapped
        t = int(base.t)  # type: ignore[attr-defined]
        shaping = 0.0
        if t >= 1 and (self.until is None or t <= self.until):
            phi = self.potential(base.state)  # type: ignore[attr-defined]
            shaping = phi - self._phi_prev
            self._phi_prev = phi
        info = dict(info)
        info["original_reward"] = float(reward)
        info["shaping_reward"] = shaping
        return obs, float(reward) - replaced + shaping, terminated, truncated, info


__all__ = ["RewardShapingWrapper"]
