"""Constraints on an episode's absolute time line: cut the remaining part, place posted ones.

An episode's `LinearConstraints` has horizon T (stages on (x_t, a_t) for t < T, the terminal one
on x_T). Constraints posted mid-episode arrive with their own stage 0 at an absolute time `t0`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from adrctl._validation import FloatArray, check_integer, check_time
from adrctl.errors import DimensionError
from adrctl.models.linear import LinearConstraints


def _constraints(name: str, value: Any) -> LinearConstraints:
    if not isinstance(value, LinearConstraints):
        raise DimensionError(f"{name}: expected LinearConstraints, got {type(value).__name__}")
    return value


def empty_constraints(horizon: int, nx: int, nu: int) -> LinearConstraints:
    """Constraints with no row at any stage."""
    horizon = check_integer("horizon", horizon, low=0)
    nx, nu = check_integer("nx", nx, low=0), check_integer("nu", nu, low=0)
    return LinearConstraints(
        [np.zeros((0, nx))] * horizon,
        [np.zeros((0, nu))] * horizon,
        [np.zeros(0)] * horizon,
        nx=nx,
        nu=nu,
    )


def constraints_tail(constraints: LinearConstraints, t: int) -> LinearConstraints:
    """The stages t..T-1 and the terminal one, as constraints whose stage 0 is absolute time t."""
    T = _constraints("constraints", constraints).horizon
    t = check_time("t", t, 0, T)
    return constraints.stages_from(t)  # the arrays are read-only copies already: shared


def place_constraints(
    base: LinearConstraints, posted: LinearConstraints, t0: int
) -> LinearConstraints:
    """Stack `posted` (its stage 0 at absolute time `t0`) onto the episode constraints `base`.

    The terminal constraint of `posted` acts on the state at `t0 + posted.horizon`: it becomes
    `base`'s terminal one when that is T, otherwise a state-only stage constraint (Ga = 0).

    Raises:
        DimensionError: not `LinearConstraints`, sizes differ, or `posted` reaches beyond the
            episode's horizon.
    """
    T = _constraints("base", base).horizon
    _constraints("posted", posted)
    t0 = check_time("t0", t0, 0, T)
    if (posted.nx, posted.nu) != (base.nx, base.nu):
        raise DimensionError(
            f"constraints: expected nx={base.nx}, nu={base.nu}, got nx={posted.nx}, nu={posted.nu}"
        )
    end = t0 + posted.horizon
    if end > T:
        raise DimensionError(
            f"constraints: expected a horizon of at most {T - t0} when posted at t0={t0} "
            f"(episode horizon {T}), got {posted.horizon}"
        )
    Gs: list[FloatArray] = list(base.Gs)
    Ga: list[FloatArray] = list(base.Ga)
    g1: list[FloatArray] = list(base.g1)
    GsT, g1T = base.GsT, base.g1T
    for k in range(posted.horizon):
        s = t0 + k
        Gs[s] = np.vstack([Gs[s], posted.Gs[k]])
        Ga[s] = np.vstack([Ga[s], posted.Ga[k]])
        g1[s] = np.concatenate([g1[s], posted.g1[k]])
    if posted.GsT.shape[0]:
        if end == T:
            GsT = np.vstack([GsT, posted.GsT])
            g1T = np.concatenate([g1T, posted.g1T])
        else:
            rows = posted.GsT.shape[0]
            Gs[end] = np.vstack([Gs[end], posted.GsT])
            Ga[end] = np.vstack([Ga[end], np.zeros((rows, base.nu))])
            g1[end] = np.concatenate([g1[end], posted.g1T])
    return LinearConstraints(Gs, Ga, g1, GsT, g1T, nx=base.nx, nu=base.nu)


__all__ = ["constraints_tail", "empty_constraints", "place_constraints"]
