"""ADR: the constraint-to-go recursion and the exact action correction (paper Sec. 4, Alg. 1).

Backward pass (`ADRPlan.__init__`). With `H_T = GsT`, `h_T = g1T` and, for
`t = T-1, ..., 0`, the stacked stage data

    Na = [Ga; H_{t+1} Fa],  Ns = [Gs; H_{t+1} Fs],  n1 = [g1; H_{t+1} f1 + h_{t+1}],

the SVD `Na = U diag(sigma) V^T` splits the action space into the constrained
directions `P` (first `r` columns of `V`) and the free ones `Z` (the rest). The
residual that no action can remove is the constraint-to-go

    H_t x + h_t = (I - Na P (Na P)^+) (Ns x + n1),

so `||H_0 x_0 + h_0||` is the smallest violation reachable from `x_0`.

Rank rule. `r` counts the singular values with `sigma_i > rtol * s_a` where
`s_a = max(sigma_1, ||Ga||_F, max(||H_{t+1}||_F, s_x(t+1)) ||Fa||_F)`: the size the
entries of `Na` would have without cancellation (`s_x(t+1)`, defined below, is
the size of the rows `H_{t+1}` was computed from, so it bounds their round-off).
These terms are the absolute floor: an `Na` that is zero in exact arithmetic
but made of round-off (say `H_{t+1} Fa = 1e-17` because the action cannot
reach the constrained state in one step) gets rank 0 instead of a huge,
meaningless `y`, and an all-zero `Na` has rank 0. The default `rtol = 1e-12`
sits well above accumulated round-off (about 1e-15 relative; the round-off that a
stage's own conditioning adds is tracked apart, `eps * cond(Na P)`, for the next
stage) and below the coupling of any reasonably scaled constraint. (It was 1e-10
before 0.2: a direction of `Na` at 6e-11 of the largest, real and not round-off,
then counted as free and let a policy action of size 1e3 leave a residual above
1e-9 of the later rows' size; the 10,000 cases of the fuzz suite pass with either.)

Equilibration. A rule relative to the largest row would treat a row 1e-12 times
smaller as zero, so the stage and terminal rows are first equilibrated
(`LinearConstraints.equilibrate`): a row smaller than `ROW_SCALE_RATIO = 1e-3`
times the largest row of the problem is scaled up to that size; rows within that
ratio, all-zero rows and round-off rows (below `ROUND_OFF_RATIO`, about 1.4e-14,
of the largest) are left as given. Scaling a row does not change the set it
defines, so a feasible problem with rows of sizes 1e-6 ... 1e6 is planned
exactly; `Na, Ns, n1, H, h` below are those of the equilibrated rows (the rows
as given when no row was rescaled), and for constraints that cannot all be met
the least squares weighs each rescaled row by its weight. The equilibration
runs in the backward pass only; `correct` applies the same affine maps.

Compression. `B = U_perp^T [Ns n1]` (the part of the stacked rows the action
cannot remove) is replaced by at most `nx + 1` rows with the same
`||B [x; 1]||` for every `x`: with the SVD of its state part
`B_x = Q diag(s) W^T`, the rows `[diag(s) W^T, Q^T b_1]` for
`s > rtol * s_x`, `s_x = max(||Gs||_F, ||H_{t+1}||_F ||Fs||_F)` (the size of the
state coefficients before projection), plus one constant row `[0 ... 0, c0]`
holding the rest of `b_1`. `c0 > 0` only when the rows contradict each other for
every state (say `a = 0` and `a = 1` at once), and it is kept only when
`c0 > rtol * s_c`, `s_c = max(||[Gs g1]||_F, ||[H_{t+1} h_{t+1}]||_F ||[[Fs f1]; [0 1]]||_F)`.
Dropping round-off-sized singular values means a redundant or already-enforced
row is never mistaken for a new constraint; the exact zeros of the constant row
mean the round-off of a contradiction cannot grow, stage after stage, into a
spurious action coupling. Each stage stores only matrices of at most
`c_t + nx + 1` rows, so memory is linear in T and independent of how many
constraints lie ahead.

Forward correction (`ADRPlan.correct`). `a_hat = P y + Z Z^T a` with
`y = -(Na P)^+ (Ns x + n1)`, precomputed per stage as one affine map
`a_hat = M a + K x + k` (`M = Z Z^T`, `K = -P (Na P)^+ Ns`, `k = -P (Na P)^+ n1`).
`a_hat` is the Euclidean projection of `a` onto the minimisers of
`||Na a + Ns x + n1||`. When the constraints can be met from `x` (feasible) this
set is `{a : Na a + Ns x + n1 = 0}`; when they cannot (start off the feasible
set, contradictory rows), it is the paper's least-squares action and the
violation left at the stage is `expected_residual(t, x) = ||H_t x + h_t||`.
Since `||H_t x + h_t||^2` is exactly the smallest sum of squared residuals of
stages t..T reachable from `x` (a dynamic-programming value; compression keeps
it), a corrected rollout from `x0` attains the least-squares optimum
`infeasibility(x0)` over whole action sequences, whatever the policy proposes.
The hot path never raises for infeasibility. A stage with `r = 0` (no
constraint now, or none the action can influence) returns the action unchanged,
bit for bit, as a new float64 array.

Sudden constraints (paper Sec. 5.1, second type). Constraints that arrive at
absolute time `t0` for the stages `t0, ..., t0 + T - 1` (terminal at `t0 + T`)
are planned with `ADRPlan(dynamics, constraints, t0=t0)` from that moment on;
`correct(t, ...)` takes absolute times and passes actions through unchanged for
`t < t0` and `t >= t0 + T`, so the stages before `t0` are untouched.
`plan.feasible(x_t0)` tells whether the current state can still meet them.
Stage k of time-varying dynamics (a list) is `dynamics[k]`, i.e. absolute time
`t0 + k`. For example, a "keep v_y = 0 for 5 steps" signal received at t = 12:

    plan = ADRPlan(model_lin, constraints_for_next_5_steps, t0=12)
    if not plan.feasible(x):          # least-squares actions from here on
        ...
    a = plan.correct(t, x, policy(x))  # t = 12, 13, ...; unchanged before 12
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from adrctl._validation import (
    FloatArray,
    check_array,
    check_number,
    check_time,
    finite,
    norm,
    restore_frozen,
)
from adrctl.errors import ConfigError, DimensionError
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.solvers.trajectory import Trajectory

_F64 = np.dtype(np.float64)
#: Default relative tolerance of the rank decision and the row compression (module doc).
DEFAULT_RTOL = 1e-12
_TINY = float(np.finfo(np.float64).tiny)
_EPS = float(np.finfo(np.float64).eps)
_TIME_MIN, _TIME_MAX = -sys.maxsize, sys.maxsize


def _frozen(arr: FloatArray) -> FloatArray:
    arr.setflags(write=False)
    return arr


def _fro(arr: FloatArray) -> float:
    """Frobenius norm without overflow (`norm` scales): rows of 1e154 and more too."""
    return norm(arr.ravel())


def _rescaled(W: FloatArray, A: FloatArray, X: FloatArray) -> FloatArray:
    """Rows `W [a; x; 1]` of finite rows whose products overflowed, each row scaled first.

    `s (W [a/s; x/s; 1/s])` with `s` the row's largest entry (at least 1): only a result beyond
    the float64 maximum is then inf. The rare path of `correct` and `correct_batch`.
    """
    scale = np.maximum(1.0, np.maximum(np.abs(A).max(axis=1), np.abs(X).max(axis=1)))
    stacked = np.hstack((A, X, np.ones((len(A), 1)))) / scale[:, None]
    with np.errstate(over="ignore"):
        out: FloatArray = (stacked @ W.T) * scale[:, None]
    return out


def _compress(
    Hh: FloatArray, scale_x: float, scale_c: float, rtol: float, keep: list[Any] | None = None
) -> FloatArray:
    """Compress `Hh = [H h]` to at most nx state rows and one constant row, keeping `||H x + h||`.

    With `H = U diag(s) V^T`, the rows `diag(s) V^T x + U^T h` for `s > rtol * scale_x` keep
    the state-dependent part; the rest of `U^T h` folds into one row `[0 ... 0, c0]`, the
    violation no state can remove (nonzero only for infeasible stacks). Its zero coefficients
    are exact, so round-off there can never grow into a spurious action coupling upstream.
    Returns the compressed `[H h]`; appends `(U, q, c0 kept)` to `keep` (None for no rows),
    what `ADRPlan.retarget` needs to compress new offsets alike.
    """
    nx = Hh.shape[1] - 1
    if Hh.shape[0] == 0:
        if keep is not None:
            keep.append(None)
        return np.zeros((0, nx + 1))
    U, s, Vt = np.linalg.svd(Hh[:, :nx], full_matrices=True)
    q = int(np.count_nonzero(s > max(rtol * max(scale_x, float(s[0]) if s.size else 0.0), _TINY)))
    proj = U.T @ Hh[:, nx]
    c0 = _fro(proj[q:])
    keep_c0 = c0 > max(rtol * scale_c, _TINY)
    out = np.zeros((q + 1, nx + 1)) if keep_c0 else np.empty((q, nx + 1))
    out[:q, :nx] = s[:q, None] * Vt[:q]
    out[:q, nx] = proj[:q]
    if keep_c0:
        out[q, nx] = c0
    if keep is not None:
        keep.append((_frozen(U), q, bool(keep_c0), rtol))
    return out


@dataclass(frozen=True)
class AffineMap:
    """The correction of one stage as an affine map `a_hat = M a + K x + k`.

    `M` is (nu, nu), `K` is (nu, nx), `k` is (nu,); read-only views into the plan.
    """

    M: FloatArray
    K: FloatArray
    k: FloatArray


class ADRPlan:
    """Action Decomposition Regular: the backward recursion and the per-step action correction.

    Args:
        dynamics: one `LinearDynamics` (time-invariant) or a list of T (stage k uses entry k).
        constraints: the stage and terminal constraints over the horizon T.
        rtol: relative tolerance of the rank decision and the row compression (see module doc).
        t0: absolute time at which stage 0 of `constraints` applies; `correct` takes absolute times.

    Attributes (lists indexed by the relative stage k = t - t0):
        constraints: the constraints as given (`rollout` measures their violation).
        Na, Ns, n1: stacked stage data of the equilibrated rows (see module doc), k = 0..T-1.
        P, Z: constrained and free right singular vectors of `Na[k]`, (nu, r) and (nu, nu - r).
        S, U: the r kept singular values and left singular vectors, `Na P = U diag(S)`.
        rank: r per stage.
        H, h: compressed constraint-to-go, k = 0..T (k = T is the terminal one), <= nx + 1 rows.

    Raises:
        DimensionError: dynamics and constraints of different sizes, or a bad `rtol` or `t0`.
    """

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Unpickling: its arrays read-only again, as in the original."""
        restore_frozen(self, state)

    def __init__(
        self,
        dynamics: LinearDynamics | Sequence[LinearDynamics],
        constraints: LinearConstraints,
        *,
        rtol: float = DEFAULT_RTOL,
        t0: int = 0,
    ) -> None:
        if not isinstance(constraints, LinearConstraints):
            raise DimensionError(
                f"constraints: expected LinearConstraints, got {type(constraints).__name__}"
            )
        steps = constraints.check_dynamics(dynamics)
        self.rtol = check_number(
            "rtol", rtol, low=0.0, high=1.0, low_open=True, high_open=True,
            expected="a float in (0, 1)",
        )  # fmt: skip
        self.t0 = check_time("t0", t0, _TIME_MIN, _TIME_MAX)
        if self.t0 < 0:
            raise DimensionError(f"t0: expected an absolute time step >= 0, got {self.t0}")
        self.constraints = constraints
        self.dynamics: list[LinearDynamics] = steps
        self.nx, self.nu = constraints.nx, constraints.nu
        self.horizon = T = constraints.horizon
        nx, nu = self.nx, self.nu

        self.Na: list[FloatArray] = [np.empty((0, nu))] * T
        self.Ns: list[FloatArray] = [np.empty((0, nx))] * T
        self.n1: list[FloatArray] = [np.empty(0)] * T
        self.P: list[FloatArray] = [np.empty((nu, 0))] * T
        self.Z: list[FloatArray] = [np.empty((nu, nu))] * T
        self.S: list[FloatArray] = [np.empty(0)] * T
        self.U: list[FloatArray] = [np.empty((0, 0))] * T
        self.rank: list[int] = [0] * T
        self.H: list[FloatArray] = [np.empty((0, nx))] * (T + 1)
        self.h: list[FloatArray] = [np.empty(0)] * (T + 1)
        # Hot path data: W[k] = [M K k] (None for a pass-through stage), and the batch transposes.
        self._W: list[FloatArray | None] = [None] * T
        self._MT: list[FloatArray | None] = [None] * T
        self._KT: list[FloatArray | None] = [None] * T

        eye = _frozen(np.eye(nu))
        no_p = _frozen(np.zeros((nu, 0)))
        no_s = _frozen(np.zeros(0))
        # Rank decisions and compression run on equilibrated rows (see module doc); `rollout`
        # and `self.constraints` keep the rows as given.
        equilibrated = constraints.equilibrate()
        lc = equilibrated.constraints
        self._weights: list[FloatArray] | None = (
            None if equilibrated.identity else equilibrated.weights
        )
        # For `retarget` (the offsets only): per stage k the left singular vectors U_perp of
        # the rows the action cannot remove (None at rank 0: all rows), the compression's
        # (U, q, c0 kept) (None for no rows), the norms of the stage's matrices; index T is
        # the terminal stage's compression.
        self._perp: list[FloatArray | None] = [None] * T
        squeeze: list[Any] = []
        self._norms: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0)] * T
        # Rows are kept augmented: [H h] acts on [x; 1], a stage block [Ga Gs g1] on [a; x; 1].
        Hh = np.hstack([lc.GsT, lc.g1T[:, None]])
        scale_x = _fro(lc.GsT)  # size of the state coefficients before projection
        self._norm_GsT = scale_x
        Hh = _compress(Hh, scale_x, _fro(Hh), self.rtol, squeeze)
        rel_next = self.rtol  # relative round-off level of H_{t+1} against scale_x
        self.H[T], self.h[T] = _frozen(Hh[:, :nx]), _frozen(Hh[:, nx])
        dyn: dict[int, tuple[FloatArray, float, float, float]] = {}
        for k in range(T - 1, -1, -1):
            d = steps[k]
            if id(d) not in dyn:
                Phi = np.zeros((nx + 1, nu + nx + 1))  # [x+; 1] = Phi [a; x; 1]
                Phi[:nx, :nu], Phi[:nx, nu:-1], Phi[:nx, -1], Phi[nx, -1] = d.Fa, d.Fs, d.f1, 1.0
                norm_Fs = _fro(d.Fs)
                dyn[id(d)] = (
                    Phi,
                    norm_Fs,
                    math.hypot(norm_Fs, _fro(d.f1), 1.0),
                    _fro(d.Fa),
                )
            Phi, norm_Fs, norm_phi, norm_Fa = dyn[id(d)]
            Gs, Ga, g1 = lc.Gs[k], lc.Ga[k], lc.g1[k]
            c = Gs.shape[0]
            stacked = np.empty((c + Hh.shape[0], nu + nx + 1))
            stacked[:c, :nu], stacked[:c, nu:-1], stacked[:c, -1] = Ga, Gs, g1
            np.dot(Hh, Phi, out=stacked[c:])
            Na, B = stacked[:, :nu], stacked[:, nu:]  # B = [Ns n1]
            norm_H, norm_Hh = _fro(Hh[:, :nx]), _fro(Hh)
            norm_Gs, norm_g1 = _fro(Gs), _fro(g1)
            scale_Ga = _fro(Ga)
            scale_HFa = max(norm_H, scale_x) * norm_Fa
            scale_x = max(norm_Gs, norm_H * norm_Fs)
            scale_c = max(math.hypot(norm_Gs, norm_g1), norm_Hh * norm_phi)
            self._norms[k] = (norm_Gs, norm_H, norm_phi)
            r = 0
            if stacked.shape[0]:
                Ufull, sig, Vt = np.linalg.svd(Na, full_matrices=True)
                sig1 = float(sig[0]) if sig.size else 0.0
                tau = max(self.rtol * max(scale_Ga, sig1), rel_next * scale_HFa, _TINY)
                r = int(np.count_nonzero(sig > tau))
            if r == 0:
                self.P[k], self.Z[k], self.S[k] = no_p, eye, no_s
                self.U[k] = _frozen(np.zeros((stacked.shape[0], 0)))
                B_perp = B
                rel_next = self.rtol
            else:
                Ur, Sr = Ufull[:, :r], sig[:r]
                P = np.ascontiguousarray(Vt[:r].T)
                Z = np.ascontiguousarray(Vt[r:].T)
                W = np.empty((nu, nu + nx + 1))  # [M K k]
                W[:, :nu] = Z @ Z.T
                W[:, nu:] = -(P @ ((Ur.T @ B) / Sr[:, None]))  # -P (Na P)^+ [Ns n1]
                self._W[k] = _frozen(W)
                self._MT[k] = _frozen(np.ascontiguousarray(W[:, :nu].T))
                self._KT[k] = _frozen(np.ascontiguousarray(W[:, nu:-1].T))
                self.P[k], self.Z[k] = _frozen(P), _frozen(Z)
                self.S[k], self.U[k] = _frozen(Sr.copy()), _frozen(np.ascontiguousarray(Ur))
                perp = Ufull[:, r:]
                self._perp[k] = _frozen(perp)
                B_perp = perp.T @ B
                # U_perp carries round-off of about eps * cond(Na P): rows below it are noise.
                rel_next = max(self.rtol, _EPS * float(sig[0] / sig[r - 1]))
            self.rank[k] = r
            _frozen(stacked)
            self.Na[k], self.Ns[k], self.n1[k] = stacked[:, :nu], stacked[:, nu:-1], stacked[:, -1]
            Hh = _frozen(_compress(B_perp, scale_x, scale_c, rel_next, squeeze))
            self.H[k], self.h[k] = Hh[:, :nx], Hh[:, nx]
        self._squeeze: list[Any] = squeeze[::-1]  # index k: stage k, T: terminal

        self._xshape: tuple[int, ...] = (nx,)
        self._ashape: tuple[int, ...] = (nu,)
        self._one = _frozen(np.ones(1))
        self._matrices = _MatrixToken()

    def retarget(self, constraints: LinearConstraints) -> ADRPlan:
        """This plan for constraints that differ from its own only in the offsets `g1`, `g1T`.

        Recomputes only the offset part of the backward pass (`h`, `n1` and the affine offset
        `k` of each stage, a few mat-vecs per stage); the matrices (`Na`, `Ns`, `P`, `Z`, `S`,
        `U`, `H`, `M`, `K`), the rank decisions and the equilibration weights (they depend on
        the rows only) are this plan's, shared. The result equals
        `ADRPlan(self.dynamics, constraints, rtol=self.rtol, t0=self.t0)` up to round-off
        (mat-vecs instead of a matrix product). A fresh plan is built instead when the rows
        `Gs`, `Ga`, `GsT` differ in value, or when the new offsets change whether a stage keeps
        its constant row of contradicting constraints (see the module doc).

        Raises:
            DimensionError: `constraints` are not `LinearConstraints` of this plan's sizes.
        """
        if not isinstance(constraints, LinearConstraints):
            raise DimensionError(
                f"constraints: expected LinearConstraints, got {type(constraints).__name__}"
            )
        T, nx = self.horizon, self.nx
        sizes = (constraints.horizon, constraints.nx, constraints.nu)
        if sizes != (T, nx, self.nu):
            raise DimensionError(
                f"constraints: expected horizon, nx, nu = {(T, nx, self.nu)} like the plan, "
                f"got {sizes}"
            )
        if not _same_matrices(self.constraints, constraints):
            return ADRPlan(self.dynamics, constraints, rtol=self.rtol, t0=self.t0)
        w = self._weights
        g1 = constraints.g1 if w is None else [w[k] * constraints.g1[k] for k in range(T)]
        g1T = constraints.g1T if w is None else w[T] * constraints.g1T
        h: list[FloatArray] = [np.empty(0)] * (T + 1)
        n1: list[FloatArray] = [np.empty(0)] * T
        W = list(self._W)
        hk = _squeeze_offset(self._squeeze[T], g1T, math.hypot(self._norm_GsT, _fro(g1T)))
        if hk is None:
            return ADRPlan(self.dynamics, constraints, rtol=self.rtol, t0=self.t0)
        h[T] = hk
        empty = _frozen(np.zeros(0))
        for k in range(T - 1, -1, -1):
            H_next, h_next = self.H[k + 1], h[k + 1]
            c = g1[k].shape[0]
            if c == 0 and H_next.shape[0] == 0:  # no rows at all: nothing to retarget
                n1[k] = h[k] = empty
                continue
            d = self.dynamics[k]
            n1k = np.empty(c + H_next.shape[0])
            n1k[:c] = g1[k]
            n1k[c:] = H_next.dot(d.f1)
            n1k[c:] += h_next
            n1[k] = _frozen(n1k)
            norm_Gs, norm_H, norm_phi = self._norms[k]
            norm_Hh = math.hypot(norm_H, _fro(h_next))
            scale_c = max(math.hypot(norm_Gs, _fro(g1[k])), norm_Hh * norm_phi)
            Wk, perp = self._W[k], self._perp[k]
            if Wk is not None and perp is not None:
                Wk = Wk.copy()
                Wk[:, -1] = -(self.P[k] @ (self.U[k].T.dot(n1k) / self.S[k]))
                W[k] = _frozen(Wk)
                n1k = perp.T.dot(n1k)
            hk = _squeeze_offset(self._squeeze[k], n1k, scale_c)
            if hk is None:
                return ADRPlan(self.dynamics, constraints, rtol=self.rtol, t0=self.t0)
            h[k] = hk
        plan = object.__new__(ADRPlan)
        plan.__dict__.update(self.__dict__)
        plan.constraints, plan.n1, plan.h, plan._W = constraints, n1, h, W
        return plan

    @property
    def matrices(self) -> object:
        """A token shared by this plan and the plans `retarget` made from it (or its source).

        Plans with the same token have the same matrices and ranks at every stage (they differ
        only in `h`, `n1` and the offsets `k`), so their rows can share one `correct_batch`.
        """
        return self._matrices

    @property
    def row_weights(self) -> list[FloatArray] | None:
        """The equilibration weights of the rows (`LinearConstraints.equilibrate`), None: all 1."""
        return self._weights

    def offset(self, t: int) -> FloatArray | None:
        """The affine offset `k` of absolute time `t` (read-only), None where actions pass."""
        if type(t) is not int:
            t = check_time("t", t, _TIME_MIN, _TIME_MAX)
        k = t - self.t0
        W = self._W[k] if 0 <= k < self.horizon else None
        return None if W is None else W[:, -1]

    # ------------------------------------------------------------------ hot path

    def correct(self, t: int, x: Any, a: Any) -> FloatArray:
        """Return the corrected action `P y + Z Z^T a` at absolute time `t` (a new float64 array).

        Outside `t0 <= t < t0 + horizon`, and at stages of rank 0, `a` comes back unchanged
        (bit for bit). When the constraints cannot be met from `x`, the least-squares action.

        Args:
            t: absolute time step (an integer).
            x: state, shape (nx,).
            a: the policy's action, shape (nu,).

        Raises:
            DimensionError: a non-integer `t`, wrong shapes or non-finite `x` or `a`.
        """
        if type(t) is not int:
            t = check_time("t", t, _TIME_MIN, _TIME_MAX)
        if type(x) is not np.ndarray:
            x = _to_array("x", x)
        if type(a) is not np.ndarray:
            a = _to_array("a", a)
        if x.shape != self._xshape or a.shape != self._ashape:
            self._check_inputs(x, a)
        k = t - self.t0
        W = self._W[k] if 0 <= k < self.horizon else None
        if W is None:
            if a.dtype is not _F64 or x.dtype is not _F64:  # complex, strings, objects: refused
                self._check_inputs(x, a)
            out: FloatArray = np.array(a, dtype=_F64)
            if not (finite(out) and finite(x)):
                self._check_inputs(x, a)
            return out
        try:
            out = W.dot(np.concatenate((a, x, self._one)))
        except (TypeError, ValueError):  # string arrays: name the argument
            self._check_inputs(x, a)
            raise
        if out.dtype is not _F64 or not finite(out):
            self._check_inputs(x, a)  # finite inputs: the products overflowed, see `_rescaled`
            if finite(out):  # a wider input type (longdouble): the documented float64
                return out.astype(_F64)
            out = _rescaled(W, a[None, :], x[None, :])[0]
        return out

    def correct_batch(
        self, t: int, X: Any, A: Any, offsets: FloatArray | None = None
    ) -> FloatArray:
        """Correct N actions at once: row i of the result is `correct(t, X[i], A[i])`.

        Args:
            t: absolute time step, shared by all rows.
            X: states, shape (N, nx).
            A: actions, shape (N, nu).
            offsets: optional, float64 (N, nu): per row the affine offset `k` of stage `t`
                (`affine_map(t).k`) of another plan with this plan's matrices (`retarget`);
                row i is then that plan's correction. Not checked; ignored where the stage
                passes actions through.

        Raises:
            DimensionError: a non-integer `t`, wrong shapes or non-finite entries.
        """
        if type(t) is not int:
            t = check_time("t", t, _TIME_MIN, _TIME_MAX)
        if type(X) is not np.ndarray:
            X = _to_array("X", X)
        if type(A) is not np.ndarray:
            A = _to_array("A", A)
        if X.ndim != 2 or X.shape[1] != self.nx:
            check_array("X", X, (None, self.nx))
        if A.shape != (X.shape[0], self.nu):
            check_array("A", A, (X.shape[0], self.nu))
        k = t - self.t0
        MT = self._MT[k] if 0 <= k < self.horizon else None
        if MT is None:
            if A.dtype is not _F64 or X.dtype is not _F64:  # complex, strings, objects: refused
                self._check_batch(X, A)
            out: FloatArray = np.array(A, dtype=_F64)
            fx = X.ravel()
            fo = out.ravel()
            if not math.isfinite(fo.dot(fo) + fx.dot(fx)):
                self._check_batch(X, A)
            return out
        KT = self._KT[k]
        W = self._W[k]
        if KT is None or W is None:  # pragma: no cover - set together with MT
            raise RuntimeError("inconsistent plan")
        try:
            out = A.dot(MT)
            out += X.dot(KT)
            out += W[:, -1] if offsets is None else offsets
        except (TypeError, ValueError):  # string or object arrays: name the argument
            self._check_batch(X, A)
            raise
        # The inputs are checked too: BLAS GEMM skips zero entries of MT, so a NaN action
        # multiplied only by zeros would not reach the output.
        fo, fa, fx = out.ravel(), A.ravel(), X.ravel()
        if out.dtype is not _F64 or not math.isfinite(fo.dot(fo) + fa.dot(fa) + fx.dot(fx)):
            self._check_batch(X, A)
            if not np.isfinite(out).all():  # finite inputs whose products overflowed
                Wb = W if offsets is None else np.hstack((W[:, :-1], np.zeros((self.nu, 1))))
                out = _rescaled(Wb, A.astype(_F64), X.astype(_F64))
                if offsets is not None:
                    with np.errstate(over="ignore"):
                        out += offsets
        return out

    # ------------------------------------------------------------------ queries

    def constrained(self, t: int) -> bool:
        """Whether the correction at absolute time `t` can change an action (rank > 0)."""
        t = check_time("t", t, _TIME_MIN, _TIME_MAX)
        k = t - self.t0
        return 0 <= k < self.horizon and self.rank[k] > 0

    def affine_map(self, t: int) -> AffineMap:
        """The correction at absolute time `t` as `a_hat = M a + K x + k` (identity if passing)."""
        t = check_time("t", t, _TIME_MIN, _TIME_MAX)
        k = t - self.t0
        W = self._W[k] if 0 <= k < self.horizon else None
        if W is None:
            return AffineMap(
                _frozen(np.eye(self.nu)),
                _frozen(np.zeros((self.nu, self.nx))),
                _frozen(np.zeros(self.nu)),
            )
        nu = self.nu
        return AffineMap(W[:, :nu], W[:, nu : nu + self.nx], W[:, -1])

    def stage_residual(self, t: int, x: Any, a: Any) -> FloatArray:
        """The stacked residual `Na a + Ns x + n1` at absolute time `t` (empty outside the plan)."""
        k = self._stage(t, allow_terminal=False)
        x = check_array("x", x, self._xshape)
        a = check_array("a", a, self._ashape)
        if k is None:
            return np.zeros(0)
        return self.Na[k] @ a + self.Ns[k] @ x + self.n1[k]

    def expected_residual(self, t: int, x: Any) -> float:
        """The violation `||H_t x + h_t||` that `correct` leaves at absolute time `t`.

        It is the least-squares minimum over `a` of `||Na a + Ns x + n1||` (0 when the
        constraints can be met from `x`); at `t = t0 + horizon` it is the terminal violation,
        and 0 outside the plan.
        """
        k = self._stage(t, allow_terminal=True)
        x = check_array("x", x, self._xshape)
        if k is None:
            return 0.0
        return float(np.linalg.norm(self.H[k] @ x + self.h[k]))

    def infeasibility(self, x0: Any) -> float:
        """`||H_0 x0 + h_0||`: the smallest 2-norm of all stacked residuals reachable from `x0`.

        0 when every constraint can be met from `x0` at t0. The constraint-to-go keeps the
        squared residual exactly, so this is the least-squares optimum over all action
        sequences, and a corrected rollout from `x0` attains it whatever the policy does.

        The residuals are those of the plan's rows, equilibrated (see the module doc): a row
        smaller than `ROW_SCALE_RATIO` times the largest is scaled up, so with such rows the
        number is in their scaled units, not the rows as given (a stage row `a = 1` and a
        terminal row `1e-6 x = 5e-6`, x0 = 0: 0.004 here, a rollout's violations of the given
        rows are 4e-6 each).
        """
        return self.expected_residual(self.t0, check_array("x0", x0, self._xshape))

    def feasible(self, x0: Any, tol: float = 1e-9) -> bool:
        """Whether every constraint can be met from `x0` at time t0.

        Relative test: `infeasibility(x0) <= tol * (1 + ||H_0||_F ||x0|| + ||h_0||)`; the
        `1 +` makes it absolute for data below about `tol` in size (contradicting rows of
        1e-10 count as feasible with the default `tol`).
        """
        x0 = check_array("x0", x0, self._xshape)
        tol = check_number(
            "tol", tol, low=0.0, high=1.0, low_open=True, high_open=True, error=ConfigError
        )
        scale = 1.0 + _fro(self.H[0]) * float(np.linalg.norm(x0)) + float(np.linalg.norm(self.h[0]))
        return self.infeasibility(x0) <= tol * scale

    def rollout(self, x0: Any, actions: Any) -> Trajectory:
        """Run the plan's dynamics from `x0` at t0, correcting each of the T policy actions.

        Returns a `Trajectory` with the corrected actions; `cost` is the total squared
        correction `sum ||a_hat - a||^2`, `extras["policy_actions"]` the raw actions and
        `extras["violation"]` the per-stage constraint violation (T+1 values).
        """
        T = self.horizon
        x = check_array("x0", x0, self._xshape)
        raw = check_array("actions", actions, (T, self.nu))
        xs = np.empty((T + 1, self.nx))
        us = np.empty((T, self.nu))
        xs[0] = x
        for k in range(T):
            us[k] = self.correct(self.t0 + k, xs[k], raw[k])
            d = self.dynamics[k]
            xs[k + 1] = d.Fs @ xs[k] + d.Fa @ us[k] + d.f1
        cost = float(np.sum((us - raw) ** 2))
        violation = self.constraints.violation(xs, us)
        return Trajectory(xs, us, cost, {"policy_actions": raw.copy(), "violation": violation})

    def __repr__(self) -> str:
        return (
            f"ADRPlan(horizon={self.horizon}, nx={self.nx}, nu={self.nu}, t0={self.t0}, "
            f"rank={self.rank}, rtol={self.rtol:g})"
        )

    # ------------------------------------------------------------------ slow paths

    def _stage(self, t: int, *, allow_terminal: bool) -> int | None:
        t = check_time("t", t, _TIME_MIN, _TIME_MAX)
        k = t - self.t0
        last = self.horizon if allow_terminal else self.horizon - 1
        return k if 0 <= k <= last else None

    def _check_inputs(self, x: FloatArray, a: FloatArray) -> None:
        """Raise a precise `DimensionError` for `x` or `a`; return if both are fine (overflow)."""
        _check_real("x", x)
        _check_real("a", a)
        check_array("x", x, self._xshape)
        check_array("a", a, self._ashape)

    def _check_batch(self, X: FloatArray, A: FloatArray) -> None:
        _check_real("X", X)
        _check_real("A", A)
        check_array("X", X, (None, self.nx))
        check_array("A", A, (X.shape[0], self.nu))

    # ------------------------------------------------------------------ added for SafetyLayer

    def residual_to_go(self, t: int, x: FloatArray) -> float:
        """`||H_t x + h_t||` at absolute time `t`, unchecked: `expected_residual` for hot paths.

        `x` must already be a finite float64 array of shape (nx,) (not checked); 0 outside
        the plan and where `H_t` has no rows.
        """
        k = t - self.t0
        if not 0 <= k <= self.horizon:
            return 0.0
        H = self.H[k]
        if H.shape[0] == 0:
            return 0.0
        if H.shape[0] == 1:
            return abs(float(H[0].dot(x)) + float(self.h[k][0]))
        r = H.dot(x)
        r += self.h[k]
        return norm(r)

    def residual_to_go_rows(
        self, t: int, X: FloatArray, h_rows: FloatArray | None = None
    ) -> FloatArray | None:
        """`residual_to_go(t, X[i])` for N rows (None: 0 for every row), unchecked.

        `X` must be a finite float64 array (N, nx); `h_rows` (N, rows of `H_t`), optional,
        replaces `h_t` row by row (plans retargeted from this one). Equal to the per-row
        values up to the round-off of a matrix product against a mat-vec.
        """
        k = t - self.t0
        if not 0 <= k <= self.horizon or self.H[k].shape[0] == 0:
            return None
        r = X.dot(self.H[k].T)
        r += self.h[k] if h_rows is None else h_rows
        out: FloatArray = np.sqrt(np.einsum("ij,ij->i", r, r))
        return out

    def stage_violation(self, t: int, x: FloatArray, a: FloatArray) -> float:
        """`||Na a + Ns x + n1||` at absolute time `t`, unchecked: `stage_residual`'s norm.

        `x` and `a` must already be finite float64 arrays of shapes (nx,) and (nu,); 0 outside
        the plan and at stages without rows.
        """
        k = t - self.t0
        if not 0 <= k < self.horizon or self.Na[k].shape[0] == 0:
            return 0.0
        r = self.Na[k].dot(a)
        r += self.Ns[k].dot(x)
        r += self.n1[k]
        return norm(r)


