"""Running experiments: one seeded run of a `RunSpec` with checkpoints and resume, and a pool.

A run is one (spec, seed); its on-disk layout (config.json, progress.csv,
checkpoint.pt) is described and read in `adrctl.rl.runs`. ``config.json`` holds the
resolved spec (``"spec"``, with its one seed) and the resolved gymnasium id.

Seeding: the agent gets ``seed`` (`DDPG` derives its torch and numpy generators from it;
SB3 seeds its generators with it), the environment is reset with ``seed`` once, at the
first episode, and without a seed after that. A resumed run restores the agent and the
environment's ``np_random`` state from the checkpoint, drops the CSV rows written after
it, and continues to exactly the rows and parameters an uninterrupted run gives (for the
same torch thread count: runs use one thread each). A directory that already holds a run
is only continued with ``resume``; otherwise `run_spec` raises `FileExistsError`.

Worker processes ("spawn") do not inherit environments registered at run time: each job
carries the parent's `gymnasium.envs.registration.EnvSpec`, and a spec's ``imports`` are
imported in the worker before anything else.

Crash safety (`adrctl.rl._procs`, `adrctl.rl.checkpoint`): a run holds its folder's lock
while it writes; checkpoints are verified (SHA-256, format version) before they are
loaded, and the CSV rows they cover are checked against their record (and rewritten from
it when they differ); pool workers die with the parent; a first SIGINT or SIGTERM stops
each run after its episode at a fresh checkpoint (`RunInterrupted`), a second one at once.
"""

from __future__ import annotations

import concurrent.futures as cf
import errno
import json
import multiprocessing as mp
import os
import pickle
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
from tqdm import tqdm

from adrctl import _warnings
from adrctl.errors import AdrctlError, CheckpointError, ConfigError
from adrctl.rl._procs import (
    RunInterrupted,
    RunLockedError,
    check_unlocked,
    children_ignore_sigint,
    die_with_parent,
    run_lock,
    stop_on_signals,
    stop_requested,
)
from adrctl.rl.checkpoint import Checkpoint, read_checkpoint, read_header, write_checkpoint
from adrctl.rl.ddpg import DDPGConfig, EpisodeStats
from adrctl.rl.methods import (
    METHODS,
    Learner,
    cleanup_side_files,
    get_method,
    make_learner,
    preflight_learner,
    setup_check,
    warn_if_no_updates,
)
from adrctl.rl.methods import make_env as make_spec_env
from adrctl.rl.runs import (
    PROGRESS_HEADER,
    ProgressRepairedWarning,
    logged_rows,
    progress_line,
    read_json_object,
    restore_progress,
    run_dir,
    setup_of,
)
from adrctl.rl.spec import (
    DEFAULT_CHECKPOINT_EVERY,
    TASKS,
    VARIANTS,
    RunSpec,
    env_id,
    error_place,
    import_modules,
    parse_seeds,
)


def check_method(method: str) -> None:
    """Raise `ConfigError` unless `method` is registered."""
    get_method(method)


def make_env(task: str, method: str, *, variant: str = "openai") -> gym.Env[Any, Any]:
    """The environment of a task, wrapped for the method (`adrctl.rl.methods.make_env`).

    Args:
        task: "keep-straight", "intermediate-station", a registered gymnasium id or
            "module:EnvId".
        method: a registered method, e.g. "ddpg", "ddpg+adr" or "ddpg+shaping".
        variant: particle physics variant of the built-in tasks, "openai" or "mpe2".
    """
    return make_spec_env(RunSpec(env=task, method=method, variant=variant))


def run_config(spec: RunSpec, seed: int) -> dict[str, Any]:
    """What config.json (and each checkpoint) records: the resolved spec of one seed."""
    one = spec.replace(seeds=[int(seed)])
    return {
        "task": spec.env,
        "env_id": env_id(spec.env, spec.imports),
        "method": spec.method,
        "seed": int(seed),
        "spec": one.to_dict(),
    }


def same_setup(config: dict[str, Any]) -> dict[str, Any]:
    """A run config without what may change on resume (`adrctl.rl.runs.setup_of`, and the seed)."""
    return {"seed": config.get("seed"), **setup_of(config)}


