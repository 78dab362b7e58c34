"""The nonlinear safety layer: re-linearise along the prediction, re-plan, refine by Newton steps.

At absolute time t (stage k = t - t0 of a horizon T) with state x and policy action a, the layer
looks for the n = T - k remaining actions `U = [a_k; ...; a_{T-1}]` that solve

    min ||a_k - a||^2 + spread * sum_{j>k} ||a_j - a||^2
    s.t. c(x, U) = 0   (every constraint row of the stages k..T along the model's rollout)
         a_j in the action set (when one is given),

and returns a_k. `c` is evaluated on the CasADi model itself (`adrctl.models.horizon`), so the
constraints hold on the true plant, not on a linearisation.

Each step, real-time-iteration style:

1. Re-linearise: the rollout, the residual `c` and the condensed Jacobian `J = dc/dU` along the
   predicted trajectory from the current state, the shifted previous prediction (or the policy
   action repeated, at the first step), in one CasADi call. When the state is the one the
   previous step predicted, that step's last evaluation is reused (its rows and columns of
   the remaining stages), and no call is needed.
2. Re-plan on the linear prediction `c + J dU` (`plan_step`): level 1, the smallest
   `||c + J dU||` (the set's bounds included); level 2, the objective above subject to level 1's
   residual vector. Without a set this is closed form (null-space method); with a set two QPs
   through qpsolvers, polished in closed form on their active set. With `spread = 0` the
   future actions are free and a_k is the projection of `a` on the actions after which the
   linearised constraints can still be met: ADR's correction on the time-varying
   linearisation (the tests check it equals `ADRPlan.correct` on linear models).
3. Refine: Newton steps (the constraints' curvature `sum lam_i d^2 c_i / dU^2` with the previous
   step's multipliers, where it is positive definite on the null space of `J`; Gauss-Newton
   otherwise), each damped until an exact penalty function decreases, until the step is
   below `step_tol` (the prediction is optimal: a KKT point of the problem above); then chord
   steps with that Jacobian frozen remove the residual left, until the predicted nonlinear
   residual `||c(x, U)||` is <= `tol`. The last quarter of `iterations` only restores the
   constraints (Gauss-Newton steps towards the nearest feasible prediction).

Statuses: "pass" (no constraint the remaining actions affect, action unchanged), "exact"
(residual <= tol), "infeasible" (the steps converged to a least-squares point whose residual
exceeds tol: nothing reachable does better on the linearisation), "not converged" (stopped by
`iterations` with a residual above tol), "failed" (a QP failed on every backend; the last
prediction is kept, never clipped).

Spreading (`spread > 0`, the default here) distributes a correction over the remaining moves, so
each move stays small and the linearisation valid; `spread = 0` leaves the whole correction to the
last action that can make it, on the quadrotor thousands of times the hover thrust. The layer also
compares the linear prediction of the re-plan with the model (`linearization_error`) and warns
with `NonlinearityWarning` when the gap exceeds `trust` times the step's first-order effect
`||J||_F ||dU||`: the correction then lies outside the region where the linearisation held.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import cho_solve

from adrctl._validation import FloatArray, check_array, check_time
from adrctl.errors import ConfigError, DimensionError, ModelError
from adrctl.models.constraints import ConstraintSchedule
from adrctl.models.horizon import Evaluator, HorizonFunctions
from adrctl.models.symbolic import SymbolicModel
from adrctl.solvers._backends import backend_chain, backend_options, solve_qp
from adrctl.solvers.action_sets import ActionSet
from adrctl.solvers.lookahead import _DAQP_PSD, FUTURE_WEIGHT

DEFAULT_SPREAD = 1.0
DEFAULT_ITERATIONS = 20
_BACKTRACKS = 8


class NonlinearityWarning(UserWarning):
    """A corrected action lies where the linear prediction no longer matches the model."""


@dataclass(frozen=True)
class NonlinearCorrection:
    """The result of one nonlinear correction.

    Attributes:
        action: the corrected action a_t, shape (nu,), a new float64 array.
        status: "pass", "exact", "infeasible", "not converged" or "failed" (see module doc).
        violation: the predicted nonlinear residual of the remaining horizon after this action
            (the rest of the prediction applied), as `nonlinear_residual`.
        violation_to_go: the smallest residual reachable on the last linearisation (level 1).
        solver: the QP backend of the last step, or None (closed form / pass).
        fell_back: whether a step needed the fallback backend.
        attempts: (backend, status) of every failed QP attempt.
        nonlinear_residual: `||c(x, U)||` on the CasADi model for the final prediction U.
        iterations: Gauss-Newton steps taken (the first one is the re-plan).
        linearization_error: `||c(U_0 + dU_0) - (c_0 + J_0 dU_0)||`, the gap between the
            re-plan's linear prediction of the residual and the model.
        outside_linear_region: whether that gap exceeded `trust` times the first-order size of
            the step, `||J_0||_F ||dU_0||` (the second-order terms rival the first-order ones).
        planned: the planned remaining moves, shape (T - k, nu) (row 0 is `action`), as in
            `Correction.planned`.
    """

    action: FloatArray
    status: str
    violation: float
    violation_to_go: float
    solver: str | None
    fell_back: bool
    attempts: tuple[tuple[str, str], ...]
    nonlinear_residual: float
    iterations: int
    linearization_error: float
    outside_linear_region: bool
    planned: FloatArray

    @property
    def missed(self) -> bool:
        """Whether the constraints will be missed (not "pass" or "exact")."""
        return self.status not in ("pass", "exact")


@dataclass(frozen=True)
class Step:
    """One re-plan on a linear prediction `c + J dU`.

    Attributes:
        dU: the step of the stacked actions.
        residual: `||c + J dU||`, the linearised residual after the step (level 1's optimum).
        multipliers: the constraints' Lagrange multipliers after the step (for the next Newton
            step), or None when the step was a Gauss-Newton one.
        found: whether the QPs (if any) were solved.
        solver: the backend that solved them, or None for the closed form.
        fell_back: whether the fallback backend was needed.
        attempts: (backend, status) of every failed attempt.
    """

    dU: FloatArray
    residual: float
    multipliers: FloatArray | None
    found: bool
    solver: str | None = None
    fell_back: bool = False
    attempts: tuple[tuple[str, str], ...] = ()


def _range_basis(J: FloatArray, rtol: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Left and right singular vectors and values of the numerical range of `J`."""
    Uj, s, Vt = np.linalg.svd(J, full_matrices=True)
    r = int(np.count_nonzero(s > max(rtol * (float(s[0]) if s.size else 0.0), 1e-300)))
    return Uj[:, :r], s[:r], Vt.T


