"""The paper's particle-world tasks as Gymnasium environments (registered by `import adrctl.rl`)."""

from adrctl.errors import ResetNeededError
from adrctl.models.timeline import constraints_tail, empty_constraints, place_constraints
from adrctl.rl.envs.intermediate_station import IntermediateStationEnv
from adrctl.rl.envs.keep_straight import KeepStraightEnv
from adrctl.rl.envs.particle_world import ParticleWorldEnv

__all__ = [
    "IntermediateStationEnv",
    "KeepStraightEnv",
    "ParticleWorldEnv",
    "ResetNeededError",
    "constraints_tail",
    "empty_constraints",
    "place_constraints",
]
