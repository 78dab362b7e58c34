# ruff: noqa: E501  (a table: one case per line)
"""The error table of the library (models and solvers): one row per bad input.

Each row calls one public entry with one wrong-typed or out-of-range argument and states the
exact exception type and a `match=` on its one-line message, which names the argument. The
safety layer (projector, wrapper), the RL code and the CLI keep their own tables.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import casadi as cs
import numpy as np
import pytest

from adrctl.errors import ConfigError, DimensionError, ModelError, SolverError
from adrctl.models import (
    ConstraintSchedule,
    LinearConstraints,
    LinearDynamics,
    SymbolicModel,
    cartpole,
    cartpole_upright,
    double_integrator,
    intermediate_station,
    keep_straight,
    particle,
    planar_quadrotor,
    quadrotor_altitude,
)
from adrctl.models.codegen import compile_functions
from adrctl.models.horizon import HorizonFunctions
from adrctl.models.quadrotor import hover_thrust
from adrctl.models.timeline import constraints_tail, empty_constraints, place_constraints
from adrctl.solvers import (
    ADRPlan,
    Box,
    ConstrainedLQR,
    Lookahead,
    SafetyLayer,
    finite_horizon_lqr,
    solve_kkt,
)
from adrctl.solvers.validate import physical_problem, random_problem, validate

NAN = float("nan")
D = LinearDynamics(np.eye(2), np.eye(2))
LC = LinearConstraints([np.eye(2)], [np.eye(2)], [np.zeros(2)])
I2 = np.eye(2)


def _plan(t0: int = 0) -> ADRPlan:
    return ADRPlan(D, LC, t0=t0)


def _model() -> SymbolicModel:
    return particle()


def _xu() -> tuple[Any, Any]:
    return cs.SX.sym("x", 2), cs.SX.sym("u", 1)


def _log_model() -> SymbolicModel:
    x, u = _xu()
    return SymbolicModel.discrete(x, u, cs.log(x))


def _no_rows() -> LinearConstraints:
    z = [np.zeros((0, 2))] * 5
    return LinearConstraints(z, z, [np.zeros(0)] * 5, nx=2, nu=2)


def _repeated_x_model() -> SymbolicModel:
    x = cs.SX.sym("x", 2)
    return SymbolicModel.discrete(cs.vertcat(x, x[0]), cs.SX.sym("u"), cs.SX.zeros(3))


def _nan_affine_model() -> SymbolicModel:
    x, u = _xu()
    return SymbolicModel.discrete(x, u, x + NAN)


def _quadrotor_functions() -> HorizonFunctions:
    m = planar_quadrotor()
    return HorizonFunctions(m, quadrotor_altitude(m))


def _one_input_function() -> Any:
    x = cs.SX.sym("x", 4)
    return cs.Function("f", [x], [x[0]])


def _schedule() -> ConstraintSchedule:
    return ConstraintSchedule(_model(), 3)


# (id, call, exact exception type, regex on the message)
TABLE: list[tuple[str, Callable[[], Any], type[Exception], str]] = [
    # --- models: parameters validated at construction
    ("particle dt str", lambda: particle(dt="0.1"), ModelError, r"^dt: expected a finite positive value, got '0.1' \(str\)$"),
    ("particle dt bool", lambda: particle(dt=True), ModelError, r"^dt: expected a finite positive value, got True"),
    ("particle mass str", lambda: particle(mass="1"), ModelError, r"^mass: expected a finite positive value"),
    ("particle damping str", lambda: particle(damping="0"), ModelError, r"^damping: expected a value in \[0, 1\)"),
    ("particle damping nan", lambda: particle(damping=NAN), ModelError, r"^damping: expected a value in \[0, 1\), got nan"),
    ("particle sensitivity None", lambda: particle(sensitivity=None), ModelError, r"^sensitivity: expected a finite value, got None"),
    ("particle sensitivity str", lambda: particle(sensitivity="5"), ModelError, r"^sensitivity: expected a finite value"),
    ("particle variant list", lambda: particle(variant=["openai"]), ModelError, r"^variant: expected one of"),
    ("cartpole gravity nan", lambda: cartpole(gravity=NAN), ModelError, r"^gravity: expected a finite value, got nan"),
    ("cartpole gravity str", lambda: cartpole(gravity="9.81"), ModelError, r"^gravity: expected a finite value"),
    ("cartpole cart_mass str", lambda: cartpole(cart_mass="1"), ModelError, r"^cart_mass: expected a finite positive value"),
    ("cartpole cart_mass inf", lambda: cartpole(cart_mass=float("inf")), ModelError, r"^cart_mass: expected a finite positive value, got inf"),
    ("cartpole pole_length None", lambda: cartpole(pole_length=None), ModelError, r"^pole_length: expected a finite positive value"),
    ("cartpole dt str", lambda: cartpole(dt="0.1"), ModelError, r"^dt: expected a finite positive value"),
    ("quadrotor gravity str", lambda: planar_quadrotor(gravity="9.81"), ModelError, r"^gravity: expected a finite value >= 0 \[m/s\^2\], got '9.81' \(str\)$"),
    ("quadrotor gravity nan", lambda: planar_quadrotor(gravity=NAN), ModelError, r"^gravity: expected a finite value >= 0 \[m/s\^2\], got nan$"),
    ("quadrotor mass inf", lambda: planar_quadrotor(mass=float("inf")), ModelError, r"^mass: expected a finite positive value, got inf$"),
    ("quadrotor inertia 0", lambda: planar_quadrotor(inertia=0), ModelError, r"^inertia: expected a finite positive value, got 0$"),
    ("hover_thrust mass negative", lambda: hover_thrust(-1.0), ModelError, r"^mass: expected a finite positive value, got -1.0$"),
    ("hover_thrust gravity str", lambda: hover_thrust(0.5, "9.81"), ModelError, r"^gravity: expected a finite value >= 0"),
    ("quadrotor_altitude not a model", lambda: quadrotor_altitude("q"), ModelError, r"^model: expected a planar quadrotor SymbolicModel, got str$"),
    ("cartpole_upright not a model", lambda: cartpole_upright(None), ModelError, r"^model: expected a cart-pole SymbolicModel, got NoneType$"),
    ("quadrotor_altitude level beyond horizon", lambda: quadrotor_altitude(planar_quadrotor(), horizon=4), ModelError, r"^level: expected time steps in 0..4 \(horizon\), got 5$"),
    ("keep_straight steps beyond horizon", lambda: keep_straight(particle(), horizon=3), ModelError, r"^steps: expected time steps in 0..3 \(horizon\), got 4$"),
    ("SymbolicModel x repeats a symbol", _repeated_x_model, ModelError, r"^x: expected distinct symbols, got x_0 more than once$"),
    ("SymbolicModel MX u repeats a symbol", lambda: SymbolicModel.discrete(cs.MX.sym("x", 2), cs.vertcat(*[cs.MX.sym("u")] * 2), cs.MX.zeros(2)), ModelError, r"^u: expected distinct symbols, got a symbol more than once$"),
    ("SymbolicModel affine x_next NaN", _nan_affine_model, ModelError, r"^x_next: the affine step of the model 'model' has a NaN or infinite coefficient"),
    ("HorizonFunctions.values k beyond", lambda: _quadrotor_functions().values(25), ModelError, r"^k: expected a start stage in 0..19, got 25$"),
    ("HorizonFunctions.newton k str", lambda: _quadrotor_functions().newton("0"), ModelError, r"^k: expected an integer start stage in 0..19, got '0'$"),
    ("HorizonFunctions.terminal x shape", lambda: _quadrotor_functions().terminal(np.zeros(3)), DimensionError, r"^x: expected shape \(6,\), got \(3,\)"),
    ("compile_functions flags str", lambda: compile_functions([[_one_input_function()]], name="t", flags="-O2"), ConfigError, r"^flags: expected a sequence of compiler flags such as \['-O2'\], got '-O2'$"),
    ("double_integrator dt str", lambda: double_integrator(dt="0.1"), ModelError, r"^dt: expected a positive time step"),
    ("double_integrator dt None", lambda: double_integrator(dt=None), ModelError, r"^dt: expected a positive time step, got None"),
    ("SymbolicModel name int", lambda: SymbolicModel.discrete(*_xu(), _xu()[0], name=3), ModelError, r"^name: expected a non-empty string, got 3"),
    ("SymbolicModel x_next None", lambda: SymbolicModel.discrete(*_xu(), None), ModelError, r"^x_next: expected a CasADi expression, got None"),
    ("SymbolicModel x_next list of SX", lambda: SymbolicModel.discrete(*_xu(), list(cs.vertsplit(_xu()[0]))), ModelError, r"^x_next: expected one CasADi expression, got a list of CasADi entries; stack them with casadi.vertcat"),
    ("SymbolicModel.step NaN", lambda: _log_model().step([-1.0, 1.0], [0.0]), ModelError, r"^x, a: the model 'model' is undefined at x=\[-1.0, 1.0\], a=\[0.0\] \(the step is not finite\)"),
    ("SymbolicModel.rollout NaN", lambda: _log_model().rollout([-1.0, 1.0], [[0.0]]), ModelError, r"^x, a: the model 'model' is undefined"),
    ("SymbolicModel.linearize NaN", lambda: _log_model().linearize([0.0, 1.0], [0.0]), ModelError, r"^x, a: the model 'model' is undefined at x=\[0.0, 1.0\]"),
    ("SymbolicModel.step complex", lambda: _model().step(np.zeros(4) + 1j, np.zeros(5)), DimensionError, r"^x: expected a real array, got dtype complex128"),
    ("SymbolicModel.step string list", lambda: _model().step(["0"] * 4, np.zeros(5)), DimensionError, r"^x: expected a real array, got list of dtype <U1"),
    # --- constraint schedules and tasks
    ("schedule expr None", lambda: _schedule().add(None, at=1), ModelError, r"^constraint 0: expected a CasADi expression, got None"),
    ("schedule expr list of SX", lambda: _schedule().add([_model().x[0], _model().x[1]], at=1, name="pair"), ModelError, r"^pair: expected one CasADi expression, got a list of CasADi entries"),
    ("schedule expr nan", lambda: _schedule().add(NAN, at=1, name="c"), ModelError, r"^c: expected a CasADi expression, found nan"),
    ("schedule name int", lambda: _schedule().add(_model().x[0], at=1, name=3), ModelError, r"^name: expected a non-empty string or None, got 3"),
    ("keep_straight model None", lambda: keep_straight(None), ModelError, r"^model: expected a particle SymbolicModel, got NoneType"),
    ("intermediate_station goal None", lambda: intermediate_station(_model(), None), DimensionError, r"^goal: expected a real array, got None"),
    # --- plain linear data
    ("LinearConstraints None lists", lambda: LinearConstraints(None, None, None), DimensionError, r"^Gs: expected a list with one array per stage, got NoneType"),
    ("LinearConstraints int lists", lambda: LinearConstraints([], 2, []), DimensionError, r"^Ga: expected a list with one array per stage, got int"),
    ("LinearConstraints nx str", lambda: LinearConstraints([], [], [], nx="2", nu=1), DimensionError, r"^nx: expected an integer >= 0, got '2' \(str\)"),
    ("LinearConstraints nu negative", lambda: LinearConstraints([], [], [], nx=2, nu=-1), DimensionError, r"^nu: expected an integer >= 0, got -1"),
    ("LinearConstraints Gs object array", lambda: LinearConstraints([np.array([[1, "a"]], dtype=object)], [np.zeros((1, 1))], [np.zeros(1)]), DimensionError, r"^Gs\[0\]: expected a real array, got dtype object"),
    ("LinearDynamics Fa None", lambda: LinearDynamics(np.eye(2), None), DimensionError, r"^Fa: expected a real array, got None"),
    # --- ADR
    ("ADRPlan dynamics None", lambda: ADRPlan(None, LC), DimensionError, r"^dynamics: expected one LinearDynamics or a list of 1, got NoneType"),
    ("ADRPlan dynamics int", lambda: ADRPlan(3, LC), DimensionError, r"^dynamics: expected one LinearDynamics or a list of 1, got int"),
    ("ADRPlan rtol str", lambda: ADRPlan(D, LC, rtol="1e-10"), DimensionError, r"^rtol: expected a float in \(0, 1\), got '1e-10'"),
    ("ADRPlan.feasible tol str", lambda: _plan().feasible(np.zeros(2), tol="a"), ConfigError, r"^tol: expected a finite number in \(0, 1\), got 'a' \(str\)"),
    ("ADRPlan.feasible tol negative", lambda: _plan().feasible(np.zeros(2), tol=-1), ConfigError, r"^tol: expected a finite number in \(0, 1\), got -1"),
    ("ADRPlan.correct complex pass-through", lambda: _plan(t0=5).correct(0, np.zeros(2), np.array([1 + 1j, 0])), DimensionError, r"^a: expected a real array, got dtype complex128"),
    ("ADRPlan.correct complex constrained", lambda: _plan().correct(0, np.zeros(2), np.array([1 + 1j, 0])), DimensionError, r"^a: expected a real array, got dtype complex128"),
    ("ADRPlan.correct complex state pass-through", lambda: _plan(t0=5).correct(0, np.zeros(2) + 1j, np.zeros(2)), DimensionError, r"^x: expected a real array, got dtype complex128"),
    ("ADRPlan.correct string array", lambda: _plan().correct(0, np.zeros(2), np.array(["1", "2"])), DimensionError, r"^a: expected a real array, got dtype <U1"),
    ("ADRPlan.correct string list pass-through", lambda: _plan(t0=5).correct(0, np.zeros(2), ["1", "2"]), DimensionError, r"^a: expected a real array, got list of dtype <U1"),
    ("ADRPlan.correct object array", lambda: _plan().correct(0, np.zeros(2), np.array([1.0, 2.0], dtype=object)), DimensionError, r"^a: expected a real array, got dtype object"),
    ("ADRPlan.correct object array pass-through", lambda: _plan(t0=5).correct(0, np.zeros(2), np.array([1.0, 2.0], dtype=object)), DimensionError, r"^a: expected a real array, got dtype object"),
    ("ADRPlan.correct_batch complex pass-through", lambda: _plan(t0=5).correct_batch(0, np.zeros((1, 2)), np.ones((1, 2)) * 1j), DimensionError, r"^A: expected a real array, got dtype complex128"),
    ("ADRPlan.correct_batch string array", lambda: _plan().correct_batch(0, np.zeros((1, 2)), np.array([["1", "2"]])), DimensionError, r"^A: expected a real array, got dtype <U1"),
    ("ADRPlan.correct_batch object pass-through", lambda: _plan(t0=5).correct_batch(0, np.zeros((1, 2)), np.ones((1, 2), dtype=object)), DimensionError, r"^A: expected a real array, got dtype object"),
    # --- LQR
    ("ConstrainedLQR dynamics None", lambda: ConstrainedLQR(None, LC, I2, I2), DimensionError, r"^dynamics: expected one LinearDynamics or a list of 1, got NoneType"),
    ("ConstrainedLQR Q list of None", lambda: ConstrainedLQR(D, LC, [None], I2), DimensionError, r"^Q: expected a real array, got list of dtype object"),
    ("ConstrainedLQR.rollout tol str", lambda: ConstrainedLQR(D, LC, I2, I2).rollout(np.zeros(2), tol="a"), ConfigError, r"^tol: expected a finite number in \(0, 1\), got 'a'"),
    ("ConstrainedLQR.rollout tol negative", lambda: ConstrainedLQR(D, LC, I2, I2).rollout(np.zeros(2), tol=-1), ConfigError, r"^tol: expected a finite number in \(0, 1\), got -1"),
    ("finite_horizon_lqr dynamics None", lambda: finite_horizon_lqr(None, I2, I2, horizon=3), DimensionError, r"^dynamics: expected one LinearDynamics or a list of 3, got NoneType"),
    ("finite_horizon_lqr dynamics int, T = 0", lambda: finite_horizon_lqr(3, I2, I2, horizon=0), DimensionError, r"^dynamics: expected one LinearDynamics or a list of 0, got int"),
    # --- KKT
    ("solve_kkt tol negative", lambda: solve_kkt(D, LC, I2, I2, None, np.zeros(2), tol=-1), ConfigError, r"^tol: expected a finite number in \(0, 1\), got -1"),
    ("solve_kkt tol str", lambda: solve_kkt(D, LC, I2, I2, None, np.zeros(2), tol="a"), ConfigError, r"^tol: expected a finite number in \(0, 1\), got 'a'"),
    ("solve_kkt tol nan", lambda: solve_kkt(D, LC, I2, I2, None, np.zeros(2), tol=NAN), ConfigError, r"^tol: expected a finite number in \(0, 1\), got nan"),
    ("solve_kkt solver_options int", lambda: solve_kkt(D, LC, I2, I2, None, np.zeros(2), solver="daqp", solver_options=3), ConfigError, r"^solver_options: expected a mapping of keyword arguments, got int"),
    ("solve_kkt dynamics None", lambda: solve_kkt(None, LC, I2, I2, None, np.zeros(2)), DimensionError, r"^dynamics: expected one LinearDynamics or a list of 1, got NoneType"),
    # --- validate (library function)
    ("validate seed negative", lambda: validate(seeds=1, seed=-1), ConfigError, r"^seed: expected an integer >= 0, got -1"),
    ("validate seed str", lambda: validate(seeds=1, seed="a"), ConfigError, r"^seed: expected an integer >= 0, got 'a' \(str\)"),
    ("validate rollouts negative", lambda: validate(seeds=1, rollouts=-1), ConfigError, r"^rollouts: expected an integer >= 1, got -1"),
    ("validate rollouts str", lambda: validate(seeds=1, rollouts="a"), ConfigError, r"^rollouts: expected an integer >= 1, got 'a'"),
    ("validate tolerances int", lambda: validate(seeds=1, tolerances=3), ConfigError, r"^tolerances: expected a mapping of figure names to numbers, got int"),
    ("validate tolerance str", lambda: validate(seeds=1, tolerances={"lqr_kkt_xs": "a"}), ConfigError, r"^tolerances\['lqr_kkt_xs'\]: expected a finite number in \[0, inf\), got 'a'"),
    ("validate tolerance negative", lambda: validate(seeds=1, tolerances={"lqr_kkt_xs": -1}), ConfigError, r"^tolerances\['lqr_kkt_xs'\]: expected a finite number in \[0, inf\), got -1"),
    ("random_problem seed str", lambda: random_problem("a"), ConfigError, r"^seed: expected an integer >= 0, got 'a'"),
    ("random_problem nx zero", lambda: random_problem(0, nx=0), ConfigError, r"^nx: expected an integer >= 1, got 0"),
    ("random_problem nu str", lambda: random_problem(0, nu="3"), ConfigError, r"^nu: expected an integer >= 1, got '3'"),
    ("physical_problem seed str", lambda: physical_problem("particle", "keep-straight", "a"), ConfigError, r"^seed: expected an integer >= 0, got 'a'"),
    # --- from the hostile-input audit: times, constraint arguments and names checked
    ("schedule rows t negative", lambda: _schedule().rows(-1), ModelError, r"^t: expected a time step in 0..3 \(horizon\), got -1"),
    ("schedule rows t float", lambda: _schedule().rows(1.0), ModelError, r"^t: expected an integer time step, got 1.0"),
    ("schedule add Function arity", lambda: _schedule().add(_one_input_function(), at=1), ModelError, r"^expr: expected a CasADi Function of \(x, u\) with one output, got 1 inputs"),
    ("plan offset t float", lambda: _plan().offset(0.0), DimensionError, r"^t: expected an integer time step, got 0.0"),
    ("layer threshold t float", lambda: SafetyLayer(D, LC).threshold(0.5, np.zeros(2)), DimensionError, r"^t: expected an integer time step, got 0.5"),
    ("layer correct_rows layers None", lambda: SafetyLayer(D, LC).correct_rows(0, np.zeros((1, 2)), np.zeros((1, 2)), layers=[None]), DimensionError, r"^layers: expected a SafetyLayer per row, got NoneType at row 0"),
    ("layer solver unknown, no set", lambda: SafetyLayer(D, LC, solver="nope"), SolverError, r"^solver: expected a name in qpsolvers.available_solvers"),
    ("constraints_tail None", lambda: constraints_tail(None, 0), DimensionError, r"^constraints: expected LinearConstraints, got NoneType"),
    ("place_constraints posted None", lambda: place_constraints(LC, None, 0), DimensionError, r"^posted: expected LinearConstraints, got NoneType"),
    ("empty_constraints nu negative", lambda: empty_constraints(2, 2, -1), DimensionError, r"^nu: expected an integer >= 0, got -1"),
    ("empty_constraints horizon negative", lambda: empty_constraints(-2, 2, 2), DimensionError, r"^horizon: expected an integer >= 0, got -2"),
    ("empty_constraints horizon float", lambda: empty_constraints(2.0, 2, 2), DimensionError, r"^horizon: expected an integer >= 0, got 2.0 \(float\)"),
    ("ConstrainedLQR Q asymmetric small", lambda: ConstrainedLQR(D, LC, 1e-11 * np.array([[1.0, 1.8], [0.0, 1.0]]), 1e-11 * I2), ModelError, r"^Q: expected a symmetric matrix, found max \|Q - Q'\| = 1.8e-11$"),
    ("validate inject constraint without rows", lambda: validate(D, _no_rows(), I2, I2, I2, np.array([[1.0, 0.0]]), inject_error="constraint"), ConfigError, r"^inject_error: 'constraint' shifts a constraint row, and this problem has none"),
    ("validate inject dynamics with Fa = 0", lambda: validate(LinearDynamics(I2, np.zeros((2, 2))), _no_rows(), I2, I2, I2, np.zeros((1, 2)), inject_error="dynamics"), ConfigError, r"^inject_error: 'dynamics' scales Fa, and this problem has no step"),
    ("lookahead retarget None", lambda: Lookahead(D, LC, Box(-1, 1, (2,))).retarget(None), DimensionError, r"^constraints: expected LinearConstraints, got NoneType"),
    ("Box bounds 2-D", lambda: Box(np.zeros((1, 3)), np.ones((1, 3))), DimensionError, r"^lower, upper: expected scalars or 1-D bounds, got shapes \(1, 3\) and \(1, 3\)"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("call", "error", "match"), [row[1:] for row in TABLE], ids=[row[0] for row in TABLE]
)
def test_bad_input_raises_the_exact_typed_error_naming_the_argument(
    call: Callable[[], Any], error: type[Exception], match: str
) -> None:
    with pytest.raises(error, match=match) as info:
        call()
    assert type(info.value) is error
    assert "\n" not in str(info.value)  # one line


def test_the_table_has_one_row_per_case() -> None:
    ids = [row[0] for row in TABLE]
    assert len(ids) == len(set(ids))


# --- warnings: a constraint that vanishes at its point of linearisation


def test_a_constraint_linearised_at_its_kink_warns_naming_it_and_the_stage() -> None:
    m = _model()
    sched = ConstraintSchedule(m, 3).add(cs.fabs(m.x[3]), at=[1, 2], name="abs_vy")
    xs = np.zeros((4, 4))
    xs[2, 3] = 0.5  # v_y = 0 (the kink) at t = 1, away from it at t = 2
    with pytest.warns(
        RuntimeWarning, match=r"^abs_vy: the linearisation at t = 1 has all-zero"
    ) as rec:
        lc = sched.linearize(xs, np.zeros((3, 5)))
    assert len(rec) == 1  # t = 2 is fine
    np.testing.assert_array_equal(lc.Gs[1], np.zeros((1, 4)))
    np.testing.assert_array_equal(lc.Gs[2], [[0.0, 0.0, 0.0, 1.0]])


def test_a_terminal_zero_row_names_the_terminal_stage() -> None:
    m = _model()
    sched = ConstraintSchedule(m, 2).add(m.x[0] ** 2 - 1.0, at="terminal", name="ring")
    with pytest.warns(RuntimeWarning, match=r"^ring: the linearisation at the terminal stage"):
        sched.linearize(np.zeros((3, 4)), np.zeros((2, 5)))


def test_regular_linearisations_do_not_warn() -> None:
    m = _model()
    sched = ConstraintSchedule(m, 3).add(cs.fabs(m.x[3]), at=[1, 2], name="abs_vy")
    xs = np.full((4, 4), 0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sched.linearize(xs, np.zeros((3, 5)))


def test_numpy_numbers_are_accepted_where_python_numbers_are() -> None:
    # np.float32 tolerances and np.int64 sizes were refused by some entries and not others
    assert ConstrainedLQR(D, LC, I2, I2, rtol=np.float32(1e-6)).rtol == pytest.approx(1e-6)
    assert Box(0, 1, (2,)).contains([0.5, 0.5], tol=np.float32(1e-9))
    from adrctl.solvers import LexicographicProjector

    projector = LexicographicProjector(
        Box(0, 1, (2,)), tol=np.float32(1e-9), cache_size=np.int64(4)
    )
    assert projector.tol == pytest.approx(1e-9) and projector._cache_size == 4


def test_real_numeric_inputs_are_still_accepted_in_every_form() -> None:
    # the refusals above must not reject float32, integer, bool or list input
    plan = _plan()
    expected = plan.correct(0, np.zeros(2), np.array([1.0, 2.0]))
    for a in ([1, 2], (1.0, 2.0), np.float32([1, 2]), np.array([1, 2], dtype=np.int64)):
        np.testing.assert_array_equal(plan.correct(0, [0, 0], a), expected)
    passing = _plan(t0=5)
    np.testing.assert_array_equal(passing.correct(0, np.zeros(2), np.float32([1.5, 2])), [1.5, 2])
    assert passing.correct(0, np.zeros(2), np.array([True, False])).dtype == np.float64
