"""Plain-array problem data shared by every solver: `LinearDynamics` and `LinearConstraints`.

This module imports numpy only, so the solvers never depend on CasADi.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from adrctl._validation import (
    FloatArray,
    check_array,
    check_integer,
    check_time,
    restore_frozen,
)
from adrctl.errors import DimensionError

ROW_SCALE_RATIO = 1e-3
"""Rows smaller than this fraction of the largest row are scaled up to it before planning."""

ROUND_OFF_RATIO = 64 * float(np.finfo(np.float64).eps)
"""Rows at or below this fraction of the largest row are round-off and are left as they are."""


#: Entries below this size cannot overflow the squares of a row norm (of up to 1e6 entries).
_SQUARE_SAFE = 1e150


def _row_norms(M: FloatArray) -> FloatArray:
    """2-norm of each row of M, also for entries of 1e154 and more (their squares overflow).

    Below `_SQUARE_SAFE` it is `np.linalg.norm(M, axis=1)` bit for bit; above, each row is
    divided by its largest entry first.
    """
    if M.size == 0 or float(np.abs(M).max()) < _SQUARE_SAFE:
        return np.linalg.norm(M, axis=1)
    top = np.abs(M).max(axis=1)
    safe = np.where(top > 0, top, 1.0)
    with np.errstate(over="ignore"):  # a row whose norm exceeds the float64 maximum: inf
        return top * np.linalg.norm(M / safe[:, None], axis=1)


def _frozen(arr: FloatArray) -> FloatArray:
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class LinearDynamics:
    """Affine dynamics `x_{t+1} = Fs x_t + Fa a_t + f1` (paper F_s, F_a, f_1).

    The arrays are copied to read-only float64 on construction; `f1` defaults to zero.
    """

    Fs: FloatArray
    Fa: FloatArray
    f1: FloatArray = None  # type: ignore[assignment]

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Unpickling: its arrays read-only again, as in the original."""
        restore_frozen(self, state)

    def __post_init__(self) -> None:
        Fs = check_array("Fs", self.Fs, (None, None), copy=True)
        nx = Fs.shape[0]
        if Fs.shape != (nx, nx):
            raise DimensionError(f"Fs: expected a square shape ({nx}, {nx}), got {Fs.shape}")
        Fa = check_array("Fa", self.Fa, (nx, None), copy=True)
        f1 = np.zeros(nx) if self.f1 is None else check_array("f1", self.f1, (nx,), copy=True)
        object.__setattr__(self, "Fs", _frozen(Fs))
        object.__setattr__(self, "Fa", _frozen(Fa))
        object.__setattr__(self, "f1", _frozen(f1))

    @property
    def nx(self) -> int:
        """State dimension."""
        return int(self.Fs.shape[0])

    @property
    def nu(self) -> int:
        """Action dimension."""
        return int(self.Fa.shape[1])

    def step(self, x: Any, a: Any) -> FloatArray:
        """Next state `Fs x + Fa a + f1` (a new array)."""
        x = check_array("x", x, (self.nx,))
        a = check_array("a", a, (self.nu,))
        return self.Fs @ x + self.Fa @ a + self.f1


def expand_dynamics(
    dynamics: LinearDynamics | Sequence[LinearDynamics], horizon: int
) -> list[LinearDynamics]:
    """Return one `LinearDynamics` per step: a single one is repeated `horizon` times.

    Raises:
        DimensionError: a list of the wrong length, or steps of different sizes.
    """
    if isinstance(dynamics, LinearDynamics):
        return [dynamics] * horizon
    if not isinstance(dynamics, (list, tuple)):
        raise DimensionError(
            f"dynamics: expected one LinearDynamics or a list of {horizon}, "
            f"got {type(dynamics).__name__}"
        )
    steps = list(dynamics)
    if len(steps) != horizon:
        raise DimensionError(
            f"dynamics: expected one LinearDynamics or a list of {horizon}, "
            f"got a list of {len(steps)}"
        )
    for t, d in enumerate(steps):
        if not isinstance(d, LinearDynamics):
            raise DimensionError(f"dynamics[{t}]: expected LinearDynamics, got {type(d).__name__}")
        if (d.nx, d.nu) != (steps[0].nx, steps[0].nu):
            raise DimensionError(
                f"dynamics[{t}]: expected nx={steps[0].nx}, nu={steps[0].nu}, "
                f"got nx={d.nx}, nu={d.nu}"
            )
    return steps


