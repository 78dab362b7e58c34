"""solve_kkt: optimality conditions, redundant and inconsistent rows, qpsolvers second opinion."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import qpsolvers
from hypothesis import given, settings
from hypothesis import strategies as st

from adrctl.errors import DimensionError, InfeasibleError, SolverError
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.solvers.kkt import solve_kkt
from adrctl.solvers.lqr import _stage_weights, trajectory_cost
from adrctl.solvers.validate import random_problem


def rel(a, b):
    return float(np.abs(a - b).max(initial=0.0) / max(1.0, float(np.abs(b).max(initial=0.0))))


def lagrangian_gradient(p, sol):
    """Gradient of L = J + lam'(A z - b) per block, written out from the documented convention."""
    lc = p.constraints
    T = lc.horizon
    Q, R, N, Qf = _stage_weights(p.Q, p.R, p.N, p.Qf, T, lc.nx, lc.nu)
    mult = sol.extras["multipliers"]
    lam_dyn, lam0 = mult["dynamics"], mult["initial"]
    xs, us = sol.xs, sol.us
    gx, gu = [], []
    for t in range(T + 1):
        g = lam0.copy() if t == 0 else lam_dyn[t - 1].copy()
        if t < T:
            g += 2 * Q[t] @ xs[t] + 2 * N[t] @ us[t] - p.dynamics[t].Fs.T @ lam_dyn[t]
            g += lc.Gs[t].T @ mult["stage"][t]
        else:
            g += 2 * Qf @ xs[T] + lc.GsT.T @ mult["terminal"]
        gx.append(g)
    for t in range(T):
        g = 2 * R[t] @ us[t] + 2 * N[t].T @ xs[t] - p.dynamics[t].Fa.T @ lam_dyn[t]
        gu.append(g + lc.Ga[t].T @ mult["stage"][t])
    return np.concatenate(gx + gu)


problems = st.builds(
    random_problem,
    st.integers(0, 2**32 - 1),
    nx=st.integers(1, 4),
    nu=st.integers(1, 3),
    horizon=st.integers(0, 7),
    redundant=st.booleans(),
    cross=st.booleans(),
    terminal=st.booleans(),
    time_varying=st.booleans(),
)


@settings(max_examples=40, deadline=None)
@given(problems)
def test_solution_meets_the_kkt_conditions_with_the_reported_multipliers(p):
    sol = solve_kkt(p.dynamics, p.constraints, p.Q, p.R, p.Qf, p.x0, N=p.N)
    scale = max(1.0, float(np.abs(sol.xs).max()), float(np.abs(sol.us).max(initial=0.0)))
    assert np.abs(lagrangian_gradient(p, sol)).max() <= 1e-8 * scale
    assert p.constraints.violation(sol.xs, sol.us).max(initial=0.0) <= 1e-9 * scale
    assert np.abs(sol.xs[0] - p.x0).max() == 0.0
    for t in range(p.constraints.horizon):
        np.testing.assert_allclose(
            sol.xs[t + 1], p.dynamics[t].step(sol.xs[t], sol.us[t]), rtol=0, atol=1e-10 * scale
        )
    assert sol.extras["kkt_residual"] <= 1e-8 * scale


@settings(max_examples=20, deadline=None)
@given(problems)
def test_optimum_is_no_worse_than_the_feasible_reference(p):
    sol = solve_kkt(p.dynamics, p.constraints, p.Q, p.R, p.Qf, p.x0, N=p.N)
    lc = p.constraints
    Q, R, N, Qf = _stage_weights(p.Q, p.R, p.N, p.Qf, lc.horizon, lc.nx, lc.nu)
    ref = trajectory_cost(p.xs_ref, p.us_ref, Q, R, N, Qf)
    assert sol.cost <= ref + 1e-9 * max(1.0, abs(ref))


