"""Bounded action sets and the lexicographic QP correction of paper Section 5.2.

When actions must lie in a convex polyhedron D, the ADR action `a_hat` is replaced by the
lexicographic optimum of Problem 1 (Theorem 5.1: Pareto optimal and unique):

* level 1 (Problem 2): `min ||P^T (a - a_hat)||` s.t. `a in D`, the constraint part first;
* level 2 (Problem 3): `min ||Z^T (a - a_hat)||` s.t. `a in D`, `P^T a = P^T a1*`, the free part.

Level 1 is strictly convex in `y = P^T a`, so its optimal set is exactly `{a in D : P^T a = y1}`
for any level-1 solution `a1`, `y1 = P^T a1`; level 2 is then solved in the free coordinates
`a = P y1 + Z w`, so the level-1 value is kept by construction. Every QP goes through
`qpsolvers.Problem` and `qpsolvers.solve_problem`, with the backend chosen by name; the
scheme (PSD level 1, level-2 slack, fallback chain, failures) is documented on
`LexicographicProjector`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from operator import sub
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import scipy.sparse as spa

from adrctl._validation import FloatArray, check_array
from adrctl.errors import DimensionError, SolverError

if TYPE_CHECKING:
    from adrctl.solvers.adr import ADRPlan

Metric = Literal["paper", "residual"]

#: Tried in this order after the primary backend when `fallback=None` (installed ones only).
DEFAULT_FALLBACK: tuple[str, ...] = ("clarabel", "piqp", "proxqp")

#: Backend settings passed to `qpsolvers.solve_problem` (override with `solver_options=`).
#: Tight tolerances: the projection must be exact to ~1e-9, not to a solver's loose default.
DEFAULT_OPTIONS: dict[str, dict[str, Any]] = {
    "daqp": {"primal_tol": 1e-12},
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
    "piqp": {
        "eps_abs": 1e-12,
        "eps_rel": 0.0,
        "check_duality_gap": True,
        "eps_duality_gap_abs": 1e-12,
        "eps_duality_gap_rel": 0.0,
    },
    "proxqp": {"eps_abs": 1e-12, "eps_rel": 0.0, "max_iter": 10000},
    "osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "polish": True, "max_iter": 20000},
}

# Backends known to accept a positive semi-definite Hessian (level 1 is only PSD when r < nu).
# daqp does so through its proximal-point iterations (`eps_prox > 0`), set for level 1 below.
# Every other backend (quadprog, unknown ones) gets our own proximal-point loop on level 1.
_PSD_BACKENDS = frozenset(
    {"daqp", "clarabel", "piqp", "proxqp", "osqp", "scs", "cvxopt", "highs", "gurobi", "mosek"}
)
_PROX_ITERATIONS = 100
# daqp's own proximal-point iterations for the PSD level 1 (Hessian normalised to norm <= 2):
# larger eps_prox gives cleaner feasibility, smaller fewer iterations; 1e-3 balances both.
_DAQP_LEVEL1 = {"eps_prox": 1e-3, "eta_prox": 1e-12}
_P_ORTHONORMAL_TOL = 1e-8
_ZERO_ROW = 1e-12  # a unit row of D whose free part C_i Z is smaller is a y-only row


def _readonly(arr: FloatArray) -> FloatArray:
    arr.setflags(write=False)
    return arr


# --------------------------------------------------------------------------------------------
# Action sets
# --------------------------------------------------------------------------------------------


class ActionSet:
    """A closed convex polyhedron `{a : lower <= a <= upper, A a <= b}` of actions (the paper's D).

    `lower`/`upper` hold the box part (entries may be infinite), `A`/`b` the general rows.
    Build one with `Box`, `Polytope` or `&` (intersection); the arrays are read-only.
    """

    lower: FloatArray
    upper: FloatArray
    A: FloatArray
    b: FloatArray

    def _setup(self, lower: FloatArray, upper: FloatArray, A: FloatArray, b: FloatArray) -> None:
        self.lower = _readonly(lower)
        self.upper = _readonly(upper)
        self.A = _readonly(A)
        self.b = _readonly(b)
        nu = lower.shape[0]
        # Unit-normalised finite rows C a <= d: violations are distances to each half-space.
        norms = np.linalg.norm(A, axis=1)
        keep = norms > 0.0
        if np.any(b[~keep] < 0.0):
            i = int(np.flatnonzero(~keep & (b < 0.0))[0])
            raise DimensionError(
                f"A, b: row {i} reads 0 <= {b[i]} (a zero row of A), so the set is empty"
            )
        A_unit = A[keep] / norms[keep, None]
        b_unit = b[keep] / norms[keep]
        eye = np.eye(nu)
        up, lo = np.isfinite(upper), np.isfinite(lower)
        self._A_unit = _readonly(A_unit)
        self._b_unit = _readonly(b_unit)
        self._C = _readonly(np.vstack([A_unit, eye[up], -eye[lo]]))
        self._d = _readonly(np.concatenate([b_unit, upper[up], -lower[lo]]))

    @property
    def nu(self) -> int:
        """Action dimension."""
        return int(self.lower.shape[0])

    @property
    def rows(self) -> tuple[FloatArray, FloatArray]:
        """All finite constraints as unit-normalised rows `(C, d)` with `C a <= d`."""
        return self._C, self._d

    def violation(self, a: Any) -> float:
        """Largest distance by which `a` violates a constraint (0 inside)."""
        a = check_array("a", a, (self.nu,))
        if not self._d.size:
            return 0.0
        return max(0.0, float(np.max(self._C @ a - self._d)))

    def contains(self, a: Any, tol: float = 1e-9) -> bool:
        """Whether `a` lies in the set up to `tol` per (unit-normal) constraint row."""
        return self.violation(a) <= tol

    def __and__(self, other: ActionSet) -> ActionSet:
        """Intersection of two action sets (a `Box` for two boxes, else an `Intersection`)."""
        if not isinstance(other, ActionSet):
            return NotImplemented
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


class Box(ActionSet):
    """Box `lower <= a <= upper`; entries may be infinite, scalars broadcast to `shape`.

    Raises:
        DimensionError: mismatched shapes, NaN, or an empty box (`lower > upper`).
    """

    def __init__(self, lower: Any, upper: Any, shape: Sequence[int] | None = None) -> None:
        lo = check_array("lower", lower, finite=False, copy=True)
        hi = check_array("upper", upper, finite=False, copy=True)
        for name, arr in (("lower", lo), ("upper", hi)):
            if np.isnan(arr).any():
                raise DimensionError(f"{name}: expected numbers or +-inf, found NaN")
        if shape is not None:
            target = tuple(int(s) for s in shape)
        elif lo.ndim == 1:
            target = lo.shape
        elif hi.ndim == 1:
            target = hi.shape
        else:
            raise DimensionError("shape: needed when lower and upper are both scalars")
        if len(target) != 1:
            raise DimensionError(f"shape: expected a 1-D shape (nu,), got {target}")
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

    def __and__(self, other: ActionSet) -> ActionSet:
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


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class LevelResult:
    """Outcome of one level of the lexicographic projection.

    Attributes:
        level: 1 (Problem 2, constraint part) or 2 (Problem 3, free part).
        status: "inside" (fast path, no QP), "solved", "skipped" (trivial level) or "failed".
        solver: the backend whose answer was accepted (None without a QP).
        objective: the level's objective at its point: f1 = ||W P^T (a - a_hat)|| (W = I for
            metric "paper", diag(S) for "residual") or f2 = ||Z^T (a - a_hat)||.
        violation: largest violation of D at the level's point (a distance).
        attempts: (backend, outcome) for every backend tried, in order.
        slack: level 2 only, the relaxation s of D's rows in Problem 3 (see the projector).
    """

    level: int
    status: str
    solver: str | None
    objective: float
    violation: float
    attempts: tuple[tuple[str, str], ...] = ()
    slack: float = 0.0


@dataclass(frozen=True, slots=True)
class Projection:
    """Result of `LexicographicProjector.project`.

    Attributes:
        action: the bounded action, shape (nu,) (a new array).
        found: True when every level that had to run was solved and accepted.
        levels: the two `LevelResult`s (level 1, level 2).
        solver: backend that produced `action` (None on the fast path).
        fell_back: whether any level needed a backend other than the primary one.
        status: "inside", "solved", or "level 2 failed" (then `action` is the level-1 point).
        f1: paper f1 at `action` in the projector's metric (see `LevelResult.objective`).
        f2: paper f2 = ||Z^T (action - a_hat)||.
        violation: largest violation of D at `action` (a distance).
    """

    action: FloatArray
    found: bool
    levels: tuple[LevelResult, LevelResult]
    solver: str | None
    fell_back: bool
    status: str
    f1: float
    f2: float
    violation: float

    @property
    def inside(self) -> bool:
        """Whether `a_hat` already lay in D (fast path, returned unchanged)."""
        return self.status == "inside"


_INSIDE = (
    LevelResult(1, "inside", None, 0.0, 0.0),
    LevelResult(2, "inside", None, 0.0, 0.0),
)


# --------------------------------------------------------------------------------------------
# The projector
# --------------------------------------------------------------------------------------------


def _as_float(name: str, value: Any) -> FloatArray:
    """`value` as a float64 array; anything numpy cannot convert raises a DimensionError."""
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return check_array(name, value)


_QP: Any = None


def _qpsolvers() -> Any:
    """qpsolvers, imported on first use: it loads every installed backend (about 0.2 s)."""
    global _QP
    if _QP is None:
        import qpsolvers

        _QP = qpsolvers
    return _QP


def _check_backend(name: Any, argname: str) -> str:
    available = list(_qpsolvers().available_solvers)
    if not isinstance(name, str) or name not in available:
        raise SolverError(
            f"{argname}: expected a name in qpsolvers.available_solvers {available}, got {name!r}"
        )
    return name


class _Stage:
    """P-dependent data, built once per distinct `(P, weights)` and cached by the projector."""

    __slots__ = ("H1", "H1_pd", "P", "PT", "V", "W", "Z", "ZT", "by_backend", "r")

    def __init__(self, P: FloatArray, W: FloatArray, prox: float) -> None:
        nu, r = P.shape
        self.r = r
        self.P = _readonly(P.copy())
        self.PT = _readonly(np.ascontiguousarray(P.T))
        self.W = _readonly(W.copy())  # true weights (ones for the paper metric)
        # Z: orthonormal complement of range(P), from a complete QR of P.
        Z = np.linalg.qr(P, mode="complete")[0][:, r:] if r else np.eye(nu)
        self.Z = _readonly(np.ascontiguousarray(Z))
        self.ZT = _readonly(np.ascontiguousarray(Z.T))
        self.V = _readonly(np.vstack([W[:, None] * P.T, Z.T]))  # [W P^T; Z^T]: f1 and f2 parts
        # Level 1: 1/2 a^T H1 a + q^T a = f1^2 + const with weights normalised to max 1.
        Wn = W / W.max() if r else W
        H1 = 2.0 * (P * Wn**2) @ P.T
        self.H1 = _readonly((H1 + H1.T) / 2.0)
        # For backends that need a PD Hessian: add the proximal term prox * ||Z^T (a - a_k)||^2.
        self.H1_pd = _readonly(self.H1 + 2.0 * prox * (Z @ Z.T))
        self.by_backend: dict[str, tuple[Any, ...]] = {}


class LexicographicProjector:
    """Lexicographic projection onto a bounded action set (paper Problems 1-3, Theorem 5.1).

    Level 1 (Problem 2) minimises the constraint part `||W P^T (a - a_hat)||` over D, where
    `W = I` for `metric="paper"` and `W = diag(S)` for `metric="residual"` (S: singular values
    of `Na P`, passed as `weights=`), which minimises the true ADR residual
    `||Na a + Ns x + n1||`. Level 1 is strictly convex in `y = P^T a`, so its optimal set is
    `{a in D : P^T a = y1}` with `y1 = P^T a1` for any level-1 solution `a1`.

    Level 2 (Problem 3) is solved in the free coordinates: `a = P y1 + Z w`, so `P^T a = y1`
    holds by construction, and `min ||w - Z^T a_hat||` s.t. `C (P y1 + Z w) <= d + s`. The
    slack `s` is the level-1 point's own violation of D (0 for an exact solve), so that
    `w1 = Z^T a1` is always feasible; if a backend still fails, it is retried once with
    `s + tol` before the next backend. Level 2 thus never makes f1 worse.

    Level 1 has the PSD Hessian `P W^2 P^T`. daqp solves it with its proximal-point
    iterations, clarabel/proxqp/piqp/osqp accept it as is; other backends (quadprog), which
    need a positive definite Hessian, run proximal-point iterations
    `min f1^2 + prox ||Z^T (a - a_k)||^2` from `a_0 = a_hat` until `P^T a` settles.

    The QPs run in units of `sigma = max(max|a_hat|, gap)` (gap: how far `a_hat` lies
    outside D, > tol), so backend tolerances stay relative to the size of the answer. A level whose
    backend fails (no solution, an exception, a non-finite point, or a point outside D by
    more than `10 tol sigma`) goes to the next backend of the chain. If level 1 fails on
    every backend, `project` raises `SolverError` (there is no point to return); if only
    level 2 fails, it returns the level-1 point (in D, optimal for the constraint part) with
    `found=False` and `status="level 2 failed"`. The raw action is never returned when it
    lies outside D, and a solution is never clipped.

    Args:
        action_set: the set D (`Box`, `Polytope` or an intersection).
        solver: primary qpsolvers backend name; "daqp" suits these small dense problems.
        metric: "paper" (default) or "residual" (see above).
        fallback: backends tried in order after `solver`; None means `DEFAULT_FALLBACK`
            (clarabel, piqp, proxqp) restricted to the installed ones; () disables fallback.
        tol: feasibility tolerance [action units, distance to a face of D]: `a_hat` within
            `tol` of D is returned as is; `tol sigma` is the level-2 retry slack and
            `10 tol sigma` the largest violation of D accepted from a backend.
        prox: proximal weight of the level-1 iterations run for backends that need a PD
            Hessian, relative to the largest weight (daqp runs its own, `eps_prox=1e-3`,
            which `solver_options={"daqp": {...}}` overrides).
        solver_options: per-backend settings merged over `DEFAULT_OPTIONS`.
        cache_size: number of distinct `(P, weights)` whose matrices are kept.

    Raises:
        SolverError: `solver` or a `fallback` name not in `qpsolvers.available_solvers`.
        DimensionError: a bad `metric`, `tol`, `prox` or `action_set`.
    """

    def __init__(
        self,
        action_set: ActionSet,
        solver: str = "daqp",
        *,
        metric: Metric = "paper",
        fallback: Sequence[str] | None = None,
        tol: float = 1e-9,
        prox: float = 1e-6,
        solver_options: Mapping[str, Mapping[str, Any]] | None = None,
        cache_size: int = 256,
    ) -> None:
        if not isinstance(action_set, ActionSet):
            raise DimensionError(
                "action_set: expected a Box, Polytope or intersection, "
                f"got {type(action_set).__name__}"
            )
        self.action_set = action_set
        self.solver = _check_backend(solver, "solver")
        if fallback is None:
            chain = [s for s in DEFAULT_FALLBACK if s in _qpsolvers().available_solvers]
        elif isinstance(fallback, str):
            raise SolverError(
                f"fallback: expected a sequence of names, got the string {fallback!r}"
            )
        else:
            chain = [_check_backend(s, "fallback") for s in fallback]
        self.fallback: tuple[str, ...] = tuple(dict.fromkeys(s for s in chain if s != self.solver))
        self._chain = (self.solver, *self.fallback)
        if metric not in ("paper", "residual"):
            raise DimensionError(f"metric: expected 'paper' or 'residual', got {metric!r}")
        self.metric: Metric = metric
        for name, value in (("tol", tol), ("prox", prox)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise DimensionError(f"{name}: expected a positive finite number, got {value!r}")
        self.tol = float(tol)
        self.prox = float(prox)
        self.options: dict[str, dict[str, Any]] = {}
        for name in (self.solver, *self.fallback):
            opts = dict(DEFAULT_OPTIONS.get(name, {}))
            opts.update((solver_options or {}).get(name, {}))
            self.options[name] = opts
        self._cache_size = max(1, int(cache_size))
        self._cache: dict[tuple[Any, ...], _Stage] = {}
        self._nu = action_set.nu
        self._shape = (self._nu,)
        self._C, self._d = action_set.rows
        lo, hi = action_set.lower, action_set.upper
        self._has_box = bool(np.isfinite(lo).any() or np.isfinite(hi).any())
        # Membership test of `_gap` for a pure box (no general rows): the bounds as floats,
        # one pair when they are the same for every coordinate (Box(0, 1) of the MPE actions).
        self._box: tuple[list[float], list[float]] | None = None
        self._box_uniform: tuple[float, float] | None = None
        if action_set._A_unit.shape[0] == 0:  # zero rows of A (0 <= b) constrain nothing
            lo_l, hi_l = lo.tolist(), hi.tolist()
            self._box = (lo_l, hi_l)
            if len(set(lo_l)) <= 1 and len(set(hi_l)) <= 1 and lo_l:
                self._box_uniform = (lo_l[0], hi_l[0])

    @property
    def chain(self) -> tuple[str, ...]:
        """Backends in the order they are tried: the primary one, then the fallbacks."""
        return (self.solver, *self.fallback)

    def _gap(self, a: FloatArray) -> float:
        """How far `a` lies outside D: `max(C a - d)` over the unit rows (-inf without rows).

        The cheap membership test of the fast path (`a` lies in D up to `tol` when the gap is
        `<= tol`); `a` must already be a finite float64 array of shape (nu,) (not checked).
        For a box it compares the coordinates with the bounds directly, with the same floating
        point operations as the rows `a_i - upper_i` and `lower_i - a_i`, so the value is
        exactly that of `C a - d`.
        """
        uniform = self._box_uniform
        if uniform is not None:
            v = a.tolist()
            return max(max(v) - uniform[1], uniform[0] - min(v))
        box = self._box
        if box is not None:
            v = a.tolist()
            if not v:
                return -math.inf
            return max(max(map(sub, v, box[1])), max(map(sub, box[0], v)))
        return max((self._C @ a - self._d).tolist())  # a is finite: no NaN; faster than .max()

    # -- data per (P, weights) ---------------------------------------------------------------

    def _stage(self, P: Any, weights: Any) -> _Stage:
        """Validate P (and weights) once per distinct content and return the cached data."""
        P_arr = P if type(P) is np.ndarray and P.dtype == np.float64 else _as_float("P", P)
        key: tuple[Any, ...]
        if self.metric == "residual":
            W_arr = None if weights is None else _as_float("weights", weights)
            wkey = None if W_arr is None else (W_arr.shape, W_arr.tobytes())
            key = (P_arr.shape, P_arr.tobytes(), wkey)
        else:
            key = (P_arr.shape, P_arr.tobytes())
        stage = self._cache.get(key)
        if stage is not None:
            return stage
        nu = self._nu
        P_arr = check_array("P", P_arr, (nu, None))
        r = P_arr.shape[1]
        if r > nu:
            raise DimensionError(f"P: expected at most nu = {nu} columns, got {r}")
        err = float(np.max(np.abs(P_arr.T @ P_arr - np.eye(r)))) if r else 0.0
        if err > _P_ORTHONORMAL_TOL:
            raise DimensionError(
                f"P: expected orthonormal columns (P^T P = I), found max |P^T P - I| = {err:.3g}"
            )
        if self.metric == "residual" and r:
            if weights is None:
                raise DimensionError(
                    "weights: metric='residual' needs the singular values of Na P "
                    "(weights=plan.S[k]), got None"
                )
            W = check_array("weights", weights, (r,))
            if not np.all(W > 0):
                raise DimensionError(f"weights: expected positive singular values, got {W}")
        else:
            W = np.ones(r)
        stage = _Stage(P_arr, W, self.prox)
        if len(self._cache) >= self._cache_size:
            self._cache.pop(next(iter(self._cache)))
        self._cache[key] = stage
        return stage

    def _matrices(self, stage: _Stage, backend: str) -> tuple[Any, ...]:
        """Constant QP data of one backend: `(H1, G1, h1, lb, ub, H2, G2, CP, d2)`.

        Dense or sparse as the backend prefers, as private writable copies (daqp rejects
        read-only buffers). Level 1 gives daqp the box as simple bounds, the others get rows;
        level 2 works in the free coordinates w with rows `C Z w <= d - C P y1 + s`.
        """
        got = stage.by_backend.get(backend)
        if got is not None:
            return got
        sparse = backend not in _qpsolvers().dense_solvers
        conv: Any = spa.csc_matrix if sparse else np.array
        H1 = stage.H1 if backend in _PSD_BACKENDS else stage.H1_pd
        lb: FloatArray | None = None
        ub: FloatArray | None = None
        if backend == "daqp":
            G0, h0 = self.action_set._A_unit, self.action_set._b_unit
            if self._has_box:
                lb, ub = self.action_set.lower.copy(), self.action_set.upper.copy()
        else:
            G0, h0 = self._C, self._d
        nw = self._nu - stage.r
        # Level-2 rows in w; rows with C_i Z = 0 only bound P^T a, which level 1 already fixed
        # inside D: they are dropped (zero rows upset some backends' scaling and
        # infeasibility detection) and the final violation check still covers them.
        G2 = self._C @ stage.Z
        keep = np.linalg.norm(G2, axis=1) > _ZERO_ROW
        G2 = G2[keep]
        out = (
            conv(H1),
            conv(G0) if G0.shape[0] else None,
            h0.copy() if G0.shape[0] else None,
            lb,
            ub,
            conv(2.0 * np.eye(nw)),
            conv(G2) if G2.shape[0] else None,
            (self._C @ stage.P)[keep],
            self._d[keep],
        )
        stage.by_backend[backend] = out
        return out

    # -- one QP ------------------------------------------------------------------------------

    def _solve(
        self,
        backend: str,
        H: Any,
        q: FloatArray,
        G: Any,
        h: FloatArray | None,
        lb: FloatArray | None,
        ub: FloatArray | None,
        extra: Mapping[str, Any] | None = None,
    ) -> tuple[FloatArray | None, str]:
        """Run one backend through qpsolvers; return (x, "ok") or (None, why it failed)."""
        opts = {**extra, **self.options[backend]} if extra else self.options[backend]
        qp = _QP or _qpsolvers()
        try:
            problem = qp.Problem(H, q, G, h, None, None, lb, ub)
            if backend == "daqp":
                sol = qp.solve_problem(problem, backend, **opts)
            else:  # clarabel, osqp, ... warn on every non-solved status: we report it instead
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    sol = qp.solve_problem(problem, backend, **opts)
        except Exception as exc:  # any backend error means "try the next backend"
            return None, f"{type(exc).__name__}: {exc}"
        if not sol.found or sol.x is None:
            status = ""
            extras = getattr(sol, "extras", None) or {}
            if "status" in extras:
                status = f" ({extras['status']})"
            elif "info" in extras and hasattr(extras["info"], "status"):
                status = f" ({extras['info'].status})"
            return None, f"no solution found{status}"
        x = np.asarray(sol.x, dtype=np.float64).reshape(-1)
        if x.shape != q.shape or not np.isfinite(x).all():
            return None, "non-finite or misshaped solution"
        return x, "ok"

    def _violation(self, a: FloatArray) -> float:
        if not self._d.size:
            return 0.0
        return max(0.0, *(self._C @ a - self._d).tolist())

    def _level1(
        self, backend: str, stage: _Stage, a: FloatArray, sigma: float, accept: float
    ) -> tuple[FloatArray | None, str, float]:
        """Problem 2 with one backend, in units of `sigma`: PSD as is, or proximal iterations."""
        H1, G1, h1, lb, ub, *_ = self._matrices(stage, backend)
        a_s = a / sigma
        h_s = None if h1 is None else h1 / sigma
        lb_s = None if lb is None else lb / sigma
        ub_s = None if ub is None else ub / sigma
        r = stage.r
        if backend in _PSD_BACKENDS or r == self._nu:
            extra = _DAQP_LEVEL1 if (backend == "daqp" and r < self._nu) else None
            q = -np.asarray(H1 @ a_s)
            x, why = self._solve(backend, H1, q, G1, h_s, lb_s, ub_s, extra)
        else:
            x, why, ak = None, "no proximal iteration", a_s
            q0 = -(stage.H1 @ a_s)
            for _ in range(_PROX_ITERATIONS):
                q = q0 - 2.0 * self.prox * (stage.Z @ (stage.ZT @ ak))
                x, why = self._solve(backend, H1, q, G1, h_s, lb_s, ub_s)
                if x is None:
                    break
                step = float(np.abs(stage.PT @ (x - ak)).max())
                ak = x
                if step <= 1e-12 * max(1.0, float(np.abs(stage.PT @ x).max())):
                    break
            else:
                why = f"proximal iterations did not settle in {_PROX_ITERATIONS} steps"
                x = None
        if x is None:
            return None, why, math.nan
        x = x * sigma
        v = self._violation(x)
        if v > accept:
            return None, f"point outside D by {v:.3g} > {accept:.3g}", v
        return x, why, v

    def _level2(
        self,
        backend: str,
        stage: _Stage,
        a: FloatArray,
        y1: FloatArray,
        slack: float,
        sigma: float,
        accept: float,
    ) -> tuple[FloatArray | None, str, float]:
        """Problem 3 with one backend in the free coordinates a = P y1 + Z w (units of sigma)."""
        *_, H2, G2, CP, d2 = self._matrices(stage, backend)
        q2 = (-2.0 / sigma) * (stage.ZT @ a)
        h2 = (d2 - CP @ y1 + slack) / sigma if G2 is not None else None
        w, why = self._solve(backend, H2, q2, G2, h2, None, None)
        if w is None:
            return None, why, math.nan
        x = stage.P @ y1 + stage.Z @ (w * sigma)
        v = self._violation(x)
        if v > accept:
            return None, f"point outside D by {v:.3g} > {accept:.3g}", v
        return x, why, v

    # -- the projection ----------------------------------------------------------------------

    def project(self, a_hat: Any, P: Any, *, weights: Any = None) -> Projection:
        """Lexicographic projection of `a_hat` onto D with constraint directions `P`.

        Args:
            a_hat: the (ADR-corrected) action, shape (nu,); never modified.
            P: orthonormal constraint directions, shape (nu, r), r = 0..nu; r = 0 gives the
                Euclidean projection onto D.
            weights: singular values of `Na P`, shape (r,); used by `metric="residual"`
                only (required there when r > 0), ignored by the paper metric.

        Returns:
            A `Projection`; `a_hat` inside D comes back unchanged (a copy) with no QP.

        Raises:
            DimensionError: bad shapes, non-finite values, P not orthonormal, bad weights.
            SolverError: level 1 (or, for r = 0, the projection) failed on every backend.
        """
        try:
            a = np.asarray(a_hat, dtype=np.float64)
            ok = a.shape == self._shape and math.isfinite(a.dot(a))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            a = check_array("a_hat", a_hat, (self._nu,))
        stage = self._stage(P, weights)
        # Fast path: already in D (up to tol).
        gap = self._gap(a)
        if gap <= self.tol:
            return Projection(
                a.copy(), True, _INSIDE, None, False, "inside", 0.0, 0.0, max(gap, 0.0)
            )
        # QPs run in units of sigma (about the size of the answer), tolerances scale with it.
        sigma = max(max(map(abs, a.tolist())), gap)  # > tol > 0: a_hat is outside D
        accept = 10.0 * self.tol * sigma
        r, nu = stage.r, self._nu
        fell_back = False

        # Level 1 (Problem 2).
        if r == 0:
            y1 = np.zeros(0)
            viol1 = 0.0
            level1 = LevelResult(1, "skipped", None, 0.0, gap)
            a1 = a
        else:
            attempts: list[tuple[str, str]] = []
            found1: FloatArray | None = None
            viol1 = math.nan
            for i, backend in enumerate(self._chain):
                x, why, viol1 = self._level1(backend, stage, a, sigma, accept)
                attempts.append((backend, why))
                if x is not None:
                    found1, fell_back = x, i > 0
                    break
            if found1 is None:
                detail = "; ".join(f"{s}: {w}" for s, w in attempts)
                raise SolverError(
                    f"project: level 1 (Problem 2) failed on every backend ({detail})"
                )
            a1 = found1
            y1 = stage.PT @ a1
            f1, f2 = self._objectives(stage, a1, a)
            level1 = LevelResult(1, "solved", attempts[-1][0], f1, viol1, tuple(attempts))
            if r == nu:
                level2 = LevelResult(2, "skipped", None, 0.0, viol1)
                return Projection(
                    a1.copy(), True, (level1, level2), level1.solver, fell_back, "solved",
                    f1, f2, viol1,
                )  # fmt: skip

        # Level 2 (Problem 3): first with the level-1 point's own slack, then + tol.
        attempts2: list[tuple[str, str]] = []
        a2: FloatArray | None = None
        slack = viol2 = viol1
        for i, backend in enumerate(self._chain):
            for slack in (viol1, viol1 + self.tol * sigma):
                x, why, viol2 = self._level2(backend, stage, a, y1, slack, sigma, accept)
                attempts2.append((backend, why if slack == viol1 else f"{why} (relaxed)"))
                if x is not None:
                    a2, fell_back = x, fell_back or i > 0
                    break
            if a2 is not None:
                break
        if a2 is None:
            level2 = LevelResult(2, "failed", None, math.nan, math.nan, tuple(attempts2), slack)
            detail = "; ".join(f"{s}: {w}" for s, w in attempts2)
            if r == 0:
                raise SolverError(
                    f"project: the Euclidean projection onto D failed on every backend ({detail})"
                )
            return Projection(
                a1.copy(), False, (level1, level2), level1.solver, fell_back, "level 2 failed",
                *self._objectives(stage, a1, a), viol1,
            )  # fmt: skip
        f1, f2 = self._objectives(stage, a2, a)
        level2 = LevelResult(2, "solved", attempts2[-1][0], f2, viol2, tuple(attempts2), slack)
        return Projection(
            a2, True, (level1, level2), level2.solver, fell_back, "solved", f1, f2, viol2
        )

    @staticmethod
    def _objectives(stage: _Stage, x: FloatArray, a: FloatArray) -> tuple[float, float]:
        """Paper f1 = ||W P^T (x - a)|| and f2 = ||Z^T (x - a)|| with one product."""
        v = (stage.V @ (x - a)).tolist()
        r = stage.r
        return math.hypot(*v[:r]), math.hypot(*v[r:])

    def __repr__(self) -> str:
        return (
            f"LexicographicProjector({self.action_set!r}, solver={self.solver!r}, "
            f"metric={self.metric!r}, fallback={self.fallback!r})"
        )


# --------------------------------------------------------------------------------------------
# ADR integration
# --------------------------------------------------------------------------------------------


_NO_P = tuple(_readonly(np.zeros((n, 0))) for n in range(17))  # P of rank 0, by nu


@dataclass(frozen=True, slots=True)
class BoundedCorrection:
    """Result of `correct_bounded`: ADR correction followed by the lexicographic projection.

    Attributes:
        action: the executed action, in D, shape (nu,).
        projection: the `Projection` of the ADR action.
        residual: stacked constraint residual `||Na a + Ns x + n1||` at `action`.
        unbounded_action: the ADR action `a_hat` before bounding.
        unbounded_residual: the same residual at `a_hat` (ADR's own, ~0 when reachable).
    """

    action: FloatArray
    projection: Projection
    residual: float
    unbounded_action: FloatArray
    unbounded_residual: float


def correct_bounded(
    plan: ADRPlan, t: int, x: Any, a: Any, projector: LexicographicProjector
) -> BoundedCorrection:
    """ADR correction at time `t`, then the lexicographic projection onto the bounded set.

    Computes `a_hat = plan.correct(t, x, a)` and `projector.project(a_hat, plan.P[k],
    weights=plan.S[k])` with `k = t - plan.t0`. At a stage outside the plan, or of rank 0,
    there is no constraint part: the result is the Euclidean projection of `a_hat` (which
    is `a` there) onto D, i.e. level 2 alone, and the residual is that of the stage's rows
    (0 outside the plan). When `a_hat` lies in D (the usual case) no QP runs and the
    residual is computed once, since both actions are the same.

    Raises:
        DimensionError: bad shapes or time (from the plan or the projector).
        SolverError: see `LexicographicProjector.project`.
    """
    if projector._nu != plan.nu:
        raise DimensionError(
            f"projector: expected an action set in R^{plan.nu} like the plan, "
            f"got R^{projector.action_set.nu}"
        )
    # plan.correct checks t, x and a (shapes, finiteness) and returns a new float64 array.
    a_hat = plan.correct(t, x, a)
    if type(x) is not np.ndarray or x.dtype != np.float64:
        x = check_array("x", x, (plan.nx,))  # a list, float32, ...: converted once more
    k = int(t) - plan.t0
    rows = plan.Na[k].shape[0] if 0 <= k < plan.horizon else 0
    gap = projector._gap(a_hat)
    if gap <= projector.tol:  # fast path of `project`: no QP, the action is a_hat itself
        res = Projection(
            a_hat.copy(), True, _INSIDE, None, False, "inside", 0.0, 0.0, max(gap, 0.0)
        )
        if not rows:
            return BoundedCorrection(res.action, res, 0.0, a_hat, 0.0)
        r = plan.Na[k].dot(a_hat)
        r += plan.Ns[k].dot(x) + plan.n1[k]
        residual = math.sqrt(r.dot(r))
        return BoundedCorrection(res.action, res, residual, a_hat, residual)
    if rows and plan.rank[k] > 0:
        res = projector.project(a_hat, plan.P[k], weights=plan.S[k])
    else:
        res = projector.project(
            a_hat, _NO_P[plan.nu] if plan.nu < len(_NO_P) else np.zeros((plan.nu, 0))
        )
    if not rows:
        return BoundedCorrection(res.action, res, 0.0, a_hat, 0.0)
    Na = plan.Na[k]
    base = plan.Ns[k].dot(x) + plan.n1[k]
    after = Na.dot(res.action) + base
    before = Na.dot(a_hat) + base
    residual = math.sqrt(after.dot(after))
    unbounded = math.sqrt(before.dot(before))
    return BoundedCorrection(res.action, res, residual, a_hat, unbounded)


__all__ = [
    "DEFAULT_FALLBACK",
    "DEFAULT_OPTIONS",
    "ActionSet",
    "BoundedCorrection",
    "Box",
    "Intersection",
    "LevelResult",
    "LexicographicProjector",
    "Polytope",
    "Projection",
    "correct_bounded",
]
