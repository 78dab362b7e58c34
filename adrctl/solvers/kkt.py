r"""The whole horizon as one sparse equality-constrained QP, solved from its KKT system.

Variables `z = [x_0, ..., x_T, u_0, ..., u_{T-1}]`; cost `z' W z` (the cost of `ConstrainedLQR`:
`sum_t x'Q x + u'R u + 2 x'N u + x_T' Qf x_T`, no factor 1/2) and equality rows `A z = b`:

- initial:  `x_0 = x0`                                   (nx rows, multiplier "initial")
- dynamics: `x_{t+1} - Fs_t x_t - Fa_t u_t = f1_t`       (nx rows per t, "dynamics" (T, nx))
- stage:    `Gs_t x_t + Ga_t u_t = -g1_t`                ("stage", a list of T arrays)
- terminal: `GsT x_T = -g1T`                             ("terminal")

Lagrangian `L = z'W z + lambda'(A z - b)`; KKT: `[[2W, A'], [A, 0]] [z; lambda] = [0; b]`.

Redundant rows. The initial and dynamics rows are always independent; the stage and terminal
rows may not be, and then the KKT matrix is singular. First the full KKT matrix is factorised
sparse (SuperLU) and its 1-norm condition estimated from the factors; below 1e12 every row is
independent and that solve (refined once) is the answer, in time linear in T. Otherwise rows
are tested on the condensed
Jacobian `G_red` (each constraint row as a function of the actions alone, the states eliminated
through the dynamics; dense, rows x T·nu): a column-pivoted QR of `G_red'` keeps a maximal set of
independent rows (|R_ii| > rtol·max(|R_00|, ||G||)); the others are dropped and get multiplier
0 (the multipliers of redundant rows are not unique; this is one valid choice). The reduced KKT
matrix is factorised sparse (SuperLU) and refined once. If a dropped row is not met at the
solution, the rows are inconsistent: `InfeasibleError` carries the smallest reachable
violation `min_u ||G_red u - d_red||`.

Equilibration. Row decisions and solves use the rows rescaled by `LinearConstraints.equilibrate`
(rows below 1e-3 of the largest are lifted to that size), so a row of size 1e-6 next to one of
1e6 is neither dropped nor made to look dependent; the multipliers and the KKT residual are
reported for the rows as given, and an infeasible problem's smallest reachable violation is
that of the rescaled rows.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from adrctl._validation import FloatArray, check_array, check_number
from adrctl.errors import ConfigError, DimensionError, InfeasibleError, ModelError, SolverError
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.solvers.lqr import DEFAULT_RTOL, _check_rtol, _stage_weights, trajectory_cost
from adrctl.solvers.trajectory import Trajectory

DEFAULT_FEASIBILITY_TOL = 1e-8
"""Relative tolerance on the violation of dropped (dependent) rows (infeasibility test)."""


class _Layout:
    """Indices of the stacked variables z = [x_0..x_T, u_0..u_{T-1}]."""

    def __init__(self, T: int, nx: int, nu: int) -> None:
        self.T, self.nx, self.nu = T, nx, nu
        self.n = (T + 1) * nx + T * nu

    def x(self, t: int) -> slice:
        return slice(t * self.nx, (t + 1) * self.nx)

    def u(self, t: int) -> slice:
        start = (self.T + 1) * self.nx + t * self.nu
        return slice(start, start + self.nu)


class _Triplets:
    """COO assembly of a sparse matrix from dense blocks."""

    def __init__(self, shape: tuple[int, int]) -> None:
        self.shape = shape
        self.rows: list[Any] = []
        self.cols: list[Any] = []
        self.vals: list[Any] = []

    def add(self, r0: int, c: slice, block: FloatArray) -> None:
        block = np.atleast_2d(block)
        if not block.size:
            return
        ii, jj = np.nonzero(block)
        self.rows.append(r0 + ii)
        self.cols.append(c.start + jj)
        self.vals.append(block[ii, jj])

    def matrix(self) -> sp.csr_matrix:
        if not self.vals:
            return sp.csr_matrix(self.shape)
        return sp.csr_matrix(
            (np.concatenate(self.vals), (np.concatenate(self.rows), np.concatenate(self.cols))),
            shape=self.shape,
        )


def _hessian(
    lay: _Layout,
    Q: Sequence[FloatArray],
    R: Sequence[FloatArray],
    N: Sequence[FloatArray],
    Qf: FloatArray,
) -> sp.csr_matrix:
    """Sparse symmetric W with cost z' W z (Q, R, Qf symmetrised: the KKT gradient is 2 W z)."""

    def sym(M: FloatArray) -> FloatArray:
        return (M + M.T) / 2.0

    W = _Triplets((lay.n, lay.n))
    for t in range(lay.T):
        xi, ui = lay.x(t), lay.u(t)
        W.add(xi.start, xi, sym(Q[t]))
        W.add(ui.start, ui, sym(R[t]))
        W.add(xi.start, ui, N[t])
        W.add(ui.start, xi, N[t].T)
    xT = lay.x(lay.T)
    W.add(xT.start, xT, sym(Qf))
    return W.matrix()


