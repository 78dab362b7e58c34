"""ADRPlan: exact constraint satisfaction, projection, least squares, pass-through, numerics."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from adrctl.errors import DimensionError
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.solvers.adr import ADRPlan

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SEEDS = st.integers(0, 2**32 - 1)
SCALES = st.sampled_from([1e-3, 1.0, 1e3])


def corrected_rollout(plan, steps, x0, actions, t0=0):
    """Independent loop: correct each action with the plan, step the dynamics."""
    xs = [np.asarray(x0, dtype=float)]
    us = []
    for k, d in enumerate(steps):
        u = plan.correct(t0 + k, xs[-1], actions[k])
        us.append(u)
        xs.append(d.Fs @ xs[-1] + d.Fa @ u + d.f1)
    return np.array(xs), np.array(us).reshape(len(steps), plan.nu)


def term_sizes(lc, steps, xs, us):
    """Per stage (and terminal) 1 + the size of the terms of `Gs x + Ga a + g1`.

    The terms are measured as ||Gs|| s_x + ||Ga|| ||a|| + ||g1||, where s_x is the size of x_t
    or of the terms Fs x_{t-1}, Fa a_{t-1}, f1 that produced it: a corrected closed loop may
    pass through large states, and x_t cannot be more accurate than the round-off of its own
    update.
    """

    def state_size(t):
        if t == 0:
            return np.linalg.norm(xs[0])
        d = steps[t - 1]
        produced = (
            np.linalg.norm(d.Fs, 2) * np.linalg.norm(xs[t - 1])
            + np.linalg.norm(d.Fa, 2) * np.linalg.norm(us[t - 1])
            + np.linalg.norm(d.f1)
        )
        return max(np.linalg.norm(xs[t]), produced)

    T = lc.horizon
    sizes = [
        1.0
        + np.linalg.norm(lc.Gs[t]) * state_size(t)
        + np.linalg.norm(lc.Ga[t]) * np.linalg.norm(us[t])
        + np.linalg.norm(lc.g1[t])
        for t in range(T)
    ]
    sizes.append(1.0 + np.linalg.norm(lc.GsT) * state_size(T) + np.linalg.norm(lc.g1T))
    return np.array(sizes)


def relative_violations(lc, steps, xs, us):
    """Per stage (and terminal) ||residual|| / `term_sizes`."""
    return lc.violation(xs, us) / term_sizes(lc, steps, xs, us)


def stage_scale(plan, k, x, a):
    return (
        1.0
        + np.linalg.norm(plan.Na[k]) * np.linalg.norm(a)
        + np.linalg.norm(plan.Ns[k]) * np.linalg.norm(x)
        + np.linalg.norm(plan.n1[k])
    )


def least_norm_step(Na, rhs):
    """Minimum-norm least-squares d of Na d = rhs (independent of ADRPlan's SVD)."""
    if Na.shape[0] == 0:
        return np.zeros(Na.shape[1])
    return scipy.linalg.lstsq(Na, rhs, cond=1e-11)[0]


# ---------------------------------------------------------------- a. exact satisfaction


@SETTINGS
@given(data=st.data())
def test_corrected_rollouts_from_a_feasible_start_meet_every_constraint(data, linear_problems):
    problem = data.draw(linear_problems())
    rng = np.random.default_rng(data.draw(SEEDS))
    scale = data.draw(SCALES)
    plan = ADRPlan(problem.dynamics, problem.constraints)
    assert plan.feasible(problem.x0)
    actions = scale * rng.standard_normal((problem.horizon, problem.nu))
    xs, us = corrected_rollout(plan, problem.steps, problem.x0, actions)
    violations = relative_violations(problem.constraints, problem.steps, xs, us)
    assert violations.max() <= 1e-9, (problem.options, violations)
    assert max(H.shape[0] for H in plan.H) <= problem.nx + 1


def test_a_weak_but_real_direction_of_na_is_corrected_with_the_default_rtol(problem_tools):
    """Found by a non-derandomised run of the test above: redundant rows, nx = 8, nu = 3,
    T = 35, policy actions of size 1e3. Stage 1's `Na` has a direction at 6e-11 of its largest
    singular value; the 0.1 default `rtol = 1e-10` counted it as free, and the policy's
    component along it left a residual of 4.9e-9 of the later rows' size. The default 1e-12
    keeps it and meets every row to round-off."""
    tools = problem_tools
    rng = np.random.default_rng(4264723)  # the builder of `linear_problems`, step by step
    d = tools.random_dynamics(rng, 8, 3, affine=True, fa_rank=None, norm=None, orthogonal=False)
    x0 = rng.standard_normal(8)
    us = rng.standard_normal((35, 3))
    xs = tools.rollout_open_loop([d] * 35, x0, us)
    lc = tools.constraints_along(
        rng, xs, us, kind="any", density=1.0, redundant=True, ga_rank_deficient=False,
        terminal=False, contradictory=False,
    )  # fmt: skip
    actions = 1000.0 * np.random.default_rng(0).standard_normal((35, 3))
    plan, old = ADRPlan(d, lc), ADRPlan(d, lc, rtol=1e-10)
    s = np.linalg.svd(plan.Na[1], compute_uv=False)
    assert 1e-12 < s[-1] / s[0] < 1e-10  # the direction between the two rules
    assert (plan.rank[1], old.rank[1]) == (3, 2)
    for p, bound in ((plan, 1e-12), (old, None)):
        xs_c, us_c = corrected_rollout(p, [d] * 35, x0, actions)
        worst = relative_violations(lc, [d] * 35, xs_c, us_c).max()
        if bound is None:
            assert worst > 1e-9  # what the old rule left
        else:
            assert worst <= bound


def test_rollout_method_matches_the_manual_loop_and_reports_the_correction(problem_tools):
    rng = np.random.default_rng(7)
    d = problem_tools.random_dynamics(rng, 4, 2)
    x0 = rng.standard_normal(4)
    us_ref = rng.standard_normal((10, 2))
    xs_ref = problem_tools.rollout_open_loop([d] * 10, x0, us_ref)
    lc = problem_tools.constraints_along(rng, xs_ref, us_ref, kind="mixed", density=0.6)
    plan = ADRPlan(d, lc)
    actions = rng.standard_normal((10, 2))
    traj = plan.rollout(x0, actions)
    xs, us = corrected_rollout(plan, [d] * 10, x0, actions)
    np.testing.assert_allclose(traj.xs, xs, rtol=0, atol=1e-12)
    np.testing.assert_allclose(traj.us, us, rtol=0, atol=1e-12)
    assert traj.cost == pytest.approx(float(np.sum((us - actions) ** 2)), rel=1e-12)
    assert traj.extras["violation"].max() <= 1e-10
    np.testing.assert_array_equal(traj.extras["policy_actions"], actions)


# ---------------------------------------------------------------- b, c. projection


@SETTINGS
@given(data=st.data())
def test_correction_is_idempotent(data, linear_problems):
    problem = data.draw(linear_problems())
    rng = np.random.default_rng(data.draw(SEEDS))
    scale = data.draw(SCALES)
    plan = ADRPlan(problem.dynamics, problem.constraints)
    for k in range(problem.horizon):
        x = rng.standard_normal(problem.nx) * rng.choice([1e-2, 1.0, 10.0])
        a = scale * rng.standard_normal(problem.nu)
        once = plan.correct(k, x, a)
        twice = plan.correct(k, x, once)
        m = plan.affine_map(k)
        terms = np.linalg.norm(m.K) * np.linalg.norm(x) + np.linalg.norm(m.k)
        tol = 1e-10 * (1 + np.linalg.norm(once) + np.linalg.norm(a) + terms)
        assert np.linalg.norm(twice - once) <= tol


@SETTINGS
@given(data=st.data())
def test_correction_is_the_euclidean_projection_onto_the_stacked_constraints(data, linear_problems):
    problem = data.draw(linear_problems())
    rng = np.random.default_rng(data.draw(SEEDS))
    scale = data.draw(SCALES)
    plan = ADRPlan(problem.dynamics, problem.constraints)
    actions = scale * rng.standard_normal((problem.horizon, problem.nu))
    xs, _ = corrected_rollout(plan, problem.steps, problem.x0, actions)
    for k in range(problem.horizon):
        x = xs[k]  # feasible: reached by the corrected rollout from a feasible x0
        b = scale * rng.standard_normal(problem.nu)
        a_hat = plan.correct(k, x, b)
        Na, Ns, n1 = plan.Na[k], plan.Ns[k], plan.n1[k]
        reference = b - least_norm_step(Na, Na @ b + Ns @ x + n1)
        V = np.hstack([plan.P[k], plan.Z[k]])
        np.testing.assert_allclose(V.T @ V, np.eye(problem.nu), atol=1e-12)
        np.testing.assert_allclose(
            Na @ plan.P[k], plan.U[k] * plan.S[k], atol=1e-12 * (1 + np.linalg.norm(Na))
        )
        sc = stage_scale(plan, k, x, a_hat)
        assert np.linalg.norm(Na @ a_hat + Ns @ x + n1) <= 1e-9 * sc
        assert np.linalg.norm(a_hat - reference) <= 1e-7 * (1 + np.linalg.norm(b) + sc)


@SETTINGS
@given(data=st.data())
def test_rescaling_constraint_rows_does_not_change_feasible_corrections(data, linear_problems):
    # Rank and compression decisions are relative: rows scaled by 1e-3..1e3 per stage define the
    # same feasible sets, so the corrected actions along a feasible rollout must not change.
    # (Orthogonal Fs: with contracting dynamics, far-ahead rows shrink towards the rtol margin,
    # where a rank decision, and with it the action, legitimately depends on the scaling.)
    problem = data.draw(linear_problems(orthogonal_fs=True))
    rng = np.random.default_rng(data.draw(SEEDS))
    lc = problem.constraints
    scales = 10.0 ** rng.uniform(-3, 3, lc.horizon + 1)
    scaled = LinearConstraints(
        [c * g for c, g in zip(scales, lc.Gs, strict=False)],
        [c * g for c, g in zip(scales, lc.Ga, strict=False)],
        [c * g for c, g in zip(scales, lc.g1, strict=False)],
        scales[-1] * lc.GsT,
        scales[-1] * lc.g1T,
        nx=lc.nx,
        nu=lc.nu,
    )
    plan, plan_scaled = ADRPlan(problem.dynamics, lc), ADRPlan(problem.dynamics, scaled)
    assert plan_scaled.rank == plan.rank
    actions = 10 * rng.standard_normal((problem.horizon, problem.nu))
    xs, us = corrected_rollout(plan, problem.steps, problem.x0, actions)
    for k in range(problem.horizon):
        other = plan_scaled.correct(k, xs[k], actions[k])
        m = plan.affine_map(k)  # corrected closed loops may grow: compare with the terms' size
        terms = np.linalg.norm(m.K) * np.linalg.norm(xs[k]) + np.linalg.norm(m.k)
        assert np.linalg.norm(other - us[k]) <= 1e-7 * (1 + np.linalg.norm(actions[k]) + terms)


# ---------------------------------------------------------------- d. infeasible stacks


@SETTINGS
@given(data=st.data())
def test_infeasible_stacks_leave_exactly_the_least_squares_residual(data, linear_problems):
    problem = data.draw(linear_problems(contradictory=st.booleans()))
    rng = np.random.default_rng(data.draw(SEEDS))
    plan = ADRPlan(problem.dynamics, problem.constraints)
    if not problem.feasible:
        assert plan.infeasibility(problem.x0) > 1e-6
        assert not plan.feasible(problem.x0)
    for k in range(problem.horizon):
        x = problem.x0 if k == 0 else 3.0 * rng.standard_normal(problem.nx)
        a = 10.0 * rng.standard_normal(problem.nu)
        a_hat = plan.correct(k, x, a)  # never raises for infeasibility
        Na, Ns, n1 = plan.Na[k], plan.Ns[k], plan.n1[k]
        found = np.linalg.norm(Na @ a_hat + Ns @ x + n1)
        best = np.linalg.norm(Na @ least_norm_step(Na, -(Ns @ x + n1)) + Ns @ x + n1)
        tol = 1e-9 * stage_scale(plan, k, x, a_hat)
        assert abs(found - best) <= tol
        assert abs(plan.expected_residual(k, x) - best) <= tol
        np.testing.assert_allclose(plan.stage_residual(k, x, a_hat), Na @ a_hat + Ns @ x + n1)
    assert plan.infeasibility(problem.x0) == pytest.approx(plan.expected_residual(0, problem.x0))


@SETTINGS
@given(data=st.data())
def test_corrected_rollouts_attain_the_least_squares_total_from_any_start(data, linear_problems):
    # ||H_0 x0 + h_0|| is the least-squares optimum over whole action sequences; any policy's
    # corrected rollout attains it (free directions do not change the residual).
    problem = data.draw(linear_problems(contradictory=st.booleans()))
    rng = np.random.default_rng(data.draw(SEEDS))
    plan = ADRPlan(problem.dynamics, problem.constraints)
    x0 = problem.x0 + data.draw(st.sampled_from([0.0, 1.0])) * rng.standard_normal(problem.nx)
    actions = 10 * rng.standard_normal((problem.horizon, problem.nu))
    xs, us = corrected_rollout(plan, problem.steps, x0, actions)
    # Least squares of the equilibrated rows (the rows as given unless one is tiny).
    rows = problem.constraints.equilibrate().constraints
    total = np.linalg.norm(rows.violation(xs, us))
    scale = term_sizes(rows, problem.steps, xs, us).max()
    assert abs(total - plan.infeasibility(x0)) <= 1e-9 * scale


def test_contradictory_action_rows_give_the_midpoint_and_report_the_residual():
    # a = 0 and a = 1 at once: the least-squares action is 1/2, residual 1/sqrt(2).
    lc = LinearConstraints([np.zeros((2, 1))], [np.array([[1.0], [1.0]])], [np.array([0.0, -1.0])])
    plan = ADRPlan(LinearDynamics(np.eye(1), np.eye(1)), lc)
    x = np.array([3.0])
    np.testing.assert_allclose(plan.correct(0, x, np.array([7.0])), [0.5], atol=1e-15)
    assert plan.infeasibility(x) == pytest.approx(2**-0.5, rel=1e-14)
    assert not plan.feasible(x)


# ---------------------------------------------------------------- e. pass-through


def assert_bit_identical(out, a):
    expected = np.array(a, dtype=np.float64)
    assert out is not a
    assert out.dtype == np.float64
    assert out.shape == expected.shape
    assert out.tobytes() == expected.tobytes()
    assert not np.shares_memory(out, np.asarray(a))


@SETTINGS
@given(data=st.data())
def test_rank_zero_stages_pass_actions_through_bit_identically(data, linear_problems):
    problem = data.draw(linear_problems(density=st.sampled_from([0.0, 0.2, 0.5])))
    rng = np.random.default_rng(data.draw(SEEDS))
    plan = ADRPlan(problem.dynamics, problem.constraints)
    x = rng.standard_normal(problem.nx)
    for k in range(problem.horizon):
        a = rng.standard_normal(problem.nu) * 1e3
        assert plan.constrained(k) == (plan.rank[k] > 0)
        if plan.rank[k] == 0:
            assert_bit_identical(plan.correct(k, x, a), a)
            a32 = a.astype(np.float32)
            assert_bit_identical(plan.correct(k, x, a32), a32)
            assert_bit_identical(plan.correct_batch(k, x[None], a[None]), a[None])


def test_stages_after_the_last_constraint_and_outside_the_plan_are_untouched():
    rng = np.random.default_rng(3)
    nx, nu, T = 3, 2, 6
    Gs = [np.zeros((0, nx))] * T
    Ga = [np.zeros((0, nu))] * T
    g1 = [np.zeros(0)] * T
    Gs[2], Ga[2], g1[2] = rng.standard_normal((1, nx)), rng.standard_normal((1, nu)), np.ones(1)
    d = LinearDynamics(0.5 * np.eye(nx), rng.standard_normal((nx, nu)), rng.standard_normal(nx))
    plan = ADRPlan(d, LinearConstraints(Gs, Ga, g1), t0=4)
    x, a = rng.standard_normal(nx), rng.standard_normal(nu)
    assert plan.rank[2] == 1 and plan.rank[3:] == [0, 0, 0]
    for t in [-5, 0, 3, 4 + 3, 4 + 4, 4 + 5, 4 + T, 4 + T + 100]:
        assert_bit_identical(plan.correct(t, x, a), a)
        assert not plan.constrained(t)
    assert not np.array_equal(plan.correct(4 + 2, x, a), a)
    assert plan.expected_residual(100, x) == 0.0


# ---------------------------------------------------------------- f. paper Fig. 2


def test_paper_fig2_free_direction_is_the_diagonal():
    # constraint u_x = u_y on a 2-D velocity action: Ga = [1, -1]
    lc = LinearConstraints([np.zeros((1, 2))], [np.array([[1.0, -1.0]])], [np.zeros(1)])
    plan = ADRPlan(LinearDynamics(np.eye(2), np.eye(2)), lc)
    assert plan.rank == [1]
    Z = plan.Z[0][:, 0]
    np.testing.assert_allclose(np.abs(Z), [2**-0.5, 2**-0.5], atol=1e-15)
    assert Z[0] * Z[1] > 0
    np.testing.assert_allclose(np.abs(plan.P[0][:, 0]), [2**-0.5, 2**-0.5], atol=1e-15)
    assert plan.P[0][0, 0] * plan.P[0][1, 0] < 0
    np.testing.assert_allclose(plan.correct(0, np.zeros(2), [1.0, 0.0]), [0.5, 0.5], atol=1e-15)
    np.testing.assert_allclose(plan.correct(0, np.zeros(2), [2.0, 2.0]), [2.0, 2.0], atol=1e-15)
    np.testing.assert_allclose(plan.S[0], [2**0.5], rtol=1e-15)


# ---------------------------------------------------------------- sudden constraints


def test_sudden_constraints_leave_earlier_stages_untouched_and_hold_later(problem_tools):
    rng = np.random.default_rng(11)
    nx, nu, t0, T = 4, 3, 7, 12
    d = problem_tools.random_dynamics(rng, nx, nu)
    x = rng.standard_normal(nx)
    for _ in range(t0):  # free exploration before the constraint signal arrives
        x = d.step(x, rng.standard_normal(nu))
    us_ref = rng.standard_normal((T, nu))  # constraints built from the current state
    xs_ref = problem_tools.rollout_open_loop([d] * T, x, us_ref)
    lc = problem_tools.constraints_along(rng, xs_ref, us_ref, kind="any", density=0.7)
    plan = ADRPlan(d, lc, t0=t0)
    shifted = ADRPlan(d, lc)
    assert plan.feasible(x)
    earlier = rng.standard_normal(nu)
    assert_bit_identical(plan.correct(t0 - 1, x, earlier), earlier)
    assert_bit_identical(plan.correct(0, x, earlier), earlier)
    actions = 100 * rng.standard_normal((T, nu))
    xs, us = corrected_rollout(plan, [d] * T, x, actions, t0=t0)
    assert relative_violations(lc, [d] * T, xs, us).max() <= 1e-9
    for k in range(T):
        np.testing.assert_array_equal(
            plan.correct(t0 + k, xs[k], actions[k]), shifted.correct(k, xs[k], actions[k])
        )
    assert plan.expected_residual(t0 + T, xs[T]) <= 1e-9 * (1 + np.linalg.norm(xs[T]))
    late = rng.standard_normal(nu)
    assert_bit_identical(plan.correct(t0 + T, xs[T], late), late)


# ---------------------------------------------------------------- compression


def uncompressed_recursion(steps, lc, atol=1e-9):
    """Algorithm 1 as printed: no row compression, pinv of Na P.

    Its rank rule is a plain absolute threshold (the random problems are O(1)-scaled): the
    uncompressed rows keep round-off of 1e-17 that a relative rule would count as rank.
    """
    H, h = lc.GsT, lc.g1T
    T = lc.horizon
    out_H, out_h, maps = [None] * (T + 1), [None] * (T + 1), [None] * T
    out_H[T], out_h[T] = H, h
    for t in range(T - 1, -1, -1):
        d = steps[t]
        Na = np.vstack([lc.Ga[t], H @ d.Fa])
        Ns = np.vstack([lc.Gs[t], H @ d.Fs])
        n1 = np.concatenate([lc.g1[t], H @ d.f1 + h])
        if Na.shape[0]:
            _, sig, Vt = np.linalg.svd(Na)
            r = int(np.sum(sig > atol * max(1.0, sig[0])))
        else:
            r, Vt = 0, np.eye(lc.nu)
        P, Z = Vt[:r].T, Vt[r:].T
        NaP_pinv = np.linalg.pinv(Na @ P) if r else np.zeros((0, Na.shape[0]))
        proj = np.eye(Na.shape[0]) - (Na @ P) @ NaP_pinv
        H, h = proj @ Ns, proj @ n1
        out_H[t], out_h[t] = H, h
        maps[t] = (P, Z, NaP_pinv, Ns, n1, r)
    return out_H, out_h, maps


@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_compression_preserves_the_constraint_to_go_norm_and_the_actions(data, linear_problems):
    problem = data.draw(
        linear_problems(
            nx=st.integers(1, 4),
            nu=st.integers(1, 4),
            horizon=st.integers(1, 8),
            density=st.sampled_from([1.0, 0.5]),
        )
    )
    rng = np.random.default_rng(data.draw(SEEDS))
    plan = ADRPlan(problem.dynamics, problem.constraints)
    # The plan's metric: the rows as equilibrated (the rows as given unless one is tiny).
    rows = problem.constraints.equilibrate().constraints
    H_full, h_full, maps = uncompressed_recursion(problem.steps, rows)
    for k in range(problem.horizon + 1):
        assert plan.H[k].shape[0] <= problem.nx + 1
        assert plan.H[k].shape[0] <= max(1, H_full[k].shape[0])
        for _ in range(3):
            x = 2.0 * rng.standard_normal(problem.nx)
            full = np.linalg.norm(H_full[k] @ x + h_full[k])
            compressed = np.linalg.norm(plan.H[k] @ x + plan.h[k])
            scale = 1 + np.linalg.norm(H_full[k]) * np.linalg.norm(x) + np.linalg.norm(h_full[k])
            assert abs(full - compressed) <= 1e-9 * scale
    for k in range(problem.horizon):
        P, Z, pinv, Ns, n1, r = maps[k]
        assert plan.rank[k] == r
        x = 2.0 * rng.standard_normal(problem.nx)
        a = 5.0 * rng.standard_normal(problem.nu)
        expected = P @ (-pinv @ (Ns @ x + n1)) + Z @ (Z.T @ a)
        found = plan.correct(k, x, a)
        assert np.linalg.norm(found - expected) <= 1e-8 * (1 + np.linalg.norm(expected))


def test_redundant_rows_do_not_add_constraint_to_go_rows():
    # the same terminal row three times, and a stage row repeating it: one row survives
    nx, nu = 3, 1
    row = np.array([[1.0, 2.0, -1.0]])
    lc = LinearConstraints(
        [np.vstack([row, 2 * row])],
        [np.zeros((2, nu))],
        [np.array([0.5, 1.0])],
        GsT=np.vstack([row, 3 * row, -row]),
        g1T=np.array([0.5, 1.5, -0.5]),
    )
    plan = ADRPlan(LinearDynamics(np.eye(nx), np.zeros((nx, nu))), lc)
    assert plan.H[1].shape == (1, nx) and plan.H[0].shape == (1, nx)
    x = np.array([0.3, -0.4, 1.1])
    direct = np.linalg.norm(lc.GsT @ x + lc.g1T)
    assert np.linalg.norm(plan.H[1] @ x + plan.h[1]) == pytest.approx(direct, rel=1e-14)


def test_round_off_sized_action_coupling_is_rank_zero():
    # A chain of integrators z1+ = z1 + z2, z2+ = z2 + z3, z3+ = z3 + u in rotated coordinates:
    # a terminal constraint on z1 cannot be reached by the last two actions, but in x-coordinates
    # H Fa is round-off (about 1e-17) rather than 0. Those stages must have rank 0.
    rng = np.random.default_rng(5)
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    A = np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]])
    d = LinearDynamics(Q @ A @ Q.T, Q @ np.array([[0.0], [0.0], [1.0]]))
    lc = LinearConstraints(
        [np.zeros((0, 3))] * 3,
        [np.zeros((0, 1))] * 3,
        [np.zeros(0)] * 3,
        GsT=Q[:, :1].T,
        g1T=np.array([-2.0]),
    )
    plan = ADRPlan(d, lc)
    assert 0 < np.abs(plan.Na[2]).max() < 1e-14  # the round-off the rank rule must ignore
    assert plan.rank == [1, 0, 0]
    x0 = rng.standard_normal(3)
    actions = rng.standard_normal((3, 1))
    xs, us = corrected_rollout(plan, [d] * 3, x0, actions)
    assert relative_violations(lc, [d] * 3, xs, us).max() <= 1e-12
    np.testing.assert_array_equal(us[1:], actions[1:])