def test_redundant_rows_are_dropped_and_do_not_change_the_solution():
    p = random_problem(21, nx=4, nu=3, horizon=6, redundant=False)
    lc = p.constraints
    Gs = [np.vstack([g, 2.0 * g]) for g in lc.Gs]
    Ga = [np.vstack([g, 2.0 * g]) for g in lc.Ga]
    g1 = [np.concatenate([g, 2.0 * g]) for g in lc.g1]
    lc2 = LinearConstraints(
        Gs, Ga, g1, np.vstack([lc.GsT, -lc.GsT]), np.concatenate([lc.g1T, -lc.g1T])
    )
    a = solve_kkt(p.dynamics, lc, p.Q, p.R, p.Qf, p.x0, N=p.N)
    b = solve_kkt(p.dynamics, lc2, p.Q, p.R, p.Qf, p.x0, N=p.N)
    assert rel(b.xs, a.xs) <= 1e-10 and rel(b.us, a.us) <= 1e-10
    rows = sum(lc.count(t) for t in range(lc.horizon + 1))
    assert len(b.extras["dropped_rows"]) >= rows  # every copy is dependent
    assert b.extras["kkt_residual"] <= 1e-9


def test_inconsistent_rows_raise_infeasible_with_the_least_squares_residual():
    nx, nu = 2, 1
    d = LinearDynamics(np.eye(nx), np.array([[1.0], [0.0]]))
    # u_1 = 1 and u_1 = 2 at the same stage: the closest is u_1 = 1.5, violation sqrt(0.5)
    Gs = [np.zeros((0, nx)), np.zeros((2, nx)), np.zeros((0, nx))]
    Ga = [np.zeros((0, nu)), np.array([[1.0], [1.0]]), np.zeros((0, nu))]
    g1 = [np.zeros(0), np.array([-1.0, -2.0]), np.zeros(0)]
    lc = LinearConstraints(Gs, Ga, g1)
    with pytest.raises(InfeasibleError, match="inconsistent") as exc:
        solve_kkt(d, lc, np.eye(nx), np.eye(nu), None, np.zeros(nx))
    assert exc.value.residual == pytest.approx(np.sqrt(0.5), rel=1e-12)


def test_unreachable_terminal_state_raises_infeasible_with_the_distance():
    T, nx, nu = 4, 2, 1
    d = LinearDynamics(np.eye(nx), np.array([[1.0], [0.0]]))
    none = [np.zeros((0, nx))] * T, [np.zeros((0, nu))] * T, [np.zeros(0)] * T
    # x_T[1] = 3 but x[1] never moves from x0[1] = 1
    lc = LinearConstraints(*none, GsT=np.array([[0.0, 1.0]]), g1T=np.array([-3.0]))
    with pytest.raises(InfeasibleError) as exc:
        solve_kkt(d, lc, np.eye(nx), np.eye(nu), np.eye(nx), np.array([0.0, 1.0]))
    assert exc.value.residual == pytest.approx(2.0, rel=1e-12)
    ok = solve_kkt(d, lc, np.eye(nx), np.eye(nu), np.eye(nx), np.array([0.0, 3.0]))
    assert ok.xs[-1][1] == pytest.approx(3.0)


@pytest.mark.parametrize(
    ("solver", "options"),
    [("clarabel", {}), ("proxqp", {"eps_abs": 1e-10, "eps_rel": 0.0})],
)
def test_qpsolvers_backend_agrees_with_the_sparse_kkt_solve(solver, options):
    if solver not in qpsolvers.available_solvers:
        pytest.fail(
            f"{solver} is a dependency (clarabel core, proxsuite dev) and must be installed"
        )
    p = random_problem(5, nx=3, nu=2, horizon=5)
    ours = solve_kkt(p.dynamics, p.constraints, p.Q, p.R, p.Qf, p.x0, N=p.N)
    theirs = solve_kkt(
        p.dynamics,
        p.constraints,
        p.Q,
        p.R,
        p.Qf,
        p.x0,
        N=p.N,
        solver=solver,
        solver_options=options,
    )
    assert theirs.extras["solver"] == solver
    assert rel(theirs.xs, ours.xs) <= 1e-6
    assert rel(theirs.us, ours.us) <= 1e-6
    assert theirs.cost == pytest.approx(ours.cost, rel=1e-6)
    lam, lam_ref = theirs.extras["multipliers"]["dynamics"], ours.extras["multipliers"]["dynamics"]
    assert rel(lam, lam_ref) <= 1e-5


