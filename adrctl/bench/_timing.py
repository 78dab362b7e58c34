"""Side-by-side timing: interleaved rounds of batched calls, medians, paired ratios.

Every figure times its methods in the same loop: in each round every method runs one batch of
`number` calls (`timeit.Timer`, which disables the garbage collector while it runs), in an order
that rotates from round to round, so that machine noise (other processes on a shared machine,
frequency changes) hits all methods alike. A method's figure is the median over rounds of its
per-call time; a ratio is the median over rounds of the per-round ratio of two methods measured
next to each other (paired), which cancels slow rounds better than a ratio of medians.
"""

from __future__ import annotations

import math
import statistics
import time
import timeit
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

#: Default duration of one batch of calls [s]: long enough to dwarf the timer, short enough
#: that a burst of noise spoils only a few batches of one round.
BATCH_SECONDS = 2e-3


@dataclass(frozen=True)
class Method:
    """A timed statement: `stmt` is run in the namespace `env` (`timeit.Timer`)."""

    stmt: str
    env: Mapping[str, Any]


@dataclass(frozen=True)
class Timings:
    """Per-call times [s] of each method, one value per round (same rounds for all methods)."""

    rounds: dict[str, list[float]]
    number: dict[str, int]

    def median(self, name: str) -> float:
        """Median per-call time [s] of `name`."""
        return statistics.median(self.rounds[name])

    def ratio(self, slow: str, fast: str) -> float:
        """Median over rounds of `time(slow) / time(fast)` (paired, same round)."""
        pairs = [s / f for s, f in zip(self.rounds[slow], self.rounds[fast], strict=True) if f > 0]
        return statistics.median(pairs) if pairs else math.nan

    def spread(self, name: str) -> float:
        """Interquartile range over the median of `name` (noise indicator, dimensionless)."""
        values = sorted(self.rounds[name])
        if len(values) < 4:
            return 0.0
        q = statistics.quantiles(values, n=4)
        med = statistics.median(values)
        return (q[2] - q[0]) / med if med > 0 else math.nan


def _calibrate(timer: timeit.Timer, batch_seconds: float, max_number: int) -> int:
    """Number of calls that take about `batch_seconds` (also warms the method up)."""
    number = 1
    while True:
        elapsed = timer.timeit(number)
        if elapsed >= batch_seconds / 4 or number >= max_number:
            break
        number = min(max_number, number * 4)
    per_call = elapsed / number
    return max(1, min(max_number, int(batch_seconds / max(per_call, 1e-9))))


def compare(
    methods: Mapping[str, Method],
    *,
    rounds: int,
    batch_seconds: float = BATCH_SECONDS,
    max_number: int = 100_000,
    number: Mapping[str, int] | None = None,
) -> Timings:
    """Time `methods` side by side over `rounds` interleaved rounds.

    Args:
        methods: name -> statement to time.
        rounds: number of rounds (each method runs one batch per round).
        batch_seconds: target duration of one batch [s] (calibrated per method after warm-up).
        max_number: largest batch.
        number: fixed batch sizes by name (skips calibration for those).

    Returns:
        The per-call time of every method in every round.
    """
    timers = {name: timeit.Timer(m.stmt, globals=dict(m.env)) for name, m in methods.items()}
    sizes: dict[str, int] = {}
    for name, timer in timers.items():
        if number is not None and name in number:
            timer.timeit(1)  # warm-up
            sizes[name] = int(number[name])
        else:
            sizes[name] = _calibrate(timer, batch_seconds, max_number)
    names = list(timers)
    out: dict[str, list[float]] = {name: [] for name in names}
    for r in range(rounds):
        shift = r % len(names)
        for name in names[shift:] + names[:shift]:
            out[name].append(timers[name].timeit(sizes[name]) / sizes[name])
    return Timings(out, sizes)


def time_calls(
    functions: Mapping[str, Callable[[Any], Any]],
    inputs: Sequence[Any],
    *,
    repeat: int = 1,
) -> dict[str, list[float]]:
    """Time single calls `f(inputs[i])` of each function, interleaved per input [s per call].

    For slow calls (a QP, a full solve), where one call already dwarfs the timer. The order of
    the functions rotates from input to input; each input is timed `repeat` times per function.
    """
    names = list(functions)
    out: dict[str, list[float]] = {name: [] for name in names}
    clock = time.perf_counter_ns
    for i, item in enumerate(inputs):
        shift = i % len(names)
        for name in names[shift:] + names[:shift]:
            f = functions[name]
            for _ in range(repeat):
                t0 = clock()
                f(item)
                out[name].append((clock() - t0) * 1e-9)
    return out


def time_chunks(
    functions: Mapping[str, Callable[[Any], Any]],
    inputs: Sequence[Any],
    *,
    chunks: int,
) -> dict[str, list[float]]:
    """Time single calls `f(inputs[i])`, each function running a chunk of inputs in a row.

    The inputs are split into `chunks` consecutive chunks; in round r every function (in an
    order rotating with r) runs chunk r, one timed call per input [s per call]. Unlike
    `time_calls`, a function's calls follow each other, so one function's cache footprint does
    not slow the next one's first instructions (a large effect between QP backends: daqp's
    median doubles when it alternates call by call with osqp and clarabel).
    """
    names = list(functions)
    out: dict[str, list[float]] = {name: [] for name in names}
    clock = time.perf_counter_ns
    n = len(inputs)
    bounds = [round(i * n / max(1, chunks)) for i in range(max(1, chunks) + 1)]
    for r in range(max(1, chunks)):
        part = inputs[bounds[r] : bounds[r + 1]]
        shift = r % len(names)
        for name in names[shift:] + names[:shift]:
            f = functions[name]
            times = out[name]
            for item in part:
                t0 = clock()
                f(item)
                times.append((clock() - t0) * 1e-9)
    return out


def loglog_slope(xs: Sequence[float], ys: Sequence[float]) -> float:
    """Least-squares slope of log(y) against log(x) (the scaling exponent)."""
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys, strict=True) if x > 0 and y > 0]
    if len(pts) < 2:
        return math.nan
    mx = sum(p[0] for p in pts) / len(pts)
    my = sum(p[1] for p in pts) / len(pts)
    sxx = sum((p[0] - mx) ** 2 for p in pts)
    sxy = sum((p[0] - mx) * (p[1] - my) for p in pts)
    return sxy / sxx if sxx > 0 else math.nan


__all__ = [
    "BATCH_SECONDS",
    "Method",
    "Timings",
    "compare",
    "loglog_slope",
    "time_calls",
    "time_chunks",
]