def test_ten_thousand_stages_build_with_bounded_rows_and_memory(problem_tools):
    rng = np.random.default_rng(2)
    nx, nu, T = 4, 2, 10_000
    d = problem_tools.random_dynamics(rng, nx, nu)
    us_ref = rng.standard_normal((T, nu))
    x0 = rng.standard_normal(nx)
    xs_ref = problem_tools.rollout_open_loop([d] * T, x0, us_ref)
    # one state row at every stage: without compression H would grow to T rows
    lc = problem_tools.constraints_along(
        rng, xs_ref, us_ref, kind="state", density=1.0, max_rows=1, terminal=True
    )
    plan = ADRPlan(d, lc)
    assert max(H.shape[0] for H in plan.H) <= nx + 1
    assert max(Na.shape[0] for Na in plan.Na) <= 1 + nx + 1
    stored = sum(
        arr.nbytes
        for name in ("Na", "Ns", "n1", "P", "Z", "S", "U", "H", "h")
        for arr in getattr(plan, name)
    )
    per_stage_bound = 8 * (3 * (nx + 2) * max(nx + 1, nu) + 3 * nu * nu + 4 * (nx + 2))
    assert stored <= (T + 1) * per_stage_bound
    assert plan.feasible(x0)


# ---------------------------------------------------------------- batch, inputs, errors


