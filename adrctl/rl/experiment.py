"""The paper's RL experiments: seeded runs, per-episode logs, checkpoints, resume, CLI.

A run is one (task, method, seed). It lives in ``out_dir/<task>/<method>/seed<k>/``:

- ``config.json``: task, environment id, method, seed, variant and the `DDPGConfig`;
- ``progress.csv``: one row per episode, written and flushed as the episode ends, with
  columns ``episode, return, violation_sum, max_violation, wall_time, train_return``;
- ``checkpoint.pt``: agent (networks, targets, optimisers, buffer, counters, RNGs), the
  environment's RNG and the number of finished episodes, written every
  ``checkpoint_every`` episodes and at the end, atomically (temporary file, `os.replace`).

``return`` is the sum of the environment's *original* reward: ``info["original_reward"]``
when the environment reports it (the shaping wrapper does), else the step reward. So
the three methods are compared on the same reward; ``train_return`` is the sum of the
rewards DDPG learned from (the shaped one under "ddpg+shaping"; the paper's potential-based
shaping only moves the station penalty in time, so the two sums agree up to round-off while
the discounted signal DDPG sees differs). ``violation_sum`` and
``max_violation`` are the sum and the maximum over the episode of
``info["constraint_violation"]`` (0 when missing); ``wall_time`` [s] counts from the start
of the run, over all resumed segments.

Seeding: the agent gets ``seed`` (`DDPG` derives its torch and numpy generators from it),
the environment is reset with ``seed`` once, at the first episode, and without a seed
after that. A resumed run restores the agent and the environment's ``np_random`` state
from the checkpoint, drops the CSV rows written after it, and continues to exactly the
rows and parameters an uninterrupted run gives (for the same torch thread count: runs
use one thread each). A directory that already holds a run is only continued with
``resume``; otherwise `run_experiment` raises `FileExistsError`.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import csv
import json
import multiprocessing as mp
import os
import statistics
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from adrctl.errors import ConfigError
from adrctl.rl.ddpg import DDPG, DDPGConfig, EpisodeStats, run_episode

TASKS: dict[str, str] = {
    "keep-straight": "adrctl/KeepStraight-v0",
    "intermediate-station": "adrctl/IntermediateStation-v0",
}
"""Task names of the paper and their gymnasium ids."""

METHODS: tuple[str, ...] = ("ddpg", "ddpg+adr", "ddpg+shaping")
"""DDPG on the plain env, inside `ADRSafetyWrapper`, inside `RewardShapingWrapper`."""

VARIANTS: tuple[str, ...] = ("openai", "mpe2")
"""Particle physics variants of `adrctl.models.particle`."""

CSV_COLUMNS: tuple[str, ...] = (
    "episode",
    "return",
    "violation_sum",
    "max_violation",
    "wall_time",
    "train_return",
)

DEFAULT_CHECKPOINT_EVERY = 1000
_CHECKPOINT_FORMAT = 1


# ------------------------------------------------------------------------------ runs


def _check_choice(name: str, value: str, choices: Iterable[str]) -> None:
    choices = tuple(choices)
    if value not in choices:
        raise ConfigError(f"{name}: expected one of {', '.join(choices)}, got {value!r}")


def _env_id(task: str) -> str:
    """Gymnasium id of a task name; any registered gymnasium id is accepted as well."""
    if task in TASKS:
        return TASKS[task]
    if task in gym.registry:
        return task
    raise ConfigError(
        f"task: expected one of {', '.join(TASKS)} or a registered gymnasium id, got {task!r}"
    )


def run_dir(out_dir: str | os.PathLike[str], task: str, method: str, seed: int) -> Path:
    """Directory of one run: ``out_dir/<task>/<method>/seed<seed>`` ('/' in ids becomes '_')."""
    return Path(out_dir) / task.replace("/", "_") / method / f"seed{int(seed)}"


def make_env(task: str, method: str, *, variant: str = "openai") -> gym.Env[Any, Any]:
    """The environment of a task, wrapped for the method.

    Args:
        task: "keep-straight", "intermediate-station", or any registered gymnasium id
            (then `variant` is not passed).
        method: "ddpg" (plain), "ddpg+adr" (`ADRSafetyWrapper`) or "ddpg+shaping"
            (`RewardShapingWrapper`).
        variant: particle physics variant, "openai" or "mpe2".
    """
    _check_choice("method", method, METHODS)
    _check_choice("variant", variant, VARIANTS)
    env_id = _env_id(task)
    env = gym.make(env_id, variant=variant) if task in TASKS else gym.make(env_id)
    if method == "ddpg+adr":
        from adrctl.rl.wrappers import ADRSafetyWrapper

        env = ADRSafetyWrapper(env)
    elif method == "ddpg+shaping":
        from adrctl.rl.shaping import RewardShapingWrapper

        env = RewardShapingWrapper(env)
    return env


def _get_env_rng_state(env: gym.Env[Any, Any]) -> dict[str, Any]:
    return dict(env.unwrapped.np_random.bit_generator.state)


def _set_env_rng_state(env: gym.Env[Any, Any], state: dict[str, Any]) -> None:
    bit_generator = getattr(np.random, str(state["bit_generator"]))()
    bit_generator.state = state
    env.unwrapped.np_random = np.random.Generator(bit_generator)


def _save_atomic(obj: dict[str, Any], path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _truncate_csv(path: Path, rows: int) -> None:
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


def _meta(task: str, method: str, seed: int, variant: str, config: DDPGConfig) -> dict[str, Any]:
    return {
        "task": task,
        "env_id": _env_id(task),
        "method": method,
        "seed": int(seed),
        "variant": variant,
        "ddpg": config.to_dict(),
    }


def run_experiment(
    task: str,
    method: str,
    seed: int,
    episodes: int,
    out_dir: str | os.PathLike[str],
    *,
    resume: bool = False,
    checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY,
    variant: str = "openai",
    progress: bool = True,
    config: DDPGConfig | None = None,
    torch_threads: int | None = 1,
    fsync: bool = False,
    on_episode: Callable[[int, EpisodeStats], None] | None = None,
) -> Path:
    """Train DDPG for `episodes` episodes on one task and method, logging every episode.

    Args:
        task: "keep-straight", "intermediate-station" or a registered gymnasium id.
        method: "ddpg", "ddpg+adr" or "ddpg+shaping".
        seed: seeds the agent and the environment's first reset.
        episodes: total number of episodes of the run (a resumed run continues up to it).
        out_dir: root of the run layout (see the module docstring).
        resume: continue from ``checkpoint.pt`` when there is one; without a checkpoint
            the run starts over. Without `resume`, an existing run directory is an error.
        checkpoint_every: episodes between checkpoints (one is also written at the end).
        variant: particle physics variant, "openai" or "mpe2".
        progress: show a tqdm progress bar.
        config: DDPG hyperparameters; default `DDPGConfig()` (the paper's).
        torch_threads: torch threads during the run (restored after); None leaves them.
        fsync: also `os.fsync` the CSV after every episode (survives an OS crash).
        on_episode: called with (episode index, stats) after each episode is logged.

    Returns:
        The run directory.
    """
    _check_choice("method", method, METHODS)
    _check_choice("variant", variant, VARIANTS)
    if isinstance(episodes, bool) or int(episodes) != episodes or episodes < 1:
        raise ConfigError(f"episodes: expected an integer >= 1, got {episodes!r}")
    if int(checkpoint_every) != checkpoint_every or checkpoint_every < 1:
        raise ConfigError(f"checkpoint_every: expected an integer >= 1, got {checkpoint_every!r}")
    episodes, checkpoint_every, seed = int(episodes), int(checkpoint_every), int(seed)
    config = DDPGConfig() if config is None else config
    meta = _meta(task, method, seed, variant, config)
    directory = run_dir(out_dir, task, method, seed)
    csv_path = directory / "progress.csv"
    ckpt_path = directory / "checkpoint.pt"
    if not resume and (csv_path.exists() or ckpt_path.exists()):
        raise FileExistsError(
            f"{directory} already holds a run; pass resume=True (--resume) to continue it "
            "or choose another out_dir"
        )

    old_threads = torch.get_num_threads()
    if torch_threads is not None:
        torch.set_num_threads(int(torch_threads))
    env = make_env(task, method, variant=variant)
    try:
        agent = DDPG(env.observation_space, env.action_space, config, seed=seed)
        done, wall_before = 0, 0.0
        if resume and ckpt_path.exists():
            ckpt = torch.load(ckpt_path, weights_only=True)
            if ckpt["meta"] != meta:
                raise ConfigError(
                    f"{ckpt_path}: the checkpoint was written by another setup; "
                    f"expected {meta}, found {ckpt['meta']}"
                )
            agent.load_state_dict(ckpt["agent"])
            _set_env_rng_state(env, ckpt["env_rng"])
            done, wall_before = int(ckpt["episodes"]), float(ckpt["wall_time"])
            _truncate_csv(csv_path, done)
        else:
            directory.mkdir(parents=True, exist_ok=True)
            with open(directory / "config.json", "w") as f:
                json.dump(meta, f, indent=2)
                f.write("\n")
            with open(csv_path, "w", newline="") as f:
                csv.writer(f).writerow(CSV_COLUMNS)
        if done >= episodes:
            return directory

        started = time.perf_counter()
        bar = tqdm(
            total=episodes,
            initial=done,
            desc=f"{task}/{method}/seed{seed}",
            unit="ep",
            disable=not progress,
            dynamic_ncols=True,
        )
        with bar, open(csv_path, "a", newline="") as f:
            writer = csv.writer(f)
            for episode in range(done, episodes):
                stats = run_episode(env, agent, seed=seed if episode == 0 else None)
                wall = wall_before + time.perf_counter() - started
                writer.writerow(
                    [
                        episode,
                        repr(stats.episode_return),
                        repr(stats.violation_sum),
                        repr(stats.max_violation),
                        f"{wall:.3f}",
                        repr(stats.train_return),
                    ]
                )
                f.flush()
                if fsync:
                    os.fsync(f.fileno())
                finished = episode + 1
                if finished % checkpoint_every == 0 or finished == episodes:
                    _save_atomic(
                        {
                            "format": _CHECKPOINT_FORMAT,
                            "meta": meta,
                            "episodes": finished,
                            "wall_time": wall,
                            "agent": agent.state_dict(),
                            "env_rng": _get_env_rng_state(env),
                        },
                        ckpt_path,
                    )
                bar.update(1)
                bar.set_postfix(
                    ret=f"{stats.episode_return:.3g}", viol=f"{stats.violation_sum:.2g}"
                )
                if on_episode is not None:
                    on_episode(episode, stats)
    finally:
        env.close()
        torch.set_num_threads(old_threads)
    return directory


# ------------------------------------------------------------------- parallel runs

_PROGRESS_QUEUE: Any = None


def _init_worker(queue: Any) -> None:
    global _PROGRESS_QUEUE
    _PROGRESS_QUEUE = queue
    torch.set_num_threads(1)


def _report_episode(episode: int, stats: EpisodeStats) -> None:
    if _PROGRESS_QUEUE is not None:
        _PROGRESS_QUEUE.put(1)


def _worker(job: dict[str, Any]) -> str:
    return str(run_experiment(**job, progress=False, on_episode=_report_episode))


def run_many(
    task: str | Sequence[str],
    methods: str | Sequence[str],
    seeds: Iterable[int],
    episodes: int,
    out_dir: str | os.PathLike[str],
    *,
    workers: int = 2,
    resume: bool = False,
    checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY,
    variant: str = "openai",
    progress: bool = True,
    config: DDPGConfig | None = None,
) -> list[Path]:
    """Run every (task, method, seed) with `run_experiment`, `workers` at a time.

    Runs go to local processes ("spawn" context, one torch thread each) with one
    aggregate progress bar; ``workers=1`` runs them one after the other in this process.
    Results do not depend on `workers`.

    Args:
        task: a task name or several (see `run_experiment`).
        methods: a method name or several.
        seeds: the seeds.
        episodes: episodes per run.
        out_dir: root of the run layout.
        workers: parallel processes.
        resume: continue existing runs from their checkpoints.
        checkpoint_every: episodes between checkpoints.
        variant: particle physics variant.
        progress: show progress.
        config: DDPG hyperparameters of every run.

    Returns:
        The run directories, in (task, method, seed) order.

    Raises:
        RuntimeError: when a run failed (after the others finished), from its error.
    """
    tasks = [task] if isinstance(task, str) else list(task)
    method_list = [methods] if isinstance(methods, str) else list(methods)
    seed_list = [int(s) for s in seeds]
    if not tasks or not method_list or not seed_list:
        raise ConfigError("run_many: expected at least one task, one method and one seed")
    jobs = [
        {
            "task": t,
            "method": m,
            "seed": s,
            "episodes": episodes,
            "out_dir": str(out_dir),
            "resume": resume,
            "checkpoint_every": checkpoint_every,
            "variant": variant,
            "config": config,
        }
        for t in tasks
        for m in method_list
        for s in seed_list
    ]
    return _run_jobs(jobs, workers=workers, progress=progress)


def _run_jobs(jobs: list[dict[str, Any]], *, workers: int, progress: bool) -> list[Path]:
    """Run `run_experiment(**job)` for every job, `workers` processes at a time."""
    if isinstance(workers, bool) or int(workers) != workers or workers < 1:
        raise ConfigError(f"workers: expected an integer >= 1, got {workers!r}")
    built: set[tuple[str, str, str]] = set()
    for job in jobs:  # fail here, before any process starts
        key = (job["task"], job["method"], job["variant"])
        if key not in built:  # names, and wrappers that refuse the task (shaping needs a station)
            make_env(*key[:2], variant=key[2]).close()
            built.add(key)
        d = run_dir(job["out_dir"], job["task"], job["method"], job["seed"])
        if not job["resume"] and ((d / "progress.csv").exists() or (d / "checkpoint.pt").exists()):
            raise FileExistsError(
                f"{d} already holds a run; pass resume=True (--resume) to continue it "
                "or choose another out_dir"
            )

    if workers == 1 or len(jobs) == 1:
        return [run_experiment(**job, progress=progress) for job in jobs]

    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    total = sum(int(job["episodes"]) for job in jobs)
    initial = 0
    for job in jobs:  # episodes already logged (rows past the last checkpoint are redone)
        csv_path = run_dir(job["out_dir"], job["task"], job["method"], job["seed"])
        csv_path = csv_path / "progress.csv"
        if job["resume"] and csv_path.exists():
            with open(csv_path, "rb") as f:
                initial += min(int(job["episodes"]), max(0, f.read().count(b"\n") - 1))
    errors: list[tuple[str, BaseException]] = []
    results: dict[int, Path] = {}
    bar = tqdm(
        total=total, initial=initial, desc=f"{len(jobs)} runs", unit="ep", disable=not progress
    )
    with (
        bar,
        cf.ProcessPoolExecutor(
            max_workers=min(int(workers), len(jobs)),
            mp_context=ctx,
            initializer=_init_worker,
            initargs=(queue,),
        ) as pool,
    ):
        futures = {pool.submit(_worker, job): i for i, job in enumerate(jobs)}
        pending: set[cf.Future[str]] = set(futures)
        while pending:
            finished, pending = cf.wait(pending, timeout=0.5, return_when=cf.FIRST_COMPLETED)
            n = _drain(queue)
            if n:
                bar.update(min(n, total - bar.n))
            for fut in finished:
                i = futures[fut]
                exc = fut.exception()
                if exc is None:
                    results[i] = Path(fut.result())
                else:
                    job = jobs[i]
                    errors.append((f"{job['task']}/{job['method']}/seed{job['seed']}", exc))
        bar.update(min(_drain(queue), total - bar.n))
    if errors:
        names = "; ".join(f"{name}: {exc!r}" for name, exc in errors)
        raise RuntimeError(f"run_many: {len(errors)} of {len(jobs)} runs failed: {names}") from (
            errors[0][1]
        )
    return [results[i] for i in range(len(jobs))]


def _drain(queue: Any) -> int:
    n = 0
    while True:
        try:
            n += int(queue.get_nowait())
        except Exception:  # queue.Empty; also a torn-down queue at shutdown
            return n


# ---------------------------------------------------------------------- reading runs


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


def _summary_table(summaries: Sequence[RunSummary]) -> str:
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


# ------------------------------------------------------------------------ reproduce


@dataclass(frozen=True)
class Claim:
    """One claim of the paper, checked against our runs."""

    task: str
    claim: str
    paper: str
    found: str
    reproduced: bool | None
    """None when the runs needed for the check are missing."""


@dataclass(frozen=True)
class ReproduceReport:
    """Result of `reproduce`."""

    claims: list[Claim]
    summaries: list[RunSummary]
    markdown: str
    table_path: Path
    figures: list[Path]
    elapsed: float
    """Wall time of the whole reproduction [s]."""


@dataclass(frozen=True)
class ReproduceSetup:
    """Methods, seeds, episodes and DDPG settings of one task in `reproduce`."""

    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    episodes: int
    config: DDPGConfig = field(default_factory=DDPGConfig)


# Reward shaping is defined on the station (Section 6.2.2) and the paper runs it there
# only; `RewardShapingWrapper` needs the station's potential.
_KS_METHODS = ("ddpg", "ddpg+adr")
_IS_METHODS = ("ddpg", "ddpg+adr", "ddpg+shaping")

FULL_SETUP: dict[str, ReproduceSetup] = {
    "keep-straight": ReproduceSetup(_KS_METHODS, tuple(range(5)), 10_000),
    "intermediate-station": ReproduceSetup(_IS_METHODS, tuple(range(6)), 20_000),
}
"""`reproduce`: the paper's hyperparameters and seed counts (5 seeds in Fig. 5, 6 in Fig. 6).

The paper does not state its episode counts; Fig. 5 zooms in "after 4000 episodes" and
Fig. 6 "after 10000 episodes", so we run 10 000 and 20 000.
"""

QUICK_SETUP: dict[str, ReproduceSetup] = {
    "keep-straight": ReproduceSetup(_KS_METHODS, (0, 1, 2), 3_000),
    "intermediate-station": ReproduceSetup(_IS_METHODS, (0, 1, 2), 3_000),
}
"""`reproduce --quick`: the paper's hyperparameters, 3 seeds, 3000 episodes per run."""


def _median(values: Iterable[float]) -> float:
    v = list(values)
    return float(statistics.median(v)) if v else float("nan")


def check_claims(summaries: Sequence[RunSummary]) -> list[Claim]:
    """Check the paper's claims (Sections 6.1.2 and 6.2.3) against run summaries.

    Rewards and violations are compared on the median over seeds of the per-run mean,
    over all of training and over its last 10 %; both must agree for "reproduced".
    """

    def pick(task: str, method: str) -> list[RunSummary]:
        return [s for s in summaries if s.task == task and s.method == method]

    claims: list[Claim] = []
    ks, ist = "keep-straight", "intermediate-station"

    adr = pick(ks, "ddpg+adr")
    text = "DDPG+ADR violation at round-off level in every episode of training"
    if adr:
        worst = max(s.max_violation for s in adr)
        found = f"max {worst:.3g} over {sum(s.episodes for s in adr)} episodes, {len(adr)} seeds"
        claims.append(Claim(ks, text, "~1e-16", found, worst <= ADR_TOLERANCE))
    else:
        claims.append(Claim(ks, text, "~1e-16", "no runs", None))

    plain = pick(ks, "ddpg")
    text = "DDPG never reaches round-off level (min violation of an episode)"
    if plain:
        best = min(s.min_violation for s in plain)
        exact = sum(s.exact_episodes for s in plain)
        total = sum(s.episodes for s in plain)
        found = f"min {best:.3g}; {exact} of {total} episodes <= {ADR_TOLERANCE:g}"
        claims.append(Claim(ks, text, "min 7.4e-8", found, exact == 0))
    else:
        claims.append(Claim(ks, text, "min 7.4e-8", "no runs", None))

    def compare(task: str, first: str, second: str, text: str, paper: str, *, key: str) -> Claim:
        """Claim: `first` has the larger return (key "return") / smaller violation."""
        a, b = pick(task, first), pick(task, second)
        if not a or not b:
            return Claim(task, text, paper, "no runs", None)
        ma = _median(getattr(s, f"mean_{key}") for s in a)
        mb = _median(getattr(s, f"mean_{key}") for s in b)
        fa = _median(getattr(s, f"final_{key}") for s in a)
        fb = _median(getattr(s, f"final_{key}") for s in b)
        found = (
            f"all: {ma:.4g} vs {mb:.4g}; last 10 %: {fa:.4g} vs {fb:.4g} "
            f"({len(a)} vs {len(b)} seeds)"
        )
        ok = ma > mb and fa > fb if key == "return" else ma < mb and fa < fb
        return Claim(task, text, paper, found, bool(ok))

    claims.append(
        compare(
            ks, "ddpg+adr", "ddpg", "DDPG+ADR return above DDPG", "higher throughout", key="return"
        )
    )
    claims.append(
        compare(ist, "ddpg+adr", "ddpg", "DDPG+ADR return above DDPG", "much higher", key="return")
    )
    claims.append(
        compare(
            ist,
            "ddpg+adr",
            "ddpg",
            "DDPG+ADR violation below DDPG",
            "much smaller",
            key="violation",
        )
    )
    claims.append(
        compare(
            ist,
            "ddpg",
            "ddpg+shaping",
            "reward shaping: return below plain DDPG",
            "shaping worse",
            key="return",
        )
    )
    return claims


def claims_markdown(claims: Sequence[Claim], header: str = "") -> str:
    """The claims as a markdown table (with an optional first paragraph)."""
    mark = {True: "reproduced", False: "not reproduced", None: "not checked"}
    lines = [header, ""] if header else []
    lines += [
        "| task | claim | paper | found | verdict |",
        "|---|---|---|---|---|",
    ]
    for c in claims:
        lines.append(f"| {c.task} | {c.claim} | {c.paper} | {c.found} | {mark[c.reproduced]} |")
    return "\n".join(lines) + "\n"


def reproduce(
    out_dir: str | os.PathLike[str],
    *,
    quick: bool = False,
    workers: int = 2,
    resume: bool = False,
    progress: bool = True,
    setup: dict[str, ReproduceSetup] | None = None,
    variant: str = "openai",
) -> ReproduceReport:
    """Run both tasks x methods x seeds, then check the paper's claims in a markdown table.

    Writes the runs under `out_dir`, the table to ``out_dir/reproduce.md`` and one figure
    per task (``out_dir/<task>.png``). All runs share one process pool.

    Args:
        out_dir: where runs, table and figures go.
        quick: use `QUICK_SETUP` instead of `FULL_SETUP`.
        workers: parallel processes.
        resume: continue (or reuse finished) runs in `out_dir`.
        progress: show progress.
        setup: per-task methods, seeds, episodes and config; overrides `quick`.
        variant: particle physics variant.
    """
    from adrctl.rl.plots import plot_runs

    started = time.perf_counter()
    chosen = setup if setup is not None else (QUICK_SETUP if quick else FULL_SETUP)
    out = Path(out_dir)
    jobs: list[dict[str, Any]] = [
        {
            "task": task,
            "method": method,
            "seed": seed,
            "episodes": s.episodes,
            "out_dir": str(out),
            "resume": resume,
            "checkpoint_every": max(1, min(DEFAULT_CHECKPOINT_EVERY, s.episodes)),
            "variant": variant,
            "config": s.config,
        }
        for task, s in chosen.items()
        for method in s.methods
        for seed in s.seeds
    ]
    # Longest runs first, so that the pool does not end on one long run alone.
    order = sorted(range(len(jobs)), key=lambda i: -int(jobs[i]["episodes"]))
    _run_jobs([jobs[i] for i in order], workers=workers, progress=progress)
    summaries = [
        summarize(log)
        for log in find_runs(out)
        if log.task in chosen
        and log.method in chosen[log.task].methods
        and log.seed in chosen[log.task].seeds
    ]
    summaries.sort(key=lambda s: (s.task, s.method, s.seed))
    figures = [plot_runs(out, out / f"{task}.png", task=task) for task in chosen]
    claims = check_claims(summaries)
    elapsed = time.perf_counter() - started
    setup_text = "; ".join(
        f"{task}: {', '.join(s.methods)} x {len(s.seeds)} seeds x {s.episodes} episodes"
        + ("" if s.config == DDPGConfig() else f" ({s.config})")
        for task, s in chosen.items()
    )
    name = "adrctl reproduce" + (" --quick" if quick and setup is None else "")
    header = (
        f"# {name}\n\n"
        f"Setup: {setup_text}; variant {variant}; {workers} workers. "
        f"Elapsed: {elapsed:.0f} s.\n"
        "Rewards: median over seeds of the mean episode return over all of training and "
        "over its last 10 %, first method vs second; both must agree. "
        f"Round-off level: violation per episode <= {ADR_TOLERANCE:g}."
    )
    markdown = claims_markdown(claims, header) + "\n## Runs\n\n" + _summary_table(summaries) + "\n"
    table_path = out / "reproduce.md"
    table_path.write_text(markdown)
    return ReproduceReport(claims, summaries, markdown, table_path, figures, elapsed)


# ---------------------------------------------------------------------------- CLI


def parse_seeds(text: str) -> list[int]:
    """Parse "0-4", "0,2,5-7" or "3" into a sorted list of distinct non-negative seeds."""
    seeds: set[int] = set()
    parts = [p.strip() for p in str(text).split(",")]
    if not any(parts):
        raise ConfigError(f"seeds: expected e.g. '0-4' or '0,2,5-7', got {text!r}")
    for part in parts:
        if not part:
            raise ConfigError(f"seeds: empty item in {text!r}")
        lo_text, sep, hi_text = part.partition("-")
        try:
            lo = int(lo_text)
            hi = int(hi_text) if sep else lo
        except ValueError as exc:
            raise ConfigError(
                f"seeds: expected integers or ranges like '0-4', got {part!r} in {text!r}"
            ) from exc
        if lo < 0 or hi < lo:
            raise ConfigError(f"seeds: expected a range 'a-b' with 0 <= a <= b, got {part!r}")
        seeds.update(range(lo, hi + 1))
    return sorted(seeds)


def _split_list(values: Sequence[str] | None, check: Callable[[str], object]) -> list[str]:
    """Items of repeatable, comma-separated options, each passed to `check`, in order."""
    out: list[str] = []
    for value in values or []:
        for item in value.split(","):
            item = item.strip()
            if item and item not in out:
                check(item)
                out.append(item)
    return out


def _seeds_type(text: str) -> list[int]:
    try:
        return parse_seeds(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `adrctl train`."""
    parser.add_argument(
        "--task",
        action="append",
        required=True,
        help=f"task ({' | '.join(TASKS)}); repeatable or a comma list",
    )
    parser.add_argument(
        "--method",
        action="append",
        required=True,
        help=f"method ({' | '.join(METHODS)}); repeatable or a comma list",
    )
    parser.add_argument(
        "--seeds", type=_seeds_type, default=[0], help="seeds, e.g. 0-4 or 0,2,5-7 (default 0)"
    )
    parser.add_argument("--episodes", type=int, required=True, help="episodes per run")
    parser.add_argument("--out", default="runs", help="output directory (default runs/)")
    parser.add_argument("--resume", action="store_true", help="continue from the checkpoints")
    parser.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    parser.add_argument("--variant", choices=VARIANTS, default="openai", help="particle physics")
    parser.add_argument(
        "--checkpoint-every",
        type=int,
        default=DEFAULT_CHECKPOINT_EVERY,
        help=f"episodes between checkpoints (default {DEFAULT_CHECKPOINT_EVERY})",
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def train_command(args: argparse.Namespace) -> int:
    """Run `adrctl train`; print one summary row per run. Returns the exit code."""
    try:
        tasks = _split_list(args.task, _env_id)
        methods = _split_list(args.method, lambda m: _check_choice("method", m, METHODS))
        dirs = run_many(
            tasks,
            methods,
            args.seeds,
            args.episodes,
            args.out,
            workers=args.workers,
            resume=args.resume,
            checkpoint_every=args.checkpoint_every,
            variant=args.variant,
            progress=not args.no_progress,
        )
    except (ValueError, OSError) as exc:  # bad input (values, --out): nothing ran
        print(f"adrctl train: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:  # some runs failed; the others are complete
        print(f"adrctl train: {exc}", file=sys.stderr)
        return 1
    wanted = {str(d) for d in dirs}
    summaries = [
        summarize(log)
        for log in find_runs(args.out)
        if str(run_dir(args.out, log.task, log.method, log.seed)) in wanted
    ]
    if args.json:
        print(json.dumps([asdict(s) for s in summaries], indent=2))
    else:
        print(_summary_table(summaries))
        print(f"\nruns in {Path(args.out)}; plot them with: adrctl plot {args.out} -o fig.png")
    return 0


def add_reproduce_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `adrctl reproduce`."""
    parser.add_argument("--quick", action="store_true", help="short runs (<= 10 min on 2 cores)")
    parser.add_argument(
        "--out", default=None, help="output directory (default runs/reproduce[-quick])"
    )
    parser.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    parser.add_argument("--resume", action="store_true", help="continue or reuse runs in --out")
    parser.add_argument("--variant", choices=VARIANTS, default="openai", help="particle physics")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--json", action="store_true", help="print the claims as JSON")


def reproduce_command(args: argparse.Namespace) -> int:
    """Run `adrctl reproduce`; print the claims table and the elapsed time."""
    out = args.out or ("runs/reproduce-quick" if args.quick else "runs/reproduce")
    try:
        report = reproduce(
            out,
            quick=args.quick,
            workers=args.workers,
            resume=args.resume,
            progress=not args.no_progress,
            variant=args.variant,
        )
    except (ValueError, FileExistsError) as exc:
        print(f"adrctl reproduce: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        print(f"adrctl reproduce: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(
            json.dumps(
                {
                    "claims": [asdict(c) for c in report.claims],
                    "runs": [asdict(s) for s in report.summaries],
                    "table": str(report.table_path),
                    "figures": [str(p) for p in report.figures],
                    "elapsed": report.elapsed,
                },
                indent=2,
            )
        )
    else:
        print(report.markdown)
        print(f"table: {report.table_path}; figures: {', '.join(map(str, report.figures))}")
        print(f"elapsed: {report.elapsed:.1f} s")
    return 0


__all__ = [
    "CSV_COLUMNS",
    "FULL_SETUP",
    "METHODS",
    "QUICK_SETUP",
    "TASKS",
    "Claim",
    "ReproduceReport",
    "ReproduceSetup",
    "RunLog",
    "RunSummary",
    "add_reproduce_arguments",
    "add_train_arguments",
    "check_claims",
    "claims_markdown",
    "find_runs",
    "make_env",
    "parse_seeds",
    "read_progress",
    "reproduce",
    "run_dir",
    "run_experiment",
    "run_many",
    "summarize",
    "train_command",
]
