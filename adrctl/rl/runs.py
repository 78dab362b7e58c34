"""The on-disk run layout: where a run lives, its per-episode log, and summaries of it.

A run is one (task, method, seed). It lives in ``out_dir/<task>/<method>/seed<k>/``:

- ``config.json``: task, environment id, method, seed, variant and the `DDPGConfig`;
- ``progress.csv``: one row per episode, written and flushed as the episode ends, with
  columns ``episode, return, violation_sum, max_violation, wall_time, train_return``;
- ``checkpoint.pt``: agent (networks, targets, optimisers, buffer, counters, RNGs), the
  environment's RNG and the number of finished episodes, written every
  ``checkpoint_every`` episodes and at the end, atomically (temporary file, `os.replace`).

``return`` is the sum of the environment's *original* reward: ``info["original_reward"]``
when the environment reports it (the shaping wrapper does), else the step reward. So
the methods are compared on the same reward; ``train_return`` is the sum of the
rewards the agent learned from (the shaped one under "ddpg+shaping"). ``violation_sum``
and ``max_violation`` are the sum and the maximum over the episode of
``info["constraint_violation"]`` (0 when missing); ``wall_time`` [s] counts from the start
of the run, over all resumed segments.

This module reads and writes that layout; `adrctl.rl.experiment` produces the runs.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from adrctl.errors import ConfigError

CSV_COLUMNS: tuple[str, ...] = (
    "episode",
    "return",
    "violation_sum",
    "max_violation",
    "wall_time",
    "train_return",
)
"""Columns of progress.csv, in order."""


def run_dir(out_dir: str | os.PathLike[str], task: str, method: str, seed: int) -> Path:
    """Directory of one run: ``out_dir/<task>/<method>/seed<seed>`` ('/', ':' become '_')."""
    return Path(out_dir) / task.replace("/", "_").replace(":", "_") / method / f"seed{int(seed)}"


def truncate_progress(path: Path, rows: int) -> None:
    """Keep the header and the first `rows` data rows of a progress CSV (atomically)."""
    with open(path, newline="") as f:
        lines = f.readlines()
    keep = lines[: 1 + rows]
    if len(keep) < 1 + rows:
        raise ConfigError(
            f"{path}: expected at least {rows} episode rows to resume from, found {len(keep) - 1}"
        )
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        f.writelines(keep)
    os.replace(tmp, path)


@dataclass(frozen=True)
class RunLog:
    """The per-episode columns of one run's progress.csv."""

    task: str
    method: str
    seed: int
    episode: np.ndarray
    returns: np.ndarray
    violation_sum: np.ndarray
    max_violation: np.ndarray
    wall_time: np.ndarray


def read_progress(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """The columns of a progress.csv as float arrays (header names as keys)."""
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            raise ConfigError(f"{path}: expected a CSV header, found an empty file")
        rows = [r for r in reader if len(r) == len(header)]
    data = np.array(rows, dtype=np.float64).reshape(len(rows), len(header))
    return {name: data[:, j] for j, name in enumerate(header)}


def find_runs(runs_dir: str | os.PathLike[str]) -> list[RunLog]:
    """Every run under `runs_dir` (layout ``<task>/<method>/seed<k>/progress.csv``).

    `runs_dir` may also be one task's directory. Task and method come from config.json
    when present, else from the directory names.
    """
    root = Path(runs_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"runs_dir: expected a directory of runs, got {root}")
    logs = []
    for csv_path in sorted(root.glob("**/seed*/progress.csv")):
        d = csv_path.parent
        meta: dict[str, Any] = {}
        if (d / "config.json").exists():
            with open(d / "config.json") as f:
                meta = json.load(f)
        cols = read_progress(csv_path)
        try:
            seed = int(meta.get("seed", d.name.removeprefix("seed")))
        except ValueError:
            continue
        logs.append(
            RunLog(
                task=str(meta.get("task", d.parent.parent.name)),
                method=str(meta.get("method", d.parent.name)),
                seed=seed,
                episode=cols["episode"].astype(int),
                returns=cols["return"],
                violation_sum=cols["violation_sum"],
                max_violation=cols["max_violation"],
                wall_time=cols["wall_time"],
            )
        )
    return logs


@dataclass(frozen=True)
class RunSummary:
    """Summary numbers of one run ("last 10 %": the last tenth of its episodes, at least one)."""

    task: str
    method: str
    seed: int
    episodes: int
    mean_return: float
    """Mean episode return over all of training."""
    final_return: float
    """Mean episode return over the last 10 %."""
    mean_violation: float
    """Mean per-episode violation sum over all of training."""
    final_violation: float
    """Mean per-episode violation sum over the last 10 %."""
    min_violation: float
    """Smallest per-episode violation sum."""
    max_violation: float
    """Largest per-episode violation sum."""
    exact_episodes: int
    """Episodes whose violation sum is at round-off level (<= `ADR_TOLERANCE`)."""
    wall_time: float
    """Run time [s]."""


ADR_TOLERANCE = 1e-12
"""Largest per-episode violation sum counted as round-off level ("exact")."""


def summarize(log: RunLog) -> RunSummary:
    """Summary numbers of one run."""
    n = len(log.returns)
    if n == 0:
        raise ConfigError(f"{log.task}/{log.method}/seed{log.seed}: no episodes logged")
    tail = max(1, n // 10)
    return RunSummary(
        task=log.task,
        method=log.method,
        seed=log.seed,
        episodes=n,
        mean_return=float(np.mean(log.returns)),
        final_return=float(np.mean(log.returns[-tail:])),
        mean_violation=float(np.mean(log.violation_sum)),
        final_violation=float(np.mean(log.violation_sum[-tail:])),
        min_violation=float(np.min(log.violation_sum)),
        max_violation=float(np.max(log.violation_sum)),
        exact_episodes=int(np.sum(log.violation_sum <= ADR_TOLERANCE)),
        wall_time=float(log.wall_time[-1]),
    )


def summary_table(summaries: Sequence[RunSummary]) -> str:
    """One markdown row per run: returns, violations and time."""
    lines = [
        "| task | method | seed | episodes | return (all) | return (last 10 %) | "
        "violation (all) | violation (last 10 %) | min violation | max violation | time [s] |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for s in summaries:
        lines.append(
            f"| {s.task} | {s.method} | {s.seed} | {s.episodes} | {s.mean_return:.4g} | "
            f"{s.final_return:.4g} | {s.mean_violation:.3g} | {s.final_violation:.3g} | "
            f"{s.min_violation:.3g} | {s.max_violation:.3g} | {s.wall_time:.1f} |"
        )
    return "\n".join(lines)


__all__ = [
    "ADR_TOLERANCE",
    "CSV_COLUMNS",
    "RunLog",
    "RunSummary",
    "find_runs",
    "read_progress",
    "run_dir",
    "summarize",
    "summary_table",
    "truncate_progress",
]