@settings(max_examples=25, deadline=None)
@given(data=st.data(), n=st.integers(0, 7))
def test_correct_batch_equals_correct_row_by_row(data, n, linear_problems):
    problem = data.draw(linear_problems(horizon=st.integers(1, 10)))
    rng = np.random.default_rng(data.draw(SEEDS))
    plan = ADRPlan(problem.dynamics, problem.constraints)
    for k in range(-1, problem.horizon + 1):
        X = rng.standard_normal((n, problem.nx))
        A = 100 * rng.standard_normal((n, problem.nu))
        batch = plan.correct_batch(k, X, A)
        assert batch.shape == (n, problem.nu) and batch.dtype == np.float64
        rows = np.array([plan.correct(k, X[i], A[i]) for i in range(n)]).reshape(n, problem.nu)
        m = plan.affine_map(k)
        np.testing.assert_allclose(A @ m.M.T + X @ m.K.T + m.k, rows, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(
            batch, rows, rtol=1e-12, atol=1e-12 * (1 + np.abs(rows).max(initial=0.0))
        )


@pytest.fixture
def mixed_plan(problem_tools):
    rng = np.random.default_rng(4)
    d = problem_tools.random_dynamics(rng, 3, 2)
    us_ref = rng.standard_normal((5, 2))
    x0 = rng.standard_normal(3)
    xs_ref = problem_tools.rollout_open_loop([d] * 5, x0, us_ref)
    lc = problem_tools.constraints_along(rng, xs_ref, us_ref, kind="mixed", density=1.0, max_rows=1)
    return ADRPlan(d, lc), x0


def test_inputs_are_never_mutated_and_outputs_are_new_arrays(mixed_plan):
    plan, x0 = mixed_plan
    x, a = x0.copy(), np.array([0.7, -1.2])
    x_before, a_before = x.copy(), a.copy()
    for t in (0, 4, 5):
        out = plan.correct(t, x, a)
        assert not np.shares_memory(out, a) and not np.shares_memory(out, x)
        out[:] = 99.0  # the caller may write into the result
    X, A = np.tile(x, (3, 1)), np.tile(a, (3, 1))
    X_before, A_before = X.copy(), A.copy()
    for t in (0, 5):
        assert not np.shares_memory(plan.correct_batch(t, X, A), A)
    np.testing.assert_array_equal(x, x_before)
    np.testing.assert_array_equal(a, a_before)
    np.testing.assert_array_equal(X, X_before)
    np.testing.assert_array_equal(A, A_before)
    with pytest.raises(ValueError, match="read-only"):
        plan.Na[0][0, 0] = 1.0
    for name in ("Na", "Ns", "n1", "P", "Z", "S", "U", "H", "h"):
        assert not any(arr.flags.writeable for arr in getattr(plan, name)), name


def test_float32_and_list_inputs_are_computed_in_float64(mixed_plan):
    plan, x0 = mixed_plan
    a32 = np.array([0.3, -2.5], dtype=np.float32)
    x32 = x0.astype(np.float32)
    out = plan.correct(0, x32, a32)
    assert out.dtype == np.float64
    expected = plan.correct(0, x32.astype(np.float64), a32.astype(np.float64))
    np.testing.assert_array_equal(out, expected)
    np.testing.assert_array_equal(
        plan.correct(0, list(x32.astype(float)), [0.3, -2.5]),
        plan.correct(0, x32.astype(float), np.array([0.3, -2.5])),
    )
    batch = plan.correct_batch(np.int64(0), x32[None], a32[None])
    assert batch.dtype == np.float64
    np.testing.assert_allclose(batch[0], expected, rtol=1e-13, atol=1e-13)
    assert plan.Na[0].dtype == np.float64


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda p, x: p.correct(0, x[:2], [0.0, 0.0]), r"x: expected shape \(3,\), got \(2,\)"),
        (lambda p, x: p.correct(0, x, [0.0, 0.0, 1.0]), r"a: expected shape \(2,\), got \(3,\)"),
        (lambda p, x: p.correct(0, x[None], [0.0, 0.0]), r"x: expected shape \(3,\), got \(1, 3\)"),
        (lambda p, x: p.correct(9, x, [[0.0, 0.0]]), r"a: expected shape \(2,\), got \(1, 2\)"),
        (lambda p, x: p.correct(0, [np.nan, 0, 0], [0.0, 0.0]), r"x: expected finite"),
        (lambda p, x: p.correct(0, x, [0.0, np.inf]), r"a: expected finite"),
        (lambda p, x: p.correct(9, x, [np.nan, 0.0]), r"a: expected finite"),
        (lambda p, x: p.correct(9, [0, np.nan, 0], [0.0, 0.0]), r"x: expected finite"),
        (lambda p, x: p.correct(0, x, [[1.0], [2.0, 3.0]]), r"a: expected a real array"),
        (
            lambda p, x: p.correct(0, x, np.array([1j, 0])),
            r"a: expected a real array, got dtype complex128",
        ),
        (lambda p, x: p.correct(1.0, x, [0.0, 0.0]), r"t: expected an integer time step, got 1.0"),
        (lambda p, x: p.correct("0", x, [0.0, 0.0]), r"t: expected an integer time step"),
        (lambda p, x: p.correct(True, x, [0.0, 0.0]), r"t: expected an integer time step"),
        (lambda p, x: p.correct_batch(0, x, [[0.0, 0.0]]), r"X: expected shape \(any, 3\)"),
        (
            lambda p, x: p.correct_batch(0, x[None], np.zeros((2, 2))),
            r"A: expected shape \(1, 2\), got \(2, 2\)",
        ),
        (
            lambda p, x: p.correct_batch(0, np.full((2, 3), np.nan), np.zeros((2, 2))),
            r"X: expected finite",
        ),
        (
            lambda p, x: p.correct_batch(9, np.zeros((2, 3)), np.full((2, 2), np.inf)),
            r"A: expected finite",
        ),
        (lambda p, x: p.correct_batch(0.5, x[None], np.zeros((1, 2))), r"t: expected an integer"),
        (lambda p, x: p.expected_residual(0, x[:1]), r"x: expected shape \(3,\)"),
        (lambda p, x: p.infeasibility([1.0, np.nan, 0.0]), r"x0: expected finite"),
    ],
)
def test_bad_inputs_raise_dimension_errors_naming_the_argument(mixed_plan, call, message):
    plan, x0 = mixed_plan
    with pytest.raises(DimensionError, match=message):
        call(plan, x0)


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_nan_state_is_caught_where_the_correction_ignores_the_state():
    # action-only constraint: K = 0, the state does not enter the formula, NaN must still raise
    lc = LinearConstraints([np.zeros((1, 2))], [np.array([[1.0, 1.0]])], [np.array([-1.0])])
    plan = ADRPlan(LinearDynamics(np.eye(2), np.eye(2)), lc)
    np.testing.assert_allclose(plan.affine_map(0).K, 0.0)
    with pytest.raises(DimensionError, match="x: expected finite"):
        plan.correct(0, np.array([np.nan, 0.0]), np.zeros(2))
    with pytest.raises(DimensionError, match="X: expected finite"):
        plan.correct_batch(0, np.array([[0.0, np.inf]]), np.zeros((1, 2)))