class LinearConstraints:
    """Stage constraints `Gs[t] x_t + Ga[t] a_t + g1[t] = 0` (t < T) and `GsT x_T + g1T = 0`.

    Lists have length T (the horizon); a stage without constraint has 0-row arrays.
    `nx` and `nu` are read from the arrays, or given when every stage is empty and T = 0.
    All arrays are copied to read-only float64.
    """

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Unpickling: its arrays read-only again, as in the original."""
        restore_frozen(self, state)

    def __init__(
        self,
        Gs: Sequence[Any],
        Ga: Sequence[Any],
        g1: Sequence[Any],
        GsT: Any = None,
        g1T: Any = None,
        *,
        nx: int | None = None,
        nu: int | None = None,
    ) -> None:
        for label, rows in (("Gs", Gs), ("Ga", Ga), ("g1", g1)):
            if not isinstance(rows, (list, tuple)):
                raise DimensionError(
                    f"{label}: expected a list with one array per stage, got {type(rows).__name__}"
                )
        for label, size in (("nx", nx), ("nu", nu)):
            if size is not None:
                check_integer(label, size, low=0)
        Gs, Ga, g1 = list(Gs), list(Ga), list(g1)
        horizon = len(Gs)
        if len(Ga) != horizon or len(g1) != horizon:
            raise DimensionError(
                f"Ga, g1: expected lists of length {horizon} like Gs, got {len(Ga)} and {len(g1)}"
            )
        if nx is None:
            if horizon:
                nx = check_array("Gs[0]", Gs[0], (None, None)).shape[1]
            elif GsT is not None:
                nx = check_array("GsT", GsT, (None, None)).shape[1]
        if nu is None and horizon:
            nu = check_array("Ga[0]", Ga[0], (None, None)).shape[1]
        if nx is None or nu is None:
            raise DimensionError("nx, nu: cannot be read from the arrays; pass nx= and nu=")
        self.nx, self.nu = int(nx), int(nu)
        self.Gs: list[FloatArray] = []
        self.Ga: list[FloatArray] = []
        self.g1: list[FloatArray] = []
        for t in range(horizon):
            gs = check_array(f"Gs[{t}]", Gs[t], (None, self.nx), copy=True)
            c = gs.shape[0]
            self.Gs.append(_frozen(gs))
            self.Ga.append(_frozen(check_array(f"Ga[{t}]", Ga[t], (c, self.nu), copy=True)))
            self.g1.append(_frozen(check_array(f"g1[{t}]", g1[t], (c,), copy=True)))
        if GsT is None:
            GsT = np.zeros((0, self.nx))
            if g1T is not None:
                raise DimensionError("g1T: given without GsT")
        gst = check_array("GsT", GsT, (None, self.nx), copy=True)
        g1T = np.zeros(gst.shape[0]) if g1T is None else g1T
        self.GsT: FloatArray = _frozen(gst)
        self.g1T: FloatArray = _frozen(check_array("g1T", g1T, (gst.shape[0],), copy=True))

    def stages_from(self, t: int) -> LinearConstraints:
        """Stages t..T-1 and the terminal one, sharing this object's (read-only) arrays.

        `t` must be an integer in 0..T (not checked: `constraints_tail` checks it); no copy.
        """
        out = object.__new__(LinearConstraints)
        out.nx, out.nu = self.nx, self.nu
        out.Gs, out.Ga, out.g1 = self.Gs[t:], self.Ga[t:], self.g1[t:]
        out.GsT, out.g1T = self.GsT, self.g1T
        return out

    @property
    def horizon(self) -> int:
        """Number of stages T (the terminal constraint acts on x_T)."""
        return len(self.Gs)

    def count(self, t: int) -> int:
        """Number of constraint rows at stage `t` (`t = horizon` is the terminal one)."""
        t = check_time("t", t, 0, self.horizon)
        return int(self.GsT.shape[0] if t == self.horizon else self.Gs[t].shape[0])

    def residual(self, t: int, x: Any, a: Any = None) -> FloatArray:
        """Residual `Gs x + Ga a + g1` at stage `t`; at `t = horizon`, `GsT x + g1T` (a unused)."""
        t = check_time("t", t, 0, self.horizon)
        x = check_array("x", x, (self.nx,))
        if t == self.horizon:
            return self.GsT @ x + self.g1T
        a = check_array("a", a, (self.nu,))
        return self.Gs[t] @ x + self.Ga[t] @ a + self.g1[t]

    def violation(self, xs: Any, us: Any) -> FloatArray:
        """Per-stage 2-norms of the residuals, shape (T+1,): stages 0..T-1, then the terminal one.

        `xs` has T+1 rows (x_0..x_T) and `us` T rows.
        """
        T = self.horizon
        xs = check_array("xs", xs, (T + 1, self.nx))
        us = check_array("us", us, (T, self.nu))
        out = np.empty(T + 1)
        for t in range(T):
            r = self.Gs[t] @ xs[t] + self.Ga[t] @ us[t] + self.g1[t]
            out[t] = float(np.linalg.norm(r))
        out[T] = float(np.linalg.norm(self.GsT @ xs[T] + self.g1T))
        return out

    def check_dynamics(
        self, dynamics: LinearDynamics | Sequence[LinearDynamics]
    ) -> list[LinearDynamics]:
        """Return the per-step dynamics after checking they match these constraints' sizes."""
        steps = expand_dynamics(dynamics, self.horizon)
        first = dynamics if isinstance(dynamics, LinearDynamics) else (steps[0] if steps else None)
        if first is not None and (first.nx, first.nu) != (self.nx, self.nu):
            raise DimensionError(
                f"dynamics and constraints: the constraints' matrices are for nx={self.nx}, "
                f"nu={self.nu} (Gs has {self.nx} columns, Ga {self.nu}), the dynamics for "
                f"nx={first.nx}, nu={first.nu}; one of the two has the wrong size"
            )
        return steps

    def row_sizes(self) -> list[FloatArray]:
        """Coefficient 2-norm of each row: `||[Gs_i Ga_i]||` per stage, `||GsT_i||` last."""
        sizes = [
            np.hypot(_row_norms(gs), _row_norms(ga))
            for gs, ga in zip(self.Gs, self.Ga, strict=True)
        ]
        sizes.append(_row_norms(self.GsT))
        return sizes

    def equilibrate(self) -> Equilibration:
        """Rows rescaled so that none is much smaller than the largest one (for rank decisions).

        A rank rule relative to the largest row would take a row 1e-12 times smaller for zero.
        Each row of size (coefficient 2-norm) `s_i` is multiplied by
        `w_i = max(1, ROW_SCALE_RATIO * s_max / s_i)`: rows within `ROW_SCALE_RATIO` of the
        largest are unchanged (so a well-scaled problem is planned exactly as given), smaller
        ones are lifted to `ROW_SCALE_RATIO * s_max`. Rows at or below `ROUND_OFF_RATIO * s_max`
        (round-off, say `cos(pi/2) = 6e-17`) and all-zero rows keep weight 1. Scaling a row
        does not change the set it defines; for constraints that cannot all be met, the least
        squares of the planners weighs each row by `w_i`.

        Returns:
            `Equilibration` with the scaled constraints (this object when every weight is 1)
            and the weights per stage (t = horizon: terminal).
        """
        sizes = self.row_sizes()
        s_max = max((float(s.max()) for s in sizes if s.size), default=0.0)
        floor, round_off = ROW_SCALE_RATIO * s_max, ROUND_OFF_RATIO * s_max
        weights = []
        for s in sizes:
            lift = (s > round_off) & (s < floor)
            w = np.ones(s.shape)
            w[lift] = floor / s[lift]
            weights.append(_frozen(w))
        if not any(np.any(w != 1.0) for w in weights):
            return Equilibration(self, weights, identity=True)
        T = self.horizon
        scaled = LinearConstraints(
            [weights[t][:, None] * self.Gs[t] for t in range(T)],
            [weights[t][:, None] * self.Ga[t] for t in range(T)],
            [weights[t] * self.g1[t] for t in range(T)],
            weights[T][:, None] * self.GsT,
            weights[T] * self.g1T,
            nx=self.nx,
            nu=self.nu,
        )
        return Equilibration(scaled, weights, identity=False)

    def __repr__(self) -> str:
        counts = [self.count(t) for t in range(self.horizon + 1)]
        return (
            f"LinearConstraints(horizon={self.horizon}, nx={self.nx}, nu={self.nu}, rows={counts})"
        )


@dataclass(frozen=True)
class Equilibration:
    """Row-scaled constraints: row i of stage t is `weights[t][i]` times the original row.

    `identity` is True when every weight is 1 (then `constraints` is the original object).
    """

    constraints: LinearConstraints
    weights: list[FloatArray]
    identity: bool


__all__ = ["Equilibration", "LinearConstraints", "LinearDynamics", "expand_dynamics"]
