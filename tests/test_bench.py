"""`adrctl bench` at a tiny size: every figure present, ratios positive and finite, and the
compared safety layers really compute the same corrected action (no timed assertions)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from adrctl.bench import FIGURES, TINY, evaluate_targets, format_table, run_benchmarks
from adrctl.bench._timing import Method, compare, loglog_slope
from adrctl.bench.bounded import samples as bounded_samples
from adrctl.bench.online import DalalLayer, KKTPrefactored, KKTResolve, QPProjection, build_case
from adrctl.bench.problems import keep_straight_problem, online_problems
from adrctl.bench.threads import limit_threads, thread_state
from adrctl.errors import SolverError
from adrctl.solvers.lexqp import Box, LexicographicProjector


@pytest.fixture(scope="module")
def tiny_results() -> dict:
    return run_benchmarks(TINY)


def _ratios(obj, path=""):
    """Every number stored under a key named 'ratios' or ending in '_over_<x>'."""
    if isinstance(obj, dict):
        for key, value in obj.items():
            sub = f"{path}/{key}"
            if key in ("ratios", "slowdown") or "_over_" in key:
                yield from _numbers(value, sub)
            else:
                yield from _ratios(value, sub)
    elif isinstance(obj, list):
        for i, value in enumerate(obj):
            yield from _ratios(value, f"{path}[{i}]")


def _numbers(obj, path):
    if isinstance(obj, dict):
        for key, value in obj.items():
            yield from _numbers(value, f"{path}/{key}")
    elif obj is not None:
        yield path, obj


def test_tiny_run_has_every_figure_and_is_one_strict_json_object(tiny_results):
    assert list(tiny_results["figures"]) == list(FIGURES)
    text = json.dumps(tiny_results, allow_nan=False)  # raises on NaN or infinity
    again = json.loads(text)
    assert again["figures"].keys() == tiny_results["figures"].keys()
    machine = again["machine"]
    for key in ("platform", "cpu", "cores", "python", "blas", "versions"):
        assert machine[key], key
    for name in ("numpy", "casadi", "qpsolvers", "daqp", "torch"):
        assert machine["versions"][name], name


def test_every_ratio_is_a_positive_finite_number(tiny_results):
    found = list(_ratios(tiny_results["figures"]))
    assert len(found) > 20
    for path, value in found:
        assert isinstance(value, float | int), path
        assert math.isfinite(value) and value > 0, (path, value)


def test_targets_section_reports_each_target_with_a_number_and_a_verdict(tiny_results):
    names = {t["name"] for t in tiny_results["targets"]}
    assert {
        "correct_vs_matvec",
        "correct_vs_qp",
        "correct_vs_dalal",
        "correct_vs_kkt",
        "batched_throughput",
        "backward_exponent",
        "backward_flat",
        "wrapper_share_unbounded",
        "lexqp_daqp",
        "lexqp_fast_path",
    } <= names
    for t in tiny_results["targets"]:
        assert isinstance(t["met"], bool)
        assert math.isfinite(t["value"]), t["name"]
        expected = (
            t["value"] <= t["threshold"]
            if t["comparison"] == "<="
            else (t["value"] >= t["threshold"])
        )
        assert t["met"] == expected
    # Recomputing from the figures gives the same verdicts.
    again = evaluate_targets(tiny_results)
    assert [t.met for t in again] == [t["met"] for t in tiny_results["targets"]]


def test_the_tables_name_every_figure_and_target(tiny_results):
    text = format_table(tiny_results)
    for heading in ("1. Online", "2. Batched", "3. Backward", "4. Lexicographic", "5. RL"):
        assert heading in text
    for t in tiny_results["targets"]:
        assert t["name"] in text
    assert format_table(tiny_results, markdown=True).count("|---") >= 6


def test_figures_record_agreement_of_the_compared_methods(tiny_results):
    fig = tiny_results["figures"]
    for name, row in fig["online"].items():
        for layer, diff in row["agreement"].items():
            assert diff < 1e-7, (name, layer, diff)
    for row in fig["batch"].values():
        for size in row["sizes"].values():
            assert size["agreement"] < 1e-12
    for backend, row in fig["bounded"]["backends"].items():
        assert row["worst_equality_residual"] < 1e-8, backend
        assert row["worst_box_violation"] < 1e-8, backend
    assert fig["bounded"]["backends"]["daqp"]["success_rate"] == 1.0


@pytest.mark.parametrize("problem", online_problems(), ids=lambda p: p.name)
def test_adr_qp_kkt_and_dalal_give_the_same_corrected_action(problem):
    case = build_case(problem, samples=6, seed=1)
    plan, t = case.plan, case.t
    k = t - plan.t0
    layers = {name: QPProjection(plan, t, name) for name in ("daqp", "quadprog", "clarabel")}
    layers["kkt_resolve"] = KKTResolve(plan, t)
    layers["kkt_prefactored"] = KKTPrefactored(plan, t)
    if "dalal" in case.layers:
        layers["dalal"] = DalalLayer(plan, t)
    for x, a in zip(case.states, case.actions, strict=True):
        ref = case.adr(x, a)
        # ADR's action meets the stacked constraint and is its projection (idempotent).
        assert np.linalg.norm(plan.Na[k] @ ref + plan.Ns[k] @ x + plan.n1[k]) < 1e-10
        np.testing.assert_allclose(case.adr(x, ref), ref, atol=1e-12)
        # It is the closest such action: a - ref is orthogonal to the free directions.
        np.testing.assert_allclose(plan.Z[k].T @ (a - ref), 0.0, atol=1e-10)
        for name, layer in layers.items():
            tol = 1e-12 if name == "dalal" else 1e-7 if name.startswith("kkt") else 1e-8
            np.testing.assert_allclose(layer(x, a), ref, atol=tol, err_msg=name)


def test_dalal_layer_applies_only_to_one_constraint_row():
    case = build_case(online_problems()[1])  # random10: four non-zero rows
    assert "dalal" in case.skipped
    with pytest.raises(SolverError, match="one non-zero constraint row"):
        DalalLayer(case.plan, case.t)
    ks = build_case(keep_straight_problem())
    assert "dalal" in ks.layers


def test_bounded_samples_are_outside_the_box_and_meet_the_equality_inside():
    data = bounded_samples(20, seed=2)
    proj = LexicographicProjector(Box(0.0, 1.0, shape=(5,)), solver="daqp", fallback=())
    for s in data:
        assert np.any((s["a_hat"] < 0.0) | (s["a_hat"] > 1.0))
        np.testing.assert_allclose(s["P"].T @ s["a_hat"], s["P"].T @ s["a_star"], atol=1e-12)
        res = proj.project(s["a_hat"], s["P"])
        assert res.found
        # a_star proves the equality reachable inside D, so level 1 keeps it exactly.
        np.testing.assert_allclose(s["P"].T @ res.action, s["P"].T @ s["a_star"], atol=1e-9)
        assert np.all(res.action >= -1e-9) and np.all(res.action <= 1 + 1e-9)


def test_loglog_slope_recovers_a_power_law():
    xs = [10.0, 100.0, 1000.0, 10000.0]
    assert loglog_slope(xs, [3.0 * x**1.5 for x in xs]) == pytest.approx(1.5)
    assert math.isnan(loglog_slope([1.0], [1.0]))


def test_compare_times_every_method_in_every_round():
    env = {"v": np.ones(8)}
    tm = compare(
        {"sum": Method("v.sum()", env), "dot": Method("v.dot(v)", env)},
        rounds=4,
        batch_seconds=1e-4,
    )
    assert set(tm.rounds) == {"sum", "dot"}
    assert all(len(r) == 4 and min(r) > 0 for r in tm.rounds.values())
    assert tm.ratio("sum", "dot") > 0


def test_limit_threads_sets_and_restores_the_blas_threads():
    before = thread_state()["blas"]
    with limit_threads(1, torch=False) as state:
        assert all(lib["threads"] == 1 for lib in state["blas"])
    assert thread_state()["blas"] == before


def test_cli_tiny_json_prints_one_object(capsys):
    from adrctl.cli import main

    assert main(["bench", "--tiny", "--json", "--only", "batch"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out["figures"]) == ["batch"]
    assert {t["name"] for t in out["targets"]} == {"batched_throughput"}
