"""The one helper that checks shapes and finiteness of user input for every public entry."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from adrctl.errors import DimensionError

FloatArray = NDArray[np.float64]


def _shape_text(shape: Sequence[int | None]) -> str:
    inner = ", ".join("any" if s is None else str(s) for s in shape)
    return f"({inner},)" if len(shape) == 1 else f"({inner})"


def check_array(
    name: str,
    value: Any,
    shape: Sequence[int | None] | None = None,
    *,
    finite: bool = True,
    copy: bool = False,
) -> FloatArray:
    """Return `value` as a float64 array after checking its shape and finiteness.

    Args:
        name: the argument's name, used in the error message.
        value: anything `numpy.asarray` accepts.
        shape: the expected shape; `None` entries accept any size, `None` skips the check.
        finite: reject NaN and infinite entries.
        copy: return a copy even when `value` already is a float64 array.

    Raises:
        DimensionError: naming the argument, the expected and the found shape or value.
    """
    # Refused before conversion: numpy makes None a NaN, parses strings, drops imaginary parts.
    dtype = getattr(value, "dtype", None)
    if value is None or isinstance(value, (str, bytes)):
        found = "None" if value is None else type(value).__name__
        raise DimensionError(f"{name}: expected a real array, got {found}")
    if dtype is not None and getattr(dtype, "kind", "f") in "USc":
        raise DimensionError(f"{name}: expected a real array, got dtype {dtype}")
    try:
        arr = (
            np.array(value, dtype=np.float64, copy=True)
            if copy
            else np.asarray(value, dtype=np.float64)
        )
    except (TypeError, ValueError) as exc:
        raise DimensionError(f"{name}: expected a real array, got {type(value).__name__}") from exc
    if shape is not None:
        ok = arr.ndim == len(shape) and all(
            s is None or s == n for s, n in zip(shape, arr.shape, strict=False)
        )
        if not ok:
            raise DimensionError(
                f"{name}: expected shape {_shape_text(shape)}, got {tuple(arr.shape)}"
            )
    if finite and arr.size and not np.isfinite(arr).all():
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise DimensionError(f"{name}: expected finite values, found {arr[bad]} at index {bad}")
    return arr


def check_time(name: str, t: Any, low: int, high: int) -> int:
    """Return `t` as an int after checking `low <= t <= high`."""
    if isinstance(t, bool) or not isinstance(t, (int, np.integer)):
        raise DimensionError(f"{name}: expected an integer time step, got {t!r}")
    if not low <= int(t) <= high:
        raise DimensionError(f"{name}: expected a time step in {low}..{high}, got {int(t)}")
    return int(t)
