"""The lookahead correction: two QPs over the remaining moves on the condensed linear prediction.

With a bounded action set D, a correction that looks at one step only (paper Section 5.2)
leaves a constraint k steps ahead to the last action that can still reach it, which then
saturates. The lookahead sees the remaining moves at once. From the state `x` at stage 0,
with the moves `u = (a_0, ..., a_{m-1})` that still affect a constraint, the prediction

    x_j = Phi_j x + Gamma_j u + phi_j,   j = 0..N,

stacks every constraint row of the stages 0..N-1 and the terminal one into one residual
`r(u) = A u + B x + e`. Then:

* level 1: `min ||r(u)||^2` s.t. every `a_j in D`: the smallest violation still reachable;
* level 2: `min ||a_0 - a||^2 + spread sum_{j>0} ||a_j - a||^2` s.t. `a_j in D` and the level-1
  residual held (`V^T u = V^T u1`, V spanning the row space of A), the action closest to the
  policy's `a` among the least-violation plans.

`a_0` is executed; at the next step the problem is solved again from the new state (receding
horizon). Since the rest of the previous plan stays feasible, the reachable violation never
grows along the way (recursive feasibility). Without active bounds, `spread = 0` gives exactly
ADR's action, the projection of `a` onto the actions from which the constraints can be met.

The two QPs on condensed data `r(u) = A u + b` have one home, `TwoLevelQP`, shared with the
nonlinear layer (which feeds it its per-iteration linearisation). Here all matrices depend only
on the stage, so `Lookahead` builds its `TwoLevelQP` once; per call only the vectors
`b = B x + e` and the target `a` change. Level 1 has a semi-definite Hessian `A^T A` (daqp solves it
with its proximal-point iterations). Level 2 is semi-definite in the future moves when
`spread = 0`; they get the tiny weight `FUTURE_WEIGHT`, which backends that need a positive
definite Hessian (daqp, quadprog) require, and which leaves `a_0` unchanged to about 1e-9
(tested against a direct solve without it).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as spa

from adrctl._validation import FloatArray, check_array, check_number, norm
from adrctl.errors import ConfigError, DimensionError, SolverError
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.solvers._backends import (
    PSD_BACKENDS,
    DaqpQP,
    backend_chain,
    backend_options,
    qpsolvers,
    readonly,
    solve_qp,
)
from adrctl.solvers.action_sets import ActionSet

#: Weight of the future moves in level 2 when `spread` is smaller (see the module doc).
FUTURE_WEIGHT = 1e-10
#: daqp's proximal-point iterations for the semi-definite level 1 (Hessian normalised to 2).
DAQP_PSD = {"eps_prox": 1e-3, "eta_prox": 1e-12}
_RANK_RTOL = 1e-10
#: Level 1's linear term is capped at this many times the moves' reach (`TwoLevelQP`).
LEVEL1_CAP = 1e3


@dataclass(frozen=True, slots=True)
class LookaheadSolution:
    """Result of `Lookahead.solve`.

    Attributes:
        action: the corrected current action a_0, shape (nu,).
        actions: the planned moves a_0 .. a_{m-1}, shape (m, nu) (row 0 is `action`).
        violation_to_go: `||r(u)||` at the plan, the smallest total violation of the remaining
            constraints reachable within D from `x` (level 1's optimum).
        missed: whether `violation_to_go` exceeds `Lookahead.threshold(x)` (the constraints
            cannot all be met within D).
        solver: the backend of the accepted level-2 point (level 1's if level 2 failed).
        fell_back: whether a backend other than the primary one was needed.
        level2_found: False when level 2 failed on every backend; the plan is then level 1's
            point (least violation, in D, but not the closest to the policy).
        attempts: (level, backend, outcome) for every backend tried, in order.
    """

    action: FloatArray
    actions: FloatArray
    violation_to_go: float
    missed: bool
    solver: str
    fell_back: bool
    level2_found: bool
    attempts: tuple[tuple[int, str, str], ...]


@dataclass(slots=True)
class _BackendData:
    """Constant QP matrices in the form one backend takes (writable, dense or sparse)."""

    H1: Any
    H2: Any
    G: Any
    h: FloatArray | None
    lb: FloatArray | None
    ub: FloatArray | None
    E: Any
    daqp: dict[tuple[str, bool], DaqpQP] | None = None  # daqp's own problems, by (H, E)


@dataclass(frozen=True, slots=True)
class TwoLevelSolution:
    """Result of `TwoLevelQP.solve`.

    Attributes:
        moves: the plan u, flat, shape (m * nu,) (a new array).
        violation: `||A u + b||` at the plan.
        solver: the backend of the accepted level-2 point (level 1's if level 2 failed).
        fell_back: whether a backend other than the primary one, or level 1's point, was used.
        level2_found: False when level 2 failed on every backend (the plan is level 1's).
        attempts: (level, backend, outcome) for every backend tried, in order.
    """

    moves: FloatArray
    violation: float
    solver: str
    fell_back: bool
    level2_found: bool
    attempts: tuple[tuple[int, str, str], ...]


class TwoLevelQP:
    """The lexicographic pair of QPs on condensed data, the one home of that solve.

    For the residual `r(u) = A u + b` of the stacked moves `u = (a_0, ..., a_{m-1})`, every
    move in the set D:

    * level 1: `min ||r(u)||^2`, the smallest violation reachable within D;
    * level 2: `min sum_i weights_i (u - target)_i^2` with level 1's residual vector held
      (`V u = V u1`, V spanning the row space of A).

    The matrices depend on `A`, D and the weights only: `Lookahead` builds one per stage from
    its precomputed prediction, the nonlinear layer one per iteration from its linearisation;
    `solve` takes the vectors `b` and `target`. Level 1 is scaled so that its Hessian has
    norm 2 (daqp's proximal-point iterations solve the semi-definite problem). Backends that
    need a positive definite Hessian get the weight `FUTURE_WEIGHT` at least (see module doc).

    Units. The QPs work on `u / unit`, `unit = D.scale` (the largest offset of D's unit rows,
    at least 1): the backends' absolute tolerances (daqp's `primal_tol` 1e-12, ...) then act
    on moves of size about 1, so a set like `Box(-1e8, 1e8)` is solved as well as `Box(-1, 1)`
    (before, its actions of 5e7 made every backend miss its tolerance: status "failed" for an
    action that was safe). Sets within [-1, 1] have `unit = 1`: nothing changes for them.
    Results, violations and `start` are in action units.

    Far out of reach. When D is bounded and level 1's linear term `AT1 b` is more than
    `LEVEL1_CAP` (1e3) times the moves' reach (`sqrt(m)` times the largest action of D's
    bounding box, in those units), level 1 runs with that term scaled down to the cap: the
    problem is then nearly a linear program over D, whose plan the scaled one shares (the
    quadratic term only breaks ties), and the backends see data of the size they are built
    for. Without it a state of 1e160 (a diverged simulation) drove every backend to its
    iteration limit, about 95 s per call, and from about 1e40 all of them failed. Measured on
    the paper's two tasks from states up to 1e8: the capped plan's violation is the uncapped
    one's to 5e-15 relative, its actions to 4e-8. That does not hold for every problem: where
    the linear term is nearly orthogonal to a face of D, the quadratic term still decides the
    position along it, and the capped plan is another near-minimiser (measured on a random
    problem with a 2-move box 0.28 wide: from a state of 1.1e4 the first move was 0.029 off,
    from 1.1e6 0.079 off, with violations 2.6e-6 and 5.4e-6 above the minimum: 1.2e-10 and
    2.5e-12 relative). Raising the cap to 1e4 already made daqp fail on diverged states of the tests
    (a fallback to clarabel), so it stays. The violation reported is always that of the true
    `b`.

    Args:
        A: the residual's matrix, shape (rows, m * nu).
        action_set: D.
        weights: level 2's weight of every coordinate of u, shape (m * nu,), >= 0.
        chain: the backends, primary first (`backend_chain`).
        options: their settings (`backend_options`).
        tol: feasibility tolerance [action units]: a backend's moves are accepted when no row
            of D is violated by more than `10 tol` times the set's scale.
        rank_rtol: relative singular-value tolerance of the row space V.
    """

    def __init__(
        self,
        A: FloatArray,
        action_set: ActionSet,
        weights: FloatArray,
        *,
        chain: tuple[str, ...],
        options: dict[str, dict[str, Any]],
        tol: float,
        rank_rtol: float = _RANK_RTOL,
    ) -> None:
        nu = action_set.nu
        nv = A.shape[1]
        self.moves, self.nu = nv // nu, nu
        self.chain, self.options, self.action_set = chain, options, action_set
        self.A = A
        # Level 1 in units where its Hessian has norm 2: (1/2) u^T H1 u + (AT1 b)^T u.
        U, s, Vt = np.linalg.svd(A, full_matrices=False)
        top = float(s[0]) if s.size else 0.0
        # A / top first: 1 / top**2 and A^T A would overflow for entries of 1e154 and more.
        As = A / top if top > 0 else A
        self._H1 = 2.0 * (As.T @ As)
        self.AT1 = (2.0 / top if top > 0 else 2.0) * As.T
        rank = int(np.count_nonzero(s > rank_rtol * top)) if top > 0 else 0
        self.V = np.ascontiguousarray(Vt[:rank])  # level-2 equality rows
        # The exact plan's equality V u = -(U^T b) / s.
        self.Ur = U[:, :rank] / s[:rank]
        self._w = weights  # backends that need a PD Hessian get FUTURE_WEIGHT at least
        self._w2 = -2.0 * weights.reshape(self.moves, nu)  # q2 = (w2 * target).ravel()
        # The QPs run on the moves in units of the set's own size (`ActionSet.scale`, 1 for
        # sets within [-1, 1]): the backends' absolute tolerances then act on data of size
        # about 1 whatever the set's size (see the class doc, "Units").
        self._unit = unit = action_set.scale
        C, d = action_set.rows
        self._C, self._d = C, d / unit
        self._box: tuple[FloatArray, FloatArray] | None = None
        if action_set.is_box:
            m = self.moves
            lo, hi = action_set.lower / unit, action_set.upper / unit
            self._box = (np.tile(lo, m), np.tile(hi, m))
        self._accept = 10.0 * tol  # in those units: 10 tol times the set's scale
        self._data: dict[str, _BackendData] = {}
        # Level 1's largest linear term (module `LEVEL1_CAP`); inf for sets unbounded somewhere.
        box = action_set.bounding_box()
        reach = math.sqrt(self.moves) * max(1.0, (norm(box.center) + box.radius) / unit)
        self._q1_cap = LEVEL1_CAP * reach if box.bounded else math.inf

    def _matrices(self, backend: str) -> _BackendData:
        got = self._data.get(backend)
        if got is not None:
            return got
        m = self.moves
        sparse = backend not in qpsolvers().dense_solvers
        conv: Any = spa.csc_matrix if sparse else np.array
        D, unit = self.action_set, self._unit
        lb = ub = None
        if backend == "daqp":  # the box as simple bounds, only the general rows as G
            G0, h0 = D.general_rows
            if np.isfinite(D.lower).any() or np.isfinite(D.upper).any():
                lb, ub = np.tile(D.lower / unit, m), np.tile(D.upper / unit, m)
        else:
            G0, h0 = D.rows
        h0 = h0 / unit
        G = np.kron(np.eye(m), G0) if G0.shape[0] else None
        H1, w = self._H1, self._w
        if backend not in PSD_BACKENDS:  # quadprog & co.: positive definite Hessians only
            H1 = H1 + 2.0 * FUTURE_WEIGHT * np.eye(H1.shape[0])
            w = np.maximum(w, FUTURE_WEIGHT)
        out = _BackendData(
            H1=conv(H1),
            H2=conv(np.diag(2.0 * w)),
            G=None if G is None else conv(G),
            h=np.tile(h0, m) if G0.shape[0] else None,
            lb=lb,
            ub=ub,
            E=conv(self.V) if self.V.shape[0] else None,
            daqp={} if backend == "daqp" else None,
        )
        self._data[backend] = out
        return out

    def _outside(self, u: FloatArray) -> float:
        """Largest violation of D over the moves `u` in the QPs' units (a distance / unit)."""
        if self._box is not None:  # a box: compare with the tiled bounds directly
            lo, hi = self._box
            return max(0.0, float(np.maximum(u - hi, lo - u).max()))
        if not self._d.size:
            return 0.0
        U = u.reshape(self.moves, self.nu)
        return max(0.0, float(np.max(U @ self._C.T - self._d)))

    def _level(
        self, level: int, backends: Sequence[str], H: str, q: FloatArray, E: bool,
        rhs: FloatArray | None, attempts: list[tuple[int, str, str]],
        start: FloatArray | None = None,
    ) -> tuple[FloatArray | None, str]:  # fmt: skip
        """One QP over the moves with the backends in turn; the first point accepted in D.

        `q` and `rhs` must be new arrays (daqp writes into nothing, but needs them writable).
        """
        accept = self._accept
        for backend in backends:
            data = self._matrices(backend)
            if data.daqp is not None:  # daqp directly: its matrices are built once
                qp = data.daqp.get((H, E))
                if qp is None:
                    opts = {**DAQP_PSD, **self.options[backend]}
                    qp = data.daqp[(H, E)] = DaqpQP(
                        getattr(data, H), data.G, data.h, data.E if E else None, data.lb,
                        data.ub, opts,
                    )  # fmt: skip
                got = qp.solve(q, rhs, start)
            else:
                got = solve_qp(
                    backend, getattr(data, H), q, data.G, data.h, data.E if E else None, rhs,
                    data.lb, data.ub, self.options[backend], start,
                )  # fmt: skip
            why = got.why
            if got.x is not None:
                v = self._outside(got.x)
                if v <= accept:
                    attempts.append((level, backend, why))
                    return got.x, backend
                why = f"moves outside D by {v:.3g} > {accept:.3g}"
            attempts.append((level, backend, why))
        return None, ""

    def unavoidable(self, b: FloatArray) -> float:
        """`||r||` that no moves can remove, even unbounded (rows that contradict each other)."""
        if self.V.shape[0] == 0:
            return float(np.linalg.norm(b))
        # b minus its part in the range of A: A pinv(A) b = A V^T (Ur^T b).
        return float(np.linalg.norm(b - self.A @ (self.V.T @ (self.Ur.T @ b))))

    def solve(
        self,
        b: FloatArray,
        target: FloatArray,
        threshold: float,
        start: FloatArray | None = None,
    ) -> TwoLevelSolution:
        """Level 1 then level 2 for the residual offset `b`, with a shortcut.

        First one QP: level 2 with the residual's reachable part held at zero (the plan that
        meets every constraint, when one exists in D), on the primary backend only; kept
        when its residual is within `threshold` of the unavoidable one. Otherwise level 1
        and then level 2 run on the whole backend chain.

        Args:
            b: the residual's offset, shape (rows,).
            target: level 2's target, shape (nu,) (every move's) or (m * nu,).
            threshold: the violation accepted as "met" (the caller's scale).
            start: optional warm start of the moves, shape (m * nu,); changes the work only.

        Raises:
            SolverError: level 1 failed on every backend (no move in D could be found).
        """
        unit = self._unit  # the QPs' moves are u / unit (see "Units" in the class doc)
        q2 = (self._w2 * target.reshape(-1, self.nu)).ravel()
        attempts: list[tuple[int, str, str]] = []
        has_rows = self.V.shape[0] > 0
        A = self.A
        if unit != 1.0:
            q2 /= unit
            start = None if start is None else start / unit
        exact = -(self.Ur.T @ b) / unit if has_rows else None
        u, second = self._level(2, self.chain[:1], "H2", q2, has_rows, exact, attempts, start)
        if u is not None:
            u = u * unit
            r = A @ u + b
            violation = norm(r)
            if violation <= threshold or violation <= threshold + self.unavoidable(b):
                return self._solution(u, violation, second, True, attempts)
            attempts.append((2, second, f"exact plan off by {violation:.3g}: least squares"))
        # Level 1: the least violation within D; level 2 with that residual held.
        q1 = self.AT1 @ b
        if unit != 1.0:
            q1 /= unit
        size = norm(q1)
        if size > self._q1_cap:  # far out of reach: the same plan in solvable units
            q1 *= self._q1_cap / size
        u1, first = self._level(1, self.chain, "H1", q1, False, None, attempts, start)
        if u1 is None:
            detail = "; ".join(f"{s}: {w}" for _, s, w in attempts)
            raise SolverError(f"level 1 failed on every backend ({detail})")
        held = self.V @ u1 if has_rows else None
        u2, second = self._level(2, self.chain, "H2", q2.copy(), has_rows, held, attempts, u1)
        u = (u2 if u2 is not None else u1) * unit
        violation = norm(A @ u + b)
        return self._solution(u, violation, second or first, u2 is not None, attempts)

    def _solution(
        self, u: FloatArray, violation: float, solver: str, found2: bool,
        attempts: list[tuple[int, str, str]],
    ) -> TwoLevelSolution:  # fmt: skip
        used = {backend for _, backend, why in attempts if why == "ok"}
        fell_back = not found2 or bool(used - {self.chain[0]})
        return TwoLevelSolution(u, violation, solver, fell_back, found2, tuple(attempts))


class Lookahead:
    """The two lookahead QPs of one stage, built once; `solve(x, a)` runs them.

    Args:
        dynamics: one `LinearDynamics`, or one per stage of `constraints`.
        constraints: the constraints; stage `start` acts on (x_0, a_0) at the current time,
            the terminal one on the state after the last stage.
        action_set: the set D every move must lie in.
        start: the stage of `constraints` that is the current one (0 for constraints that
            start now, e.g. linearised along the current prediction).
        spread: weight of the future moves' distance to the policy's action in level 2
            (0: change the current action as little as possible).
        solver: primary qpsolvers backend.
        fallback: backends tried after it (None: the installed ones of `DEFAULT_FALLBACK`).
        solver_options: per-backend settings merged over `DEFAULT_OPTIONS`.
        tol: feasibility tolerance [action units]: a backend's moves are accepted when no row
            of D is violated by more than `10 tol` times the set's scale.

    Attributes:
        moves: m, the number of moves that still affect a constraint (0: none does, and
            `solve` must not be called).

    Raises:
        DimensionError: mismatched sizes.
        ConfigError: a bad `spread` or `tol`.
        SolverError: an unknown backend name.
    """

    def __init__(
        self,
        dynamics: LinearDynamics | Sequence[LinearDynamics],
        constraints: LinearConstraints,
        action_set: ActionSet,
        *,
        start: int = 0,
        spread: float = 0.0,
        solver: str = "daqp",
        fallback: Sequence[str] | None = None,
        solver_options: Mapping[str, Mapping[str, Any]] | None = None,
        tol: float = 1e-9,
    ) -> None:
        if not isinstance(constraints, LinearConstraints):
            raise DimensionError(
                f"constraints: expected LinearConstraints, got {type(constraints).__name__}"
            )
        if not isinstance(action_set, ActionSet):
            raise DimensionError(
                f"action_set: expected a Box, Polytope or intersection, "
                f"got {type(action_set).__name__}"
            )
        steps = constraints.check_dynamics(dynamics)
        nx, nu = constraints.nx, constraints.nu
        if action_set.nu != nu:
            raise DimensionError(
                f"action_set: expected a set in R^{nu} like the constraints, got R^{action_set.nu}"
            )
        self.spread = check_weight("spread", spread)
        self.tol = check_positive("tol", tol)
        self.chain = backend_chain(solver, fallback)
        self.options = backend_options(self.chain, solver_options)
        self.action_set = action_set
        self.nx, self.nu = nx, nu
        T = constraints.horizon
        if (
            isinstance(start, bool)
            or not isinstance(start, (int, np.integer))
            or not (0 <= int(start) <= T)
        ):
            raise DimensionError(f"start: expected a stage in 0..{T}, got {start!r}")
        k0 = self.start = int(start)
        N = T - k0  # stages left; j below counts from `start`
        counts = [constraints.count(k0 + j) for j in range(N + 1)]
        last = max((j for j in range(N + 1) if counts[j]), default=-1)
        if last < 0:
            m = 0
        elif last < N and np.any(constraints.Ga[k0 + last] != 0.0):
            m = last + 1
        else:
            m = last
        self.moves = m
        self._rows = constraints
        if m == 0:
            return
        nv = m * nu
        # Condensed prediction: x_j = Phi x + Gam u + phi, rows of r(u) = A u + B x + e.
        Phi, Gam, phi = np.eye(nx), np.zeros((nx, nv)), np.zeros(nx)
        A_rows, B_rows, e_rows = [], [], []
        for j in range(last + 1):
            if j < N:
                Gs, Ga = constraints.Gs[k0 + j], constraints.Ga[k0 + j]
            else:
                Gs, Ga = constraints.GsT, np.zeros((counts[N], nu))
            if Gs.shape[0]:
                Aj = Gs @ Gam
                if j < m:
                    Aj[:, j * nu : (j + 1) * nu] += Ga
                A_rows.append(Aj)
                B_rows.append(Gs @ Phi)
                e_rows.append(Gs @ phi)
            if j < last:
                d = steps[k0 + j]
                Gam = d.Fs @ Gam
                if j < m:
                    Gam[:, j * nu : (j + 1) * nu] += d.Fa
                Phi, phi = d.Fs @ Phi, d.Fs @ phi + d.f1
        A = np.vstack(A_rows)
        B = np.vstack(B_rows)
        self._last = last
        self._e_dynamics = readonly(np.concatenate(e_rows))  # the part of e due to f1
        self.A, self.B = readonly(A), readonly(B)
        weights = np.full(nv, self.spread)
        weights[:nu] = 1.0
        self._qp = TwoLevelQP(
            A, action_set, readonly(weights), chain=self.chain, options=self.options, tol=self.tol
        )
        self._set_offsets(constraints)

    def _set_offsets(self, constraints: LinearConstraints) -> None:
        """The vectors that depend on `g1`, `g1T`: `e` and what is derived from it."""
        T, k0 = constraints.horizon, self.start
        parts = [
            constraints.g1[k] if k < T else constraints.g1T
            for k in range(k0, k0 + self._last + 1)
            if (constraints.Gs[k] if k < T else constraints.GsT).shape[0]
        ]
        e = self._e_dynamics + np.concatenate(parts)
        self.e = readonly(e)
        self._size = 1.0 + math.hypot(norm(self.B.ravel()), norm(e))  # no overflow (`norm`)

    def retarget(self, constraints: LinearConstraints, *, checked: bool = False) -> Lookahead:
        """The same lookahead for constraints that differ only in `g1`, `g1T`.

        Shares every matrix (and the backends' QP data) with this one; only the vectors
        derived from the offsets are recomputed. Used when a task moves its target.
        `checked=True` skips the comparison of the rows (the caller compared them).

        Raises:
            DimensionError: `constraints` differ in more than `g1`, `g1T`.
        """
        if not isinstance(constraints, LinearConstraints):
            raise DimensionError(
                f"constraints: expected LinearConstraints, got {type(constraints).__name__}"
            )
        if not checked and not same_rows(self._rows, constraints):
            raise DimensionError(
                "constraints: expected the same Gs, Ga, GsT as this lookahead (only g1, g1T "
                "may differ)"
            )
        other = copy.copy(self)
        if self.moves:
            other._set_offsets(constraints)
        return other

    # -- the two QPs --------------------------------------------------------------------------

    def residual(self, x: FloatArray, u: FloatArray) -> FloatArray:
        """The stacked residual `r(u) = A u + B x + e` of moves `u` (shape (m * nu,)) from `x`."""
        return self.A @ u + self.B @ x + self.e

    def threshold(self, x: FloatArray) -> float:
        """The violation above which the remaining constraints count as missed from `x`.

        `tol * (1 + ||[B e]||_F) * max(1, s, ||x||_inf)`: relative to the rows' own size, `s`
        the action set's scale (`ActionSet.scale`; the moves, and the round-off of their
        residual, are as large as the set).
        """
        scale = max(self.action_set.scale, float(np.abs(x).max(initial=0.0)))
        return self.tol * self._size * scale

    def solve(self, x: Any, a: Any, *, start: Any = None) -> LookaheadSolution:
        """Run the lookahead from state `x` with the policy's action `a`.

        First, one QP: level 2 with the residual's reachable part held at zero (the plan that
        meets every constraint, when one exists in D, as in the unbounded case), on the
        primary backend only. If it has no solution in D, level 1 and then level 2 run on the
        whole backend chain. Coordinates of `a` far outside D are first brought near it
        (`ActionSet.bring_near`).

        Args:
            x: the current state, shape (nx,).
            a: the policy's action, shape (nu,).
            start: optional warm start of the moves, shape (m, nu) (e.g. the previous step's
                plan without its first move); it changes the work, not the answer.

        Raises:
            DimensionError: bad shapes or values, or no move to plan.
            SolverError: level 1 failed on every backend (no move in D could be found).
        """
        if self.moves == 0:
            raise DimensionError("solve: no remaining move affects a constraint (moves = 0)")
        x = check_array("x", x, (self.nx,))
        a = self.action_set.bring_near(check_array("a", a, (self.nu,)))
        if start is not None:
            start = check_array("start", start, (self.moves, self.nu)).ravel()
        return self.solve_unchecked(x, a, start)

    def solve_unchecked(
        self, x: FloatArray, a: FloatArray, start: FloatArray | None = None
    ) -> LookaheadSolution:
        """`solve` without the input checks, for hot paths.

        `x` and `a` must be finite float64 arrays of shapes (nx,) and (nu,), `a` already
        brought near the set; `start` None or a flat float64 array of m * nu moves.
        """
        threshold = self.threshold(x)
        try:
            sol = self._qp.solve(self.B @ x + self.e, a, threshold, start)
        except SolverError as exc:
            raise SolverError(f"lookahead: {exc}") from exc
        actions = sol.moves.reshape(self.moves, self.nu)
        return LookaheadSolution(
            action=actions[0].copy(),
            actions=actions,
            violation_to_go=sol.violation,
            missed=sol.violation > threshold,
            solver=sol.solver,
            fell_back=sol.fell_back,
            level2_found=sol.level2_found,
            attempts=sol.attempts,
        )


def same_rows(a: LinearConstraints, b: LinearConstraints) -> bool:
    """Whether `a` and `b` have the same Gs, Ga and GsT (identical objects or equal values)."""
    if (a.horizon, a.nx, a.nu) != (b.horizon, b.nx, b.nu):
        return False
    pairs = [*zip(a.Gs, b.Gs, strict=True), *zip(a.Ga, b.Ga, strict=True), (a.GsT, b.GsT)]
    return all(p is q or (p.shape == q.shape and np.array_equal(p, q)) for p, q in pairs)


def check_weight(name: str, value: Any) -> float:
    """`value` as a finite float >= 0, else a `ConfigError` naming `name`."""
    return check_number(name, value, low=0.0, error=ConfigError, expected="a finite number >= 0")


def check_positive(name: str, value: Any) -> float:
    """`value` as a finite float > 0, else a `ConfigError` naming `name`."""
    return check_number(
        name, value, low=0.0, low_open=True, error=ConfigError, expected="a finite number > 0"
    )


__all__ = [
    "DAQP_PSD",
    "FUTURE_WEIGHT",
    "Lookahead",
    "LookaheadSolution",
    "TwoLevelQP",
    "TwoLevelSolution",
]
