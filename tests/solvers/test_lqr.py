"""ConstrainedLQR against the full KKT solve, its invariants, its errors, and Riccati vs dlqr."""

from __future__ import annotations

import control
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from adrctl.errors import DimensionError, InfeasibleError, ModelError
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.solvers.kkt import solve_kkt
from adrctl.solvers.lqr import (
    ConstrainedLQR,
    _backward,
    _stage_weights,
    finite_horizon_lqr,
)
from adrctl.solvers.validate import Problem, random_problem


def rel(a, b):
    return float(np.abs(a - b).max(initial=0.0) / max(1.0, float(np.abs(b).max(initial=0.0))))


def solve_both(p: Problem):
    lqr = ConstrainedLQR(p.dynamics, p.constraints, p.Q, p.R, p.Qf, N=p.N)
    return lqr, lqr.rollout(p.x0), solve_kkt(p.dynamics, p.constraints, p.Q, p.R, p.Qf, p.x0, N=p.N)


def no_constraints(T, nx, nu):
    return LinearConstraints(
        [np.zeros((0, nx))] * T, [np.zeros((0, nu))] * T, [np.zeros(0)] * T, nx=nx, nu=nu
    )


problems = st.builds(
    random_problem,
    st.integers(0, 2**32 - 1),
    nx=st.integers(1, 5),
    nu=st.integers(1, 4),
    horizon=st.integers(0, 9),
    redundant=st.booleans(),
    cross=st.booleans(),
    affine=st.booleans(),
    terminal=st.booleans(),
    time_varying=st.booleans(),
)


@settings(max_examples=60, deadline=None)
@given(problems)
def test_constrained_lqr_matches_the_kkt_solution_on_random_feasible_problems(p):
    lqr, opt, ref = solve_both(p)
    assert rel(opt.xs, ref.xs) <= 1e-8
    assert rel(opt.us, ref.us) <= 1e-8
    assert abs(opt.cost - ref.cost) <= 1e-8 * max(1.0, abs(ref.cost))
    assert opt.extras["constraint_violation"].max(initial=0.0) <= 1e-8 * max(
        1.0, float(np.abs(opt.xs).max())
    )
    # the cost-to-go predicts the cost of the rollout (f1 included in S, s, c)
    assert abs(lqr.value(0, p.x0) - opt.cost) <= 1e-8 * max(1.0, abs(opt.cost))


@settings(max_examples=30, deadline=None)
@given(problems)
def test_cost_to_go_is_stored_symmetric_and_constraint_to_go_has_at_most_nx_plus_1_rows(p):
    lqr = ConstrainedLQR(p.dynamics, p.constraints, p.Q, p.R, p.Qf, N=p.N)
    for t in range(lqr.horizon + 1):
        assert np.array_equal(lqr.S[t], lqr.S[t].T)
        assert lqr.H[t].shape[0] <= lqr.nx + 1
        assert lqr.H[t].shape[0] == lqr.h[t].shape[0]


def test_constraint_to_go_stays_compressed_over_a_long_densely_constrained_horizon():
    p = random_problem(7, nx=3, nu=2, horizon=120, max_rows=3, time_varying=False)
    lqr, opt, ref = solve_both(p)
    assert max(H.shape[0] for H in lqr.H) <= p.constraints.nx + 1
    assert rel(opt.us, ref.us) <= 1e-8


