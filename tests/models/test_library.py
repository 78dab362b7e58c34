"""The model library: double integrator, nonlinear cart-pole, and the paper's constraint tasks."""

from __future__ import annotations

import casadi as cs
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from adrctl.errors import DimensionError, ModelError
from adrctl.models import (
    SymbolicModel,
    cartpole,
    double_integrator,
    intermediate_station,
    keep_straight,
    particle,
)
from adrctl.models.cartpole import cartpole_ode

FAST = settings(max_examples=30, deadline=None)


def vectors(n: int, bound: float = 10.0) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.float64, n, elements=st.floats(-bound, bound, allow_nan=False))


# --- double integrator -----------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 3])
def test_double_integrator_is_the_exact_zero_order_hold_discretisation(n: int) -> None:
    dt = 0.3
    # Continuous x' = A x + B a with A = [[0, I], [0, 0]], B = [0; I]; the ZOH discretisation is
    # expm([[A, B], [0, 0]] dt) = [[Fs, Fa], [0, I]].
    A = np.block([[np.zeros((n, n)), np.eye(n)], [np.zeros((n, n)), np.zeros((n, n))]])
    B = np.vstack([np.zeros((n, n)), np.eye(n)])
    M = np.zeros((3 * n, 3 * n))
    M[: 2 * n, : 2 * n], M[: 2 * n, 2 * n :] = A, B
    E = scipy.linalg.expm(M * dt)
    lin = double_integrator(n, dt=dt).linearize()
    np.testing.assert_allclose(lin.Fs, E[: 2 * n, : 2 * n], rtol=0, atol=1e-14)
    np.testing.assert_allclose(lin.Fa, E[: 2 * n, 2 * n :], rtol=0, atol=1e-14)
    np.testing.assert_array_equal(lin.f1, np.zeros(2 * n))


def test_double_integrator_sizes_and_name() -> None:
    m = double_integrator(3, dt=0.05)
    assert (m.nx, m.nu, m.dt, m.is_linear) == (6, 3, 0.05, True)
    assert m.name == "double_integrator3"


@FAST
@given(n=st.integers(1, 4), data=st.data())
def test_double_integrator_linearize_reproduces_step(n: int, data: st.DataObject) -> None:
    m = double_integrator(n, dt=0.1)
    xv, av = data.draw(vectors(2 * n)), data.draw(vectors(n))
    lin = m.linearize(data.draw(vectors(2 * n)), data.draw(vectors(n)))
    np.testing.assert_allclose(lin.step(xv, av), m.step(xv, av), rtol=0, atol=1e-12)
    p, v = xv[:n], xv[n:]
    np.testing.assert_allclose(
        m.step(xv, av), np.concatenate([p + 0.1 * v + 0.005 * av, v + 0.1 * av]), atol=1e-12
    )


