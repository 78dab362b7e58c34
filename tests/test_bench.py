"""`adrctl bench` at a tiny size: every figure present, ratios positive and finite, and the
compared safety layers really compute the same corrected action (no timed assertions)."""

from __future__ import annotations

import dataclasses
import json
import math
import re

import numpy as np
import pytest

from adrctl.bench import SIZE_NAMES, figure_names, figures, run_benchmarks
from adrctl.bench._timing import Method, compare, loglog_slope
from adrctl.bench.bounded import samples as bounded_samples
from adrctl.bench.figure import Figure, Target
from adrctl.bench.online import DalalLayer, KKTPrefactored, KKTResolve, QPProjection, build_case
from adrctl.bench.problems import keep_straight_problem, online_problems
from adrctl.bench.threads import limit_threads, thread_state
from adrctl.commands.bench import format_summary, format_table
from adrctl.errors import ConfigError, SolverError
from adrctl.solvers.lexqp import Box, LexicographicProjector

TODAYS_FIGURES = ("online", "batch", "backward", "bounded", "overhead")


@pytest.fixture(scope="module")
def tiny_run():
    return run_benchmarks("tiny")


@pytest.fixture(scope="module")
def tiny_json(tiny_run) -> dict:
    return tiny_run.to_json()


def test_every_figure_module_registers_itself_in_table_order():
    found = figures()
    assert all(isinstance(f, Figure) for f in found)
    names = figure_names()
    assert set(TODAYS_FIGURES) <= set(names)
    assert len(set(names)) == len(names)
    assert [f.order for f in found] == sorted(f.order for f in found)
    for f in found:
        for size in SIZE_NAMES:
            config = f.sizes.get(size)
            # Each figure's config is its own small frozen dataclass.
            assert dataclasses.is_dataclass(config), f.name
            with pytest.raises(dataclasses.FrozenInstanceError):
                setattr(config, dataclasses.fields(config)[0].name, None)


def test_tiny_run_has_every_figure_and_is_one_strict_json_object(tiny_json):
    assert list(tiny_json["figures"]) == list(figure_names())
    text = json.dumps(tiny_json, allow_nan=False)  # raises on NaN or infinity
    again = json.loads(text)
    assert again["figures"].keys() == tiny_json["figures"].keys()
    machine = again["machine"]
    for key in ("platform", "cpu", "cores", "python", "blas", "versions"):
        assert machine[key], key
    for name in ("numpy", "casadi", "qpsolvers", "daqp", "torch"):
        assert machine["versions"][name], name


def test_every_figure_reports_its_ratios_as_positive_finite_numbers(tiny_run, tiny_json):
    for fr in tiny_run.figures:
        ratios = tiny_json["figures"][fr.figure.name]["ratios"]
        assert ratios, fr.figure.name
        assert ratios.keys() == fr.result.ratios.keys()
        for key, value in ratios.items():
            assert isinstance(value, float | int), (fr.figure.name, key)
            assert math.isfinite(value) and value > 0, (fr.figure.name, key, value)


def test_targets_section_reports_each_target_with_a_number_and_a_verdict(tiny_run, tiny_json):
    names = {t["name"] for t in tiny_json["targets"]}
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
    for t in tiny_json["targets"]:
        assert isinstance(t["met"], bool)
        assert math.isfinite(t["value"]), t["name"]
        expected = (
            t["value"] <= t["threshold"]
            if t["comparison"] == "<="
            else (t["value"] >= t["threshold"])
        )
        assert t["met"] == expected
    # The run's targets are its figures' targets, in order.
    per_figure = [t for fr in tiny_run.figures for t in fr.result.targets]
    assert [t.name for t in tiny_run.targets] == [t.name for t in per_figure]


def test_a_target_compares_in_its_direction_and_nan_never_meets_it():
    assert Target("a", "", 1.0, 2.0, "<=").met
    assert not Target("a", "", 3.0, 2.0, "<=").met
    assert Target("a", "", 3.0, 2.0, ">=").met
    assert not Target("a", "", math.nan, 2.0, ">=").met
    assert Target("a", "", math.nan, 2.0, ">=").to_json()["value"] is None


