"""Learning curves like Figs. 5 and 6 of the paper: reward and constraint violation.

For each task: a reward panel and a violation panel (log scale), one line per *setup*:
runs whose resolved configs (config.json, `adrctl.rl.runs.setup_of`) agree but for the
seed are pooled; two learning rates of one method are two lines, labelled by what differs.
A setup that holds the same seed twice is refused (`ConfigError` naming the folders). The
line is the median over seeds, and the 25-75 % band is drawn only with 2 seeds or more;
the legend says "n seeds", the title says what is drawn. Each seed's curve is first
smoothed with a trailing moving average of `smooth` episodes (the paper plots "the mean of
accumulated return in a certain number of episodes"). A log axis cannot show 0, so
violations below `VIOLATION_FLOOR` (exact zeros) are drawn at the floor, marked by a dotted
line: the paper's "0 violated constraint" line.

The reward axis is linear, or symlog (linear near 0, logarithmic beyond) when one setup's
curve would be flattened by another's: by default ("auto") when the ranges of the median
curves differ by more than `SYMLOG_RATIO`. Figures are drawn on the Agg canvas without
pyplot, with a constrained layout (no clipped titles), to PNG, PDF or SVG.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from adrctl.errors import ConfigError
from adrctl.rl.runs import RunLog, find_runs

VIOLATION_FLOOR = 1e-18
"""Violations below this (exact zeros included) are drawn at it on the log axis."""

METHOD_COLORS = {
    "ddpg": "tab:blue",
    "ddpg+adr": "tab:red",
    "ddpg+adr-onestep": "tab:orange",
    "ddpg+adr-inactor": "tab:gray",
    "ddpg+shaping": "tab:green",
    "sb3-td3": "tab:purple",
    "sb3-td3+adr": "tab:pink",
    "sb3-sac": "tab:brown",
    "sb3-sac+adr": "tab:olive",
}
METHOD_LABELS = {
    "ddpg": "DDPG",
    "ddpg+adr": "DDPG+ADR",
    "ddpg+adr-onestep": "DDPG+ADR one-step",
    "ddpg+adr-inactor": "DDPG+ADR in-actor",
    "ddpg+shaping": "DDPG+shaping",
    "sb3-td3": "TD3",
    "sb3-td3+adr": "TD3+ADR",
    "sb3-sac": "SAC",
    "sb3-sac+adr": "SAC+ADR",
}


def smooth_curve(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average; the first entries average what is there so far.

    A NaN or infinite entry makes the windows that contain it NaN (unknown), and only those:
    through the running sum it used to blank every later point of the curve.
    """
    v = np.asarray(values, dtype=np.float64)
    if window <= 1 or v.size == 0:
        return v.copy()
    bad = ~np.isfinite(v)
    c = np.cumsum(np.insert(np.where(bad, 0.0, v), 0, 0.0))
    n = np.arange(1, v.size + 1)
    lo = np.maximum(0, n - window)
    out = (c[n] - c[lo]) / (n - lo)
    if bad.any():
        hits = np.cumsum(np.insert(bad, 0, False))
        out[(hits[n] - hits[lo]) > 0] = np.nan
    return out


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


FORMATS: tuple[str, ...] = (".png", ".pdf", ".svg")
"""Output formats of `plot_runs`, by file suffix."""

SYMLOG_RATIO = 50.0
"""``reward_scale="auto"`` uses symlog when the largest range of a median reward curve
exceeds the smallest by this factor (the smaller curve would span < 2 % of the axis)."""

RewardScale = Literal["auto", "linear", "symlog"]


