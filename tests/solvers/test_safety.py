"""SafetyLayer: the three modes against their definitions and independent oracles."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import qpsolvers
from scipy.optimize import lsq_linear

from adrctl.errors import ConfigError, DimensionError, SolverError
from adrctl.models import keep_straight, particle
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.models.tasks import intermediate_station
from adrctl.solvers import (
    ADRPlan,
    Box,
    Correction,
    LexicographicProjector,
    Lookahead,
    Polytope,
    SafetyLayer,
)
from adrctl.solvers.lookahead import FUTURE_WEIGHT
from adrctl.solvers.safety import STATUSES, correct_bounded

# ---------------------------------------------------------------------------------------------
# Random problems and the whole-horizon oracle
# ---------------------------------------------------------------------------------------------


def random_system(rng, nx=None, nu=None, T=None, rows=None):
    """A stable random LTI system with random stage/terminal constraints (few rows)."""
    nx = nx or int(rng.integers(2, 5))
    nu = nu or int(rng.integers(1, 4))
    T = T or int(rng.integers(3, 8))
    Fs = rng.standard_normal((nx, nx))
    Fs *= 0.9 / max(1.0, float(np.max(np.abs(np.linalg.eigvals(Fs)))))
    dyn = LinearDynamics(Fs=Fs, Fa=rng.standard_normal((nx, nu)), f1=0.1 * rng.standard_normal(nx))
    Gs, Ga, g1 = [], [], []
    for _ in range(T):
        c = int(rng.integers(0, 2)) if rows is None else rows
        Gs.append(rng.standard_normal((c, nx)))
        Ga.append(rng.standard_normal((c, nu)) * (rng.random() < 0.5))
        g1.append(rng.standard_normal(c))
    cT = int(rng.integers(0, 3))
    lc = LinearConstraints(Gs, Ga, g1, rng.standard_normal((cT, nx)), rng.standard_normal(cT))
    return dyn, lc


def stacked(dyn, lc, x0):
    """Whole-horizon residual r(u) = M u + c over all T moves from x0 (independent build)."""
    T, nx, nu = lc.horizon, lc.nx, lc.nu
    M_rows, c_rows = [], []
    X = np.zeros((nx, T * nu))  # x_t = X u + xc
    xc = x0.copy()
    for t in range(T):
        if lc.Gs[t].shape[0]:
            Mt = lc.Gs[t] @ X
            Mt[:, t * nu : (t + 1) * nu] += lc.Ga[t]
            M_rows.append(Mt)
            c_rows.append(lc.Gs[t] @ xc + lc.g1[t])
        X = dyn.Fs @ X
        X[:, t * nu : (t + 1) * nu] += dyn.Fa
        xc = dyn.Fs @ xc + dyn.f1
    if lc.GsT.shape[0]:
        M_rows.append(lc.GsT @ X)
        c_rows.append(lc.GsT @ xc + lc.g1T)
    if not M_rows:
        return np.zeros((0, T * nu)), np.zeros(0)
    return np.vstack(M_rows), np.concatenate(c_rows)


def bounded_minimum(dyn, lc, x0, lo, hi):
    """min ||M u + c|| over u in the box (scipy's lsq_linear): the oracle of the lookahead."""
    M, c = stacked(dyn, lc, x0)
    if M.shape[0] == 0:
        return 0.0
    T = lc.horizon
    res = lsq_linear(M, -c, bounds=(np.tile(lo, T), np.tile(hi, T)), tol=1e-13, max_iter=5000)
    return float(np.linalg.norm(M @ res.x + c))


def rollout(layer, dyn, x0, policy, T, t0=0):
    """Run the layer from x0 at t0; return executed actions, corrections and the violation."""
    x = x0.copy()
    xs, us, cs = [x.copy()], [], []
    for t in range(t0, t0 + T):
        c = layer.correct(t, x, policy(t, x))
        cs.append(c)
        us.append(c.action)
        x = dyn.Fs @ x + dyn.Fa @ c.action + dyn.f1
        xs.append(x.copy())
    return np.array(xs), np.array(us), cs


def total_violation(lc, xs, us):
    return float(np.linalg.norm(lc.violation(xs, us)))


# ---------------------------------------------------------------------------------------------
# Mode 1: no set is ADRPlan.correct, bit for bit
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(20))
def test_without_a_set_the_action_is_adr_bit_for_bit_and_the_violation_the_plans(seed):
    rng = np.random.default_rng(seed)
    dyn, lc = random_system(rng)
    layer = SafetyLayer(dyn, lc)
    plan = ADRPlan(dyn, lc)
    x = rng.standard_normal(lc.nx)
    for t in range(lc.horizon + 1):
        a = rng.standard_normal(lc.nu)
        c = layer.correct(t, x, a)
        assert isinstance(c, Correction) and c.status in STATUSES
        np.testing.assert_array_equal(c.action, plan.correct(t, x, a))
        expected = plan.expected_residual(t, x)
        assert c.violation == pytest.approx(expected, abs=1e-12)
        assert c.violation_to_go == c.violation
        assert c.status in {"pass", "exact", "infeasible"}
        assert (c.status == "infeasible") == (expected > layer.threshold(t, x))
        x = dyn.Fs @ x + dyn.Fa @ c.action + dyn.f1
    X, A = rng.standard_normal((6, lc.nx)), rng.standard_normal((6, lc.nu))
    np.testing.assert_array_equal(layer.correct_batch(0, X, A), plan.correct_batch(0, X, A))