def _null_space_step(
    c: FloatArray,
    J: FloatArray,
    e: FloatArray,
    weights: FloatArray,
    curvature: FloatArray | None,
    rtol: float,
) -> Step:
    """Newton (or Gauss-Newton, `curvature=None`) step on the null space of `J`.

    Minimises `1/2 dU' Hm dU + (W e)' dU` with `Hm = W + curvature`, `W = diag(weights)`, over
    the least-squares solutions of `J dU = -c`: `dU = dp + Z z` with `dp` the smallest one and
    `Z` a basis of the null space of `J`. When `Z' Hm Z` is not positive definite the curvature
    is dropped (Gauss-Newton); when `Z' W Z` is singular too (zero weights: free moves), `z` is
    the smallest least-squares solution. The multipliers solve `J' lam = -(W e + Hm dU)`.
    """
    Ur, s, V = _range_basis(J, rtol)
    r = s.size
    Vr, Z = V[:, :r], V[:, r:]
    dp = -(Vr @ ((Ur.T @ c) / s))
    We = weights * e
    W = np.diag(weights)
    Hm = W
    dU = dp
    if Z.shape[1]:
        z = None
        for H in ([W + curvature] if curvature is not None else []) + [W]:
            try:
                chol = np.linalg.cholesky(Z.T @ H @ Z)
            except np.linalg.LinAlgError:
                continue
            z = -cho_solve((chol, True), Z.T @ (We + H @ dp))
            Hm = H
            break
        if z is None:  # free moves without weight: the smallest step among the minimisers
            sw = np.sqrt(weights)
            z = np.linalg.lstsq(sw[:, None] * Z, -sw * (e + dp), rcond=None)[0]
        dU = dp + Z @ z
    lam = -(Ur @ ((Vr.T @ (We + Hm @ dU)) / s)) if r else np.zeros(c.size)
    return Step(dU, float(np.linalg.norm(c + J @ dU)), lam, True)


