"""NonlinearSafetyLayer: constraints that hold on the CasADi model, against IPOPT and ADRPlan."""

from __future__ import annotations

import warnings

import casadi as cs
import numpy as np
import pytest

from adrctl.errors import ConfigError, DimensionError, ModelError
from adrctl.models import (
    ConstraintSchedule,
    SymbolicModel,
    cartpole,
    cartpole_upright,
    double_integrator,
    hover_thrust,
    planar_quadrotor,
    quadrotor_altitude,
)
from adrctl.solvers import ADRPlan, Box, SafetyLayer
from adrctl.solvers.nonlinear import NonlinearityWarning, NonlinearSafetyLayer

H = hover_thrust()


def ipopt_filter(model, schedule, k, x, a, spread, lower=None, upper=None, least_squares=False):
    """Independent oracle: the layer's problem over the remaining horizon, solved by IPOPT."""
    T = schedule.horizon
    n = T - k
    opti = cs.Opti()
    U = opti.variable(model.nu, n)
    step = model.function()
    rows = [
        cs.Function(f"g{t}", [model.x, model.u], [schedule.expression(t)]) for t in range(T + 1)
    ]
    xs, c = [cs.DM(x)], []
    for j in range(n):
        c.append(rows[k + j](xs[-1], U[:, j]))
        xs.append(step(xs[-1], U[:, j]))
    c.append(rows[T](xs[-1], cs.DM.zeros(model.nu)))
    c = cs.vertcat(*c)
    A = cs.repmat(cs.DM(a), 1, n)
    w = cs.DM([1.0] + [spread] * (n - 1)).T
    if least_squares:
        opti.minimize(cs.sumsqr(c))
    else:
        opti.minimize(cs.sum2(w * cs.sum1((U - A) ** 2)))
        opti.subject_to(c == 0)
    if lower is not None:
        opti.subject_to(opti.bounded(lower, U, upper))
    opti.set_initial(U, A)
    opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.tol": 1e-12, "ipopt.sb": "yes"}
    opti.solver("ipopt", opts)
    sol = opti.solve()
    return np.array(sol.value(U)).reshape(model.nu, n).T, float(np.linalg.norm(sol.value(c)))


def quadrotor_episodes(layer, episodes, seed=0, spread_thrust=0.3):
    """Random thrusts hover ± 30 %, corrected at the real state on the RK4 model."""
    m, rng = layer.model, np.random.default_rng(seed)
    violations, thrusts, statuses = [], [], set()
    for _ in range(episodes):
        x, xs, us = np.zeros(6), [np.zeros(6)], []
        layer.reset()
        for t in range(20):
            a = H * rng.uniform(1 - spread_thrust, 1 + spread_thrust, 2)
            c = layer.correct(t, x, a)
            statuses.add(c.status)
            us.append(c.action)
            x = m.step(x, c.action)
            xs.append(x)
        X = np.array(xs)
        violations.append(np.sqrt((X[20, 1] - 1.0) ** 2 + np.sum(X[5:11, 2] ** 2)))
        thrusts.append(np.array(us))
    return np.array(violations), np.array(thrusts), statuses


def test_quadrotor_targets_hold_on_the_true_model_over_200_episodes():
    m = planar_quadrotor()
    layer = NonlinearSafetyLayer(m, quadrotor_altitude(m))
    violations, thrusts, statuses = quadrotor_episodes(layer, 200)
    assert np.median(violations) <= 1e-9
    assert np.percentile(violations, 95) <= 1e-6
    assert thrusts.max() <= 10 * H
    assert statuses == {"exact"}


def test_quadrotor_targets_hold_with_a_thrust_box():
    m = planar_quadrotor()
    layer = NonlinearSafetyLayer(m, quadrotor_altitude(m), Box(0.0, 4 * H, (2,)))
    violations, thrusts, _ = quadrotor_episodes(layer, 40, seed=1)
    assert np.median(violations) <= 1e-9 and np.percentile(violations, 95) <= 1e-6
    assert thrusts.min() >= -1e-9 and thrusts.max() <= 4 * H + 1e-9


