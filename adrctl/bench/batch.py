"""Figure 2: batched correction, `ADRPlan.correct_batch` for N environments at one stage.

Compared side by side at each N:

- `correct_batch(t, X, A)` (input checks included);
- `loop`: N calls of `correct(t, x_i, a_i)` in a Python loop (what a vector env without the
  batched call would do), for N <= `loop_max`;
- `gemm`: the floor, one bare numpy matrix product `Y @ W.T` of the same size, with
  `Y = [A X 1]` (N, nu + nx + 1) prepared in advance.

Reported as actions per second (N / time per call).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from adrctl.bench._timing import Method, compare
from adrctl.bench.figure import Figure, FigureResult, Sizes, SummaryRow, Table, Target, worst
from adrctl.bench.problems import keep_straight_problem, random_problem
from adrctl.solvers.adr import ADRPlan

SIZES = (1, 64, 1024, 4096)


def _loop(plan: ADRPlan, t: int, X: Any, A: Any) -> list[Any]:
    correct = plan.correct
    return [correct(t, x, a) for x, a in zip(X, A, strict=True)]


#: Target throughput of `correct_batch` at the largest N [actions/s].
TARGET_ACTIONS_PER_S = 2e7


@dataclass(frozen=True)
class BatchConfig:
    """Sizes of the batched-correction figure."""

    rounds: int
    """Rounds per number of environments."""
    batch_seconds: float
    """Target duration of one timed batch of calls [s]."""
    sizes: tuple[int, ...] = SIZES
    """Numbers of environments N."""
    loop_max: int = 1024
    """Largest N at which the Python loop of `correct` is timed."""


def measure(config: BatchConfig) -> dict[str, Any]:
    """The batch figure's record: actions/s of the batched correction on two problems."""
    rounds, batch_seconds, sizes = config.rounds, config.batch_seconds, config.sizes
    loop_max = config.loop_max
    problems = [
        keep_straight_problem(),
        random_problem(
            "random10", nx=10, nu=10, horizon=20, state_rows=2, mixed_rows=2, terminal_rows=3
        ),
    ]
    out: dict[str, Any] = {}
    for problem in problems:
        plan = ADRPlan(problem.dynamics, problem.constraints)
        t = next(k for k in range(1, plan.horizon) if plan.rank[k] > 0)
        amap = plan.affine_map(t)
        W = np.ascontiguousarray(np.hstack([amap.M, amap.K, amap.k[:, None]]))
        rng = np.random.default_rng(0)
        rows: dict[str, Any] = {}
        for n in sizes:
            X = rng.standard_normal((n, plan.nx))
            A = rng.standard_normal((n, plan.nu))
            Y = np.hstack([A, X, np.ones((n, 1))])
            WT = np.ascontiguousarray(W.T)
            env = {"plan": plan, "t": t, "X": X, "A": A, "Y": Y, "WT": WT, "loop": _loop}
            methods = {
                "correct_batch": Method("plan.correct_batch(t, X, A)", env),
                "gemm": Method("Y @ WT", env),
            }
            if n <= loop_max:
                methods["loop"] = Method("loop(plan, t, X, A)", env)
            tm = compare(methods, rounds=rounds, batch_seconds=batch_seconds)
            rows[str(n)] = {
                "median_us": {name: tm.median(name) * 1e6 for name in methods},
                "actions_per_s": {name: n / tm.median(name) for name in methods},
                "ratios": {
                    "correct_batch_over_gemm": tm.ratio("correct_batch", "gemm"),
                    "loop_over_correct_batch": (
                        tm.ratio("loop", "correct_batch") if "loop" in methods else None
                    ),
                },
            }
            # Same answers: the batch equals the loop of single corrections.
            ref = np.vstack(_loop(plan, t, X[:64], A[:64]))
            got = plan.correct_batch(t, X[:64], A[:64])
            rows[str(n)]["agreement"] = float(np.max(np.abs(got - ref)))
        out[problem.name] = {
            "description": problem.description,
            "stage": t,
            "nx": plan.nx,
            "nu": plan.nu,
            "rounds": rounds,
            "sizes": rows,
        }
    return out


def run(config: BatchConfig) -> FigureResult:
    """The batch figure: measure, then its ratios, target, table and summary."""
    record = measure(config)
    n = str(max(config.sizes))
    ratios: dict[str, float] = {}
    rows: list[tuple[Any, ...]] = []
    summary: list[SummaryRow] = []
    for name, r in record.items():
        for size, row in r["sizes"].items():
            aps = row["actions_per_s"]
            for key, value in row["ratios"].items():
                if value is not None:
                    ratios[f"{name}.N{size}.{key}"] = value
            rows.append(
                (name, size, aps["correct_batch"], aps.get("loop"), aps["gemm"],
                 row["ratios"]["correct_batch_over_gemm"])
            )  # fmt: skip
        top = r["sizes"][n]
        summary.append(
            SummaryRow(
                f"correct_batch, {n} envs, {name}",
                f"{top['actions_per_s']['correct_batch'] / 1e6:.3g} M actions/s",
                "one bare GEMM (floor)",
                f"{top['actions_per_s']['gemm'] / 1e6:.3g} M actions/s",
                f"ADR {top['ratios']['correct_batch_over_gemm']:.3g}x",
            )
        )
    v, where = worst(
        {name: r["sizes"][n]["actions_per_s"]["correct_batch"] for name, r in record.items()},
        False,
    )
    target = Target(
        "batched_throughput",
        f"correct_batch >= 20 M actions/s at {n} environments",
        v,
        TARGET_ACTIONS_PER_S,
        ">=",
        f"worst problem: {where}",
    )
    table = Table(
        ("problem", "N", "correct_batch", "loop of correct", "one GEMM", "batch / GEMM"),
        tuple(rows),
    )
    return FigureResult(
        heading="Batched correction (actions/s)",
        ratios=ratios,
        targets=(target,),
        tables=(table,),
        summary=tuple(summary),
        record=record,
    )


FIGURE = Figure(
    name="batch",
    order=20,
    description="correct_batch for 1 ... 4,096 environments against a loop and one GEMM",
    sizes=Sizes(
        full=BatchConfig(rounds=41, batch_seconds=5e-4),
        quick=BatchConfig(rounds=15, batch_seconds=5e-4),
        tiny=BatchConfig(rounds=3, batch_seconds=1e-4),
    ),
    run=run,
)


__all__ = ["FIGURE", "SIZES", "TARGET_ACTIONS_PER_S", "BatchConfig", "measure", "run"]
