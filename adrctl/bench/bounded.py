"""Figure 4: the lexicographic QP of bounded actions (paper Sec. 5.2), per qpsolvers backend.

Problems like the intermediate-station task's: the particle (nu = 5), `D = Box(0, 1)`, and the
constraint directions `P` (and weights `S`) of the stages of its ADR plan. Each sample draws a
stage, a feasible action `a*` inside the box (uniform in [0.05, 0.95]^5) and moves it along the
free directions, `a_hat = a* + Z Z^T d`, until it leaves the box: `a_hat` meets the equality
constraint (as an ADR action does) but not the bounds, and `a*` shows that both can be met.
So level 1 must reach residual 0 and every backend must return the same (unique) action.

Per backend (`LexicographicProjector(Box(0, 1), solver=name, fallback=())`, no fallback, so
that each backend is judged alone): median µs per `project` call, success rate (`found`), worst
box violation, worst equality residual `||S * P^T (a - a*)||` (what `correct_bounded` reports
as `||Na a + Ns x + n1||` for a state at which `a*` is feasible) and the largest difference to
the daqp answer. The fast path (`a_hat` already inside the box, no QP) is timed separately.

Timing: one `perf_counter_ns` pair per call; the samples are split into chunks of about 25 and in
each round every backend runs one chunk in a row (order rotating): so every backend sees the
same samples under the same machine noise, but not the cache footprint of another backend's
previous call (alternating call by call with osqp and clarabel doubled daqp's median).
"""

from __future__ import annotations

import math
import os
import statistics
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import qpsolvers

from adrctl._stdout import stdout_fd_to
from adrctl._validation import FloatArray
from adrctl.bench._timing import Method, compare, time_chunks
from adrctl.bench.figure import Figure, FigureResult, Sizes, SummaryRow, Table, Target
from adrctl.bench.problems import intermediate_station_problem
from adrctl.errors import SolverError
from adrctl.solvers.adr import ADRPlan
from adrctl.solvers.lexqp import Box, LexicographicProjector

BACKENDS = ("daqp", "clarabel", "quadprog", "proxqp", "piqp", "osqp")


def samples(count: int, seed: int = 0) -> list[dict[str, Any]]:
    """Bounded-projection problems: stage data P, S and a feasible `a_star`, an `a_hat` outside."""
    problem = intermediate_station_problem(seed)
    plan = ADRPlan(problem.dynamics, problem.constraints)
    stages = [k for k in range(plan.horizon) if plan.rank[k] > 0]
    rng = np.random.default_rng(seed)
    out: list[dict[str, Any]] = []
    nu = plan.nu
    for _ in range(count):
        k = int(rng.choice(stages))
        P, S = plan.P[k], plan.S[k]
        a_star = rng.uniform(0.05, 0.95, nu)
        d = rng.standard_normal(nu)
        d -= P @ (P.T @ d)  # free directions only: P^T a_hat = P^T a_star
        a_hat = a_star + d
        while np.all((a_hat >= 0.0) & (a_hat <= 1.0)):
            d *= 2.0
            a_hat = a_star + d
        out.append({"stage": k, "P": P, "S": S, "a_star": a_star, "a_hat": a_hat})
    return out


def _residual(sample: dict[str, Any], a: FloatArray) -> float:
    P, S = sample["P"], sample["S"]
    return float(np.linalg.norm(S * (P.T @ (a - sample["a_star"]))))


def _violation(a: FloatArray) -> float:
    return float(max(0.0, np.max(a - 1.0), np.max(-a)))


@dataclass(frozen=True)
class BoundedConfig:
    """Sizes of the bounded-projection figure."""

    samples: int
    """Bounded projection problems per backend."""
    fast_rounds: int
    """Rounds of the fast-path timing."""
    batch_seconds: float
    """Target duration of one timed batch of fast-path calls [s]."""