# ---------------------------------------------------------------------------------------------
# Mode 2: one step is the paper's Section 5.2 (today's correct_bounded)
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(15))
def test_one_step_mode_equals_correct_bounded_and_stays_in_the_set(seed):
    rng = np.random.default_rng(100 + seed)
    dyn, lc = random_system(rng)
    D = Box(-0.5, 0.5, (lc.nu,))
    if seed % 3 == 0:
        D = D & Polytope(rng.standard_normal((2, lc.nu)), np.full(2, 0.4))
    layer = SafetyLayer(dyn, lc, D, lookahead=False)
    plan, proj = ADRPlan(dyn, lc), LexicographicProjector(D)
    x = rng.standard_normal(lc.nx)
    seen = set()
    for t in range(lc.horizon):
        a = 2.0 * rng.standard_normal(lc.nu)
        c = layer.correct(t, x, a)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            ref = correct_bounded(plan, t, x, a, proj)
        np.testing.assert_allclose(c.action, ref.action, atol=1e-12, rtol=0)
        assert c.violation == pytest.approx(ref.residual, abs=1e-9)
        assert D.violation(c.action) <= 1e-8
        assert c.status in {"pass", "inside", "projected", "infeasible"}
        seen.add(c.status)
        x = dyn.Fs @ x + dyn.Fa @ c.action + dyn.f1
    assert seen & {"projected", "infeasible"}


def test_correct_bounded_is_deprecated():
    rng = np.random.default_rng(0)
    dyn, lc = random_system(rng, rows=1)
    D = Box(-1.0, 1.0, (lc.nu,))
    with pytest.warns(DeprecationWarning, match="SafetyLayer"):
        correct_bounded(
            ADRPlan(dyn, lc), 0, np.zeros(lc.nx), np.zeros(lc.nu), LexicographicProjector(D)
        )


# ---------------------------------------------------------------------------------------------
# Mode 3: lookahead reaches the bounded least-squares minimum
# ---------------------------------------------------------------------------------------------


def _policies(rng, nu, lo, hi):
    """Random, adversarial (always at the far corner, then flipped) and constant policies."""
    far = np.where(rng.random(nu) < 0.5, lo, hi)
    return {
        "random": lambda t, x: rng.uniform(lo, hi),
        "adversarial": lambda t, x: far if t % 2 == 0 else lo + hi - far,
        "outside": lambda t, x: 10.0 * rng.standard_normal(nu),
    }


@pytest.mark.parametrize("seed", range(12))
def test_lookahead_reaches_the_bounded_least_squares_minimum_for_any_policy(seed):
    rng = np.random.default_rng(200 + seed)
    dyn, lc = random_system(rng)
    lo, hi = -np.full(lc.nu, 0.3), np.full(lc.nu, 0.3)
    layer = SafetyLayer(dyn, lc, Box(lo, hi))
    x0 = rng.standard_normal(lc.nx)
    best = bounded_minimum(dyn, lc, x0, lo, hi)
    for name, policy in _policies(rng, lc.nu, lo, hi).items():
        xs, us, cs = rollout(layer, dyn, x0, policy, lc.horizon)
        assert np.all(us >= lo - 1e-9) and np.all(us <= hi + 1e-9), name
        reached = total_violation(lc, xs, us)
        assert reached == pytest.approx(best, abs=1e-6), (name, reached, best)
        if cs[0].status in {"lookahead", "infeasible"}:
            assert cs[0].violation_to_go == pytest.approx(best, abs=1e-6)