def plan_step(
    c: FloatArray,
    J: FloatArray,
    U: FloatArray,
    target: FloatArray,
    weights: FloatArray,
    *,
    curvature: FloatArray | None = None,
    lower: FloatArray | None = None,
    upper: FloatArray | None = None,
    C: FloatArray | None = None,
    d: FloatArray | None = None,
    chain: tuple[str, ...] = ("daqp",),
    options: dict[str, dict[str, Any]] | None = None,
    rtol: float = 1e-10,
) -> Step:
    """Lexicographic re-plan on the linear prediction `c + J dU` of the stacked actions `U`.

    Level 1: the smallest `||c + J dU||`; level 2: the smallest `sum_i weights_i (U + dU -
    target)_i^2` among level 1's minimisers (the residual vector `J dU` held), with the optional
    bounds `lower <= U + dU <= upper` and rows `C (U + dU) <= d` in both levels. Zero weights
    leave variables free; among the level-2 minimisers the smallest step is returned.
    `curvature` (the constraints' part of the Lagrangian's Hessian) turns the Gauss-Newton step
    into a Newton step where it is positive definite on the null space of `J`. Without a set,
    or when the unbounded step stays in it, the step is closed form; otherwise two QPs.
    """
    step = _null_space_step(c, J, U - target, weights, curvature, rtol)
    if lower is None and upper is None and C is None:
        return step
    V_new = U + step.dU
    inside = (lower is None or bool(np.all(V_new >= lower))) and (
        upper is None or bool(np.all(V_new <= upper))
    )
    if inside and (C is None or d is None or bool(np.all(C @ V_new <= d))):
        return step
    _, s, V = _range_basis(J, rtol)
    step = _bounded_step(
        c, J, U, target, weights, V[:, : s.size], lower, upper, C, d, chain, options or {}
    )
    if step.found and C is None:
        step = _polish(step, c, J, U, target, weights, lower, upper, rtol)
    return step


def _polish(
    step: Step,
    c: FloatArray,
    J: FloatArray,
    U: FloatArray,
    target: FloatArray,
    weights: FloatArray,
    lower: FloatArray | None,
    upper: FloatArray | None,
    rtol: float,
) -> Step:
    """Re-solve the QPs' step in closed form on their active set (the bounds they hit).

    A QP's residual is only as exact as its objective `||c + J dU||^2` resolves, about the
    square root of round-off; with the moves at their bounds fixed, the free ones solve the
    same lexicographic problem exactly. Kept when it stays inside the bounds and is no worse.
    """
    V = U + step.dU
    scale = 1e-9 * (1.0 + np.abs(V))
    lo = np.full(V.shape, -np.inf) if lower is None else lower
    hi = np.full(V.shape, np.inf) if upper is None else upper
    active = (lo + scale >= V) | (hi - scale <= V)
    free = ~active
    if not free.any():
        return step
    dU = step.dU.copy()
    # The moves at a bound sit on it exactly (a QP returns them within its tolerance).
    dU[active] = np.clip(V[active], lo[active], hi[active]) - U[active]
    rest = c + J[:, active] @ dU[active]
    sub = _null_space_step(rest, J[:, free], (U - target)[free], weights[free], None, rtol)
    dU[free] = sub.dU
    V = U + dU
    if not (np.all(lo <= V) and np.all(hi >= V)) or sub.residual > step.residual:
        return step
    return Step(
        dU, float(np.linalg.norm(c + J @ dU)), None, True, step.solver, step.fell_back,
        step.attempts,
    )  # fmt: skip


def _solve_qp(
    P: FloatArray,
    q: FloatArray,
    bounds: dict[str, Any],
    chain: tuple[str, ...],
    options: dict[str, dict[str, Any]],
    *,
    psd: bool = False,
) -> tuple[FloatArray | None, str | None, tuple[tuple[str, str], ...]]:
    """The first backend of `chain` that solves the QP: (point, backend, failed attempts)."""
    attempts: list[tuple[str, str]] = []
    for name in chain:
        opts = dict(options.get(name, {}))
        if psd and name == "daqp":  # daqp's proximal-point iterations solve the PSD level 1
            opts = {**_DAQP_PSD, **opts}
        out = solve_qp(name, P, q, options=opts, **bounds)
        if out.x is not None:
            return out.x, name, tuple(attempts)
        attempts.append((name, out.why))
    return None, None, tuple(attempts)


