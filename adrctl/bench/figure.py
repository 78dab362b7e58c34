"""What a benchmark figure is: its sizes, its run, and the one typed result it returns.

A figure module under `adrctl/bench/` defines a module-level `FIGURE = Figure(...)`: a name (the
`--only` key), an order (its place in the tables), a small frozen config per size (`Sizes`) and
a `run(config) -> FigureResult`. The result carries everything the rest of the bench needs,
typed: named ratios (numbers), targets, tables of cells, summary rows and a JSON record of the
raw measurements. Only the figure's own module reads its record; everything else reads the
typed fields. See `adrctl.bench` for how the figures are found and run.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, is_dataclass
from typing import Any, Generic, Literal, TypeVar

import numpy as np

from adrctl.errors import ConfigError

#: The run sizes, largest first: `full` (the published numbers), `quick` (within about two
#: minutes) and `tiny` (the smoke-test size of the tests; its numbers mean little).
SIZE_NAMES = ("full", "quick", "tiny")

Comparison = Literal["<=", ">="]
Cell = str | int | float | None

C = TypeVar("C")


@dataclass(frozen=True)
class Sizes(Generic[C]):
    """A figure's config at each run size (`SIZE_NAMES`)."""

    full: C
    quick: C
    tiny: C

    def get(self, size: str) -> C:
        """The config of `size` ("full", "quick" or "tiny").

        Raises:
            ConfigError: an unknown size.
        """
        if size not in SIZE_NAMES:
            raise ConfigError(f"size: expected one of {SIZE_NAMES}, got {size!r}")
        value: C = getattr(self, size)
        return value


@dataclass(frozen=True)
class Target:
    """One target: `value` compared with `threshold`; NaN never meets it."""

    name: str
    """Stable identifier (`correct_vs_qp`, ...)."""
    description: str
    """What is required, in words, with the threshold."""
    value: float
    """The measured value."""
    threshold: float
    """The bound the value is compared with."""
    comparison: Comparison
    """`<=` (lower is better) or `>=`."""
    detail: str = ""
    """Where the value comes from (worst problem, cross-checks)."""
    invalid: str = ""
    """Why the value does not count (empty: it does); a target with a reason is missed
    whatever its value, e.g. a time of calls of which some failed."""

    @property
    def met(self) -> bool:
        """Whether the value meets the threshold (NaN and an `invalid` value never do)."""
        if self.invalid or not math.isfinite(self.value):
            return False
        if self.comparison == "<=":
            return self.value <= self.threshold
        return self.value >= self.threshold

    def to_json(self) -> dict[str, Any]:
        """JSON form, with `met`; a non-finite value becomes null."""
        out = jsonable(asdict(self))
        out["met"] = self.met
        return dict(out)


@dataclass(frozen=True)
class Table:
    """One table of a figure: a header and rows of cells (numbers are formatted by the CLI)."""

    header: tuple[str, ...]
    rows: tuple[tuple[Cell, ...], ...]
    caption: str = ""
    """A line printed above the table (empty: none)."""


@dataclass(frozen=True)
class SummaryRow:
    """One row of the compact summary table (`measure`, ADR's figure, an alternative's)."""

    measure: str
    adr: str
    alternative: str
    figure: str
    ratio: str


@dataclass(frozen=True)
class FigureResult:
    """Everything one figure reports, typed; `record` is for the JSON output only."""

    heading: str
    """Title of the figure's section in the tables (may name the problem and sizes)."""
    ratios: Mapping[str, float]
    """Named dimensionless ratios (`keep_straight.qp_over_adr`, ...), each a number."""
    targets: tuple[Target, ...] = ()
    tables: tuple[Table, ...] = ()
    summary: tuple[SummaryRow, ...] = ()
    notes: tuple[str, ...] = ()
    """Lines printed after the tables."""
    record: Mapping[str, Any] = field(default_factory=dict)
    """The raw measurements (JSON-compatible), written to `--json`; read by nobody else."""


@dataclass(frozen=True)
class Figure(Generic[C]):
    """A registered figure: declared once, as `FIGURE`, in its own module under adrctl/bench/."""

    name: str
    """The `--only` key and the JSON key."""
    order: int
    """Place in the tables (ascending; ties by name). Today's: 10, 20, ... 90."""
    description: str
    """One line for `--help` and the docs."""
    sizes: Sizes[C]
    """The figure's own frozen config per run size."""
    run: Callable[[C], FigureResult]
    """Runs the figure with one config."""
    uses_torch: bool = False
    """Whether torch's thread count matters (it is then limited too)."""


def jsonable(obj: Any) -> Any:
    """Plain JSON types: dataclasses, numpy scalars and arrays to Python, NaN to None, keys to str.

    numpy arrays become (nested) lists, numpy booleans `bool`, numpy integers `int`; anything
    else that is not a number becomes its `str`.
    """
    if is_dataclass(obj) and not isinstance(obj, type):
        return jsonable(asdict(obj))
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    try:
        value = float(obj)
    except (TypeError, ValueError):
        return str(obj)
    return value if math.isfinite(value) else None


def largest(differences: Sequence[Any]) -> float:
    """The largest entry of the arrays `differences`: NaN if any entry is NaN, 0 if none.

    For agreement checks: Python's `max` would drop a NaN that does not come first, and a
    failed method's NaN must show.
    """
    if not differences:
        return 0.0
    return float(np.max(np.concatenate([np.ravel(d) for d in differences])))


def worst(values: Mapping[str, float | None], lower_is_better: bool) -> tuple[float, str]:
    """The worst value over named problems (max when lower is better) and its name."""
    found = [(v, name) for name, v in values.items() if v is not None and not math.isnan(v)]
    if not found:
        return math.nan, "n/a"
    v, name = (max if lower_is_better else min)(found)
    return float(v), name


__all__ = [
    "SIZE_NAMES",
    "Cell",
    "Comparison",
    "Figure",
    "FigureResult",
    "Sizes",
    "SummaryRow",
    "Table",
    "Target",
    "jsonable",
    "largest",
    "worst",
]