@pytest.mark.filterwarnings("error")  # and no numpy overflow warning on the one-row path
def test_huge_finite_inputs_are_not_mistaken_for_non_finite_ones(mixed_plan):
    plan, _ = mixed_plan
    x, a = np.full(3, 1e200), np.full(2, 1e200)  # out @ out overflows, the values do not
    assert plan.correct(9, x, a).tobytes() == a.tobytes()
    assert plan.correct(0, x, a).shape == (2,)


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # the first product
@pytest.mark.parametrize("task", ["keep_straight", "station"])
def test_actions_near_the_float64_maximum_are_corrected_without_overflow(task):
    # M a for |a| near the float64 maximum fits (||M|| <= 1), but the products on the way
    # overflowed: the result had inf entries. Rows are now rescaled on that rare path.
    from adrctl.models import intermediate_station, keep_straight, particle

    m = particle("openai")
    tasks = {
        "keep_straight": keep_straight,
        "station": lambda m: intermediate_station(m, [0.4, -0.2]),
    }
    plan = ADRPlan(m.linearize(), tasks[task](m).linearize())
    rng = np.random.default_rng(0)
    big = 0.5 * np.finfo(np.float64).max
    U = rng.standard_normal((8, 5))
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    x = np.zeros(4)
    for t in range(plan.horizon):
        M = plan.affine_map(t).M
        want = big * (U @ M.T)  # the offsets k_t are below round-off at this size
        got = np.vstack([plan.correct(t, x, big * u) for u in U])
        batch = plan.correct_batch(t, np.zeros((8, 4)), big * U)
        assert np.isfinite(got).all() and np.isfinite(batch).all()
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * big)
        np.testing.assert_allclose(batch, want, rtol=1e-12, atol=1e-12 * big)