@pytest.mark.parametrize("seed", range(8))
def test_lookahead_with_a_polytope_reaches_the_minimum_of_a_direct_clarabel_solve(seed):
    rng = np.random.default_rng(300 + seed)
    dyn, lc = random_system(rng)
    nu, T = lc.nu, lc.horizon
    A = rng.standard_normal((3, nu))
    D = Box(-0.5, 0.5, (nu,)) & Polytope(A, np.full(3, 0.3))
    layer = SafetyLayer(dyn, lc, D)
    x0 = rng.standard_normal(lc.nx)
    M, c = stacked(dyn, lc, x0)
    # The oracle: min ||M u + c||^2 over every move in D, one QP through clarabel.
    C, d = D.rows
    sol = qpsolvers.solve_qp(
        2 * M.T @ M + 1e-12 * np.eye(T * nu), 2 * M.T @ c, np.kron(np.eye(T), C), np.tile(d, T),
        solver="clarabel", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12,
    )  # fmt: skip
    best = float(np.linalg.norm(M @ sol + c))
    xs, us, _ = rollout(layer, dyn, x0, lambda t, x: rng.uniform(-1, 1, nu), T)
    assert max(D.violation(u) for u in us) <= 1e-8
    assert total_violation(lc, xs, us) == pytest.approx(best, abs=1e-6)


@pytest.mark.parametrize("seed", range(10))
def test_lookahead_equals_adr_when_no_bound_is_active(seed):
    rng = np.random.default_rng(400 + seed)
    dyn, lc = random_system(rng)
    plan = ADRPlan(dyn, lc)
    x0 = 0.01 * rng.standard_normal(lc.nx)
    policy = lambda t, x: 0.01 * rng.standard_normal(lc.nu)  # noqa: E731
    # A box so wide that neither ADR nor the lookahead touch it.
    layer = SafetyLayer(dyn, lc, Box(-1e3, 1e3, (lc.nu,)))
    x = x0.copy()
    for t in range(lc.horizon):
        a = policy(t, x)
        c = layer.correct(t, x, a)
        np.testing.assert_allclose(c.action, plan.correct(t, x, a), atol=1e-6, rtol=0)
        x = dyn.Fs @ x + dyn.Fa @ c.action + dyn.f1


def test_infeasible_within_the_bounds_is_reported_never_as_solved():
    m = particle("openai")
    dyn = m.linearize()
    goal = np.array([1.0, 1.0])
    lc = intermediate_station(m, goal, offset=(0.3, 0.3), at=12, horizon=26).linearize()
    for lookahead in (True, False):
        layer = SafetyLayer(dyn, lc, Box(0.0, 1.0, (5,)), lookahead=lookahead)
        x0 = np.array([-1.0, -1.0, 0.0, 0.0])  # the station (1.3, 1.3) is out of reach
        xs, _, cs = rollout(layer, dyn, x0, lambda t, x: np.full(5, 0.5), 12)
        miss = float(np.linalg.norm(xs[12, :2] - (goal + 0.3)))
        assert miss > 0.1
        assert cs[11].status == "infeasible" and cs[11].missed
        assert cs[11].violation == pytest.approx(miss, rel=1e-9)
        if lookahead:  # known from the first step on
            assert all(c.status == "infeasible" for c in cs)
            best = bounded_minimum(dyn, lc, x0, np.zeros(5), np.ones(5))
            assert cs[0].violation_to_go == pytest.approx(best, abs=1e-6)
            assert miss == pytest.approx(best, abs=1e-6)


def test_sudden_constraints_leave_every_earlier_step_untouched():
    rng = np.random.default_rng(7)
    dyn, lc = random_system(rng, T=5, rows=1)
    t0 = 4
    for action_set in (None, Box(-0.2, 0.2, (lc.nu,))):
        for lookahead in (True, False):
            layer = SafetyLayer(dyn, lc, action_set, lookahead=lookahead, t0=t0)
            x = rng.standard_normal(lc.nx)
            for t in range(t0):
                a = rng.uniform(-0.2, 0.2, lc.nu)  # inside the box: nothing may change it
                c = layer.correct(t, x, a)
                np.testing.assert_array_equal(c.action, a)
                assert c.status == "pass" and c.violation == 0.0
            a = 5.0 * np.ones(lc.nu)
            assert not np.array_equal(layer.correct(t0, x, a).action, a)


