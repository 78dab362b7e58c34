"""Bounded action sets D (paper Section 5.2): boxes, polytopes and their intersections.

Every set is a closed convex polyhedron `{a : lower <= a <= upper, A a <= b}`. Its finite
constraints are kept as unit-normal rows `C a <= d`, so a row's violation is the distance to
its half-space, whatever the scale of the row as given.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from adrctl._validation import FloatArray, check_array, check_number, norm, restore_frozen
from adrctl.errors import DimensionError
from adrctl.solvers._backends import readonly

#: How many set sizes beyond its bounding box an input coordinate may lie before QPs see it
#: moved to that distance (`ActionSet.bring_near`).
FAR = 1e6


@dataclass(frozen=True, slots=True)
class BoundingBox:
    """The smallest box `[lower, upper]` holding a set; entries are infinite where unbounded.

    Attributes:
        lower, upper: the box, shape (nu,) each.
        bounded: whether every entry is finite.
        center: `(lower + upper) / 2` when bounded, else zeros.
        radius: half the box's diagonal `||upper - lower|| / 2` when bounded, else inf.
    """

    lower: FloatArray
    upper: FloatArray
    bounded: bool
    center: FloatArray
    radius: float


def _unit_rows(A: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Rows of `A a <= b` scaled to unit norm without overflow; also the mask of kept rows.

    Each row is first divided by its largest entry, so `[[1e200, 1e200]]` keeps its direction
    (a plain `norm` would overflow to inf and turn the row into `0 <= 0`).
    """
    big = np.max(np.abs(A), axis=1) if A.size else np.zeros(A.shape[0])
    keep = big > 0.0
    A_kept = A[keep] / big[keep, None]
    b_kept = b[keep] / big[keep]
    norms = np.linalg.norm(A_kept, axis=1)  # in [1, sqrt(nu)]: no overflow
    return A_kept / norms[:, None], b_kept / norms, keep