def _published(p: Problem, R, N):
    """Rollout with the published free-part formula (no coupling through R)."""
    lc = p.constraints
    Qs, Rs, Ns, Qf = _stage_weights(p.Q, R, N, p.Qf, lc.horizon, lc.nx, lc.nu)
    result = _backward(p.dynamics, lc, Qs, Rs, Ns, Qf, 1e-10, method="riccati", couple_free=False)
    x, us = p.x0.copy(), []
    for t in range(lc.horizon):
        us.append(result.K[t] @ x + result.k[t])
        x = p.dynamics[t].step(x, us[-1])
    return np.array(us)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_published_free_part_fails_with_non_diagonal_R_where_the_corrected_one_agrees(seed):
    p = random_problem(seed, nx=4, nu=3, horizon=8, cross=False, time_varying=False)
    R = p.R
    assert np.abs(R - np.diag(np.diag(R))).max() > 1e-2  # genuinely non-diagonal
    ref = solve_kkt(p.dynamics, p.constraints, p.Q, R, p.Qf, p.x0)
    corrected = ConstrainedLQR(p.dynamics, p.constraints, p.Q, R, p.Qf).rollout(p.x0)
    assert rel(corrected.us, ref.us) <= 1e-8
    assert rel(_published(p, R, None), ref.us) > 1e-3
    # with R proportional to I both formulas are the optimum: the test isolates this one error
    R_iso = 0.7 * np.eye(3)
    ref_iso = solve_kkt(p.dynamics, p.constraints, p.Q, R_iso, p.Qf, p.x0)
    assert rel(_published(p, R_iso, None), ref_iso.us) <= 1e-8


def test_redundant_and_round_off_rows_do_not_change_the_feedback_on_feasible_states():
    p = random_problem(3, nx=4, nu=3, horizon=6, redundant=False, time_varying=False)
    lc = p.constraints
    rng = np.random.default_rng(0)
    Gs, Ga, g1 = list(lc.Gs), list(lc.Ga), list(lc.g1)
    for t in range(lc.horizon):
        if lc.count(t):
            w = rng.normal(size=lc.count(t))
            noise = 1e-14 * rng.normal()  # a dependent row, inconsistent only at round-off level
            Gs[t] = np.vstack([lc.Gs[t], w @ lc.Gs[t], lc.Gs[t][:1]])
            Ga[t] = np.vstack([lc.Ga[t], w @ lc.Ga[t], lc.Ga[t][:1]])
            g1[t] = np.concatenate([lc.g1[t], [w @ lc.g1[t] + noise], lc.g1[t][:1]])
    GsT = np.vstack([lc.GsT, 3.0 * lc.GsT])
    g1T = np.concatenate([lc.g1T, 3.0 * lc.g1T])
    lc2 = LinearConstraints(Gs, Ga, g1, GsT, g1T)
    a = ConstrainedLQR(p.dynamics, lc, p.Q, p.R, p.Qf)
    b = ConstrainedLQR(p.dynamics, lc2, p.Q, p.R, p.Qf)
    opt = a.rollout(p.x0)
    assert rel(b.rollout(p.x0).us, opt.us) <= 1e-10
    for t in range(lc.horizon):
        assert a.rank[t] == b.rank[t]
        assert a.H[t].shape == b.H[t].shape
        # K off the feasible set depends on row scaling (least squares); on it, it must not
        Y = scipy.linalg.null_space(a.H[t]) if a.H[t].shape[0] else np.eye(lc.nx)
        for _ in range(3):
            x = opt.xs[t] + Y @ rng.normal(size=Y.shape[1])
            assert np.abs(a.residual(t, x)).max(initial=0.0) <= 1e-12
            assert rel(b.action(t, x), a.action(t, x)) <= 1e-10


def test_affine_term_enters_the_cost_to_go():
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.0], [0.1]])
    d = LinearDynamics(A, B, np.array([0.5, -0.2]))
    T = 15
    lc = LinearConstraints(
        [np.zeros((0, 2))] * T, [np.zeros((0, 1))] * T, [np.zeros(0)] * T, np.eye(2), np.zeros(2)
    )
    lqr = ConstrainedLQR(d, lc, np.eye(2), np.eye(1) * 0.1, np.eye(2))
    x0 = np.array([1.0, 0.0])
    opt = lqr.rollout(x0)
    ref = solve_kkt(d, lc, np.eye(2), np.eye(1) * 0.1, np.eye(2), x0)
    assert np.abs(lqr.s[0]).max() > 1e-3  # a linear term exists only because of f1
    assert rel(opt.us, ref.us) <= 1e-8
    assert np.abs(opt.xs[-1]).max() <= 1e-10  # terminal constraint x_T = 0 met


