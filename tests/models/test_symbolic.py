"""SymbolicModel: discrete/continuous construction, step, linearize, linearize_along, rollout."""

from __future__ import annotations

from collections.abc import Callable

import casadi as cs
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from adrctl.errors import DimensionError, ModelError
from adrctl.models import (
    ConstraintSchedule,
    LinearDynamics,
    SymbolicModel,
    double_integrator,
    particle,
)

FAST = settings(max_examples=30, deadline=None)


def vectors(n: int, bound: float = 10.0) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.float64, n, elements=st.floats(-bound, bound, allow_nan=False))


def affine_model(
    seed: int, nx: int = 3, nu: int = 2
) -> tuple[SymbolicModel, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    A, B, c = rng.normal(size=(nx, nx)), rng.normal(size=(nx, nu)), rng.normal(size=nx)
    x, u = cs.SX.sym("x", nx), cs.SX.sym("u", nu)
    m = SymbolicModel.discrete(x, u, cs.mtimes(cs.DM(A), x) + cs.mtimes(cs.DM(B), u) + c)
    return m, A, B, c


def pendulum(method: str = "rk4", dt: float = 0.05) -> SymbolicModel:
    x, u = cs.SX.sym("x", 2), cs.SX.sym("u", 1)
    xdot = cs.vertcat(x[1], -9.81 * cs.sin(x[0]) - 0.1 * x[1] + u[0])
    return SymbolicModel.continuous(x, u, xdot, dt=dt, method=method, name="pendulum")


def pendulum_rhs(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.array([x[1], -9.81 * np.sin(x[0]) - 0.1 * x[1] + u[0]])


# --- construction and attributes -------------------------------------------------------------


def test_discrete_model_exposes_sizes_symbols_and_name() -> None:
    x, u = cs.SX.sym("x", 3), cs.SX.sym("u", 2)
    m = SymbolicModel.discrete(x, u, x + cs.vertcat(u, 0), name="toy", dt=0.2)
    assert (m.nx, m.nu, m.name, m.dt) == (3, 2, "toy", 0.2)
    assert m.x is x and m.u is u
    assert m.is_linear


def test_continuous_model_records_dt_and_detects_nonlinearity() -> None:
    m = pendulum(dt=0.05)
    assert (m.nx, m.nu, m.dt, m.is_linear) == (2, 1, 0.05, False)


def test_casadi_functions_are_named_after_the_model_even_with_odd_names() -> None:
    x, u = cs.SX.sym("x", 1), cs.SX.sym("u", 1)
    m = SymbolicModel.discrete(x, u, x + u, name="my cart-pole!")
    assert m.name == "my cart-pole!"
    assert m.function().name() == "my_cart_pole_step"
    np.testing.assert_allclose(m.function()(1.0, 2.0), 3.0)


def test_row_expression_is_accepted_as_a_column() -> None:
    x, u = cs.SX.sym("x", 2), cs.SX.sym("u", 1)
    m = SymbolicModel.discrete(x, u, cs.horzcat(x[1], x[0] + u))
    np.testing.assert_array_equal(m.step([1.0, 2.0], [3.0]), [2.0, 4.0])


def test_mx_models_step_and_linearize() -> None:
    x, u = cs.MX.sym("x", 2), cs.MX.sym("u", 1)
    m = SymbolicModel.discrete(x, u, cs.vertcat(x[0] * x[1], x[1] + u))
    np.testing.assert_allclose(m.step([2.0, 3.0], [1.0]), [6.0, 4.0])
    lin = m.linearize([2.0, 3.0], [1.0])
    np.testing.assert_allclose(lin.Fs, [[3.0, 2.0], [0.0, 1.0]])
    np.testing.assert_allclose(lin.Fa, [[0.0], [1.0]])


# --- step and rollout ------------------------------------------------------------------------


def test_step_returns_a_new_float_array_and_leaves_inputs_alone() -> None:
    m, A, B, c = affine_model(0)
    xv, av = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.1])
    before = (xv.copy(), av.copy())
    out = m.step(xv, av)
    assert out.dtype == np.float64 and out.shape == (3,)
    assert not np.shares_memory(out, xv)
    np.testing.assert_array_equal(xv, before[0])
    np.testing.assert_array_equal(av, before[1])
    np.testing.assert_allclose(out, A @ xv + B @ av + c, atol=1e-12)


