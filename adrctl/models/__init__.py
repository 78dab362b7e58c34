"""Symbolic CasADi models, constraint schedules and the per-step linear data they produce."""

from adrctl.models.cartpole import cartpole
from adrctl.models.constraints import ConstraintSchedule
from adrctl.models.double_integrator import double_integrator
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.models.particle import particle
from adrctl.models.quadrotor import hover_thrust, planar_quadrotor
from adrctl.models.symbolic import SymbolicModel
from adrctl.models.tasks import (
    cartpole_upright,
    intermediate_station,
    keep_straight,
    quadrotor_altitude,
)

__all__ = [
    "ConstraintSchedule",
    "LinearConstraints",
    "LinearDynamics",
    "SymbolicModel",
    "cartpole",
    "cartpole_upright",
    "double_integrator",
    "hover_thrust",
    "intermediate_station",
    "keep_straight",
    "particle",
    "planar_quadrotor",
    "quadrotor_altitude",
]
