"""The one helper that checks shapes and finiteness of user input for every public entry."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.blas import dnrm2 as _nrm2

from adrctl.errors import AdrctlError, ConfigError, DimensionError

FloatArray = NDArray[np.float64]

_FLOAT64 = np.dtype(np.float64)

_REAL_KINDS = "biuf"  # numpy dtype kinds accepted as real numbers: bool, integers, floats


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
    # Refused before conversion: numpy makes None a NaN, parses strings (also inside lists and
    # object arrays) and drops imaginary parts.
    if value is None or isinstance(value, (str, bytes)):
        found = "None" if value is None else type(value).__name__
        raise DimensionError(f"{name}: expected a real array, got {found}")
    kind = getattr(getattr(value, "dtype", None), "kind", None)
    if kind is None:  # a list, a scalar or a foreign array: see what numpy makes of it first
        found = type(value).__name__
        try:
            value = np.asarray(value)
        except (TypeError, ValueError, RuntimeError) as exc:  # RuntimeError: a torch tensor
            why = f" ({exc})" if isinstance(exc, RuntimeError) else ""  # that requires grad
            raise DimensionError(f"{name}: expected a real array, got {found}{why}") from exc
        kind = value.dtype.kind
        if kind not in _REAL_KINDS:
            raise DimensionError(
                f"{name}: expected a real array, got {found}"
                + (f" of dtype {value.dtype}" if found in ("list", "tuple") else "")
            )
    if kind not in _REAL_KINDS:
        raise DimensionError(f"{name}: expected a real array, got dtype {value.dtype}")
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


#: Entries up to which `finite` sums Python floats and `norm` uses `math.hypot`.
_SHORT = 16


def finite(flat: FloatArray) -> bool:
    """Quick test that a 1-D float64 array has only finite entries (False: maybe not).

    True is certain; False may also come from an overflow of huge finite entries, so callers
    then run the precise check. Up to 16 entries (a single state or action) it sums Python
    floats: NaN or infinity make the sum non-finite, an overflow gives inf without numpy's
    RuntimeWarning, at about half the cost of a dot product there. Longer arrays take BLAS's
    dot product of the array with itself, the fastest test there; its squares overflow from
    entries of about 1e154, which then raises numpy's "overflow encountered" RuntimeWarning
    before the precise check lets the finite values pass.
    """
    if flat.size <= _SHORT:
        return math.isfinite(sum(flat.tolist()))
    return math.isfinite(flat.dot(flat))


def norm(v: FloatArray) -> float:
    """Euclidean norm of a 1-D float64 array, without overflow or underflow of the squares.

    `math.hypot` up to 16 entries (scaled, within one ulp), BLAS `nrm2` (scaled) beyond, so
    entries of 1e200 give their norm and no warning (`sqrt(v @ v)` gives inf there).
    """
    if v.size <= _SHORT:
        return math.hypot(*v.tolist())
    return float(_nrm2(v))


def check_array_fast(name: str, value: Any, shape: tuple[int, ...]) -> FloatArray:
    """`check_array(name, value, shape)` for hot paths: fast then precise.

    A float64 `numpy.ndarray` of exactly `shape` that passes `finite` comes back as it is,
    without a copy, after a type, dtype and shape test and one sum (or dot product). Anything
    else (lists, other dtypes or shapes, NaN, infinity, or an overflow of that test) goes
    through `check_array`, which converts it or names what is wrong.

    Raises:
        DimensionError: as `check_array`.
    """
    if (
        type(value) is np.ndarray
        and value.dtype is _FLOAT64
        and value.shape == shape
        and finite(value if value.ndim == 1 else value.ravel())
    ):
        return value
    return check_array(name, value, shape)


def check_time(name: str, t: Any, low: int, high: int) -> int:
    """Return `t` as an int after checking `low <= t <= high`."""
    if isinstance(t, bool) or not isinstance(t, (int, np.integer)):
        raise DimensionError(f"{name}: expected an integer time step, got {t!r}")
    if not low <= int(t) <= high:
        raise DimensionError(f"{name}: expected a time step in {low}..{high}, got {int(t)}")
    return int(t)


def check_number(
    name: str,
    value: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    error: type[AdrctlError] = DimensionError,
    expected: str | None = None,
) -> float:
    """Return `value` as a float after checking it is a finite real number in the given range.

    Args:
        name: the argument's name, used in the error message.
        value: a Python or numpy real number (not a bool, a string or an array).
        low: the lower bound (None: unbounded).
        high: the upper bound (None: unbounded).
        low_open: exclude `low` itself.
        high_open: exclude `high` itself.
        error: the `AdrctlError` subclass to raise.
        expected: the wording of the expectation (default: the range, "a finite number in ...").

    Raises:
        error: naming the argument, the expected range and the found value.
    """
    lo = "-inf" if low is None else f"{low:g}"
    hi = "inf" if high is None else f"{high:g}"
    if expected is None:
        expected = f"a finite number in {'(' if low_open or low is None else '['}{lo}, {hi}"
        expected += ")" if high_open or high is None else "]"
    if isinstance(value, (bool, np.bool_)) or not isinstance(
        value, (int, float, np.integer, np.floating)
    ):
        raise error(f"{name}: expected {expected}, got {value!r} ({type(value).__name__})")
    try:
        number = float(value)
    except OverflowError:  # an int beyond the float range
        raise error(
            f"{name}: expected {expected}, got an integer of {int(value).bit_length()} bits"
        ) from None
    ok = np.isfinite(number)
    if ok and low is not None:
        ok = number > low if low_open else number >= low
    if ok and high is not None:
        ok = number < high if high_open else number <= high
    if not ok:
        raise error(f"{name}: expected {expected}, got {value!r}")
    return number


def check_flag(name: str, value: Any) -> bool:
    """Return `value` as a bool after checking it is True or False (numpy's bools too).

    Raises:
        ConfigError: naming the option and the found value (a string such as "no" is refused
            rather than taken as true).
    """
    if not isinstance(value, (bool, np.bool_)):
        raise ConfigError(f"{name}: expected True or False, got {value!r}")
    return bool(value)


def check_integer(
    name: str, value: Any, *, low: int | None = None, error: type[AdrctlError] = DimensionError
) -> int:
    """Return `value` as an int after checking it is an integer (not a bool) and `>= low`.

    Raises:
        error: naming the argument, the expected range and the found value.
    """
    expected = "an integer" if low is None else f"an integer >= {low}"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise error(f"{name}: expected {expected}, got {value!r} ({type(value).__name__})")
    if low is not None and int(value) < low:
        raise error(f"{name}: expected {expected}, got {int(value)}")
    return int(value)


def restore_frozen(obj: Any, state: dict[str, Any]) -> None:
    """`__setstate__` of objects whose arrays are read-only: `state` restored, arrays frozen.

    numpy unpickles arrays writable; this makes every array in `state` (directly, or nested in
    lists, tuples and dicts) read-only again, as the original object holds them. Objects in
    `state` restore their own arrays (their classes' `__setstate__`).
    """

    def freeze(value: Any) -> None:
        if isinstance(value, np.ndarray):
            if value.dtype != object:
                value.flags.writeable = False
        elif isinstance(value, (list, tuple)):
            for item in value:
                freeze(item)
        elif isinstance(value, dict):
            for item in value.values():
                freeze(item)

    for value in state.values():
        freeze(value)
    obj.__dict__.update(state)
