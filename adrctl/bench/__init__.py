"""`adrctl bench`: the speed of ADR against the alternatives, measured side by side, as ratios.

The bench is a registry of figures, one module each under `adrctl/bench/` (see their
docstrings for exactly what is timed): `online` (one step's correction against a QP projection,
a KKT re-solve, Dalal et al.'s closed form and a bare mat-vec), `batch` (`correct_batch` at
1 ... 4,096 environments), `backward` (the backward pass against the horizon), `bounded` (the
lexicographic QP per backend), `overhead` (ADRSafetyWrapper's share of DDPG training),
`torch_layer` (ADRLayer forward + backward), `lookahead` (the bounded lookahead step against
the one-step mode, a condensed MPC filter and CasADi Opti/IPOPT), `nonlinear` (the nonlinear
layer against an IPOPT safety filter) and `vector` (the vector wrappers' share of a
vectorised DDPG step). Every figure times its methods in the same loop
(interleaved rounds, medians, paired ratios); `machine` records where the numbers come from.

Adding a figure means adding one module, `adrctl/bench/<name>.py`, that defines:

1. a small frozen dataclass of its sizes (rounds, problem sizes, ...);
2. `run(config) -> FigureResult` (`adrctl.bench.figure`): its named ratios as numbers, its
   `Target`s, its `Table`s, its `SummaryRow`s and a JSON `record` of the raw measurements,
   which nothing outside the module reads;
3. `FIGURE = Figure(name=..., order=..., description=..., sizes=Sizes(full=..., quick=...,
   tiny=...), run=run)`; `order` places it in the tables (today's: 10 ... 70).

It is found by `figures()` without any other edit; `adrctl bench --only <name>` runs it and
`tests/test_bench.py` runs it at its `tiny` size.

Python use::

    from adrctl.bench import run_benchmarks
    run = run_benchmarks("quick", ["online", "batch"])    # a typed BenchRun
    run.targets, run.figures[0].result.ratios, run.to_json()
"""

from __future__ import annotations

from adrctl.bench.figure import (
    SIZE_NAMES,
    Figure,
    FigureResult,
    Sizes,
    SummaryRow,
    Table,
    Target,
)
from adrctl.bench.runner import (
    BenchRun,
    FigureFailure,
    FigureRun,
    figure_names,
    figures,
    run_benchmarks,
)

__all__ = [
    "SIZE_NAMES",
    "BenchRun",
    "Figure",
    "FigureFailure",
    "FigureResult",
    "FigureRun",
    "Sizes",
    "SummaryRow",
    "Table",
    "Target",
    "figure_names",
    "figures",
    "run_benchmarks",
]
