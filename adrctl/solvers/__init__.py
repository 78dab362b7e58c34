"""Solvers on plain arrays: ADR, the safety layer, constrained LQR, KKT, lexicographic QP."""

from adrctl.solvers.action_sets import ActionSet, Box, Intersection, Polytope
from adrctl.solvers.adr import ADRPlan
from adrctl.solvers.correction import STATUSES
from adrctl.solvers.kkt import solve_kkt
from adrctl.solvers.lexqp import LexicographicProjector, Projection
from adrctl.solvers.lookahead import Lookahead, LookaheadSolution
from adrctl.solvers.lqr import ConstrainedLQR, FiniteHorizonLQR, finite_horizon_lqr
from adrctl.solvers.nonlinear import NonlinearCorrection, NonlinearSafetyLayer
from adrctl.solvers.safety import (
    BoundedCorrection,
    Correction,
    NonlinearDetails,
    SafetyLayer,
    correct_bounded,
)
from adrctl.solvers.trajectory import Trajectory
from adrctl.solvers.validate import validate

__all__ = [
    "STATUSES",
    "ADRPlan",
    "ActionSet",
    "BoundedCorrection",
    "Box",
    "ConstrainedLQR",
    "Correction",
    "FiniteHorizonLQR",
    "Intersection",
    "LexicographicProjector",
    "Lookahead",
    "LookaheadSolution",
    "NonlinearCorrection",
    "NonlinearDetails",
    "NonlinearSafetyLayer",
    "Polytope",
    "Projection",
    "SafetyLayer",
    "Trajectory",
    "correct_bounded",
    "finite_horizon_lqr",
    "solve_kkt",
    "validate",
]