def _write_config(directory: Path, meta: dict[str, Any]) -> None:
    tmp = directory / "config.json.tmp"
    with open(tmp, "w") as f:
        json.dump(meta, f, indent=2)
        f.write("\n")
    os.replace(tmp, directory / "config.json")


def _existing_run_error(directory: Path) -> FileExistsError:
    return FileExistsError(
        f"{directory} already holds a run; pass resume=True (--resume) to continue it "
        "or choose another out_dir"
    )


def run_spec(
    spec: RunSpec,
    seed: int,
    out_dir: str | os.PathLike[str],
    *,
    resume: bool = False,
    progress: bool = True,
    torch_threads: int | None = 1,
    fsync: bool = False,
    on_episode: Callable[[int, EpisodeStats], None] | None = None,
    gym_spec: gym.envs.registration.EnvSpec | None = None,
) -> Path:
    """Train the spec's method for `spec.episodes` episodes with one seed, logging every episode.

    The run folder is locked (`run_lock`) while the run writes. SIGINT or SIGTERM stop
    the run after the current episode, at a fresh checkpoint, with `RunInterrupted`.

    Args:
        spec: the experiment (env, method, episodes, settings); its `seeds` are not used.
        seed: seeds the agent and the environment's first reset.
        out_dir: root of the run layout (see `adrctl.rl.runs`).
        resume: continue from ``checkpoint.pt`` when there is one; without a checkpoint
            the run starts over. Without `resume`, an existing run directory is an error.
            Rows of progress.csv that differ from the checkpoint's record of them are
            rewritten from it, with a `ProgressRepairedWarning`.
        progress: show a tqdm progress bar.
        torch_threads: torch threads during the run (restored after); None leaves them.
        fsync: also `os.fsync` the CSV after every episode (survives an OS crash).
        on_episode: called with (episode index, stats) after each episode is logged.
        gym_spec: the registered env to make (see `adrctl.rl.methods.make_env`).

    Returns:
        The run directory.

    Raises:
        RunLockedError: another live process writes this run folder.
        CheckpointError: the checkpoint to resume from is damaged, truncated or foreign.
        RunInterrupted: stopped by a signal (resumable).
    """
    seed = int(seed)
    import_modules(spec.imports)
    meta = run_config(spec, seed)
    directory = run_dir(out_dir, spec.env, spec.method, seed)
    check_unlocked(directory)
    _check_existing(directory, resume)

    old_threads = torch.get_num_threads()
    if torch_threads is not None:
        torch.set_num_threads(int(torch_threads))
    env = make_spec_env(spec, gym_spec)
    try:
        learner = make_learner(spec, env, seed)
        with run_lock(directory), stop_on_signals():
            _check_existing(directory, resume)  # again, now that no one else writes
            try:
                _train(
                    spec, seed, directory, meta, learner, env, resume, progress, fsync, on_episode
                )
            except OSError as exc:  # a full disk's write error names no file: name the run
                if exc.filename is not None or exc.errno not in _DISK_ERRNOS:
                    raise
                raise OSError(exc.errno, exc.strerror, str(directory)) from exc
    finally:
        env.close()
        torch.set_num_threads(old_threads)
    return directory


_DISK_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EIO})
"""Write errors of the device (not of the run): `run_spec` names the run folder in them."""


def _repair_config(directory: Path, recorded: dict[str, Any]) -> None:
    """Rewrite a missing, unreadable or foreign config.json from the checkpoint's record of it.

    Warns (`ProgressRepairedWarning`) when it does; a readable one of the same setup is kept.
    """
    path = directory / "config.json"
    try:
        found = read_json_object(path)
        if setup_mismatch(path, recorded, found) is None:
            return
        why = "of another setup than the checkpoint"
    except ConfigError as exc:
        why = "missing" if not path.exists() else f"unreadable ({exc.__cause__ or exc})"
    _write_config(directory, recorded)
    warnings.warn(
        f"{path}: {why}; rewritten from the checkpoint's record of the run",
        ProgressRepairedWarning,
        stacklevel=4,
    )