def test_euler_step_is_one_explicit_euler_step_of_the_ode() -> None:
    m = pendulum("euler", dt=0.05)
    xv, uv = np.array([0.4, -1.2]), np.array([0.7])
    np.testing.assert_allclose(m.step(xv, uv), xv + 0.05 * pendulum_rhs(xv, uv), atol=1e-14)


def test_rk4_step_is_the_textbook_runge_kutta_step_of_the_ode() -> None:
    m, h = pendulum("rk4", dt=0.05), 0.05
    xv, uv = np.array([0.4, -1.2]), np.array([0.7])
    k1 = pendulum_rhs(xv, uv)
    k2 = pendulum_rhs(xv + h / 2 * k1, uv)
    k3 = pendulum_rhs(xv + h / 2 * k2, uv)
    k4 = pendulum_rhs(xv + h * k3, uv)
    np.testing.assert_allclose(
        m.step(xv, uv), xv + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), rtol=0, atol=1e-14
    )


def test_rollout_chains_steps_and_starts_at_x0() -> None:
    m = pendulum()
    rng = np.random.default_rng(1)
    x0, us = np.array([0.1, 0.0]), rng.normal(size=(7, 1))
    xs = m.rollout(x0, us)
    assert xs.shape == (8, 2)
    np.testing.assert_array_equal(xs[0], x0)
    for t in range(7):
        np.testing.assert_allclose(xs[t + 1], m.step(xs[t], us[t]), rtol=0, atol=1e-15)


def test_rollout_without_actions_is_the_initial_state() -> None:
    m = pendulum()
    np.testing.assert_array_equal(m.rollout([0.2, 0.3], np.zeros((0, 1))), [[0.2, 0.3]])


# --- linearize -------------------------------------------------------------------------------


def linear_ode_rk4() -> SymbolicModel:
    x, u = cs.SX.sym("x", 2), cs.SX.sym("u", 1)
    xdot = cs.mtimes(cs.DM([[0.0, 1.0], [-2.0, -0.3]]), x) + cs.vertcat(0.0, u[0] + 0.5)
    return SymbolicModel.continuous(x, u, xdot, dt=0.1, method="rk4", name="linear_ode")


LINEAR_MODELS: dict[str, Callable[[], SymbolicModel]] = {
    "affine": lambda: affine_model(3)[0],
    "double_integrator3": lambda: double_integrator(3, dt=0.1),
    "particle_openai": lambda: particle("openai"),
    "particle_mpe2": lambda: particle("mpe2"),
    "linear_ode_rk4": linear_ode_rk4,
}


@pytest.mark.parametrize("name", sorted(LINEAR_MODELS))
def test_linear_models_are_detected_as_linear(name: str) -> None:
    assert LINEAR_MODELS[name]().is_linear


@pytest.mark.parametrize("name", sorted(LINEAR_MODELS))
@FAST
@given(data=st.data())
def test_linear_models_linearize_reproduces_step_everywhere(name: str, data: st.DataObject) -> None:
    m = LINEAR_MODELS[name]()
    x_bar, a_bar = data.draw(vectors(m.nx)), data.draw(vectors(m.nu))
    xv, av = data.draw(vectors(m.nx)), data.draw(vectors(m.nu))
    for lin in (m.linearize(), m.linearize(x_bar, a_bar)):
        np.testing.assert_allclose(lin.step(xv, av), m.step(xv, av), rtol=0, atol=1e-12)
        np.testing.assert_allclose(
            lin.Fs @ xv + lin.Fa @ av + lin.f1, m.step(xv, av), rtol=0, atol=1e-12
        )


def _piecewise_models() -> dict[str, tuple[SymbolicModel, list[float], list[float]]]:
    """Models whose Jacobian is constant on pieces (CasADi's `is_linear` says True)."""
    x, u = cs.SX.sym("x", 2), cs.SX.sym("u", 1)
    coulomb = cs.vertcat(x[0] + 0.1 * x[1], x[1] + 0.1 * (u[0] - 2.0 * cs.sign(x[1])))
    th, w = cs.SX.sym("th"), cs.SX.sym("w")
    wrap = cs.fmod(th + 0.1 * w, 2 * np.pi)
    xm, um = cs.MX.sym("x", 1), cs.MX.sym("u", 1)
    switch = xm[0] + cs.sign(xm[0]) + um[0]
    return {
        "coulomb_sign": (SymbolicModel.discrete(x, u, coulomb), [0.0, 1.0], [0.0]),
        "angle_fmod": (SymbolicModel.discrete(th, w, wrap), [7.0], [0.0]),
        "mx_sign": (SymbolicModel.discrete(xm, um, switch), [-2.0], [0.0]),
    }