def _bounded_step(
    c: FloatArray,
    J: FloatArray,
    U: FloatArray,
    target: FloatArray,
    weights: FloatArray,
    Vr: FloatArray,
    lower: FloatArray | None,
    upper: FloatArray | None,
    C: FloatArray | None,
    d: FloatArray | None,
    chain: tuple[str, ...],
    options: dict[str, dict[str, Any]],
) -> Step:
    N = U.shape[0]
    bounds: dict[str, Any] = {}
    if lower is not None:
        bounds["lb"] = np.array(lower - U)
    if upper is not None:
        bounds["ub"] = np.array(upper - U)
    if C is not None and d is not None and C.shape[0]:
        bounds["G"], bounds["h"] = np.array(C), np.array(d - C @ U)
    # Level 1 is only positive semi-definite: its Hessian is scaled to norm 2 for daqp's
    # proximal-point iterations (no regularisation that would move the least-squares point).
    scale = max(float(np.linalg.norm(J, 2)) ** 2, 1e-300) / 2.0
    d1, name1, att1 = _solve_qp(J.T @ J / scale, J.T @ c / scale, bounds, chain, options, psd=True)
    if d1 is None:
        return Step(np.zeros(N), float(np.linalg.norm(c)), None, False, None, False, att1)
    held = dict(bounds)
    held["A"], held["b"] = np.array(Vr.T), np.array(Vr.T @ d1)
    w = np.maximum(weights, FUTURE_WEIGHT)  # free moves: the lookahead's tiny weight
    d2, name2, att2 = _solve_qp(np.diag(w), w * (U - target), held, chain, options)
    attempts = att1 + att2
    if d2 is None:  # level 2 failed: level 1's step still removes the most residual
        d2, name2 = d1, name1
    fell_back = any(n != chain[0] for n in (name1, name2) if n is not None)
    return Step(d2, float(np.linalg.norm(c + J @ d2)), None, True, name2, fell_back, attempts)