class _MatrixToken:
    """Identity of a plan's matrices (`ADRPlan.matrices`)."""

    __slots__ = ()


def _same_matrices(a: LinearConstraints, b: LinearConstraints) -> bool:
    """Whether `a` and `b` have the same Gs, Ga and GsT (identical objects or equal values)."""
    if (a.horizon, a.nx, a.nu) != (b.horizon, b.nx, b.nu):
        return False
    pairs = [*zip(a.Gs, b.Gs, strict=True), *zip(a.Ga, b.Ga, strict=True), (a.GsT, b.GsT)]
    # Bytes, not values: a -0.0 against a 0.0 counts as different (then a fresh plan is built).
    return all(
        p is q or (p.shape == q.shape and p.dtype == q.dtype and p.tobytes() == q.tobytes())
        for p, q in pairs
    )


def _squeeze_offset(data: Any, b: FloatArray, scale_c: float) -> FloatArray | None:
    """The offsets `h` that `_compress` gives for new offsets `b` of the same rows.

    `data` is what `_compress` recorded, `(U, q, c0 kept, rtol)` (None: no rows). None when
    the constant row would be kept where it was not, or the reverse (a new structure).
    """
    if data is None:
        return _frozen(np.zeros(0))
    U, q, kept, rtol = data
    proj = U.T.dot(b)
    c0 = _fro(proj[q:])
    if (c0 > max(rtol * scale_c, _TINY)) != kept:
        return None
    out = np.empty(q + 1) if kept else np.empty(q)
    out[:q] = proj[:q]
    if kept:
        out[q] = c0
    return _frozen(out)


def _to_array(name: str, value: Any) -> FloatArray:
    # Not the fast path (that takes float64 arrays): lists and scalars go through the one helper,
    # which refuses strings, None and objects before numpy would parse or NaN them.
    return check_array(name, value, finite=False)


def _check_real(name: str, arr: FloatArray) -> None:
    if np.iscomplexobj(arr):
        raise DimensionError(f"{name}: expected a real array, got dtype {arr.dtype}")


__all__ = ["DEFAULT_RTOL", "ADRPlan", "AffineMap"]
