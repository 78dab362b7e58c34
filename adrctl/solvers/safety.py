"""`SafetyLayer`: the one per-step safety path on plain arrays (exact, one-step or lookahead).

Three modes, one contract (`SafetyLayer.correct(t, x, a) -> Correction`):

* no action set: exactly `ADRPlan.correct`, bit for bit (paper Section 4);
* an action set and `lookahead=False`: ADR, then the lexicographic projection onto the set
  (paper Section 5.2, `LexicographicProjector`), one step at a time;
* an action set and `lookahead=True` (the default): the two QPs of `adrctl.solvers.lookahead`
  over the remaining moves, so that a bounded constraint ahead is approached early enough.

Every mode reports the same numbers: `violation` is the plan's stacked residual
`||Na a + Ns x + n1||` at the executed action (the smallest violation of the stages t..T still
reachable after it, were the later actions unbounded), and `violation_to_go` is the smallest
total violation reachable from `x` with the actions the mode allows (see `Correction`).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from adrctl._validation import (
    FloatArray,
    check_array,
    check_array_fast,
    check_flag,
    check_time,
    norm,
)
from adrctl.errors import ConfigError, DimensionError, SolverError
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.solvers._backends import backend_chain, backend_options, readonly
from adrctl.solvers.action_sets import FAR, ActionSet
from adrctl.solvers.adr import DEFAULT_RTOL, ADRPlan
from adrctl.solvers.correction import (
    NO_ATTEMPTS,
    STATUSES,
    Correction,
    NonlinearDetails,
)
from adrctl.solvers.lexqp import _INSIDE, LexicographicProjector, Metric, Projection
from adrctl.solvers.lookahead import (
    Lookahead,
    LookaheadSolution,
    check_positive,
    check_weight,
    same_rows,
)

if TYPE_CHECKING:
    from adrctl.solvers.nonlinear import NonlinearSafetyLayer

_F64 = np.dtype(np.float64)


class _Unbuilt:
    """Marks a stage whose lookahead is not built yet; one instance, kept by pickling."""

    def __reduce__(self) -> str:
        return "_UNBUILT"


_UNBUILT: Any = _Unbuilt()


class SafetyLayer:
    """The per-step safety correction of any policy's action, on plain arrays.

    Args:
        dynamics: one `LinearDynamics`, or one per stage of `constraints`.
        constraints: the stage and terminal constraints; stage 0 applies at absolute time `t0`.
        action_set: the set D actions must lie in (`Box`, `Polytope`, ...), or None.
        lookahead: with a set, plan the remaining moves (two QPs per step) instead of the
            paper's one-step correction; ignored without a set.
        spread: lookahead only, weight of the future moves' distance to the policy's action
            (0: change the current action as little as possible; > 0: spread the correction
            over the remaining moves).
        solver: primary qpsolvers backend of the QPs.
        rtol: rank tolerance of the ADR plan.
        t0: absolute time of stage 0 (sudden constraints: earlier steps pass unchanged).
        fallback: backends tried after `solver` (None: the installed defaults; (): none).
        tol: feasibility tolerance: of the set [action units] and of the constraints (a
            `violation_to_go` above `tol` times the rows' size, see `threshold`, is
            "infeasible").
        metric: one-step mode only, the projector's level-1 metric ("paper" or "residual").
        solver_options: per-backend settings merged over the defaults.
        reuse: a layer of the same dynamics, constraint rows (`Gs`, `Ga`, `GsT`), set object
            and options, whose lookahead matrices are shared when only `g1`, `g1T` differ
            (checked; otherwise everything is built anew). A task whose target moves at every
            reset then pays only for the new offsets.

    Raises:
        DimensionError: mismatched sizes or a bad time.
        ConfigError: a bad `lookahead`, `spread`, `tol` or `metric`.
        SolverError: an unknown backend name.
    """

    def __init__(
        self,
        dynamics: LinearDynamics | Sequence[LinearDynamics],
        constraints: LinearConstraints,
        action_set: ActionSet | None = None,
        *,
        lookahead: bool = True,
        spread: float = 0.0,
        solver: str = "daqp",
        rtol: float = DEFAULT_RTOL,
        t0: int = 0,
        fallback: Sequence[str] | None = None,
        tol: float = 1e-9,
        metric: Metric = "paper",
        solver_options: Mapping[str, Mapping[str, Any]] | None = None,
        reuse: SafetyLayer | None = None,
    ) -> None:
        if reuse is not None and not isinstance(reuse, SafetyLayer):
            raise ConfigError(f"reuse: expected None or a SafetyLayer, got {type(reuse).__name__}")
        if action_set is not None and not isinstance(action_set, ActionSet):
            raise DimensionError(
                "action_set: expected None, a Box, Polytope or intersection, "
                f"got {type(action_set).__name__}"
            )
        check_flag("lookahead", lookahead)
        self.spread = check_weight("spread", spread)
        self.tol = check_positive("tol", tol)
        if not isinstance(metric, str) or metric not in ("paper", "residual"):
            shown = repr(metric) if isinstance(metric, str) else type(metric).__name__
            raise ConfigError(f"metric: expected 'paper' or 'residual', got {shown}")
        source: ADRPlan | None = None if reuse is None else reuse.plan
        self.plan: ADRPlan = _plan(dynamics, constraints, rtol, t0, source)
        plan = self.plan
        if action_set is not None and action_set.nu != plan.nu:
            raise DimensionError(
                f"action_set: expected a set in R^{plan.nu} like the constraints, "
                f"got R^{action_set.nu}"
            )
        self.action_set = action_set
        #: The actions' size in `threshold`: the set's scale (`ActionSet.scale`), 1 without one.
        self._action_size = 1.0 if action_set is None else float(action_set.scale)
        self.lookahead = bool(lookahead) and action_set is not None
        self.nx, self.nu, self.t0, self.horizon = plan.nx, plan.nu, plan.t0, plan.horizon
        self.solver = solver
        self.projector: LexicographicProjector | None = None
        if action_set is not None:
            self.projector = LexicographicProjector(
                action_set,
                solver,
                metric=metric,
                fallback=fallback,
                tol=tol,
                solver_options=solver_options,
            )
        elif reuse is None:  # no QP to run, but a wrong name is wrong with or without a set
            backend_options(backend_chain(solver, fallback), solver_options)
        self.solver = self.projector.solver if self.projector is not None else solver
        # Per stage: the rows' size behind the "infeasible" threshold, and the lookahead QPs.
        # `||Ns||` depends on the matrices only: shared with `reuse` when its plan was retargeted.
        # Norms without overflow (`norm` scales): rows of 1e154 and more have no finite square.
        shared = reuse is not None and reuse.plan.Ns is plan.Ns
        self._ns: list[float] = (
            reuse._ns if reuse is not None and shared else [norm(N.ravel()) for N in plan.Ns]
        )
        self._size = [
            1.0 + math.hypot(ns, norm(n1)) for ns, n1 in zip(self._ns, plan.n1, strict=True)
        ]
        # Lookahead QPs per stage, built on first use (`_look`): a stage never reached costs
        # nothing. `_templates` are those of a compatible earlier layer (`reuse`), retargeted.
        self._looks: list[Any] = [_UNBUILT] * plan.horizon
        self._templates: list[Any] | None = None
        self._lookahead_args: dict[str, Any] = {
            "spread": spread, "solver": solver, "fallback": fallback,
            "solver_options": solver_options, "tol": tol,
        }  # fmt: skip
        self._options = (spread, solver, None if fallback is None else tuple(fallback), tol,
                         repr(solver_options))  # fmt: skip
        # The lookahead weighs the rows as the plan does (equilibrated, see `ADRPlan`).
        self._rows: LinearConstraints | None = None
        if self.lookahead:  # the plan knows whether a row is rescaled (equilibrate's identity)
            rows = plan.constraints
            self._rows = rows if plan.row_weights is None else rows.equilibrate().constraints
        if self.lookahead and reuse is not None and self._can_reuse(reuse):
            self._templates = [
                look if look is not _UNBUILT else template
                for look, template in zip(
                    reuse._looks, reuse._templates or [_UNBUILT] * plan.horizon, strict=True
                )
            ]
        self._exact_status = [
            "exact" if k < plan.horizon and plan.rank[k] > 0 else "pass"
            for k in range(plan.horizon + 1)
        ]
        # Boxes: actions within FAR set sizes of the box need no `bring_near` (`correct`); the
        # size is the one `ActionSet.bring_near` uses (the scale alone for a box unbounded
        # somewhere, whose radius is infinite: actions were then never brought near).
        self._far: float | None = None
        if action_set is not None and action_set.is_box:
            box = action_set.bounding_box()
            self._far = FAR * max(action_set.scale, box.radius if box.bounded else 0.0)
        self._no_p = readonly(np.zeros((plan.nu, 0)))
        self._shape = (plan.nu,)
        self._xshape = (plan.nx,)

    @staticmethod
    def from_model(
        model: Any, schedule: Any, action_set: ActionSet | None = None, **options: Any
    ) -> NonlinearSafetyLayer:
        """The safety layer of a nonlinear `SymbolicModel` and `ConstraintSchedule`.

        Returns a `NonlinearSafetyLayer` (`adrctl.solvers.nonlinear`): the same
        `correct(t, x, a) -> Correction` contract, with `nonlinear_residual`, `iterations` and
        status "not converged" (`Correction.nonlinear`). `options` are its keyword arguments
        (`spread`, `iterations`, `tol`, `solver`, ...); `lookahead=True` is accepted (the
        nonlinear layer always plans the remaining moves).

        Raises:
            ConfigError: `lookahead=False`: the nonlinear layer has no one-step mode.
        """
        from adrctl.solvers.nonlinear import NonlinearSafetyLayer

        if "lookahead" in options and check_flag("lookahead", options.pop("lookahead")) is False:
            raise ConfigError(
                "lookahead: expected True for a nonlinear model (the nonlinear layer always "
                "plans the remaining moves; it has no one-step mode), got False"
            )
        return NonlinearSafetyLayer(model, schedule, action_set, **options)

    # -- helpers ------------------------------------------------------------------------------

    def _can_reuse(self, other: SafetyLayer) -> bool:
        """Whether `other`'s lookahead matrices hold for this layer (only g1, g1T differ)."""
        mine, theirs = self.plan, other.plan
        return (
            other.action_set is self.action_set
            and other._options == self._options
            and (theirs.t0, theirs.horizon) == (mine.t0, mine.horizon)
            and len(theirs.dynamics) == len(mine.dynamics)
            and all(p is q for p, q in zip(theirs.dynamics, mine.dynamics, strict=True))
            and self._rows is not None
            and other._rows is not None
            and same_rows(other._rows, self._rows)
        )

    def _look(self, k: int) -> Lookahead | None:
        """The lookahead QPs of stage k (None when no remaining move affects a constraint)."""
        look = self._looks[k]
        if look is not _UNBUILT:
            return look
        rows, action_set = self._rows, self.action_set
        if rows is None or action_set is None:  # pragma: no cover - guarded by callers
            return None
        template = self._templates[k] if self._templates is not None else _UNBUILT
        if template is None:
            built: Lookahead | None = None
        elif template is not _UNBUILT:
            built = template.retarget(rows, checked=True)
        else:
            fresh = Lookahead(self.plan.dynamics, rows, action_set, start=k, **self._lookahead_args)
            built = fresh if fresh.moves else None
        self._looks[k] = built
        return built

    def threshold(self, t: int, x: FloatArray) -> float:
        """The violation above which stage `t`'s constraints count as missed from `x`.

        `tol * (1 + ||[Ns n1]||_F) * max(1, s, ||x||_inf)`, relative to the stacked rows' size,
        where `s` is the action set's scale (`ActionSet.scale`, 1 without a set): the plan's
        moves are as large as the set, and so is the round-off of their residual (a safe
        action of 5e9 in `Box(-1e10, 1e10)` leaves 2e-6 of it).

        Two limits of this test: the size leaves out the action coefficients `Na`, so with
        coefficients far above the state rows (1e8 against 1) the round-off of `Na a` can pass
        the threshold and a reachable stage reads "infeasible" (scale the actions); and the
        `1 +` makes it absolute for data below about `tol` in size (rows of 1e-10 that
        contradict each other by 1e-10 count as met).
        """
        if type(t) is not int:  # the callers inside pass checked ints
            t = check_time("t", t, -(2**62), 2**62)
        if type(x) is not np.ndarray or x.dtype is not _F64 or x.shape != self._xshape:
            x = check_array("x", x, self._xshape)
        k = t - self.t0
        size = self._size[k] if 0 <= k < self.horizon else 1.0
        scale = float(np.abs(x).max(initial=0.0))
        if not scale < math.inf:  # NaN or inf (named by the check): off the hot path
            check_array("x", x, self._xshape)
        return self.tol * size * max(self._action_size, scale)

    def _inputs(self, t: Any, x: Any, a: Any) -> tuple[int, FloatArray, FloatArray]:
        """`t`, `x`, `a` checked; float64 arrays of the right shape and finite take no copy."""
        if type(t) is not int:
            t = check_time("t", t, -(2**62), 2**62)
        x = check_array_fast("x", x, self._xshape)
        if type(a) is np.ndarray and a.dtype.kind not in "fiub":
            raise DimensionError(f"a: expected a real array, got dtype {a.dtype}")
        a = check_array_fast("a", a, self._shape)
        return t, x, a

    # -- the correction -----------------------------------------------------------------------

    def correct(self, t: int, x: Any, a: Any) -> Correction:
        """The safe action at absolute time `t` from state `x` for the policy's action `a`.

        Args:
            t: absolute time step.
            x: state, shape (nx,).
            a: the policy's action, shape (nu,); never modified.

        With a set, coordinates of `a` beyond `FAR` (1e6) set sizes outside the set's bounding
        box are first moved to that distance (`ActionSet.bring_near`), so that huge actions
        (up to the float64 maximum) still give the exact constraint part.

        Raises:
            DimensionError: a bad time, shapes, or non-finite, complex or string values.
            SolverError: no QP backend could give any action in the set (level 1 of the
                projection or of the lookahead failed on every backend, and the other mode's
                fallback too).
        """
        plan = self.plan
        if self.action_set is None:
            out = plan.correct(t, x, a)  # checks t, x and a
            if type(x) is not np.ndarray or x.dtype is not _F64:
                x = check_array("x", x, self._xshape)
            if type(t) is not int:  # numpy integers: int8 arithmetic would wrap below
                t = int(t)
            k = t - self.t0
            if not 0 <= k <= self.horizon:
                return Correction(out, "pass", 0.0, 0.0)
            residual = plan.residual_to_go(t, x)
            status = self._exact_status[k]
            if residual > self.tol and residual > self.threshold(t, x):
                status = "infeasible"
            return Correction(out, status, residual, residual)
        t, x, a = self._inputs(t, x, a)
        # Huge actions first come near the set: ADR's own output would lose the constraint
        # part to round-off (a_hat = P y + Z Z^T a with |a| ~ 1e300).
        projector = self.projector
        if self._far is None or projector is None or projector.gap(a) > self._far:
            a = self.action_set.bring_near(a)
        k = t - self.t0
        look = self._look(k) if self.lookahead and 0 <= k < self.horizon else None
        if look is not None:
            return self._lookahead(look, t, x, a)
        return self._one_step(t, x, a)

    def _one_step(self, t: int, x: FloatArray, a: FloatArray) -> Correction:
        """Paper Section 5.2: ADR, then the lexicographic projection onto the set."""
        plan, projector = self.plan, self.projector
        if projector is None:  # pragma: no cover - guarded by correct
            raise SolverError("one-step correction without an action set")
        a_hat = plan.correct(t, x, a)
        k = t - self.t0
        inside = 0 <= k < self.horizon
        ranked = inside and plan.rank[k] > 0
        gap = projector.gap(a_hat)
        if gap <= projector.tol:
            violation = plan.residual_to_go(t, x)
            status = "inside" if ranked else "pass"
            solver, fell_back, attempts = None, False, NO_ATTEMPTS
            action = a_hat
        else:
            P = plan.P[k] if ranked else self._no_p
            proj = projector.project(
                a_hat, P, weights=plan.S[k] if ranked else None,
                constraint_part=_constraint_part(plan, t, x) if ranked else None,
            )  # fmt: skip
            action = proj.action
            # Outside the stages (at the terminal time above all) no action moves the rows
            # left: the violation is the residual to go, as on the inside path.
            violation = plan.stage_violation(t, x, action) if inside else plan.residual_to_go(t, x)
            status = "projected" if proj.found else "failed"
            solver, fell_back = proj.solver, proj.fell_back
            attempts = proj.levels[0].attempts + proj.levels[1].attempts
        if status != "failed" and violation > self.tol and violation > self.threshold(t, x):
            status = "infeasible"
        return Correction(action, status, violation, violation, solver, fell_back, attempts)

    def _lookahead(self, look: Lookahead, t: int, x: FloatArray, a: FloatArray) -> Correction:
        try:
            sol = look.solve_unchecked(x, a, None)
        except SolverError as exc:
            # No plan in the set: the one-step correction still gives an action in it.
            step = self._one_step(t, x, a)
            attempts = (("lookahead", str(exc)), *step.attempts)
            return Correction(
                step.action, "failed", step.violation, step.violation_to_go, step.solver,
                True, attempts,
            )  # fmt: skip
        violation = self.plan.stage_violation(t, x, sol.action)
        togo = sol.violation_to_go
        status = "lookahead"
        if sol.missed:
            status = "infeasible"
        elif not sol.level2_found:
            status = "failed"
        attempts = tuple(
            (f"{backend} (level {level})", why) for level, backend, why in sol.attempts
        )
        return Correction(
            sol.action, status, violation, togo, sol.solver, sol.fell_back, attempts, sol.actions
        )

    def correct_batch(self, t: int, X: Any, A: Any) -> FloatArray:
        """Corrected actions of N states and actions at one time: row i is `correct(t, X[i], A[i])`.

        Without a set this is `ADRPlan.correct_batch` (one matrix product); with a set it
        corrects row by row.

        Raises:
            DimensionError: bad shapes or values.
        """
        if self.action_set is None:
            return self.plan.correct_batch(t, X, A)
        X = check_array("X", X, (None, self.nx))
        A = check_array("A", A, (X.shape[0], self.nu))
        out = np.empty_like(A)
        for i in range(X.shape[0]):
            out[i] = self.correct(t, X[i], A[i]).action
        return out

    def violation_to_go(self, t: int, x: Any) -> float:
        """The smallest total violation of the remaining constraints reachable from `x` at `t`.

        Within the set in lookahead mode (level 1 of the lookahead); otherwise the plan's
        `||H x + h||`, which ignores the set (the one-step mode plans nothing ahead). NaN when
        level 1 fails on every backend (an ill-conditioned problem; `correct` then falls back
        to the one-step correction, status "failed"): unknown, never a guess.
        """
        t = check_time("t", t, -(2**62), 2**62)
        x = check_array("x", x, self._xshape)
        k = t - self.t0
        look = self._look(k) if self.lookahead and 0 <= k < self.horizon else None
        if look is None:
            return self.plan.residual_to_go(t, x)
        centre = self.action_set.bounding_box().center if self.action_set is not None else None
        a = np.zeros(self.nu) if centre is None else centre.copy()
        try:
            return look.solve(x, a).violation_to_go
        except SolverError:
            return math.nan

    def violation_to_go_rows(self, t: int, X: Any) -> FloatArray:
        """`violation_to_go(t, X[i])` for N rows `X` (N, nx), float64 (N,).

        One batched `||H X + h||` where the stage has no lookahead (equal up to the round-off
        of a matrix product against a mat-vec), else per row.

        Raises:
            DimensionError: a non-integer `t`, or `X` not a finite real (N, nx) array.
        """
        t = check_time("t", t, -(2**62), 2**62)
        X = check_array("X", X, (None, self.nx))
        k = t - self.t0
        if self.lookahead and 0 <= k < self.horizon and self._look(k) is not None:
            return np.array([self.violation_to_go(t, x) for x in X], dtype=_F64)
        out = self.plan.residual_to_go_rows(t, X)
        return np.zeros(X.shape[0]) if out is None else out

    def __repr__(self) -> str:
        mode = "exact" if self.action_set is None else "lookahead" if self.lookahead else "one-step"
        return (
            f"SafetyLayer(mode={mode!r}, horizon={self.horizon}, nx={self.nx}, nu={self.nu}, "
            f"t0={self.t0}, action_set={self.action_set!r}, solver={self.solver!r})"
        )

    # -- added for the vector wrappers (adrctl.rl.vector, adrctl.rl.sb3) ------------------------

    def correct_rows(
        self, t: int, X: Any, A: Any, layers: Sequence[SafetyLayer] | None = None
    ) -> BatchCorrection:
        """`correct(t, X[i], A[i])` for N rows at one time, batched where no QP runs.

        With `layers` (one per row), row i is `layers[i].correct(t, X[i], A[i])`: layers of
        this layer's set object and options whose plans share this plan's matrices
        (`ADRPlan.matrices`, plans made by `ADRPlan.retarget`, as `reuse` does), so that the
        rows differ only in their offsets and still share one batched product (checked).

        The rows `correct` answers with ADR's own action (no set; or one-step: the ADR action
        lies in the set) share one `ADRPlan.correct_batch` and one batched `||H x + h||`, with
        `correct`'s statuses and threshold; the others run `correct` one by one: the ADR action
        leaves the set, or the stage has a lookahead (it plans the bounded moves ahead, so its
        action can differ from ADR's even inside the set). Batched actions equal `correct`'s up
        to the round-off of a matrix product against a mat-vec (BLAS sums in another order).

        Raises:
            DimensionError: bad shapes or values.
            SolverError: as `correct`, for a row that runs it.
        """
        if type(t) is not int:
            t = check_time("t", t, -(2**62), 2**62)
        plan = self.plan
        k = t - self.t0
        offsets: FloatArray | None = None
        h_rows: FloatArray | None = None
        sizes: FloatArray | None = None
        if layers is not None:
            if not (isinstance(X, np.ndarray) and X.ndim == 2):
                X = check_array("X", X, (None, self.nx))
            rows = X.shape[0]
            if len(layers) != rows:
                raise DimensionError(
                    f"layers: expected one layer per row ({rows}), got {len(layers)}"
                )
            try:
                offsets, h_rows, sizes = self._row_offsets(layers, k)
            except AttributeError as exc:  # checked on failure only: a hot path of the wrappers
                bad = next(i for i, v in enumerate(layers) if not isinstance(v, SafetyLayer))
                raise DimensionError(
                    f"layers: expected a SafetyLayer per row, got {type(layers[bad]).__name__} "
                    f"at row {bad}"
                ) from exc
        if self.action_set is None:
            actions = plan.correct_batch(t, X, A, offsets)  # checks X and A
            if type(X) is not np.ndarray or X.dtype is not _F64:
                X = np.asarray(X, dtype=_F64)
            if type(A) is not np.ndarray or A.dtype is not _F64:
                A = np.asarray(A, dtype=_F64)
        else:  # as `correct`: huge actions first come near the set (elementwise, else identity)
            X = check_array("X", X, (None, self.nx))
            A = self.action_set.bring_near(check_array("A", A, (X.shape[0], self.nu)))
            actions = plan.correct_batch(t, X, A, offsets)
        n = X.shape[0]
        # Whether a stage has a lookahead depends on the matrices only (same for all layers).
        look = self._look(k) if self.lookahead and 0 <= k < self.horizon else None
        if look is not None:
            one_by_one: list[int] = list(range(n))
        elif self.action_set is None or self.projector is None:
            one_by_one = []
        else:
            C, d = self.action_set.rows
            gap = (actions @ C.T - d).max(axis=1, initial=-math.inf)
            one_by_one = np.flatnonzero(gap > self.projector.tol).tolist()
        ranked = 0 <= k < self.horizon and plan.rank[k] > 0
        status = ("exact" if self.action_set is None else "inside") if ranked else "pass"
        residual = plan.residual_to_go_rows(t, X, h_rows)
        violation = np.zeros(n) if residual is None else residual
        statuses: tuple[str, ...] = (status,) * n
        if residual is not None and n and violation.max() > self.tol:
            size: Any = self._size[k] if 0 <= k < self.horizon else 1.0
            if sizes is not None and 0 <= k < self.horizon:
                size = sizes
            threshold = self.tol * size * np.maximum(self._action_size, np.abs(X).max(axis=1))
            missed = np.flatnonzero((violation > self.tol) & (violation > threshold)).tolist()
            if missed:
                marked = list(statuses)
                for i in missed:
                    marked[i] = "infeasible"
                statuses = tuple(marked)
        singles: dict[int, Correction] = {}
        togo = violation.copy()
        if one_by_one:
            marked = list(statuses)
            for i in one_by_one:
                layer = self if layers is None else layers[i]
                c = singles[i] = layer.correct(t, X[i], A[i])
                actions[i], marked[i] = c.action, c.status
                violation[i], togo[i] = c.violation, c.violation_to_go
            statuses = tuple(marked)
        return BatchCorrection(actions, statuses, violation, togo, singles)

    def _row_offsets(
        self, layers: Sequence[SafetyLayer], k: int
    ) -> tuple[FloatArray | None, FloatArray | None, FloatArray | None]:
        """Per row of `layers` at stage k: the affine offsets, the `h` and the rows' sizes.

        Raises:
            ConfigError: a layer with other matrices, set object or options than this one.
        """
        token = self.plan.matrices
        for layer in layers:
            if layer is not self and (
                layer.plan.matrices is not token
                or layer.action_set is not self.action_set
                or layer._options != self._options
                or layer.lookahead != self.lookahead
            ):
                raise ConfigError(
                    "layers: expected layers whose plans share this plan's matrices "
                    "(ADRPlan.retarget) with the same set and options"
                )
        offsets = h_rows = sizes = None
        if 0 <= k < self.horizon and self.plan.rank[k] > 0:
            offsets = np.array([layer.plan._W[k][:, -1] for layer in layers])  # type: ignore[index]
        if 0 <= k <= self.horizon and self.plan.H[k].shape[0]:
            h_rows = np.array([layer.plan.h[k] for layer in layers])
        if 0 <= k < self.horizon:
            sizes = np.array([layer._size[k] for layer in layers])
        return offsets, h_rows, sizes