def test_infeasible_start_raises_with_the_constraint_to_go_residual():
    T, nx, nu = 4, 2, 1
    d = LinearDynamics(np.eye(nx), np.array([[1.0], [0.0]]))
    # x_1[1] = 0.5 but x[1] cannot be moved by the action: requires x0[1] = 0.5
    Gs = [np.zeros((0, nx)), np.array([[0.0, 1.0]])] + [np.zeros((0, nx))] * (T - 2)
    Ga = [np.zeros((0, nu)), np.zeros((1, nu))] + [np.zeros((0, nu))] * (T - 2)
    g1 = [np.zeros(0), np.array([-0.5])] + [np.zeros(0)] * (T - 2)
    lqr = ConstrainedLQR(d, LinearConstraints(Gs, Ga, g1), np.eye(nx), np.eye(nu))
    assert lqr.rollout(np.array([3.0, 0.5])).extras["constraint_violation"].max() <= 1e-12
    with pytest.raises(InfeasibleError, match="x0") as exc:
        lqr.rollout(np.array([3.0, 2.0]))
    assert exc.value.residual == pytest.approx(1.5, rel=1e-12)


def test_action_is_the_affine_law_and_rollout_uses_it():
    p = random_problem(11, nx=3, nu=2, horizon=5)
    lqr = ConstrainedLQR(p.dynamics, p.constraints, p.Q, p.R, p.Qf, N=p.N)
    opt = lqr.rollout(p.x0)
    for t in range(lqr.horizon):
        np.testing.assert_allclose(lqr.action(t, opt.xs[t]), opt.us[t], rtol=0, atol=1e-12)
        np.testing.assert_allclose(
            lqr.action(t, opt.xs[t]), lqr.K[t] @ opt.xs[t] + lqr.k[t], rtol=0, atol=0
        )
    with pytest.raises(DimensionError, match="t: expected a time step"):
        lqr.action(lqr.horizon, p.x0)


def test_inputs_are_not_mutated():
    p = random_problem(5, nx=3, nu=2, horizon=4, time_varying=False)
    Q, R, N, x0 = p.Q.copy(), p.R.copy(), p.N.copy(), p.x0.copy()
    lqr = ConstrainedLQR(p.dynamics, p.constraints, Q, R, p.Qf, N=N)
    lqr.rollout(x0)
    solve_kkt(p.dynamics, p.constraints, Q, R, p.Qf, x0, N=N)
    assert np.array_equal(Q, p.Q) and np.array_equal(R, p.R)
    assert np.array_equal(N, p.N) and np.array_equal(x0, p.x0)


def test_bad_inputs_raise_typed_errors_naming_the_argument():
    p = random_problem(2, nx=3, nu=2, horizon=4, time_varying=False)
    dyn, lc = p.dynamics, p.constraints
    bad_Q = p.Q.copy()
    bad_Q[0, 1] += 1.0
    with pytest.raises(ModelError, match="Q: expected a symmetric matrix"):
        ConstrainedLQR(dyn, lc, bad_Q, p.R)
    nan_R = p.R.copy()
    nan_R[1, 1] = np.nan
    with pytest.raises(DimensionError, match="R: expected finite values"):
        ConstrainedLQR(dyn, lc, p.Q, nan_R)
    with pytest.raises(DimensionError, match=r"N: expected shape \(3, 2\)"):
        ConstrainedLQR(dyn, lc, p.Q, p.R, N=np.zeros((2, 3)))
    with pytest.raises(DimensionError, match=r"Q: expected shape \(4, 3, 3\)"):
        ConstrainedLQR(dyn, lc, [p.Q] * 3, p.R)
    with pytest.raises(DimensionError, match="Qf"):
        ConstrainedLQR(dyn, lc, p.Q, p.R, np.eye(2))
    with pytest.raises(DimensionError, match="dynamics"):
        ConstrainedLQR(dyn[:2], lc, p.Q, p.R)
    with pytest.raises(DimensionError, match="x0: expected shape"):
        ConstrainedLQR(dyn, lc, p.Q, p.R).rollout(np.zeros(2))


