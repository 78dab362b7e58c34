"""Learning curves like Figs. 5 and 6 of the paper: reward and constraint violation.

For each task: a reward panel and a violation panel (log scale), one line per method:
the median over seeds with a 25-75 % band. Each seed's curve is first smoothed with a
trailing moving average of `smooth` episodes (the paper plots "the mean of accumulated
return in a certain number of episodes"). A log axis cannot show 0, so violations below
`VIOLATION_FLOOR` (exact zeros, e.g. episodes without a constrained step) are drawn at
the floor, marked by a dotted line: the paper's "0 violated constraint" line.
Figures are drawn on the Agg canvas without pyplot (no window, no backend switch).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from adrctl.errors import ConfigError
from adrctl.rl.runs import RunLog, find_runs

VIOLATION_FLOOR = 1e-18
"""Violations below this (exact zeros included) are drawn at it on the log axis."""

METHOD_COLORS = {"ddpg": "tab:blue", "ddpg+adr": "tab:red", "ddpg+shaping": "tab:green"}
METHOD_LABELS = {"ddpg": "DDPG", "ddpg+adr": "DDPG+ADR", "ddpg+shaping": "DDPG+shaping"}


def smooth_curve(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average; the first entries average what is there so far."""
    v = np.asarray(values, dtype=np.float64)
    if window <= 1 or v.size == 0:
        return v.copy()
    c = np.cumsum(np.insert(v, 0, 0.0))
    n = np.arange(1, v.size + 1)
    lo = np.maximum(0, n - window)
    return (c[n] - c[lo]) / (n - lo)


def seed_quantiles(curves: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median, 25 % and 75 % quantiles across seeds, episode by episode.

    Curves of different lengths are padded with NaN: each episode uses the seeds that
    reached it.
    """
    n = max(len(c) for c in curves)
    stack = np.full((len(curves), n), np.nan)
    for i, c in enumerate(curves):
        stack[i, : len(c)] = c
    q25, q50, q75 = np.nanpercentile(stack, [25, 50, 75], axis=0)
    return q50, q25, q75


def _auto_window(logs: Sequence[RunLog]) -> int:
    n = max(len(log.returns) for log in logs)
    return max(1, n // 50)


def make_figure(
    runs_dir: str | os.PathLike[str],
    *,
    task: str | None = None,
    smooth: int | None = None,
) -> Figure:
    """Build the figure of `plot_runs` and return it (for inspection or further edits).

    Args:
        runs_dir: a run layout ``<task>/<method>/seed<k>/progress.csv`` or one task of it.
        task: the task to plot; None plots every task found, one row of panels each.
        smooth: moving-average window [episodes]; None: 1/50 of the longest run.

    Returns:
        A figure with two axes per task, (reward, violation), in row order.
    """
    logs = find_runs(runs_dir)
    if task is not None:
        logs = [log for log in logs if log.task == task]
    if not logs:
        where = f" for task {task!r}" if task is not None else ""
        raise FileNotFoundError(f"runs_dir: no progress.csv found under {runs_dir}{where}")
    if smooth is not None and (int(smooth) != smooth or smooth < 1):
        raise ConfigError(f"smooth: expected an integer >= 1 or None, got {smooth!r}")
    tasks = sorted({log.task for log in logs})
    window = _auto_window(logs) if smooth is None else int(smooth)

    # A bare Figure on the Agg canvas: no pyplot, no global backend switch, no window.
    fig = Figure(figsize=(11, 3.6 * len(tasks)))
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(tasks), 2, squeeze=False)
    for row, t in enumerate(tasks):
        ax_r, ax_v = axes[row]
        task_logs = [log for log in logs if log.task == t]
        methods = sorted({log.method for log in task_logs}, key=_method_order)
        for method in methods:
            runs = sorted((log for log in task_logs if log.method == method), key=lambda x: x.seed)
            color = METHOD_COLORS.get(method)
            label = f"{METHOD_LABELS.get(method, method)} ({len(runs)} seeds)"
            rewards = [smooth_curve(r.returns, window) for r in runs]
            med, lo, hi = seed_quantiles(rewards)
            x = np.arange(1, len(med) + 1)
            (line,) = ax_r.plot(x, med, color=color, label=label, lw=1.2)
            ax_r.fill_between(x, lo, hi, color=line.get_color(), alpha=0.25, lw=0)
            viols = [
                np.maximum(smooth_curve(r.violation_sum, window), VIOLATION_FLOOR) for r in runs
            ]
            med, lo, hi = seed_quantiles(viols)
            ax_v.plot(x, med, color=line.get_color(), label=label, lw=1.2)
            ax_v.fill_between(x, lo, hi, color=line.get_color(), alpha=0.25, lw=0)
        ax_v.axhline(VIOLATION_FLOOR, color="tab:green", ls=":", lw=1.0, label="_floor")
        ax_v.set_yscale("log")
        ax_r.set_title(f"{t}: reward")
        ax_v.set_title(f"{t}: violated constraint (0 at {VIOLATION_FLOOR:g})")
        ax_r.set_ylabel(f"episode return (mean of {window})")
        ax_v.set_ylabel("violation per episode")
        for ax in (ax_r, ax_v):
            ax.set_xlabel("episode")
            ax.grid(True, alpha=0.3)
        ax_r.legend(loc="lower right", fontsize="small")
    fig.suptitle("median and 25-75 % across seeds")
    fig.tight_layout()
    return fig


def _method_order(method: str) -> tuple[int, str]:
    order = list(METHOD_COLORS)
    return (order.index(method) if method in order else len(order), method)


def plot_runs(
    runs_dir: str | os.PathLike[str],
    out_png: str | os.PathLike[str],
    *,
    task: str | None = None,
    smooth: int | None = None,
) -> Path:
    """Plot reward and violation learning curves of the runs under `runs_dir` to a PNG.

    Args:
        runs_dir: a run layout ``<task>/<method>/seed<k>/progress.csv`` or one task of it.
        out_png: output file (its directory is created).
        task: the task to plot; None plots every task found.
        smooth: moving-average window [episodes]; None: 1/50 of the longest run.

    Returns:
        The path written.
    """
    fig = make_figure(runs_dir, task=task, smooth=smooth)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    return out


__all__ = [
    "VIOLATION_FLOOR",
    "make_figure",
    "plot_runs",
    "seed_quantiles",
    "smooth_curve",
]
