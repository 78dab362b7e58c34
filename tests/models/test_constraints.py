"""ConstraintSchedule (add, linearize) and the plain-array LinearConstraints / LinearDynamics."""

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
    LinearConstraints,
    LinearDynamics,
    SymbolicModel,
    double_integrator,
    particle,
)
from adrctl.models.linear import expand_dynamics

FAST = settings(max_examples=25, deadline=None)


def toy_model() -> SymbolicModel:
    x, u = cs.SX.sym("x", 3), cs.SX.sym("u", 2)
    return SymbolicModel.discrete(x, u, x + cs.vertcat(u, 0.0), name="toy")


# --- schedule shapes -------------------------------------------------------------------------


def test_an_empty_schedule_gives_zero_row_stages_everywhere() -> None:
    lc = ConstraintSchedule(toy_model(), horizon=4).linearize()
    assert lc.horizon == 4 and (lc.nx, lc.nu) == (3, 2)
    for t in range(4):
        assert lc.Gs[t].shape == (0, 3)
        assert lc.Ga[t].shape == (0, 2)
        assert lc.g1[t].shape == (0,)
    assert lc.GsT.shape == (0, 3) and lc.g1T.shape == (0,)
    np.testing.assert_array_equal(lc.violation(np.ones((5, 3)), np.ones((4, 2))), np.zeros(5))


