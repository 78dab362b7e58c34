"""The on-disk run layout: where a run lives, its per-episode log, and summaries of it.

A run is one (task, method, seed). It lives in ``out_dir/<task>/<method>/seed<k>/``:

- ``config.json``: task, environment id, method, seed, variant and the `DDPGConfig`;
- ``progress.csv``: one row per episode, written and flushed as the episode ends, with
  columns ``episode, return, violation_sum, max_violation, wall_time, train_return``;
- ``checkpoint.pt``: agent (networks, targets, optimisers, buffer, counters, RNGs), the
  environment's RNG, the number of finished episodes and the text of their CSV rows,
  written every ``checkpoint_every`` episodes, at the end and when a run is stopped by a
  signal, atomically and with a SHA-256 checksum (`adrctl.rl.checkpoint`);
- ``run.lock``: locked (``fcntl.flock``) by the process writing the run, holding its PID.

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
import io
import json
import os
import stat
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from adrctl.errors import CheckpointError, ConfigError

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


class ProgressRepairedWarning(UserWarning):
    """On resume, progress.csv differed from the checkpoint's record and was rewritten from it."""


def progress_line(values: Sequence[object]) -> str:
    """One progress.csv line (header or row) as written, line terminator included."""
    buffer = io.StringIO()
    csv.writer(buffer).writerow(values)
    return buffer.getvalue()


PROGRESS_HEADER = progress_line(CSV_COLUMNS)
"""The header line of progress.csv, as written."""


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def restore_progress(path: str | os.PathLike[str], record: str) -> str | None:
    """Make progress.csv hold exactly the header and the checkpoint's `record` of rows.

    Rows after the record (episodes after the checkpoint, to be redone) are dropped. If
    the file's first rows differ from the record (a torn, glued, garbage or missing row),
    the file is rewritten from the record, never glued.

    Returns:
        None when the file agreed with the record, else a one-line account of the repair.
    """
    path = Path(path)
    expected = (PROGRESS_HEADER + record).encode()
    try:
        found: bytes | None = path.read_bytes()
    except FileNotFoundError:
        found = None
    if found is not None and found.startswith(expected):
        if len(found) > len(expected):
            _write_atomic(path, expected)
        return None
    _write_atomic(path, expected)
    rows = record.count("\n")
    if found is None:
        return f"{path}: missing; rewrote the {rows} checkpointed rows from the checkpoint"
    want, got = expected.splitlines(keepends=True), found.splitlines(keepends=True)
    line = next((i for i, (a, b) in enumerate(zip(want, got, strict=False)) if a != b), len(got))
    what = "the header" if line == 0 else f"the row of episode {line - 1} (line {line + 1})"
    return (
        f"{path}: {what} differed from the checkpoint's record (torn, malformed or missing "
        f"rows); rewrote the {rows} checkpointed rows from the checkpoint"
    )


VOLATILE_FIELDS: tuple[str, ...] = ("seeds", "episodes", "checkpoint_every")
"""Spec fields that do not make a different setup (a run may be resumed to more episodes)."""


def setup_of(config: dict[str, Any]) -> dict[str, Any]:
    """The setup a run config.json records, without its seed and the `VOLATILE_FIELDS`.

    Runs with the same setup differ only by seed: plots and summaries pool them. A
    config.json written before specs existed (no "spec") gives its keys but "seed".
    """
    if "spec" in config:
        if not isinstance(config["spec"], dict):  # damaged: a setup of its own, never another's
            return {"env_id": config.get("env_id"), "spec": config["spec"]}
        spec = {k: v for k, v in config["spec"].items() if k not in VOLATILE_FIELDS}
        return {"env_id": config.get("env_id"), **spec}
    return {k: v for k, v in config.items() if k != "seed"}


@dataclass(frozen=True)
class RunLog:
    """The per-episode columns of one run's progress.csv, and its setup."""

    task: str
    method: str
    seed: int
    episode: np.ndarray
    returns: np.ndarray
    violation_sum: np.ndarray
    max_violation: np.ndarray
    wall_time: np.ndarray
    setup: dict[str, Any] = field(default_factory=dict)
    """`setup_of` the run's config.json (empty without one)."""
    directory: Path | None = None
    """The run directory."""
    planned: int | None = None
    """The episodes its config.json asks for (None: not recorded)."""

    @property
    def incomplete(self) -> bool:
        """Whether fewer episodes are logged than its config.json asks for (killed, resumable)."""
        return self.planned is not None and len(self.episode) < self.planned

    @property
    def setup_key(self) -> str:
        """A text that is equal for runs of the same setup (task and method included)."""
        return json.dumps(
            {"task": self.task, "method": self.method, **self.setup}, sort_keys=True, default=str
        )


def check_regular_file(path: Path, error: type[Exception], what: str) -> None:
    """Refuse a `path` that exists but is no regular file (a device, FIFO or folder).

    Reading one would never end (/dev/zero: memory filled), block (a FIFO) or fail without
    a name. A symlink to a regular file is followed.

    Raises:
        error: naming `path`, what was expected and what was found.
    """
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        return
    if not stat.S_ISREG(mode):
        kind = "folder" if stat.S_ISDIR(mode) else "device, FIFO or socket"
        raise error(f"{path}: expected {what} (a regular file), found a {kind}")


