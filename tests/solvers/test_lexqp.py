"""Bounded action sets and the lexicographic QP correction (paper Sec. 5.2, Problems 1-3)."""

from __future__ import annotations

import pickle
import warnings

import clarabel
import numpy as np
import pytest
import qpsolvers
import scipy.sparse as spa
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from adrctl.errors import DimensionError, SolverError
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.solvers.adr import ADRPlan
from adrctl.solvers.lexqp import (
    Box,
    Intersection,
    LexicographicProjector,
    Polytope,
    Projection,
)
from adrctl.solvers.safety import correct_bounded

# correct_bounded is a deprecated alias of SafetyLayer's one-step mode; its behaviour is kept.
pytestmark = pytest.mark.filterwarnings("ignore:correct_bounded is deprecated:DeprecationWarning")

BACKENDS = ("daqp", "clarabel", "quadprog", "proxqp", "piqp", "osqp")
INSTALLED = [s for s in BACKENDS if s in qpsolvers.available_solvers]
SEEDS = st.integers(0, 2**32 - 1)


# ---------------------------------------------------------------------------------------------
# Random problems and an independent reference (clarabel's own API, second-order cones)
# ---------------------------------------------------------------------------------------------


def random_set(rng, nu):
    """A non-empty Box (some infinite bounds), Polytope or their intersection around the origin."""
    lo = -rng.uniform(0.1, 1.5, nu)
    hi = rng.uniform(0.1, 1.5, nu)
    lo[rng.random(nu) < 0.2] = -np.inf
    hi[rng.random(nu) < 0.2] = np.inf
    box = Box(lo, hi)
    m = int(rng.integers(1, 2 * nu + 1))
    A = rng.standard_normal((m, nu))
    center = rng.uniform(-0.05, 0.05, nu)  # inside the box, so box & polytope is non-empty
    poly = Polytope(A, A @ center + rng.uniform(0.05, 1.0, m))
    return [box, poly, box & poly][int(rng.integers(3))]


def random_P(rng, nu, r):
    """Orthonormal (nu, r): random, or axis-aligned (degenerate ties with a box)."""
    if rng.random() < 0.3:
        return np.eye(nu)[:, rng.permutation(nu)[:r]]
    return np.linalg.qr(rng.standard_normal((nu, nu)))[0][:, :r]


def random_problem(seed):
    rng = np.random.default_rng(seed)
    nu = int(rng.integers(2, 7))
    r = int(rng.integers(0, nu + 1))
    D = random_set(rng, nu)
    P = random_P(rng, nu, r)
    a_hat = rng.normal(0.0, 2.0, nu)
    weights = rng.uniform(0.2, 3.0, r)
    return D, P, a_hat, weights


def socp_min_norm(M, c, C, d, Aeq=None, beq=None):
    """min ||M a - c|| s.t. C a <= d (and Aeq a = beq), as an SOCP in (a, t): min t."""
    nu = M.shape[1]
    n = nu + 1
    q = np.zeros(n)
    q[-1] = 1.0
    blocks, rhs, cones = [], [], []
    if Aeq is not None and Aeq.shape[0]:
        blocks.append(np.hstack([Aeq, np.zeros((Aeq.shape[0], 1))]))
        rhs.append(beq)
        cones.append(clarabel.ZeroConeT(Aeq.shape[0]))
    if C.shape[0]:
        blocks.append(np.hstack([C, np.zeros((C.shape[0], 1))]))
        rhs.append(d)
        cones.append(clarabel.NonnegativeConeT(C.shape[0]))
    k = M.shape[0]
    soc = np.zeros((k + 1, n))
    soc[0, -1] = -1.0
    soc[1:, :nu] = -M
    blocks.append(soc)
    rhs.append(np.concatenate([[0.0], -c]))
    cones.append(clarabel.SecondOrderConeT(k + 1))
    opts = clarabel.DefaultSettings()
    opts.verbose = False
    opts.tol_gap_abs = opts.tol_gap_rel = opts.tol_feas = 1e-11
    solver = clarabel.DefaultSolver(
        spa.csc_matrix((n, n)), q, spa.csc_matrix(np.vstack(blocks)), np.concatenate(rhs),
        cones, opts,
    )  # fmt: skip
    sol = solver.solve()
    return np.array(sol.x[:nu]), float(sol.x[-1]), str(sol.status)


def objectives(P, W, a_hat, a):
    nu = a.shape[0]
    f1 = float(np.linalg.norm(W * (P.T @ (a - a_hat))))
    f2 = float(np.linalg.norm((np.eye(nu) - P @ P.T) @ (a - a_hat)))
    return f1, f2


# ---------------------------------------------------------------------------------------------
# (a), (b): fast path
# ---------------------------------------------------------------------------------------------


