"""Figure 3: the backward pass against the horizon, ADR against ConstrainedLQR and solve_kkt.

One random problem family (nx = 6, nu = 3; one state row and one mixed row at every stage, two
terminal rows; `||Fs||_2 = 0.9`, so states stay bounded), the same instance per horizon for the
three methods:

- `adr`: `ADRPlan(dynamics, constraints)` (SVD per stage, row compression);
- `lqr`: `ConstrainedLQR(dynamics, constraints, Q=I, R=I, Qf=I)` (the same recursion plus the
  cost-to-go);
- `kkt`: `solve_kkt(..., Q=I, R=I, Qf=I, x0)`, the whole horizon as one sparse KKT system
  (sparse LU; only when that matrix looks singular does it fall back to a dense rank test).

Each is run `repeats` times per horizon, interleaved (rounds over horizons and methods, the
order rotating), median seconds. A method whose first run at a horizon exceeds `cap_seconds`,
or (the alternatives only) whose extrapolated time exceeds twice that, is not run at longer
horizons (reported as skipped). The scaling exponent is the least-squares slope of log(seconds)
against log(T) over the horizons run; per-step time is seconds / T.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from adrctl.bench._timing import loglog_slope
from adrctl.bench.figure import Figure, FigureResult, Sizes, SummaryRow, Table, Target
from adrctl.bench.problems import Problem, random_problem
from adrctl.solvers.adr import ADRPlan
from adrctl.solvers.kkt import solve_kkt
from adrctl.solvers.lqr import ConstrainedLQR

HORIZONS = (100, 200, 500, 1000, 2000, 5000, 10000)
NX, NU = 6, 3

#: Flatness criterion: per-step time at the longest horizon over that at the shortest.
FLAT_RATIO = 1.5


def backward_problem(horizon: int) -> Problem:
    """The problem of figure 3 at one horizon (seeded, feasible, bounded states)."""
    return random_problem(
        f"backward_T{horizon}",
        nx=NX,
        nu=NU,
        horizon=horizon,
        state_rows=1,
        mixed_rows=1,
        terminal_rows=2,
        seed=3,
    )


def _methods(problem: Problem) -> dict[str, Callable[[], Any]]:
    I_x, I_u = np.eye(problem.nx), np.eye(problem.nu)
    dyn, lc, x0 = problem.dynamics, problem.constraints, problem.x0
    return {
        "adr": lambda: ADRPlan(dyn, lc),
        "lqr": lambda: ConstrainedLQR(dyn, lc, I_x, I_u, I_x),
        "kkt": lambda: solve_kkt(dyn, lc, I_x, I_u, I_x, x0),
    }


def _too_slow(
    done: dict[int, list[float]],
    horizons: tuple[int, ...],
    T: int,
    cap_seconds: float,
    predict: bool = True,
) -> str | None:
    """Why `T` is skipped: an earlier run over the cap, or a predicted time over twice the cap.

    The prediction extrapolates the last two measured horizons with their own exponent (at
    least 1); it is not used for ADR itself (`predict=False`), whose figure must not depend
    on one noisy run.
    """
    measured = [H for H in horizons if H < T and done[H]]
    if not measured:
        return None
    last = measured[-1]
    if done[last][0] > cap_seconds:
        return f"the run at T = {last} took {done[last][0]:.3g} s > the cap of {cap_seconds:g} s"
    if not predict:
        return None
    slope = 1.0
    if len(measured) >= 2:
        prev = measured[-2]
        slope = max(1.0, math.log(done[last][0] / done[prev][0]) / math.log(last / prev))
    predicted = done[last][0] * (T / last) ** slope
    if predicted > 2.0 * cap_seconds:
        return (
            f"predicted {predicted:.3g} s (exponent {slope:.2f}) > twice the cap of "
            f"{cap_seconds:g} s"
        )
    return None


#: Largest accepted scaling exponent of ADR's backward pass.
EXPONENT_TARGET = 1.1


@dataclass(frozen=True)
class BackwardConfig:
    """Sizes of the backward-pass figure."""

    horizons: tuple[int, ...]
    """Horizons T."""
    repeats: int
    """Runs per horizon and method."""
    cap_seconds: float
    """A method slower than this [s] at one horizon is not run at longer ones."""


def measure(config: BackwardConfig) -> dict[str, Any]:
    """The backward figure's record: seconds per pass, exponent, per-step µs (module doc)."""
    horizons, repeats, cap_seconds = config.horizons, config.repeats, config.cap_seconds
    problems = {T: backward_problem(T) for T in horizons}
    names = ("adr", "lqr", "kkt")
    times: dict[str, dict[int, list[float]]] = {n: {T: [] for T in horizons} for n in names}
    skipped: dict[str, dict[str, str]] = {n: {} for n in names}
    for r in range(repeats):
        for i, T in enumerate(horizons):
            funcs = _methods(problems[T])
            order = list(names[(r + i) % 3 :] + names[: (r + i) % 3])
            for name in order:
                if str(T) in skipped[name]:
                    continue
                if r == 0:
                    why = _too_slow(times[name], horizons, T, cap_seconds, name != "adr")
                    if why is not None:
                        skipped[name][str(T)] = why
                        continue
                elif not times[name][T]:
                    continue
                t0 = time.perf_counter()
                funcs[name]()
                times[name][T].append(time.perf_counter() - t0)
    out: dict[str, Any] = {
        "problem": backward_problem(horizons[0]).description.replace(
            f"T = {horizons[0]}", "T varies"
        ),
        "horizons": list(horizons),
        "repeats": repeats,
        "cap_seconds": cap_seconds,
        "methods": {},
    }
    for name in names:
        Ts = [T for T in horizons if times[name][T]]
        med = {T: statistics.median(times[name][T]) for T in Ts}
        per_step = {T: med[T] / T * 1e6 for T in Ts}
        flat = (per_step[Ts[-1]] / per_step[Ts[0]]) if len(Ts) >= 2 else math.nan
        out["methods"][name] = {
            "seconds": {str(T): med[T] for T in Ts},
            "per_step_us": {str(T): per_step[T] for T in Ts},
            "exponent": loglog_slope([float(T) for T in Ts], [med[T] for T in Ts]),
            "per_step_last_over_first": flat,
            "skipped": skipped[name],
        }
    adr = out["methods"]["adr"]["seconds"]
    out["ratios"] = {
        f"{name}_over_adr": {
            T: out["methods"][name]["seconds"][T] / adr[T]
            for T in out["methods"][name]["seconds"]
            if T in adr
        }
        for name in ("lqr", "kkt")
    }
    return out