def test_unreachable_altitude_in_the_box_reaches_the_bounded_least_squares_minimum():
    m = planar_quadrotor()
    s = quadrotor_altitude(m, altitude=3.0)  # 1.5 x hover lifts at most 0.5 g: about 2.45 m in 1 s
    box = Box(0.0, 1.5 * H, (2,))
    _, best = ipopt_filter(m, s, 0, np.zeros(6), np.full(2, H), 1.0, 0.0, 1.5 * H, True)
    layer = NonlinearSafetyLayer(m, s, box)
    rng = np.random.default_rng(3)
    for _ in range(3):
        x, statuses = np.zeros(6), set()
        layer.reset()
        for t in range(20):
            c = layer.correct(t, x, H * rng.uniform(0.7, 1.3, 2))
            statuses.add(c.status)
            assert box.contains(c.action, tol=1e-9)
            x = m.step(x, c.action)
        assert abs(abs(x[1] - 3.0) - best) <= 1e-6 * (1 + best)
        assert statuses == {"infeasible"}


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("altitude", [1e40, 1e160])
def test_a_diverged_altitude_is_infeasible_inside_the_box(altitude):
    # Far out of reach: the re-plan's level 1 is capped (it failed on every backend before).
    m = planar_quadrotor()
    box = Box(0.0, 4 * H, (2,))
    layer = NonlinearSafetyLayer(m, quadrotor_altitude(m), box)
    x = np.zeros(6)
    x[1], x[4] = altitude, -altitude
    c = layer.correct(0, x, np.full(2, H))
    # in D to the layer's acceptance, 10 tol times the set's scale (a fallback's point may
    # sit 1.5e-9 outside)
    assert c.status == "infeasible" and box.contains(c.action, tol=10 * 1e-9 * 4 * H)
    assert np.isfinite(c.violation_to_go)


def test_actions_near_the_float64_maximum_are_brought_near_the_box_first():
    # was an untyped scipy ValueError ("array must not contain infs or NaNs")
    m = planar_quadrotor()
    box = Box(0.0, 4 * H, (2,))
    layer = NonlinearSafetyLayer(m, quadrotor_altitude(m), box)
    big = np.finfo(np.float64).max
    for a in ([big, big], [-big, -big], [1e300, -1e300]):
        layer.reset()
        c = layer.correct(0, np.zeros(6), np.array(a))
        assert c.status == "exact" and box.contains(c.action, tol=1e-7)
        near = layer.correct(0, np.zeros(6), box.bring_near(np.array(a)))
        np.testing.assert_allclose(c.action, near.action, atol=1e-9)


def test_reachable_altitude_with_an_active_box_is_met_inside_the_box():
    m = planar_quadrotor()
    s = quadrotor_altitude(m, altitude=2.0)
    box = Box(0.0, 1.5 * H, (2,))
    layer = NonlinearSafetyLayer(m, s, box)
    x, rng, top = np.zeros(6), np.random.default_rng(4), 0.0
    for t in range(20):
        c = layer.correct(t, x, H * rng.uniform(0.7, 1.3, 2))
        assert box.contains(c.action, tol=1e-9)
        top = max(top, float(c.action.max()))
        x = m.step(x, c.action)
    assert top >= 1.5 * H - 1e-6  # the bound was active
    assert abs(x[1] - 2.0) <= 1e-8


@pytest.mark.parametrize(("k", "spread"), [(0, 1.0), (8, 1.0), (14, 0.3), (16, 3.0)])
def test_correction_equals_the_ipopt_solution_of_the_same_problem(k, spread):
    m = planar_quadrotor()
    s = quadrotor_altitude(m)
    rng = np.random.default_rng(k)
    layer = NonlinearSafetyLayer(m, s, spread=spread)
    x = np.zeros(6)  # reach stage k through the layer, so the remaining constraints can be met
    for t in range(k):
        x = m.step(x, layer.correct(t, x, H * rng.uniform(0.7, 1.3, 2)).action)
    a = H * rng.uniform(0.7, 1.3, 2)
    U, _ = ipopt_filter(m, s, k, x, a, spread)
    layer.reset()  # no warm start: the layer and IPOPT both start from the policy action
    c = layer.correct(k, x, a)
    assert c.status == "exact" and c.nonlinear_residual <= 1e-10
    np.testing.assert_allclose(c.action, U[0], atol=1e-6)