def _warn_restart(csv_path: Path, ckpt_path: Path) -> None:
    """Warn that a resumed run with logged episodes and no checkpoint starts over."""
    logged = logged_rows(csv_path)
    if logged:
        warnings.warn(
            f"{ckpt_path}: not found (killed before its first checkpoint, or deleted); the run "
            f"starts over from episode 0 and its {logged} logged episode(s) are redone",
            stacklevel=4,
        )


def _check_existing(directory: Path, resume: bool) -> None:
    if not resume and (
        (directory / "progress.csv").exists() or (directory / "checkpoint.pt").exists()
    ):
        raise _existing_run_error(directory)


def _flat(value: Any, prefix: str = "") -> dict[str, Any]:
    """A nested config as {"ddpg.batch_size": 32, ...} (lists and other values are leaves)."""
    if not isinstance(value, dict):
        return {prefix: value}
    out: dict[str, Any] = {}
    for key, item in value.items():
        out.update(_flat(item, f"{prefix}.{key}" if prefix else str(key)))
    return out


def setup_mismatch(
    path: Path, expected: dict[str, Any], found: dict[str, Any], source: str = "checkpoint"
) -> str | None:
    """None for two run configs of the same setup, else a message naming the fields that differ.

    With this run's and the recorded values, at most 8 fields (`same_setup` decides).
    `source` is where `found` comes from: "checkpoint" or "config.json" (a run without a
    checkpoint yet).
    """
    want, have = _flat(same_setup(expected)), _flat(same_setup(found))
    if want == have:
        return None
    keys = sorted(k for k in want.keys() | have.keys() if want.get(k, _NO) != have.get(k, _NO))
    shown = ", ".join(
        f"{k.removeprefix('spec.')}: {_shown(want.get(k, _NO))} here, "
        f"{_shown(have.get(k, _NO))} in the {source}"
        for k in keys[:8]
    )
    more = f" and {len(keys) - 8} more" if len(keys) > 8 else ""
    what = "the checkpoint was written by" if source == "checkpoint" else "the run was started with"
    return (
        f"{path}: {what} another setup ({shown}{more}); resume with the run's own settings "
        "or choose another out_dir"
    )


_NO: Any = object()
"""Marks a field that one of two configs lacks (`setup_mismatch`)."""


def _shown(value: Any) -> str:
    return "(absent)" if value is _NO else repr(value)


def check_resumable(directory: Path, spec: RunSpec, seed: int, resume: bool) -> None:
    """Refuse a run folder that cannot be (re)started.

    That is an existing run without `resume`, or, with it, a checkpoint that is damaged
    (`read_header`) or of another setup.

    Raises:
        FileExistsError: a run without `resume`.
        CheckpointError: a damaged, truncated or foreign checkpoint, naming the file.
        ConfigError: a checkpoint of another setup, or, before the first checkpoint, logged
            episodes whose config.json records another setup; naming the fields that differ.
    """
    _check_existing(directory, resume)
    ckpt = directory / "checkpoint.pt"
    if resume and ckpt.exists():
        message = setup_mismatch(ckpt, run_config(spec, seed), read_header(ckpt)["meta"])
        if message is not None:
            raise ConfigError(message)
    elif resume:
        _check_logged_setup(directory, run_config(spec, seed))


def _check_logged_setup(directory: Path, meta: dict[str, Any]) -> None:
    """Refuse to start over a run with logged episodes and no checkpoint for another setup.

    (Killed before its first checkpoint: the logged episodes are redone, but only by the
    same setup, which a readable config.json records; a damaged one lets the run start over.)

    Raises:
        ConfigError: naming the fields that differ.
    """
    if not logged_rows(directory / "progress.csv"):
        return
    config = directory / "config.json"
    try:
        found = read_json_object(config)
    except ConfigError:
        return
    message = setup_mismatch(config, meta, found, "config.json")
    if message is not None:
        raise ConfigError(message)


def _checkpoint_for(path: Path, meta: dict[str, Any]) -> Checkpoint:
    """The verified checkpoint at `path`, refused unless it was written by the same setup."""
    ckpt = read_checkpoint(path)
    message = setup_mismatch(path, meta, ckpt.meta)
    if message is not None:
        raise ConfigError(message)
    return ckpt