def test_R_not_positive_definite_on_the_free_subspace_is_rejected():
    T, nx, nu = 3, 2, 2
    d = LinearDynamics(np.eye(nx), np.eye(nx))
    lc = no_constraints(T, nx, nu)
    R = np.diag([1.0, -1.0])
    with pytest.raises(ModelError, match="free subspace"):
        ConstrainedLQR(d, lc, np.zeros((nx, nx)), R, np.zeros((nx, nx)))
    # the same indefinite R is fine when the constraint fixes the bad direction u[1] = 0
    Ga = [np.array([[0.0, 1.0]])] * T
    fixed = LinearConstraints([np.zeros((1, nx))] * T, Ga, [np.zeros(1)] * T)
    lqr = ConstrainedLQR(d, fixed, np.eye(nx), R)
    assert all(np.abs(lqr.K[t][1]).max() <= 1e-12 for t in range(T))


def test_unconstrained_riccati_gain_converges_to_dlqr_with_its_sign():
    rng = np.random.default_rng(4)
    nx, nu = 4, 2
    A = rng.normal(size=(nx, nx))
    B = rng.normal(size=(nx, nu))
    L = rng.normal(size=(nx + nu, nx + nu))
    M = L @ L.T + 0.1 * np.eye(nx + nu)
    Q, R, N = M[:nx, :nx], M[nx:, nx:], M[:nx, nx:]
    K_dlqr, S_dlqr, _ = control.dlqr(A, B, Q, R, N)
    res = finite_horizon_lqr(LinearDynamics(A, B), Q, R, np.zeros((nx, nx)), horizon=300, N=N)
    np.testing.assert_allclose(res.K[0], -K_dlqr, rtol=0, atol=1e-8)
    np.testing.assert_allclose(res.S[0], S_dlqr, rtol=1e-8, atol=1e-8)
    # short horizons differ: the test is not vacuous
    short = finite_horizon_lqr(LinearDynamics(A, B), Q, R, np.zeros((nx, nx)), horizon=1, N=N)
    assert np.abs(short.K[0] + K_dlqr).max() > 1e-3
    # ConstrainedLQR without constraints is the same recursion
    T = 40
    lqr = ConstrainedLQR(LinearDynamics(A, B), no_constraints(T, nx, nu), Q, R, S_dlqr, N=N)
    for t in range(T):
        np.testing.assert_allclose(lqr.K[t], -K_dlqr, rtol=0, atol=1e-8)


def test_riccati_with_affine_dynamics_matches_the_kkt_solution():
    p = random_problem(9, nx=3, nu=2, horizon=7, terminal=False, time_varying=True)
    T = p.constraints.horizon
    res = finite_horizon_lqr(p.dynamics, p.Q, p.R, p.Qf, horizon=T, N=p.N)
    x, us = p.x0.copy(), []
    for t in range(T):
        us.append(res.K[t] @ x + res.k[t])
        x = p.dynamics[t].step(x, us[-1])
    lc = no_constraints(T, 3, 2)
    ref = solve_kkt(p.dynamics, lc, p.Q, p.R, p.Qf, p.x0, N=p.N)
    assert rel(np.array(us), ref.us) <= 1e-8
    value = p.x0 @ res.S[0] @ p.x0 + 2 * res.s[0] @ p.x0 + res.c[0]
    assert value == pytest.approx(ref.cost, rel=1e-9)


