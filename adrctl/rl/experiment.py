"""Running experiments: one seeded run with checkpoints and resume, and a pool of runs.

A run is one (task, method, seed); its on-disk layout (config.json, progress.csv,
checkpoint.pt) is described and read in `adrctl.rl.runs`.

Seeding: the agent gets ``seed`` (`DDPG` derives its torch and numpy generators from it),
the environment is reset with ``seed`` once, at the first episode, and without a seed
after that. A resumed run restores the agent and the environment's ``np_random`` state
from the checkpoint, drops the CSV rows written after it, and continues to exactly the
rows and parameters an uninterrupted run gives (for the same torch thread count: runs
use one thread each). A directory that already holds a run is only continued with
``resume``; otherwise `run_experiment` raises `FileExistsError`.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import json
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from adrctl.errors import ConfigError
from adrctl.rl.ddpg import DDPG, DDPGConfig, EpisodeStats, run_episode
from adrctl.rl.runs import CSV_COLUMNS, run_dir, truncate_progress

TASKS: dict[str, str] = {
    "keep-straight": "adrctl/KeepStraight-v0",
    "intermediate-station": "adrctl/IntermediateStation-v0",
}
"""Task names of the paper and their gymnasium ids."""

METHODS: tuple[str, ...] = ("ddpg", "ddpg+adr", "ddpg+shaping")
"""DDPG on the plain env, inside `ADRSafetyWrapper`, inside `RewardShapingWrapper`."""

VARIANTS: tuple[str, ...] = ("openai", "mpe2")
"""Particle physics variants of `adrctl.models.particle`."""

DEFAULT_CHECKPOINT_EVERY = 1000
"""Episodes between checkpoints unless told otherwise."""
_CHECKPOINT_FORMAT = 1


# ------------------------------------------------------------------------------ runs


def _check_choice(name: str, value: str, choices: Iterable[str]) -> None:
    choices = tuple(choices)
    if value not in choices:
        raise ConfigError(f"{name}: expected one of {', '.join(choices)}, got {value!r}")


def check_method(method: str) -> None:
    """Raise `ConfigError` unless `method` is one of `METHODS`."""
    _check_choice("method", method, METHODS)


def env_id(task: str) -> str:
    """Gymnasium id of a task name; any registered gymnasium id is accepted as well."""
    if task in TASKS:
        return TASKS[task]
    if task in gym.registry:
        return task
    raise ConfigError(
        f"task: expected one of {', '.join(TASKS)} or a registered gymnasium id, got {task!r}"
    )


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
    gym_id = env_id(task)
    env = gym.make(gym_id, variant=variant) if task in TASKS else gym.make(gym_id)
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


def _meta(task: str, method: str, seed: int, variant: str, config: DDPGConfig) -> dict[str, Any]:
    return {
        "task": task,
        "env_id": env_id(task),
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
            truncate_progress(csv_path, done)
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
    return run_jobs(jobs, workers=workers, progress=progress)


def run_jobs(jobs: list[dict[str, Any]], *, workers: int, progress: bool) -> list[Path]:
    """Run `run_experiment(**job)` for every job, `workers` processes at a time.

    Every job is checked (names, existing runs) before any process starts.
    """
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


# --------------------------------------------------------------------------- seeds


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


__all__ = [
    "DEFAULT_CHECKPOINT_EVERY",
    "METHODS",
    "TASKS",
    "VARIANTS",
    "check_method",
    "env_id",
    "make_env",
    "parse_seeds",
    "run_experiment",
    "run_jobs",
    "run_many",
]