def _rows(
    lay: _Layout, steps: Sequence[LinearDynamics], lc: LinearConstraints, x0: FloatArray
) -> tuple[sp.csr_matrix, FloatArray, sp.csr_matrix, FloatArray, list[tuple[int, int]]]:
    """(A_dyn, b_dyn) for initial+dynamics rows and (G, bG) for stage+terminal rows with labels."""
    T, nx = lay.T, lay.nx
    A = _Triplets(((T + 1) * nx, lay.n))
    b = np.empty((T + 1) * nx)
    A.add(0, lay.x(0), np.eye(nx))
    b[0:nx] = x0
    for t in range(T):
        r0 = (t + 1) * nx
        A.add(r0, lay.x(t + 1), np.eye(nx))
        A.add(r0, lay.x(t), -steps[t].Fs)
        A.add(r0, lay.u(t), -steps[t].Fa)
        b[r0 : r0 + nx] = steps[t].f1
    total = sum(lc.count(t) for t in range(T + 1))
    G = _Triplets((total, lay.n))
    bG = np.empty(total)
    labels: list[tuple[int, int]] = []
    i = 0
    for t in range(T + 1):
        c = lc.count(t)
        if not c:
            continue
        if t < T:
            G.add(i, lay.x(t), lc.Gs[t])
            G.add(i, lay.u(t), lc.Ga[t])
            bG[i : i + c] = -lc.g1[t]
        else:
            G.add(i, lay.x(T), lc.GsT)
            bG[i : i + c] = -lc.g1T
        labels.extend((t, j) for j in range(c))
        i += c
    return A.matrix(), b, G.matrix(), bG, labels