class NonlinearSafetyLayer:
    """Per-step safety correction on a nonlinear `SymbolicModel` and `ConstraintSchedule`.

    Args:
        model: the dynamics (CasADi).
        schedule: its equality constraints over the horizon T (linear or not).
        action_set: optional convex action set (`Box`, `Polytope`, intersections), every move.
        spread: weight of the future moves' distance to the policy action (see module doc).
        iterations: the most steps per call (re-plan, Newton, chord and restoration steps).
        tol: residual `||c||` at which the correction counts as exact.
        step_tol: relative step `||dU|| <= step_tol (1 + ||U||)` at which the prediction counts
            as optimal; the steps after it only remove the residual left (chord steps).
        solver: primary qpsolvers backend of the bounded re-plans.
        fallback: backends tried after `solver` (None: the installed defaults; (): none).
        solver_options: per-backend settings merged over the defaults.
        rtol: relative rank tolerance of the condensed Jacobian.
        t0: absolute time of stage 0 (sudden constraints): earlier and later steps pass.
        trust: ratio of linearisation error to the step's first-order effect above which the
            layer warns.

    Raises:
        ModelError: a schedule on another model.
        ConfigError: bad options.
        DimensionError: an action set of another size.
        SolverError: an unknown backend name.
    """

    def __init__(
        self,
        model: SymbolicModel,
        schedule: ConstraintSchedule,
        action_set: ActionSet | None = None,
        *,
        spread: float = DEFAULT_SPREAD,
        iterations: int = DEFAULT_ITERATIONS,
        tol: float = 1e-10,
        step_tol: float = 1e-6,
        solver: str = "daqp",
        fallback: Sequence[str] | None = None,
        solver_options: Mapping[str, Mapping[str, Any]] | None = None,
        rtol: float = 1e-10,
        t0: int = 0,
        trust: float = 0.5,
    ) -> None:
        self.functions = HorizonFunctions(model, schedule)
        self.model, self.schedule = model, schedule
        self.nx, self.nu, self.horizon = model.nx, model.nu, schedule.horizon
        for name, value in (("spread", spread), ("tol", tol), ("step_tol", step_tol)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
                raise ConfigError(f"{name}: expected a non-negative number, got {value!r}")
        if not isinstance(trust, (int, float)) or not trust > 0:
            raise ConfigError(f"trust: expected a positive number, got {trust!r}")
        if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
            raise ConfigError(f"iterations: expected a positive integer, got {iterations!r}")
        if not isinstance(rtol, float) or not 0.0 < rtol < 1.0:
            raise ConfigError(f"rtol: expected a float in (0, 1), got {rtol!r}")
        if action_set is not None:
            if not isinstance(action_set, ActionSet):
                raise ConfigError(
                    f"action_set: expected an ActionSet (Box, Polytope) or None, "
                    f"got {type(action_set).__name__}"
                )
            if action_set.nu != self.nu:
                raise DimensionError(
                    f"action_set: expected {self.nu} actions like the model, got {action_set.nu}"
                )
        self._chain = backend_chain(solver, fallback)
        self._options = backend_options(self._chain, solver_options)
        self.solver = self._chain[0]
        self.action_set = action_set
        self.spread, self.iterations, self.tol = float(spread), iterations, float(tol)
        self.step_tol, self.rtol, self.trust = float(step_tol), rtol, float(trust)
        self.t0 = check_time("t0", t0, 0, 2**62)
        self._prediction: FloatArray | None = None
        self._predicted_t = -1
        self._last: _Evaluation | None = None  # the final evaluation of the previous step
        self._evaluators: dict[tuple[int, str], Evaluator] = {}

    def prepare(self) -> NonlinearSafetyLayer:
        """Build every stage's CasADi functions now (else each is built on its first use)."""
        for k in range(self.horizon):
            if self.functions.remaining_rows(k):
                for kind in ("residual", "values", "newton"):
                    self._evaluator(k, kind=kind)
        return self

    def _evaluator(self, k: int, *, kind: str) -> Evaluator:
        key = (k, kind)
        ev = self._evaluators.get(key)
        if ev is None:
            f = getattr(self.functions, kind)(k)
            ev = self._evaluators[key] = Evaluator(f)
        return ev

    plan: None = None
    """No single `ADRPlan`: the layer re-linearises at every step (kept for the common API)."""
    projector: None = None
    """No one-step projector (kept for the common API)."""

    def violation_to_go(self, t: int, x: Any) -> float:
        """NaN: the reachable violation is known only after a correction (`violation_to_go`)."""
        check_time("t", t, 0, 2**62)
        check_array("x", x, (self.nx,))
        return math.nan

    def reset(self) -> None:
        """Forget the prediction (the next call starts from the policy action repeated)."""
        self._prediction, self._predicted_t, self._last = None, -1, None

    def _set_data(self, n: int) -> dict[str, Any]:
        s = self.action_set
        if s is None:
            return {}
        lower, upper = np.tile(s.lower, n), np.tile(s.upper, n)
        data: dict[str, Any] = {
            "lower": lower if np.isfinite(lower).any() else None,
            "upper": upper if np.isfinite(upper).any() else None,
        }
        if s.A.shape[0]:
            data["C"] = np.kron(np.eye(n), s.A)
            data["d"] = np.tile(s.b, n)
        return data

    def correct(self, t: int, x: Any, a: Any) -> NonlinearCorrection:
        """Correct the policy action `a` at absolute time `t` and state `x` (see module doc).

        Raises:
            DimensionError: a non-integer `t`, wrong shapes or non-finite `x` or `a`.
        """
        t = check_time("t", t, 0, 2**62)
        x = check_array("x", x, (self.nx,))
        a = check_array("a", a, (self.nu,), copy=True)
        k = t - self.t0
        T, nu = self.horizon, self.nu
        if not 0 <= k < T or self.functions.remaining_rows(k) == 0:
            self.reset()
            return _passed(a)
        n = T - k
        fun = self._evaluator(k, kind="residual")
        last = self._last
        warm = self._prediction is not None and self._predicted_t == t
        if self._prediction is not None and warm:
            U = self._prediction.ravel().copy()
        else:
            U = np.tile(a, n)
        if self.action_set is not None:  # start inside the set: the steps keep it there
            U = np.clip(U, np.tile(self.action_set.lower, n), np.tile(self.action_set.upper, n))
        target = np.tile(a, n)
        weights = np.full(n * nu, self.spread)
        weights[:nu] = 1.0
        set_data = self._set_data(n)
        if (
            warm
            and last is not None
            and self.action_set is None
            and float(np.max(np.abs(x - last.x_next))) <= 1e-13 * (1.0 + float(np.max(np.abs(x))))
        ):
            # The state is the one predicted: the previous evaluation's rows of stages k..T and
            # columns of the remaining actions are this step's linearisation.
            drop = self.functions.rows[k - 1]
            c, J = last.c[drop:], last.J[drop:, nu:]
        else:
            first_eval = _evaluate(fun, x, U, None)
            c, J = first_eval.c, first_eval.J
        if not np.any(J):  # no remaining constraint depends on the actions
            self.reset()
            res = float(np.linalg.norm(c))
            status = "pass" if res <= self.tol else "infeasible"
            return _passed(a, status, res, n)
        newton = self._evaluator(k, kind="newton")
        curvature: FloatArray | None = None
        self._last = None
        lin_error, outside = 0.0, False
        status, step = "not converged", None
        solver, fell_back = None, False
        attempts: tuple[tuple[str, str], ...] = ()
        it, restoring, first, rho = 0, False, 0.0, 0.0

        def merit(V: FloatArray, r: FloatArray, least_squares: bool) -> float:
            # Level 1 (constraints out of reach): the squared residual; restoration: the
            # residual; otherwise the exact penalty function of the problem.
            if least_squares:
                return float(r @ r)
            if restoring:
                return float(np.abs(r).sum())
            return 0.5 * float(weights @ (V - target) ** 2) + rho * float(np.abs(r).sum())

        chord: FloatArray | None = None  # W^-1 J' (J W^-1 J')^+ of a frozen Jacobian
        values = self._evaluator(k, kind="values") if self.action_set is None else None
        while it < self.iterations:
            if chord is not None and values is not None:
                # Chord step: the constraints restored with the last Jacobian, frozen; only the
                # residual is evaluated. Kept while it contracts the residual by half.
                V = U - chord @ c
                out = values.evaluate(x, V)
                c_new = out[0].ravel().copy()
                it += 1
                if math.isfinite(float(c_new @ c_new)) and np.linalg.norm(c_new) <= 0.5 * res:
                    U, c = V, c_new
                    self._last = _Evaluation(c, J, out[1][:, 1].copy(), None)
                    res = float(np.linalg.norm(c))
                    if res <= self.tol:
                        status = "exact"
                        break
                    continue
                chord, curvature = None, None  # not contracting: back to full steps from U
                full = _evaluate(fun, x, U, None)
                c, J = full.c, full.J
                continue
            # Step 1 re-plans on the linearisation (Gauss-Newton); the next ones are Newton steps
            # with the previous step's multipliers, each damped until the exact penalty
            # function decreases. The last quarter of the budget (and any Newton step longer
            # than the re-plan) switches to restoration: Gauss-Newton steps back onto the
            # constraints with the smallest weighted change, which converge quadratically.
            step = plan_step(
                c, J, U, U if restoring else target, weights,
                curvature=None if restoring else curvature,
                chain=self._chain, options=self._options, rtol=self.rtol, **set_data,
            )  # fmt: skip
            size = float(np.linalg.norm(step.dU))
            if it == 0:
                first = size
            elif not restoring and size > first:
                # A Newton step longer than the re-plan left the region where the local model
                # holds (a nearly singular Hessian): restore from here instead.
                restoring = True
                step = plan_step(
                    c,
                    J,
                    U,
                    U,
                    weights,
                    chain=self._chain,
                    options=self._options,
                    rtol=self.rtol,
                    **set_data,
                )
                size = float(np.linalg.norm(step.dU))
            attempts += step.attempts
            fell_back = fell_back or step.fell_back
            if not step.found:
                status = "failed"
                break
            solver = step.solver
            it += 1
            lam = step.multipliers
            if lam is None:  # least-squares multipliers of the QP steps, for the penalty only
                grad = weights * (U + step.dU - target)
                estimate = np.linalg.lstsq(J.T, -grad, rcond=self.rtol)[0]
            else:
                estimate = lam
            if estimate.size:
                rho = max(rho, 2.0 * float(np.abs(estimate).max()))
            least_squares = step.residual > self.tol
            phi0 = merit(U, c, least_squares)
            alpha = 1.0
            # In Newton's quadratic regime (a step below sqrt(step_tol)) the next step would be
            # below step_tol: no curvature is needed any more, chord steps finish the job.
            scale_U = 1.0 + float(np.linalg.norm(U))
            near = size <= math.sqrt(self.step_tol) * scale_U and it > 1
            for trial in range(_BACKTRACKS + 1):
                V = U + alpha * step.dU
                use_curvature = lam is not None and not restoring and not near
                evaluation = _evaluate(
                    newton if use_curvature else fun, x, V, lam if use_curvature else None
                )
                if it == 1 and trial == 0:
                    lin_error = float(np.linalg.norm(evaluation.c - (c + J @ step.dU)))
                    first_order = float(np.linalg.norm(J)) * size  # Frobenius: cheap bound
                    outside = lin_error > self.trust * max(first_order, self.tol)
                if merit(V, evaluation.c, least_squares) <= phi0 + 1e-12 * (1.0 + abs(phi0)):
                    break
                alpha *= 0.5
            U, c, J, curvature = V, evaluation.c, evaluation.J, evaluation.curvature
            self._last = evaluation
            size *= alpha
            res = float(np.linalg.norm(c))
            small = size <= self.step_tol * (1.0 + float(np.linalg.norm(U))) or (
                near and alpha == 1.0
            )
            if res <= self.tol and (small or restoring):
                status = "exact"
                break
            if small and step.residual > self.tol:
                status = "infeasible"
                break
            if res > self.tol and it >= self.iterations - self.iterations // 4:
                restoring = True  # the last quarter of the steps only restores the constraints
            if values is not None and small and alpha == 1.0 and np.all(weights > 0):
                # Optimal to step_tol: the chord steps only remove the residual left.
                JW = J / weights
                chord = JW.T @ np.linalg.pinv(JW @ J.T, rcond=self.rtol)
        res = float(np.linalg.norm(c))
        if status == "not converged" and res <= self.tol:
            status = "exact"
        if outside and status != "failed":
            warnings.warn(
                "NonlinearSafetyLayer: a re-plan left the region where the linear prediction "
                "matched the model (see Correction.linearization_error); increase spread",
                NonlinearityWarning,
                stacklevel=2,
            )
        to_go = step.residual if step is not None else res
        prediction = U.reshape(n, nu)
        self._prediction, self._predicted_t = prediction[1:].copy(), t + 1
        if n == 1:
            self._prediction = None
        return NonlinearCorrection(
            action=prediction[0].copy(),
            status=status,
            violation=res,
            violation_to_go=float(to_go),
            solver=solver,
            fell_back=fell_back,
            attempts=attempts,
            nonlinear_residual=res,
            iterations=it,
            linearization_error=lin_error,
            outside_linear_region=outside,
            planned=prediction.copy(),
        )

    def __repr__(self) -> str:
        return (
            f"NonlinearSafetyLayer({self.model.name!r}, horizon={self.horizon}, "
            f"spread={self.spread:g}, iterations={self.iterations}, tol={self.tol:g}, "
            f"action_set={self.action_set!r})"
        )


@dataclass(frozen=True)
class _Evaluation:
    """The model along a prediction: residual, Jacobian, the predicted next state, curvature."""

    c: FloatArray
    J: FloatArray
    x_next: FloatArray
    curvature: FloatArray | None


def _evaluate(fun: Evaluator, x: FloatArray, U: FloatArray, lam: FloatArray | None) -> _Evaluation:
    out = fun.evaluate(x, U) if lam is None else fun.evaluate(x, U, lam)
    c, J = out[0].ravel().copy(), out[1].copy()
    L = out[3].copy() if lam is not None else None
    if not math.isfinite(float(c @ c) + float(J.sum())):
        raise ModelError("the model's rollout from x under the predicted actions is not finite")
    if L is not None and not np.all(np.isfinite(L)):
        L = None
    return _Evaluation(c, J, out[2][:, 1].copy(), L)


def _passed(
    a: FloatArray, status: str = "pass", res: float = 0.0, n: int = 0
) -> NonlinearCorrection:
    return NonlinearCorrection(
        action=a,
        status=status,
        violation=res,
        violation_to_go=res,
        solver=None,
        fell_back=False,
        attempts=(),
        nonlinear_residual=res,
        iterations=0,
        linearization_error=0.0,
        outside_linear_region=False,
        planned=np.tile(a, (n, 1)),
    )


__all__ = [
    "DEFAULT_ITERATIONS",
    "DEFAULT_SPREAD",
    "NonlinearCorrection",
    "NonlinearSafetyLayer",
    "NonlinearityWarning",
    "Step",
    "plan_step",
]