def read_progress(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """The columns of a progress.csv as float arrays (header names as keys).

    A last line without its line end (a row being written) is left out; any other row
    that is not one number per column is refused. An empty file, or one whose header is
    still being written, has no rows (a run killed before its first episode).

    Raises:
        CheckpointError: the file is not a progress log (binary, no header, malformed rows).
    """
    path = Path(path)
    check_regular_file(path, CheckpointError, "a progress log")
    try:
        text = path.read_text()
    except UnicodeDecodeError as exc:
        raise CheckpointError(f"{path}: not a progress log (binary content)") from exc
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith(("\n", "\r")):
        lines = lines[:-1]  # torn last row: still being written, or the writer died
    rows = list(csv.reader(lines))
    if not rows:
        if PROGRESS_HEADER.startswith(text):  # empty, or the header being written
            return {name: np.empty(0) for name in CSV_COLUMNS}  # no episode logged yet
        raise CheckpointError(f"{path}: expected a CSV header, found no complete line")
    header, body = rows[0], rows[1:]
    missing = [c for c in CSV_COLUMNS if c not in header]
    if missing:
        raise CheckpointError(
            f"{path}: not a progress log; header {header[:8]!r} lacks {', '.join(missing)}"
        )
    data = np.empty((len(body), len(header)))
    for i, row in enumerate(body):
        try:
            if len(row) != len(header):
                raise ValueError(f"{len(row)} fields")
            data[i] = [float(v) for v in row]
        except ValueError as exc:
            raise CheckpointError(
                f"{path}, line {i + 2}: malformed row {','.join(row)[:60]!r}; expected "
                f"{len(header)} numbers ({exc})"
            ) from exc
    return {name: data[:, j] for j, name in enumerate(header)}


def read_json_object(path: Path, what: str = "the run's config") -> dict[str, Any]:
    """A JSON file holding one object (a run's config.json, ...), or a `ConfigError` naming it."""
    check_regular_file(path, ConfigError, what)
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:  # unreadable, not UTF-8, not JSON
        raise ConfigError(f"{path}: cannot read {what}: {exc}") from exc
    if not isinstance(meta, dict):
        raise ConfigError(f"{path}: expected a JSON object ({what}), got {type(meta).__name__}")
    return meta


def logged_rows(progress: Path) -> int:
    """Complete rows after the header of a progress.csv (0 when it is missing).

    A path that is not a regular file (a device such as /dev/full or /dev/zero would never
    end) counts 0 rows and is not read.
    """
    try:
        if not stat.S_ISREG(progress.stat().st_mode):
            return 0
        with open(progress, "rb") as f:
            return max(0, f.read().count(b"\n") - 1)
    except FileNotFoundError:
        return 0


def _planned(meta: dict[str, Any]) -> int | None:
    """The episode count a run's config.json records (None: none, or not an integer)."""
    spec = meta.get("spec")
    episodes = spec.get("episodes") if isinstance(spec, dict) else meta.get("episodes")
    return episodes if type(episodes) is int and episodes >= 0 else None


def find_runs(runs_dir: str | os.PathLike[str]) -> list[RunLog]:
    """Every run under `runs_dir` (layout ``<task>/<method>/seed<k>/progress.csv``).

    `runs_dir` may also be one task's directory. Task and method come from config.json
    when present, else from the directory names.
    """
    root = Path(runs_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"runs_dir: expected a directory of runs, got {root}")
    logs = [read_run(csv_path.parent) for csv_path in sorted(root.glob("**/seed*/progress.csv"))]
    return [log for log in logs if log is not None]


def read_run(directory: str | os.PathLike[str]) -> RunLog | None:
    """The run in one run folder (its progress.csv and config.json).

    None if the folder's name gives no seed and its config.json none either.

    Raises:
        CheckpointError: a damaged progress.csv.
        ConfigError: a damaged config.json.
    """
    d = Path(directory)
    meta: dict[str, Any] = {}
    if (d / "config.json").exists():
        meta = read_json_object(d / "config.json")
    cols = read_progress(d / "progress.csv")
    if "seed" in meta:
        seed = meta["seed"]
        if type(seed) is not int or seed < 0:
            raise ConfigError(f"{d / 'config.json'}: seed: expected an integer >= 0, got {seed!r}")
    else:
        try:
            seed = int(d.name.removeprefix("seed"))
        except ValueError:
            return None
    return RunLog(
        task=str(meta.get("task", d.parent.parent.name)),
        method=str(meta.get("method", d.parent.name)),
        seed=seed,
        episode=cols["episode"].astype(int),
        returns=cols["return"],
        violation_sum=cols["violation_sum"],
        max_violation=cols["max_violation"],
        wall_time=cols["wall_time"],
        setup=setup_of(meta) if meta else {},
        directory=d,
        planned=_planned(meta),
    )


@dataclass(frozen=True)
class RunSummary:
    """Summary numbers of one run ("last 10 %": its last `n // 10` episodes, at least one).

    `max_violation` here is the largest per-episode violation *sum*; the CSV column of the
    same name is the largest single step of one episode. A NaN in the log stays NaN here.
    """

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
    "PROGRESS_HEADER",
    "VOLATILE_FIELDS",
    "ProgressRepairedWarning",
    "RunLog",
    "RunSummary",
    "find_runs",
    "logged_rows",
    "progress_line",
    "read_json_object",
    "read_progress",
    "read_run",
    "restore_progress",
    "run_dir",
    "setup_of",
    "summarize",
    "summary_table",
]