@pytest.mark.parametrize("name", ["coulomb_sign", "angle_fmod", "mx_sign"])
def test_piecewise_models_are_linearised_at_the_point_not_at_zero(name: str) -> None:
    # sign and fmod have a constant Jacobian on each piece; the data taken at 0 mispredicted
    # the step at the point by 0.2, 2 pi and 1
    m, x_bar, a_bar = _piecewise_models()[name]
    assert cs.is_linear(m.x_next, cs.vertcat(m.x, m.u))  # CasADi's test alone is fooled
    assert not m.is_linear
    lin = m.linearize(x_bar, a_bar)
    np.testing.assert_allclose(lin.step(x_bar, a_bar), m.step(x_bar, a_bar), rtol=0, atol=1e-12)
    with pytest.raises(ModelError, match="nonlinear; linearize needs a point"):
        m.linearize()


def test_a_piecewise_constraint_needs_a_trajectory_and_is_taken_there() -> None:
    m = double_integrator(1, dt=0.1)
    sched = ConstraintSchedule(m, 2).add(m.x[0] - cs.if_else(m.x[1] > 0, 1.0, -1.0), at=1)
    assert not sched.is_linear
    xs, us = np.array([[0.0, 1.0], [0.0, -1.0], [0.0, 0.0]]), np.zeros((2, 1))
    lc = sched.linearize(xs, us)
    # at x = (0, -1) the row is x0 + 1: residual +1 (the data at 0 gave -1)
    np.testing.assert_allclose(lc.Gs[1] @ xs[1] + lc.g1[1], [1.0], atol=1e-14)


def test_affine_model_linear_data_are_its_matrices() -> None:
    m, A, B, c = affine_model(5)
    lin = m.linearize([1.0, 2.0, 3.0], [4.0, 5.0])
    np.testing.assert_allclose(lin.Fs, A, atol=1e-14)
    np.testing.assert_allclose(lin.Fa, B, atol=1e-14)
    np.testing.assert_allclose(lin.f1, c, atol=1e-14)
    assert isinstance(lin, LinearDynamics)


@FAST
@given(x_bar=vectors(2, 3.0), a_bar=vectors(1, 3.0))
def test_nonlinear_linearize_is_exact_at_its_point_and_matches_finite_differences(
    x_bar: np.ndarray, a_bar: np.ndarray
) -> None:
    m = pendulum()
    lin = m.linearize(x_bar, a_bar)
    # f1 = f(x̄, ā) − Fs x̄ − Fa ā: the affine model passes through the nominal point.
    np.testing.assert_allclose(lin.step(x_bar, a_bar), m.step(x_bar, a_bar), rtol=0, atol=1e-12)
    h = 1e-6
    for i in range(2):
        e = np.eye(2)[i] * h
        fd = (m.step(x_bar + e, a_bar) - m.step(x_bar - e, a_bar)) / (2 * h)
        np.testing.assert_allclose(lin.Fs[:, i], fd, rtol=0, atol=1e-6)
    fd_a = (m.step(x_bar, a_bar + h) - m.step(x_bar, a_bar - h)) / (2 * h)
    np.testing.assert_allclose(lin.Fa[:, 0], fd_a, rtol=0, atol=1e-6)


def test_nonlinear_linearize_depends_on_the_point() -> None:
    m = pendulum()
    up, down = m.linearize([np.pi, 0.0], [0.0]), m.linearize([0.0, 0.0], [0.0])
    assert not np.allclose(up.Fs, down.Fs)


# --- linearize_along -------------------------------------------------------------------------


