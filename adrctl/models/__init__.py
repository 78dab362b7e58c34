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
from adrctl.models.timeline import constraints_tail, empty_constraints, place_constraints

__all__ = [
    "ConstraintSchedule",
    "LinearConstraints",
    "LinearDynamics",
    "SymbolicModel",
    "cartpole",
    "cartpole_upright",
    "constraints_tail",
    "double_integrator",
    "empty_constraints",
    "hover_thrust",
    "intermediate_station",
    "keep_straight",
    "particle",
    "place_constraints",
    "planar_quadrotor",
    "quadrotor_altitude",
]