def test_construction_rejects_mismatched_sizes_and_bad_options():
    lc = LinearConstraints([np.zeros((1, 2))], [np.ones((1, 1))], [np.zeros(1)])
    good = LinearDynamics(np.eye(2), np.ones((2, 1)))
    with pytest.raises(DimensionError, match=r"dynamics and constraints: .* for nx=2, nu=1"):
        ADRPlan(LinearDynamics(np.eye(3), np.ones((3, 1))), lc)
    with pytest.raises(
        DimensionError, match=r"dynamics: expected one LinearDynamics or a list of 1"
    ):
        ADRPlan([good, good], lc)
    with pytest.raises(DimensionError, match=r"rtol: expected a float in \(0, 1\)"):
        ADRPlan(good, lc, rtol=0.0)
    with pytest.raises(DimensionError, match=r"rtol: expected a float in \(0, 1\)"):
        ADRPlan(good, lc, rtol=float("nan"))
    with pytest.raises(DimensionError, match=r"t0: expected an integer time step"):
        ADRPlan(good, lc, t0=1.5)
    with pytest.raises(DimensionError, match=r"t0: expected an absolute time step >= 0, got -1"):
        ADRPlan(good, lc, t0=-1)
    with pytest.raises(DimensionError, match=r"constraints: expected LinearConstraints"):
        ADRPlan(good, {"Gs": []})


