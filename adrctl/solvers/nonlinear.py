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
   linearisation (the tests check it equals `ADRPlan.correct` on linear models). The two
   QPs are `adrctl.solvers.lookahead.TwoLevelQP`, the one home of that solve, fed here with
   the condensed data `r(V) = J V + (c - J U)` of this iteration's linearisation. The
   closed-form steps solve the KKT (Newton) or range-space (Gauss-Newton) equations through
   LAPACK directly; the SVD null-space method handles dependent rows, zero weights and
   negative curvature.
3. Refine: Newton steps (the constraints' curvature `sum lam_i d^2 c_i / dU^2` with the previous
   step's multipliers, where it is positive definite on the null space of `J`; Gauss-Newton
   otherwise), each damped until an exact penalty function decreases, until the step is
   below `step_tol` (the prediction is optimal: a KKT point of the problem above); then chord
   steps with that Jacobian frozen remove the residual left, until the predicted nonlinear
   residual `||c(x, U)||` is <= `tol`. The last quarter of `iterations` only restores the
   constraints (Gauss-Newton steps towards the nearest feasible prediction).

Statuses: "pass" (no constraint the remaining actions affect: the action unchanged, inside the
set), "projected" (the same with a set, the action outside it: its projection onto the set,
as the linear layer's), "exact"
(residual <= tol), "infeasible" (the steps converged to a least-squares point whose residual
exceeds tol: nothing reachable does better on the linearisation; a local verdict, other moves
may still meet the constraints), "not converged" (stopped by
`iterations` with a residual above tol), "failed" (a QP failed on every backend; the last
prediction is kept, never clipped). When the start of a step (the shifted previous prediction,
inside the set) already met the constraints, a step that ends "infeasible" or "not converged"
returns that start instead, as "exact": the layer never returns worse than a feasible plan it
has. The moves stay in the set to the QP backends' tolerance, not exactly: under thrusts of
±1e6 on the quadrotor task, 55 of 600 moves lay outside the box, by 4.8e-9 at most (a thrust
of -4.8e-9 at the zero bound).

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
from typing import Any, NamedTuple

import numpy as np
from scipy.linalg import cho_solve, lapack

from adrctl._validation import (
    FloatArray,
    check_array,
    check_array_fast,
    check_flag,
    check_integer,
    check_number,
    check_time,
    norm,
)
from adrctl.errors import ConfigError, DimensionError, ModelError, SolverError
from adrctl.models.constraints import ConstraintSchedule
from adrctl.models.horizon import Evaluator, HorizonFunctions
from adrctl.models.symbolic import SymbolicModel
from adrctl.solvers._backends import backend_chain, backend_options, readonly
from adrctl.solvers.action_sets import ActionSet
from adrctl.solvers.correction import Correction, NonlinearDetails
from adrctl.solvers.lexqp import LexicographicProjector
from adrctl.solvers.lookahead import TwoLevelQP

DEFAULT_SPREAD = 1.0
DEFAULT_ITERATIONS = 20
_BACKTRACKS = 8


class NonlinearityWarning(UserWarning):
    """A corrected action lies where the linear prediction no longer matches the model."""


NonlinearCorrection = Correction
"""Deprecated alias: the nonlinear layer returns a `Correction` (with `Correction.nonlinear`)."""


class Step(NamedTuple):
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


#: `_direct_step` hands over to the SVD when J J' (or S)'s Cholesky diagonal spreads more.
_DIRECT_RTOL = 1e-6


def _direct_step(
    c: FloatArray,
    J: FloatArray,
    e: FloatArray,
    weights: FloatArray,
    curvature: FloatArray | None,
) -> Step | None:
    """`_null_space_step` without the SVD in the common case, or None where it does not apply.

    Gauss-Newton (`curvature=None`, positive weights): the range-space equations, `dU = -e -
    W^-1 J' lam` with `S lam = c - J e`, `S = J W^-1 J'` (7 x 7 on the quadrotor). Newton: the
    same range-space equations through the Cholesky factor of `Hm = W + curvature` where it is
    positive definite (`_schur_step`), else the KKT system `[[Hm, J'], [J, 0]] [dU; lam] = [-W e;
    -c]` in one LU solve, accepted when the curvature along the step's tangential part `t` (its
    projection on the null space of `J`) is positive, `t' Hm t > 0` (an inertia-free test, as in
    IPOPT's; the null-space method tests `Z' Hm Z` whole). Both give the one KKT point. None
    when a weight is 0, `J` has (nearly) dependent rows (the Cholesky diagonal of `S`, `Hm` or
    `J J'` spreads by more than 1 / `_DIRECT_RTOL`), the curvature
    test fails or a residual is left: those cases need the null-space method's least squares
    or its Gauss-Newton fallback. Rows that no remaining action affects (zero rows of `J`, e.g.
    a state constraint of the current stage) make `S` singular: the null-space method leaves
    their residual as it is (the layer takes such rows out beforehand, `live_rows`).
    """
    if curvature is None and weights.min() <= 0.0:
        return None
    # LAPACK directly: numpy.linalg's per-call work costs more than these small solves.
    if curvature is None:
        sol = _schur_step(c, J, e, weights, None)
    else:
        # Hm = W + curvature positive definite (the common case): the Schur complement, two
        # Cholesky solves; else the KKT system, with the curvature tested on the null space.
        sol = _schur_step(c, J, e, weights, curvature)
        if sol is None:
            sol = _kkt_step(c, J, e, weights, curvature)
    if sol is None:
        return None
    dU, lam = sol
    r = c + J @ dU
    residual = norm(r)
    # A non-finite dU leaves a NaN in r; a residual left is round-off the SVD handles better.
    if not residual <= 1e-9 * (1.0 + norm(c)):
        return None
    return Step(dU, residual, lam, True)


def _spread(factor: FloatArray) -> bool:
    """Whether a Cholesky factor's diagonal spreads by more than 1 / `_DIRECT_RTOL`, or is empty."""
    d = factor.diagonal().tolist()  # Python's min and max: cheaper than numpy's on these sizes
    return not d or min(d) <= _DIRECT_RTOL * max(d)


def _schur_step(
    c: FloatArray, J: FloatArray, e: FloatArray, weights: FloatArray, curvature: FloatArray | None
) -> tuple[FloatArray, FloatArray] | None:
    """`(dU, lam)` of the KKT system through `Hm = W + curvature`'s Cholesky factor, or None.

    `dU = -Hm^-1 (W e + J' lam)` with `S lam = c - J Hm^-1 W e`, `S = J Hm^-1 J'`. None when `Hm`
    is not positive definite or `Hm` or `S` is (nearly) singular (`_spread`). Positive weights
    without curvature: `Hm = W`, no factorisation.
    """
    if curvature is None:
        He, HJt = e, J.T / weights[:, None]  # W^-1 W e and W^-1 J'
    else:
        N, rows = J.shape[1], J.shape[0]
        Hm = curvature.copy()
        Hm.ravel()[:: N + 1] += weights
        rhs = np.empty((N, rows + 1))
        rhs[:, :rows] = J.T
        rhs[:, rows] = weights * e
        factor, X, info = lapack.dposv(Hm, rhs, lower=1)
        if info != 0 or _spread(factor):
            return None
        HJt, He = X[:, :rows], X[:, rows]
    factor, lam, info = lapack.dposv(J @ HJt, c - J @ He, lower=1)
    if info != 0 or _spread(factor):
        return None
    return -(He + HJt @ lam), lam


def _kkt_step(
    c: FloatArray, J: FloatArray, e: FloatArray, weights: FloatArray, curvature: FloatArray
) -> tuple[FloatArray, FloatArray] | None:
    """`(dU, lam)` of `[[Hm, J'], [J, 0]] [dU; lam] = [-W e; -c]` in one LU solve, or None.

    Accepted when `J` has independent rows and the curvature along the step's tangential part
    `t` (its projection on the null space of `J`) is positive, `t' Hm t > 0`.
    """
    N, rows = J.shape[1], J.shape[0]
    factor, y, info = lapack.dposv(J @ J.T, c, lower=1)
    if info != 0 or _spread(factor):
        return None
    K = np.zeros((N + rows, N + rows))
    K[:N, :N] = curvature
    K.ravel()[: N * (N + rows) : N + rows + 1] += weights  # Hm = W + curvature
    K[:N, N:] = J.T
    K[N:, :N] = J
    _, _, sol, info = lapack.dgesv(K, np.concatenate((-(weights * e), -c)))
    if info != 0:
        return None
    dU, lam = sol[:N], sol[N:]
    t = dU + J.T @ y  # the part of dU in the null space of J
    tt = float(t @ t)
    if not tt <= 0.0:
        curv = float(t @ (curvature @ t)) + float(weights @ (t * t))
        if not curv > 1e-12 * float(weights.max()) * tt:
            return None
    return dU, lam


def _chord(J: FloatArray, weights: FloatArray, rtol: float) -> FloatArray:
    """`W^-1 J' (J W^-1 J')^+`, the chord steps' map from residual to step (positive weights).

    One LAPACK Cholesky solve, or `np.linalg.pinv` when `J W^-1 J'` is (nearly) singular (rows
    no action affects, dependent rows).
    """
    JW = J / weights
    S = JW @ J.T
    factor, inverse, info = lapack.dposv(S, np.eye(S.shape[0]), lower=1)
    if info != 0 or _spread(factor):
        return JW.T @ np.linalg.pinv(S, rcond=rtol)
    return JW.T @ inverse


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
    The common case takes `_direct_step` (the same step, without the SVD).
    """
    fast = _direct_step(c, J, e, weights, curvature)
    if fast is not None:
        return fast
    Ur, s, V = _range_basis(J, rtol)
    r = s.size
    Vr, Z = V[:, :r], V[:, r:]
    dp = -(Vr @ ((Ur.T @ c) / s))
    We = weights * e
    curved = False  # whether the step used the curvature (Hm = W + curvature) or Hm = W
    dU = dp
    if Z.shape[1]:
        z = None
        WZ = weights[:, None] * Z
        ZWZ = Z.T @ WZ
        for use in (True, False) if curvature is not None else (False,):
            H = ZWZ + Z.T @ (curvature @ Z) if use and curvature is not None else ZWZ
            try:
                chol = np.linalg.cholesky(H)
            except np.linalg.LinAlgError:
                continue
            Hdp = weights * dp + (curvature @ dp if use and curvature is not None else 0.0)
            z = -cho_solve((chol, True), Z.T @ (We + Hdp))
            curved = use
            break
        if z is None:  # free moves without weight: the smallest step among the minimisers
            sw = np.sqrt(weights)
            z = np.linalg.lstsq(sw[:, None] * Z, -sw * (e + dp), rcond=None)[0]
        dU = dp + Z @ z
    HdU = weights * dU + (curvature @ dU if curved and curvature is not None else 0.0)
    lam = -(Ur @ ((Vr.T @ (We + HdU)) / s)) if r else np.zeros(c.size)
    return Step(dU, norm(c + J @ dU), lam, True)


def plan_step(
    c: FloatArray,
    J: FloatArray,
    U: FloatArray,
    target: FloatArray,
    weights: FloatArray,
    *,
    curvature: FloatArray | None = None,
    action_set: ActionSet | None = None,
    chain: tuple[str, ...] = ("daqp",),
    options: dict[str, dict[str, Any]] | None = None,
    rtol: float = 1e-10,
    qp_tol: float = 1e-9,
) -> Step:
    """Lexicographic re-plan on the linear prediction `c + J dU` of the stacked actions `U`.

    Level 1: the smallest `||c + J dU||`; level 2: the smallest `sum_i weights_i (U + dU -
    target)_i^2` among level 1's minimisers (the residual vector `J dU` held), every move of
    `U + dU` in `action_set` (if any) in both levels. Zero weights leave variables free; among
    the level-2 minimisers the smallest step is returned. `curvature` (the constraints' part of
    the Lagrangian's Hessian) turns the Gauss-Newton step into a Newton step where it is
    positive definite on the null space of `J`. Without a set, or when the unbounded step stays
    in it, the step is closed form; otherwise the two QPs of `TwoLevelQP` on the condensed data
    `r(V) = J V + (c - J U)` of the new actions `V = U + dU` (feasibility tolerance `qp_tol`),
    polished in closed form on their active bounds.
    """
    step = _null_space_step(c, J, U - target, weights, curvature, rtol)
    if action_set is None:
        return step
    nu = action_set.nu
    C, d = action_set.rows
    if not d.size or float(np.max((U + step.dU).reshape(-1, nu) @ C.T - d)) <= 0.0:
        return step
    qp = TwoLevelQP(
        J, action_set, weights, chain=chain, options=options or {}, tol=qp_tol, rank_rtol=rtol
    )
    b = c - J @ U
    try:
        sol = qp.solve(b, target, qp_tol * (1.0 + norm(b)), U)
    except SolverError as exc:
        failed = (("two-level QP", str(exc)),)
        return Step(np.zeros(U.shape[0]), norm(c), None, False, None, False, failed)
    attempts = tuple((f"{backend} (level {level})", why) for level, backend, why in sol.attempts)
    dU = sol.moves - U
    step = Step(dU, norm(c + J @ dU), None, True, sol.solver, sol.fell_back, attempts)
    if action_set.is_box:
        n = U.shape[0] // nu
        lower, upper = np.tile(action_set.lower, n), np.tile(action_set.upper, n)
        step = _polish(step, c, J, U, target, weights, lower, upper, rtol)
    return step


def _polish(
    step: Step,
    c: FloatArray,
    J: FloatArray,
    U: FloatArray,
    target: FloatArray,
    weights: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    rtol: float,
) -> Step:
    """Re-solve the QPs' step in closed form on their active set (the bounds they hit).

    A QP's residual is only as exact as its objective `||c + J dU||^2` resolves, about the
    square root of round-off; with the moves at their bounds fixed, the free ones solve the
    same lexicographic problem exactly. Kept when it stays inside the bounds and is no worse.
    """
    V = U + step.dU
    scale = 1e-9 * (1.0 + np.abs(V))
    active = (lower + scale >= V) | (upper - scale <= V)
    free = ~active
    if not free.any():
        return step
    dU = step.dU.copy()
    # The moves at a bound sit on it exactly (a QP returns them within its tolerance).
    dU[active] = np.clip(V[active], lower[active], upper[active]) - U[active]
    rest = c + J[:, active] @ dU[active]
    sub = _null_space_step(rest, J[:, free], (U - target)[free], weights[free], None, rtol)
    dU[free] = sub.dU
    V = U + dU
    if not (np.all(lower <= V) and np.all(upper >= V)) or sub.residual > step.residual:
        return step
    return Step(
        dU, norm(c + J @ dU), None, True, step.solver, step.fell_back,
        step.attempts,
    )  # fmt: skip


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
        compile: compile the CasADi functions of every stage to C now, into a shared library
            cached on disk (`adrctl.models.codegen`; needs a C compiler): the same numbers,
            about 10x faster evaluations, a one-time build of seconds to a minute per model
            and schedule. False: CasADi's virtual machine, no compiler needed.

    Raises:
        ModelError: a schedule on another model.
        ConfigError: bad options, or `compile=True` without a C compiler.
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
        compile: bool = False,
    ) -> None:
        self.functions = HorizonFunctions(model, schedule)
        self.model, self.schedule = model, schedule
        self.nx, self.nu, self.horizon = model.nx, model.nu, schedule.horizon
        # Finite numbers (NaN passed `value < 0` and broke the QPs or the convergence test).
        spread, tol, step_tol = (
            check_number(name, value, low=0.0, error=ConfigError)
            for name, value in (("spread", spread), ("tol", tol), ("step_tol", step_tol))
        )
        trust = check_number("trust", trust, low=0.0, low_open=True, error=ConfigError)
        iterations = check_integer("iterations", iterations, low=1, error=ConfigError)
        rtol = check_number(
            "rtol", rtol, low=0.0, high=1.0, low_open=True, high_open=True, error=ConfigError
        )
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
        self._solver_options = solver_options
        self._projector: LexicographicProjector | None = None
        self._no_p = readonly(np.zeros((model.nu, 0)))
        self.solver = self._chain[0]
        self.action_set = action_set
        self.spread, self.iterations, self.tol = float(spread), iterations, float(tol)
        self.step_tol, self.rtol, self.trust = float(step_tol), rtol, float(trust)
        self.t0 = check_time("t0", t0, 0, 2**62)
        self._prediction: FloatArray | None = None
        self._predicted_t = -1
        self._last: _Evaluation | None = None  # the final evaluation of the previous step
        # The warm start a call at time t began with, (t, prediction, last): a repeated call
        # at the same t (a preview, `ADRSafetyWrapper.correct`, then the step) starts from it.
        self._previous: tuple[int, FloatArray | None, _Evaluation | None] | None = None
        self._evaluators: dict[tuple[int, str], Evaluator] = {}
        self._weights: dict[int, FloatArray] = {}  # the weights of n remaining moves
        check_flag("compile", compile)
        self.compiled = compile
        if compile:
            self.functions.compile()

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
        self._previous = None

    def correct(self, t: int, x: Any, a: Any) -> Correction:
        """Correct the policy action `a` at absolute time `t` and state `x` (see module doc).

        A repeated call at the same `t` (a preview, then the step) starts from the same warm
        start as the first and, for the same `x` and `a`, returns the same correction.

        Raises:
            DimensionError: a non-integer `t`, wrong shapes or non-finite `x` or `a`.
            ModelError: constraints were added to the schedule after the layer was built.
        """
        t = check_time("t", t, 0, 2**62)
        self.functions.check_current()
        x = check_array_fast("x", x, (self.nx,))
        a = check_array_fast("a", a, (self.nu,)).copy()  # returned as the action when passing
        k = t - self.t0
        T, nu = self.horizon, self.nu
        if not 0 <= k < T or self.functions.remaining_rows(k) == 0:
            self.reset()
            if k == T and self.functions.rows[T]:  # the terminal rows, as the linear layer
                res = norm(np.asarray(self.functions.terminal(x), dtype=np.float64).ravel())
                return self._passed(a, "pass" if res <= self.tol else "infeasible", res)
            return self._passed(a)
        n = T - k
        if self.action_set is not None:  # huge coordinates first near the set, as the linear
            a = self.action_set.bring_near(a)  # layer does (`FAR` set sizes; keeps QP data finite)
        fun = self._evaluator(k, kind="residual")
        live = self.functions.live_rows(k)  # None: every row; else the rows the actions affect
        previous = self._previous
        if self._predicted_t != t and previous is not None and previous[0] == t:
            # A second call at the same t: the same start as the first (same result).
            self._predicted_t, self._prediction, self._last = t, previous[1], previous[2]
        self._previous = (t, self._prediction, self._last)
        last = self._last
        warm = self._prediction is not None and self._predicted_t == t
        if self._prediction is not None and warm:
            U = self._prediction.ravel().copy()
        else:
            U = _repeat(a, n)
        if self.action_set is not None:  # start inside the set: the steps keep it there
            U = np.clip(U, _repeat(self.action_set.lower, n), _repeat(self.action_set.upper, n))
        target = _repeat(a, n)
        weights = self._weights.get(n)
        if weights is None:
            weights = self._weights[n] = np.full(n * nu, self.spread)
            weights[:nu] = 1.0
            weights.setflags(write=False)
        if (
            warm
            and last is not None
            and self.action_set is None
            and float(np.abs(x - last.x_next).max()) <= 1e-13 * (1.0 + float(np.abs(x).max()))
        ):
            # The state is the one predicted: the previous evaluation's rows of stages k..T and
            # columns of the remaining actions are this step's linearisation.
            drop = self.functions.rows[k - 1]
            evaluation = _Evaluation.of(last.c_all[drop:], last.J_all[drop:, nu:], None, None, live)
        else:
            evaluation = _evaluate(fun, x, U, None, live)
        c, J = evaluation.c, evaluation.J
        # Rows no remaining action affects keep their residual through the step: `dead` is its
        # norm, combined with every residual below (the steps work on the other rows).
        dead = 0.0
        if live is not None:
            dead = norm(np.delete(evaluation.c_all, live))

        def total(r: FloatArray) -> float:
            # ||c|| over every row: the rows the steps work on, and the constant rest.
            return math.hypot(norm(r), dead)

        if not np.any(J):  # no remaining constraint depends on the actions
            self.reset()
            res = total(c)
            status = "pass" if res <= self.tol else "infeasible"
            return self._passed(a, status, res, n)
        # The start (inside the set): returned instead of a worse end if it met the constraints.
        start_U, start_eval, start_res = U, evaluation, total(c)
        newton = self._evaluator(k, kind="newton")
        curvature: FloatArray | None = None
        self._last = None
        lin_error, outside = 0.0, False
        status, step = "not converged", None
        solver, fell_back = None, False
        attempts: tuple[tuple[str, str], ...] = ()
        it, restoring, first, rho = 0, False, 0.0, 0.0
        positive = self.spread > 0.0  # every weight positive
        to_go = res = total(c)
        norm_U = norm(U)
        # (point, objective, ||r||_1) of the last point the merit function was evaluated at
        parts: tuple[Any, float, float] | None = None

        def merit(V: FloatArray, r: FloatArray, least_squares: bool) -> float:
            # Level 1 (constraints out of reach): the squared residual; restoration: the
            # residual; otherwise the exact penalty function of the problem (the rows no action
            # affects add a constant to each, left out). The parts of the last point evaluated
            # are kept: the accepted trial is the next iteration's start.
            nonlocal parts
            if least_squares:
                return float(r @ r)
            if parts is not None and parts[0] is V:
                f, h = parts[1], parts[2]
            else:
                d = V - target
                f, h = 0.5 * float(d @ (weights * d)), float(np.abs(r).sum())
                parts = (V, f, h)
            return h if restoring else f + rho * h

        chord: FloatArray | None = None  # W^-1 J' (J W^-1 J')^+ of a frozen Jacobian
        values = self._evaluator(k, kind="values") if self.action_set is None else None
        while it < self.iterations:
            if chord is not None and values is not None:
                # Chord step: the constraints restored with the last Jacobian, frozen; only the
                # residual is evaluated. Kept while it contracts the residual by half.
                V = U - chord @ c
                out = values.evaluate(x, V)
                it += 1
                trial_eval = _Evaluation.of(
                    out[0].ravel().copy(), evaluation.J_all, out[1][:, 1].copy(), None, live
                )
                res_new = total(trial_eval.c)
                if math.isfinite(res_new) and res_new <= 0.5 * res:
                    U, c, res = V, trial_eval.c, res_new
                    self._last = evaluation = trial_eval
                    if res <= self.tol:
                        status = "exact"
                        break
                    continue
                chord, curvature = None, None  # not contracting: back to full steps from U
                evaluation = _evaluate(fun, x, U, None, live)
                c, J = evaluation.c, evaluation.J
                continue
            # Step 1 re-plans on the linearisation (Gauss-Newton); the next ones are Newton steps
            # with the previous step's multipliers, each damped until the exact penalty
            # function decreases. The last quarter of the budget (and any Newton step longer
            # than the re-plan) switches to restoration: Gauss-Newton steps back onto the
            # constraints with the smallest weighted change, which converge quadratically.
            step = plan_step(
                c, J, U, U if restoring else target, weights,
                curvature=None if restoring else curvature,
                action_set=self.action_set, chain=self._chain, options=self._options,
                rtol=self.rtol,
            )  # fmt: skip
            size = norm(step.dU)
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
                    action_set=self.action_set,
                    rtol=self.rtol,
                )
                size = norm(step.dU)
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
            to_go = math.hypot(step.residual, dead)
            least_squares = to_go > self.tol
            phi0 = merit(U, c, least_squares)
            alpha = 1.0
            # In Newton's quadratic regime (a step below sqrt(step_tol)) the next step would be
            # below step_tol: no curvature is needed any more, chord steps finish the job.
            near = size <= math.sqrt(self.step_tol) * (1.0 + norm_U) and it > 1
            use_curvature = lam is not None and not restoring and not near
            full_fun = newton if use_curvature else fun
            full_lam = lam if use_curvature else None
            for trial in range(_BACKTRACKS + 1):
                V = U + alpha * step.dU
                if trial == 0 or values is None:
                    evaluation = _evaluate(full_fun, x, V, full_lam, live)
                    r = evaluation.c
                else:  # a shorter trial: the residual alone decides (Jacobian once accepted)
                    r = values.evaluate(x, V)[0].ravel()
                    r = r.copy() if live is None else r[live]
                if it == 1 and trial == 0:
                    lin_error = norm(r - (c + J @ step.dU))
                    first_order = float(np.linalg.norm(J)) * size  # Frobenius: cheap bound
                    outside = lin_error > self.trust * max(first_order, self.tol)
                if merit(V, r, least_squares) <= phi0 + 1e-12 * (1.0 + abs(phi0)):
                    break
                alpha *= 0.5
            if alpha < 1.0 and values is not None:
                evaluation = _evaluate(full_fun, x, V, full_lam, live)
            U, c, J, curvature = V, evaluation.c, evaluation.J, evaluation.curvature
            self._last = evaluation
            size *= alpha
            res, norm_U = total(c), norm(U)
            small = size <= self.step_tol * (1.0 + norm_U) or (near and alpha == 1.0)
            if res <= self.tol and (small or restoring):
                status = "exact"
                break
            if small and to_go > self.tol:
                status = "infeasible"
                break
            if res > self.tol and it >= self.iterations - self.iterations // 4:
                restoring = True  # the last quarter of the steps only restores the constraints
            if values is not None and small and alpha == 1.0 and positive:
                # Optimal to step_tol: the chord steps only remove the residual left.
                chord = _chord(J, weights, self.rtol)
        res = total(c)
        if status == "not converged" and res <= self.tol:
            status = "exact"
        if status in ("infeasible", "not converged") and start_res <= self.tol:
            # The steps left a prediction that met the constraints (a penalty too small for the
            # bounds' multipliers, say): never return worse than it.
            U, c, res, to_go, status = start_U, start_eval.c, start_res, start_res, "exact"
            self._last = start_eval if start_eval.x_next is not None else None
        if outside and status != "failed":
            warnings.warn(
                "NonlinearSafetyLayer: a re-plan left the region where the linear prediction "
                "matched the model (see Correction.linearization_error); increase spread",
                NonlinearityWarning,
                stacklevel=2,
            )
        if step is None:
            to_go = res
        prediction = U.reshape(n, nu)
        self._prediction, self._predicted_t = prediction[1:].copy(), t + 1
        if n == 1:
            self._prediction = None
        return Correction(
            action=prediction[0].copy(),
            status=status,
            violation=res,
            violation_to_go=float(to_go),
            solver=solver,
            fell_back=fell_back,
            attempts=attempts,
            planned=prediction.copy(),
            nonlinear=NonlinearDetails(res, it, lin_error, outside),
        )

    def _passed(
        self, a: FloatArray, status: str = "pass", res: float = 0.0, n: int = 0
    ) -> Correction:
        """The policy's action passed, projected onto the set first when it lies outside.

        As the linear layer: a step that no constraint constrains still keeps the action in
        the set ("projected"; "failed" if no backend could project it, the action then left
        as it is).
        """
        projector = self._set_projector()
        if projector is None:
            return _passed(a, status, res, n)
        a = projector.action_set.bring_near(a)
        if projector.gap(a) <= projector.tol:
            return _passed(a, status, res, n)
        proj = projector.project(a, self._no_p)
        found = proj.found
        action = proj.action if found else a
        if status == "pass":
            status = "projected" if found else "failed"
        attempts = proj.levels[0].attempts + proj.levels[1].attempts
        return Correction(
            action=action,
            status=status,
            violation=res,
            violation_to_go=res,
            solver=proj.solver,
            fell_back=proj.fell_back,
            attempts=attempts,
            planned=np.tile(action, (n, 1)),
            nonlinear=NonlinearDetails(res, 0, 0.0, False),
        )

    def _set_projector(self) -> LexicographicProjector | None:
        """The Euclidean projection onto the action set (built at first use); None: no set."""
        if self.action_set is None:
            return None
        if self._projector is None:
            self._projector = LexicographicProjector(
                self.action_set,
                self._chain[0],
                fallback=self._chain[1:],
                solver_options=self._solver_options,
            )
        return self._projector

    def __repr__(self) -> str:
        return (
            f"NonlinearSafetyLayer({self.model.name!r}, horizon={self.horizon}, "
            f"spread={self.spread:g}, iterations={self.iterations}, tol={self.tol:g}, "
            f"action_set={self.action_set!r})"
        )


class _Evaluation(NamedTuple):
    """The model along a prediction.

    Residual and Jacobian on the rows the actions affect (`c`, `J`) and on all rows (`c_all`,
    `J_all`), the predicted next state, the curvature.
    """

    c: FloatArray
    J: FloatArray
    x_next: FloatArray | None
    curvature: FloatArray | None
    c_all: FloatArray
    J_all: FloatArray

    @staticmethod
    def of(
        c_all: FloatArray,
        J_all: FloatArray,
        x_next: FloatArray | None,
        curvature: FloatArray | None,
        live: Any,
    ) -> _Evaluation:
        """The evaluation of all rows `c_all`, `J_all`, restricted to the rows `live`."""
        if live is None:
            return _Evaluation(c_all, J_all, x_next, curvature, c_all, J_all)
        return _Evaluation(c_all[live], J_all[live], x_next, curvature, c_all, J_all)


def _evaluate(
    fun: Evaluator, x: FloatArray, U: FloatArray, lam: FloatArray | None, live: Any
) -> _Evaluation:
    if lam is None:
        out = fun.evaluate(x, U)
    elif live is None:
        out = fun.evaluate(x, U, lam)
    else:  # the rows no action affects have no multiplier (their curvature does not matter)
        lam_all = np.zeros(fun.fun.size1_in(2))
        lam_all[live] = lam
        out = fun.evaluate(x, U, lam_all)
    c, J = out[0].ravel().copy(), out[1].copy()
    if not math.isfinite(float(c.sum()) + float(J.sum())):  # sums: no overflow of squares
        raise ModelError("the model's rollout from x under the predicted actions is not finite")
    # A non-finite curvature (or one whose sum overflows) is dropped: a Gauss-Newton step.
    L = out[3].copy() if lam is not None else None
    if L is not None and not math.isfinite(float(L.sum())):
        L = None
    return _Evaluation.of(c, J, out[2][:, 1].copy(), L, live)


def _repeat(v: FloatArray, n: int) -> FloatArray:
    """`np.tile(v, n)` of a vector (a third of its cost)."""
    out = np.empty((n, v.size))
    out[:] = v
    return out.reshape(-1)


def _passed(a: FloatArray, status: str = "pass", res: float = 0.0, n: int = 0) -> Correction:
    return Correction(
        action=a,
        status=status,
        violation=res,
        violation_to_go=res,
        planned=np.tile(a, (n, 1)),
        nonlinear=NonlinearDetails(res, 0, 0.0, False),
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
