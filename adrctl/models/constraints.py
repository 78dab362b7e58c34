"""`ConstraintSchedule`: equality constraints `g(x_t, u_t) = 0` placed at time steps.

`add(expr, at=...)` places a CasADi expression (or a callable `(x, u) -> expr`) at one step, a set
of steps or the terminal state; `linearize()` returns the per-stage `LinearConstraints`
(Gs, Ga, g1) that every solver consumes. Affine constraints are exact; nonlinear ones are
linearised along a nominal trajectory.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import casadi as cs
import numpy as np

from adrctl._validation import FloatArray, check_array
from adrctl.errors import DimensionError, ModelError
from adrctl.models.linear import LinearConstraints
from adrctl.models.symbolic import (
    NotPicklable,
    Symbolic,
    SymbolicModel,
    as_expression,
    free_symbols,
    function_name,
    is_affine,
)

Expression = Symbolic | Callable[[Symbolic, Symbolic], Symbolic]


@dataclass(frozen=True)
class _Entry:
    name: str
    steps: tuple[int, ...]
    rows: int
    linear: bool
    function: Any  # cs.Function (x, u) -> (g, dg/dx, dg/du)


def _check_linearisation(
    name: str, t: int, val: FloatArray, jx: FloatArray, ju: FloatArray, horizon: int
) -> None:
    """Refuse a non-finite linearisation; warn about rows whose coefficients are all zero.

    A zero row (say `fabs(v_y)` at its kink, whose derivative CasADi takes as 0) constrains
    nothing: the constraint vanishes at this stage, or contradicts itself if its value is not 0.
    """
    stage = "the terminal stage" if t == horizon else f"t = {t}"
    if not (np.isfinite(val).all() and np.isfinite(jx).all() and np.isfinite(ju).all()):
        raise ModelError(f"{name}: its value or Jacobian at {stage} is not finite")
    zero = ~(jx.any(axis=1) | ju.any(axis=1))
    if zero.any():
        rows = ", ".join(str(int(i)) for i in np.flatnonzero(zero))
        warnings.warn(
            f"{name}: the linearisation at {stage} has all-zero coefficients in row(s) {rows} "
            "(the constraint vanishes there; a kink or a stationary point of the expression?)",
            RuntimeWarning,
            stacklevel=3,
        )


class ConstraintSchedule(NotPicklable):
    """Equality constraints of a model over a horizon of T steps.

    Stage t (0..T-1) constrains (x_t, u_t); the terminal stage (t = T) constrains x_T alone.
    Several constraints at one stage are stacked in the order they were added.

    Objects built from a schedule use the constraints it has at that moment: the data of
    `linearize()`, and the nonlinear layer and its `HorizonFunctions`, which raise a
    `ModelError` if `add` is called on its schedule later (build a new layer then;
    `ADRSafetyWrapper` does so itself). `version` counts the constraints added.
    """

    def __init__(self, model: SymbolicModel, horizon: int) -> None:
        if not isinstance(model, SymbolicModel):
            raise ModelError(f"model: expected a SymbolicModel, got {type(model).__name__}")
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 0:
            raise DimensionError(f"horizon: expected a non-negative integer, got {horizon!r}")
        self.model = model
        self.horizon = int(horizon)
        self._entries: list[_Entry] = []

    @property
    def version(self) -> int:
        """The number of constraints added so far (`add` is the only change a schedule has)."""
        return len(self._entries)

    def _steps(self, at: int | Iterable[int] | str) -> tuple[int, ...]:
        T = self.horizon
        if isinstance(at, str):
            if at != "terminal":
                raise ModelError(
                    f"at: expected an int, an iterable of ints or 'terminal', got {at!r}"
                )
            return (T,)
        try:
            raw = [at] if isinstance(at, (int, np.integer)) else list(at)
        except TypeError as exc:
            raise ModelError(
                f"at: expected an int, an iterable of ints or 'terminal', got {at!r}"
            ) from exc
        steps: list[int] = []
        for s in raw:
            if isinstance(s, bool) or not isinstance(s, (int, np.integer)):
                raise ModelError(f"at: expected integer time steps, got {s!r}")
            if not 0 <= int(s) <= T:
                raise ModelError(f"at: expected time steps in 0..{T} (horizon), got {int(s)}")
            steps.append(int(s))
        if not steps:
            raise ModelError("at: expected at least one time step, got none")
        return tuple(sorted(set(steps)))

    def add(
        self, expr: Expression, at: int | Iterable[int] | str, name: str | None = None
    ) -> ConstraintSchedule:
        """Add the constraint `expr = 0` at the steps `at` and return the schedule.

        Args:
            expr: a CasADi expression in `model.x`, `model.u`, or a callable `(x, u) -> expr`.
            at: a step, an iterable of steps in 0..horizon, or "terminal" (step `horizon`).
            name: a label used in error messages.
        """
        m = self.model
        if name is not None and (not isinstance(name, str) or not name):
            raise ModelError(f"name: expected a non-empty string or None, got {name!r}")
        label = name or f"constraint {len(self._entries)}"
        if isinstance(expr, cs.Function) and (expr.n_in(), expr.n_out()) != (2, 1):
            raise ModelError(
                f"expr: expected a CasADi Function of (x, u) with one output, got "
                f"{expr.n_in()} inputs and {expr.n_out()} outputs ({expr.name()})"
            )
        if callable(expr) and not isinstance(expr, (cs.SX, cs.MX)):
            try:
                expr = expr(m.x, m.u)
            except (TypeError, RuntimeError) as exc:  # RuntimeError: CasADi's (input sizes)
                raise ModelError(
                    f"expr: expected a CasADi expression or a callable (x, u) -> expression; "
                    f"calling it with (x, u) failed: {exc}"
                ) from exc
        g = as_expression(label, expr, m.x)
        if g.size2() != 1 and g.size1() == 1:
            g = g.T
        if g.size2() != 1:
            raise DimensionError(f"{label}: expected a column expression (c, 1), got {g.shape}")
        extra = free_symbols(g, m.x, m.u)
        if extra:
            raise ModelError(f"{label}: depends on symbols other than x and u: {', '.join(extra)}")
        steps = self._steps(at)
        if self.horizon in steps and cs.depends_on(g, m.u):
            raise ModelError(
                f"{label}: a terminal constraint (t = {self.horizon}) may depend on x only, "
                "not on u"
            )
        fun = cs.Function(
            function_name(m.name, label),
            [m.x, m.u],
            [g, cs.jacobian(g, m.x), cs.jacobian(g, m.u)],
            ["x", "u"],
            ["g", "Gs", "Ga"],
        )
        self._entries.append(_Entry(label, steps, int(g.size1()), is_affine(g, m.x, m.u), fun))
        return self

    @property
    def is_linear(self) -> bool:
        """Whether every constraint is affine, so `linearize()` needs no trajectory."""
        return all(e.linear for e in self._entries)

    def rows(self, t: int) -> int:
        """Number of constraint rows at step `t` (t = horizon: terminal)."""
        t = self._checked_step(t)
        return sum(e.rows for e in self._entries if t in e.steps)

    def _checked_step(self, t: Any) -> int:
        """`t` as an int in 0..horizon, else `ModelError`."""
        if isinstance(t, bool) or not isinstance(t, (int, np.integer)):
            raise ModelError(f"t: expected an integer time step, got {t!r}")
        if not 0 <= int(t) <= self.horizon:
            raise ModelError(f"t: expected a time step in 0..{self.horizon} (horizon), got {t}")
        return int(t)

    def expression(self, t: int) -> Symbolic:
        """The stacked constraint rows at step `t` as one CasADi column in `model.x`, `model.u`.

        Rows come in the order they were added; a step without constraint gives a (0, 1) column.
        """
        t = self._checked_step(t)
        m = self.model
        rows = [e.function(m.x, m.u)[0] for e in self._entries if int(t) in e.steps]
        return cs.vertcat(*rows) if rows else type(m.x)(0, 1)

    def linearize(self, xs: Any = None, us: Any = None) -> LinearConstraints:
        """Per-stage linear data `Gs x + Ga u + g1` of every constraint.

        Args:
            xs: nominal states, shape (T+1, nx); needed only for nonlinear constraints.
            us: nominal actions, shape (T, nu); needed only for nonlinear constraints.
        """
        m, T = self.model, self.horizon
        if xs is not None or us is not None:
            if xs is None or us is None:
                raise ModelError("xs, us: give both nominal states and actions, or neither")
            xs = check_array("xs", xs, (T + 1, m.nx))
            us = check_array("us", us, (T, m.nu))
        Gs: list[list[FloatArray]] = [[] for _ in range(T + 1)]
        Ga: list[list[FloatArray]] = [[] for _ in range(T + 1)]
        g1: list[list[FloatArray]] = [[] for _ in range(T + 1)]
        zx, zu = np.zeros(m.nx), np.zeros(m.nu)
        for e in self._entries:
            for t in e.steps:
                if e.linear:
                    x, u = zx, zu
                elif xs is None or us is None:
                    raise ModelError(
                        f"xs, us: {e.name} at t = {t} is nonlinear; pass a nominal trajectory "
                        f"xs ({T + 1}, {m.nx}) and us ({T}, {m.nu}) to linearize it"
                    )
                else:
                    x, u = xs[t], (us[t] if t < T else zu)
                val, jx, ju = (np.array(v, dtype=np.float64) for v in e.function(x, u))
                jx, ju = jx.reshape(e.rows, m.nx), ju.reshape(e.rows, m.nu)
                _check_linearisation(e.name, t, val, jx, ju, T)
                Gs[t].append(jx)
                Ga[t].append(ju)
                g1[t].append(val.ravel() - jx @ x - ju @ u)

        def stack(parts: list[FloatArray], cols: int) -> FloatArray:
            return np.vstack(parts) if parts else np.zeros((0, cols))

        def stack1(parts: list[FloatArray]) -> FloatArray:
            return np.concatenate(parts) if parts else np.zeros(0)

        return LinearConstraints(
            Gs=[stack(Gs[t], m.nx) for t in range(T)],
            Ga=[stack(Ga[t], m.nu) for t in range(T)],
            g1=[stack1(g1[t]) for t in range(T)],
            GsT=stack(Gs[T], m.nx),
            g1T=stack1(g1[T]),
            nx=m.nx,
            nu=m.nu,
        )

    def __repr__(self) -> str:
        return (
            f"ConstraintSchedule({self.model.name!r}, horizon={self.horizon}, "
            f"rows={[self.rows(t) for t in range(self.horizon + 1)]})"
        )


__all__ = ["ConstraintSchedule", "LinearConstraints"]