def _train(
    spec: RunSpec,
    seed: int,
    directory: Path,
    meta: dict[str, Any],
    learner: Learner,
    env: gym.Env[Any, Any],
    resume: bool,
    progress: bool,
    fsync: bool,
    on_episode: Callable[[int, EpisodeStats], None] | None,
) -> None:
    """The body of `run_spec`, run while holding the run folder's lock."""
    episodes, checkpoint_every = spec.episodes, spec.checkpoint_every
    csv_path = directory / "progress.csv"
    ckpt_path = directory / "checkpoint.pt"
    done, wall_before, rows = 0, 0.0, []
    if resume and ckpt_path.exists():
        ckpt = _checkpoint_for(ckpt_path, meta)
        rows = ckpt.progress.splitlines(keepends=True)
        if len(rows) != ckpt.episodes:
            raise CheckpointError(
                f"{ckpt_path}: records {len(rows)} CSV rows for {ckpt.episodes} finished "
                "episodes; refusing to resume from it"
            )
        learner.restore(directory, ckpt.learner)
        done, wall_before = ckpt.episodes, ckpt.wall_time
        repaired = restore_progress(csv_path, ckpt.progress)
        if repaired is not None:
            warnings.warn(repaired, ProgressRepairedWarning, stacklevel=3)
        if episodes > done:
            _write_config(directory, meta)  # the episode count has grown
        else:
            _repair_config(directory, ckpt.meta)
            if episodes < done:  # config.json keeps the run's own count, which the logs hold
                warnings.warn(
                    f"{directory}: the run already has {done} episodes, more than the "
                    f"{episodes} asked for; nothing to do (its files are left as they are)",
                    stacklevel=3,
                )
    else:
        if resume:
            _check_logged_setup(directory, meta)
            _warn_restart(csv_path, ckpt_path)
        _write_config(directory, meta)
        with open(csv_path, "w", newline="") as f:
            f.write(PROGRESS_HEADER)

    def save(finished: int, wall: float) -> None:
        payload = learner.checkpoint(directory, finished)
        write_checkpoint(
            ckpt_path,
            episodes=finished,
            wall_time=wall,
            meta=meta,
            learner=payload,
            progress="".join(rows),
            side_files=[str(v) for k, v in payload.items() if k.endswith("_file")],
        )
        cleanup_side_files(directory, payload)

    if done >= episodes:
        return
    if stop_requested():
        raise RunInterrupted(stop_requested())
    warn_if_no_updates(spec, learner, env)

    started = time.perf_counter()
    bar = tqdm(
        total=episodes,
        initial=done,
        desc=f"{spec.env}/{spec.method}/seed{seed}",
        unit="ep",
        disable=not progress,
        dynamic_ncols=True,
    )
    with bar, open(csv_path, "a", newline="") as f:
        for episode in range(done, episodes):
            stats = learner.episode(seed if episode == 0 else None)
            wall = wall_before + time.perf_counter() - started
            line = progress_line(
                [
                    episode,
                    repr(stats.episode_return),
                    repr(stats.violation_sum),
                    repr(stats.max_violation),
                    f"{wall:.3f}",
                    repr(stats.train_return),
                ]
            )
            f.write(line)
            f.flush()
            if fsync:
                os.fsync(f.fileno())
            rows.append(line)
            finished = episode + 1
            signum = stop_requested()
            if signum or finished % checkpoint_every == 0 or finished == episodes:
                save(finished, wall)
            bar.update(1)
            bar.set_postfix(ret=f"{stats.episode_return:.3g}", viol=f"{stats.violation_sum:.2g}")
            if on_episode is not None:
                on_episode(episode, stats)
            if signum and finished < episodes:
                raise RunInterrupted(signum)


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
    """`run_spec` of ``RunSpec(env=task, method=method, episodes=episodes, ...)`` and `seed`.

    Args:
        task: a task name, a registered gymnasium id or "module:EnvId".
        method: a registered method.
        seed: seeds the agent and the environment's first reset.
        episodes: total number of episodes of the run (a resumed run continues up to it).
        out_dir: root of the run layout.
        resume: continue from the checkpoint (see `run_spec`).
        checkpoint_every: episodes between checkpoints (one is also written at the end).
        variant: particle physics variant, "openai" or "mpe2".
        progress: show a tqdm progress bar.
        config: DDPG hyperparameters; default `DDPGConfig()` (the paper's).
        torch_threads: torch threads during the run (restored after); None leaves them.
        fsync: also `os.fsync` the CSV after every episode.
        on_episode: called with (episode index, stats) after each episode is logged.
    """
    spec = RunSpec(
        env=task,
        method=method,
        seeds=(int(seed),),
        episodes=episodes,
        variant=variant,
        ddpg=DDPGConfig() if config is None else config,
        checkpoint_every=checkpoint_every,
    )
    return run_spec(
        spec,
        seed,
        out_dir,
        resume=resume,
        progress=progress,
        torch_threads=torch_threads,
        fsync=fsync,
        on_episode=on_episode,
    )