@settings(max_examples=25, deadline=None)
@given(problems)
def test_square_root_and_plain_riccati_forms_give_the_same_gains(p):
    a = ConstrainedLQR(p.dynamics, p.constraints, p.Q, p.R, p.Qf, N=p.N, method="sqrt")
    b = ConstrainedLQR(p.dynamics, p.constraints, p.Q, p.R, p.Qf, N=p.N, method="riccati")
    assert (a.method, b.method) == ("sqrt", "riccati")
    ua, ub = a.rollout(p.x0).us, b.rollout(p.x0).us
    assert rel(ua, ub) <= 1e-7
    for t in range(a.horizon + 1):
        assert rel(a.S[t], b.S[t]) <= 1e-6


def test_square_root_form_keeps_its_digits_on_a_stiff_problem():
    # near-singular action rows at t=7 make the cost-to-go curvature reach 1e8 at t=5
    p = random_problem(239, nx=5, nu=2, horizon=8, redundant=False, cross=False, terminal=False)
    lqr, opt, ref = solve_both(p)
    assert lqr.method == "sqrt"
    assert max(np.linalg.norm(S, 2) for S in lqr.S) > 1e6  # the stiffness is real
    assert rel(opt.us, ref.us) <= 1e-10
    assert rel(opt.xs, ref.xs) <= 1e-10
    # the cost-to-go on the optimal path is the remaining cost
    T = lqr.horizon
    tail = float(ref.xs[T] @ lqr.Qf @ ref.xs[T])
    for t in range(T, -1, -1):
        if t < T:
            x, u = ref.xs[t], ref.us[t]
            tail += float(x @ lqr.Q[t] @ x + u @ lqr.R[t] @ u + 2 * x @ lqr.N[t] @ u)
        assert lqr.value(t, ref.xs[t]) == pytest.approx(tail, rel=1e-10)


def test_indefinite_stage_weight_falls_back_to_the_plain_form():
    T, nx, nu = 3, 2, 2
    d = LinearDynamics(np.eye(nx), np.eye(nx))
    Ga = [np.array([[0.0, 1.0]])] * T
    lc = LinearConstraints([np.zeros((1, nx))] * T, Ga, [np.zeros(1)] * T)
    R = np.diag([1.0, -1.0])  # negative only where the constraint fixes u[1] = 0
    assert ConstrainedLQR(d, lc, np.eye(nx), R).method == "riccati"
    with pytest.raises(ModelError, match="not positive semidefinite"):
        ConstrainedLQR(d, lc, np.eye(nx), R, method="sqrt")
    with pytest.raises(DimensionError, match="method"):
        ConstrainedLQR(d, lc, np.eye(nx), np.eye(nu), method="qr")


@pytest.mark.parametrize("theta", [0.3, 0.7, 1.1, 0.123])
def test_round_off_coupling_to_an_unreachable_constraint_is_not_a_constraint(theta):
    # x stays on the line spanned by (cos, sin); the terminal row asks for exactly that, so
    # H' Fa, H' Fs and H' f1 are zero in exact arithmetic and ~1e-17 in floating point
    c, s = np.cos(theta), np.sin(theta)
    Fa = np.array([[c], [s]])
    d = LinearDynamics(Fa @ np.array([[1.0, 2.0]]), Fa, 0.5 * Fa[:, 0])
    empty = [np.zeros((0, 2))], [np.zeros((0, 1))], [np.zeros(0)]
    lc = LinearConstraints(*empty, np.array([[s, -c]]), np.zeros(1))
    x0 = np.array([0.3, -0.2])
    lqr = ConstrainedLQR(d, lc, np.eye(2), np.eye(1), np.eye(2))
    free = finite_horizon_lqr(d, np.eye(2), np.eye(1), np.eye(2), horizon=1)
    assert lqr.rank == [0]
    np.testing.assert_allclose(lqr.rollout(x0).us[0], free.K[0] @ x0 + free.k[0], atol=1e-12)
    ref = solve_kkt(d, lc, np.eye(2), np.eye(1), np.eye(2), x0)
    assert rel(lqr.rollout(x0).us, ref.us) <= 1e-12
