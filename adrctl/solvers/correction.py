"""`Correction`: what a safety layer did at one step (the result type of every layer).

It lives apart from `adrctl.solvers.safety` so that the linear layer (`safety`) and the
nonlinear one (`nonlinear`) both return it without importing each other.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from adrctl._validation import FloatArray

Status = Literal[
    "pass", "exact", "inside", "projected", "lookahead", "infeasible", "not converged", "failed"
]

#: Every status a `Correction` can carry.
STATUSES: tuple[str, ...] = (
    "pass",
    "exact",
    "inside",
    "projected",
    "lookahead",
    "infeasible",
    "not converged",
    "failed",
)

NO_ATTEMPTS: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True, slots=True)
class NonlinearDetails:
    """What the nonlinear layer (`SafetyLayer.from_model`) adds to a `Correction`.

    Attributes:
        residual: `||c(x, U)||` on the CasADi model for the final prediction U of the
            remaining horizon.
        iterations: steps taken (re-plan, Newton, chord and restoration steps).
        linearization_error: `||c(U_0 + dU_0) - (c_0 + J_0 dU_0)||`, the gap between the
            re-plan's linear prediction of the residual and the model.
        outside_linear_region: whether that gap exceeded the layer's `trust` times the
            first-order size of the step (the second-order terms rival the first-order ones).
    """

    residual: float
    iterations: int
    linearization_error: float
    outside_linear_region: bool


@dataclass(frozen=True, slots=True)
class Correction:
    """What a safety layer's `correct` did at one step (linear or nonlinear layer).

    Attributes:
        action: the action to execute, float64, shape (nu,) (a new array).
        status: "pass" (nothing acts on this step and the action lies in the set: returned
            unchanged), "exact" (ADR corrected it, no set; nonlinear: residual <= tol),
            "inside" (one-step mode: the ADR action lies in the set), "projected" (one-step
            mode: projected onto the set), "lookahead" (lookahead mode: the two QPs over the
            remaining moves), "infeasible" (`violation_to_go` exceeds the tolerance: the action
            is still the least-violation one, but the constraints will be missed), "not
            converged" (nonlinear only: stopped by its iteration budget above tol), "failed"
            (a QP failed on every backend: the action is the best point found, see `attempts`).
        violation: the plan's stacked residual `||Na a + Ns x + n1||` at `action` (0 outside
            the plan): what is left at this stage and ahead if later actions were unbounded.
            Nonlinear: the predicted residual on the model, `nonlinear_residual`.
        violation_to_go: the smallest total violation of the remaining constraints reachable
            from `x`: the plan's `||H x + h||` without a set; the lookahead's level-1 optimum
            within the set; in one-step mode `violation` (the one-step mode plans nothing).
            Nonlinear: level 1's optimum on the last linearisation.
        solver: the backend whose answer was used (None when no QP ran).
        fell_back: whether a backend other than the primary one (or a fallback point) was used.
        attempts: (backend, outcome) of every QP backend tried, in order.
        planned: lookahead mode and nonlinear layer, the planned moves from this step on,
            shape (m, nu) (row 0 is `action`); None otherwise.
        nonlinear: the nonlinear layer's numbers (`NonlinearDetails`), None for linear
            layers; read them as `nonlinear_residual`, `iterations`, ... One optional field
            rather than four keeps the linear hot path's construction as cheap as before.
    """

    action: FloatArray
    status: str
    violation: float
    violation_to_go: float
    solver: str | None = None
    fell_back: bool = False
    attempts: tuple[tuple[str, str], ...] = NO_ATTEMPTS
    planned: FloatArray | None = None
    nonlinear: NonlinearDetails | None = None

    @property
    def missed(self) -> bool:
        """Whether the constraints will be missed ("infeasible", "not converged", "failed")."""
        return self.status in ("infeasible", "not converged", "failed")

    @property
    def nonlinear_residual(self) -> float:
        """Nonlinear layer: `||c(x, U)||` on the model; linear layers: `violation`."""
        return self.violation if self.nonlinear is None else self.nonlinear.residual

    @property
    def iterations(self) -> int:
        """Nonlinear layer: the steps taken; linear layers: 0 (closed form or QPs)."""
        return 0 if self.nonlinear is None else self.nonlinear.iterations

    @property
    def linearization_error(self) -> float:
        """Nonlinear layer: see `NonlinearDetails`; linear layers: 0 (the model is linear)."""
        return 0.0 if self.nonlinear is None else self.nonlinear.linearization_error

    @property
    def outside_linear_region(self) -> bool:
        """Nonlinear layer: see `NonlinearDetails`; linear layers: False."""
        return self.nonlinear is not None and self.nonlinear.outside_linear_region


__all__ = ["NO_ATTEMPTS", "STATUSES", "Correction", "NonlinearDetails", "Status"]