# ------------------------------------------------------------------- parallel runs


@dataclass(frozen=True)
class RunJob:
    """One run of a pool: a spec, one of its seeds, and where it goes."""

    spec: RunSpec
    seed: int
    out_dir: str
    resume: bool = False
    gym_spec: gym.envs.registration.EnvSpec | None = None
    """The parent's registered env, so that a worker can make it (filled by `run_jobs`)."""

    @property
    def directory(self) -> Path:
        """The run directory."""
        return run_dir(self.out_dir, self.spec.env, self.spec.method, self.seed)


_PROGRESS_QUEUE: Any = None


def _init_worker(queue: Any, parent_pid: int, stop: Any, warning_prefix: str | None) -> None:
    global _PROGRESS_QUEUE
    die_with_parent(parent_pid, stop)
    if warning_prefix is not None:  # the command line's one-line warnings, here too
        _warnings.install(warning_prefix)
    _PROGRESS_QUEUE = queue
    torch.set_num_threads(1)


def _report_episode(episode: int, stats: EpisodeStats) -> None:
    if _PROGRESS_QUEUE is not None:
        _PROGRESS_QUEUE.put(1)


def _worker(job: RunJob) -> str:
    if stop_requested():  # queued before the stop: start nothing, write nothing
        raise RunInterrupted(stop_requested())
    import_modules(job.spec.imports)
    if job.gym_spec is not None and job.gym_spec.id not in gym.registry:
        gym.registry[job.gym_spec.id] = job.gym_spec  # registered at run time in the parent
    return str(
        run_spec(
            job.spec,
            job.seed,
            job.out_dir,
            resume=job.resume,
            progress=False,
            on_episode=_report_episode,
            gym_spec=job.gym_spec,
        )
    )


def spec_jobs(
    specs: Iterable[RunSpec], out_dir: str | os.PathLike[str], *, resume: bool = False
) -> list[RunJob]:
    """One `RunJob` per (spec, seed), in order."""
    return [RunJob(s, seed, str(out_dir), resume) for s in specs for seed in s.seeds]


def run_specs(
    specs: RunSpec | Sequence[RunSpec],
    out_dir: str | os.PathLike[str],
    *,
    workers: int = 2,
    resume: bool = False,
    progress: bool = True,
) -> list[Path]:
    """Run every seed of every spec, `workers` processes at a time (see `run_jobs`)."""
    spec_list = [specs] if isinstance(specs, RunSpec) else list(specs)
    if not spec_list:
        raise ConfigError("specs: expected at least one RunSpec")
    return run_jobs(
        spec_jobs(spec_list, out_dir, resume=resume), workers=workers, progress=progress
    )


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
    """Run every (task, method, seed) with `run_spec`, `workers` at a time.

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
    """
    tasks = [task] if isinstance(task, str) else list(task)
    method_list = [methods] if isinstance(methods, str) else list(methods)
    seed_list = [int(s) for s in seeds]
    if not tasks or not method_list or not seed_list:
        raise ConfigError("run_many: expected at least one task, one method and one seed")
    specs = [
        RunSpec(
            env=t,
            method=m,
            seeds=tuple(seed_list),
            episodes=episodes,
            variant=variant,
            ddpg=DDPGConfig() if config is None else config,
            checkpoint_every=checkpoint_every,
        )
        for t in tasks
        for m in method_list
    ]
    return run_specs(specs, out_dir, workers=workers, resume=resume, progress=progress)


