"""The lexicographic QP correction of paper Section 5.2 (the one-step bounded correction).

When actions must lie in a convex polyhedron D (`adrctl.solvers.action_sets`), the ADR action
`a_hat` is replaced by the lexicographic optimum of Problem 1 (Theorem 5.1: Pareto optimal and
unique):

* level 1 (Problem 2): `min ||P^T (a - a_hat)||` s.t. `a in D`, the constraint part first;
* level 2 (Problem 3): `min ||Z^T (a - a_hat)||` s.t. `a in D`, `P^T a = P^T a1*`, the free part.

Level 1 is strictly convex in `y = P^T a`, so its optimal set is exactly `{a in D : P^T a = y1}`
for any level-1 solution `a1`, `y1 = P^T a1`; level 2 is then solved in the free coordinates
`a = P y1 + Z w`, so the level-1 value is kept by construction. Every QP goes through
`qpsolvers.Problem` and `qpsolvers.solve_problem`, with the backend chosen by name; the
scheme (PSD level 1, level-2 slack, fallback chain, failures) is documented on
`LexicographicProjector`. The sets themselves live in `action_sets` and are re-exported here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from operator import sub
from typing import Any, Literal

import numpy as np
import scipy.sparse as spa

from adrctl._validation import (
    FloatArray,
    check_array,
    check_array_fast,
    check_integer,
    check_number,
)
from adrctl.errors import DimensionError, SolverError
from adrctl.solvers._backends import (
    DEFAULT_FALLBACK,
    DEFAULT_OPTIONS,
    PSD_BACKENDS,
    backend_chain,
    backend_options,
    qpsolvers,
    readonly,
    solve_qp,
)
from adrctl.solvers.action_sets import ActionSet, Box, Intersection, Polytope

Metric = Literal["paper", "residual"]

_PROX_ITERATIONS = 100
# daqp's own proximal-point iterations for the PSD level 1 (Hessian normalised to norm <= 2):
# larger eps_prox gives cleaner feasibility, smaller fewer iterations; 1e-3 balances both.
_DAQP_LEVEL1 = {"eps_prox": 1e-3, "eta_prox": 1e-12}
_P_ORTHONORMAL_TOL = 1e-8
_ZERO_ROW = 1e-12  # a unit row of D whose free part C_i Z is smaller is a y-only row
_EPS = float(np.finfo(np.float64).eps)
_UNIT_CAP = 100.0  # QP units never exceed this many half-diagonals of a bounded set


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


@dataclass(slots=True)
class _BackendData:
    """Constant QP data of one backend for one `_Stage`, in the projector's units.

    Dense or sparse as the backend prefers, as private writable copies (daqp rejects read-only
    buffers). Level 1 gives daqp the box as simple bounds, the others get rows; level 2 works
    in the free coordinates w with rows `G2 w <= d2 - CP y1 + s` (right-hand sides relative to
    the projector's origin, before the division by the unit).
    """

    H1: Any
    G1: Any
    h1: FloatArray | None
    lb: FloatArray | None
    ub: FloatArray | None
    H2: Any
    G2: Any
    CP: FloatArray
    d2: FloatArray


@dataclass(frozen=True, slots=True)
class _Try:
    """One backend's attempt at one level: the point (None if refused), why, its violation."""

    point: FloatArray | None
    why: str
    violation: float


class _Stage:
    """P-dependent data, built once per distinct `(P, weights)` and cached by the projector."""

    __slots__ = ("H1", "H1_pd", "P", "PT", "V", "W", "Z", "ZT", "by_backend", "r")

    def __init__(self, P: FloatArray, W: FloatArray, prox: float) -> None:
        nu, r = P.shape
        self.r = r
        self.P = readonly(P.copy())
        self.PT = readonly(np.ascontiguousarray(P.T))
        self.W = readonly(W.copy())  # true weights (ones for the paper metric)
        # Z: orthonormal complement of range(P), from a complete QR of P.
        Z = np.linalg.qr(P, mode="complete")[0][:, r:] if r else np.eye(nu)
        self.Z = readonly(np.ascontiguousarray(Z))
        self.ZT = readonly(np.ascontiguousarray(Z.T))
        self.V = readonly(np.vstack([W[:, None] * P.T, Z.T]))  # [W P^T; Z^T]: f1 and f2 parts
        # Level 1: 1/2 a^T H1 a + q^T a = f1^2 + const with weights normalised to max 1.
        Wn = W / W.max() if r else W
        H1 = 2.0 * (P * Wn**2) @ P.T
        self.H1 = readonly((H1 + H1.T) / 2.0)
        # For backends that need a PD Hessian: add the proximal term prox * ||Z^T (a - a_k)||^2.
        self.H1_pd = readonly(self.H1 + 2.0 * prox * (Z @ Z.T))
        self.by_backend: dict[str, _BackendData] = {}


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

    Units and huge inputs. The QPs run centred on the point of D's bounding box nearest to the
    origin (the origin itself when the box holds it) in units
    of `sigma = max(max|a_hat - centre|, gap)`, capped at 100 half-diagonals of the box when
    D is bounded, so backend tolerances are relative to the problem and never grow with the input
    beyond the set's own size. An `a_hat` farther than `1e6` set sizes beyond the bounding box
    is first moved to that distance (`ActionSet.bring_near`: per coordinate for a box, along
    its direction from the box's centre for other bounded sets). This keeps every QP's data
    finite and well scaled up to the float64 maximum; for the Euclidean projection onto a box,
    r = 0, the result is unchanged (to round-off) since the projection is separable and
    1-Lipschitz, and for other sets it keeps the projection's limit along that direction.
    Level 1 (r > 0) sees only the constraint part `P P^T a_hat` (or `constraint_part`), in
    its own units: a huge free part along an unbounded coordinate no longer sets them. Only
    a constraint part itself beyond that distance is replaced by that of the input brought
    near, which then changes it. For an unbounded D the units are not capped (the answer may
    be as large as the input).

    Acceptance. A backend's point is accepted only if it violates no row of D by more than
    `10 tol s`, where `s` is the set's own scale (`ActionSet.scale`, at least 1), beyond the
    round-off of evaluating the row at the point (which matters only along the unbounded
    coordinates of an unbounded D, where the answer may be huge). A level whose backend fails
    (no solution, an exception, a non-finite point, or a point outside that tolerance) goes to
    the next backend of the chain. If level 1 fails on every backend, `project` raises
    `SolverError` (there is no point to return); if only level 2 fails, it returns the level-1
    point (in D, optimal for the constraint part) with `found=False` and
    `status="level 2 failed"`. The raw action is never returned when it lies outside D, and a
    solution is never clipped.

    Args:
        action_set: the set D (`Box`, `Polytope` or an intersection).
        solver: primary qpsolvers backend name; "daqp" suits these small dense problems.
        metric: "paper" (default) or "residual" (see above).
        fallback: backends tried in order after `solver`; None means `DEFAULT_FALLBACK`
            (clarabel, piqp) restricted to the installed ones; () disables fallback.
        tol: feasibility tolerance [action units, distance to a face of D]: `a_hat` within
            `tol` of D is returned as is; `tol` (in QP units) is the level-2 retry slack and
            `10 tol s` the largest violation of D accepted from a backend (see above).
        prox: proximal weight of the level-1 iterations run for backends that need a PD
            Hessian, relative to the largest weight (daqp runs its own, `eps_prox=1e-3`,
            which `solver_options={"daqp": {...}}` overrides).
        solver_options: per-backend settings merged over `DEFAULT_OPTIONS`.
        cache_size: number of distinct `(P, weights)` whose matrices are kept.

    Raises:
        SolverError: `solver` or a `fallback` name not in `qpsolvers.available_solvers`.
        DimensionError: a bad `metric`, `tol`, `prox`, `cache_size` or `action_set`.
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
        chain = backend_chain(solver, fallback)
        self.solver = chain[0]
        self.fallback: tuple[str, ...] = chain[1:]
        self._chain = chain
        if metric not in ("paper", "residual"):
            raise DimensionError(f"metric: expected 'paper' or 'residual', got {metric!r}")
        self.metric: Metric = metric
        # numpy numbers too (np.float32 tolerances, np.int64 sizes)
        self.tol = check_number("tol", tol, low=0.0, low_open=True)
        self.prox = check_number("prox", prox, low=0.0, low_open=True)
        cache_size = check_integer("cache_size", cache_size, low=1)
        self.options: dict[str, dict[str, Any]] = backend_options(chain, solver_options)
        self._cache_size = cache_size
        self._cache: dict[tuple[Any, ...], _Stage] = {}
        self._nu = action_set.nu
        self._shape = (self._nu,)
        self._C, self._d = action_set.rows
        lo, hi = action_set.lower, action_set.upper
        self._has_box = bool(np.isfinite(lo).any() or np.isfinite(hi).any())
        # Units: origin and scale of the QPs for a bounded set, and the clipping region.
        bbox = action_set.bounding_box()
        self._bounded = bbox.bounded
        # The point of the bounding box nearest to 0: 0 itself for sets around the origin.
        self._origin = np.clip(0.0, bbox.lower, bbox.upper)
        self._unit = bbox.radius if bbox.bounded and bbox.radius > 0 else 1.0
        self._accept = 10.0 * self.tol * action_set.scale
        # Membership test of `gap` for a pure box (no general rows): the bounds as floats,
        # one pair when they are the same for every coordinate (Box(0, 1) of the MPE actions).
        self._box: tuple[list[float], list[float]] | None = None
        self._box_uniform: tuple[float, float] | None = None
        if action_set.is_box:  # zero rows of A (0 <= b) constrain nothing
            lo_l, hi_l = lo.tolist(), hi.tolist()
            self._box = (lo_l, hi_l)
            if len(set(lo_l)) <= 1 and len(set(hi_l)) <= 1 and lo_l:
                self._box_uniform = (lo_l[0], hi_l[0])

    @property
    def chain(self) -> tuple[str, ...]:
        """Backends in the order they are tried: the primary one, then the fallbacks."""
        return self._chain

    @property
    def nu(self) -> int:
        """Action dimension of the set."""
        return self._nu

    def gap(self, a: FloatArray) -> float:
        """How far `a` lies outside D: `max(C a - d)` over the unit rows (-inf without rows).

        The cheap membership test of the fast path (`a` lies in D up to `tol` when the gap is
        `<= tol`). Unchecked, for hot paths: `a` must already be a finite float64 array of
        shape (nu,). For a box it compares the coordinates with the bounds directly, with the
        same floating point operations as the rows `a_i - upper_i` and `lower_i - a_i`, so the
        value is exactly that of `C a - d`.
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

    _gap = gap  # the old private name, kept for callers outside the package

    # -- data per (P, weights) ---------------------------------------------------------------

    def _stage(self, P: Any, weights: Any) -> _Stage:
        """Validate P (and weights) once per distinct content and return the cached data."""
        if type(P) is np.ndarray and P.dtype.kind not in "fiub":
            raise DimensionError(f"P: expected a real array, got dtype {P.dtype}")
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

    def _matrices(self, stage: _Stage, backend: str) -> _BackendData:
        """The constant QP data of one backend (see `_BackendData`), built once per stage."""
        got = stage.by_backend.get(backend)
        if got is not None:
            return got
        sparse = backend not in qpsolvers().dense_solvers
        conv: Any = spa.csc_matrix if sparse else np.array
        H1 = stage.H1 if backend in PSD_BACKENDS else stage.H1_pd
        o = self._origin
        lb: FloatArray | None = None
        ub: FloatArray | None = None
        if backend == "daqp":
            G0, h0 = self.action_set.general_rows
            if self._has_box:
                lb, ub = self.action_set.lower - o, self.action_set.upper - o
        else:
            G0, h0 = self._C, self._d
        nw = self._nu - stage.r
        # Level-2 rows in w; rows with C_i Z = 0 only bound P^T a, which level 1 already fixed
        # inside D: they are dropped (zero rows upset some backends' scaling and
        # infeasibility detection) and the final violation check still covers them.
        G2 = self._C @ stage.Z
        keep = np.linalg.norm(G2, axis=1) > _ZERO_ROW
        G2 = G2[keep]
        out = _BackendData(
            H1=conv(H1),
            G1=conv(G0) if G0.shape[0] else None,
            h1=(h0 - G0 @ o) if G0.shape[0] else None,
            lb=lb,
            ub=ub,
            H2=conv(2.0 * np.eye(nw)),
            G2=conv(G2) if G2.shape[0] else None,
            CP=(self._C @ stage.P)[keep],
            d2=self._d[keep] - G2 @ (stage.ZT @ o),
        )
        stage.by_backend[backend] = out
        return out

    # -- one QP ------------------------------------------------------------------------------

    def _violation(self, a: FloatArray) -> float:
        if not self._d.size:
            return 0.0
        return max(0.0, *(self._C @ a - self._d).tolist())

    def _check(self, x: FloatArray, why: str) -> _Try:
        """Accept the backend point `x` if no row of D is violated beyond the tolerance.

        The tolerance is absolute, `10 tol s` with `s` the set's own scale, plus the round-off
        of evaluating a row at `x` (`16 eps |C_i| |x|`, which only an unbounded coordinate of
        an unbounded D can make large); it never grows with the input.
        """
        if not np.isfinite(x).all():  # an answer beyond the float64 range (inputs near it)
            return _Try(None, "point not finite (overflow of the answer's size)", math.nan)
        v = self._violation(x)
        if v <= self._accept:
            return _Try(x, why, v)
        C, d = self._C, self._d
        worst = float(np.max(C @ x - d - 16.0 * _EPS * (np.abs(C) @ np.abs(x))))
        if worst > self._accept:
            return _Try(None, f"point outside D by {v:.3g} > {self._accept:.3g}", v)
        return _Try(x, why, v)

    def _level1(self, backend: str, stage: _Stage, a: FloatArray, sigma: float) -> _Try:
        """Problem 2 with one backend, in units of `sigma` around the origin."""
        data = self._matrices(stage, backend)
        o = self._origin
        a_s = (a - o) / sigma
        h_s = None if data.h1 is None else data.h1 / sigma
        lb_s = None if data.lb is None else data.lb / sigma
        ub_s = None if data.ub is None else data.ub / sigma
        r = stage.r
        opts = self.options[backend]
        if backend in PSD_BACKENDS or r == self._nu:
            if backend == "daqp" and r < self._nu:
                opts = {**_DAQP_LEVEL1, **opts}
            q = -np.asarray(data.H1 @ a_s)
            out = solve_qp(backend, data.H1, q, data.G1, h_s, None, None, lb_s, ub_s, opts)
            x, why = out.x, out.why
        else:
            x, why, ak = None, "no proximal iteration", a_s
            q0 = -(stage.H1 @ a_s)
            for _ in range(_PROX_ITERATIONS):
                q = q0 - 2.0 * self.prox * (stage.Z @ (stage.ZT @ ak))
                out = solve_qp(backend, data.H1, q, data.G1, h_s, None, None, lb_s, ub_s, opts)
                x, why = out.x, out.why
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
            return _Try(None, why, math.nan)
        return self._check(o + x * sigma, why)

    def _level2(
        self, backend: str, stage: _Stage, a: FloatArray, y1: FloatArray, slack: float,
        sigma: float,
    ) -> _Try:  # fmt: skip
        """Problem 3 with one backend in the free coordinates a = P y1 + Z w (units of sigma)."""
        data = self._matrices(stage, backend)
        zo = stage.ZT @ self._origin
        q2 = (-2.0 / sigma) * (stage.ZT @ a - zo)
        h2 = (data.d2 - data.CP @ y1 + slack) / sigma if data.G2 is not None else None
        out = solve_qp(backend, data.H2, q2, data.G2, h2, options=self.options[backend])
        if out.x is None:
            return _Try(None, out.why, math.nan)
        return self._check(stage.P @ y1 + stage.Z @ (zo + out.x * sigma), out.why)

    # -- the projection ----------------------------------------------------------------------

    def project(
        self, a_hat: Any, P: Any, *, weights: Any = None, constraint_part: Any = None
    ) -> Projection:
        """Lexicographic projection of `a_hat` onto D with constraint directions `P`.

        Args:
            a_hat: the (ADR-corrected) action, shape (nu,); never modified.
            P: orthonormal constraint directions, shape (nu, r), r = 0..nu; r = 0 gives the
                Euclidean projection onto D.
            weights: singular values of `Na P`, shape (r,); used by `metric="residual"`
                only (required there when r > 0), ignored by the paper metric.
            constraint_part: optional `P P^T a_hat` computed apart (ADR's `P y`, shape (nu,)),
                which level 1 then aims at instead of `a_hat`'s own: with a huge free part
                `Z Z^T a`, `a_hat` holds its constraint part only to its round-off
                (`eps |a_hat|`), and the constraints would be missed by that much.

        Returns:
            A `Projection`; `a_hat` inside D comes back unchanged (a copy) with no QP.

        Raises:
            DimensionError: bad shapes, non-finite, complex, string or object values, P not
                orthonormal, bad weights.
            SolverError: level 1 (or, for r = 0, the projection) failed on every backend.
        """
        a = check_array_fast("a_hat", a_hat, self._shape)
        stage = self._stage(P, weights)
        # Fast path: already in D (up to tol).
        gap = self.gap(a)
        if gap <= self.tol:
            return Projection(
                a.copy(), True, _INSIDE, None, False, "inside", 0.0, 0.0, max(gap, 0.0)
            )
        a_in = a
        a = self.action_set.bring_near(a)  # huge inputs: see above
        # The QPs' unit: the set's size when bounded, else about the size of the answer.
        # (the gap of the action brought near: a huge coordinate of the input must not set it)
        sigma = max(float(np.abs(a - self._origin).max()), self.gap(a))
        if self._bounded:
            sigma = min(sigma, _UNIT_CAP * self._unit)
        r, nu = stage.r, self._nu
        fell_back = False
        # f1 is measured against the constraint part level 1 aims at, f2 against a_hat.
        part = None
        if r and constraint_part is not None:
            part = check_array_fast("constraint_part", constraint_part, self._shape)

        def objectives(x: FloatArray) -> tuple[float, float]:
            f1, f2 = self._objectives(stage, x, a_in)
            if part is not None:
                f1 = self._objectives(stage, x, part)[0]
            return f1, f2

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
            # Level 1 sees a_hat through P^T a_hat only: its point and unit leave out the free
            # part, which may be huge along an unbounded coordinate of D while the answer is
            # small (bringing a_hat near clipped the other coordinates and changed P^T a_hat,
            # and a unit set by it left the bounded coordinates below the QPs' tolerance).
            o = self._origin
            with np.errstate(over="ignore", invalid="ignore"):
                a_p = o + stage.P @ (stage.PT @ ((a_in if part is None else part) - o))
            if not (
                np.isfinite(a_p).all() and np.array_equal(self.action_set.bring_near(a_p), a_p)
            ):  # a constraint part far out itself: that of a_hat brought near (QP data finite)
                a_p = o + stage.P @ (stage.PT @ (a - o))
            gap_p = self.gap(a_p)
            if gap_p <= self.tol:  # the constraint part is met inside D: level 1 is trivial
                found1, viol1 = a_p, max(gap_p, 0.0)
            else:
                sigma1 = max(float(np.abs(a_p - o).max()), gap_p)
                if self._bounded:
                    sigma1 = min(sigma1, _UNIT_CAP * self._unit)
                for i, backend in enumerate(self._chain):
                    got = self._level1(backend, stage, a_p, sigma1)
                    viol1 = got.violation
                    attempts.append((backend, got.why))
                    if got.point is not None:
                        found1, fell_back = got.point, i > 0
                        break
            if found1 is None:
                detail = "; ".join(f"{s}: {w}" for s, w in attempts)
                raise SolverError(
                    f"project: level 1 (Problem 2) failed on every backend ({detail})"
                )
            a1 = found1
            y1 = stage.PT @ a1
            f1, f2 = objectives(a1)
            level1 = (
                LevelResult(1, "solved", attempts[-1][0], f1, viol1, tuple(attempts))
                if attempts
                else LevelResult(1, "skipped", None, f1, viol1)
            )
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
                got = self._level2(backend, stage, a, y1, slack, sigma)
                viol2 = got.violation
                attempts2.append((backend, got.why if slack == viol1 else f"{got.why} (relaxed)"))
                if got.point is not None:
                    a2, fell_back = got.point, fell_back or i > 0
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
                *objectives(a1), viol1,
            )  # fmt: skip
        f1, f2 = objectives(a2)
        level2 = LevelResult(2, "solved", attempts2[-1][0], f2, viol2, tuple(attempts2), slack)
        return Projection(
            a2, True, (level1, level2), level2.solver, fell_back, "solved", f1, f2, viol2
        )

    @staticmethod
    def _objectives(stage: _Stage, x: FloatArray, a: FloatArray) -> tuple[float, float]:
        """Paper f1 = ||W P^T (x - a)|| and f2 = ||Z^T (x - a)|| with one product."""
        with np.errstate(over="ignore"):
            v = (stage.V @ (x - a)).tolist()
        r = stage.r
        return math.hypot(*v[:r]), math.hypot(*v[r:])

    def __repr__(self) -> str:
        return (
            f"LexicographicProjector({self.action_set!r}, solver={self.solver!r}, "
            f"metric={self.metric!r}, fallback={self.fallback!r})"
        )


__all__ = [
    "DEFAULT_FALLBACK",
    "DEFAULT_OPTIONS",
    "ActionSet",
    "Box",
    "Intersection",
    "LevelResult",
    "LexicographicProjector",
    "Polytope",
    "Projection",
]