def test_terminal_only_plan_measures_the_terminal_violation():
    lc = LinearConstraints([], [], [], GsT=np.array([[1.0, 1.0]]), g1T=np.array([-2.0]), nu=1)
    plan = ADRPlan([], lc)
    assert plan.horizon == 0 and len(plan.H) == 1
    assert plan.infeasibility([1.0, 1.0]) == pytest.approx(0.0, abs=1e-15)
    assert plan.infeasibility([3.0, 1.0]) == pytest.approx(2.0, rel=1e-14)
    assert_bit_identical(plan.correct(0, [0.0, 0.0], [4.0]), [4.0])


def test_correct_batch_rejects_nan_actions_even_where_the_free_map_is_zero():
    # nu = 1 fully constrained: M = Z Z' = 0, and BLAS GEMM skips zero entries.
    d = LinearDynamics(Fs=np.eye(2), Fa=np.array([[0.0], [1.0]]))
    lc = LinearConstraints(
        Gs=[np.zeros((0, 2)), np.array([[0.0, 1.0]])],
        Ga=[np.zeros((0, 1)), np.zeros((1, 1))],
        g1=[np.zeros(0), np.zeros(1)],
    )
    plan = ADRPlan(d, lc)
    assert plan.rank[0] == 1
    with pytest.raises(DimensionError, match="A: expected finite"):
        plan.correct_batch(0, np.zeros((3, 2)), np.full((3, 1), np.nan))


