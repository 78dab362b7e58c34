"""`Trajectory`: the result of a rollout or a full-horizon solve."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from adrctl._validation import FloatArray


@dataclass(frozen=True)
class Trajectory:
    """States `xs` (T+1 rows x_0..x_T), actions `us` (T rows) and the total cost."""

    xs: FloatArray
    us: FloatArray
    cost: float
    extras: dict[str, Any] = field(default_factory=dict)