def measure(config: BoundedConfig) -> dict[str, Any]:
    """The bounded figure's record: per-backend µs, success, residuals; the fast path."""
    count, fast_rounds, batch_seconds = config.samples, config.fast_rounds, config.batch_seconds
    installed = [b for b in BACKENDS if b in qpsolvers.available_solvers]
    box = Box(0.0, 1.0, shape=(5,))
    projectors = {b: LexicographicProjector(box, solver=b, fallback=()) for b in installed}
    data = samples(count)
    results: dict[str, list[Any]] = {b: [None] * count for b in installed}

    def caller(name: str) -> Any:
        proj = projectors[name]

        def call(i: int) -> None:
            s = data[i]
            try:
                results[name][i] = proj.project(s["a_hat"], s["P"])
            except SolverError as exc:
                results[name][i] = exc

        return call

    with warnings.catch_warnings(), stdout_fd_to(os.devnull):
        warnings.simplefilter("ignore")
        warm = {b: caller(b) for b in installed}
        for i in range(min(count, 8)):  # warm-up: per-stage caches, imports
            for f in warm.values():
                f(i)
        chunks = max(1, min(count, count // 25))
        timings = time_chunks({b: caller(b) for b in installed}, list(range(count)), chunks=chunks)
    ref_name = "daqp" if "daqp" in installed else installed[0]
    per_backend: dict[str, Any] = {}
    for b in installed:
        found = [r for r in results[b] if not isinstance(r, Exception) and r.found]
        idx = [i for i, r in enumerate(results[b]) if not isinstance(r, Exception) and r.found]
        residuals = [_residual(data[i], results[b][i].action) for i in idx]
        violations = [_violation(results[b][i].action) for i in idx]
        diffs = []
        for i in idx:
            ref = results[ref_name][i]
            if not isinstance(ref, Exception) and ref.found:
                diffs.append(float(np.max(np.abs(results[b][i].action - ref.action))))
        per_backend[b] = {
            "median_us": statistics.median(timings[b]) * 1e6,
            "success_rate": len(found) / count,
            "failures": count - len(found),
            "worst_equality_residual": max(residuals) if residuals else math.nan,
            "worst_box_violation": max(violations) if violations else math.nan,
            f"max_diff_vs_{ref_name}": max(diffs) if diffs else math.nan,
        }
    # Fast path: a_hat inside the box, no QP (daqp projector), against one bare mat-vec.
    s0 = data[0]
    proj = projectors[ref_name]
    env = {"proj": proj, "a": s0["a_star"], "P": s0["P"], "W": np.eye(5), "v": s0["a_star"]}
    fast = compare(
        {"fast_path": Method("proj.project(a, P)", env), "matvec": Method("W @ v", env)},
        rounds=fast_rounds,
        batch_seconds=batch_seconds,
    )
    return {
        "problem": "particle (nu = 5), Box(0, 1), P and S from the intermediate-station plan; "
        "a_hat = a* + Z Z^T d outside the box, a* inside",
        "samples": count,
        "backends": per_backend,
        "reference": ref_name,
        "fast_path": {
            "backend": ref_name,
            "median_us": fast.median("fast_path") * 1e6,
            "matvec_median_us": fast.median("matvec") * 1e6,
            "fast_path_over_matvec": fast.ratio("fast_path", "matvec"),
            "rounds": fast_rounds,
        },
    }


def daqp_target(daqp: dict[str, Any], samples: int) -> Target:
    """The daqp target: its median µs per call, not counted if some calls failed."""
    failures = int(daqp["failures"])
    return Target(
        "lexqp_daqp",
        "lexicographic QP with daqp: median <= 100 µs per step (a_hat outside the box)",
        daqp["median_us"],
        100.0,
        "<=",
        f"success rate {daqp['success_rate']:.1%}",
        f"{failures} of {samples} calls failed (their time is in the median)" if failures else "",
    )


def run(config: BoundedConfig) -> FigureResult:
    """The bounded figure: measure, then its ratios, targets, table and summary."""
    bq = measure(config)
    ref, backends, fp = bq["reference"], bq["backends"], bq["fast_path"]
    ratios = {"fast_path_over_matvec": fp["fast_path_over_matvec"]}
    for name, r in backends.items():
        ratios[f"{name}.median_over_{ref}"] = r["median_us"] / backends[ref]["median_us"]
    targets: tuple[Target, ...] = ()
    summary: tuple[SummaryRow, ...] = ()
    if "daqp" in backends:
        d = backends["daqp"]
        targets = (
            daqp_target(d, bq["samples"]),
            Target(
                "lexqp_fast_path",
                "lexicographic QP fast path (a_hat inside the box): median <= 5 µs",
                fp["median_us"],
                5.0,
                "<=",
                f"{fp['fast_path_over_matvec']:.1f}x one bare mat-vec",
            ),
        )
        summary = (
            SummaryRow(
                "bounded step, lexicographic QP",
                f"{d['median_us']:.3g} µs (daqp)",
                "fast path (a_hat inside)",
                f"{fp['median_us']:.3g} µs",
                "",
            ),
        )
    table = Table(
        ("backend", "median µs", "success", "worst residual", "worst box violation",
         f"max diff vs {ref}"),
        tuple(
            (name, r["median_us"], r["success_rate"], r["worst_equality_residual"],
             r["worst_box_violation"], r[f"max_diff_vs_{ref}"])
            for name, r in backends.items()
        ),
    )  # fmt: skip
    note = (
        f"Fast path (a_hat inside the box, no QP): {fp['median_us']:.3g} µs "
        f"({fp['fast_path_over_matvec']:.3g}x one 5x5 mat-vec)."
    )
    return FigureResult(
        heading=f"Lexicographic QP per step ({bq['samples']} problems; {bq['problem']})",
        ratios=ratios,
        targets=targets,
        tables=(table,),
        summary=summary,
        notes=("", note),
        record=bq,
    )


FIGURE = Figure(
    name="bounded",
    order=40,
    description="the lexicographic QP of bounded actions per qpsolvers backend; the fast path",
    sizes=Sizes(
        full=BoundedConfig(samples=1000, fast_rounds=61, batch_seconds=5e-4),
        quick=BoundedConfig(samples=150, fast_rounds=21, batch_seconds=5e-4),
        tiny=BoundedConfig(samples=12, fast_rounds=3, batch_seconds=1e-4),
    ),
    run=run,
)


__all__ = ["BACKENDS", "FIGURE", "BoundedConfig", "daqp_target", "measure", "run", "samples"]