# ---------------------------------------------------------------- retarget (new offsets only)


def _shifted(lc, rng, scale):
    """The rows of `lc` with new random offsets g1, g1T (same shapes)."""
    return LinearConstraints(
        lc.Gs,
        lc.Ga,
        [scale * rng.standard_normal(g.shape) for g in lc.g1],
        lc.GsT,
        scale * rng.standard_normal(lc.g1T.shape),
        nx=lc.nx,
        nu=lc.nu,
    )


def _k_sensitivity(got, fresh, k):
    """Stage k's 1 / sigma_min (0 without rank), and how far the plans' n1 difference moves k.

    k = -P (Na P)^+ n1: an n1 difference d moves k by up to |d| / sigma_min. n1 is a difference
    of terms of order one (e.g. 4e-5 from terms near 5), so its round-off is absolute: 2e-15
    over sigma_min = 2.6e-5 moves k by 5e-11, whatever the size of n1.
    """
    gain = 1.0 / fresh.S[k][-1] if fresh.rank[k] else 0.0
    return gain, gain * float(np.linalg.norm(got.n1[k] - fresh.n1[k]))


def assert_plans_equal(got, fresh, tol=1e-12):
    """Same ranks and matrices; offsets h, n1, k and corrections within `tol` relative."""
    assert got.rank == fresh.rank
    T = fresh.horizon
    for k in range(T + 1):
        size = 1.0 + np.linalg.norm(fresh.h[k]) + np.linalg.norm(fresh.H[k])
        assert got.H[k].shape == fresh.H[k].shape
        np.testing.assert_allclose(got.H[k], fresh.H[k], rtol=0, atol=tol * size)
        np.testing.assert_allclose(got.h[k], fresh.h[k], rtol=0, atol=tol * size)
    for k in range(T):
        np.testing.assert_array_equal(got.P[k], fresh.P[k])
        np.testing.assert_array_equal(got.Z[k], fresh.Z[k])
        size = 1.0 + np.linalg.norm(fresh.n1[k]) + np.linalg.norm(fresh.Ns[k])
        np.testing.assert_allclose(got.n1[k], fresh.n1[k], rtol=0, atol=tol * size)
        mine, theirs = got.affine_map(fresh.t0 + k), fresh.affine_map(fresh.t0 + k)
        # An n1 round-off of tol * |n1| moves k by up to that / sigma_min, and so does the
        # plans' measured n1 difference (`_k_sensitivity`).
        gain, moved = _k_sensitivity(got, fresh, k)
        size = 1.0 + np.linalg.norm(theirs.k) + np.linalg.norm(theirs.K)
        size += gain * (np.linalg.norm(fresh.n1[k]) + np.linalg.norm(fresh.Ns[k]))
        np.testing.assert_allclose(mine.M, theirs.M, rtol=0, atol=tol * size)
        np.testing.assert_allclose(mine.K, theirs.K, rtol=0, atol=tol * size)
        np.testing.assert_allclose(mine.k, theirs.k, rtol=0, atol=tol * size + moved)


