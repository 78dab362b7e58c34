r"""Equality-constrained LQR (Laine & Tomlin, ICRA 2019, corrected) and unconstrained Riccati LQR.

Problem (time-varying, affine, finite horizon T)::

    minimise   sum_{t<T} (x_t' Q_t x_t + u_t' R_t u_t + 2 x_t' N_t u_t) + x_T' Qf x_T
    subject to x_{t+1} = Fs_t x_t + Fa_t u_t + f1_t,
               Gs_t x_t + Ga_t u_t + g1_t = 0    (t < T),     GsT x_T + g1T = 0.

The cost is the one of `control.dlqr` (no factor 1/2, cross weight `N`), but gains are returned
with the sign `u_t = K[t] x_t + k[t]` (dlqr's `K` is the negative: `u = -K x`).

Derivation (backward in t; all symbols of step t unless marked). The cost-to-go is a quadratic
`V_t(x) = x' S_t x + 2 s_t' x + c_t`, exact on the feasible set `{x : H_t x + h_t = 0}` (the
constraint-to-go), with `S_T = Qf`, `s_T = 0`, `c_T = 0` and `[H_T h_T]` the compressed
terminal rows.

1. Stack the stage constraint and the constraint-to-go of the next state::

       N_s = [Gs; H' Fs],  N_a = [Ga; H' Fa],  n_1 = [g1; H' f1 + h'],     (H', h' at t+1)

   so every feasible `(x, u)` meets `N_s x + N_a u + n_1 = 0`.
2. SVD `N_a = U diag(sigma) V'`; rank r = #{sigma_i > rtol * scale}, scale = the larger of
   sigma_max([N_s N_a]) and the size of the data before cancellation,
   max(||[Gs Ga g1]||, ||[H' h']|| ||[[Fs Fa f1]; [0 0 1]]||): a stack that is zero in exact
   arithmetic but made of round-off (H' Fa = 1e-17) gets rank 0, and so does a zero block.
   `P = V[:, :r]`, `Z = V[:, r:]`. The least-squares particular action
   `u_p = -N_a^+ (N_s x + n_1) = K_p x + k_p` (rank-r pseudo-inverse) fixes the constraint part
   `P' u`; every constraint-meeting action is `u = u_p + Z w`.
3. What `u_p` cannot cancel is the new constraint-to-go: `U_perp' (N_s x + n_1) = 0`. Its rows
   are compressed to an orthonormal row-space basis scaled by the singular values (so
   `||H x + h||` equals the residual norm): SVD of `U_perp' [N_s n_1]`, keep the rows with
   singular values above `rtol` times the same scale (with n_1 included). At most nx+1 rows
   survive; round-off rows and redundant constraints vanish here.
4. Stage Q-function with the next cost-to-go (primes at t+1)::

       Qxx = Q + Fs' S' Fs,  Quu = R + Fa' S' Fa,  Qxu = N + Fs' S' Fa,
       qx = Fs' (S' f1 + s'),  qu = Fa' (S' f1 + s'),   const = f1' S' f1 + 2 f1' s' + c'.

   The affine term f1 enters `qx`, `qu` and `const` (Laine & Tomlin drop it from the cost-to-go).
5. Free part: minimise over w with `u = K_p x + k_p + Z w`::

       (Z' Quu Z) w = -Z' ((Qux + Quu K_p) x + Quu k_p + qu).

   `Quu = R + Fa' S' Fa` couples the particular and the free part through R; the published form
   keeps only the `Fa' S' Fa` part of that coupling, which is exact only when `Z' R P = 0`
   (e.g. R proportional to I). `Z' Quu Z` must be positive definite: R positive definite on
   the free subspace (`Z' R Z > 0`) suffices under the usual convexity of the cost.
   Then `K = K_p + Z K_w`, `k = k_p + Z k_w`.
6. Substituting the affine law::

       S = Qxx + K' Qux + Qxu K + K' Quu K   (stored as (S + S')/2),
       s = qx + K' qu + Qxu k + K' Quu k,    c = const + 2 qu' k + k' Quu k.

7. Where the constraint-to-go has rows, the cost-to-go is composed with the orthogonal projection
   onto `{x : H_t x + h_t = 0}`: equal on that set (the only place it is ever evaluated) and free
   of curvature off it.

Square-root form (`method="sqrt"`, the default when `[[Q, N], [N', R]]` and Qf are positive
semidefinite): the cost-to-go is kept as a factor, `V_t(x) = ||M_t [x; 1]||^2`, and the stage
Q-function as one least-squares residual `||E x + D u + e||^2` (`E = [C_x; M_x Fs]`,
`D = [C_u; M_x Fa]`, `e = [0; M_x f1 + m]`, `C' C = [[Q, N], [N', R]]`). Step 5 becomes a QR
of `D Z` (`D Z` of full column rank <=> `Z' Quu Z > 0`), and the new factor is the part of the
residual orthogonal to `D Z`, compressed by QR to at most nx+1 rows. This is the same
minimiser as steps 4-6, but it never squares the conditioning: when near-singular constraints
make the cost-to-go stiff, the plain form loses digits in `S, s, c` (seen: 2e-9 against 1e-12).

Equilibration. The stage and terminal rows are first rescaled by
`LinearConstraints.equilibrate` (rows below 1e-3 of the largest one are lifted to that size), so
the relative rank rule does not take a row of size 1e-6 next to one of 1e6 for round-off; `H, h`
are those of the rescaled rows (the rows as given when none was rescaled).

The problem is feasible from x_0 exactly when `H_0 x_0 + h_0 = 0`; then the affine law meets
every constraint and is optimal. `finite_horizon_lqr` is the same recursion without constraints
(plain Riccati); its gain tends to `-control.dlqr(...)[0]` for long horizons.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from adrctl._validation import FloatArray, check_array, check_number, check_time
from adrctl.errors import ConfigError, DimensionError, InfeasibleError, ModelError
from adrctl.models.linear import LinearConstraints, LinearDynamics, expand_dynamics
from adrctl.solvers.trajectory import Trajectory

DEFAULT_RTOL = 1e-10
"""Relative tolerance of the rank decisions (singular values above rtol·scale count)."""

METHODS = ("auto", "sqrt", "riccati")
"""Numerical variants of the backward pass (see `ConstrainedLQR`)."""

DEFAULT_FEASIBILITY_TOL = 1e-8
"""Relative tolerance on the constraint-to-go residual of an initial state."""


def _weights(
    name: str, value: Any, horizon: int, rows: int, cols: int, *, symmetric: bool
) -> tuple[list[FloatArray], FloatArray | None]:
    """Return per-step weights (length `horizon`) and the single matrix when one was given."""
    if isinstance(value, (list, tuple)) and not value and horizon == 0:
        return [], None
    arr = check_array(name, value)
    if arr.ndim == 2:
        arr = check_array(name, arr, (rows, cols), copy=True)
        _check_symmetric(name, arr, symmetric)
        return [arr] * horizon, arr
    if arr.ndim == 3:
        arr = check_array(name, arr, (horizon, rows, cols), copy=True)
        for t in range(horizon):
            _check_symmetric(f"{name}[{t}]", arr[t], symmetric)
        return [arr[t] for t in range(horizon)], None
    raise DimensionError(
        f"{name}: expected shape ({rows}, {cols}) or a list of {horizon} such matrices, "
        f"got an array of shape {tuple(arr.shape)}"
    )


def _check_symmetric(name: str, M: FloatArray, symmetric: bool) -> None:
    if not symmetric:
        return
    gap = float(np.max(np.abs(M - M.T))) if M.size else 0.0
    scale = float(np.max(np.abs(M))) if M.size else 0.0
    if gap > 1e-10 * scale:  # relative: weights of 1e-11 with a 1e-11 asymmetry are refused
        raise ModelError(
            f"{name}: expected a symmetric matrix, found max |{name} - {name}'| = {gap:.3g}"
        )


def _stage_weights(
    Q: Any, R: Any, N: Any, Qf: Any, horizon: int, nx: int, nu: int
) -> tuple[list[FloatArray], list[FloatArray], list[FloatArray], FloatArray]:
    Qs, Q_single = _weights("Q", Q, horizon, nx, nx, symmetric=True)
    Rs, _ = _weights("R", R, horizon, nu, nu, symmetric=True)
    if N is None:
        Ns = [np.zeros((nx, nu))] * horizon
    else:
        Ns, _ = _weights("N", N, horizon, nx, nu, symmetric=False)
    if Qf is None:
        if Q_single is not None:
            Qf_arr = Q_single
        elif horizon:
            Qf_arr = Qs[-1]
        else:
            Qf_arr = np.zeros((nx, nx))
    else:
        Qf_arr = check_array("Qf", Qf, (nx, nx), copy=True)
        _check_symmetric("Qf", Qf_arr, True)
    return Qs, Rs, Ns, Qf_arr


def _sym(M: FloatArray) -> FloatArray:
    return 0.5 * (M + M.T)


def _free_solve(M: FloatArray, rhs: FloatArray, t: int) -> FloatArray:
    """Solve `M X = rhs` for the positive definite reduced Hessian `M = Z' Quu Z`."""
    if M.shape[0] == 0:
        return np.zeros((0, rhs.shape[1]))
    try:
        L = np.linalg.cholesky(_sym(M))
    except np.linalg.LinAlgError as exc:
        eig = float(np.linalg.eigvalsh(_sym(M)).min())
        raise ModelError(
            f"R: Z' (R + Fa' S Fa) Z is not positive definite at t={t} (smallest eigenvalue "
            f"{eig:.3g}); R must be positive definite on the free subspace of the constraints"
        ) from exc
    return np.linalg.solve(L.T, np.linalg.solve(L, rhs))


@dataclass(frozen=True)
class _Pass:
    """Everything one backward pass produces (lists over t)."""

    K: list[FloatArray]
    k: list[FloatArray]
    P: list[FloatArray]
    Z: list[FloatArray]
    rank: list[int]
    H: list[FloatArray]
    h: list[FloatArray]
    S: list[FloatArray]
    s: list[FloatArray]
    c: list[float]
    factor: list[FloatArray] | None = None  # sqrt: V_t(x) = ||factor[t] [x; 1]||^2


def _compress(M: FloatArray, tol: float, nx: int) -> tuple[FloatArray, FloatArray]:
    """Rows `[H h]` spanning the row space of `M = [A b]` with singular values above `tol`."""
    if M.shape[0] == 0:
        return np.zeros((0, nx)), np.zeros(0)
    _, sig, Vt = np.linalg.svd(M, full_matrices=False)
    q = int(np.count_nonzero(sig > tol))
    rows = sig[:q, None] * Vt[:q]
    return rows[:, :nx].copy(), rows[:, nx].copy()


@dataclass(frozen=True)
class _ConstraintStep:
    """Steps (1)-(3) at one stage: the particular action and the new constraint-to-go."""

    Kp: FloatArray
    kp: FloatArray
    P: FloatArray
    Z: FloatArray
    rank: int
    H: FloatArray
    h: FloatArray


def _constraint_step(
    constraints: LinearConstraints,
    t: int,
    d: LinearDynamics,
    Hn: FloatArray,
    hn: FloatArray,
    rtol: float,
) -> _ConstraintStep:
    nx, nu = constraints.nx, constraints.nu
    Ns_ = np.vstack([constraints.Gs[t], Hn @ d.Fs])
    Na = np.vstack([constraints.Ga[t], Hn @ d.Fa])
    n1 = np.concatenate([constraints.g1[t], Hn @ d.f1 + hn])
    if not Na.shape[0]:
        return _ConstraintStep(
            np.zeros((nu, nx)), np.zeros(nu), np.zeros((nu, 0)), np.eye(nu), 0,
            np.zeros((0, nx)), np.zeros(0),
        )  # fmt: skip
    # Scales before cancellation: the floor below which an entry of the stack is round-off.
    Hnorm = float(np.linalg.norm(np.hstack([Hn, hn[:, None]]), 2)) if Hn.size else 0.0
    F = np.zeros((nx + 1, nx + nu + 1))
    F[:nx, :nx], F[:nx, nx : nx + nu], F[:nx, -1], F[nx, -1] = d.Fs, d.Fa, d.f1, 1.0
    G = np.hstack([constraints.Gs[t], constraints.Ga[t], constraints.g1[t][:, None]])
    floor = max(float(np.linalg.norm(G, 2)) if G.size else 0.0, Hnorm * float(np.linalg.norm(F, 2)))
    # (2) constraint part: rank-revealing SVD of N_a.
    U, sig, Vt = np.linalg.svd(Na, full_matrices=True)
    scale_a = max(float(np.linalg.norm(np.hstack([Ns_, Na]), 2)), floor)
    r = int(np.count_nonzero(sig > rtol * scale_a))
    V = Vt.T
    inv = V[:, :r] / sig[:r]
    Ur = U[:, :r]
    # (3) constraint-to-go: what u_p cannot cancel, compressed.
    tol_h = rtol * max(float(np.linalg.norm(np.hstack([Ns_, Na, n1[:, None]]), 2)), floor)
    H, h = _compress(U[:, r:].T @ np.hstack([Ns_, n1[:, None]]), tol_h, nx)
    return _ConstraintStep(
        Kp=-inv @ (Ur.T @ Ns_),
        kp=-inv @ (Ur.T @ n1),
        P=V[:, :r].copy(),
        Z=V[:, r:].copy(),
        rank=r,
        H=H,
        h=h,
    )


def _projection(H: FloatArray, h: FloatArray, rtol: float) -> tuple[FloatArray, FloatArray]:
    """`(Pi, x0)` with `Pi x + x0` the orthogonal projection of x onto `{x : H x + h = 0}`."""
    Hp = np.linalg.pinv(H, rcond=rtol)
    return np.eye(H.shape[1]) - Hp @ H, -Hp @ h


class _NotPSDError(ModelError):
    """A stage or terminal weight is not positive semidefinite (method='sqrt' cannot factor it)."""


def _psd_factor(W: FloatArray) -> FloatArray | None:
    """`C` with `C' C = W` (rows: the positive eigenvalues), or None if W is not PSD."""
    lam, V = np.linalg.eigh(_sym(W))
    scale = float(np.abs(lam).max(initial=0.0))
    if lam.size and lam.min() < -1e-12 * scale:
        return None
    keep = lam > 0.0
    return np.sqrt(lam[keep])[:, None] * V[:, keep].T


def _r_factor(M: FloatArray) -> FloatArray:
    """Upper-triangular R (at most cols rows) with `R' R = M' M`."""
    if M.shape[0] <= M.shape[1]:
        return M
    return np.asarray(np.linalg.qr(M, mode="r"), dtype=np.float64)


def _backward(
    steps: Sequence[LinearDynamics],
    constraints: LinearConstraints,
    Qs: Sequence[FloatArray],
    Rs: Sequence[FloatArray],
    Ns: Sequence[FloatArray],
    Qf: FloatArray,
    rtol: float,
    *,
    method: str = "riccati",
    couple_free: bool = True,
) -> _Pass:
    """The corrected recursion of the module docstring.

    `method="riccati"` carries `S, s, c`; `method="sqrt"` carries a factor `M` with
    `V(x) = ||M [x; 1]||^2` and solves the free part by QR (needs PSD stage weights).
    `couple_free=False` (riccati only) reproduces the published free-part formula (the
    coupling of the particular and the free part through R is dropped), for the tests.
    """
    T, nx, nu = constraints.horizon, constraints.nx, constraints.nu
    K: list[FloatArray] = [np.zeros((nu, nx))] * T
    k: list[FloatArray] = [np.zeros(nu)] * T
    P: list[FloatArray] = [np.zeros((nu, 0))] * T
    Z: list[FloatArray] = [np.eye(nu)] * T
    rank = [0] * T
    H: list[FloatArray] = [np.zeros((0, nx))] * (T + 1)
    h: list[FloatArray] = [np.zeros(0)] * (T + 1)
    S: list[FloatArray] = [Qf] * (T + 1)
    s: list[FloatArray] = [np.zeros(nx)] * (T + 1)
    c = [0.0] * (T + 1)

    terminal = np.hstack([constraints.GsT, constraints.g1T[:, None]])
    scale = float(np.linalg.norm(terminal, 2)) if terminal.size else 0.0
    H[T], h[T] = _compress(terminal, rtol * scale, nx)
    S[T] = _sym(np.array(Qf, dtype=np.float64))
    sqrt = method == "sqrt"
    if sqrt:
        factors: dict[tuple[int, int, int], FloatArray] = {}
        Cf = _psd_factor(S[T])
        if Cf is None:
            raise _NotPSDError("Qf: expected a positive semidefinite matrix for method='sqrt'")
        M = np.hstack([Cf, np.zeros((Cf.shape[0], 1))])
        factor: list[FloatArray] = [M] * (T + 1)

    for t in range(T - 1, -1, -1):
        d = steps[t]
        Fs, Fa, f1 = d.Fs, d.Fa, d.f1
        cs = _constraint_step(constraints, t, d, H[t + 1], h[t + 1], rtol)
        Kp, kp, Z_t = cs.Kp, cs.kp, cs.Z
        H[t], h[t] = cs.H, cs.h

        if sqrt:
            # (4)-(6) as least squares: q(x, u) = ||E x + D u + e||^2.
            key = (id(Qs[t]), id(Rs[t]), id(Ns[t]))
            if key not in factors:
                C = _psd_factor(np.block([[Qs[t], Ns[t]], [Ns[t].T, Rs[t]]]))
                if C is None:
                    raise _NotPSDError(
                        f"Q, R, N: the stage weight [[Q, N], [N', R]] at t={t} is not positive "
                        "semidefinite; use method='riccati'"
                    )
                factors[key] = C
            C = factors[key]
            Mx, m = M[:, :nx], M[:, nx]
            D = np.vstack([C[:, nx:], Mx @ Fa])
            E2 = np.vstack([C[:, :nx], Mx @ Fs]) + D @ Kp
            e2 = np.concatenate([np.zeros(C.shape[0]), Mx @ f1 + m]) + D @ kp
            DZ = D @ Z_t
            nz = Z_t.shape[1]
            if nz:
                sv = np.linalg.svd(DZ, compute_uv=False)
                if DZ.shape[0] < nz or sv[-1] <= 1e-13 * max(float(np.linalg.norm(D, 2)), 1e-300):
                    smallest = 0.0 if DZ.shape[0] < nz else float(sv[-1]) ** 2
                    raise ModelError(
                        f"R: Z' (R + Fa' S Fa) Z is not positive definite at t={t} (smallest "
                        f"eigenvalue {smallest:.3g}); R must be positive definite on the free "
                        "subspace of the constraints"
                    )
                Qq, Rq = np.linalg.qr(DZ, mode="complete")
                Q1, Q2 = Qq[:, :nz], Qq[:, nz:]
                Wg = -np.linalg.solve(Rq[:nz], Q1.T @ np.hstack([E2, e2[:, None]]))
                rest = Q2.T @ np.hstack([E2, e2[:, None]])
            else:
                Wg = np.zeros((0, nx + 1))
                rest = np.hstack([E2, e2[:, None]])
            K_t = Kp + Z_t @ Wg[:, :nx]
            k_t = kp + Z_t @ Wg[:, nx]
            M = _r_factor(rest)
            if H[t].shape[0]:
                Pi, x0 = _projection(H[t], h[t], rtol)
                lift = np.zeros((nx + 1, nx + 1))
                lift[:nx, :nx], lift[:nx, nx], lift[nx, nx] = Pi, x0, 1.0
                M = _r_factor(M @ lift)
            factor[t] = M
            S[t] = _sym(M[:, :nx].T @ M[:, :nx])
            s[t] = M[:, :nx].T @ M[:, nx]
            c[t] = float(M[:, nx] @ M[:, nx])
        else:
            # (4) Q-function with the affine term f1.
            Sn, sn = S[t + 1], s[t + 1]
            SFa = Sn @ Fa
            Qxx = Qs[t] + Fs.T @ Sn @ Fs
            Quu = Rs[t] + Fa.T @ SFa
            Qxu = Ns[t] + Fs.T @ SFa
            lin = Sn @ f1 + sn
            qx = Fs.T @ lin
            qu = Fa.T @ lin
            const = float(f1 @ Sn @ f1 + 2.0 * sn @ f1 + c[t + 1])
            # (5) free part, coupled to the particular part through Quu (R included).
            Qcouple = Quu if couple_free else Fa.T @ SFa
            rhs = np.hstack([(Qxu.T + Qcouple @ Kp), (Qcouple @ kp + qu)[:, None]])
            Wg = -_free_solve(Z_t.T @ Quu @ Z_t, Z_t.T @ rhs, t)
            K_t = Kp + Z_t @ Wg[:, :nx]
            k_t = kp + Z_t @ Wg[:, nx]
            # (6) cost-to-go, stored symmetrically, restricted to the feasible set.
            QuuK = Quu @ K_t
            St = _sym(Qxx + K_t.T @ Qxu.T + Qxu @ K_t + K_t.T @ QuuK)
            st = qx + K_t.T @ qu + Qxu @ k_t + QuuK.T @ k_t
            ct = const + float(2.0 * qu @ k_t + k_t @ Quu @ k_t)
            if H[t].shape[0]:
                Pi, x0 = _projection(H[t], h[t], rtol)
                Sx0 = St @ x0
                St, st, ct = (
                    _sym(Pi.T @ St @ Pi),
                    Pi.T @ (Sx0 + st),
                    float(ct + x0 @ Sx0 + 2.0 * st @ x0),
                )
            S[t], s[t], c[t] = St, st, ct
        K[t], k[t], P[t], Z[t], rank[t] = K_t, k_t, cs.P, Z_t, cs.rank
    return _Pass(
        K=K, k=k, P=P, Z=Z, rank=rank, H=H, h=h, S=S, s=s, c=c, factor=factor if sqrt else None
    )


def _check_rtol(rtol: float) -> float:
    """`rtol` as a float in (0, 1); numpy numbers too (as `ADRPlan` takes them)."""
    ok = isinstance(rtol, (int, float, np.integer, np.floating)) and not isinstance(rtol, bool)
    if not (ok and 0.0 < float(rtol) < 1.0):
        raise DimensionError(f"rtol: expected a number in (0, 1), got {rtol!r}")
    return float(rtol)


class ConstrainedLQR:
    """Finite-horizon equality-constrained LQR: the optimal affine feedback `u_t = K[t] x_t + k[t]`.

    Cost `sum_t (x'Q x + u'R u + 2 x'N u) + x_T' Qf x_T` (control.dlqr's convention), affine
    time-varying dynamics, stage and terminal equality constraints; see the module docstring
    for the recursion. R must be positive definite on the free subspace (`Z' R Z > 0`).

    Args:
        dynamics: one `LinearDynamics` or a list of T of them.
        constraints: the `LinearConstraints` (its horizon is T).
        Q: state weight (nx, nx), or a list of T of them; symmetric.
        R: action weight (nu, nu), or a list of T of them; symmetric.
        Qf: terminal weight (nx, nx); defaults to Q (the last one when per step).
        N: optional state-action cross weight (nx, nu), or a list of T of them.
        rtol: relative tolerance of the rank decisions and of the row compression.
        method: "sqrt" (square-root form: the cost-to-go as a factor, free part by QR; needs
            positive semidefinite `[[Q, N], [N', R]]` and Qf), "riccati" (the plain recursion
            on S, s, c; needs only convexity on the free subspace) or "auto" (sqrt when the
            weights allow it). Both give the same answer; sqrt keeps more digits when the
            constraints make the cost-to-go stiff.

    Attributes:
        method: the backward pass used ("sqrt" or "riccati").
        K, k: gains per step t < T, shapes (nu, nx) and (nu,).
        P, Z: orthonormal bases of the constraint part and the free part of the action at t.
        rank: rank of the stacked action map `N_a` at t.
        H, h: compressed constraint-to-go `H[t] x + h[t] = 0`, t = 0..T (at most nx+1 rows).
        S, s, c: cost-to-go `V_t(x) = x'S[t]x + 2 s[t]'x + c[t]` on the feasible set, t = 0..T.

    Raises:
        DimensionError: wrong shapes or non-finite entries (the message names the argument).
        ModelError: a non-symmetric weight, or R not positive definite on the free subspace.
    """

    def __init__(
        self,
        dynamics: LinearDynamics | Sequence[LinearDynamics],
        constraints: LinearConstraints,
        Q: Any,
        R: Any,
        Qf: Any = None,
        *,
        N: Any = None,
        rtol: float = DEFAULT_RTOL,
        method: str = "auto",
    ) -> None:
        if method not in METHODS:
            raise DimensionError(f"method: expected one of {METHODS}, got {method!r}")
        if not isinstance(constraints, LinearConstraints):
            raise DimensionError(
                f"constraints: expected LinearConstraints, got {type(constraints).__name__}"
            )
        self.constraints = constraints
        self.dynamics = constraints.check_dynamics(dynamics)
        self.rtol = _check_rtol(rtol)
        T, nx, nu = constraints.horizon, constraints.nx, constraints.nu
        self.Q, self.R, self.N, self.Qf = _stage_weights(Q, R, N, Qf, T, nx, nu)
        # Rank decisions on equilibrated rows (the same feasible set; see `equilibrate`).
        rows = constraints.equilibrate().constraints
        args = (self.dynamics, rows, self.Q, self.R, self.N, self.Qf, self.rtol)
        if method == "auto":
            try:
                result, self.method = _backward(*args, method="sqrt"), "sqrt"
            except _NotPSDError:
                result, self.method = _backward(*args, method="riccati"), "riccati"
        else:
            result, self.method = _backward(*args, method=method), method
        self.K, self.k = result.K, result.k
        self.P, self.Z, self.rank = result.P, result.Z, result.rank
        self.H, self.h = result.H, result.h
        self.S, self.s, self.c = result.S, result.s, result.c
        self._factor = result.factor

    @property
    def horizon(self) -> int:
        """Number of stages T."""
        return self.constraints.horizon

    @property
    def nx(self) -> int:
        """State dimension."""
        return self.constraints.nx

    @property
    def nu(self) -> int:
        """Action dimension."""
        return self.constraints.nu

    def action(self, t: int, x: Any) -> FloatArray:
        """Optimal action `K[t] x + k[t]` at step t < T (feasibility of x is not checked)."""
        t = check_time("t", t, 0, self.horizon - 1)
        x = check_array("x", x, (self.nx,))
        return self.K[t] @ x + self.k[t]

    def residual(self, t: int, x: Any) -> FloatArray:
        """Constraint-to-go residual `H[t] x + h[t]` (zero iff x can still meet all constraints)."""
        t = check_time("t", t, 0, self.horizon)
        x = check_array("x", x, (self.nx,))
        return self.H[t] @ x + self.h[t]

    def value(self, t: int, x: Any) -> float:
        """Optimal cost-to-go from state x at step t (meaningful where `residual(t, x) = 0`)."""
        t = check_time("t", t, 0, self.horizon)
        x = check_array("x", x, (self.nx,))
        if self._factor is not None:  # a sum of squares: no cancellation
            v = self._factor[t] @ np.append(x, 1.0)
            return float(v @ v)
        return float(x @ self.S[t] @ x + 2.0 * self.s[t] @ x + self.c[t])

    def cost(self, xs: Any, us: Any) -> float:
        """Cost of a trajectory: states (T+1, nx), actions (T, nu)."""
        xs = check_array("xs", xs, (self.horizon + 1, self.nx))
        us = check_array("us", us, (self.horizon, self.nu))
        return trajectory_cost(xs, us, self.Q, self.R, self.N, self.Qf)

    def rollout(self, x0: Any, *, tol: float = DEFAULT_FEASIBILITY_TOL) -> Trajectory:
        """Run the optimal feedback from x0 through the dynamics.

        Args:
            x0: initial state (nx,).
            tol: relative tolerance on the constraint-to-go residual of x0.

        Returns:
            `Trajectory(xs, us, cost)`; extras: "constraint_violation" (per-stage norms, T+1) and
            "predicted_cost" (the cost-to-go `value(0, x0)`).

        Raises:
            InfeasibleError: x0 cannot meet the constraints (`residual` = ||H[0] x0 + h[0]||).
        """
        x0 = check_array("x0", x0, (self.nx,), copy=True)
        tol = check_number(
            "tol", tol, low=0.0, high=1.0, low_open=True, high_open=True, error=ConfigError
        )
        res = self.residual(0, x0)
        norm = float(np.linalg.norm(res))
        H0 = self.H[0]
        scale = 1.0 + (float(np.linalg.norm(H0, 2)) * float(np.linalg.norm(x0)) if H0.size else 0.0)
        scale += float(np.linalg.norm(self.h[0]))
        if norm > tol * scale:
            raise InfeasibleError(
                f"x0: the constraints cannot be met from this initial state "
                f"(constraint-to-go residual {norm:.3g} > {tol:.1g} x {scale:.3g})",
                residual=norm,
            )
        T = self.horizon
        xs = np.empty((T + 1, self.nx))
        us = np.empty((T, self.nu))
        xs[0] = x0
        for t in range(T):
            us[t] = self.K[t] @ xs[t] + self.k[t]
            d = self.dynamics[t]
            xs[t + 1] = d.Fs @ xs[t] + d.Fa @ us[t] + d.f1
        cost = trajectory_cost(xs, us, self.Q, self.R, self.N, self.Qf)
        extras = {
            "constraint_violation": self.constraints.violation(xs, us),
            "predicted_cost": self.value(0, x0),
        }
        return Trajectory(xs=xs, us=us, cost=cost, extras=extras)


def trajectory_cost(
    xs: FloatArray,
    us: FloatArray,
    Q: Sequence[FloatArray],
    R: Sequence[FloatArray],
    N: Sequence[FloatArray],
    Qf: FloatArray,
) -> float:
    """`sum_t (x'Q x + u'R u + 2 x'N u) + x_T' Qf x_T` with per-step weight lists."""
    total = 0.0
    for t in range(us.shape[0]):
        x, u = xs[t], us[t]
        total += float(x @ Q[t] @ x + u @ R[t] @ u + 2.0 * x @ N[t] @ u)
    return total + float(xs[-1] @ Qf @ xs[-1])


@dataclass(frozen=True)
class FiniteHorizonLQR:
    """Unconstrained finite-horizon LQR: `u_t = K[t] x_t + k[t]` and the cost-to-go `S, s, c`.

    `K[t]` has shape (nu, nx); note the sign: `K[0] -> -control.dlqr(A, B, Q, R, N)[0]` as the
    horizon grows (dlqr returns `u = -K x`). `S[0]` tends to dlqr's `S`.
    """

    K: list[FloatArray]
    k: list[FloatArray]
    S: list[FloatArray]
    s: list[FloatArray]
    c: list[float] = field(default_factory=list)


def finite_horizon_lqr(
    dynamics: LinearDynamics | Sequence[LinearDynamics],
    Q: Any,
    R: Any,
    Qf: Any = None,
    *,
    horizon: int,
    N: Any = None,
) -> FiniteHorizonLQR:
    """Backward Riccati recursion of the unconstrained problem (cost as `ConstrainedLQR`).

    `S_T = Qf`; `K_t = -(R + B'S B)^{-1} (N' + B'S A)`, `S_t = Q + A'S A + (N + A'S B) K_t`
    (symmetrised), with the affine term f1 carried in `k, s, c`.

    Args:
        dynamics: one `LinearDynamics` (time-invariant) or a list of `horizon` of them.
        Q: state weight (nx, nx) or a list of `horizon` of them.
        R: action weight (nu, nu), positive definite, or a list.
        Qf: terminal weight; defaults to Q (the last one when per step).
        horizon: number of stages T >= 0.
        N: optional cross weight (nx, nu) or a list.

    Raises:
        DimensionError, ModelError: as `ConstrainedLQR`; ModelError if `R + B'S B` is not
        positive definite.
    """
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 0:
        raise DimensionError(f"horizon: expected a non-negative integer, got {horizon!r}")
    T = int(horizon)
    steps = expand_dynamics(dynamics, T) if T or not isinstance(dynamics, LinearDynamics) else []
    first = dynamics if isinstance(dynamics, LinearDynamics) else (steps[0] if steps else None)
    if first is None:
        raise DimensionError("dynamics: expected at least one LinearDynamics")
    nx, nu = first.nx, first.nu
    Qs, Rs, Ns, Qf_arr = _stage_weights(Q, R, N, Qf, T, nx, nu)
    S: list[FloatArray] = [np.zeros((nx, nx))] * (T + 1)
    s: list[FloatArray] = [np.zeros(nx)] * (T + 1)
    c = [0.0] * (T + 1)
    K: list[FloatArray] = [np.zeros((nu, nx))] * T
    k: list[FloatArray] = [np.zeros(nu)] * T
    S[T] = _sym(Qf_arr)
    for t in range(T - 1, -1, -1):
        A, B, f1 = steps[t].Fs, steps[t].Fa, steps[t].f1
        Sn, sn = S[t + 1], s[t + 1]
        Quu = Rs[t] + B.T @ Sn @ B
        Qux = Ns[t].T + B.T @ Sn @ A
        lin = Sn @ f1 + sn
        qu = B.T @ lin
        gains = -_free_solve(Quu, np.hstack([Qux, qu[:, None]]), t)
        K[t], k[t] = gains[:, :nx], gains[:, nx]
        S[t] = _sym(Qs[t] + A.T @ Sn @ A + Qux.T @ K[t])
        s[t] = A.T @ lin + Qux.T @ k[t]
        c[t] = float(f1 @ Sn @ f1 + 2.0 * sn @ f1 + c[t + 1] + qu @ k[t])
    return FiniteHorizonLQR(K=K, k=k, S=S, s=s, c=c)


__all__ = ["ConstrainedLQR", "FiniteHorizonLQR", "finite_horizon_lqr", "trajectory_cost"]