def test_unbounded_box_returns_exactly_the_adr_action():
    rng = np.random.default_rng(0)
    nx, nu = 4, 3
    dyn = LinearDynamics(
        Fs=0.5 * rng.standard_normal((nx, nx)), Fa=rng.standard_normal((nx, nu)),
        f1=rng.standard_normal(nx),
    )  # fmt: skip
    lc = LinearConstraints(
        [rng.standard_normal((1, nx)), np.zeros((0, nx))],
        [rng.standard_normal((1, nu)), np.zeros((0, nu))],
        [rng.standard_normal(1), np.zeros(0)],
        GsT=rng.standard_normal((2, nx)), g1T=rng.standard_normal(2),
    )  # fmt: skip
    plan = ADRPlan(dyn, lc)
    proj = LexicographicProjector(Box(-np.inf, np.inf, shape=(nu,)))
    x, a = rng.standard_normal(nx), 10.0 * rng.standard_normal(nu)
    for t in (0, 1, 2):
        out = correct_bounded(plan, t, x, a, proj)
        assert np.array_equal(out.action, plan.correct(t, x, a))
        assert out.projection.inside and out.projection.solver is None
        assert out.residual == pytest.approx(out.unbounded_residual, abs=1e-12)


def test_action_inside_the_set_is_returned_unchanged_as_a_copy():
    D = Box([0.0, -1.0, -2.0], [1.0, 1.0, np.inf]) & Polytope([[1.0, 1.0, 1.0]], [2.0])
    proj = LexicographicProjector(D)
    a_hat = np.array([0.5, 0.2, 1.0])
    P = np.linalg.qr(np.array([[1.0], [2.0], [-1.0]]))[0]
    res = proj.project(a_hat, P)
    assert isinstance(res, Projection)
    assert res.status == "inside" and res.found and not res.fell_back
    assert [lv.status for lv in res.levels] == ["inside", "inside"]
    assert np.array_equal(res.action, a_hat) and res.action is not a_hat
    res.action[0] = 99.0
    assert a_hat[0] == 0.5


def _sets_for_the_gap(rng, nu):
    """Uniform and mixed boxes (some infinite bounds), a polytope with a zero row, and the
    random sets of `random_set` (boxes, polytopes, intersections)."""
    lo, hi = -rng.uniform(0.1, 1.5, nu), rng.uniform(0.1, 1.5, nu)
    lo[rng.random(nu) < 0.3] = -np.inf
    hi[rng.random(nu) < 0.3] = np.inf
    zero_row = np.vstack([np.zeros((1, nu)), rng.standard_normal((2, nu))])
    return [
        Box(0.0, 1.0, shape=(nu,)),
        Box(-np.inf, np.inf, shape=(nu,)),
        Box(lo, hi),
        Polytope(zero_row, [1.0, 2.0, 2.0]),
        random_set(rng, nu),
    ]


@settings(max_examples=60, deadline=None)
@given(seed=SEEDS)
def test_fast_membership_gap_equals_the_largest_row_violation_exactly(seed):
    # `_gap` (the fast path's membership test) must give bit for bit max(C a - d) of the
    # unit rows, so the fast path decides "inside" exactly as the full test does.
    rng = np.random.default_rng(seed)
    nu = int(rng.integers(1, 7))
    for D in _sets_for_the_gap(rng, nu):
        proj = LexicographicProjector(D)
        C, d = D.rows
        for a in (
            rng.normal(0.0, 1.5, nu),
            np.clip(rng.normal(0.5, 1.0, nu), 0.0, 1.0),  # on the bounds of Box(0, 1)
            np.clip(rng.normal(0.0, 1.0, nu), D.lower, D.upper) + rng.choice([0, 1e-17], nu),
        ):
            expected = max((C @ a - d).tolist()) if d.size else -np.inf
            assert proj.gap(a) == expected
            assert max(proj.gap(a), 0.0) == D.violation(a)


def test_actions_within_tol_of_the_set_take_the_fast_path_with_their_violation():
    proj = LexicographicProjector(Box(0.0, 1.0, shape=(3,)))
    P = np.linalg.qr(np.array([[1.0], [1.0], [0.0]]))[0]
    for a_hat, violation in (([0.2, 1.0 + 4e-10, 0.0], 4e-10), ([-3e-17, 0.5, 0.5], 3e-17)):
        res = proj.project(np.array(a_hat), P)
        assert res.inside and res.solver is None and np.array_equal(res.action, a_hat)
        assert res.violation == pytest.approx(violation, rel=1e-6)
    outside = proj.project(np.array([0.2, 1.0 + 1e-6, 0.0]), P)
    assert outside.status == "solved" and outside.violation <= 1e-9


def _random_bounded_plan(rng):
    """A random plan (nx = 3, nu = 4) with constraints at stages 0 and 2, horizon 4."""
    nx, nu = 3, 4
    dyn = LinearDynamics(
        Fs=0.5 * rng.standard_normal((nx, nx)), Fa=rng.standard_normal((nx, nu)),
        f1=0.1 * rng.standard_normal(nx),
    )  # fmt: skip
    rows = [1, 0, 2, 0]
    lc = LinearConstraints(
        [0.3 * rng.standard_normal((c, nx)) for c in rows],
        [rng.standard_normal((c, nu)) for c in rows],
        [0.2 * rng.standard_normal(c) for c in rows],
    )
    return ADRPlan(dyn, lc)


