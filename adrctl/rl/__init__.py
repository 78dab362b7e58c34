"""RL side of adrctl: the paper's environments, the ADR safety wrapper, DDPG, reward shaping.

`import adrctl.rl` registers "adrctl/KeepStraight-v0" and "adrctl/IntermediateStation-v0" with
gymnasium (26-step episodes). This is the only adrctl package that imports gymnasium and torch.
"""

from __future__ import annotations

import gymnasium as gym

from adrctl.rl.ddpg import DDPG, DDPGConfig, EpisodeStats, run_episode
from adrctl.rl.envs import IntermediateStationEnv, KeepStraightEnv, ParticleWorldEnv
from adrctl.rl.experiment import run_experiment, run_many, run_spec, run_specs
from adrctl.rl.reproduce import reproduce
from adrctl.rl.shaping import RewardShapingWrapper
from adrctl.rl.spec import RunSpec, load_spec
from adrctl.rl.wrappers import ADRSafetyWrapper, WrapperOrderError

ENV_IDS = {
    "adrctl/KeepStraight-v0": "adrctl.rl.envs:KeepStraightEnv",
    "adrctl/IntermediateStation-v0": "adrctl.rl.envs:IntermediateStationEnv",
}

for _env_id, _entry_point in ENV_IDS.items():
    if _env_id not in gym.registry:
        gym.register(id=_env_id, entry_point=_entry_point, max_episode_steps=26)

__all__ = [
    "DDPG",
    "ENV_IDS",
    "ADRSafetyWrapper",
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