def run(config: BackwardConfig) -> FigureResult:
    """The backward figure: measure, then its ratios, targets, table and summary."""
    b = measure(config)
    methods = b["methods"]
    adr = methods["adr"]
    ratios = {
        f"{name}.T{T}": value for name, per_T in b["ratios"].items() for T, value in per_T.items()
    }
    ratios["adr.per_step_last_over_first"] = adr["per_step_last_over_first"]
    targets = (
        Target(
            "backward_exponent",
            "backward-pass scaling exponent <= 1.1 (log-log fit over T)",
            adr["exponent"],
            EXPONENT_TARGET,
            "<=",
            f"lqr {methods['lqr']['exponent']:.2f}, kkt {methods['kkt']['exponent']:.2f}",
        ),
        Target(
            "backward_flat",
            "per-step backward time flat in T: per-step(T_max) / per-step(T_min) <= 1.5",
            adr["per_step_last_over_first"],
            FLAT_RATIO,
            "<=",
            "per-step µs: " + ", ".join(f"T={T}: {us:.0f}" for T, us in adr["per_step_us"].items()),
        ),
    )
    rows: list[tuple[Any, ...]] = []
    for T in b["horizons"]:
        cells: list[Any] = [T]
        for name in ("adr", "lqr", "kkt"):
            cells += [
                methods[name]["seconds"].get(str(T)),
                methods[name]["per_step_us"].get(str(T)),
            ]
        rows.append(tuple(cells))
    rows.append(
        ("exponent", adr["exponent"], "", methods["lqr"]["exponent"], "",
         methods["kkt"]["exponent"], "")
    )  # fmt: skip
    table = Table(
        ("T", "ADR s", "ADR µs/step", "LQR s", "LQR µs/step", "KKT s", "KKT µs/step"), tuple(rows)
    )
    notes = tuple(
        f"- {name} skipped at T = {T}: {why}"
        for name in ("adr", "lqr", "kkt")
        for T, why in methods[name]["skipped"].items()
    )
    T_max = max(adr["seconds"], key=int)
    summary: list[SummaryRow] = []
    what = f"backward pass, T = {T_max}"
    adr_cell = f"{adr['seconds'][T_max]:.3g} s (exponent {adr['exponent']:.2f})"
    for name, label in (("lqr", "ConstrainedLQR"), ("kkt", "solve_kkt")):
        m = methods[name]
        if T_max in m["seconds"]:
            alt = f"{m['seconds'][T_max]:.3g} s (exponent {m['exponent']:.2f})"
            ratio = f"{m['seconds'][T_max] / adr['seconds'][T_max]:.3g}x ADR's time"
        else:
            alt, ratio = "skipped", ""
        summary.append(SummaryRow(what, adr_cell, label, alt, ratio))
        what, adr_cell = "", ""
    return FigureResult(
        heading=f"Backward pass vs horizon (seconds; {b['problem']})",
        ratios=ratios,
        targets=targets,
        tables=(table,),
        summary=tuple(summary),
        notes=notes,
        record=b,
    )


FIGURE = Figure(
    name="backward",
    order=30,
    description="the backward pass against the horizon, with ConstrainedLQR and solve_kkt",
    sizes=Sizes(
        full=BackwardConfig(horizons=HORIZONS, repeats=3, cap_seconds=20.0),
        quick=BackwardConfig(horizons=(100, 300, 1000, 3000, 10000), repeats=3, cap_seconds=1.0),
        tiny=BackwardConfig(horizons=(20, 40, 80), repeats=1, cap_seconds=1.0),
    ),
    run=run,
)


__all__ = [
    "EXPONENT_TARGET",
    "FIGURE",
    "FLAT_RATIO",
    "HORIZONS",
    "BackwardConfig",
    "backward_problem",
    "measure",
    "run",
]