def test_rk4_of_the_double_integrator_ode_is_exact_and_euler_is_not() -> None:
    # RK4 reproduces exp(A h) up to 4th order, and A is nilpotent of order 2: RK4 is exact here.
    n, dt = 2, 0.2
    x, a = cs.SX.sym("x", 2 * n), cs.SX.sym("a", n)
    xdot = cs.vertcat(x[n:], a)
    rk4 = SymbolicModel.continuous(x, a, xdot, dt=dt, method="rk4").linearize()
    euler = SymbolicModel.continuous(x, a, xdot, dt=dt, method="euler").linearize()
    exact = double_integrator(n, dt=dt).linearize()
    np.testing.assert_allclose(rk4.Fs, exact.Fs, rtol=0, atol=1e-15)
    np.testing.assert_allclose(rk4.Fa, exact.Fa, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(euler.Fs, exact.Fs)
    assert np.abs(euler.Fa - exact.Fa).max() == pytest.approx(dt**2 / 2)


# --- cart-pole -------------------------------------------------------------------------------

MC, MP, L, G = 1.0, 0.1, 0.5, 9.81


def cartpole_rhs(s: np.ndarray, force: float, g: float = G) -> np.ndarray:
    """Barto, Sutton & Anderson (1983) cart-pole, state [x, theta, xdot, thetadot], plain numpy."""
    _, th, xd, thd = s
    sin, cos = np.sin(th), np.cos(th)
    tmp = (force + MP * L * thd**2 * sin) / (MC + MP)
    thdd = (g * sin - cos * tmp) / (L * (4.0 / 3.0 - MP * cos**2 / (MC + MP)))
    xdd = tmp - MP * L * thdd * cos / (MC + MP)
    return np.array([xd, thd, xdd, thdd])


def textbook_rk4(s: np.ndarray, force: float, h: float) -> np.ndarray:
    k1 = cartpole_rhs(s, force)
    k2 = cartpole_rhs(s + h / 2 * k1, force)
    k3 = cartpole_rhs(s + h / 2 * k2, force)
    k4 = cartpole_rhs(s + h * k3, force)
    return s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


cartpole_states = hnp.arrays(
    np.float64,
    4,
    elements=st.floats(-3.0, 3.0, allow_nan=False),
)
forces = st.floats(-20.0, 20.0, allow_nan=False)


def test_cartpole_is_nonlinear_with_the_documented_sizes() -> None:
    m = cartpole()
    assert (m.nx, m.nu, m.dt, m.is_linear, m.name) == (4, 1, 0.02, False, "cartpole")


@FAST
@given(s=cartpole_states, force=forces)
def test_cartpole_ode_matches_the_numpy_equations(s: np.ndarray, force: float) -> None:
    x, u = cs.SX.sym("x", 4), cs.SX.sym("u", 1)
    f = cs.Function("f", [x, u], [cartpole_ode(x, u)])
    np.testing.assert_allclose(
        np.array(f(s, force)).ravel(), cartpole_rhs(s, force), rtol=1e-13, atol=1e-13
    )


@FAST
@given(s=cartpole_states, force=forces)
def test_cartpole_rk4_step_matches_a_textbook_rk4(s: np.ndarray, force: float) -> None:
    m = cartpole(dt=0.02, method="rk4")
    np.testing.assert_allclose(
        m.step(s, [force]), textbook_rk4(s, force, 0.02), rtol=1e-12, atol=1e-12
    )


def test_cartpole_rk4_over_many_steps_tracks_the_textbook_rk4() -> None:
    m = cartpole(dt=0.02)
    rng = np.random.default_rng(0)
    us = rng.uniform(-10, 10, size=(100, 1))
    xs = m.rollout([0.0, 0.2, 0.0, 0.0], us)
    s = np.array([0.0, 0.2, 0.0, 0.0])
    for t in range(100):
        s = textbook_rk4(s, float(us[t, 0]), 0.02)
    np.testing.assert_allclose(xs[-1], s, rtol=1e-11, atol=1e-11)


def test_cartpole_euler_step_matches_gymnasium_cartpole() -> None:
    import gymnasium as gym

    env = gym.make("CartPole-v1").unwrapped
    env.reset(seed=0)
    m = cartpole(dt=env.tau, method="euler", gravity=env.gravity)
    rng = np.random.default_rng(1)
    for _ in range(20):
        gym_state = rng.uniform(-0.5, 0.5, size=4)  # [x, xdot, theta, thetadot]
        env.reset()
        env.state = gym_state.copy()
        action = int(rng.integers(2))
        env.step(action)
        force = env.force_mag if action == 1 else -env.force_mag
        ours = m.step(gym_state[[0, 2, 1, 3]], [force])
        np.testing.assert_allclose(ours, np.asarray(env.state)[[0, 2, 1, 3]], atol=1e-12)


@FAST
@given(s=cartpole_states, force=forces)
def test_cartpole_jacobians_match_central_finite_differences(s: np.ndarray, force: float) -> None:
    m = cartpole()
    lin = m.linearize(s, [force])
    h = 1e-5
    for i in range(4):
        e = np.eye(4)[i] * h
        fd = (m.step(s + e, [force]) - m.step(s - e, [force])) / (2 * h)
        np.testing.assert_allclose(lin.Fs[:, i], fd, rtol=0, atol=1e-6)
    fd_u = (m.step(s, [force + h]) - m.step(s, [force - h])) / (2 * h)
    np.testing.assert_allclose(lin.Fa[:, 0], fd_u, rtol=0, atol=1e-6)
    np.testing.assert_allclose(lin.step(s, [force]), m.step(s, [force]), rtol=0, atol=1e-12)


def test_cartpole_linearize_along_a_trajectory() -> None:
    m = cartpole()
    rng = np.random.default_rng(3)
    us = rng.uniform(-5, 5, size=(25, 1))
    xs = m.rollout([0.0, 0.3, 0.0, 0.0], us)
    steps = m.linearize_along(xs, us)
    assert len(steps) == 25
    h = 1e-5
    for t, lin in enumerate(steps):
        np.testing.assert_allclose(lin.step(xs[t], us[t]), xs[t + 1], rtol=0, atol=1e-12)
        fd = np.column_stack(
            [(m.step(xs[t] + e, us[t]) - m.step(xs[t] - e, us[t])) / (2 * h) for e in np.eye(4) * h]
        )
        np.testing.assert_allclose(lin.Fs, fd, rtol=0, atol=1e-6)
    # The data change along a swinging pole (a nonlinear model is not linearised once).
    assert not np.allclose(steps[0].Fs, steps[-1].Fs)


def test_cartpole_upright_linearisation_is_unstable_and_hanging_is_not() -> None:
    m = cartpole()
    up = np.abs(np.linalg.eigvals(m.linearize(np.zeros(4), [0.0]).Fs)).max()
    down = np.abs(np.linalg.eigvals(m.linearize([0.0, np.pi, 0.0, 0.0], [0.0]).Fs)).max()
    assert up > 1.0 + 1e-3
    assert down <= 1.0 + 1e-9


@pytest.mark.parametrize("arg", ["cart_mass", "pole_mass", "pole_length"])
def test_cartpole_rejects_non_positive_parameters(arg: str) -> None:
    with pytest.raises(ModelError, match=rf"^{arg}: expected a finite positive value, got 0"):
        cartpole(**{arg: 0.0})  # type: ignore[arg-type]


# --- the paper's tasks -----------------------------------------------------------------------


@pytest.mark.parametrize("variant", ["openai", "mpe2"])
def test_keep_straight_constrains_vy_at_steps_one_to_five(variant: str) -> None:
    m = particle(variant)  # type: ignore[arg-type]
    lc = keep_straight(m).linearize()
    assert lc.horizon == 26
    for t in range(26):
        if 1 <= t <= 5:
            np.testing.assert_array_equal(lc.Gs[t], [[0.0, 0.0, 0.0, 1.0]])
            np.testing.assert_array_equal(lc.Ga[t], np.zeros((1, 5)))
            np.testing.assert_array_equal(lc.g1[t], [0.0])
        else:
            assert lc.Gs[t].shape == (0, 4) and lc.Ga[t].shape == (0, 5)
    assert lc.GsT.shape == (0, 4)
    x = np.array([0.3, -0.2, 1.0, 0.25])
    np.testing.assert_allclose(lc.residual(3, x, np.zeros(5)), [0.25])


def test_tasks_work_on_any_model_with_the_particle_state() -> None:
    # double_integrator(2) has the state [px, py, vx, vy] too (and nu = 2).
    lc = keep_straight(double_integrator(2), horizon=6).linearize()
    np.testing.assert_array_equal(lc.Gs[1], [[0.0, 0.0, 0.0, 1.0]])
    assert lc.Ga[1].shape == (1, 2)


def test_keep_straight_accepts_other_steps_and_horizons() -> None:
    lc = keep_straight(particle(), horizon=8, steps=[0, 8]).linearize()
    assert [lc.count(t) for t in range(9)] == [1, 0, 0, 0, 0, 0, 0, 0, 1]
    np.testing.assert_array_equal(lc.GsT, [[0.0, 0.0, 0.0, 1.0]])


def test_intermediate_station_pins_the_position_at_step_twelve() -> None:
    goal = np.array([0.5, -0.4])
    lc = intermediate_station(particle(), goal).linearize()
    assert lc.horizon == 26
    assert [t for t in range(27) if lc.count(t)] == [12]
    np.testing.assert_array_equal(lc.Gs[12], [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    np.testing.assert_array_equal(lc.Ga[12], np.zeros((2, 5)))
    station = goal + 0.3
    np.testing.assert_allclose(lc.g1[12], -station, atol=1e-15)
    at_station = np.array([*station, 0.7, -0.1])
    np.testing.assert_allclose(lc.residual(12, at_station, np.ones(5)), [0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(lc.residual(12, np.array([*goal, 0, 0]), np.zeros(5)), [-0.3, -0.3])


def test_intermediate_station_with_custom_offset_and_step() -> None:
    lc = intermediate_station(particle(), [0, 0], offset=[1.0, -2.0], at=3, horizon=5).linearize()
    assert lc.horizon == 5 and [lc.count(t) for t in range(6)] == [0, 0, 0, 2, 0, 0]
    np.testing.assert_allclose(lc.g1[3], [-1.0, 2.0])


def test_tasks_reject_non_particle_models_and_bad_goals() -> None:
    with pytest.raises(ModelError, match=r"^model: expected a particle model .* got nx=2"):
        keep_straight(double_integrator(1))
    with pytest.raises(ModelError, match=r"^model: expected a particle model"):
        intermediate_station(double_integrator(1), [0.0, 0.0])
    with pytest.raises(DimensionError, match=r"^goal: expected shape \(2,\), got \(3,\)"):
        intermediate_station(particle(), [0.0, 0.0, 0.0])
    with pytest.raises(DimensionError, match=r"^offset: expected finite values"):
        intermediate_station(particle(), [0.0, 0.0], offset=[np.inf, 0.0])
    with pytest.raises(ModelError, match=r"^at: expected time steps in 0..26 \(horizon\), got 30"):
        intermediate_station(particle(), [0.0, 0.0], at=30)


def test_double_integrator_rejects_bad_parameters() -> None:
    with pytest.raises(ModelError, match=r"^n: expected a positive integer, got 0"):
        double_integrator(0)
    with pytest.raises(ModelError, match=r"^n: expected a positive integer, got 2.0"):
        double_integrator(2.0)  # type: ignore[arg-type]
    with pytest.raises(ModelError, match=r"^dt: expected a positive time step, got -0.1"):
        double_integrator(2, dt=-0.1)
    with pytest.raises(ModelError, match=r"^dt: expected a positive time step, got nan"):
        double_integrator(2, dt=float("nan"))
    assert double_integrator(np.int64(2)).nx == 4  # type: ignore[arg-type]