def _auto_window(logs: Sequence[RunLog]) -> int:
    n = max(len(log.returns) for log in logs)
    return max(1, n // 50)


@dataclass(frozen=True)
class SetupGroup:
    """Runs of one task whose setups agree but for the seed."""

    task: str
    method: str
    runs: tuple[RunLog, ...]
    label: str
    """Legend text: method, what sets this setup apart from others of the method, seeds."""


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = json.dumps(v, default=str)
    return out


def group_runs(logs: Sequence[RunLog]) -> list[SetupGroup]:
    """Group runs by (task, setup); label each; refuse a seed that appears twice in a group.

    Raises:
        ConfigError: two runs of one setup share a seed (the message names both folders).
    """
    by_key: dict[str, list[RunLog]] = {}
    for log in logs:
        by_key.setdefault(log.setup_key, []).append(log)
    groups: list[tuple[str, str, list[RunLog], dict[str, str]]] = []
    for runs in by_key.values():
        runs.sort(key=lambda r: r.seed)
        seen: dict[int, RunLog] = {}
        for r in runs:
            if r.seed in seen:
                raise ConfigError(
                    f"runs: seed {r.seed} appears twice in one setup of {r.task}/{r.method}: "
                    f"{seen[r.seed].directory} and {r.directory}; move one away or plot the "
                    "folders separately"
                )
            seen[r.seed] = r
        groups.append((runs[0].task, runs[0].method, runs, _flat(runs[0].setup)))
    out = []
    for task, method, runs, flat in groups:
        others = [g[3] for g in groups if g[0] == task and g[1] == method and g[3] is not flat]
        differ = sorted(
            k for k in set(flat).union(*others) if any(o.get(k) != flat.get(k) for o in others)
        )
        detail = ", ".join(f"{k.removeprefix('spec.')}={flat.get(k, '-')}" for k in differ)
        n = len(runs)
        name = METHOD_LABELS.get(method, method) + (f" [{detail}]" if detail else "")
        label = f"{name} ({n} seed{'s' if n != 1 else ''})"
        out.append(SetupGroup(task, method, tuple(runs), label))
    out.sort(key=lambda g: (g.task, _method_order(g.method), g.label))
    return out


def _use_symlog(curves: Sequence[np.ndarray]) -> bool:
    ranges = [float(np.nanmax(c) - np.nanmin(c)) for c in curves if c.size]
    ranges = [r for r in ranges if r > 0]
    return len(ranges) >= 2 and max(ranges) > SYMLOG_RATIO * min(ranges)


def _linthresh(curves: Sequence[np.ndarray]) -> float:
    typical = [float(np.nanmedian(np.abs(c))) for c in curves if c.size]
    smallest = min([t for t in typical if t > 0], default=1.0)
    return float(10.0 ** np.floor(np.log10(smallest)))


def make_figure(
    runs_dir: str | os.PathLike[str] | Sequence[RunLog],
    *,
    task: str | None = None,
    smooth: int | None = None,
    reward_scale: RewardScale = "auto",
) -> Figure:
    """Build the figure of `plot_runs` and return it (for inspection or further edits).

    Args:
        runs_dir: a run layout ``<task>/<method>/seed<k>/progress.csv`` (any depth) or one
            task of it; or the runs already read (`RunLog`s, e.g. `adrctl.rl.runs.read_run`).
        task: the task to plot; None plots every task found, one row of panels each.
        smooth: moving-average window [episodes]; None: 1/50 of the longest run.
        reward_scale: "linear", "symlog", or "auto" (symlog when one curve would hide
            another, see `SYMLOG_RATIO`).

    Returns:
        A figure with two axes per task, (reward, violation), in row order.
    """
    logs: list[RunLog] = (
        find_runs(runs_dir) if isinstance(runs_dir, (str, os.PathLike)) else list(runs_dir)
    )
    if task is not None:
        logs = [log for log in logs if log.task == task]
    empty = [log for log in logs if not len(log.episode)]
    if empty:  # killed before its first episode ended: nothing to draw, the others are drawn
        warnings.warn(
            "plot: no episode logged yet in "
            + ", ".join(_name(log) for log in empty)
            + "; left out",
            stacklevel=2,
        )
        logs = [log for log in logs if len(log.episode)]
    partial = [log for log in logs if log.incomplete]
    if partial:  # killed or still running: drawn as far as they go
        warnings.warn(
            "plot: incomplete runs (episodes logged of planned), drawn as far as they go: "
            + ", ".join(f"{_name(log)} ({len(log.episode)} of {log.planned})" for log in partial)
            + "; `adrctl train --resume` (or `reproduce --resume`) completes them",
            stacklevel=2,
        )
    if not logs:
        where = f" for task {task!r}" if task is not None else ""
        raise FileNotFoundError(f"runs_dir: no progress.csv found under {runs_dir}{where}")
    if smooth is not None and (int(smooth) != smooth or smooth < 1):
        raise ConfigError(f"smooth: expected an integer >= 1 or None, got {smooth!r}")
    if reward_scale not in ("auto", "linear", "symlog"):
        raise ConfigError(
            f"reward_scale: expected 'auto', 'linear' or 'symlog', got {reward_scale!r}"
        )
    groups = group_runs(logs)
    tasks = sorted({g.task for g in groups})
    window = _auto_window(logs) if smooth is None else int(smooth)

    # A bare Figure on the Agg canvas: no pyplot, no global backend switch, no window.
    fig = Figure(figsize=(11, 3.8 * len(tasks) + 0.4), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(tasks), 2, squeeze=False)
    counts = sorted({len(g.runs) for g in groups})
    for row, t in enumerate(tasks):
        ax_r, ax_v = axes[row]
        medians = []
        for g in (g for g in groups if g.task == t):
            color = METHOD_COLORS.get(g.method) if _one_per_method(groups, g) else None
            rewards = [smooth_curve(r.returns, window) for r in g.runs]
            med, lo, hi = seed_quantiles(rewards)
            medians.append(med)
            x = np.arange(1, len(med) + 1)
            (line,) = ax_r.plot(x, med, color=color, label=g.label, lw=1.2)
            viols = [
                np.maximum(smooth_curve(r.violation_sum, window), VIOLATION_FLOOR) for r in g.runs
            ]
            vmed, vlo, vhi = seed_quantiles(viols)
            ax_v.plot(x, vmed, color=line.get_color(), label=g.label, lw=1.2)
            if len(g.runs) >= 2:
                ax_r.fill_between(x, lo, hi, color=line.get_color(), alpha=0.25, lw=0)
                ax_v.fill_between(x, vlo, vhi, color=line.get_color(), alpha=0.25, lw=0)
        symlog = reward_scale == "symlog" or (reward_scale == "auto" and _use_symlog(medians))
        if symlog:
            ax_r.set_yscale("symlog", linthresh=_linthresh(medians))
        ax_v.axhline(VIOLATION_FLOOR, color="tab:green", ls=":", lw=1.0, label="_floor")
        ax_v.set_yscale("log")
        ax_r.set_title(f"{t}: reward" + (" (symlog axis)" if symlog else ""))
        ax_v.set_title(f"{t}: violated constraint (0 at {VIOLATION_FLOOR:g})")
        ax_r.set_ylabel(f"episode return (mean of {window})")
        ax_v.set_ylabel("violation per episode")
        for ax in (ax_r, ax_v):
            ax.set_xlabel("episode")
            ax.grid(True, alpha=0.3)
        ax_r.legend(loc="best", fontsize="small")
    fig.suptitle(_title(counts))
    return fig


def _name(log: RunLog) -> str:
    """The run's folder, or task/method/seed."""
    return str(log.directory or f"{log.task}/{log.method}/seed{log.seed}")


def _one_per_method(groups: Sequence[SetupGroup], g: SetupGroup) -> bool:
    return sum(1 for o in groups if o.task == g.task and o.method == g.method) == 1


def _title(counts: Sequence[int]) -> str:
    if max(counts) == 1:
        return "one seed per line: the curve of that seed (no band)"
    if min(counts) >= 2:
        return "median across seeds, band 25-75 %"
    return "median across seeds; band 25-75 % for lines of 2 seeds or more"


def _method_order(method: str) -> tuple[int, str]:
    order = list(METHOD_COLORS)
    return (order.index(method) if method in order else len(order), method)


def plot_runs(
    runs_dir: str | os.PathLike[str] | Sequence[RunLog],
    out: str | os.PathLike[str],
    *,
    task: str | None = None,
    smooth: int | None = None,
    reward_scale: RewardScale = "auto",
) -> Path:
    """Plot reward and violation learning curves of the runs under `runs_dir` to a file.

    Args:
        runs_dir: a run layout ``<task>/<method>/seed<k>/progress.csv`` or one task of it,
            or the runs already read (as `make_figure`).
        out: output file, .png, .pdf or .svg (its directory is created; written through a
            temporary file beside it, so a failed write leaves an earlier figure whole).
        task: the task to plot; None plots every task found.
        smooth: moving-average window [episodes]; None: 1/50 of the longest run.
        reward_scale: "auto", "linear" or "symlog" (see `make_figure`).

    Returns:
        The path written.
    """
    path = Path(out)
    if path.suffix.lower() not in FORMATS:
        raise ConfigError(f"out: expected a file ending in {', '.join(FORMATS)}, got {path.name!r}")
    if path.is_dir():
        raise ConfigError(f"out: expected a file to write, got the folder {str(path)!r}")
    blocking = next((p for p in (path.parent, *path.parent.parents) if p.is_file()), None)
    if blocking is not None:
        raise ConfigError(f"out: cannot make the folder {path.parent}: {blocking} is a file")
    fig = make_figure(runs_dir, task=task, smooth=smooth, reward_scale=reward_scale)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Through a temporary file: a failed write (a full disk) keeps an earlier figure whole
    # (beside a symlink's target, which is written, the link kept).
    real = Path(os.path.realpath(path))
    tmp = real.with_name(f".{real.stem}.tmp{real.suffix}")
    try:
        fig.savefig(tmp, dpi=120)
        os.replace(tmp, real)
    finally:
        tmp.unlink(missing_ok=True)
    return path


__all__ = [
    "FORMATS",
    "SYMLOG_RATIO",
    "VIOLATION_FLOOR",
    "SetupGroup",
    "group_runs",
    "make_figure",
    "plot_runs",
    "seed_quantiles",
    "smooth_curve",
]