@settings(max_examples=40, deadline=None)
@given(seed=SEEDS, metric=st.sampled_from(["paper", "residual"]))
def test_correct_bounded_equals_the_projection_of_the_adr_action_with_measured_residuals(
    seed, metric
):
    # The fast path (a_hat in D) and the QP path of correct_bounded against their definition:
    # project(plan.correct(...)) and the stacked residuals measured at both actions.
    rng = np.random.default_rng(seed)
    plan = _random_bounded_plan(rng)
    proj = LexicographicProjector(Box(-1.0, 1.0, shape=(4,)), metric=metric)
    for t in range(-1, plan.horizon + 1):
        x = rng.standard_normal(3)
        a = rng.uniform(-1.2, 1.2, 4) * rng.choice([0.1, 1.0])  # inside D, or near its faces
        out = correct_bounded(plan, t, x, a, proj)
        a_hat = plan.correct(t, x, a)
        k = t - plan.t0
        if 0 <= k < plan.horizon and plan.rank[k] > 0:
            m = plan.affine_map(t)  # the constraint part P y, as correct_bounded passes it
            ref = proj.project(a_hat, plan.P[k], weights=plan.S[k], constraint_part=m.K @ x + m.k)
        else:
            ref = proj.project(a_hat, np.zeros((4, 0)))
        assert np.array_equal(out.unbounded_action, a_hat)
        assert np.array_equal(out.action, ref.action) and out.action is not out.unbounded_action
        assert out.projection.status == ref.status and out.projection.levels == ref.levels
        assert out.projection.violation == ref.violation
        assert (out.projection.f1, out.projection.f2) == (ref.f1, ref.f2)
        if 0 <= k < plan.horizon:
            Na, Ns, n1 = plan.Na[k], plan.Ns[k], plan.n1[k]
            scale = 1e-12 * (1.0 + np.abs(Na).sum() + np.abs(Ns).sum() + np.abs(n1).sum())
            assert abs(out.residual - np.linalg.norm(Na @ out.action + Ns @ x + n1)) <= scale
            assert abs(out.unbounded_residual - np.linalg.norm(Na @ a_hat + Ns @ x + n1)) <= scale
        else:
            assert out.residual == out.unbounded_residual == 0.0
        if ref.inside:
            assert out.residual == out.unbounded_residual


def test_correct_bounded_converts_and_checks_the_state_as_before():
    plan = station_plan([0.0, 0.0])
    proj = LexicographicProjector(Box(0.0, 1.0, shape=(5,)))
    a = np.full(5, 0.5)
    x = np.array([0.1, -0.2, 0.4, -0.2])
    x32 = x.astype(np.float32)
    for t in (0, 3):  # a QP, then the fast path outside the plan
        ref = correct_bounded(plan, t, x, a, proj)
        got = correct_bounded(plan, t, x.tolist(), a, proj)
        assert np.array_equal(got.action, ref.action) and got.residual == ref.residual
        ref32 = correct_bounded(plan, t, x32.astype(np.float64), a, proj)
        got32 = correct_bounded(plan, t, x32, a, proj)
        assert np.array_equal(got32.action, ref32.action) and got32.residual == ref32.residual
    with pytest.raises(DimensionError, match="x: expected a real array"):
        correct_bounded(plan, 3, x.astype(complex), a, proj)  # outside the plan too
    with pytest.raises(DimensionError, match=r"x: expected shape \(4,\)"):
        correct_bounded(plan, 0, np.zeros(3), a, proj)
    with pytest.raises(DimensionError, match="x: expected finite"):
        correct_bounded(plan, 3, np.full(4, np.nan), a, proj)
    with pytest.raises(DimensionError, match="projector: expected an action set in R\\^5"):
        correct_bounded(plan, 0, x, np.zeros(5), LexicographicProjector(Box(0.0, 1.0, (4,))))


# ---------------------------------------------------------------------------------------------
# (c): lexicographic optimality against an independent solve
# ---------------------------------------------------------------------------------------------


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=SEEDS, metric=st.sampled_from(["paper", "residual"]))
def test_no_feasible_point_is_lexicographically_better(seed, metric):
    """Independent SOCPs (clarabel's own API, norms as cones) on each level.

    Level 1: min ||W P^T (a - a_hat)|| over D. Level 2: min ||Z^T (a - a_hat)|| over the
    points of D with P^T a = P^T a_ours, i.e. exactly as good as ours at level 1 (f1 is
    strictly convex in P^T a, so these are all the points not worse at level 1 once ours is
    level-1 optimal; a sublevel set {f1 <= f1_ours} would let a 1e-12 excess of f1 open a
    1e-6 wide window, and no solver resolves that).
    """
    D, P, a_hat, W = random_problem(seed)
    r = P.shape[1]
    if metric == "paper":
        W = np.ones(r)
    res = LexicographicProjector(D, metric=metric).project(a_hat, P, weights=W)
    assert res.found
    a = res.action
    C, d = D.rows
    assert D.violation(a) <= 1e-9
    f1, f2 = objectives(P, W, a_hat, a)
    assert res.f1 == pytest.approx(f1, abs=1e-12) and res.f2 == pytest.approx(f2, abs=1e-12)
    # The reference points are witnesses: whatever the SOCP status, they must be feasible,
    # and their own objectives (not the epigraph variable) are compared with ours.
    if r:
        x1, _, status1 = socp_min_norm(W[:, None] * P.T, W * (P.T @ a_hat), C, d)
        assert D.violation(x1) <= 1e-8, status1
        assert f1 <= objectives(P, W, a_hat, x1)[0] + 1e-7
    Q = np.eye(a.shape[0]) - P @ P.T
    x2, _, status2 = socp_min_norm(Q, Q @ a_hat, C, d, P.T, P.T @ a)
    assert D.violation(x2) <= 1e-8 and np.allclose(P.T @ x2, P.T @ a, atol=1e-8), status2
    assert f2 <= objectives(P, W, a_hat, x2)[1] + 1e-7


