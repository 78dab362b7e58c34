"""The one two-level solve on condensed data, the nonlinear re-plan step and the one Correction."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.linalg import norm, null_space
from scipy.optimize import linprog, lsq_linear

from adrctl.solvers import Box, Correction, NonlinearCorrection
from adrctl.solvers._backends import backend_chain, backend_options
from adrctl.solvers.lookahead import TwoLevelQP
from adrctl.solvers.nonlinear import plan_step
from adrctl.solvers.safety import STATUSES


def equality_qp(H, g, J, c):
    """Independent oracle: min 1/2 d'H d + g'd s.t. J d = -c by scipy's null-space basis."""
    dp = np.linalg.lstsq(J, -c, rcond=None)[0]
    Z = null_space(J)
    z = np.linalg.solve(Z.T @ H @ Z, -Z.T @ (g + H @ dp))
    return dp + Z @ z


@pytest.mark.parametrize("seed", range(8))
def test_two_level_qp_reaches_the_bounded_least_squares_minimum(seed):
    rng = np.random.default_rng(seed)
    m, nu, rows = 4, 2, 5
    A = rng.standard_normal((rows, m * nu))
    b = 3.0 * rng.standard_normal(rows)  # mostly out of reach within the box
    box = Box(-0.5, 0.5, (nu,))
    chain = backend_chain("daqp", ())
    qp = TwoLevelQP(
        A, box, np.ones(m * nu), chain=chain, options=backend_options(chain, None), tol=1e-9
    )
    sol = qp.solve(b, np.zeros(nu), 1e-9)
    best = lsq_linear(A, -b, bounds=(-0.5, 0.5), tol=1e-13).x
    assert sol.violation == pytest.approx(float(np.linalg.norm(A @ best + b)), abs=1e-6)
    assert np.all(np.abs(sol.moves) <= 0.5 + 1e-9)
    assert sol.level2_found and sol.solver == "daqp"


@pytest.mark.filterwarnings("error")  # no overflow of squares anywhere on the way
@pytest.mark.parametrize("scale", [1e2, 1e4, 1e10, 1e40, 1e160, 1e300])
@pytest.mark.parametrize("seed", range(4))
def test_two_level_qp_far_out_of_reach_is_the_least_violation_on_the_primary_backend(seed, scale):
    # A residual offset far beyond what moves in the box can change (a diverged state): level 1
    # is then nearly a linear program over the box. Before level 1 was capped, every backend
    # hit its limits from about 1e40 (SolverError) and spent ~95 s per call at 1e160.
    rng = np.random.default_rng(seed)
    m, nu, rows = 4, 2, 5
    A = rng.standard_normal((rows, m * nu))
    b = scale * rng.standard_normal(rows)
    chain = backend_chain("daqp", None)  # the whole default fallback chain available
    qp = TwoLevelQP(
        A, Box(-0.5, 0.5, (nu,)), np.ones(m * nu), chain=chain,
        options=backend_options(chain, None), tol=1e-9,
    )  # fmt: skip
    sol = qp.solve(b, np.zeros(nu), 1e-9)
    assert np.abs(sol.moves).max() <= 0.5 + 1e-9
    assert sol.solver == "daqp" and not sol.fell_back and sol.level2_found
    assert sol.violation == norm(A @ sol.moves + b)  # the true offset's violation
    # no point of the box does better: not its 256 vertices, not scipy's LP plan
    vertices = np.array(list(itertools.product([-0.5, 0.5], repeat=m * nu)))
    best = min(norm(A @ v + b) for v in vertices)
    lp = linprog(A.T @ (b / norm(b)), bounds=[(-0.5, 0.5)] * (m * nu)).x
    assert sol.violation <= min(best, norm(A @ lp + b)) * (1.0 + 1e-14)
    if scale <= 1e4:  # where scipy's bounded least squares still works: its minimum
        ls = lsq_linear(A, -b, bounds=(-0.5, 0.5), tol=1e-13).x
        assert sol.violation == pytest.approx(norm(A @ ls + b), rel=1e-12)


@pytest.mark.parametrize("seed", range(8))
def test_newton_re_plan_solves_the_equality_constrained_qp(seed):
    rng = np.random.default_rng(100 + seed)
    N, rows = 12, 4
    J = rng.standard_normal((rows, N))
    c, U, target = rng.standard_normal(rows), rng.standard_normal(N), rng.standard_normal(N)
    weights = rng.uniform(0.5, 2.0, N)
    B = rng.standard_normal((N, N))
    curvature = 0.1 * (B + B.T)  # small: W + curvature stays positive definite
    step = plan_step(c, J, U, target, weights, curvature=curvature)
    H = np.diag(weights) + curvature
    expected = equality_qp(H, weights * (U - target), J, c)
    np.testing.assert_allclose(step.dU, expected, atol=1e-9)
    assert step.residual <= 1e-9
    # The multipliers make the step stationary: H dU + W e + J' lam = 0.
    assert step.multipliers is not None
    stationarity = H @ step.dU + weights * (U - target) + J.T @ step.multipliers
    assert np.max(np.abs(stationarity)) <= 1e-9


def test_re_plan_with_a_row_no_action_affects_keeps_its_residual():
    rng = np.random.default_rng(7)
    N = 10
    J = rng.standard_normal((3, N))
    J[1] = 0.0  # e.g. a state constraint of the current stage
    c = np.array([0.3, 0.2, -0.1])
    U, target, weights = np.zeros(N), rng.standard_normal(N), np.ones(N)
    step = plan_step(c, J, U, target, weights)
    live = [0, 2]
    expected = equality_qp(np.eye(N), U - target, J[live], c[live])
    np.testing.assert_allclose(step.dU, expected, atol=1e-10)
    assert step.residual == pytest.approx(0.2, abs=1e-12)
    assert step.multipliers is not None and step.multipliers[1] == 0.0


def test_one_correction_type_carries_the_nonlinear_fields_with_linear_defaults():
    linear = Correction(np.zeros(2), "exact", 0.25, 0.25)
    assert linear.nonlinear is None and linear.nonlinear_residual == 0.25
    assert linear.iterations == 0 and not linear.outside_linear_region
    assert NonlinearCorrection is Correction
    assert "not converged" in STATUSES
    assert Correction(np.zeros(2), "not converged", 1.0, 1.0).missed