def _plan(
    dynamics: LinearDynamics | Sequence[LinearDynamics],
    constraints: LinearConstraints,
    rtol: float,
    t0: int,
    reuse: ADRPlan | None,
) -> ADRPlan:
    """`ADRPlan(dynamics, constraints, rtol=rtol, t0=t0)`, retargeted from `reuse` if it can be.

    `reuse.retarget` (new offsets only) when `reuse` has the same dynamics objects, `t0`,
    `rtol` and horizon; it builds a fresh plan itself when the rows differ.
    """
    if reuse is not None and isinstance(constraints, LinearConstraints):
        mine = (t0, rtol, constraints.horizon, constraints.nx, constraints.nu)
        if (reuse.t0, reuse.rtol, reuse.horizon, reuse.nx, reuse.nu) == mine:
            steps = (
                [dynamics] * constraints.horizon
                if isinstance(dynamics, LinearDynamics)
                else list(dynamics)
            )
            if len(steps) == len(reuse.dynamics) and all(
                p is q for p, q in zip(steps, reuse.dynamics, strict=True)
            ):
                return reuse.retarget(constraints)
    return ADRPlan(dynamics, constraints, rtol=rtol, t0=t0)


@dataclass(frozen=True, slots=True)
class BatchCorrection:
    """What `SafetyLayer.correct_rows` did to N rows at one time.

    Attributes:
        actions: the actions to execute, float64, shape (N, nu) (a new array).
        status: per row, `Correction.status`.
        violation: per row, `Correction.violation`, shape (N,).
        violation_to_go: per row, `Correction.violation_to_go`, shape (N,).
        corrections: the full `Correction` of each row that ran `correct`, by row index.
    """

    actions: FloatArray
    status: tuple[str, ...]
    violation: FloatArray
    violation_to_go: FloatArray
    corrections: Mapping[int, Correction]