def test_full_rank_and_rank_zero_give_the_euclidean_projection_onto_a_box():
    rng = np.random.default_rng(3)
    D = Box([-1.0, 0.0, -0.5, -2.0], [1.0, 0.5, 0.5, 2.0])
    proj = LexicographicProjector(D)
    for _ in range(20):
        a_hat = rng.normal(0.0, 2.0, 4)
        clipped = np.clip(a_hat, D.lower, D.upper)  # the known Euclidean projection on a box
        P_full = np.linalg.qr(rng.standard_normal((4, 4)))[0]  # f1 = ||a - a_hat|| when r = nu
        for P in (np.zeros((4, 0)), P_full):
            res = proj.project(a_hat, P)
            assert np.allclose(res.action, clipped, atol=1e-9)


def test_projection_is_idempotent_and_leaves_inputs_untouched():
    for seed in range(30):
        D, P, a_hat, W = random_problem(seed)
        proj = LexicographicProjector(D, metric="residual")
        copies = (a_hat.copy(), P.copy(), W.copy())
        res = proj.project(a_hat, P, weights=W)
        for before, after in zip(copies, (a_hat, P, W), strict=True):
            assert np.array_equal(before, after)
        again = proj.project(res.action, P, weights=W)
        assert again.inside and np.array_equal(again.action, res.action)


def test_residual_metric_minimises_the_true_constraint_residual():
    """With unequal singular values of Na P the two metrics differ; 'residual' wins on
    ||Na a + Ns x + n1||, 'paper' wins on ||P^T (a - a_hat)||."""
    rng = np.random.default_rng(5)
    nx, nu = 2, 4
    dyn = LinearDynamics(Fs=0.5 * np.eye(nx), Fa=np.zeros((nx, nu)))
    differ = 0
    for _ in range(30):
        Ga = np.diag([5.0, 0.2]) @ np.linalg.qr(rng.standard_normal((nu, 2)))[0].T
        lc = LinearConstraints([rng.standard_normal((2, nx))], [Ga], [rng.normal(0, 3, 2)])
        plan = ADRPlan(dyn, lc)
        x, a = rng.standard_normal(nx), rng.standard_normal(nu)
        D = Box(-0.5, 0.5, shape=(nu,))
        paper = correct_bounded(plan, 0, x, a, LexicographicProjector(D))
        resid = correct_bounded(plan, 0, x, a, LexicographicProjector(D, metric="residual"))
        assert resid.residual <= paper.residual + 1e-9
        P = plan.P[0]
        assert np.linalg.norm(P.T @ (paper.action - paper.unbounded_action)) <= (
            np.linalg.norm(P.T @ (resid.action - resid.unbounded_action)) + 1e-9
        )
        # Residual identity: ||Na a + c||^2 = ||S P^T (a - a_hat)||^2 + ||ADR residual||^2.
        assert resid.residual**2 == pytest.approx(
            resid.projection.f1**2 + resid.unbounded_residual**2, rel=1e-9, abs=1e-12
        )
        differ += not np.allclose(paper.action, resid.action, atol=1e-6)
    assert differ > 0


# ---------------------------------------------------------------------------------------------
# (d): all installed backends agree
# ---------------------------------------------------------------------------------------------

# Max deviation from daqp's action accepted per backend (its tolerance); osqp is first order.
AGREEMENT_TOL = {"clarabel": 1e-6, "quadprog": 1e-6, "proxqp": 1e-5, "piqp": 1e-5, "osqp": 1e-4}
# Backends allowed to give up on a few problems (reported in a warning, not failed): proxqp's
# primal-infeasibility test misfires on 2-5 % of the degenerate level-2 sets (a face of D),
# and cannot be tuned through qpsolvers' dense interface; osqp may stop inexact.
MAY_FAIL = {"proxqp": 0.10, "osqp": 0.05}


def test_every_installed_backend_agrees_on_200_random_problems():
    assert "daqp" in INSTALLED, "daqp is a core dependency and the reference backend"
    candidates = (random_problem(10_000 + i) for i in range(1000))
    problems = [pb for pb in candidates if pb[0].violation(pb[2]) > 1e-6][:200]
    assert len(problems) == 200
    reference = [LexicographicProjector(D, "daqp", fallback=()) for D, *_ in problems]
    base = [pr.project(a, P).action for pr, (_, P, a, _) in zip(reference, problems, strict=True)]
    report = []
    for backend in INSTALLED:
        if backend == "daqp":
            continue
        devs, failures = [], []
        for i, (D, P, a_hat, _) in enumerate(problems):
            try:
                res = LexicographicProjector(D, backend, fallback=()).project(a_hat, P)
            except SolverError as exc:
                failures.append((i, str(exc)[:80]))
                continue
            if not res.found:
                failures.append((i, res.status))
                continue
            assert res.solver == backend and not res.fell_back
            devs.append(float(np.max(np.abs(res.action - base[i]))))
        worst = max(devs, default=0.0)
        report.append(
            f"{backend}: max |a - a_daqp| = {worst:.2e} over {len(devs)}, "
            f"failures {len(failures)}/200 {failures[:3]}"
        )
        assert worst <= AGREEMENT_TOL[backend], report[-1]
        assert len(failures) <= MAY_FAIL.get(backend, 0.0) * len(problems), report[-1]
    print("\n".join(report))
    if any("failures 0/" not in line for line in report):
        warnings.warn("backend disagreement: " + "; ".join(report), UserWarning, stacklevel=1)