def test_on_a_linear_model_without_spread_it_is_adrs_correction():
    m = double_integrator()
    T = 8
    s = ConstraintSchedule(m, T).add(m.x[0] - 1.0, at="terminal").add(m.x[3], at=range(3, 5))
    plan = ADRPlan(m.linearize(), s.linearize())
    layer = NonlinearSafetyLayer(m, s, spread=0.0)
    rng = np.random.default_rng(0)
    x = np.array([0.2, -0.1, 0.3, 0.1])
    for t in range(T):
        a = rng.normal(size=m.nu)
        c = layer.correct(t, x, a)
        np.testing.assert_allclose(c.action, plan.correct(t, x, a), atol=1e-9)
        x = m.step(x, c.action)
    assert abs(x[0] - 1.0) <= 1e-10


def test_cartpole_upright_holds_from_starts_near_upright():
    m = cartpole()
    layer = NonlinearSafetyLayer(m, cartpole_upright(m))
    rng = np.random.default_rng(0)
    finals = []
    for _ in range(5):
        x = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.1, 0.1), 0.0, 0.0])
        layer.reset()
        for t in range(50):
            x = m.step(x, layer.correct(t, x, rng.uniform(-5, 5, 1)).action)
        finals.append(np.linalg.norm(x[:2]))
    assert max(finals) <= 1e-9


def test_too_few_iterations_says_not_converged():
    m = planar_quadrotor()
    layer = NonlinearSafetyLayer(m, quadrotor_altitude(m), iterations=1)
    c = layer.correct(0, np.zeros(6), np.array([1.3, 0.7]) * H)
    assert c.status == "not converged" and c.iterations == 1
    assert c.nonlinear_residual > layer.tol


def test_greedy_correction_warns_that_it_left_the_linear_region():
    m = planar_quadrotor()
    layer = NonlinearSafetyLayer(m, quadrotor_altitude(m), spread=0.0)
    rng = np.random.default_rng(0)
    x, flagged = np.zeros(6), []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for t in range(20):
            c = layer.correct(t, x, H * rng.uniform(0.7, 1.3, 2))
            flagged.append(c.outside_linear_region)
            x = m.step(x, c.action)
    assert any(flagged)
    assert any(issubclass(w.category, NonlinearityWarning) for w in caught)


def test_steps_before_t0_and_after_the_horizon_pass_unchanged():
    m = planar_quadrotor()
    layer = NonlinearSafetyLayer(m, quadrotor_altitude(m), t0=5)
    a = np.array([1.1, 0.9]) * H
    for t in (0, 4, 26, 30):
        c = layer.correct(t, np.zeros(6), a)
        assert c.status == "pass" and np.array_equal(c.action, a) and c.action is not a
    # t0 + T = 25, the terminal time: the action passes, the terminal row is measured
    c = layer.correct(25, np.zeros(6), a)
    assert np.array_equal(c.action, a) and c.status == "infeasible" and c.violation > 0
    assert layer.correct(5, np.zeros(6), a).status == "exact"


def test_the_terminal_time_reports_the_terminal_rows_as_the_linear_layer():
    """At t = T no action is left: the status and violation are the terminal rows' residual
    (it was "pass" with violation 0 whatever the state), as `SafetyLayer` on the same data."""
    x, u = cs.SX.sym("x", 2), cs.SX.sym("u", 1)
    m = SymbolicModel.discrete(x, u, cs.vertcat(x[0] + 0.1 * x[1], x[1] + 0.1 * u[0]))
    for horizon in (3, 0):
        s = ConstraintSchedule(m, horizon).add(x[0] - 1.0, at="terminal")
        nonlinear, linear = NonlinearSafetyLayer(m, s), SafetyLayer(m.linearize(), s.linearize())
        for state, status, residual in (([0.0, 0.0], "infeasible", 1.0), ([1.0, 5.0], "pass", 0.0)):
            got = nonlinear.correct(horizon, np.array(state), np.array([0.3]))
            want = linear.correct(horizon, np.array(state), np.array([0.3]))
            assert (got.status, want.status) == (status, status)
            assert got.violation == pytest.approx(residual) == want.violation
            assert got.violation_to_go == got.violation
            np.testing.assert_array_equal(got.action, [0.3])