class ActionSet:
    """A closed convex polyhedron `{a : lower <= a <= upper, A a <= b}` of actions (the paper's D).

    `lower`/`upper` hold the box part (entries may be infinite), `A`/`b` the general rows.
    Build one with `Box`, `Polytope` or `&` (intersection); the arrays are read-only.
    """

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Unpickling: its arrays read-only again, as in the original."""
        restore_frozen(self, state)

    lower: FloatArray
    upper: FloatArray
    A: FloatArray
    b: FloatArray

    def _setup(self, lower: FloatArray, upper: FloatArray, A: FloatArray, b: FloatArray) -> None:
        self.lower = readonly(lower)
        self.upper = readonly(upper)
        self.A = readonly(A)
        self.b = readonly(b)
        nu = lower.shape[0]
        A_unit, b_unit, keep = _unit_rows(A, b)
        if np.any(b[~keep] < 0.0):
            i = int(np.flatnonzero(~keep & (b < 0.0))[0])
            raise DimensionError(
                f"A, b: row {i} reads 0 <= {b[i]} (a zero row of A), so the set is empty"
            )
        eye = np.eye(nu)
        up, lo = np.isfinite(upper), np.isfinite(lower)
        self._A_unit = readonly(A_unit)
        self._b_unit = readonly(b_unit)
        self._C = readonly(np.vstack([A_unit, eye[up], -eye[lo]]))
        self._d = readonly(np.concatenate([b_unit, upper[up], -lower[lo]]))
        self._bbox: BoundingBox | None = None
        self._near_region: tuple[FloatArray, FloatArray] | None = None

    @property
    def nu(self) -> int:
        """Action dimension."""
        return int(self.lower.shape[0])

    @property
    def rows(self) -> tuple[FloatArray, FloatArray]:
        """All finite constraints as unit-normalised rows `(C, d)` with `C a <= d`."""
        return self._C, self._d

    @property
    def general_rows(self) -> tuple[FloatArray, FloatArray]:
        """The general rows `A a <= b` alone, unit-normalised (zero rows dropped)."""
        return self._A_unit, self._b_unit

    @property
    def is_box(self) -> bool:
        """Whether the set has no general rows (only the bounds `lower`, `upper`)."""
        return self._A_unit.shape[0] == 0

    @property
    def scale(self) -> float:
        """The set's own size: the largest |d_i| of its unit rows (1 when that is 0 or none).

        Tolerances that must scale with the set use it, never the size of an input action.
        """
        d = self._d
        return max(1.0, float(np.max(np.abs(d)))) if d.size else 1.0

    def bounding_box(self) -> BoundingBox:
        """The smallest box holding the set (exact for a box; 2 nu linear programs otherwise)."""
        if self._bbox is not None:
            return self._bbox
        lo, hi = self.lower.copy(), self.upper.copy()
        if not self.is_box:
            from scipy.optimize import linprog  # lazy: scipy.optimize takes about 0.2 s to load

            bounds = [
                (None if math.isinf(low) else low, None if math.isinf(high) else high)
                for low, high in zip(self.lower.tolist(), self.upper.tolist(), strict=True)
            ]
            for i in range(self.nu):
                for sign, out in ((1.0, lo), (-1.0, hi)):
                    c = np.zeros(self.nu)
                    c[i] = sign
                    res = linprog(c, A_ub=self._A_unit, b_ub=self._b_unit, bounds=bounds)
                    if res.status == 0:
                        value = float(res.x[i])
                        out[i] = max(out[i], value) if sign > 0 else min(out[i], value)
        bounded = bool(np.isfinite(lo).all() and np.isfinite(hi).all())
        center = (lo + hi) / 2.0 if bounded else np.zeros(self.nu)
        radius = norm((hi - lo) / 2.0) if bounded else math.inf  # no overflow of squares
        self._bbox = BoundingBox(readonly(lo), readonly(hi), bounded, readonly(center), radius)
        return self._bbox

    def bring_near(self, a: FloatArray) -> FloatArray:
        """`a` moved to within `FAR` set sizes of the bounding box where it lies further out.

        Returns a new array. A box (or a set unbounded somewhere) clips those coordinates,
        unbounded ones untouched: the Euclidean projection onto a box (separable, 1-Lipschitz
        per coordinate) is exactly unchanged by it. Other bounded sets move the action towards
        the bounding box's centre along its direction, which keeps the projection's limit (the
        set's point furthest in that direction). QPs see only such inputs, so their data stays
        finite and well scaled up to the float64 maximum. `a`: float64, shape (nu,) or (N, nu).
        """
        lo, hi = self._near()
        box = self.bounding_box()
        if self.is_box or not box.bounded:
            return np.minimum(np.maximum(a, lo), hi)
        # A bounded non-box set: move a far action towards the bounding box's centre along
        # its own direction (clipping each coordinate would turn that direction, and with it
        # the projection: (1e9, 2e9) onto the triangle a1 + a2 <= 1, a >= 0 gave (0.5, 0.5)
        # instead of (0, 1)). Actions already in the region are returned as they are.
        c = box.center
        d = a - c
        with np.errstate(divide="ignore", invalid="ignore"):
            t_hi = np.where(d > 0, (hi - c) / d, np.inf)
            t_lo = np.where(d < 0, (lo - c) / d, np.inf)
        t = np.minimum(t_hi, t_lo).min(axis=-1, keepdims=True)
        return np.where(t < 1.0, c + np.minimum(t, 1.0) * d, a)

    def _near(self) -> tuple[FloatArray, FloatArray]:
        near = self._near_region
        if near is None:
            box = self.bounding_box()
            size = max(self.scale, box.radius if box.bounded else 0.0)
            lo = np.where(np.isfinite(box.lower), box.lower - FAR * size, -np.inf)
            hi = np.where(np.isfinite(box.upper), box.upper + FAR * size, np.inf)
            near = self._near_region = (readonly(lo), readonly(hi))
        return near

    def violation(self, a: Any) -> float:
        """Largest distance by which `a` violates a constraint (0 inside)."""
        a = check_array("a", a, (self.nu,))
        if not self._d.size:
            return 0.0
        return max(0.0, float(np.max(self._C @ a - self._d)))

    def contains(self, a: Any, tol: float = 1e-9) -> bool:
        """Whether `a` lies in the set up to `tol` per (unit-normal) constraint row."""
        tol = check_number("tol", tol, low=0.0)
        return self.violation(a) <= tol

    def __and__(self, other: Any) -> ActionSet:
        """Intersection of two action sets (a `Box` for two boxes, else an `Intersection`)."""
        if not isinstance(other, ActionSet):
            raise DimensionError(
                f"other: expected an ActionSet to intersect with, got {type(other).__name__}"
            )
        return Intersection(self, other)

    def _check_nonempty(self) -> None:
        if not self._d.size:
            return
        from scipy.optimize import linprog  # lazy: scipy.optimize takes about 0.2 s to load

        res = linprog(np.zeros(self.nu), A_ub=self._C, b_ub=self._d, bounds=(None, None))
        if res.status == 2:
            raise DimensionError(
                f"{type(self).__name__}: expected a non-empty set, found no action satisfying "
                "its constraints (linear program infeasible)"
            )


def _check_shape(shape: Any) -> tuple[int]:
    """`shape` as a 1-D shape tuple `(nu,)`."""
    if isinstance(shape, (str, bytes)) or not isinstance(shape, Sequence):
        raise DimensionError(f"shape: expected a tuple (nu,), got {shape!r}")
    if len(shape) != 1:
        raise DimensionError(f"shape: expected a 1-D shape (nu,), got {tuple(shape)!r}")
    n = shape[0]
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) < 1:
        raise DimensionError(f"shape: expected (nu,) with an integer nu >= 1, got {tuple(shape)!r}")
    return (int(n),)


class Box(ActionSet):
    """Box `lower <= a <= upper`; entries may be infinite, scalars broadcast to `shape`.

    Raises:
        DimensionError: mismatched shapes, NaN, a `shape` that is not a tuple `(nu,)`, or an
            empty box (`lower > upper`).
    """

    def __init__(self, lower: Any, upper: Any, shape: Sequence[int] | None = None) -> None:
        lo = check_array("lower", lower, finite=False, copy=True)
        hi = check_array("upper", upper, finite=False, copy=True)
        for name, arr in (("lower", lo), ("upper", hi)):
            if np.isnan(arr).any():
                raise DimensionError(f"{name}: expected numbers or +-inf, found NaN")
        target: tuple[int, ...]
        if shape is not None:
            target = _check_shape(shape)
        elif lo.ndim == 1:
            target = lo.shape
        elif hi.ndim == 1:
            target = hi.shape
        elif lo.ndim == 0 and hi.ndim == 0:
            raise DimensionError("shape: needed when lower and upper are both scalars")
        else:
            raise DimensionError(
                f"lower, upper: expected scalars or 1-D bounds, got shapes {lo.shape} and "
                f"{hi.shape}"
            )
        if len(target) != 1 or target[0] < 1:
            raise DimensionError(f"lower, upper: expected 1-D bounds of size >= 1, got {target}")
        for name, arr in (("lower", lo), ("upper", hi)):
            if arr.ndim != 0 and arr.shape != target:
                raise DimensionError(f"{name}: expected shape {target}, got {arr.shape}")
        lo = np.broadcast_to(lo, target).copy()
        hi = np.broadcast_to(hi, target).copy()
        if np.any(lo > hi):
            i = int(np.flatnonzero(lo > hi)[0])
            raise DimensionError(
                f"lower, upper: expected lower <= upper (a non-empty box), "
                f"found lower[{i}] = {lo[i]} > upper[{i}] = {hi[i]}"
            )
        if np.any(lo == np.inf) or np.any(hi == -np.inf):
            raise DimensionError("lower, upper: expected lower < +inf and upper > -inf (empty box)")
        nu = target[0]
        self._setup(lo, hi, np.zeros((0, nu)), np.zeros(0))

    def __and__(self, other: Any) -> ActionSet:
        """Intersection; two boxes give a box."""
        if isinstance(other, Box):
            if other.nu != self.nu:
                raise DimensionError(f"other: expected a set in R^{self.nu}, got R^{other.nu}")
            return Box(np.maximum(self.lower, other.lower), np.minimum(self.upper, other.upper))
        return super().__and__(other)

    def __repr__(self) -> str:
        return f"Box(lower={self.lower.tolist()}, upper={self.upper.tolist()})"


class Polytope(ActionSet):
    """Polyhedron `A a <= b` (A of shape (m, nu), finite; it may be unbounded).

    Rows are normalised without overflow, so rows with entries up to the float64 maximum
    keep their direction.

    Raises:
        DimensionError: mismatched shapes, non-finite entries, or an empty set (checked by LP).
    """

    def __init__(self, A: Any, b: Any) -> None:
        A_ = check_array("A", A, (None, None), copy=True)
        if A_.shape[1] == 0:
            raise DimensionError(f"A: expected at least one column (nu >= 1), got {A_.shape}")
        b_ = check_array("b", b, (A_.shape[0],), copy=True)
        nu = A_.shape[1]
        self._setup(np.full(nu, -np.inf), np.full(nu, np.inf), A_, b_)
        self._check_nonempty()

    def __repr__(self) -> str:
        return f"Polytope(rows={self.A.shape[0]}, nu={self.nu})"


class Intersection(ActionSet):
    """Intersection of action sets: the box parts meet, the general rows stack.

    Raises:
        DimensionError: sets of different dimensions, or an empty intersection.
    """

    def __init__(self, *sets: ActionSet) -> None:
        if not sets:
            raise DimensionError("sets: expected at least one ActionSet, got none")
        for i, s in enumerate(sets):
            if not isinstance(s, ActionSet):
                raise DimensionError(f"sets[{i}]: expected an ActionSet, got {type(s).__name__}")
            if s.nu != sets[0].nu:
                raise DimensionError(
                    f"sets[{i}]: expected a set in R^{sets[0].nu} like sets[0], got R^{s.nu}"
                )
        self.sets: tuple[ActionSet, ...] = tuple(
            part for s in sets for part in (s.sets if isinstance(s, Intersection) else (s,))
        )
        lo = np.max([s.lower for s in sets], axis=0)
        hi = np.min([s.upper for s in sets], axis=0)
        if np.any(lo > hi):
            i = int(np.flatnonzero(lo > hi)[0])
            raise DimensionError(
                f"Intersection: expected a non-empty set, found lower[{i}] = {lo[i]} > "
                f"upper[{i}] = {hi[i]}"
            )
        A = np.vstack([s.A for s in sets])
        b = np.concatenate([s.b for s in sets])
        self._setup(lo, hi, A, b)
        self._check_nonempty()

    def __repr__(self) -> str:
        return f"Intersection({', '.join(repr(s) for s in self.sets)})"


__all__ = ["ActionSet", "BoundingBox", "Box", "Intersection", "Polytope"]
