"""The action-bound argument of the built-in environments."""

from __future__ import annotations

from typing import Any

import numpy as np

from adrctl._validation import FloatArray, check_array
from adrctl.errors import DimensionError


def action_bound(name: str, value: Any, n: int) -> FloatArray:
    """One side of an action box: a number or `n` of them, finite or infinite, never NaN.

    Returns the bound as a float64 array of shape (n,) (a read-only broadcast of a number).

    Raises:
        DimensionError: naming `name`: not real, another shape, or NaN.
    """
    bound = check_array(name, value, None, finite=False)
    if bound.ndim > 1 or bound.size not in (1, n):
        raise DimensionError(f"{name}: expected a number or shape ({n},), got {bound.shape}")
    if np.isnan(bound).any():
        raise DimensionError(f"{name}: expected numbers or infinities, found NaN")
    return np.broadcast_to(bound.reshape(-1), (n,))


__all__ = ["action_bound"]