def test_future_weight_regularisation_does_not_move_the_current_action():
    # quadprog needs a positive definite Hessian: it gets FUTURE_WEIGHT on the future moves
    # (and on level 1); daqp and clarabel solve the semi-definite problem as it is.
    if "quadprog" not in qpsolvers.available_solvers:
        pytest.skip("quadprog is not installed")
    m = particle("openai")
    dyn = m.linearize()
    lc = intermediate_station(m, np.array([0.4, -0.2]), offset=(0.3, 0.3), at=12, horizon=26)
    lc = lc.linearize()
    D = Box(0.0, 1.0, (5,))
    rng = np.random.default_rng(3)
    looks = {
        s: Lookahead(dyn, lc, D, solver=s, fallback=()) for s in ("daqp", "clarabel", "quadprog")
    }
    assert FUTURE_WEIGHT <= 1e-9
    for _ in range(20):
        x = np.r_[rng.uniform(-1, 1, 2), rng.uniform(-0.3, 0.3, 2)]
        a = rng.uniform(0, 1, 5)
        got = {s: look.solve(x, a) for s, look in looks.items()}
        for s in ("clarabel", "quadprog"):
            np.testing.assert_allclose(got[s].action, got["daqp"].action, atol=1e-6, rtol=0)
            assert got[s].violation_to_go == pytest.approx(got["daqp"].violation_to_go, abs=1e-7)


def test_bad_layer_arguments_raise_typed_errors():
    rng = np.random.default_rng(0)
    dyn, lc = random_system(rng, nu=2)
    with pytest.raises(ConfigError, match="spread"):
        SafetyLayer(dyn, lc, Box(0, 1, (2,)), spread=-1)
    with pytest.raises(DimensionError, match="action_set"):
        SafetyLayer(dyn, lc, Box(0, 1, (3,)))
    with pytest.raises(DimensionError, match="action_set"):
        SafetyLayer(dyn, lc, "box")
    with pytest.raises(DimensionError, match="rtol"):
        SafetyLayer(dyn, lc, rtol=2)
    layer = SafetyLayer(dyn, lc, Box(0, 1, (2,)))
    with pytest.raises(DimensionError, match="a: expected a real array"):
        layer.correct(0, np.zeros(lc.nx), np.zeros(2, dtype=complex))
    with pytest.raises(DimensionError, match="x: expected shape"):
        layer.correct(0, np.zeros(lc.nx + 1), np.zeros(2))


@pytest.mark.parametrize("seed", range(6))
def test_lookahead_with_time_varying_dynamics_and_t0_reaches_the_bounded_minimum(seed):
    rng = np.random.default_rng(500 + seed)
    _, lc = random_system(rng, nx=3, nu=2, T=6)
    steps = [random_system(rng, nx=3, nu=2, T=1)[0] for _ in range(lc.horizon)]
    t0 = 3
    lo, hi = np.full(2, -0.4), np.full(2, 0.4)
    layer = SafetyLayer(steps, lc, Box(lo, hi), t0=t0)
    x0 = rng.standard_normal(3)
    # Oracle: the whole-horizon residual with stage k's own dynamics, by direct stacking.
    T, nu = lc.horizon, 2
    X, xc, rows, offs = np.zeros((3, T * nu)), x0.copy(), [], []
    for k in range(T):
        if lc.Gs[k].shape[0]:
            Mk = lc.Gs[k] @ X
            Mk[:, k * nu : (k + 1) * nu] += lc.Ga[k]
            rows.append(Mk)
            offs.append(lc.Gs[k] @ xc + lc.g1[k])
        d = steps[k]
        X = d.Fs @ X
        X[:, k * nu : (k + 1) * nu] += d.Fa
        xc = d.Fs @ xc + d.f1
    if lc.GsT.shape[0]:
        rows.append(lc.GsT @ X)
        offs.append(lc.GsT @ xc + lc.g1T)
    if not rows:
        pytest.skip("no constraint drawn")
    M, c = np.vstack(rows), np.concatenate(offs)
    best_u = lsq_linear(M, -c, bounds=(np.tile(lo, T), np.tile(hi, T)), tol=1e-13).x
    best = float(np.linalg.norm(M @ best_u + c))
    x, xs, us = x0.copy(), [x0.copy()], []
    for k in range(T):
        a = rng.uniform(-1, 1, nu)
        act = layer.correct(t0 + k, x, a).action
        us.append(act)
        x = steps[k].Fs @ x + steps[k].Fa @ act + steps[k].f1
        xs.append(x.copy())
    reached = float(np.linalg.norm(lc.violation(np.array(xs), np.array(us))))
    assert reached == pytest.approx(best, abs=1e-6)
    assert layer.correct(t0 - 1, x0, np.full(2, 0.1)).status == "pass"