def _gym_spec(spec: RunSpec) -> gym.envs.registration.EnvSpec:
    gym_spec = gym.spec(env_id(spec.env, spec.imports))
    try:
        pickle.dumps(gym_spec)
    except Exception as exc:
        raise ConfigError(
            f"env: {spec.env!r} cannot be sent to a worker process ({exc}); register it "
            "with a 'module:Class' entry point, or use workers=1"
        ) from exc
    return gym_spec


def _check_jobs(jobs: Sequence[RunJob]) -> list[RunJob]:
    """Vet every job before any run starts; the jobs with their registered envs filled in.

    First the setups (names, options, wrappers that refuse the env, the learner: each
    spec is built once), then the folders: no duplicates, writable, not locked by a live
    process, no existing run without `resume`, and a verified checkpoint of the same
    setup to resume from.
    """
    built: dict[str, gym.envs.registration.EnvSpec] = {}
    checked: list[RunJob] = []
    for job in jobs:
        key = json.dumps(job.spec.replace(seeds=[0]).to_dict(), sort_keys=True, default=str)
        if key not in built:
            built[key] = _gym_spec(job.spec)
            with setup_check(job.spec):
                env = make_spec_env(job.spec, built[key])
                try:
                    preflight_learner(job.spec, env, job.seed)
                finally:
                    env.close()
        checked.append(RunJob(job.spec, job.seed, job.out_dir, job.resume, built[key]))
    seen: set[Path] = set()
    for job in checked:
        directory = job.directory
        if directory in seen:
            raise ConfigError(f"{directory}: two runs of the same task, method and seed")
        seen.add(directory)
        with run_lock(directory):  # creates the folder: a bad --out fails here
            check_resumable(directory, job.spec, job.seed, job.resume)
    return checked


