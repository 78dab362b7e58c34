"""Solvers on plain arrays: ADR, constrained LQR, KKT, lexicographic QP."""

from adrctl.solvers.adr import ADRPlan
from adrctl.solvers.kkt import solve_kkt
from adrctl.solvers.lexqp import Box, LexicographicProjector, Polytope, Projection, correct_bounded
from adrctl.solvers.lqr import ConstrainedLQR, FiniteHorizonLQR, finite_horizon_lqr
from adrctl.solvers.nonlinear import NonlinearCorrection, NonlinearSafetyLayer
from adrctl.solvers.trajectory import Trajectory
from adrctl.solvers.validate import validate

__all__ = [
    "ADRPlan",
    "Box",
    "ConstrainedLQR",
    "FiniteHorizonLQR",
    "LexicographicProjector",
    "NonlinearCorrection",
    "NonlinearSafetyLayer",
    "Polytope",
    "Projection",
    "Trajectory",
    "correct_bounded",
    "finite_horizon_lqr",
    "solve_kkt",
    "validate",
]