def test_the_tables_name_every_figure_and_target(tiny_run):
    text = format_table(tiny_run)
    for heading in ("1. Online", "2. Batched", "3. Backward", "4. Lexicographic", "5. RL"):
        assert heading in text
    for t in tiny_run.targets:
        assert t.name in text
    assert format_table(tiny_run, markdown=True).count("|---") >= 6
    summary = format_summary(tiny_run)
    assert "correct_batch, 4096 envs" in summary
    assert f"of {len(tiny_run.targets)}" in summary


def test_figures_record_agreement_of_the_compared_methods(tiny_json):
    fig = {name: f["record"] for name, f in tiny_json["figures"].items()}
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
    for kind in ("unbounded", "bounded"):  # the env's step and the wrapper's add up
        row = fig["overhead"]["env"]["variants"][f"{kind}+adr"]
        total = row["env_step_us"] + row["wrapper_step_us"]
        assert total == pytest.approx(row["wrapped_step_us"], rel=1e-9), kind
    for row in fig["torch_layer"].values():  # the layer and the bench's bare floor: ADR's map
        for size in row["sizes"].values():
            assert size["agreement"] < 1e-12
            assert size["bare_agreement"] < 1e-12


def test_the_torch_figures_function_floor_computes_nothing_and_passes_the_gradient(tiny_json):
    import torch

    from adrctl.bench.torch_layer import _nop_function

    nop = _nop_function()
    A = torch.randn(7, 3, dtype=torch.float64, requires_grad=True)
    G = torch.randn(7, 3, dtype=torch.float64)
    out = nop(A)
    assert out.shape == A.shape and out.data_ptr() != A.data_ptr()
    (grad,) = torch.autograd.grad(out, A, G)
    assert torch.equal(grad, G)
    for row in tiny_json["figures"]["torch_layer"]["record"].values():  # timed beside the layer
        for size in row["sizes"].values():
            assert size["median_us"]["function_floor"] > 0
            assert size["ratios"]["function_floor_over_layer"] > 0


def test_run_benchmarks_refuses_unknown_sizes_figures_and_threads():
    with pytest.raises(ConfigError, match="size: expected one of"):
        run_benchmarks("huge")
    with pytest.raises(ConfigError, match=r"figures: expected names from .*'nope'"):
        run_benchmarks("tiny", ["nope"])
    with pytest.raises(ConfigError, match="at least one name"):
        run_benchmarks("tiny", [])
    with pytest.raises(ConfigError, match="threads: expected an integer >= 0"):
        run_benchmarks("tiny", ["batch"], threads=-3)
    with pytest.raises(ConfigError, match=r"configs: given for figures that do not run"):
        run_benchmarks("tiny", ["batch"], configs={"online": None})


def test_a_figure_runs_with_a_config_of_its_own_type():
    from adrctl.bench.batch import BatchConfig

    run = run_benchmarks(
        "tiny", ["batch"], configs={"batch": BatchConfig(rounds=2, batch_seconds=1e-5, sizes=(3,))}
    )
    (fr,) = run.figures
    assert fr.config.sizes == (3,)
    assert set(run.to_json()["figures"]["batch"]["record"]["keep_straight"]["sizes"]) == {"3"}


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
    assert all(isinstance(v, float) for v in out["figures"]["batch"]["ratios"].values())


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--only", ","], "--only: expected comma-separated names from"),
        (["--only", "batch,nope"], r"--only: expected names from .*\['nope'\]"),
        (["--threads", "-3"], r"--threads: expected an integer in 0\.\.1024 .*got -3"),
        (["--output", "MISSING/out.json"], r"--output: the folder .*MISSING' does not exist"),
        (["--markdown", "MISSING/out.md"], r"--markdown: the folder .*MISSING' does not exist"),
    ],
)
def test_cli_bad_options_are_one_line_errors_with_exit_2_before_any_run(
    argv, message, capsys, tmp_path, monkeypatch
):
    from adrctl.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["bench", "--tiny", *argv]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err  # no progress line: nothing ran
    assert re.search(message, lines[0]), lines[0]