# --------------------------------------------------------------------------------------------
# Deprecated: the one-step correction's old entry point
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class BoundedCorrection:
    """Deprecated result of `correct_bounded`; use `SafetyLayer(..., lookahead=False)`.

    Attributes:
        action: the executed action, in D, shape (nu,).
        projection: the `Projection` of the ADR action.
        residual: stacked constraint residual `||Na a + Ns x + n1||` at `action`.
        unbounded_action: the ADR action `a_hat` before bounding.
        unbounded_residual: the same residual at `a_hat` (ADR's own, ~0 when reachable).
    """

    action: FloatArray
    projection: Projection
    residual: float
    unbounded_action: FloatArray
    unbounded_residual: float


def _constraint_part(plan: ADRPlan, t: int, x: FloatArray) -> FloatArray:
    """ADR's `P y` at `t` from `x` (`K x + k`), apart from the policy's free part `Z Z^T a`."""
    m = plan.affine_map(t)
    part: FloatArray = m.K @ x + m.k
    return part


def correct_bounded(
    plan: ADRPlan, t: int, x: Any, a: Any, projector: LexicographicProjector
) -> BoundedCorrection:
    """Deprecated: ADR at time `t`, then the lexicographic projection (paper Section 5.2).

    Use `SafetyLayer(dynamics, constraints, action_set, lookahead=False).correct(t, x, a)`,
    which computes the same action. Kept as a thin alias: `a_hat = plan.correct(t, x, a)`,
    then `projector.project(a_hat, plan.P[k], weights=plan.S[k], constraint_part=K x + k)`
    (`plan.affine_map(t)`; P of rank 0 where the stage passes), with the residuals measured
    by the plan.

    Raises:
        DimensionError: bad shapes or time.
        SolverError: see `LexicographicProjector.project`.
    """
    warnings.warn(
        "correct_bounded is deprecated; use SafetyLayer(..., lookahead=False).correct(t, x, a)",
        DeprecationWarning,
        stacklevel=2,
    )
    if not isinstance(projector, LexicographicProjector):
        raise DimensionError(
            f"projector: expected a LexicographicProjector, got {type(projector).__name__}"
        )
    if projector.nu != plan.nu:
        raise DimensionError(
            f"projector: expected an action set in R^{plan.nu} like the plan, got R^{projector.nu}"
        )
    a_hat = plan.correct(t, x, a)  # checks t, x and a
    x = check_array("x", x, (plan.nx,))
    k = int(t) - plan.t0
    ranked = 0 <= k < plan.horizon and plan.rank[k] > 0
    gap = projector.gap(a_hat)
    if gap <= projector.tol:
        res = Projection(
            a_hat.copy(), True, _INSIDE, None, False, "inside", 0.0, 0.0, max(gap, 0.0)
        )
    else:
        P = plan.P[k] if ranked else np.zeros((plan.nu, 0))
        res = projector.project(
            a_hat, P, weights=plan.S[k] if ranked else None,
            constraint_part=_constraint_part(plan, int(t), x) if ranked else None,
        )  # fmt: skip
    if not 0 <= k < plan.horizon or plan.Na[k].shape[0] == 0:
        return BoundedCorrection(res.action, res, 0.0, a_hat, 0.0)
    after = float(np.linalg.norm(plan.stage_residual(t, x, res.action)))
    before = float(np.linalg.norm(plan.stage_residual(t, x, a_hat)))
    return BoundedCorrection(res.action, res, after, a_hat, before)


__all__ = [
    "STATUSES",
    "BatchCorrection",
    "BoundedCorrection",
    "Correction",
    "LookaheadSolution",
    "NonlinearDetails",
    "SafetyLayer",
    "correct_bounded",
]