def test_linearize_along_gives_one_linearization_per_step() -> None:
    m = pendulum()
    rng = np.random.default_rng(2)
    us = rng.normal(size=(6, 1))
    xs = m.rollout([0.3, -0.1], us)
    steps = m.linearize_along(xs, us)
    assert len(steps) == 6
    for t, lin in enumerate(steps):
        ref = m.linearize(xs[t], us[t])
        np.testing.assert_array_equal(lin.Fs, ref.Fs)
        np.testing.assert_array_equal(lin.Fa, ref.Fa)
        np.testing.assert_array_equal(lin.f1, ref.f1)
        # Along its own trajectory each step's affine model reproduces the next state.
        np.testing.assert_allclose(lin.step(xs[t], us[t]), xs[t + 1], rtol=0, atol=1e-12)


def test_linearize_along_accepts_states_without_the_final_one() -> None:
    m = pendulum()
    us = np.full((4, 1), 0.2)
    xs = m.rollout([0.1, 0.1], us)
    with_last, without_last = m.linearize_along(xs, us), m.linearize_along(xs[:-1], us)
    for a, b in zip(with_last, without_last, strict=True):
        np.testing.assert_array_equal(a.Fs, b.Fs)
        np.testing.assert_array_equal(a.f1, b.f1)


def test_linearize_along_a_linear_model_repeats_the_exact_data() -> None:
    m = double_integrator(2)
    steps = m.linearize_along(np.ones((4, 4)), np.ones((3, 2)))
    assert len(steps) == 3
    assert all(s is m.linearize() for s in steps)


# --- error paths -----------------------------------------------------------------------------


def test_free_symbols_are_named_in_the_error() -> None:
    x, u, w = cs.SX.sym("x", 2), cs.SX.sym("u", 1), cs.SX.sym("wind")
    with pytest.raises(ModelError, match=r"x_next: depends on symbols other than x and u: wind"):
        SymbolicModel.discrete(x, u, x + w)
    with pytest.raises(ModelError, match=r"xdot: depends on symbols other than x and u: wind"):
        SymbolicModel.continuous(x, u, x * w, dt=0.1)


def test_a_symbol_that_only_shares_the_name_of_x_is_free() -> None:
    x, u = cs.SX.sym("x", 2), cs.SX.sym("u", 1)
    other_x = cs.SX.sym("x", 2)  # e.g. the state of another model
    with pytest.raises(ModelError, match=r"x_next: depends on symbols other than x and u: x_0"):
        SymbolicModel.discrete(x, u, other_x + u)


@pytest.mark.parametrize(
    ("make", "error", "match"),
    [
        (lambda x, u: SymbolicModel.discrete(1.0, u, x), ModelError, r"^x: expected a CasADi"),
        (lambda x, u: SymbolicModel.discrete(x, [0.0], x), ModelError, r"^u: expected a CasADi"),
        (
            lambda x, u: SymbolicModel.discrete(2 * x, u, x),
            ModelError,
            r"^x: expected purely symbolic",
        ),
        (
            lambda x, u: SymbolicModel.discrete(cs.SX.sym("X", 2, 2), u, x),
            DimensionError,
            r"^x: expected a column symbol of shape \(n, 1\), got \(2, 2\)",
        ),
        (
            lambda x, u: SymbolicModel.discrete(x, u, x[0]),
            DimensionError,
            r"^x_next: expected shape \(2, 1\), got \(1, 1\)",
        ),
        (
            lambda x, u: SymbolicModel.discrete(x, x[0], x),
            ModelError,
            r"^u: shares symbols with x: x_0",
        ),
        (
            lambda x, u: SymbolicModel.discrete(x, cs.MX.sym("u"), x),
            ModelError,
            r"^u: expected a CasADi SX symbol like x, got MX",
        ),
        (
            lambda x, u: SymbolicModel.discrete(x, u, cs.MX.sym("y", 2)),
            ModelError,
            r"^x_next: expected a CasADi SX expression",
        ),
        (
            lambda x, u: SymbolicModel.discrete(x, u, "x + u"),
            ModelError,
            r"^x_next: expected a CasADi expression, got str",
        ),
        (
            lambda x, u: SymbolicModel.discrete(x, u, x, dt=-0.1),
            ModelError,
            r"^dt: expected a positive time step or None, got -0.1",
        ),
        (
            lambda x, u: SymbolicModel.continuous(x, u, x, dt=0.0),
            ModelError,
            r"^dt: expected a positive time step, got 0.0",
        ),
        (
            lambda x, u: SymbolicModel.continuous(x, u, x, dt=float("nan")),
            ModelError,
            r"^dt: expected a positive time step",
        ),
        (
            lambda x, u: SymbolicModel.continuous(x, u, x, dt=True),
            ModelError,
            r"^dt: expected a positive time step, got True",
        ),
        (
            lambda x, u: SymbolicModel.continuous(x, u, x, dt=0.1, method="rk45"),
            ModelError,
            r"^method: expected 'euler' or 'rk4', got 'rk45'",
        ),
        (
            lambda x, u: SymbolicModel.continuous(x, u, cs.vertcat(x, u), dt=0.1),
            DimensionError,
            r"^xdot: expected shape \(2, 1\), got \(3, 1\)",
        ),
    ],
)
def test_construction_errors_are_typed_and_name_the_argument(
    make: Callable[[cs.SX, cs.SX], object], error: type[Exception], match: str
) -> None:
    x, u = cs.SX.sym("x", 2), cs.SX.sym("u", 1)
    with pytest.raises(error, match=match):
        make(x, u)


