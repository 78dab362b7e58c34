"""The multi-agent particle environment's 'simple' physics as a `SymbolicModel`.

State `[px, py, vx, vy]`, action `a` in R^5 with `a[0]` unused (MPE's continuous actions).

- `variant="openai"` (default; the original OpenAI multi-agent particle code the paper used):
  force `u = sensitivity·[a1 − a2, a3 − a4]`, then `v ← (1 − d)·v + (dt/m)·u` and
  `p ← p + dt·v` with the new velocity.
- `variant="mpe2"` (today's Farama MPE2 / PettingZoo ≥ 1.24.3): `p ← p + dt·v` with the old
  velocity first, then the same velocity update with `u = sensitivity·[a2 − a1, a4 − a3]`.
"""

from __future__ import annotations

from typing import Literal

import casadi as cs

from adrctl._validation import check_number
from adrctl.errors import ModelError
from adrctl.models.symbolic import SymbolicModel

VARIANTS = ("openai", "mpe2")
POSITIVE = "a finite positive value"


def particle(
    variant: Literal["openai", "mpe2"] = "openai",
    dt: float = 0.1,
    damping: float = 0.25,
    mass: float = 1.0,
    sensitivity: float = 5.0,
) -> SymbolicModel:
    """MPE 'simple' particle dynamics (one agent, no noise, no speed limit).

    Args:
        variant: "openai" (original code, the paper's) or "mpe2" (Farama MPE2 ordering and signs).
        dt: time step [s].
        damping: velocity damping d per step, in [0, 1).
        mass: agent mass [kg].
        sensitivity: action-to-force gain (MPE's `accel` default).
    """
    if not isinstance(variant, str) or variant not in VARIANTS:
        raise ModelError(f"variant: expected one of {VARIANTS}, got {variant!r}")
    dt = check_number("dt", dt, low=0.0, low_open=True, error=ModelError, expected=POSITIVE)
    mass = check_number("mass", mass, low=0.0, low_open=True, error=ModelError, expected=POSITIVE)
    damping = check_number(
        "damping",
        damping,
        low=0.0,
        high=1.0,
        high_open=True,
        error=ModelError,
        expected="a value in [0, 1)",
    )
    sensitivity = check_number(
        "sensitivity", sensitivity, error=ModelError, expected="a finite value"
    )
    x = cs.SX.sym("x", 4)
    a = cs.SX.sym("a", 5)
    p, v = x[0:2], x[2:4]
    if variant == "openai":
        force = sensitivity * cs.vertcat(a[1] - a[2], a[3] - a[4])
        v_next = (1.0 - damping) * v + (dt / mass) * force
        p_next = p + dt * v_next
    else:
        force = sensitivity * cs.vertcat(a[2] - a[1], a[4] - a[3])
        p_next = p + dt * v
        v_next = (1.0 - damping) * v + (dt / mass) * force
    return SymbolicModel.discrete(
        x, a, cs.vertcat(p_next, v_next), name=f"particle_{variant}", dt=dt
    )
