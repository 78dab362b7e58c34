"""Interop: Stable-Baselines3 TD3 trains on adrctl/KeepStraight-v0 inside ADRSafetyWrapper.

The safety layer is an ordinary Gymnasium wrapper, so any RL library can use it unchanged:
SB3 wraps it in its own Monitor and DummyVecEnv, and a callback reads the per-step
`info["constraint_violation"]` of every environment step, exploration included.

Note on the replay buffer: SB3 stores the *raw policy action* (its rescaled [-1, 1] version)
in the replay buffer, not the executed (corrected) one it never sees. For TD3 the safety layer
is then part of the environment: the critic learns Q(s, a_policy) of the corrected dynamics,
which is a consistent MDP. `adrctl.rl.DDPG` stores the executed action by default instead
(`info["corrected_action"]`), which is what the paper's DDPG+ADR does.

Run: `python examples/sb3_td3_keep_straight.py [--quick] [--steps N] [--seed S]`. It prints
"expected vs found" check lines and exits with status 1 if a check fails.
"""

from __future__ import annotations

import argparse
import sys
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import NormalActionNoise

import adrctl.rl  # noqa: F401  (registers adrctl/KeepStraight-v0)
from adrctl.rl import ADRSafetyWrapper

TOL = 1e-12


class ViolationLogger(BaseCallback):
    """Collect the constraint violation of every constrained environment step from the infos."""

    def __init__(self) -> None:
        super().__init__()
        self.violations: list[float] = []
        self.corrections: list[float] = []
        self.steps = 0
        self.episode_returns: list[float] = []

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            self.steps += 1
            if info["constrained"]:
                self.violations.append(info["constraint_violation"])
                self.corrections.append(
                    float(np.linalg.norm(info["corrected_action"] - info["policy_action"]))
                )
            if "episode" in info:  # added by SB3's Monitor at the end of an episode
                self.episode_returns.append(float(info["episode"]["r"]))
        return True


def check(label: str, expected: str, found: str, ok: bool) -> bool:
    """Print one "expected vs found" line; return `ok`."""
    print(f"{label}: expected {expected}, found {found} [{'ok' if ok else 'FAILED'}]")
    return ok


def main(argv: list[str] | None = None) -> int:
    """Train, then report the violation seen during training and of the learned policy."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a short run (400 steps)")
    parser.add_argument("--steps", type=int, default=20_000, help="training steps")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    steps = 400 if args.quick else args.steps
    torch.set_num_threads(1)  # tiny networks: one thread is fastest and leaves a core free

    env = ADRSafetyWrapper(gym.make("adrctl/KeepStraight-v0"))
    noise = NormalActionNoise(mean=np.zeros(5), sigma=np.full(5, 0.1))
    model = TD3(
        "MlpPolicy",
        env,
        learning_starts=min(1000, steps // 4),
        action_noise=noise,
        seed=args.seed,
        device="cpu",
        policy_kwargs={"net_arch": [64, 64]},
    )
    logger = ViolationLogger()
    start = time.perf_counter()
    model.learn(total_timesteps=steps, callback=logger)
    elapsed = time.perf_counter() - start

    # The learned policy, deterministic, on fresh episodes.
    eval_env = ADRSafetyWrapper(gym.make("adrctl/KeepStraight-v0"))
    eval_violations, eval_returns = [], []
    for ep in range(5):
        obs, _ = eval_env.reset(seed=10_000 + ep)
        done, ret = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = eval_env.step(action)
            ret += float(reward)
            if info["constrained"]:
                eval_violations.append(info["constraint_violation"])
            done = terminated or truncated
        eval_returns.append(ret)

    episodes = len(logger.episode_returns)
    print(
        f"TD3 on adrctl/KeepStraight-v0 + ADRSafetyWrapper: {logger.steps} steps, "
        f"{episodes} episodes, {elapsed:.1f} s ({logger.steps / elapsed:.0f} steps/s)"
    )
    if episodes:
        first = np.mean(logger.episode_returns[: max(1, episodes // 10)])
        last = np.mean(logger.episode_returns[-max(1, episodes // 10) :])
        print(f"training return: first episodes {first:.1f}, last episodes {last:.1f}")
    print(f"learned policy return (5 episodes): {np.mean(eval_returns):.1f}")
    print(
        f"mean |corrected - policy| action at constrained steps: {np.mean(logger.corrections):.3g}"
    )
    worst = max(logger.violations)
    worst_eval = max(eval_violations)
    ok = all(
        [
            check(
                "constrained steps during training",
                "5 per 26-step episode",
                f"{len(logger.violations)} in {logger.steps} steps",
                len(logger.violations) == 5 * (logger.steps // 26) + min(5, logger.steps % 26),
            ),
            check(
                "worst violation at constrained steps during training",
                f"<= {TOL:g}",
                f"{worst:.3g}",
                worst <= TOL,
            ),
            check(
                "worst violation of the learned policy",
                f"<= {TOL:g}",
                f"{worst_eval:.3g}",
                worst_eval <= TOL,
            ),
        ]
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