def test_cli_writes_output_and_markdown_files(tmp_path, capsys):
    from adrctl.cli import main

    out, md = tmp_path / "r.json", tmp_path / "r.md"
    argv = ["bench", "--tiny", "--only", "batch", "--output", str(out), "--markdown", str(md)]
    assert main(argv) == 0
    assert list(json.loads(out.read_text())["figures"]) == ["batch"]
    assert "| problem |" in md.read_text()
    assert "1. Batched correction" in capsys.readouterr().out


def test_a_target_whose_value_does_not_count_is_missed_whatever_its_value():
    t = Target("a", "", 1.0, 2.0, "<=", "detail", "3 of 10 calls failed")
    assert not t.met
    assert t.to_json()["invalid"] == "3 of 10 calls failed"
    assert t.to_json()["met"] is False


def test_jsonable_turns_numpy_booleans_and_arrays_into_json_values():
    from adrctl.bench.figure import jsonable

    got = jsonable({"b": np.bool_(True), "f": np.array([1.5, np.nan]), "i": np.arange(3)})
    assert got == {"b": True, "f": [1.5, None], "i": [0, 1, 2]}
    assert json.loads(json.dumps(got, allow_nan=False)) == got


def test_a_figure_that_raises_is_recorded_and_the_others_still_run():
    from adrctl.bench.batch import BatchConfig

    broken = BatchConfig(rounds=0, batch_seconds=1e-5, sizes=(3,))  # no round: no median
    run = run_benchmarks("tiny", ["online", "batch"], configs={"batch": broken})
    assert [fr.figure.name for fr in run.figures] == ["online"]
    (failure,) = run.failed
    assert failure.name == "batch"
    assert failure.error.startswith("StatisticsError")
    assert "Traceback" in failure.traceback
    out = json.loads(json.dumps(run.to_json(), allow_nan=False))
    assert out["failed"] == [{"figure": "batch", "error": failure.error}]
    assert list(out["figures"]) == ["online"]
    assert "Failed figures (not in the tables): batch" in format_table(run)


def test_cli_a_failed_figure_exits_1_and_still_prints_the_finished_ones(
    monkeypatch, capsys, tmp_path
):
    import adrctl.commands.bench as command
    from adrctl.bench.batch import BatchConfig
    from adrctl.cli import main

    real = command.run_benchmarks

    def with_a_broken_batch(size, figures, **kwargs):
        broken = BatchConfig(rounds=0, batch_seconds=1e-5, sizes=(3,))
        return real(size, figures, configs={"batch": broken}, **kwargs)

    monkeypatch.setattr(command, "run_benchmarks", with_a_broken_batch)
    out = tmp_path / "r.json"
    assert main(["bench", "--tiny", "--only", "online,batch", "--output", str(out)]) == 1
    captured = capsys.readouterr()
    assert "1. Online" in captured.out
    assert "adrctl bench: figure batch failed: StatisticsError" in captured.err
    assert list(json.loads(out.read_text())["figures"]) == ["online"]


def test_online_agreement_reports_a_nan_action_as_inf():
    from adrctl.bench.online import agreement

    case = build_case(keep_straight_problem(), samples=3, seed=0)
    case.layers["nan"] = lambda x, a: np.full_like(a, np.nan)
    case.layers["exact"] = case.adr
    got = agreement(case)
    assert got["nan"] == math.inf
    assert got["exact"] == 0.0


def test_largest_difference_keeps_a_nan_wherever_it_is():
    from adrctl.bench.figure import largest

    assert math.isnan(largest([np.array([0.0, 1.0]), np.array([np.nan, 0.5])]))
    assert largest([np.array([0.0, 1.0]), np.array([3.0])]) == 3.0
    assert largest([]) == 0.0


def test_bounded_daqp_target_does_not_count_a_time_with_failed_calls():
    from adrctl.bench.bounded import daqp_target

    failing = daqp_target({"median_us": 1.0, "success_rate": 0.7, "failures": 3}, 10)
    assert failing.value <= failing.threshold and not failing.met
    assert "3 of 10 calls failed" in failing.invalid
    passing = daqp_target({"median_us": 1.0, "success_rate": 1.0, "failures": 0}, 10)
    assert passing.met and passing.invalid == ""
