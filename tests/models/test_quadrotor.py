"""planar_quadrotor, its task, cartpole_upright, ConstraintSchedule.expression, HorizonFunctions."""

from __future__ import annotations

import casadi as cs
import numpy as np
import pytest

from adrctl.errors import ModelError
from adrctl.models import (
    ConstraintSchedule,
    cartpole,
    cartpole_upright,
    double_integrator,
    hover_thrust,
    particle,
    planar_quadrotor,
    quadrotor_altitude,
)
from adrctl.models.horizon import HorizonFunctions
from adrctl.models.quadrotor import ARM, GRAVITY, INERTIA, MASS


def test_hover_thrust_is_half_the_weight_and_an_equilibrium():
    m = planar_quadrotor()
    h = hover_thrust()
    assert h == pytest.approx(MASS * GRAVITY / 2) and h == pytest.approx(2.4525)
    x = np.array([0.3, 1.0, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(m.step(x, [h, h]), x, atol=1e-15)


def test_free_fall_matches_constant_acceleration_exactly():
    m = planar_quadrotor()
    x = m.step(np.zeros(6), [0.0, 0.0])  # RK4 is exact for a constant acceleration
    dt = m.dt
    np.testing.assert_allclose(x, [0, -GRAVITY * dt**2 / 2, 0, 0, -GRAVITY * dt, 0], atol=1e-15)


def test_ode_matches_the_rigid_body_equations():
    m = planar_quadrotor(method="euler", dt=1e-3)
    x = np.array([0.1, 0.2, 0.4, -0.3, 0.5, 0.7])
    u = np.array([3.0, 1.5])
    f = u.sum()
    xdot = np.array(
        [x[3], x[4], x[5], -f * np.sin(x[2]) / MASS, f * np.cos(x[2]) / MASS - GRAVITY,
         ARM * (u[0] - u[1]) / INERTIA]
    )  # fmt: skip
    np.testing.assert_allclose(m.step(x, u), x + 1e-3 * xdot, rtol=1e-14, atol=1e-15)


def test_bad_quadrotor_parameters_raise_model_error():
    with pytest.raises(ModelError, match="mass: expected a finite positive value"):
        planar_quadrotor(mass=0.0)


def test_quadrotor_task_places_level_and_altitude_rows():
    m = planar_quadrotor()
    s = quadrotor_altitude(m)
    assert s.horizon == 20
    assert [s.rows(t) for t in range(21)] == [0] * 5 + [1] * 6 + [0] * 9 + [1]
    x = np.array([0.0, 0.7, 0.2, 0.0, 0.0, 0.0])
    f = cs.Function("g", [m.x, m.u], [s.expression(20), s.expression(7)])
    g20, g7 = (float(v) for v in f(x, np.zeros(2)))
    assert g20 == pytest.approx(-0.3) and g7 == pytest.approx(0.2)
    assert s.expression(0).shape == (0, 1)


def test_tasks_refuse_the_wrong_model():
    with pytest.raises(ModelError, match="expected a planar quadrotor"):
        quadrotor_altitude(particle())
    with pytest.raises(ModelError, match="expected a cart-pole"):
        cartpole_upright(planar_quadrotor())


def test_cartpole_task_constrains_cart_and_pole_at_the_end():
    s = cartpole_upright(cartpole())
    assert s.horizon == 50 and s.rows(50) == 2 and sum(s.rows(t) for t in range(50)) == 0


def test_expression_refuses_steps_outside_the_horizon():
    s = quadrotor_altitude(planar_quadrotor())
    with pytest.raises(ModelError, match=r"expected a time step in 0\.\.20"):
        s.expression(21)


@pytest.mark.parametrize("k", [0, 7, 19])
def test_horizon_functions_match_rollout_and_finite_differences(k):
    m = planar_quadrotor()
    s = quadrotor_altitude(m)
    H = HorizonFunctions(m, s)
    rng = np.random.default_rng(k)
    n = 20 - k
    x = rng.normal(scale=0.1, size=6)
    U = hover_thrust() * rng.uniform(0.7, 1.3, 2 * n)
    c, J, X = (np.array(v) for v in H.residual(k)(x, U))
    xs = m.rollout(x, U.reshape(n, 2))
    np.testing.assert_allclose(X.T, xs, atol=1e-13)
    expected = [xs[j - k, 2] for j in range(max(k, 5), 11)] + [xs[-1, 1] - 1.0]
    np.testing.assert_allclose(c.ravel(), expected, atol=1e-13)
    eps = 1e-6
    fd = np.empty_like(J)
    for i in range(U.size):
        dU = np.zeros_like(U)
        dU[i] = eps
        plus = np.array(H.residual(k)(x, U + dU)[0]).ravel()
        minus = np.array(H.residual(k)(x, U - dU)[0]).ravel()
        fd[:, i] = (plus - minus) / (2 * eps)
    np.testing.assert_allclose(J, fd, atol=1e-7)
    assert H.remaining_rows(k) == c.size


def test_horizon_functions_refuse_a_schedule_of_another_model():
    with pytest.raises(ModelError, match="schedule: built on another model object"):
        HorizonFunctions(planar_quadrotor(), ConstraintSchedule(double_integrator(), 3))


def test_small_horizon_functions_get_cse_and_large_ones_keep_their_plain_build(monkeypatch):
    """CSE (fewer instructions, the same numbers) up to `CSE_MAX_INSTRUCTIONS`; above it the
    function is kept as built (CSE's build time grows with the size: minutes on the
    cart-pole's T = 50 Newton functions)."""
    import adrctl.models.horizon as horizon

    m = planar_quadrotor()
    s = quadrotor_altitude(m)
    x = np.array([0.1, 0.9, 0.05, 0.2, -0.1, 0.02])
    U = hover_thrust() * (1.0 + 0.1 * np.sin(np.arange(2 * s.horizon)))
    lam = np.cos(np.arange(HorizonFunctions(m, s).remaining_rows(0)))
    small = HorizonFunctions(m, s).newton(0)
    monkeypatch.setattr(horizon, "CSE_MAX_INSTRUCTIONS", small.n_instructions() - 1)
    plain = HorizonFunctions(m, s).newton(0)  # now above the limit: no CSE
    assert small.n_instructions() < 0.95 * plain.n_instructions()
    for got, want in zip(small(x, U, lam), plain(x, U, lam), strict=True):
        np.testing.assert_allclose(np.array(got), np.array(want), rtol=1e-12, atol=1e-12)


def test_remaining_rows_refuses_a_stage_outside_the_horizon():
    m = planar_quadrotor()
    H = HorizonFunctions(m, quadrotor_altitude(m))
    assert H.remaining_rows(0) == sum(H.rows)
    for k in (-1, 20, 1.5, True):  # -1 counted the last stage's rows (1) before
        with pytest.raises(ModelError, match="k: expected"):
            H.remaining_rows(k)


def test_horizon_functions_refuse_a_grown_schedule_and_evaluators_bad_arguments():
    from adrctl.errors import DimensionError
    from adrctl.models.horizon import Evaluator

    m = planar_quadrotor()
    s = quadrotor_altitude(m)
    H = HorizonFunctions(m, s)
    H.residual(0)
    s.add(m.x[0], at=5)  # residual(k) returned the stale function silently
    for call in (lambda: H.residual(0), lambda: H.remaining_rows(0)):
        with pytest.raises(ModelError, match="schedule: 1 constraint"):
            call()
    f = cs.Function("f", [cs.SX.sym("a", 3)], [cs.SX.sym("a", 3) * 0 + 1])
    ev = Evaluator(f)
    for args, want in (((1.0,), "argument 0: expected 3 values, got 1"),
                       ((np.zeros(2),), "argument 0: expected 3 values, got 2"),
                       ((), "expected 1 arguments, got 0")):  # fmt: skip
        with pytest.raises(DimensionError, match="evaluate: " + want):
            ev.evaluate(*args)
