"""RL side of adrctl: the paper's environments, the ADR safety wrapper, DDPG, reward shaping.

`import adrctl.rl` registers "adrctl/KeepStraight-v0" and "adrctl/IntermediateStation-v0" with
gymnasium (26-step episodes), and the nonlinear "adrctl/PlanarQuadrotor-v0" (20 steps) and
"adrctl/CartPoleUpright-v0" (50 steps). This is the only adrctl package that imports gymnasium
and torch.
"""

from __future__ import annotations

import gymnasium as gym

from adrctl.rl.ddpg import DDPG, DDPGConfig, EpisodeStats, run_episode
from adrctl.rl.envs import IntermediateStationEnv, KeepStraightEnv, ParticleWorldEnv
from adrctl.rl.experiment import run_experiment, run_many, run_spec, run_specs
from adrctl.rl.reproduce import reproduce
from adrctl.rl.shaping import RewardShapingWrapper
from adrctl.rl.spec import RunSpec, load_spec
from adrctl.rl.vector import ADRVectorSafetyWrapper
from adrctl.rl.wrappers import ADRSafetyWrapper, WrapperOrderError

ENV_IDS = {
    "adrctl/KeepStraight-v0": "adrctl.rl.envs:KeepStraightEnv",
    "adrctl/IntermediateStation-v0": "adrctl.rl.envs:IntermediateStationEnv",
}

for _env_id, _entry_point in ENV_IDS.items():
    if _env_id not in gym.registry:
        gym.register(id=_env_id, entry_point=_entry_point, max_episode_steps=26)

#: Nonlinear tasks (they expose `model` and `schedule`): id -> (entry point, episode steps).
NONLINEAR_ENV_IDS = {
    "adrctl/PlanarQuadrotor-v0": ("adrctl.rl.envs.nonlinear:PlanarQuadrotorEnv", 20),
    "adrctl/CartPoleUpright-v0": ("adrctl.rl.envs.nonlinear:CartPoleUprightEnv", 50),
}

for _env_id, (_entry_point, _steps) in NONLINEAR_ENV_IDS.items():
    if _env_id not in gym.registry:
        gym.register(id=_env_id, entry_point=_entry_point, max_episode_steps=_steps)

__all__ = [
    "DDPG",
    "ENV_IDS",
    "NONLINEAR_ENV_IDS",
    "ADRSafetyWrapper",
    "ADRVectorSafetyWrapper",
    "DDPGConfig",
    "EpisodeStats",
    "IntermediateStationEnv",
    "KeepStraightEnv",
    "ParticleWorldEnv",
    "RewardShapingWrapper",
    "RunSpec",
    "WrapperOrderError",
    "load_spec",
    "reproduce",
    "run_episode",
    "run_experiment",
    "run_many",
    "run_spec",
    "run_specs",
]