@SETTINGS
@given(data=st.data(), scale=SCALES)
def test_retarget_equals_a_fresh_plan_of_the_new_offsets(data, scale, linear_problems):
    problem = data.draw(linear_problems(contradictory=st.booleans()))
    rng = np.random.default_rng(data.draw(SEEDS))
    t0 = data.draw(st.integers(0, 3))
    plan = ADRPlan(problem.dynamics, problem.constraints, t0=t0)
    # Feasible new offsets (constraints along another trajectory) and random (infeasible) ones.
    us = rng.standard_normal(problem.us_ref.shape)
    xs = [problem.x0 + rng.standard_normal(problem.nx)]
    for k, d in enumerate(problem.steps):
        xs.append(d.Fs @ xs[-1] + d.Fa @ us[k] + d.f1)
    lc = problem.constraints
    along = LinearConstraints(
        lc.Gs,
        lc.Ga,
        [-(lc.Gs[k] @ xs[k] + lc.Ga[k] @ us[k]) for k in range(lc.horizon)],
        lc.GsT,
        -(lc.GsT @ xs[-1]),
        nx=lc.nx,
        nu=lc.nu,
    )
    for target in (along, _shifted(lc, rng, scale)):
        got = plan.retarget(target)
        fresh = ADRPlan(problem.dynamics, target, t0=t0)
        assert got.constraints is target and got.t0 == t0
        assert_plans_equal(got, fresh)
        x = rng.standard_normal(problem.nx)
        for k in range(lc.horizon):
            a = rng.standard_normal(problem.nu)
            want = fresh.correct(t0 + k, x, a)
            m = fresh.affine_map(t0 + k)  # the affine terms' sizes, as in assert_plans_equal
            gain, moved = _k_sensitivity(got, fresh, k)
            size = 1.0 + np.abs(want).max() + np.linalg.norm(m.K) * np.linalg.norm(x)
            size += gain * (np.linalg.norm(fresh.n1[k]) + np.linalg.norm(fresh.Ns[k]))
            np.testing.assert_allclose(
                got.correct(t0 + k, x, a), want, rtol=0, atol=1e-11 * size + moved
            )
        assert abs(got.infeasibility(x) - fresh.infeasibility(x)) <= 1e-11 * (
            1 + fresh.infeasibility(x)
        )
    # The feasible retarget shares the plan's matrices (same rows, no new contradiction rows).
    got = plan.retarget(along)
    if [H.shape for H in got.H] == [H.shape for H in plan.H]:
        assert all(p is q for p, q in zip(got.P, plan.P, strict=True))
        assert all(p is q for p, q in zip(got.H, plan.H, strict=True))


def test_retarget_of_other_rows_builds_a_fresh_plan_and_checks_sizes(problem_tools):
    rng = np.random.default_rng(7)
    d = problem_tools.random_dynamics(rng, 3, 2)
    us_ref = rng.standard_normal((4, 2))
    x0 = rng.standard_normal(3)
    xs_ref = problem_tools.rollout_open_loop([d] * 4, x0, us_ref)
    lc = problem_tools.constraints_along(rng, xs_ref, us_ref, kind="mixed", density=1.0, max_rows=1)
    plan = ADRPlan(d, lc)
    other = LinearConstraints(
        [2.0 * g for g in lc.Gs], lc.Ga, lc.g1, lc.GsT, lc.g1T, nx=lc.nx, nu=lc.nu
    )
    assert_plans_equal(plan.retarget(other), ADRPlan(d, other), tol=0.0)
    with pytest.raises(DimensionError, match="constraints"):
        plan.retarget(LinearConstraints([], [], [], nx=3, nu=2))
    with pytest.raises(DimensionError, match="constraints"):
        plan.retarget("g1")  # type: ignore[arg-type]


def test_retarget_equilibrated_rows_applies_the_row_weights():
    # Rows of sizes 1 and 1e-6: the small one is lifted (weight 1e3); its new offset must be too.
    d = LinearDynamics(np.eye(2), np.eye(2), np.zeros(2))
    Gs = [np.array([[1.0, 0.0], [0.0, 1e-6]])] * 3
    Ga = [np.zeros((2, 2))] * 3
    lc = LinearConstraints(Gs, Ga, [np.zeros(2)] * 3, np.eye(2), np.zeros(2), nx=2, nu=2)
    plan = ADRPlan(d, lc)
    assert plan._weights is not None
    rng = np.random.default_rng(3)
    target = _shifted(lc, rng, 1e-6)
    got, fresh = plan.retarget(target), ADRPlan(d, target)
    assert_plans_equal(got, fresh)


def test_unpickled_and_copied_plans_and_models_keep_their_arrays_read_only():
    # numpy unpickles arrays writable: a clone's M accepted a write that changed its actions
    import copy
    import pickle

    dyn = LinearDynamics(np.eye(2), np.eye(2))
    lc = LinearConstraints([np.ones((1, 2))] * 2, [np.ones((1, 2))] * 2, [[1.0], [0.5]])
    plan = ADRPlan(dyn, lc)
    for clone_of in (lambda o: pickle.loads(pickle.dumps(o)), copy.deepcopy):
        d, c, p = clone_of(dyn), clone_of(lc), clone_of(plan)
        for arr in (d.Fs, d.f1, c.Gs[0], c.g1[0], c.GsT, p.affine_map(0).M, p.P[0], p.H[0]):
            with pytest.raises(ValueError, match="read-only"):
                arr[...] = 5.0
        x, a = np.array([0.3, -1.0]), np.array([2.0, 0.5])
        np.testing.assert_array_equal(p.correct(0, x, a), plan.correct(0, x, a))


def test_correct_returns_float64_for_wider_input_types():
    plan = ADRPlan(
        LinearDynamics(np.eye(1), np.eye(1, 2)),
        LinearConstraints([[[1.0]]], [[[1.0, 1.0]]], [[0.0]]),
    )
    out = plan.correct(0, np.zeros(1), np.ones(2, dtype=np.longdouble))
    assert out.dtype == np.float64
    np.testing.assert_allclose(out, [0.0, 0.0], atol=1e-15)


def test_unpickled_layers_keep_their_action_sets_read_only():
    # the action set's rows were writable in a clone: a write moved its actions out of the box
    import pickle

    from adrctl.solvers import Box, SafetyLayer

    dyn = LinearDynamics(np.eye(2), np.eye(2))
    lc = LinearConstraints([np.ones((1, 2))] * 2, [np.ones((1, 2))] * 2, [[1.0], [0.5]])
    clone = pickle.loads(pickle.dumps(SafetyLayer(dyn, lc, Box(0.0, 1.0, (2,)), lookahead=False)))
    for arr in (clone.action_set.lower, clone.action_set.upper, *clone.action_set.rows):
        with pytest.raises(ValueError, match="read-only"):
            arr[...] = 3.0