def test_constraints_land_on_their_steps_only() -> None:
    m = toy_model()
    lc = ConstraintSchedule(m, 6).add(m.x[0] - 1.0, at=range(1, 4)).add(m.u[1], at=5).linearize()
    assert [lc.count(t) for t in range(7)] == [0, 1, 1, 1, 0, 1, 0]
    for t in (1, 2, 3):
        np.testing.assert_array_equal(lc.Gs[t], [[1.0, 0.0, 0.0]])
        np.testing.assert_array_equal(lc.Ga[t], [[0.0, 0.0]])
        np.testing.assert_array_equal(lc.g1[t], [-1.0])
    np.testing.assert_array_equal(lc.Gs[5], [[0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(lc.Ga[5], [[0.0, 1.0]])
    assert lc.Gs[0].shape == (0, 3) and lc.Gs[4].shape == (0, 3)


def test_constraints_at_one_stage_are_stacked_in_the_order_added() -> None:
    m = toy_model()
    first = cs.vertcat(m.x[0] + 2 * m.u[0], m.x[2] - 3.0)  # 2 rows
    second = m.x[1] - m.u[1] + 4.0  # 1 row
    ab = ConstraintSchedule(m, 3).add(first, at=[0, 2]).add(second, at=2).linearize()
    ba = ConstraintSchedule(m, 3).add(second, at=2).add(first, at=[0, 2]).linearize()
    gs_first = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    ga_first = np.array([[2.0, 0.0], [0.0, 0.0]])
    gs_second, ga_second = np.array([[0.0, 1.0, 0.0]]), np.array([[0.0, -1.0]])
    np.testing.assert_array_equal(ab.Gs[2], np.vstack([gs_first, gs_second]))
    np.testing.assert_array_equal(ab.Ga[2], np.vstack([ga_first, ga_second]))
    np.testing.assert_array_equal(ab.g1[2], [0.0, -3.0, 4.0])
    np.testing.assert_array_equal(ba.Gs[2], np.vstack([gs_second, gs_first]))
    np.testing.assert_array_equal(ba.g1[2], [4.0, 0.0, -3.0])
    np.testing.assert_array_equal(ab.Gs[0], gs_first)
    assert ab.count(1) == 0


def test_terminal_constraints_fill_GsT_and_g1T() -> None:
    m = toy_model()
    sched = ConstraintSchedule(m, 4).add(m.x[0:2] - cs.DM([1.0, 2.0]), at="terminal")
    sched.add(m.x[2], at=4)  # t = horizon is the terminal step too
    lc = sched.linearize()
    np.testing.assert_array_equal(lc.GsT, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(lc.g1T, [-1.0, -2.0, 0.0])
    assert all(lc.count(t) == 0 for t in range(4)) and lc.count(4) == 3
    np.testing.assert_allclose(lc.residual(4, [1.0, 2.0, 0.0]), np.zeros(3))


def test_a_constraint_can_span_stages_and_the_terminal_step() -> None:
    m = toy_model()
    lc = ConstraintSchedule(m, 2).add(m.x[1], at=[0, 1, 2]).linearize()
    assert [lc.count(t) for t in range(3)] == [1, 1, 1]
    np.testing.assert_array_equal(lc.GsT, [[0.0, 1.0, 0.0]])


def test_callable_expressions_are_called_with_the_model_symbols() -> None:
    m = toy_model()
    seen: list[tuple[cs.SX, cs.SX]] = []

    def g(x: cs.SX, u: cs.SX) -> cs.SX:
        seen.append((x, u))
        return x[0] + 3 * u[1] - 1.0

    by_callable = ConstraintSchedule(m, 2).add(g, at=1).linearize()
    by_expr = ConstraintSchedule(m, 2).add(m.x[0] + 3 * m.u[1] - 1.0, at=1).linearize()
    assert seen[0][0] is m.x and seen[0][1] is m.u
    np.testing.assert_array_equal(by_callable.Gs[1], by_expr.Gs[1])
    np.testing.assert_array_equal(by_callable.Ga[1], by_expr.Ga[1])
    np.testing.assert_array_equal(by_callable.g1[1], by_expr.g1[1])


def test_numeric_and_row_expressions_are_accepted() -> None:
    m = toy_model()
    lc = ConstraintSchedule(m, 1).add(cs.horzcat(m.x[0], m.x[1]), at=0).linearize()
    np.testing.assert_array_equal(lc.Gs[0], [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    const = ConstraintSchedule(m, 1).add(np.array([2.0]), at=0).linearize()
    np.testing.assert_array_equal(const.Gs[0], np.zeros((1, 3)))
    np.testing.assert_array_equal(const.g1[0], [2.0])


def test_horizon_zero_has_only_a_terminal_stage() -> None:
    m = toy_model()
    lc = ConstraintSchedule(m, 0).add(m.x[0], at="terminal").linearize()
    assert lc.horizon == 0 and lc.GsT.shape == (1, 3)
    np.testing.assert_array_equal(lc.violation(np.array([[2.0, 0.0, 0.0]]), np.zeros((0, 2))), [2])


def test_rows_is_linear_and_repr_describe_the_schedule() -> None:
    m = toy_model()
    sched = ConstraintSchedule(m, 3).add(m.x[0], at=[1, 2]).add(m.x[1] ** 2, at=2)
    assert [sched.rows(t) for t in range(4)] == [0, 1, 2, 0]
    assert not sched.is_linear
    assert ConstraintSchedule(m, 3).add(m.x[0], at=1).is_linear
    assert "horizon=3" in repr(sched) and "rows=[0, 1, 2, 0]" in repr(sched)


# --- linear vs nonlinear ---------------------------------------------------------------------


@FAST
@given(data=st.data())
def test_affine_constraints_do_not_depend_on_the_trajectory(data: st.DataObject) -> None:
    m = toy_model()
    sched = ConstraintSchedule(m, 3).add(2 * m.x[0] - m.u[1] + 0.5, at=[0, 2])
    sched.add(m.x[1:3] - 1.0, at="terminal")
    xs = data.draw(hnp.arrays(np.float64, (4, 3), elements=st.floats(-5, 5)))
    us = data.draw(hnp.arrays(np.float64, (3, 2), elements=st.floats(-5, 5)))
    a, b = sched.linearize(), sched.linearize(xs, us)
    for t in range(3):
        np.testing.assert_allclose(a.Gs[t], b.Gs[t], atol=1e-15)
        np.testing.assert_allclose(a.Ga[t], b.Ga[t], atol=1e-15)
        np.testing.assert_allclose(a.g1[t], b.g1[t], atol=1e-12)
    np.testing.assert_allclose(a.g1T, b.g1T, atol=1e-12)


def g_circle(x: np.ndarray) -> np.ndarray:
    return np.array([x[0] ** 2 + x[1] ** 2 - 1.0])


def g_mixed(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.array([x[2] * x[3] + np.sin(u[1]) - u[3] ** 2, np.exp(x[0]) * u[2]])


def nonlinear_schedule() -> tuple[SymbolicModel, ConstraintSchedule]:
    m = particle()
    x, u = m.x, m.u
    sched = ConstraintSchedule(m, 5)
    sched.add(lambda x, u: x[0] ** 2 + x[1] ** 2 - 1.0, at=[2, 5], name="circle")
    sched.add(cs.vertcat(x[2] * x[3] + cs.sin(u[1]) - u[3] ** 2, cs.exp(x[0]) * u[2]), at=[1, 2])
    return m, sched


def central_jacobian(
    f: Callable[[np.ndarray], np.ndarray], z: np.ndarray, h: float = 1e-6
) -> np.ndarray:
    cols = [(f(z + e) - f(z - e)) / (2 * h) for e in np.eye(z.size) * h]
    return np.column_stack(cols)


def test_nonlinear_constraints_are_linearised_along_the_trajectory() -> None:
    m, sched = nonlinear_schedule()
    rng = np.random.default_rng(4)
    us = rng.uniform(0, 1, size=(5, 5))
    xs = m.rollout([0.4, -0.3, 0.5, 0.2], us)
    lc = sched.linearize(xs, us)
    assert [lc.count(t) for t in range(6)] == [0, 2, 3, 0, 0, 1]
    # t = 1: the mixed constraint alone.
    np.testing.assert_allclose(
        lc.Gs[1], central_jacobian(lambda z: g_mixed(z, us[1]), xs[1]), atol=1e-6
    )
    np.testing.assert_allclose(
        lc.Ga[1], central_jacobian(lambda w: g_mixed(xs[1], w), us[1]), atol=1e-6
    )
    # At the nominal point the linear data reproduce g itself (g1 = g(x̄, ū) − Gs x̄ − Ga ū).
    np.testing.assert_allclose(lc.residual(1, xs[1], us[1]), g_mixed(xs[1], us[1]), atol=1e-12)
    # t = 2: circle first, then mixed (order added).
    want = np.concatenate([g_circle(xs[2]), g_mixed(xs[2], us[2])])
    np.testing.assert_allclose(lc.residual(2, xs[2], us[2]), want, atol=1e-12)
    np.testing.assert_allclose(lc.Gs[2][0], 2 * xs[2][:4] * [1, 1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(lc.Ga[2][0], np.zeros(5))
    # terminal: the circle at x_T.
    np.testing.assert_allclose(lc.GsT, central_jacobian(g_circle, xs[5]), atol=1e-6)
    np.testing.assert_allclose(lc.residual(5, xs[5]), g_circle(xs[5]), atol=1e-12)


def test_linearisation_error_is_second_order_away_from_the_trajectory() -> None:
    _, sched = nonlinear_schedule()
    xs, us = np.full((6, 4), 0.3), np.full((5, 5), 0.4)
    lc = sched.linearize(xs, us)
    dx, du = np.array([1.0, -0.5, 0.3, 0.2]), np.array([0.0, 0.4, -0.2, 0.1, 0.3])
    errors = []
    for eps in (1e-2, 1e-3):
        x, u = xs[1] + eps * dx, us[1] + eps * du
        errors.append(np.abs(lc.residual(1, x, u) - g_mixed(x, u)).max())
    assert errors[1] < errors[0] / 50  # O(eps²): a factor 100 for eps / 10


# --- schedule errors -------------------------------------------------------------------------


def test_a_nonlinear_constraint_without_trajectory_says_what_to_pass() -> None:
    _, sched = nonlinear_schedule()
    with pytest.raises(
        ModelError,
        match=r"^xs, us: circle at t = 2 is nonlinear; pass a nominal trajectory "
        r"xs \(6, 4\) and us \(5, 5\)",
    ):
        sched.linearize()
    with pytest.raises(ModelError, match=r"^xs, us: give both nominal states and actions"):
        sched.linearize(xs=np.zeros((6, 4)))
    with pytest.raises(DimensionError, match=r"^xs: expected shape \(6, 4\), got \(5, 4\)"):
        sched.linearize(np.zeros((5, 4)), np.zeros((5, 5)))
    with pytest.raises(DimensionError, match=r"^us: expected shape \(5, 5\), got \(5, 2\)"):
        sched.linearize(np.zeros((6, 4)), np.zeros((5, 2)))
    with pytest.raises(DimensionError, match=r"^xs: expected finite values"):
        sched.linearize(np.full((6, 4), np.nan), np.zeros((5, 5)))


def test_a_terminal_constraint_that_depends_on_u_is_refused() -> None:
    m = toy_model()
    with pytest.raises(
        ModelError, match=r"^reach: a terminal constraint \(t = 3\) may depend on x"
    ):
        ConstraintSchedule(m, 3).add(m.x[0] + m.u[0], at="terminal", name="reach")
    with pytest.raises(ModelError, match=r"terminal constraint \(t = 3\)"):
        ConstraintSchedule(m, 3).add(m.u[0], at=[1, 3])
    ConstraintSchedule(m, 3).add(m.u[0], at=[1, 2])  # fine away from the terminal step


@pytest.mark.parametrize(
    ("at", "match"),
    [
        (4, r"^at: expected time steps in 0..3 \(horizon\), got 4"),
        (-1, r"^at: expected time steps in 0..3 \(horizon\), got -1"),
        (range(2, 6), r"^at: expected time steps in 0..3 \(horizon\), got 4"),
        ([], r"^at: expected at least one time step, got none"),
        ("final", r"^at: expected an int, an iterable of ints or 'terminal', got 'final'"),
        (1.0, r"^at: expected an int, an iterable of ints or 'terminal', got 1.0"),
        (None, r"^at: expected an int, an iterable of ints or 'terminal', got None"),
        ([1, 2.5], r"^at: expected integer time steps, got 2.5"),
        ([True], r"^at: expected integer time steps, got True"),
    ],
)
def test_times_outside_the_horizon_or_not_integers_are_refused(at: object, match: str) -> None:
    m = toy_model()
    with pytest.raises(ModelError, match=match):
        ConstraintSchedule(m, 3).add(m.x[0], at=at)  # type: ignore[arg-type]


def test_numpy_integer_times_are_accepted() -> None:
    m = toy_model()
    lc = ConstraintSchedule(m, 3).add(m.x[0], at=np.array([0, 2])).add(m.x[1], at=np.int64(1))
    assert [lc.rows(t) for t in range(4)] == [1, 1, 1, 0]


def test_schedule_expression_errors_name_the_constraint() -> None:
    m = toy_model()
    w = cs.SX.sym("w")
    sched = ConstraintSchedule(m, 3)
    with pytest.raises(ModelError, match=r"^gap: depends on symbols other than x and u: w"):
        sched.add(m.x[0] - w, at=1, name="gap")
    with pytest.raises(ModelError, match=r"^constraint 0: depends on symbols other than x and u"):
        sched.add(particle().x[0], at=1)  # another model's x: same name, other symbol
    with pytest.raises(DimensionError, match=r"^box: expected a column expression \(c, 1\)"):
        sched.add(cs.SX.sym("X", 2, 2) * 0 + m.x[0], at=1, name="box")
    with pytest.raises(ModelError, match=r"^mx: expected a CasADi SX expression"):
        sched.add(cs.MX.sym("y"), at=1, name="mx")
    with pytest.raises(ModelError, match=r"^txt: expected a CasADi expression, got str"):
        sched.add("x[0]", at=1, name="txt")
    assert sched.rows(1) == 0  # failed adds leave the schedule unchanged


def test_constraint_names_with_spaces_and_symbols_are_fine() -> None:
    m = toy_model()
    sched = ConstraintSchedule(m, 2).add(m.x[0], at=1, name="keep v-y = 0 (parking)")
    np.testing.assert_array_equal(sched.linearize().Gs[1], [[1.0, 0.0, 0.0]])


def test_schedule_construction_errors() -> None:
    with pytest.raises(ModelError, match=r"^model: expected a SymbolicModel, got LinearDynamics"):
        ConstraintSchedule(double_integrator(1).linearize(), 3)  # type: ignore[arg-type]
    for bad in (-1, 2.0, True):
        with pytest.raises(DimensionError, match=r"^horizon: expected a non-negative integer"):
            ConstraintSchedule(toy_model(), bad)  # type: ignore[arg-type]


# --- LinearConstraints -----------------------------------------------------------------------


def hand_constraints() -> LinearConstraints:
    # T = 2, nx = 2, nu = 1: stage 0 has two rows, stage 1 none, terminal two rows.
    return LinearConstraints(
        Gs=[[[1.0, 2.0], [0.0, 1.0]], np.zeros((0, 2))],
        Ga=[[[3.0], [-1.0]], np.zeros((0, 1))],
        g1=[[-1.0, 0.5], np.zeros(0)],
        GsT=np.eye(2),
        g1T=[-1.0, -2.0],
    )


def test_residual_matches_a_hand_computation() -> None:
    lc = hand_constraints()
    assert (lc.horizon, lc.nx, lc.nu) == (2, 2, 1)
    # [1 + 2 + 6 - 1, 1 - 2 + 0.5] at x = (1, 1), a = 2
    np.testing.assert_allclose(lc.residual(0, [1.0, 1.0], [2.0]), [8.0, -0.5])
    assert lc.residual(1, [1.0, 1.0], [2.0]).shape == (0,)
    np.testing.assert_allclose(lc.residual(2, [4.0, 6.0]), [3.0, 4.0])
    np.testing.assert_allclose(lc.residual(2, [4.0, 6.0], [99.0]), [3.0, 4.0])  # a unused at T


def test_violation_is_the_per_stage_two_norm() -> None:
    lc = hand_constraints()
    xs = np.array([[1.0, 1.0], [5.0, 5.0], [4.0, 6.0]])
    us = np.array([[2.0], [7.0]])
    np.testing.assert_allclose(lc.violation(xs, us), [np.hypot(8.0, 0.5), 0.0, 5.0])
    satisfied = np.array([[1.0, 0.0], [0.0, 0.0], [1.0, 2.0]])  # 1 + 0 - 1 = 0, 0 + 0 + 0.5 ≠ 0
    np.testing.assert_allclose(lc.violation(satisfied, [[0.0], [0.0]]), [0.5, 0.0, 0.0])


def test_linear_constraints_copy_to_read_only_arrays() -> None:
    Gs0, g1T = np.array([[1.0, 2.0]]), np.array([3.0, 4.0])
    lc = LinearConstraints([Gs0], [np.array([[1.0]])], [np.array([0.0])], np.eye(2), g1T)
    Gs0[0, 0], g1T[0] = 100.0, 100.0
    assert lc.Gs[0][0, 0] == 1.0 and lc.g1T[0] == 3.0
    assert not np.shares_memory(lc.Gs[0], Gs0)
    for arr in (lc.Gs[0], lc.Ga[0], lc.g1[0], lc.GsT, lc.g1T):
        assert arr.dtype == np.float64
        with pytest.raises(ValueError, match="read-only"):
            arr[...] = 0.0
    assert Gs0.flags.writeable  # the caller's array is left writable


def test_linear_constraints_defaults_and_explicit_sizes() -> None:
    lc = LinearConstraints([np.zeros((0, 3))], [np.zeros((0, 2))], [np.zeros(0)])
    assert lc.GsT.shape == (0, 3) and lc.g1T.shape == (0,) and lc.count(1) == 0
    default_g1T = LinearConstraints([np.ones((1, 2))], [np.ones((1, 1))], [[0.0]], np.ones((3, 2)))
    np.testing.assert_array_equal(default_g1T.g1T, np.zeros(3))
    only_terminal = LinearConstraints([], [], [], GsT=np.eye(2), nx=2, nu=1)
    assert (only_terminal.horizon, only_terminal.nx, only_terminal.nu) == (0, 2, 1)
    assert "rows=[2]" in repr(only_terminal)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"Ga": []}, r"^Ga, g1: expected lists of length 2 like Gs, got 0 and 2"),
        ({"Ga": [[[1.0]], np.zeros((0, 1))]}, r"^Ga\[0\]: expected shape \(2, 1\), got \(1, 1\)"),
        ({"g1": [[0.0], np.zeros(0)]}, r"^g1\[0\]: expected shape \(2,\), got \(1,\)"),
        (
            {"Gs": [np.zeros((2, 2)), np.zeros((0, 3))]},
            r"^Gs\[1\]: expected shape \(any, 2\), got \(0, 3\)",
        ),
        ({"GsT": np.eye(3)}, r"^GsT: expected shape \(any, 2\), got \(3, 3\)"),
        ({"g1T": [1.0]}, r"^g1T: expected shape \(2,\), got \(1,\)"),
        ({"GsT": None}, r"^g1T: given without GsT"),
        ({"g1": [[np.nan, 0.0], np.zeros(0)]}, r"^g1\[0\]: expected finite values"),
    ],
)
def test_linear_constraints_construction_errors_name_the_array(kwargs: dict, match: str) -> None:
    args = {
        "Gs": [np.zeros((2, 2)), np.zeros((0, 2))],
        "Ga": [np.zeros((2, 1)), np.zeros((0, 1))],
        "g1": [np.zeros(2), np.zeros(0)],
        "GsT": np.eye(2),
        "g1T": np.zeros(2),
    }
    args.update(kwargs)
    with pytest.raises(DimensionError, match=match):
        LinearConstraints(**args)


def test_linear_constraints_need_sizes_when_nothing_shows_them() -> None:
    with pytest.raises(DimensionError, match=r"^nx, nu: cannot be read from the arrays; pass nx="):
        LinearConstraints([], [], [], GsT=np.eye(2))
    with pytest.raises(DimensionError, match=r"^Gs\[0\]: expected shape \(any, any\), got \(3,\)"):
        LinearConstraints([np.zeros(3)], [np.zeros((1, 1))], [np.zeros(1)])
    with pytest.raises(DimensionError, match=r"^Ga\[0\]: expected shape \(any, any\), got \(1,\)"):
        LinearConstraints([np.zeros((1, 3))], [np.zeros(1)], [np.zeros(1)])


def test_linear_constraints_method_errors() -> None:
    lc = hand_constraints()
    with pytest.raises(DimensionError, match=r"^t: expected a time step in 0..2, got 3"):
        lc.residual(3, [0.0, 0.0], [0.0])
    with pytest.raises(DimensionError, match=r"^t: expected an integer time step, got 1.0"):
        lc.count(1.0)  # type: ignore[arg-type]
    with pytest.raises(DimensionError, match=r"^a: expected a real array, got None"):
        lc.residual(0, [0.0, 0.0])  # a stage constraint needs the action
    with pytest.raises(DimensionError, match=r"^x: expected shape \(2,\), got \(3,\)"):
        lc.residual(2, [0.0, 0.0, 0.0])
    with pytest.raises(DimensionError, match=r"^xs: expected shape \(3, 2\), got \(2, 2\)"):
        lc.violation(np.zeros((2, 2)), np.zeros((2, 1)))
    with pytest.raises(DimensionError, match=r"^us: expected shape \(2, 1\), got \(2,\)"):
        lc.violation(np.zeros((3, 2)), np.zeros(2))


def test_check_dynamics_expands_and_checks_sizes() -> None:
    lc = hand_constraints()
    dyn = LinearDynamics(Fs=np.eye(2), Fa=np.ones((2, 1)))
    assert lc.check_dynamics(dyn) == [dyn, dyn]
    other = LinearDynamics(Fs=2 * np.eye(2), Fa=np.ones((2, 1)))
    assert lc.check_dynamics([dyn, other]) == [dyn, other]
    with pytest.raises(
        DimensionError,
        match=r"^dynamics and constraints: the constraints' matrices are for nx=2, nu=1 \(Gs has "
        r"2 columns, Ga 1\), the dynamics for nx=3, nu=1",
    ):
        lc.check_dynamics(LinearDynamics(Fs=np.eye(3), Fa=np.ones((3, 1))))
    with pytest.raises(DimensionError, match=r"^dynamics: expected one LinearDynamics or a list"):
        lc.check_dynamics([dyn])


# --- LinearDynamics --------------------------------------------------------------------------


def test_linear_dynamics_step_is_Fs_x_plus_Fa_a_plus_f1() -> None:
    d = LinearDynamics(Fs=[[1, 2], [0, 1]], Fa=[[0], [1]], f1=[0.5, -0.5])
    assert (d.nx, d.nu) == (2, 1)
    np.testing.assert_array_equal(d.step([1, 1], [2]), [3.5, 2.5])
    np.testing.assert_array_equal(LinearDynamics(Fs=np.eye(2), Fa=np.ones((2, 1))).f1, [0, 0])


def test_linear_dynamics_copies_to_read_only_and_leaves_the_caller_arrays() -> None:
    Fs, Fa, f1 = np.eye(2), np.ones((2, 1)), np.zeros(2)
    d = LinearDynamics(Fs=Fs, Fa=Fa, f1=f1)
    for mine, theirs in ((d.Fs, Fs), (d.Fa, Fa), (d.f1, f1)):
        assert not np.shares_memory(mine, theirs)
        assert theirs.flags.writeable and not mine.flags.writeable
        with pytest.raises(ValueError, match="read-only"):
            mine[...] = 7.0
    Fs[0, 0] = 5.0
    assert d.Fs[0, 0] == 1.0
    x = np.array([1.0, 2.0])
    out = d.step(x, [0.0])
    out[0] = 9.0
    np.testing.assert_array_equal(x, [1.0, 2.0])


def test_linear_dynamics_errors_name_the_array() -> None:
    with pytest.raises(
        DimensionError, match=r"^Fs: expected a square shape \(2, 2\), got \(2, 3\)"
    ):
        LinearDynamics(Fs=np.ones((2, 3)), Fa=np.ones((2, 1)))
    with pytest.raises(DimensionError, match=r"^Fs: expected shape \(any, any\), got \(4,\)"):
        LinearDynamics(Fs=np.ones(4), Fa=np.ones((2, 1)))
    with pytest.raises(DimensionError, match=r"^Fa: expected shape \(2, any\), got \(3, 1\)"):
        LinearDynamics(Fs=np.eye(2), Fa=np.ones((3, 1)))
    with pytest.raises(DimensionError, match=r"^f1: expected shape \(2,\), got \(3,\)"):
        LinearDynamics(Fs=np.eye(2), Fa=np.ones((2, 1)), f1=np.zeros(3))
    with pytest.raises(DimensionError, match=r"^Fa: expected finite values, found inf at index"):
        LinearDynamics(Fs=np.eye(2), Fa=[[np.inf], [0.0]])
    d = LinearDynamics(Fs=np.eye(2), Fa=np.ones((2, 1)))
    with pytest.raises(DimensionError, match=r"^a: expected shape \(1,\), got \(2,\)"):
        d.step([0.0, 0.0], [0.0, 0.0])


def test_expand_dynamics_repeats_one_and_checks_lists() -> None:
    d = LinearDynamics(Fs=np.eye(2), Fa=np.ones((2, 1)))
    assert expand_dynamics(d, 3) == [d, d, d]
    assert expand_dynamics(d, 0) == []
    with pytest.raises(DimensionError, match=r"^dynamics\[1\]: expected LinearDynamics, got str"):
        expand_dynamics([d, "d"], 2)  # type: ignore[list-item]
    other = LinearDynamics(Fs=np.eye(3), Fa=np.ones((3, 1)))
    with pytest.raises(DimensionError, match=r"^dynamics\[1\]: expected nx=2, nu=1, got nx=3"):
        expand_dynamics([d, other], 2)


def test_callable_of_the_wrong_arity_raises_model_error_naming_expr():
    import casadi as cs

    from adrctl.errors import ModelError
    from adrctl.models import ConstraintSchedule, SymbolicModel

    x, u = cs.SX.sym("x", 2), cs.SX.sym("u", 1)
    m = SymbolicModel.discrete(x, u, cs.vertcat(x[0] + u, x[1]))
    with pytest.raises(ModelError, match=r"expr: expected a CasADi expression or a callable"):
        ConstraintSchedule(m, 3).add(lambda x_: x_[0], at=1)