def run_jobs(jobs: Sequence[RunJob], *, workers: int, progress: bool) -> list[Path]:
    """Run every job, `workers` processes at a time ("spawn", one torch thread each).

    Every job is checked first (`_check_jobs`: setups, folders, locks, checkpoints)
    before any process starts, so bad input fails the same way with one run or many;
    ``workers=1`` (or one job) runs in this process. Results do not depend on `workers`.
    Workers die with this process; the first SIGINT or SIGTERM stops every run after its
    current episode at a checkpoint and raises `RunInterrupted`.

    A run that fails does not stop the others, with any number of workers; a SIGTERM to a
    worker stops the whole pool like one to this process.

    Raises:
        RunInterrupted: stopped by a signal; every run can be resumed.
        RuntimeError: when a run failed (after the others finished), naming every failed run
            and its error; or when a worker process died (the pool then ends every run; all
            resume from their last checkpoints).
    """
    if isinstance(workers, bool) or int(workers) != workers or workers < 1:
        raise ConfigError(f"workers: expected an integer >= 1, got {workers!r}")
    jobs = _check_jobs(jobs)

    if workers == 1 or len(jobs) <= 1:
        errors: list[tuple[str, BaseException]] = []
        done: list[Path] = []
        with stop_on_signals():
            for j in jobs:
                try:
                    done.append(
                        run_spec(j.spec, j.seed, j.out_dir, resume=j.resume, progress=progress)
                    )
                except Exception as failure:  # the run failed: the others still run
                    errors.append((_job_name(j), failure))
        _raise_failed(errors, len(jobs), done)
        return done

    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    stop = ctx.Value("i", 0)
    total = sum(j.spec.episodes for j in jobs)
    initial = 0
    for j in jobs:  # episodes already logged (rows past the last checkpoint are redone)
        if j.resume:
            initial += min(j.spec.episodes, logged_rows(j.directory / "progress.csv"))
    errors = []
    results: dict[int, Path] = {}
    signum = own = 0
    broken: BaseException | None = None
    bar = tqdm(
        total=total, initial=initial, desc=f"{len(jobs)} runs", unit="ep", disable=not progress
    )
    with (
        stop_on_signals(stop),
        bar,
        cf.ProcessPoolExecutor(
            max_workers=min(int(workers), len(jobs)),
            mp_context=ctx,
            initializer=_init_worker,
            initargs=(queue, os.getpid(), stop, _warnings.prefix()),
        ) as pool,
    ):
        with children_ignore_sigint():  # submit starts the workers
            futures = {pool.submit(_worker, job): i for i, job in enumerate(jobs)}
        pending: set[cf.Future[str]] = set(futures)
        while pending:
            finished, pending = cf.wait(pending, timeout=0.5, return_when=cf.FIRST_COMPLETED)
            # A signal to this process, or a SIGTERM to a worker (it sets `stop` itself):
            # every worker stops at its next episode end.
            own = own or stop_requested()
            requested = own or int(stop.value)
            if requested and not signum:
                signum = requested
                stop.value = requested
                for fut in pending:
                    fut.cancel()
            n = _drain(queue)
            if n:
                bar.update(min(n, total - bar.n))
            for fut in finished:
                if fut.cancelled():
                    continue
                i = futures[fut]
                exc = fut.exception()
                if exc is None:
                    results[i] = Path(fut.result())
                elif isinstance(exc, cf.BrokenExecutor):
                    broken = broken or exc  # a worker died: the pool ended every run
                elif not (signum and isinstance(exc, RunInterrupted)):
                    errors.append((_job_name(jobs[i]), exc))
        bar.update(min(_drain(queue), total - bar.n))
    # A worker that died breaks the pool, which then sends SIGTERM to the others (they set
    # `stop` as for a user's SIGTERM): only a signal to this process comes before that report.
    if signum and (own or broken is None):
        raise RunInterrupted(signum)
    if broken is not None:
        raise RunsFailedError(
            f"run_many: a worker process died (killed by a signal, e.g. the out-of-memory "
            f"killer); the pool stopped the other runs too. {len(results)} of {len(jobs)} runs "
            "finished; continue with --resume (each run from its last checkpoint)",
            [results[i] for i in sorted(results)],
        ) from broken
    _raise_failed(errors, len(jobs), [results[i] for i in sorted(results)])
    return [results[i] for i in range(len(jobs))]


def _job_name(job: RunJob) -> str:
    return f"{job.spec.env}/{job.spec.method}/seed{job.seed}"


class RunsFailedError(RuntimeError):
    """Some runs failed (the others completed): the message names each with its error.

    Attributes:
        finished: the folders of the runs that completed.
    """

    def __init__(self, message: str, finished: Sequence[Path] = ()) -> None:
        super().__init__(message)
        self.finished = list(finished)


def _raise_failed(
    errors: list[tuple[str, BaseException]], total: int, finished: Sequence[Path]
) -> None:
    """Raise one `RunsFailedError` naming every failed run and its error (none: return)."""
    if errors:
        names = "; ".join(
            f"{name}: {type(exc).__name__}: {exc}"
            + ("" if isinstance(exc, AdrctlError) else error_place(exc))  # a bug: say where
            for name, exc in errors
        )
        raise RunsFailedError(
            f"run_many: {len(errors)} of {total} runs failed: {names}", finished
        ) from errors[0][1]


def _drain(queue: Any) -> int:
    n = 0
    while True:
        try:
            n += int(queue.get_nowait())
        except Exception:  # queue.Empty; also a torn-down queue at shutdown
            return n


__all__ = [
    "DEFAULT_CHECKPOINT_EVERY",
    "METHODS",
    "TASKS",
    "VARIANTS",
    "RunInterrupted",
    "RunJob",
    "RunLockedError",
    "RunSpec",
    "RunsFailedError",
    "check_method",
    "env_id",
    "make_env",
    "parse_seeds",
    "run_config",
    "run_experiment",
    "run_jobs",
    "run_many",
    "run_spec",
    "run_specs",
    "same_setup",
    "spec_jobs",
]