# ---------------------------------------------------------------------------------------------
# (e): the intermediate-station geometry, particle dynamics (openai variant)
# ---------------------------------------------------------------------------------------------


def particle_dynamics():
    """x = [px, py, vx, vy]: v' = 0.75 v + 0.1*5*[a1 - a2, a3 - a4], p' = p + 0.1 v'."""
    B = np.zeros((2, 5))
    B[0, 1], B[0, 2], B[1, 3], B[1, 4] = 0.5, -0.5, 0.5, -0.5
    Fs = np.block([[np.eye(2), 0.075 * np.eye(2)], [np.zeros((2, 2)), 0.75 * np.eye(2)]])
    Fa = np.vstack([0.1 * B, B])
    return LinearDynamics(Fs=Fs, Fa=Fa)


def station_plan(target):
    """One step, terminal constraint p_1 = target."""
    lc = LinearConstraints(
        [np.zeros((0, 4))], [np.zeros((0, 5))], [np.zeros(0)],
        GsT=np.hstack([np.eye(2), np.zeros((2, 2))]), g1T=-np.asarray(target, dtype=float),
    )  # fmt: skip
    return ADRPlan(particle_dynamics(), lc)


@pytest.mark.parametrize("metric", ["paper", "residual"])
def test_out_of_reach_station_gives_the_closest_reachable_box_action(metric):
    rng = np.random.default_rng(6)
    proj = LexicographicProjector(Box(0.0, 1.0, shape=(5,)), metric=metric)
    x = np.array([0.1, -0.2, 0.4, -0.2])
    p_free = x[:2] + 0.075 * x[2:]  # position after one step with zero force
    for _ in range(20):
        policy = rng.uniform(-0.5, 1.5, 5)
        # x out of reach (needs a1 - a2 = 4), y reachable (a3 - a4 = 0.3).
        target = p_free + np.array([0.2, 0.015])
        out = correct_bounded(station_plan(target), 0, x, policy, proj)
        # Geometry: a1 - a2 = 1 forces (a1, a2) = (1, 0); a3 - a4 = 0.3 with a3 + a4 as close
        # to the policy's sum as the box allows; a0 is free: the policy's, clipped to [0, 1].
        s = np.clip(policy[3] + policy[4], 0.3, 1.7)
        expected = np.array([np.clip(policy[0], 0, 1), 1.0, 0.0, (s + 0.3) / 2, (s - 0.3) / 2])
        assert np.allclose(out.action, expected, atol=1e-9)
        assert out.residual == pytest.approx(0.2 - 0.05, abs=1e-9)  # distance to the reach
        assert out.unbounded_residual == pytest.approx(0.0, abs=1e-12)
        # Both coordinates out of reach: the corner of the reachable square.
        target = p_free + np.array([0.2, -0.3])
        out = correct_bounded(station_plan(target), 0, x, policy, proj)
        assert np.allclose(out.action[1:], [1.0, 0.0, 0.0, 1.0], atol=1e-9)
        assert out.residual == pytest.approx(np.hypot(0.15, 0.25), abs=1e-9)


def test_correct_bounded_outside_the_plan_is_the_euclidean_projection():
    plan = station_plan([0.0, 0.0])
    proj = LexicographicProjector(Box(0.0, 1.0, shape=(5,)))
    a = np.array([1.5, -0.2, 0.5, 2.0, 0.3])
    out = correct_bounded(plan, 3, np.zeros(4), a, proj)  # the plan covers t = 0 only
    assert np.array_equal(out.unbounded_action, a)
    assert np.allclose(out.action, np.clip(a, 0.0, 1.0), atol=1e-12)
    assert out.residual == 0.0 and out.projection.levels[0].status == "skipped"


# ---------------------------------------------------------------------------------------------
# Fallback chain, failures, cache
# ---------------------------------------------------------------------------------------------


def test_failed_backend_falls_back_and_says_so():
    P = np.linalg.qr(np.array([[1.0, 0.3], [0.2, 1.0], [0.5, -0.4], [0.1, 0.7]]))[0]
    D = Box(-1.0, 1.0, shape=(4,))
    a_hat = np.array([3.0, -2.5, 1.7, 2.2])
    good = LexicographicProjector(D).project(a_hat, P)
    assert good.solver == "daqp" and not good.fell_back
    starved = LexicographicProjector(
        D, fallback=("clarabel",), solver_options={"daqp": {"iter_limit": 1}}
    )
    res = starved.project(a_hat, P)
    assert res.found and res.fell_back and res.solver == "clarabel"
    assert res.levels[0].attempts[0] == ("daqp", "no solution found")
    assert np.allclose(res.action, good.action, atol=1e-6)
    alone = LexicographicProjector(D, fallback=(), solver_options={"daqp": {"iter_limit": 1}})
    with pytest.raises(SolverError, match=r"level 1 \(Problem 2\) failed on every backend"):
        alone.project(a_hat, P)
    with pytest.raises(SolverError, match="Euclidean projection onto D failed"):
        alone.project(a_hat, np.zeros((4, 0)))