def test_unknown_solver_lists_the_available_ones():
    p = random_problem(1, nx=2, nu=1, horizon=2)
    with pytest.raises(SolverError, match="available_solvers") as exc:
        solve_kkt(p.dynamics, p.constraints, p.Q, p.R, p.Qf, p.x0, solver="no-such-solver")
    assert qpsolvers.available_solvers[0] in str(exc.value)


def test_bad_inputs_name_the_argument():
    p = random_problem(1, nx=2, nu=1, horizon=2, time_varying=False)
    with pytest.raises(DimensionError, match=r"x0: expected shape \(2,\)"):
        solve_kkt(p.dynamics, p.constraints, p.Q, p.R, p.Qf, np.zeros(3))
    with pytest.raises(DimensionError, match="constraints"):
        solve_kkt(p.dynamics, "not constraints", p.Q, p.R, p.Qf, p.x0)
    with pytest.raises(DimensionError, match="Qf: expected finite"):
        solve_kkt(p.dynamics, p.constraints, p.Q, p.R, np.full((2, 2), np.nan), p.x0)


def test_singular_reduced_hessian_is_reported():
    T, nx, nu = 2, 1, 1
    d = LinearDynamics(np.eye(nx), np.eye(nu))
    none = [np.zeros((0, nx))] * T, [np.zeros((0, nu))] * T, [np.zeros(0)] * T
    lc = LinearConstraints(*none)
    with pytest.raises(SolverError, match="singular"):
        solve_kkt(d, lc, np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), np.ones(1))


def test_dense_only_qpsolvers_backend_gives_the_same_solution():
    import qpsolvers

    from adrctl.solvers.validate import random_problem

    if "quadprog" not in qpsolvers.available_solvers:
        pytest.fail("quadprog is a dev dependency and must be installed")
    p = random_problem(1)
    ref = solve_kkt(p.dynamics, p.constraints, p.Q, p.R, p.Qf, p.x0, N=p.N)
    dense = solve_kkt(p.dynamics, p.constraints, p.Q, p.R, p.Qf, p.x0, N=p.N, solver="quadprog")
    np.testing.assert_allclose(dense.us, ref.us, atol=1e-8)
    assert dense.extras["solver"] == "quadprog"


def test_a_cost_not_convex_on_the_constraints_null_space_is_refused_not_solved():
    from adrctl.errors import ModelError
    from adrctl.models import ConstraintSchedule, double_integrator

    m = double_integrator(2)
    lc = ConstraintSchedule(m, 10).add(m.x[2:4], at=[1, 2]).linearize()
    x0 = np.array([1.0, 2.0, 0.0, 0.0])
    with pytest.raises(ModelError, match="not positive definite on the null space"):
        solve_kkt(m.linearize(), lc, np.eye(4), -np.eye(2), None, x0)
    # an indefinite stage cost that the constraints make convex is still solved
    R = np.diag([1.0, -0.5])
    lc_fix = ConstraintSchedule(m, 3).add(m.u[1], at=[0, 1, 2]).linearize()
    sol = solve_kkt(m.linearize(), lc_fix, np.eye(4), R, None, x0)
    np.testing.assert_allclose(sol.us[:, 1], 0.0, atol=1e-12)


