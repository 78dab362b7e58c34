"""Find the registered figures and run a selection of them: one typed `BenchRun`.

A figure is registered by its module alone: every public module of `adrctl.bench` that defines
a module-level `FIGURE` (an `adrctl.bench.figure.Figure`) is one. Nothing else lists them, so
two figures added on two branches never touch the same line.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import pkgutil
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any

from adrctl.bench.figure import SIZE_NAMES, Figure, FigureResult, Target, jsonable
from adrctl.bench.machine import machine_info
from adrctl.bench.threads import limit_threads
from adrctl.errors import ConfigError


@cache
def figures() -> tuple[Figure[Any], ...]:
    """Every registered figure, in table order (`Figure.order`, then name).

    Raises:
        ConfigError: two modules register the same figure name.
    """
    import adrctl.bench as package

    found: dict[str, Figure[Any]] = {}
    for info in pkgutil.iter_modules(package.__path__):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{package.__name__}.{info.name}")
        figure = getattr(module, "FIGURE", None)
        if not isinstance(figure, Figure):
            continue
        if figure.name in found:
            raise ConfigError(
                f"figure name {figure.name!r}: registered twice (adrctl.bench.{info.name})"
            )
        found[figure.name] = figure
    return tuple(sorted(found.values(), key=lambda f: (f.order, f.name)))


def figure_names() -> tuple[str, ...]:
    """The names of the registered figures, in table order."""
    return tuple(f.name for f in figures())


def select(names: Sequence[str] | None) -> tuple[Figure[Any], ...]:
    """The figures named in `names` (None: all), in table order.

    Raises:
        ConfigError: an empty selection or an unknown name.
    """
    known = figures()
    if names is None:
        return known
    wanted = list(names)
    available = [f.name for f in known]
    unknown = [n for n in wanted if n not in available]
    if unknown:
        raise ConfigError(f"figures: expected names from {available}, got {unknown}")
    if not wanted:
        raise ConfigError(f"figures: expected at least one name from {available}, got none")
    return tuple(f for f in known if f.name in wanted)


@dataclass(frozen=True)
class FigureRun:
    """One figure of a run: what ran, with which config, its result and its time."""

    figure: Figure[Any]
    config: Any
    result: FigureResult
    seconds: float


@dataclass(frozen=True)
class FigureFailure:
    """A figure that raised instead of returning its result (the others still ran)."""

    name: str
    error: str
    """`Type: message` of the exception."""
    traceback: str
    """The formatted traceback, for a bug report."""


@dataclass(frozen=True)
class BenchRun:
    """The result of `run_benchmarks`: the figures run, the machine, the threads."""

    size: str
    """"full", "quick" or "tiny" (figures given their own config record it in the JSON)."""
    figures: tuple[FigureRun, ...]
    machine: Mapping[str, Any]
    """`adrctl.bench.machine.machine_info()` at the start, with the load at the end."""
    threads: Mapping[str, Any]
    """The requested count and the state in force during the run."""
    elapsed_seconds: float
    failed: tuple[FigureFailure, ...] = ()
    """The figures that raised, in table order (their targets are not in `targets`)."""

    @property
    def targets(self) -> tuple[Target, ...]:
        """Every figure's targets, in table order."""
        return tuple(t for run in self.figures for t in run.result.targets)

    def to_json(self) -> dict[str, Any]:
        """One JSON-compatible object: per figure its config, ratios (numbers), targets, record."""
        out = {
            "size": self.size,
            "machine": self.machine,
            "threads": self.threads,
            "figures": {
                run.figure.name: {
                    "config": run.config,
                    "seconds": run.seconds,
                    "ratios": dict(run.result.ratios),
                    "targets": [t.to_json() for t in run.result.targets],
                    "record": run.result.record,
                }
                for run in self.figures
            },
            "targets": [t.to_json() for t in self.targets],
            "failed": [{"figure": f.name, "error": f.error} for f in self.failed],
            "elapsed_seconds": self.elapsed_seconds,
        }
        clean: dict[str, Any] = jsonable(out)
        return clean


def run_benchmarks(
    size: str = "full",
    figures: Sequence[str] | None = None,
    *,
    configs: Mapping[str, Any] | None = None,
    threads: int = 1,
    progress: Callable[[str], None] | None = None,
) -> BenchRun:
    """Run the selected figures at one size; return the typed run.

    Args:
        size: "full", "quick" or "tiny" (each figure's own config at that size).
        figures: figure names (None: all registered figures).
        configs: per figure name, a config of that figure's own type to use instead.
        threads: BLAS and torch threads during the run (`adrctl.bench.threads`); 0 keeps the
            libraries' defaults.
        progress: called with a line of text before each figure (e.g. print to stderr).

    A figure that raises (an `Exception`) is recorded in `BenchRun.failed` and the others still
    run; an interrupt (KeyboardInterrupt) ends the run.

    Raises:
        ConfigError: an unknown size or figure, a config for a figure not run, or a negative
            thread count.
    """
    if size not in SIZE_NAMES:
        raise ConfigError(f"size: expected one of {SIZE_NAMES}, got {size!r}")
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 0:
        raise ConfigError(f"threads: expected an integer >= 0 (0: library defaults), got {threads}")
    chosen = select(figures)
    overrides = dict(configs or {})
    stray = [name for name in overrides if name not in [f.name for f in chosen]]
    if stray:
        raise ConfigError(f"configs: given for figures that do not run: {stray}")
    start = time.perf_counter()
    machine = dict(machine_info())
    done: list[FigureRun] = []
    failed: list[FigureFailure] = []
    torch = any(f.uses_torch for f in chosen)
    with limit_threads(threads, torch=torch) as state:
        for i, figure in enumerate(chosen, start=1):
            config = overrides.get(figure.name, figure.sizes.get(size))
            if progress is not None:
                progress(f"adrctl bench: figure {i} of {len(chosen)} ({figure.name}) ...")
            t0 = time.perf_counter()
            try:
                result = figure.run(config)
            except Exception as exc:  # one figure's failure must not discard the others
                text = "".join(traceback.format_exception(exc))
                failed.append(FigureFailure(figure.name, f"{type(exc).__name__}: {exc}", text))
                continue
            done.append(FigureRun(figure, config, result, time.perf_counter() - t0))
    with contextlib.suppress(OSError):
        machine["load_average_end"] = [round(v, 2) for v in os.getloadavg()]
    return BenchRun(
        size=size,
        figures=tuple(done),
        machine=machine,
        threads={"requested": threads, "during_run": state},
        elapsed_seconds=time.perf_counter() - start,
        failed=tuple(failed),
    )


__all__ = [
    "BenchRun",
    "FigureFailure",
    "FigureRun",
    "figure_names",
    "figures",
    "run_benchmarks",
    "select",
]