def test_level_two_failure_returns_the_level_one_point_flagged():
    # Level 2 must activate 5 bounds (one per active-set iteration); level 1 activates none.
    D = Box(-1.0, 1.0, shape=(6,))
    P = np.eye(6)[:, :1]
    a_hat = np.array([0.5, 3.0, -2.5, 1.7, 2.2, -4.0])
    proj = LexicographicProjector(D, fallback=(), solver_options={"daqp": {"iter_limit": 5}})
    res = proj.project(a_hat, P)
    assert not res.found and res.status == "level 2 failed"
    # P^T a_hat = 0.5 is met inside D: level 1 is trivial (no QP), its point P P^T a_hat
    assert res.levels[0].status == "skipped" and res.levels[1].status == "failed"
    np.testing.assert_array_equal(res.action, [0.5, 0, 0, 0, 0, 0])
    assert D.violation(res.action) <= 1e-12 and res.f1 == pytest.approx(0.0, abs=1e-12)
    assert not np.array_equal(res.action, a_hat)


def test_cache_follows_the_content_of_P():
    rng = np.random.default_rng(7)
    D = Box(-0.3, 0.3, shape=(5,))
    proj = LexicographicProjector(D, cache_size=2)
    P = np.linalg.qr(rng.standard_normal((5, 2)))[0]
    for _ in range(6):
        a_hat = rng.normal(0, 2, 5)
        fresh = LexicographicProjector(D).project(a_hat, P).action
        assert np.array_equal(proj.project(a_hat, P).action, fresh)
        P[:] = np.linalg.qr(rng.standard_normal((5, 2)))[0]  # same object, new content


def test_projector_and_results_pickle():
    D = Box(0.0, 1.0, shape=(3,)) & Polytope([[1.0, 1.0, 1.0]], [1.5])
    proj = LexicographicProjector(D)
    P = np.linalg.qr(np.array([[1.0], [1.0], [0.0]]))[0]
    res = proj.project(np.array([2.0, -1.0, 0.5]), P)  # fills the per-P cache
    clone = pickle.loads(pickle.dumps(proj))
    again = clone.project(np.array([2.0, -1.0, 0.5]), P)
    assert np.array_equal(again.action, res.action)
    back = pickle.loads(pickle.dumps(res))
    assert np.array_equal(back.action, res.action) and back.levels == res.levels


def test_box_intersections():
    both = Box([0.0, -1.0], [2.0, 1.0]) & Box([-1.0, 0.0], [1.0, 3.0])
    assert isinstance(both, Box)
    assert np.array_equal(both.lower, [0.0, 0.0]) and np.array_equal(both.upper, [1.0, 1.0])
    mixed = Box(0.0, 1.0, shape=(2,)) & Polytope([[1.0, 1.0]], [1.5])
    assert isinstance(mixed, Intersection)
    assert mixed.contains([0.5, 0.9]) and not mixed.contains([0.9, 0.9])
    nested = mixed & Polytope([[-1.0, 0.0]], [0.0])
    assert len(nested.sets) == 3 and nested.A.shape == (2, 2)


# ---------------------------------------------------------------------------------------------
# (f): bad inputs
# ---------------------------------------------------------------------------------------------


def test_bad_sets_raise_typed_errors():
    with pytest.raises(DimensionError, match=r"lower, upper: expected lower <= upper.*lower\[1\]"):
        Box([0.0, 2.0], [1.0, 1.0])
    with pytest.raises(DimensionError, match="lower: expected numbers or"):
        Box([0.0, np.nan], [1.0, 1.0])
    with pytest.raises(DimensionError, match=r"upper: expected shape \(2,\), got \(3,\)"):
        Box([0.0, 0.0], [1.0, 1.0, 1.0])
    with pytest.raises(DimensionError, match="shape: needed"):
        Box(0.0, 1.0)
    with pytest.raises(DimensionError, match=r"b: expected shape \(2,\)"):
        Polytope(np.ones((2, 3)), np.ones(3))
    with pytest.raises(DimensionError, match="A: expected finite"):
        Polytope([[1.0, np.inf]], [1.0])
    with pytest.raises(DimensionError, match="Polytope: expected a non-empty set"):
        Polytope([[1.0], [-1.0]], [-1.0, -1.0])  # a <= -1 and a >= 1
    with pytest.raises(DimensionError, match="Intersection: expected a non-empty set"):
        Box(0.0, 1.0, shape=(2,)) & Polytope([[-1.0, -1.0]], [-3.0])
    with pytest.raises(DimensionError, match="other: expected a set in R\\^2"):
        Box(0.0, 1.0, shape=(2,)) & Box(0.0, 1.0, shape=(3,))
    with pytest.raises(DimensionError, match=r"sets\[1\]: expected a set in R\^2"):
        Box(0.0, 1.0, shape=(2,)) & Polytope(np.ones((1, 3)), [1.0])


