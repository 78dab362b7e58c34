"""An n-dimensional double integrator, discretised exactly (zero-order hold)."""

from __future__ import annotations

import casadi as cs
import numpy as np

from adrctl._validation import check_number
from adrctl.errors import ModelError
from adrctl.models.symbolic import SymbolicModel


def double_integrator(n: int = 2, dt: float = 0.1) -> SymbolicModel:
    """State `[p (n), v (n)]`, action: acceleration (n) [m/s²], held over `dt` [s].

    `p ← p + dt·v + dt²/2·a`, `v ← v + dt·a`.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ModelError(f"n: expected a positive integer, got {n!r}")
    dt = check_number(
        "dt", dt, low=0.0, low_open=True, error=ModelError, expected="a positive time step"
    )
    n = int(n)
    x = cs.SX.sym("x", 2 * n)
    a = cs.SX.sym("a", n)
    p, v = x[:n], x[n:]
    x_next = cs.vertcat(p + dt * v + 0.5 * dt**2 * a, v + dt * a)
    return SymbolicModel.discrete(x, a, x_next, name=f"double_integrator{n}", dt=dt)