def _condensed(
    lay: _Layout, steps: Sequence[LinearDynamics], lc: LinearConstraints, x0: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """`G_red u = d_red`: every stage/terminal row with the states eliminated (dense)."""
    T, nx, nu = lay.T, lay.nx, lay.nu
    Xu = np.zeros((nx, T * nu))  # d x_t / d u
    xc = x0.copy()  # x_t with u = 0
    blocks: list[FloatArray] = []
    rhs: list[FloatArray] = []
    for t in range(T + 1):
        if t == T:
            blocks.append(lc.GsT @ Xu)
            rhs.append(-lc.g1T - lc.GsT @ xc)
            break
        if lc.count(t):
            Gt = lc.Gs[t] @ Xu
            Gt[:, t * nu : (t + 1) * nu] += lc.Ga[t]
            blocks.append(Gt)
            rhs.append(-lc.g1[t] - lc.Gs[t] @ xc)
        d = steps[t]
        Xu = d.Fs @ Xu
        Xu[:, t * nu : (t + 1) * nu] += d.Fa
        xc = d.Fs @ xc + d.f1
    if not blocks:
        return np.zeros((0, T * nu)), np.zeros(0)
    return np.vstack(blocks), np.concatenate(rhs)


def _independent_rows(G_red: FloatArray, scale: float, rtol: float) -> FloatArray:
    """Indices of a maximal set of numerically independent rows (pivoted QR of G_red')."""
    m, n = G_red.shape
    if m == 0:
        return np.zeros(0, dtype=int)
    if n == 0:
        return np.zeros(0, dtype=int)
    _, Rq, piv = sla.qr(G_red.T, mode="economic", pivoting=True)
    diag = np.abs(np.diag(Rq))
    ref = max(float(diag[0]) if diag.size else 0.0, scale)
    r = int(np.count_nonzero(diag > rtol * ref))
    return np.sort(piv[:r])


def _min_violation(G_red: FloatArray, d_red: FloatArray, scale: float, rtol: float) -> float:
    """`min_u ||G_red u - d_red||` with the same rank decision."""
    if G_red.shape[1] == 0:
        return float(np.linalg.norm(d_red))
    U, sig, _ = np.linalg.svd(G_red, full_matrices=True)
    ref = max(float(sig[0]) if sig.size else 0.0, scale)
    r = int(np.count_nonzero(sig > rtol * ref))
    return float(np.linalg.norm(U[:, r:].T @ d_red))


KKT_CONDITION_LIMIT = 1e12
"""Above this 1-norm condition estimate the full KKT matrix is treated as rank deficient."""

_KKT_REGULARISATION = 1e-14
"""Relative size delta / ||KKT|| of the quasi-definite shift of the screening factorisation."""


DENSE_KKT_LIMIT = 4000
"""Largest ill-conditioned reduced KKT system solved densely (LAPACK) instead of raising."""


def _kkt_matrix(W: sp.spmatrix, A: sp.spmatrix) -> sp.csc_matrix:
    return sp.bmat([[2.0 * W, A.T], [A, None]], format="csc")


def _condition_screen(KKT: sp.csc_matrix, n: int) -> float:
    """1-norm condition estimate of KKT from the LU factors of `KKT + delta diag(I_n, -I_m)`.

    SuperLU must never see an exactly singular matrix: on some singular KKT matrices
    (redundant constraint rows, a singular reduced Hessian) `scipy.sparse.linalg.splu` reads
    out of bounds and kills the interpreter (SIGSEGV, seen with scipy 1.17.1) instead of
    raising "Factor is exactly singular". The shifted matrix is quasi-definite for a positive
    semi-definite W, hence nonsingular and safe to factorise; it differs from KKT by
    delta = 1e-14 ||KKT||_1, so a singular KKT gives an estimate of order 1e14 and a
    well-conditioned one about its own condition number. Only a matrix that passes
    `KKT_CONDITION_LIMIT` here is factorised itself. Returns inf when the shifted matrix
    cannot be factorised either.
    """
    N = KKT.shape[0]
    scale = float(spla.norm(KKT, 1)) if KKT.nnz else 0.0
    delta = _KKT_REGULARISATION * max(scale, 1.0)
    shift = np.concatenate([np.full(n, delta), np.full(N - n, -delta)])
    try:
        lu = spla.splu((KKT + sp.diags(shift)).tocsc())
    except RuntimeError:
        return math.inf
    inverse = spla.LinearOperator(
        KKT.shape, matvec=lu.solve, rmatvec=lambda v: lu.solve(v, trans="T"), dtype=np.float64
    )
    with np.errstate(all="ignore"):
        cond = float(spla.onenormest(inverse)) * scale
    return cond if np.isfinite(cond) else math.inf


_RUIZ_ITERATIONS = 8

KKT_RESIDUAL_LIMIT = 1e-9
"""Largest relative residual of the dynamics and constraint rows the built-in solve returns."""


def _equilibrated(KKT: sp.spmatrix) -> tuple[sp.csc_matrix, FloatArray]:
    """`S KKT S` with every row's largest entry near 1, and the diagonal of S (Ruiz).

    The scale factors are powers of two, so the scaling itself is exact. Without it, weights
    of very different sizes (R = 1e12 Q) left the solve off by orders of magnitude with only
    a LinAlgWarning. The solution of `KKT z = r` is `S y` with `(S KKT S) y = S r`.
    """
    M = sp.csr_matrix(KKT)
    s = np.ones(M.shape[0])
    for _ in range(_RUIZ_ITERATIONS):
        r = np.sqrt(np.asarray(abs(M).max(axis=1).todense()).ravel())
        r[~(r > 0.0)] = 1.0
        r = np.exp2(np.round(np.log2(r)))
        if np.all(r == 1.0):
            break
        D = sp.diags(1.0 / r)
        M = D @ M @ D
        s /= r
    return sp.csc_matrix(M), s


def _kkt_solve(W: sp.spmatrix, A: sp.spmatrix, b: FloatArray, n: int) -> FloatArray:
    """Sparse LU solve of the equilibrated KKT system with independent rows, refined once."""
    KKT, s = _equilibrated(_kkt_matrix(W, A))
    rhs = s * np.concatenate([np.zeros(n), b])
    singular = SolverError(
        "solve_kkt: the reduced KKT matrix is singular; R + (terms of Q) must be "
        "positive definite on the null space of the constraints"
    )
    if _condition_screen(KKT, n) > KKT_CONDITION_LIMIT:
        # Never hand a possibly singular matrix to SuperLU (see _condition_screen): an
        # ill-conditioned but nonsingular reduced system is solved densely by LAPACK instead.
        if KKT.shape[0] > DENSE_KKT_LIMIT:
            raise singular
        dense = KKT.toarray()
        try:
            sol = sla.solve(dense, rhs)
        except (sla.LinAlgError, ValueError) as exc:
            raise singular from exc
        sol += sla.solve(dense, rhs - dense @ sol)
    else:
        try:
            lu = spla.splu(KKT)
        except RuntimeError as exc:
            raise singular from exc
        sol = lu.solve(rhs)
        sol += lu.solve(rhs - KKT @ sol)  # one step of iterative refinement
    if not np.isfinite(sol).all():
        raise SolverError("solve_kkt: the KKT solve returned non-finite values")
    return np.asarray(s * sol, dtype=np.float64)


def _well_conditioned_solve(
    W: sp.spmatrix, A: sp.spmatrix, b_dyn: FloatArray, bG: FloatArray, n: int
) -> FloatArray | None:
    """Solve with every row kept when the KKT matrix is clearly nonsingular, else None.

    The 1-norm condition number is estimated first on a shifted, always nonsingular copy
    (`_condition_screen`: `onenormest`, a few solves); redundant rows make the matrix
    singular and its estimate huge, and the caller then runs the dense rank-revealing path.
    Only a matrix that passes is factorised (SuperLU may crash on a singular one).
    """
    KKT, s = _equilibrated(_kkt_matrix(W, A))
    if _condition_screen(KKT, n) > KKT_CONDITION_LIMIT:
        return None
    try:
        lu = spla.splu(KKT)
    except RuntimeError:
        return None
    rhs = s * np.concatenate([np.zeros(n), b_dyn, bG])
    sol = lu.solve(rhs)
    sol += lu.solve(rhs - KKT @ sol)
    if not np.isfinite(sol).all():
        return None
    # `onenormest` is randomised and may underestimate; ||KKT|| ||sol|| / ||rhs|| is a lower
    # bound of the condition number, so a huge solution of a singular matrix is never accepted.
    size = float(np.abs(rhs).sum())
    if float(spla.norm(KKT, 1)) * float(np.abs(sol).sum()) > KKT_CONDITION_LIMIT * size:
        return None
    return np.asarray(s * sol, dtype=np.float64)


DENSE_CONVEXITY_LIMIT = 3000
"""Largest number of variables for which a non-convex stage cost is checked on the null space."""


def _stage_costs_psd(
    Qs: Sequence[FloatArray], Rs: Sequence[FloatArray], Ns: Sequence[FloatArray], Qf: FloatArray
) -> bool:
    """Whether every stage cost [[Q, N], [N', R]] and Qf is positive semidefinite."""
    blocks = [np.block([[Q, N], [N.T, R]]) for Q, R, N in zip(Qs, Rs, Ns, strict=True)]
    blocks.append(Qf)
    for B in blocks:
        if B.size and float(np.linalg.eigvalsh(B)[0]) < -1e-12 * max(1.0, float(np.abs(B).max())):
            return False
    return True


def _check_reduced_hessian(W: sp.spmatrix, A: sp.spmatrix) -> None:
    """Raise `ModelError` unless the cost is positive definite on the null space of `A`.

    Called only for non-convex stage costs (a convex one needs no check beyond the KKT
    solve); the check is dense, so larger problems are refused rather than solved blindly.
    """
    n = W.shape[0]
    if n > DENSE_CONVEXITY_LIMIT:
        raise ModelError(
            f"Q, R, N: the stage costs are not positive semidefinite and the problem has {n} "
            f"variables (> {DENSE_CONVEXITY_LIMIT}), too many to check that the constrained "
            "problem is convex; use ConstrainedLQR"
        )
    Zn = sla.null_space(A.toarray())
    if Zn.shape[1] == 0:
        return
    H = Zn.T @ (W.toarray() @ Zn)
    low = float(np.linalg.eigvalsh(0.5 * (H + H.T))[0])
    if low <= 1e-12 * max(1.0, float(np.abs(H).max())):
        raise ModelError(
            "Q, R, N: the cost is not positive definite on the null space of the constraints "
            f"(smallest reduced eigenvalue {low:.3g}); the KKT point would not be a minimum"
        )


def _check_solver(solver: str) -> Any:
    import qpsolvers

    if not isinstance(solver, str) or solver not in qpsolvers.available_solvers:
        raise SolverError(
            f"solver: expected one of qpsolvers.available_solvers {qpsolvers.available_solvers}, "
            f"got {solver!r}"
        )
    return qpsolvers


def solve_kkt(
    dynamics: LinearDynamics | Sequence[LinearDynamics],
    constraints: LinearConstraints,
    Q: Any,
    R: Any,
    Qf: Any,
    x0: Any,
    *,
    N: Any = None,
    solver: str | None = None,
    solver_options: Mapping[str, Any] | None = None,
    rtol: float = DEFAULT_RTOL,
    tol: float = DEFAULT_FEASIBILITY_TOL,
) -> Trajectory:
    """Solve the full-horizon equality-constrained LQ problem in one sparse KKT system.

    Args:
        dynamics: one `LinearDynamics` or a list of T of them.
        constraints: the `LinearConstraints` (horizon T).
        Q: state weight (nx, nx) or a list of T of them, as in `ConstrainedLQR`.
        R: action weight (nu, nu) or a list of T of them.
        Qf: terminal weight (nx, nx); None: Q (the last one when per step).
        x0: initial state (nx,).
        N: optional state-action cross weight (nx, nu) or a list of T of them.
        solver: None for the built-in sparse KKT solve, or a name in
            `qpsolvers.available_solvers` to solve the same QP (independent rows) through
            `qpsolvers.solve_problem` as a second opinion.
        solver_options: keyword arguments for that backend (e.g. tolerances), passed to
            `qpsolvers.solve_problem`; only with `solver`.
        rtol: relative tolerance of the dependent-row detection.
        tol: relative tolerance on the violation of dropped rows (infeasibility test).

    Returns:
        `Trajectory(xs, us, cost)`; extras: "multipliers" (dict with "initial" (nx,),
        "dynamics" (T, nx), "stage" (list of T arrays), "terminal"), "dropped_rows" (list of
        (t, row) pairs; t = T is terminal), "kkt_residual" (inf-norm of the full KKT residual,
        all rows), "solver".

    Raises:
        InfeasibleError: inconsistent constraints; `residual` is the smallest reachable violation.
        SolverError: unknown `solver`, a failed backend, or a singular reduced KKT matrix.
        DimensionError, ModelError: bad inputs, as `ConstrainedLQR`.
    """
    if not isinstance(constraints, LinearConstraints):
        raise DimensionError(
            f"constraints: expected LinearConstraints, got {type(constraints).__name__}"
        )
    qp = _check_solver(solver) if solver is not None else None
    if solver_options is not None and not isinstance(solver_options, Mapping):
        raise ConfigError(
            f"solver_options: expected a mapping of keyword arguments, "
            f"got {type(solver_options).__name__}"
        )
    if solver_options and qp is None:
        raise SolverError("solver_options: given without solver=")
    rtol = _check_rtol(rtol)
    tol = check_number(
        "tol", tol, low=0.0, high=1.0, low_open=True, high_open=True, error=ConfigError
    )
    steps = constraints.check_dynamics(dynamics)
    T, nx, nu = constraints.horizon, constraints.nx, constraints.nu
    x0 = check_array("x0", x0, (nx,), copy=True)
    Qs, Rs, Ns, Qf_arr = _stage_weights(Q, R, N, Qf, T, nx, nu)
    lay = _Layout(T, nx, nu)
    W = _hessian(lay, Qs, Rs, Ns, Qf_arr)
    # Rank decisions and solves on equilibrated rows (same feasible set); multipliers and the
    # KKT residual are reported for the rows as given.
    eq = constraints.equilibrate()
    lc = eq.constraints
    A_dyn, b_dyn, G, bG, labels = _rows(lay, steps, lc, x0)
    A_full = sp.vstack([A_dyn, G], format="csc")  # every row: dynamics, then constraints
    if not _stage_costs_psd(Qs, Rs, Ns, Qf_arr):
        _check_reduced_hessian(W, A_full)

    G_scale = float(spla.norm(G, np.inf)) if G.nnz else 0.0
    fast = _well_conditioned_solve(W, A_full, b_dyn, bG, lay.n)
    if fast is not None:
        # Every row independent (well-conditioned KKT matrix): no dense rank test needed.
        keep = np.arange(G.shape[0])
        G_red = d_red = np.zeros(0)
    else:
        G_red, d_red = _condensed(lay, steps, lc, x0)
        keep = _independent_rows(G_red, G_scale, rtol)
    dropped = np.setdiff1d(np.arange(G.shape[0]), keep)

    A_keep = A_full if not dropped.size else sp.vstack([A_dyn, G[keep]], format="csc")
    b_keep = np.concatenate([b_dyn, bG[keep]])
    m = A_keep.shape[0]

    if qp is None:
        sol = fast if fast is not None else _kkt_solve(W, A_keep, b_keep, lay.n)
        z, lam_keep = sol[: lay.n], sol[lay.n :]
        used = "scipy.sparse.linalg.splu"
    else:
        P_qp: Any = sp.csc_matrix(2.0 * W)
        A_qp: Any = A_keep
        if solver not in getattr(qp, "sparse_solvers", ()):  # e.g. quadprog, daqp: dense only
            P_qp, A_qp = P_qp.toarray(), A_keep.toarray()
        problem = qp.Problem(P=P_qp, q=np.zeros(lay.n), A=A_qp, b=b_keep)
        try:
            solution = qp.solve_problem(problem, solver=solver, **dict(solver_options or {}))
        except Exception as exc:  # backends raise their own exception types
            raise SolverError(f"solver {solver!r} failed: {exc}") from exc
        if not solution.found or solution.x is None or solution.y is None:
            raise SolverError(f"solver {solver!r} found no solution (found={solution.found})")
        z = np.asarray(solution.x, dtype=np.float64)
        lam_keep = np.asarray(solution.y, dtype=np.float64)
        used = str(solver)

    # Infeasibility: the dropped rows must hold at the solution.
    if dropped.size:
        viol = G[dropped] @ z - bG[dropped]
        worst = float(np.linalg.norm(viol))
        scale = 1.0 + G_scale * float(np.linalg.norm(z, np.inf)) + float(np.linalg.norm(bG))
        if worst > tol * scale:
            residual = _min_violation(G_red, d_red, G_scale, rtol)
            bad = [labels[i] for i in dropped[np.abs(viol) > tol * scale]]
            if residual <= tol * scale:  # the rows can all hold: the backend was inaccurate
                raise SolverError(
                    f"solver {used!r}: its solution misses the rows (t, row) {bad[:5]} by "
                    f"{worst:.3g}, although they are consistent (smallest reachable violation "
                    f"{residual:.3g}): the backend is not accurate enough here"
                )
            raise InfeasibleError(
                f"constraints: inconsistent rows (t, row) {bad[:5]}; the smallest reachable "
                f"violation is {residual:.3g}",
                residual=residual,
            )

    lam_G = np.zeros(G.shape[0])
    lam_G[keep] = lam_keep[A_dyn.shape[0] : m]
    lam_dyn = lam_keep[: A_dyn.shape[0]]
    if not eq.identity:  # lambda' (w * (G z - b)) = (w * lambda)' (G z - b)
        weights = np.concatenate(eq.weights)
        lam_G *= weights
        G, bG = G.multiply(1.0 / weights[:, None]).tocsr(), bG / weights
        A_full = sp.vstack([A_dyn, G], format="csc")
    lam_full = np.concatenate([lam_dyn, lam_G])
    stationarity = 2.0 * (W @ z) + A_full.T @ lam_full
    primal = A_full @ z - np.concatenate([b_dyn, bG])
    kkt_residual = float(
        max(np.abs(stationarity).max(initial=0.0), np.abs(primal).max(initial=0.0))
    )
    if solver is None:  # the built-in solve: never return a point it did not solve for
        z_size = float(np.abs(z).max(initial=0.0))
        b_size = float(np.abs(np.concatenate([b_dyn, bG])).max(initial=0.0))
        primal_scale = 1.0 + float(abs(A_full).max()) * z_size + b_size
        relative = float(np.abs(primal).max(initial=0.0)) / primal_scale
        if not relative <= KKT_RESIDUAL_LIMIT:
            raise SolverError(
                f"solve_kkt: the KKT system is too ill-conditioned for float64 here (relative "
                f"residual {relative:.3g} of the dynamics and constraints, limit "
                f"{KKT_RESIDUAL_LIMIT:g}); weights of very different sizes (R and Q apart by "
                "1e10, say) do this: ConstrainedLQR solves the same problem stage by stage"
            )

    xs = np.vstack([z[lay.x(t)] for t in range(T + 1)])
    us = np.vstack([z[lay.u(t)] for t in range(T)]) if T else np.zeros((0, nu))
    stage: list[FloatArray] = []
    i = 0
    for t in range(T):
        c = constraints.count(t)
        stage.append(lam_G[i : i + c].copy())
        i += c
    multipliers = {
        "initial": lam_dyn[:nx].copy(),
        "dynamics": lam_dyn[nx:].reshape(T, nx).copy(),
        "stage": stage,
        "terminal": lam_G[i:].copy(),
    }
    extras = {
        "multipliers": multipliers,
        "dropped_rows": [labels[j] for j in dropped],
        "kkt_residual": kkt_residual,
        "solver": used,
    }
    cost = trajectory_cost(xs, us, Qs, Rs, Ns, Qf_arr)
    return Trajectory(xs=xs, us=us, cost=cost, extras=extras)


__all__ = ["solve_kkt"]
