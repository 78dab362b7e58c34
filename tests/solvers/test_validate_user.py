"""validate() on your own problem: linear data, and a nonlinear model against IPOPT."""

from __future__ import annotations

import casadi as cs
import numpy as np
import pytest

from adrctl.cli import main
from adrctl.errors import ConfigError, DimensionError
from adrctl.models import (
    ConstraintSchedule,
    SymbolicModel,
    hover_thrust,
    planar_quadrotor,
    quadrotor_altitude,
)
from adrctl.solvers.validate import solve_nlp, validate, validate_problem


def my_cart():
    """A model a user writes: a cart with drag, position constrained at t = 5 and at the end."""
    x, u = cs.SX.sym("x", 2), cs.SX.sym("u", 1)
    dt = 0.1
    model = SymbolicModel.discrete(x, u, cs.vertcat(x[0] + dt * x[1], 0.95 * x[1] + dt * u[0]))
    schedule = ConstraintSchedule(model, 12).add(x[0] - 0.5, at=5).add(x, at="terminal")
    return model, schedule


def test_linear_user_problem_passes_every_figure():
    model, schedule = my_cart()
    x0s = np.array([[0.0, 0.0], [0.2, -0.1], [-0.3, 0.4]])
    report = validate(model.linearize(), schedule.linearize(), np.eye(2), np.eye(1), np.eye(2), x0s)
    assert report.passed, report.table()
    assert report.seeds == 3 and report.model == "user"
    assert report.figure("adr_fixed_point").value <= 1e-9


def test_qf_none_is_q_and_bad_weights_or_tolerances_raise_instead_of_failing_figures():
    model, schedule = my_cart()
    dyn, lc, x0s = model.linearize(), schedule.linearize(), np.array([[0.2, -0.1]])
    Q = np.diag([2.0, 0.5])
    none = validate(dyn, lc, Q, np.eye(1), None, x0s)  # it failed every figure (Qf a 0-d NaN)
    same = validate(dyn, lc, Q, np.eye(1), Q, x0s)
    assert none.passed, none.table()
    assert [f.value for f in none.figures] == [f.value for f in same.figures]
    with pytest.raises(DimensionError, match=r"Q.*expected shape \(2, 2\)"):
        validate(dyn, lc, np.eye(3), np.eye(1), None, x0s)
    with pytest.raises(DimensionError, match=r"Qf.*expected shape \(2, 2\)"):
        validate(dyn, lc, Q, np.eye(1), np.eye(3), x0s)
    for bad in ("abc", float("nan"), -1.0):
        with pytest.raises(ConfigError, match=r"tolerances\['lqr_kkt_xs'\]"):
            validate(dyn, lc, Q, np.eye(1), Q, x0s, tolerances={"lqr_kkt_xs": bad})


def test_linear_user_problem_fails_on_inconsistent_data():
    model, schedule = my_cart()
    report = validate_problem(
        model.linearize(), schedule.linearize(), np.eye(2), np.eye(1), np.eye(2),
        np.zeros(2), inject_error="dynamics",
    )  # fmt: skip
    assert not report.passed


def test_user_problem_refuses_bad_start_shapes():
    model, schedule = my_cart()
    with pytest.raises(DimensionError, match=r"x0s: expected shape \(N, 2\)"):
        validate(model.linearize(), schedule.linearize(), np.eye(2), np.eye(1), np.eye(2), [1.0])


def test_nonlinear_optimum_is_a_fixed_point_of_the_layer_and_meets_the_constraints():
    m = planar_quadrotor()
    s = quadrotor_altitude(m)
    Q = np.diag([0.1, 0.1, 1.0, 0.1, 0.1, 0.1])
    guess = np.full((20, 2), hover_thrust())
    report = validate(m, s, Q, 0.01 * np.eye(2), 10 * Q, np.zeros((1, 6)), us_guess=guess)
    assert report.passed, report.table()
    assert report.figure("layer_fixed_point").value <= 1e-7
    assert report.figure("nlp_violation").value <= 1e-8


def test_nlp_oracle_trajectory_is_the_model_rollout_and_meets_the_constraints():
    m, s = my_cart()
    opt = solve_nlp(m, s, np.eye(2), np.eye(1), np.eye(2), np.array([0.2, 0.0]))
    xs = m.rollout(np.array([0.2, 0.0]), opt.us)
    np.testing.assert_allclose(xs, opt.xs, atol=1e-9)
    assert abs(xs[5, 0] - 0.5) <= 1e-9 and np.abs(xs[-1]).max() <= 1e-9


def test_infeasible_nonlinear_task_fails_the_validation_with_a_note():
    m = planar_quadrotor()
    s = quadrotor_altitude(m).add(m.x[1] - 2.0, at="terminal", name="contradiction")
    Q = np.eye(6)
    report = validate(m, s, Q, np.eye(2), Q, np.zeros(6), rollouts=1)
    assert not report.passed
    assert any("IPOPT" in n for n in report.notes)


def test_cli_validate_quadrotor_passes(capsys):
    assert main(["validate", "--model", "quadrotor", "--seeds", "1"]) == 0
    out = capsys.readouterr().out
    assert "nonlinear layer fixed point" in out and "PASSED" in out


def test_counts_and_noise_that_would_check_nothing_are_refused():
    """`rollouts=0` (and -3) passed figures that never ran (value 0.0); a negative seed was
    numpy's bare error and a NaN noise was blamed on an internal action."""
    model, schedule = my_cart()
    dyn, lc, x0 = model.linearize(), schedule.linearize(), np.zeros(2)
    eye = (np.eye(2), np.eye(1), np.eye(2))
    for bad in (0, -3):
        with pytest.raises(ConfigError, match=r"rollouts: expected an integer >= 1"):
            validate_problem(dyn, lc, *eye, x0, rollouts=bad)
    with pytest.raises(ConfigError, match=r"seed: expected an integer >= 0, got -1"):
        validate_problem(dyn, lc, *eye, x0, seed=-1)
    from adrctl.solvers.validate import validate_nonlinear

    with pytest.raises(ConfigError, match=r"rollouts: expected an integer >= 1"):
        validate_nonlinear(model, schedule, *eye, x0, rollouts=0)
    with pytest.raises(ConfigError, match=r"action_noise: expected a finite number"):
        validate_nonlinear(model, schedule, *eye, x0, action_noise=float("nan"))


def test_the_table_prints_each_tolerance_at_the_values_precision():
    """Tolerances were rounded to one digit: "4.48e-15   4e-15  ok" read as a failed check."""
    report = validate("particle", "keep-straight", seeds=1, tolerances={"lqr_kkt_us": 4.49e-15})
    row = next(line for line in report.table().splitlines() if "4.49e-15" in line)
    assert ("ok" in row) == (report.figure("lqr_kkt_us").value <= 4.49e-15)


def test_the_particle_validation_takes_the_variant_the_demo_asks_for():
    """`adrctl demo --variant mpe2` validated the openai particle model."""
    from adrctl.solvers.validate import physical_problem

    mpe2 = physical_problem("particle", "keep-straight", 0, "mpe2")
    openai = physical_problem("particle", "keep-straight", 0)
    steps = [
        p.dynamics if not isinstance(p.dynamics, list) else p.dynamics[0] for p in (mpe2, openai)
    ]
    assert not np.array_equal(steps[0].Fa, steps[1].Fa)
    assert validate("particle", "keep-straight", seeds=1, variant="mpe2").passed