@settings(max_examples=20, deadline=None)
@given(problems, st.integers(0, 2**32 - 1))
def test_badly_scaled_rows_give_the_same_solution_and_multipliers_for_the_rows_as_given(p, seed):
    # Rows rescaled by 1e-6 ... 1e6 define the same problem: same optimum, and the multiplier
    # of a row multiplied by c is divided by c (the Lagrangian term is unchanged).
    rng = np.random.default_rng(seed)
    lc = p.constraints
    c = [10.0 ** rng.uniform(-6, 6, lc.count(t)) for t in range(lc.horizon + 1)]
    scaled = LinearConstraints(
        [w[:, None] * g for w, g in zip(c, lc.Gs, strict=False)],
        [w[:, None] * g for w, g in zip(c, lc.Ga, strict=False)],
        [w * g for w, g in zip(c, lc.g1, strict=False)],
        c[-1][:, None] * lc.GsT,
        c[-1] * lc.g1T,
        nx=lc.nx,
        nu=lc.nu,
    )
    base = solve_kkt(p.dynamics, lc, p.Q, p.R, p.Qf, p.x0, N=p.N)
    sol = solve_kkt(p.dynamics, scaled, p.Q, p.R, p.Qf, p.x0, N=p.N)
    assert rel(sol.us, base.us) <= 1e-7 and rel(sol.xs, base.xs) <= 1e-7
    if not base.extras["dropped_rows"] and not sol.extras["dropped_rows"]:  # unique multipliers
        for t in range(lc.horizon):
            lam, lam0 = (
                sol.extras["multipliers"]["stage"][t],
                base.extras["multipliers"]["stage"][t],
            )
            np.testing.assert_allclose(
                c[t] * lam, lam0, rtol=1e-6, atol=1e-6 * (1 + np.abs(lam0).max(initial=0))
            )
    # stationarity with the multipliers reported for the scaled rows, on the scaled rows
    grad = lagrangian_gradient(dataclasses.replace(p, constraints=scaled), sol)
    terms = max(1.0, float(np.abs(sol.xs).max()), float(np.abs(sol.us).max(initial=0.0)))
    assert np.abs(grad).max() <= 1e-8 * terms


def _terminal_lq() -> tuple[LinearDynamics, LinearConstraints, np.ndarray]:
    d = LinearDynamics(np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.0], [0.1]]))
    T = 3
    lc = LinearConstraints(
        [np.zeros((0, 2))] * T, [np.zeros((0, 1))] * T, [np.zeros(0)] * T,
        np.array([[1.0, 0.0]]), np.array([0.0]), nx=2, nu=1,
    )  # fmt: skip
    return d, lc, np.array([1.0, 0.0])


def test_weights_far_apart_are_solved_exactly_or_refused_never_returned_wrong():
    # R = 1e12 Q gave actions 14x off with states that broke the dynamics by 5.2 (only a
    # LinAlgWarning); the KKT matrix is now equilibrated and the result's residual checked
    from adrctl.solvers import ConstrainedLQR

    d, lc, x0 = _terminal_lq()
    Q = np.eye(2)
    for r in (1e4, 1e8):
        R = r * np.eye(1)
        ref = ConstrainedLQR(d, lc, Q, R).rollout(x0)
        got = solve_kkt(d, lc, Q, R, None, x0)
        scale = float(np.abs(ref.us).max())
        assert float(np.abs(got.us - ref.us).max()) <= 1e-10 * scale
    for r in (1e10, 1e12):
        with pytest.raises(SolverError, match="too ill-conditioned for float64"):
            solve_kkt(d, lc, Q, r * np.eye(1), None, x0)


def test_an_inaccurate_backend_is_a_solver_error_not_infeasible_rows():
    # osqp's default accuracy missed consistent rows by 1e-3 and was reported as
    # InfeasibleError ("inconsistent rows ... smallest reachable violation 6.93e-15")
    p = random_problem(0)
    try:
        out = solve_kkt(p.dynamics, p.constraints, p.Q, p.R, p.Qf, p.x0, solver="osqp")
    except SolverError as exc:
        assert "not accurate enough" in str(exc)
    else:
        assert out.extras["solver"] == "osqp"
