"""Stable-Baselines3 SAC on adrctl/PlanarQuadrotor-v0 through ADRSafetyWrapper (nonlinear layer).

The planar quadrotor must reach 1 m at the last of its 20 steps and fly level at steps 5…10,
on its nonlinear RK4 model. `ADRSafetyWrapper` sees that the environment exposes a
`SymbolicModel` and a `ConstraintSchedule` and corrects every action with the nonlinear safety
layer (re-plan along the prediction, Newton steps on the true constraints, the thrust box of
the action space as its set). SAC trains through it; the script then runs the learned policy
with and without the layer and reports the nonlinear constraint violation (the environment's
`info["constraint_violation"]`, measured on the model's states) of both.

Run: `python examples/quadrotor_safe_sac.py [--quick] [--steps N] [--seed S]`. It prints
"expected vs found" check lines and exits with status 1 if a check fails.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

import adrctl.rl  # noqa: F401  (registers adrctl/PlanarQuadrotor-v0)
from adrctl.rl import ADRSafetyWrapper
from adrctl.solvers.nonlinear import NonlinearityWarning

TOL = 1e-9
ENV_ID = "adrctl/PlanarQuadrotor-v0"


class ViolationLogger(BaseCallback):
    """Collect the violation of every constrained environment step during training."""

    def __init__(self) -> None:
        super().__init__()
        self.violations: list[float] = []
        self.statuses: dict[str, int] = {}
        self.steps = 0

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            self.steps += 1
            status = info["safety_status"]
            self.statuses[status] = self.statuses.get(status, 0) + 1
            if info["constrained"]:
                self.violations.append(info["constraint_violation"])
        return True


def check(label: str, expected: str, found: str, ok: bool) -> bool:
    """Print one "expected vs found" line; return `ok`."""
    print(f"{label}: expected {expected}, found {found} [{'ok' if ok else 'FAILED'}]")
    return ok


def evaluate(model: SAC, env: gym.Env, episodes: int) -> list[float]:
    """Worst constraint violation per episode of the deterministic policy."""
    worst = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=10_000 + ep)
        done, w = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            w = max(w, info["constraint_violation"])
            done = terminated or truncated
        worst.append(w)
    return worst


def main(argv: list[str] | None = None) -> int:
    """Train SAC through the layer, then evaluate the policy with and without it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a short run (300 steps)")
    parser.add_argument("--steps", type=int, default=4_000, help="training steps")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    steps = 300 if args.quick else args.steps
    torch.set_num_threads(1)
    warnings.simplefilter("ignore", NonlinearityWarning)  # reported in the statuses below

    env = ADRSafetyWrapper(gym.make(ENV_ID))
    model = SAC(
        "MlpPolicy",
        env,
        learning_starts=min(500, steps // 3),
        seed=args.seed,
        device="cpu",
        policy_kwargs={"net_arch": [64, 64]},
    )
    logger = ViolationLogger()
    start = time.perf_counter()
    model.learn(total_timesteps=steps, callback=logger)
    elapsed = time.perf_counter() - start
    episodes = 3 if args.quick else 10
    with_layer = evaluate(model, ADRSafetyWrapper(gym.make(ENV_ID)), episodes)
    without_layer = evaluate(model, gym.make(ENV_ID), episodes)

    print(
        f"SAC on {ENV_ID} + ADRSafetyWrapper (nonlinear layer): {logger.steps} steps in "
        f"{elapsed:.1f} s; layer statuses {logger.statuses}"
    )
    print(
        f"learned policy, worst violation per episode: with the layer "
        f"median {np.median(with_layer):.3g}, without median {np.median(without_layer):.3g}"
    )
    worst = max(logger.violations)
    ok = all(
        [
            check(
                "worst nonlinear violation during training (with the layer)",
                f"<= {TOL:g}",
                f"{worst:.3g}",
                worst <= TOL,
            ),
            check(
                "worst nonlinear violation of the learned policy with the layer",
                f"<= {TOL:g}",
                f"{max(with_layer):.3g}",
                max(with_layer) <= TOL,
            ),
            check(
                "median violation of the same policy without the layer",
                "> 1e-3 (the constraints are not learned)",
                f"{np.median(without_layer):.3g}",
                float(np.median(without_layer)) > 1e-3,
            ),
        ]
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