def test_bad_projector_arguments_raise_typed_errors():
    D = Box(0.0, 1.0, shape=(3,))
    with pytest.raises(
        SolverError, match=r"solver: expected a name in qpsolvers.available_solvers.*daqp"
    ):
        LexicographicProjector(D, solver="nosuchqp")
    with pytest.raises(SolverError, match="fallback: expected a name"):
        LexicographicProjector(D, fallback=("daqp", "nosuchqp"))
    with pytest.raises(DimensionError, match="metric: expected 'paper' or 'residual'"):
        LexicographicProjector(D, metric="euclid")  # type: ignore[arg-type]
    with pytest.raises(DimensionError, match=r"tol: expected a finite number in \(0, inf\)"):
        LexicographicProjector(D, tol=-1.0)
    with pytest.raises(DimensionError, match="action_set: expected a Box"):
        LexicographicProjector(np.ones(3))  # type: ignore[arg-type]
    assert issubclass(SolverError, ValueError)


def test_bad_projection_inputs_raise_typed_errors():
    proj = LexicographicProjector(Box(0.0, 1.0, shape=(3,)))
    P = np.eye(3)[:, :2]
    with pytest.raises(DimensionError, match=r"P: expected orthonormal columns.*P\^T P - I"):
        proj.project(np.full(3, 2.0), 2.0 * P)
    with pytest.raises(DimensionError, match="P: expected orthonormal"):
        proj.project(np.full(3, 0.5), 2.0 * P)  # also on the fast path
    with pytest.raises(DimensionError, match=r"P: expected shape \(3, any\), got \(4, 2\)"):
        proj.project(np.full(3, 2.0), np.eye(4)[:, :2])
    with pytest.raises(DimensionError, match="P: expected finite"):
        proj.project(np.full(3, 2.0), np.full((3, 1), np.nan))
    with pytest.raises(DimensionError, match=r"a_hat: expected shape \(3,\), got \(2,\)"):
        proj.project(np.ones(2), P)
    with pytest.raises(DimensionError, match="a_hat: expected finite"):
        proj.project([np.nan, 0.0, 0.0], P)
    with pytest.raises(DimensionError, match="a_hat: expected a real array"):
        proj.project("abc", P)
    residual = LexicographicProjector(Box(0.0, 1.0, shape=(3,)), metric="residual")
    with pytest.raises(DimensionError, match="weights: metric='residual' needs"):
        residual.project(np.full(3, 2.0), P)
    with pytest.raises(DimensionError, match=r"weights: expected shape \(2,\)"):
        residual.project(np.full(3, 2.0), P, weights=[1.0])
    with pytest.raises(DimensionError, match="weights: expected positive"):
        residual.project(np.full(3, 2.0), P, weights=[1.0, 0.0])


# ---------------------------------------------------------------------------------------------
# Issue 13: huge inputs never come back outside the set as solved; typed errors for bad input
# ---------------------------------------------------------------------------------------------

F32_MAX = float(np.finfo(np.float32).max)
HUGE = [1e6, 1e16, 1e100, F32_MAX, 1e300, float(np.finfo(np.float64).max)]


@pytest.mark.parametrize("v", HUGE)
def test_huge_inputs_onto_a_box_are_the_clip_to_round_off(v):
    proj = LexicographicProjector(Box(0.0, 1.0, (2,)))
    for a in ([v, -v], [-v, v], [v, 0.7], [0.3, -v]):
        res = proj.project(a, np.zeros((2, 0)))
        assert res.found and res.status == "solved"
        np.testing.assert_allclose(res.action, np.clip(a, 0.0, 1.0), rtol=0, atol=1e-15)


@pytest.mark.parametrize("v", HUGE)
@pytest.mark.parametrize("seed", range(6))
def test_huge_inputs_give_a_point_in_the_set_to_an_absolute_tolerance_or_an_error(v, seed):
    rng = np.random.default_rng(seed)
    nu = int(rng.integers(2, 6))
    sets = [
        Box(-rng.uniform(0.1, 2, nu), rng.uniform(0.1, 2, nu)),
        Box(-1.0, 1.0, (nu,)) & Polytope(rng.standard_normal((3, nu)), rng.uniform(0.1, 1, 3)),
    ]
    for D in sets:
        proj = LexicographicProjector(D)
        for r in range(nu + 1):
            P = random_P(rng, nu, r)
            a = v * rng.choice([-1.0, 1.0], nu) * rng.uniform(0.5, 1.0, nu)
            try:
                res = proj.project(a, P)
            except SolverError:
                continue  # said so: never a point outside D as solved
            assert np.isfinite(res.action).all()
            # Absolute: 10 tol times the set's own scale, whatever the input's size.
            assert D.violation(res.action) <= 10 * proj.tol * D.scale, (r, res)
            assert res.found