def test_bad_options_and_inputs_raise_typed_errors():
    m = planar_quadrotor()
    s = quadrotor_altitude(m)
    with pytest.raises(ConfigError, match=r"spread: expected a finite number in \[0, inf\)"):
        NonlinearSafetyLayer(m, s, spread=-1.0)
    with pytest.raises(ConfigError, match=r"iterations: expected an integer >= 1"):
        NonlinearSafetyLayer(m, s, iterations=0)
    # NaN passed the old `value < 0` test (a bare numpy ValueError in the QPs, or a wrong
    # "not converged"); numpy numbers are accepted as Python ones
    for name in ("spread", "tol", "step_tol", "trust", "rtol"):
        for bad in (float("nan"), float("inf")):
            with pytest.raises(ConfigError, match=rf"{name}: expected a finite number"):
                NonlinearSafetyLayer(m, s, **{name: bad})
    layer = NonlinearSafetyLayer(m, s, iterations=np.int64(5), rtol=np.float32(1e-6))
    assert layer.iterations == 5 and type(layer.iterations) is int
    with pytest.raises(DimensionError, match="action_set: expected 2 actions"):
        NonlinearSafetyLayer(m, s, Box(0, 1, (3,)))
    with pytest.raises(DimensionError, match=r"a: expected shape \(2,\)"):
        NonlinearSafetyLayer(m, s).correct(0, np.zeros(6), np.zeros(3))


def test_constraints_added_after_the_layer_was_built_are_refused_not_ignored():
    # the layer holds the schedule's rows at construction; a later `add` was ignored silently
    m = planar_quadrotor()
    sched = quadrotor_altitude(m)
    layer = SafetyLayer.from_model(m, sched)
    before = layer.correct(0, np.zeros(6), np.full(2, H))
    assert before.status in ("exact", "projected")
    sched.add(m.x[0] - 0.2, at=1, name="px")
    with pytest.raises(ModelError, match=r"^schedule: 1 constraint\(s\) were added after"):
        layer.correct(0, np.zeros(6), np.full(2, H))
    fresh = SafetyLayer.from_model(m, sched)  # a new layer uses them
    c = fresh.correct(0, np.zeros(6), np.full(2, H))
    assert abs(m.step(np.zeros(6), c.action)[0] - 0.2) <= 1e-8


def test_a_step_no_constraint_depends_on_still_keeps_the_action_in_the_set():
    # after the last stage constraint (and before the remaining ones can be affected) the
    # layer passed the policy's action unchanged, far outside the box, as "pass"
    m = planar_quadrotor()
    sched = ConstraintSchedule(m, 20).add(m.x[2], at=5)
    box = Box(0.0, 4 * H, (2,))
    layer = SafetyLayer.from_model(m, sched, box)
    for t in (5, 10, 20, 25):
        c = layer.correct(t, np.zeros(6), np.array([1e6, -50.0]))
        assert c.status == "projected"
        np.testing.assert_allclose(c.action, [4 * H, 0.0], rtol=0, atol=1e-9)
    inside = layer.correct(10, np.zeros(6), np.array([1.0, 2.0]))
    assert inside.status == "pass"
    np.testing.assert_array_equal(inside.action, [1.0, 2.0])


def test_a_feasible_previous_plan_is_never_given_up_for_an_infeasible_end():
    # seed 25 under +-1e6 thrusts: at t = 9 the steps ended "infeasible" (level missed by
    # 0.086 at t = 10, altitude by 0.041) although the shifted previous plan met everything
    import gymnasium as gym

    import adrctl.rl  # noqa: F401 - registers the environments

    env = gym.make("adrctl/PlanarQuadrotor-v0").unwrapped
    m, sched = env.model, env.schedule
    lo, hi = env.action_space.low.astype(float), env.action_space.high.astype(float)
    layer = SafetyLayer.from_model(m, sched, Box(lo, hi), tol=1e-9)
    env.reset(seed=25)
    x = env.state.copy()
    rng = np.random.default_rng(25)
    xs, statuses = [x], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NonlinearityWarning)
        for t in range(20):
            c = layer.correct(t, x, rng.choice([-1.0, 1.0], size=2) * 1e6)
            statuses.append(c.status)
            x = m.step(x, c.action)
            xs.append(x)
    X = np.array(xs)
    assert set(statuses) == {"exact"}
    assert abs(X[20, 1] - 1.0) <= 1e-8 and np.abs(X[5:11, 2]).max() <= 1e-8
