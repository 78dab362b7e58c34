"""`validate` and `adrctl validate`: ADR against constrained LQR and KKT, and its failure mode."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adrctl.commands.validate import add_arguments, command
from adrctl.errors import DimensionError
from adrctl.solvers.adr import ADRPlan
from adrctl.solvers.lqr import ConstrainedLQR
from adrctl.solvers.validate import (
    TOLERANCES,
    ValidationReport,
    random_problem,
    validate,
)


def run_command(argv, capsys):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    status = command(parser.parse_args(argv))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


@settings(max_examples=30, deadline=None)
@given(
    st.builds(
        random_problem,
        st.integers(0, 2**32 - 1),
        nx=st.integers(1, 5),
        nu=st.integers(1, 4),
        horizon=st.integers(1, 9),
        redundant=st.booleans(),
        cross=st.booleans(),
        terminal=st.booleans(),
        time_varying=st.booleans(),
    )
)
def test_adr_applied_along_the_optimal_trajectory_returns_the_optimal_actions(p):
    opt = ConstrainedLQR(p.dynamics, p.constraints, p.Q, p.R, p.Qf, N=p.N).rollout(p.x0)
    plan = ADRPlan(p.dynamics, p.constraints)
    scale = max(1.0, float(np.abs(opt.us).max()))
    rng = np.random.default_rng(0)
    for t in range(p.constraints.horizon):
        x, u = opt.xs[t], opt.us[t]
        assert np.abs(plan.correct(t, x, u) - u).max() <= 1e-9 * scale
        # whatever the policy proposes, ADR's constraint part is the LQR's
        P = plan.P[t]
        a = plan.correct(t, x, 3.0 * rng.normal(size=p.constraints.nu))
        assert np.abs(P.T @ a - P.T @ u).max(initial=0.0) <= 1e-9 * scale


@pytest.mark.parametrize(
    ("model", "task"),
    [
        ("particle", "keep-straight"),
        ("particle", "intermediate-station"),
        ("double-integrator", "intermediate-station"),
        ("random", "keep-straight"),
    ],
)
def test_validation_passes_on_consistent_models(model, task):
    report = validate(model=model, task=task, seeds=2)
    assert report.passed, report.table()
    assert {f.name for f in report.figures} == set(TOLERANCES)
    assert all(f.value <= f.tolerance for f in report.figures)
    assert report.table().endswith("PASSED")


@pytest.mark.parametrize("inject", ["constraint", "dynamics"])
@pytest.mark.parametrize("model", ["particle", "random"])
def test_deliberately_inconsistent_input_makes_validation_fail(model, inject):
    report = validate(model=model, seeds=2, inject_error=inject)
    assert not report.passed
    failed = {f.name for f in report.figures if not f.passed}
    assert {"lqr_kkt_us", "adr_fixed_point"} <= failed
    # the LQR itself still meets the true constraints: the failure is located, not global
    assert report.figure("violation_lqr").passed
    assert report.table().endswith("FAILED")


def test_report_serialises_every_figure():
    report = validate(seeds=1, inject_error="dynamics")
    data = json.loads(json.dumps(report.to_dict()))
    assert data["passed"] is False and data["inject_error"] == "dynamics"
    for name, tol in TOLERANCES.items():
        entry = data["figures"][name]
        assert entry["tolerance"] == tol
        assert entry["passed"] == (float(entry["value"]) <= tol)
    assert isinstance(report, ValidationReport)


def test_command_json_exits_0_on_defaults_and_prints_one_object(capsys):
    status, out, _ = run_command(["--json"], capsys)
    data = json.loads(out)
    assert status == 0
    assert data["passed"] is True
    assert (data["model"], data["task"], data["seeds"]) == ("particle", "keep-straight", 3)
    assert set(data["figures"]) == set(TOLERANCES)


def test_command_exits_1_on_injected_error_and_prints_a_table(capsys):
    status, out, _ = run_command(["--inject-error", "constraint", "--seeds", "1"], capsys)
    assert status == 1
    assert "FAIL" in out and out.strip().endswith("FAILED")


def test_cli_entry_point_runs_validate(capsys):
    from adrctl.cli import main

    status = main(["validate", "--model", "double-integrator", "--seeds", "1", "--json"])
    assert status == 0
    assert json.loads(capsys.readouterr().out)["model"] == "double-integrator"


def test_bad_arguments_are_rejected_by_name(capsys):
    with pytest.raises(DimensionError, match="model"):
        validate(model="pendulum")
    with pytest.raises(DimensionError, match="inject_error"):
        validate(inject_error="everything")
    with pytest.raises(DimensionError, match="tolerances"):
        validate(tolerances={"nope": 1.0})
    status, out, err = run_command(["--seeds", "0"], capsys)
    assert status == 2
    assert "--seeds: expected an integer >= 1, got 0" in err and not out


def test_numpy_integer_seeds_are_accepted_like_seed():
    # seeds=np.int64(2) was refused ("expected a positive integer") while seed took numpy ints
    r = validate(model="particle", task="keep-straight", seeds=np.int64(2))
    assert r.passed