def test_lookahead_accepts_per_step_linear_data_from_the_current_time():
    # What a nonlinear layer does: the remaining constraints and dynamics from t, start=0.
    rng = np.random.default_rng(9)
    dyn, lc = random_system(rng, nx=3, nu=2, T=6, rows=1)
    D = Box(-0.5, 0.5, (2,))
    full = Lookahead(dyn, lc, D, start=2)
    tail = LinearConstraints(lc.Gs[2:], lc.Ga[2:], lc.g1[2:], lc.GsT, lc.g1T)
    fresh = Lookahead([dyn] * tail.horizon, tail, D)
    x, a = rng.standard_normal(3), rng.uniform(-1, 1, 2)
    one, two = full.solve(x, a), fresh.solve(x, a)
    np.testing.assert_allclose(one.actions, two.actions, atol=1e-9)
    assert one.violation_to_go == pytest.approx(two.violation_to_go, abs=1e-12)
    with pytest.raises(DimensionError, match="start"):
        Lookahead(dyn, lc, D, start=99)


@pytest.mark.filterwarnings("error")  # no overflow of squares on the way either
@pytest.mark.parametrize("task", ["keep_straight", "station"])
def test_lookahead_from_a_diverged_state_is_infeasible_inside_the_box(task):
    # States of 1e10 ... 1e300 (a simulation that blew up): far out of reach of any move in
    # the box. Before level 1 was capped, 1e40 made every backend fail ("failed") and 1e160
    # took ~95 s per call at the backends' iteration limits.
    m = particle("openai")
    if task == "keep_straight":
        lc = keep_straight(m).linearize()
    else:
        lc = intermediate_station(m, np.array([0.4, -0.2]), at=12, horizon=26).linearize()
    box = Box(np.zeros(5), np.ones(5))
    layer = SafetyLayer(m.linearize(), lc, box)
    for scale in (1e10, 1e40, 1e160, 1e300):
        for t in (0, 1):
            c = layer.correct(t, np.full(4, scale), np.full(5, 0.5))
            assert c.status == "infeasible", (scale, t, c.attempts)
            assert ("daqp (level 1)", "ok") in c.attempts  # the primary backend, at once
            assert box.contains(c.action, tol=1e-9)
            assert 0.1 * scale <= c.violation_to_go < math.inf


@pytest.mark.parametrize("scale", [1e10, 1e40, 1e160])
def test_an_unbounded_set_from_a_diverged_state_answers_with_an_action_in_the_set(scale):
    # No cap applies (the moves' reach is unbounded); the backends cannot meet their absolute
    # tolerances on plans of that size. The layer must still answer with an action in D and
    # an honest status, on the default chain (daqp, clarabel, piqp: each bounded per call;
    # proxqp, which took 60-170 s per call here, is no longer part of it).
    m = particle("openai")
    lc = intermediate_station(m, np.array([0.4, -0.2]), at=12, horizon=26).linearize()
    box = Box(np.zeros(5), np.full(5, np.inf))
    layer = SafetyLayer(m.linearize(), lc, box)
    for t in (0, 1):
        c = layer.correct(t, np.full(4, scale), np.full(5, 0.5))
        assert c.status in {"failed", "infeasible", "lookahead"}
        assert box.contains(c.action, tol=1e-9)
        assert not any("proxqp" in step + why for step, why in c.attempts)
        if c.status != "failed":
            assert c.violation_to_go < math.inf


@pytest.mark.parametrize("half_width", [1e3, 1e8, 1e10])
def test_a_safe_action_in_a_large_box_is_kept_by_the_lookahead(half_width):
    # The lookahead's QPs run in units of the set's size: a Box(-1e8, 1e8) with a safe action of
    # 5e7 was "failed" (zeros) before, every backend missing its absolute tolerance.
    m = particle("openai")
    box = Box(-half_width, half_width, (5,))
    layer = SafetyLayer(m.linearize(), keep_straight(m).linearize(), box)
    a = np.full(5, 0.5 * half_width)  # in the box; from x = 0 it meets v_y(x_1) = 0
    c = layer.correct(0, np.zeros(4), a)
    assert c.status == "lookahead" and box.contains(c.action, tol=1e-9 * half_width)
    np.testing.assert_allclose(c.action, a, rtol=1e-12)
    assert c.violation_to_go <= layer.threshold(0, np.zeros(4))