def test_huge_inputs_in_an_unbounded_direction_keep_their_size():
    proj = LexicographicProjector(Box([0.0, -np.inf], [1.0, np.inf]))
    res = proj.project([1e16, -3e15], np.zeros((2, 0)))
    assert res.found and abs(res.action[0] - 1.0) <= 10 * proj.tol
    assert res.action[1] == pytest.approx(-3e15, rel=1e-15)


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (np.array([0.5, 0.5j]), "a_hat: expected a real array, got dtype complex128"),
        (np.array([0.5, "x"], dtype=object), "a_hat: expected a real array, got dtype object"),
        (np.array(["0.5", "0.5"]), "a_hat: expected a real array, got dtype <U3"),
        ("ab", "a_hat: expected a real array, got str"),
        ([0.5, None], "a_hat: expected"),
        ([np.nan, 0.5], "a_hat: expected finite values"),
        ([np.inf, 0.5], "a_hat: expected finite values"),
        (np.zeros(3), r"a_hat: expected shape \(2,\), got \(3,\)"),
    ],
)
def test_bad_actions_are_typed_errors_on_the_fast_and_the_qp_path(value, message):
    proj = LexicographicProjector(Box(0.0, 1.0, (2,)))
    for P in (np.zeros((2, 0)), np.eye(2)[:, :1]):
        with pytest.raises(DimensionError, match=message):
            proj.project(value, P)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: Box(0, 1, shape=2), r"shape: expected a tuple \(nu,\), got 2"),
        (lambda: Box(0, 1, shape=(2, 2)), r"shape: expected a 1-D shape \(nu,\)"),
        (lambda: Box(0, 1, shape=(0,)), "shape: expected"),
        (lambda: Box(0, 1, shape=(2.5,)), "shape: expected"),
        (lambda: Box(0, 1, shape="2"), "shape: expected a tuple"),
        (lambda: Box("a", 1, shape=(2,)), "lower: expected a real array"),
        (lambda: Box(None, 1, shape=(2,)), "lower: expected a real array, got None"),
        (lambda: Box(0, [1, 2j]), "upper: expected a real array"),
        (lambda: Box(0, np.nan, shape=(2,)), "upper: expected numbers or"),
        (lambda: Box(1, 0, shape=(2,)), "expected lower <= upper"),
        (lambda: Polytope(None, [1.0]), "A: expected a real array"),
        (lambda: Polytope([[1.0, 0.0]], "1"), "b: expected a real array"),
        (lambda: Polytope([[1.0, np.inf]], [1.0]), "A: expected finite values"),
        (lambda: Box(0, 1, (2,)) & 3, "other: expected an ActionSet"),
        (lambda: Intersection(Box(0, 1, (2,)), "x"), r"sets\[1\]: expected an ActionSet"),
        (lambda: LexicographicProjector("box"), "action_set: expected a Box"),
        (lambda: LexicographicProjector(Box(0, 1, (2,)), tol=-1), r"tol: expected a finite"),
        (lambda: LexicographicProjector(Box(0, 1, (2,)), tol=True), r"tol: expected a finite"),
        (lambda: LexicographicProjector(Box(0, 1, (2,)), cache_size=0), "cache_size"),
        (lambda: LexicographicProjector(Box(0, 1, (2,)), solver="none"), "solver: expected"),
        (lambda: Box(0, 1, (2,)).contains([0.5, 0.5], tol=-1.0), r"tol: expected a finite"),
    ],
)
def test_bad_set_and_projector_arguments_are_typed_errors_naming_the_argument(make, message):
    with pytest.raises((DimensionError, SolverError), match=message):
        make()


def test_a_polytope_row_of_huge_entries_keeps_its_direction():
    P = Polytope([[1e200, 1e200]], [1e200])
    C, d = P.rows
    np.testing.assert_allclose(C, [[2**-0.5, 2**-0.5]], rtol=1e-15)
    np.testing.assert_allclose(d, [2**-0.5], rtol=1e-15)
    assert P.contains([0.5, 0.5]) and not P.contains([1.0, 1.0])
    assert P.violation([1.0, 1.0]) == pytest.approx(2**-0.5, rel=1e-12)
    tiny = Polytope([[1e-300, -1e-300]], [0.0])  # a row of subnormal-scale entries
    assert tiny.contains([0.0, 1.0]) and not tiny.contains([1.0, 0.0])


def test_level_one_keeps_the_constraint_part_on_a_half_unbounded_box():
    # a0 + a1 = 1 with a0 in [-1, 1], a1 free: the answer is (-1, 2) for any free part. With
    # a huge free part along the unbounded coordinate, bringing a_hat near clipped a0 only, and
    # level 1 aimed at other constraints (a violation of 4e6 reported "solved").
    D = Box([-1.0, -np.inf], [1.0, np.inf])
    P = np.array([[1.0], [1.0]]) / np.sqrt(2.0)
    proj = LexicographicProjector(D)
    for s in (1e2, 1e7, 1e8):
        a_hat = np.array([0.5 - s, 0.5 + s])  # P y = (0.5, 0.5) plus a free part
        res = proj.project(a_hat, P)
        assert res.found and abs(res.action.sum() - 1.0) <= 4 * np.finfo(float).eps * s
        np.testing.assert_allclose(res.action, [-1.0, 2.0], atol=1e-8 * s)
        # with the constraint part given apart, level 1 is exact whatever the free part's size
        exact = proj.project(a_hat, P, constraint_part=np.array([0.5, 0.5]))
        assert abs(exact.action.sum() - 1.0) <= 1e-14 and exact.f1 <= 1e-14
        np.testing.assert_allclose(exact.action, [-1.0, 2.0], atol=1e-12)


def test_constraint_part_is_checked():
    proj = LexicographicProjector(Box(-1.0, 1.0, shape=(2,)))
    P = np.array([[1.0], [0.0]])
    with pytest.raises(DimensionError, match="constraint_part"):
        proj.project(np.array([2.0, 0.0]), P, constraint_part=np.zeros(3))
    with pytest.raises(DimensionError, match="constraint_part"):
        proj.project(np.array([2.0, 0.0]), P, constraint_part=np.array([np.nan, 0.0]))