def test_step_and_linearize_check_shapes_and_finiteness() -> None:
    m = pendulum()
    with pytest.raises(DimensionError, match=r"^x: expected shape \(2,\), got \(3,\)"):
        m.step([0.0, 0.0, 0.0], [0.0])
    with pytest.raises(DimensionError, match=r"^a: expected shape \(1,\), got \(\)"):
        m.step([0.0, 0.0], 0.0)
    with pytest.raises(DimensionError, match=r"^x: expected finite values, found nan at index"):
        m.step([0.0, np.nan], [0.0])
    with pytest.raises(DimensionError, match=r"^a: expected shape \(1,\), got \(2,\)"):
        m.linearize([0.0, 0.0], [0.0, 1.0])
    with pytest.raises(DimensionError, match=r"^x0: expected shape \(2,\)"):
        m.rollout([0.0], np.zeros((3, 1)))
    with pytest.raises(DimensionError, match=r"^us: expected shape \(any, 1\), got \(3,\)"):
        m.rollout([0.0, 0.0], np.zeros(3))


def test_nonlinear_linearize_without_a_point_says_it_needs_one() -> None:
    with pytest.raises(ModelError, match=r"'pendulum' is nonlinear; linearize needs a point"):
        pendulum().linearize()
    with pytest.raises(ModelError, match=r"nonlinear; linearize needs a point"):
        pendulum().linearize([0.0, 0.0])


def test_linear_linearize_with_half_a_point_is_refused_with_an_accurate_message() -> None:
    m = double_integrator(1)
    with pytest.raises(ModelError, match=r"give both or neither; .* is linear"):
        m.linearize([0.0, 0.0])
    with pytest.raises(DimensionError, match=r"^x: expected shape \(2,\), got \(3,\)"):
        m.linearize([0.0, 0.0, 0.0], [0.0])


def test_linearize_along_checks_trajectory_lengths() -> None:
    m = pendulum()
    with pytest.raises(DimensionError, match=r"^xs: expected shape \(3, 2\) or \(4, 2\), got"):
        m.linearize_along(np.zeros((6, 2)), np.zeros((3, 1)))
    with pytest.raises(DimensionError, match=r"^us: expected shape \(any, 1\), got \(3, 2\)"):
        m.linearize_along(np.zeros((4, 2)), np.zeros((3, 2)))


def test_models_and_schedules_refuse_pickling_by_name_and_deep_copy():
    # pickle raised CasADi's bare Exception ("Cannot pickle SX objects without a casadi
    # context"), naming neither the object nor what to do
    import copy
    import pickle

    from adrctl.models import keep_straight, particle

    m = particle("openai")
    s = keep_straight(m)
    for obj, name in ((m, "SymbolicModel"), (s, "ConstraintSchedule")):
        with pytest.raises(ModelError, match=f"^{name}: cannot be pickled .* copy.deepcopy works"):
            pickle.dumps(obj)
    clone = copy.deepcopy(s)
    assert clone is not s and clone.model is not m
    np.testing.assert_array_equal(clone.linearize().Ga[0], s.linearize().Ga[0])
    np.testing.assert_array_equal(copy.deepcopy(m).linearize().Fs, m.linearize().Fs)
    shallow = copy.copy(s)  # copy.copy goes through __reduce_ex__ too: it still copies
    assert shallow is not s and shallow.model is m