@pytest.mark.parametrize("lookahead", [True, False], ids=["lookahead", "one-step"])
def test_huge_inputs_on_half_unbounded_and_huge_boxes_stay_finite_and_in_the_set(lookahead):
    m = particle("openai")
    dyn, lc = m.linearize(), keep_straight(m).linearize()
    big = np.finfo(np.float64).max
    half = Box(np.zeros(5), np.full(5, np.inf))
    layer = SafetyLayer(dyn, lc, half, lookahead=lookahead)
    # a coordinate of -F below a finite bound: its projection is 0 (was 5e302, the QPs'
    # unit taken from the input's gap before it was brought near the set)
    c = layer.correct(11, np.zeros(4), np.array([-big, 0.0, 0.0, 0.0, 0.0]))
    np.testing.assert_array_equal(c.action, np.zeros(5))
    for a in ([big, -1.0, 0, 0, 0], [big, -big, 0, 0, 0]):  # NaN before (inf * 0)
        for t in (0, 11):
            c = layer.correct(t, np.zeros(4), np.array(a, dtype=float))
            assert np.isfinite(c.action).all() and half.contains(c.action, tol=1e-9)
    huge = Box(-1e300, 1e300, (5,))
    assert huge.bounding_box().radius == pytest.approx(np.sqrt(5) * 1e300, rel=1e-15)
    c = SafetyLayer(dyn, lc, huge, lookahead=lookahead).correct(0, np.zeros(4), np.full(5, big))
    assert np.isfinite(c.action).all() and huge.contains(c.action, tol=1e291)


def test_one_step_at_the_terminal_time_reports_the_terminal_residual_inside_or_outside_the_set():
    """At the terminal time no action moves the terminal rows: the violation is the residual
    to go whether or not the policy's action lies in the set (the projected path reported 0
    and "projected")."""
    from adrctl.models.linear import LinearConstraints, LinearDynamics
    from adrctl.solvers import Box, SafetyLayer

    dynamics = LinearDynamics(np.eye(1), np.eye(1))
    none = [np.zeros((0, 1))] * 2
    constraints = LinearConstraints(none, none, [np.zeros(0)] * 2, np.eye(1), np.array([-3.0]))
    x = np.array([2.0])  # the terminal row x - 3 = 0 is missed by 1
    free = SafetyLayer(dynamics, constraints)
    bounded = SafetyLayer(dynamics, constraints, Box(-1, 1, (1,)), lookahead=False)
    for layer in (free, bounded):
        for a in (0.5, 5.0):  # inside the box, and outside it (the projected path)
            c = layer.correct(2, x, np.array([a]))
            assert (c.status, c.violation, c.violation_to_go) == ("infeasible", 1.0, 1.0), (a, c)


@pytest.mark.filterwarnings("error")  # no overflow warning either
@pytest.mark.parametrize("scale", [1e154, 1e200, 1e300])
@pytest.mark.parametrize("mode", ["unbounded", "one-step", "lookahead"])
def test_constraint_rows_of_1e154_and_more_are_corrected_as_the_same_rows_of_size_1(scale, mode):
    """Squares of such rows overflow: their norms were inf, every rank 0, and the layer passed
    the policy's action with violation 0 (the lookahead raised a bare OverflowError)."""
    d = LinearDynamics(np.eye(2), np.eye(2))
    x, a = np.array([0.1, 0.2]), np.array([0.3, 0.7])
    kwargs: dict = {}
    if mode != "unbounded":
        kwargs = {"action_set": Box(-1.0, 1.0, (2,)), "lookahead": mode == "lookahead"}

    def rows(s: float) -> LinearConstraints:
        return LinearConstraints(
            [s * np.array([[1.0, 2.0]])], [s * np.array([[1.0, -1.0]])], [s * np.array([0.5])]
        )

    want = SafetyLayer(d, rows(1.0), **kwargs).correct(0, x, a)
    got = SafetyLayer(d, rows(scale), **kwargs).correct(0, x, a)
    assert got.status == want.status and want.status != "pass"
    np.testing.assert_allclose(got.action, want.action, rtol=0, atol=1e-15)
    # the constraint x0 + 2 x1 + a0 - a1 + 0.5 = 0 holds for the corrected action
    assert abs(x[0] + 2 * x[1] + got.action[0] - got.action[1] + 0.5) < 1e-15
    assert got.violation <= 1e-15 * scale


def _terminal_problem(seed: int = 3) -> tuple[list[LinearDynamics], LinearConstraints]:
    rng = np.random.default_rng(seed)
    nx, nu, T = 3, 3, 4
    dyns = [
        LinearDynamics(
            np.eye(nx) + 0.2 * rng.standard_normal((nx, nx)),
            rng.standard_normal((nx, nu)),
            0.1 * rng.standard_normal(nx),
        )
        for _ in range(T)
    ]
    none = ([np.zeros((0, nx))] * T, [np.zeros((0, nu))] * T, [np.zeros(0)] * T)
    return dyns, LinearConstraints(*none, rng.standard_normal((2, nx)) / 2, rng.standard_normal(2))


@pytest.mark.parametrize("lookahead", [True, False])
def test_huge_actions_are_brought_near_a_box_unbounded_somewhere(lookahead):
    # the threshold was FAR times the box's radius, infinite here: 1e300 reached the QPs raw
    # ("failed" with a wrong action, or a SolverError) while bring_near(1e300) was solved
    dyns, cons = _terminal_problem()
    box = Box([0.2, -1.0, -np.inf], [0.2, 1.0, 0.5])
    layer = SafetyLayer(dyns, cons, box, lookahead=lookahead)
    x = np.random.default_rng(0).standard_normal(3)
    a = np.array([1e300, -1e300, 1e300])
    for k in range(3):
        got, near = layer.correct(k, x, a), layer.correct(k, x, box.bring_near(a))
        assert got.status == near.status != "failed"
        np.testing.assert_array_equal(got.action, near.action)
        assert box.contains(got.action)


def test_a_huge_action_keeps_its_direction_towards_a_polytope():
    # clipping each coordinate turned (1e9, 2e9) into the direction (1, 1): its projection onto
    # the triangle a1 + a2 <= 1, a >= 0 came out (0.5, 0.5) instead of the vertex (0, 1)
    tri = Polytope(np.array([[1.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]), np.array([1.0, 0.0, 0.0]))
    nothing = LinearConstraints([np.zeros((0, 2))], [np.zeros((0, 2))], [np.zeros(0)])
    dyn = LinearDynamics(np.eye(2), np.eye(2))
    for lookahead in (True, False):
        layer = SafetyLayer(dyn, nothing, tri, lookahead=lookahead)
        for a in ([1e9, 2e9], [1e300, 2e300], [1e5, 2e5]):
            np.testing.assert_allclose(layer.correct(0, np.zeros(2), a).action, [0, 1], atol=1e-9)
    near = tri.bring_near(np.array([[1e9, 2e9], [0.3, 0.2]]))  # rows; one already near
    np.testing.assert_array_equal(near[1], [0.3, 0.2])
    d = near[0] - tri.bounding_box().center
    assert d[1] / d[0] == pytest.approx((2e9 - 0.5) / (1e9 - 0.5), rel=1e-12)


def test_a_failed_level_one_leaves_the_violation_to_go_unknown_not_raised():
    dyns, cons = _terminal_problem()
    layer = SafetyLayer(
        dyns, cons, Box(-1.0, 1.0, (3,)), fallback=(), solver_options={"daqp": {"iter_limit": 1}}
    )
    x = 50.0 * np.random.default_rng(1).standard_normal(3)
    assert layer.correct(0, x, np.zeros(3)).status == "failed"
    assert math.isnan(layer.violation_to_go(0, x))


@pytest.mark.parametrize(
    ("options", "match"),
    [
        (
            {"spread": 10**400},
            r"^spread: expected a finite number >= 0, got an integer of 1329 bits$",
        ),
        ({"tol": 10**400}, r"^tol: expected a finite number > 0, got an integer of 1329 bits$"),
        ({"tol": -1.0}, r"^tol: expected a finite number > 0, got -1.0$"),
        ({"metric": np.ones((2, 2))}, r"^metric: expected 'paper' or 'residual', got ndarray$"),
    ],
)
def test_hostile_numbers_and_types_are_typed_one_line_errors(options, match):
    dyn = LinearDynamics(np.eye(2), np.eye(2))
    cons = LinearConstraints([np.eye(2)], [np.eye(2)], [np.ones(2)])
    with pytest.raises(ConfigError, match=match):
        SafetyLayer(dyn, cons, Box(-1, 1, (2,)), **options)
    with pytest.raises(
        DimensionError, match=r"^rtol: expected a float in \(0, 1\), got an integer"
    ):
        SafetyLayer(dyn, cons, Box(-1, 1, (2,)), rtol=10**400)


@pytest.mark.filterwarnings("error")  # no numpy overflow warning either
def test_small_numpy_integer_times_do_not_wrap_without_a_set():
    # t - t0 was computed in the time's own dtype: int8(5) - 300 raised OverflowError, and
    # int8(-120) - t0 wrapped around (with overflow warnings)
    dyn = LinearDynamics(np.eye(2), np.eye(2))
    cons = LinearConstraints([np.eye(2)], [np.eye(2)], [np.ones(2)])
    a = np.array([0.3, -0.2])
    for t, t0 in ((np.int8(5), 300), (np.uint8(5), 300), (np.int8(-120), 10)):
        c = SafetyLayer(dyn, cons, t0=t0).correct(t, np.zeros(2), a)
        assert c.status == "pass" and c.violation == 0.0
        np.testing.assert_array_equal(c.action, a)


def test_one_step_meets_the_constraints_whatever_the_free_part_of_the_action():
    # a0 + a1 = 1, a0 in [-1, 1], a1 unbounded: the one-step answer is (-1, 2) for any policy
    # action pushing a1 up. A policy action of 1e7 along a1 gave (-1, 4e6), violation 4e6,
    # "infeasible"; on a bounded box the constraint part lost eps |a| (1e-10 at 1e6).
    dyn = LinearDynamics(Fs=[[1.0]], Fa=[[1.0, 1.0]])
    lc = LinearConstraints(Gs=[[[0.0]]], Ga=[[[1.0, 1.0]]], g1=[[-1.0]])
    half = SafetyLayer(dyn, lc, Box([-1.0, -np.inf], [1.0, np.inf]), lookahead=False)
    for s in (1e2, 1e7, 1e8):
        c = half.correct(0, np.zeros(1), np.array([0.0, s]))
        assert c.status == "projected" and c.violation <= 1e-14
        np.testing.assert_allclose(c.action, [-1.0, 2.0], atol=1e-9)
    box = SafetyLayer(dyn, lc, Box([-1.0, -1.0], [1.0, 1.0]), lookahead=False)
    for s in (1e2, 1e6, 1e12, 1e300):
        c = box.correct(0, np.zeros(1), np.array([0.0, s]))
        assert c.status == "projected" and c.violation <= 1e-14
        np.testing.assert_allclose(c.action, [0.0, 1.0], atol=1e-14)


def test_threshold_and_correct_rows_with_layers_check_their_states():
    m = particle("openai")
    layer = SafetyLayer(m.linearize(), keep_straight(m).linearize())
    assert layer.threshold(3, [0.0, 0.0, 0.0, 0.0]) == layer.threshold(3, np.zeros(4))
    for bad, want in (("abc", "a real array"), ([np.nan] * 4, "finite"), ([np.inf] * 4, "finite"),
                      (np.zeros(3), r"shape \(4,\)")):  # fmt: skip
        with pytest.raises(DimensionError, match="x: expected " + want):
            layer.threshold(3, bad)
    for X in (None, 1.0, np.zeros((2, 3))):  # a raw TypeError with `layers` before
        with pytest.raises(DimensionError, match="X: expected"):
            layer.correct_rows(1, X, np.zeros((2, 5)), [layer, layer])


@pytest.mark.parametrize("bounded", [True, False], ids=["set", "no set"])
def test_solver_options_of_backends_that_never_run_are_refused(bounded):
    # options for a backend outside the chain (or misspelt) were ignored silently; without a
    # set, solver_options=[1] was accepted
    m = particle("openai")
    dyn, lc = m.linearize(), keep_straight(m).linearize()
    box = Box(np.zeros(5), np.ones(5)) if bounded else None
    for kw in ({"solver_options": {"osqp": {}}, "fallback": ()}, {"solver_options": {"DAQP": {}}}):
        with pytest.raises(
            SolverError, match=r"solver_options: backends \['(osqp|DAQP)'\] are not"
        ):
            SafetyLayer(dyn, lc, box, **kw)
    with pytest.raises(SolverError, match="solver_options: expected a mapping"):
        SafetyLayer(dyn, lc, box, solver_options=[1])  # type: ignore[arg-type]
    SafetyLayer(dyn, lc, box, solver_options={"daqp": {"eps_prox": 0.0}}, fallback=())


def test_one_step_with_a_far_constraint_part_keeps_the_answer_of_the_set_brought_near():
    # the constraint part given apart was not brought near: from x = 1e17 every backend
    # failed (SolverError), and 1e16 gave another action than before
    m = particle("openai")
    lc = intermediate_station(m, goal=np.array([0.5, 0.5])).linearize()
    layer = SafetyLayer(m.linearize(), lc, Box(np.zeros(5), np.ones(5)), lookahead=False)
    near = layer.correct(11, np.array([1e3, 0.0, 0.0, 0.0]), np.full(5, 0.5)).action
    for s in (1e16, 1e17, 1e50):
        c = layer.correct(11, np.array([s, 0.0, 0.0, 0.0]), np.full(5, 0.5))
        box = Box(np.zeros(5), np.ones(5))  # within the projector's acceptance (10 tol)
        assert c.status == "infeasible" and box.violation(c.action) <= 1e-8
        np.testing.assert_allclose(c.action, near, atol=1e-6)
