"""Runs are crash-safe: workers die with their parent, signals stop runs at a checkpoint,
run folders are locked; every interruption resumes bit for bit to the uninterrupted run."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

import adrctl.rl  # noqa: F401  (registers the environments)
from adrctl.rl._procs import check_unlocked
from adrctl.rl.checkpoint import read_checkpoint
from adrctl.rl.ddpg import DDPGConfig
from adrctl.rl.experiment import RunInterrupted, RunLockedError, run_experiment, run_many
from adrctl.rl.runs import CSV_COLUMNS, run_dir

pytestmark = pytest.mark.usefixtures("one_torch_thread")

FAST = DDPGConfig(batch_size=32, learning_starts=104, update_every=5, buffer_size=5000)
TASK, METHOD = "keep-straight", "ddpg"
EPISODES, EVERY, SEEDS = 60, 5, (0, 1, 2)

TRAIN = [
    sys.executable,
    "-m",
    "adrctl.cli",
    "train",
    "--env",
    TASK,
    "--method",
    METHOD,
    "--seeds",
    "0-2",
    "--episodes",
    str(EPISODES),
    "--workers",
    "2",
    "--checkpoint-every",
    str(EVERY),
    "--set",
    f"ddpg.batch_size={FAST.batch_size}",
    "--set",
    f"ddpg.learning_starts={FAST.learning_starts}",
    "--set",
    f"ddpg.update_every={FAST.update_every}",
    "--set",
    f"ddpg.buffer_size={FAST.buffer_size}",
    "--no-progress",
]


def _rows(directory: Path) -> list[dict[str, str]]:
    path = directory / "progress.csv"
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _results(directory: Path) -> list[tuple[str, ...]]:
    """Every column but wall_time, as written."""
    return [tuple(r[c] for c in CSV_COLUMNS if c != "wall_time") for r in _rows(directory)]


def _state(directory: Path) -> dict[str, torch.Tensor]:
    """Networks, optimiser moments, replay buffer and RNG of the final checkpoint."""
    agent = read_checkpoint(directory / "checkpoint.pt").learner["agent"]
    out = {
        f"{net}.{k}": v
        for net in ("actor", "critic", "actor_target", "critic_target")
        for k, v in agent[net].items()
    }
    for opt in ("actor_optimizer", "critic_optimizer"):
        for k, st in agent[opt]["state"].items():
            out[f"{opt}.{k}.exp_avg"] = st["exp_avg"]
    for name in ("obs", "actions", "rewards", "next_obs", "dones"):
        out[f"buffer.{name}"] = agent["buffer"][name]
    out["torch_rng"] = agent["torch_rng"]
    return out


def _assert_same_runs(out: Path, reference: Path) -> None:
    for seed in SEEDS:
        a, b = run_dir(out, TASK, METHOD, seed), run_dir(reference, TASK, METHOD, seed)
        assert len(_results(a)) == EPISODES
        assert _results(a) == _results(b), seed
        sa, sb = _state(a), _state(b)
        assert sa.keys() == sb.keys()
        for key in sa:
            assert torch.equal(sa[key], sb[key]), (seed, key)


def _children(pid: int) -> set[int]:
    """Live descendants of `pid` (from /proc; zombies count as dead)."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        if fields[0] != "Z":
            parents[int(entry.name)] = int(fields[1])
    found, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, pp in parents.items() if pp in frontier} - found
        found |= frontier
    return found


def _alive(pids: set[int]) -> set[int]:
    alive = set()
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            continue
        if state[state.rindex(")") + 2] != "Z":
            alive.add(pid)
    return alive


def _unlocked(directory: Path) -> bool:
    try:
        check_unlocked(directory)
    except RunLockedError:
        return False
    return True


def _wait_until(condition, what: str, timeout: float = 120.0) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"gave up waiting for {what}")
        time.sleep(0.05)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same runs uninterrupted, here, one after the other (one torch thread, as workers)."""
    out = tmp_path_factory.mktemp("reference")
    torch.set_num_threads(1)
    run_many(
        TASK,
        METHOD,
        SEEDS,
        EPISODES,
        out,
        workers=1,
        checkpoint_every=EVERY,
        config=FAST,
        progress=False,
    )
    return out


def _train_and_interrupt(out: Path, send) -> tuple[subprocess.Popen[str], str, set[int]]:  # type: ignore[no-untyped-def]
    """Start the runs, wait until seed 0 trains, `send(proc)` a signal; (proc, stderr, workers)."""
    proc = subprocess.Popen(
        [*TRAIN, "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    first = run_dir(out, TASK, METHOD, 0)
    try:
        _wait_until(lambda: len(_rows(first)) >= EVERY + 5 or proc.poll() is not None, "rows")
        assert proc.poll() is None, "the runs finished before they could be interrupted"
        workers = _children(proc.pid)
        send(proc)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert len(_rows(first)) < EPISODES
    return proc, stderr, workers


def _resume_to_the_reference(out: Path, reference: Path) -> None:
    resumed = subprocess.run(
        [*TRAIN, "--out", str(out), "--resume"], capture_output=True, text=True, check=False
    )
    assert resumed.returncode == 0, resumed.stderr
    _assert_same_runs(out, reference)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc (Linux)")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_killing_the_parent_alone_leaves_no_worker_and_resumes_bit_for_bit(
    tmp_path: Path, reference: Path, sig: signal.Signals
) -> None:
    out = tmp_path / "runs"
    # the parent alone, as `timeout` or `docker stop` do
    proc, stderr, workers = _train_and_interrupt(out, lambda p: p.send_signal(sig))
    assert len(workers) >= 2  # two pool workers (and multiprocessing's resource tracker)
    _wait_until(lambda: not _alive(workers), f"workers {sorted(_alive(workers))} to exit")
    for seed in SEEDS:  # and with them their locks
        _wait_until(lambda s=seed: _unlocked(run_dir(out, TASK, METHOD, s)), "the locks")

    if sig == signal.SIGKILL:
        assert proc.returncode == -signal.SIGKILL
    else:  # a clean stop: one line, exit 128 + 15, every started run at a fresh checkpoint
        assert proc.returncode == 128 + signal.SIGTERM
        lines = stderr.strip().splitlines()
        assert lines == [
            "adrctl train: interrupted by SIGTERM; every run stopped at a checkpoint, "
            "continue with --resume"
        ]
        for seed in SEEDS:
            d = run_dir(out, TASK, METHOD, seed)
            if (d / "checkpoint.pt").exists():
                assert read_checkpoint(d / "checkpoint.pt").episodes == len(_rows(d))
    _resume_to_the_reference(out, reference)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc (Linux)")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_a_signal_to_one_worker_stops_the_pool_in_one_line_and_resumes_bit_for_bit(
    tmp_path: Path, reference: Path, sig: signal.Signals
) -> None:
    # The lock message names the worker that writes a run ("stop it"). A SIGTERM to it made
    # it fail every later run at once (RunInterrupted(15) in 7 of 8 runs, exit 1); a SIGKILL
    # printed a BrokenProcessPool per run. Now: the pool stops, one line, and --resume.
    out = tmp_path / "runs"
    first = run_dir(out, TASK, METHOD, 0)

    def to_the_worker(proc: subprocess.Popen[str]) -> None:
        worker = int((first / "run.lock").read_text())  # the PID the lock message names
        assert worker != proc.pid and worker in _children(proc.pid)
        os.kill(worker, sig)

    proc, stderr, _ = _train_and_interrupt(out, to_the_worker)
    lines = stderr.strip().splitlines()
    if sig == signal.SIGKILL:  # multiprocessing's own tracker may add its leak warning
        lines = [ln for ln in lines if "resource_tracker" not in ln]
    assert len(lines) == 1, stderr
    if sig == signal.SIGTERM:  # as a SIGTERM to the parent: every run at a checkpoint
        assert proc.returncode == 128 + signal.SIGTERM
        assert lines[0] == (
            "adrctl train: interrupted by SIGTERM; every run stopped at a checkpoint, "
            "continue with --resume"
        )
    else:
        assert proc.returncode == 1
        assert "a worker process died" in lines[0] and "continue with --resume" in lines[0]
    for seed in SEEDS:
        _wait_until(lambda s=seed: _unlocked(run_dir(out, TASK, METHOD, s)), "the locks")
    _resume_to_the_reference(out, reference)


# ---------------------------------------------------------------- in-process signals


def _run(out: Path, episodes: int, **kwargs) -> Path:  # type: ignore[no-untyped-def]
    return run_experiment(
        TASK,
        METHOD,
        5,
        episodes,
        out,
        checkpoint_every=EVERY,
        config=FAST,
        progress=False,
        **kwargs,
    )


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_the_run_after_its_episode_at_a_checkpoint(
    tmp_path: Path, sig: signal.Signals
) -> None:
    before = signal.getsignal(sig)

    def send(episode: int, stats: object) -> None:
        if episode == 2:
            os.kill(os.getpid(), sig)

    with pytest.raises(RunInterrupted) as info:
        _run(tmp_path / "stopped", 12, on_episode=send)
    assert info.value.signum == sig and "continue with --resume" in str(info.value)
    assert signal.getsignal(sig) == before  # the handlers are put back
    d = run_dir(tmp_path / "stopped", TASK, METHOD, 5)
    # The signal came during episode 2's report; episode 3 was the next to end.
    assert read_checkpoint(d / "checkpoint.pt").episodes == len(_rows(d)) == 4

    _run(tmp_path / "stopped", 12, resume=True)
    whole = _run(tmp_path / "whole", 12)
    assert _results(d) == _results(whole)
    sa, sb = _state(d), _state(whole)
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


# --------------------------------------------------------------------------- locks

_HOLDER = textwrap.dedent(
    """
    import sys, time
    from adrctl.rl._procs import run_lock
    with run_lock(sys.argv[1]):
        print("locked", flush=True)
        time.sleep(120)
    """
)


@pytest.fixture
def held(tmp_path: Path) -> Iterator[tuple[Path, int]]:
    """A run folder whose lock another live process holds: (out dir, its PID)."""
    out = tmp_path / "runs"
    _run(out, 2)
    proc = subprocess.Popen(
        [sys.executable, "-c", _HOLDER, str(run_dir(out, TASK, METHOD, 5))],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline() == "locked\n"
        yield out, proc.pid
    finally:
        proc.kill()
        proc.wait()


def test_a_second_writer_is_refused_naming_the_holders_pid(held: tuple[Path, int]) -> None:
    out, pid = held
    before = _rows(run_dir(out, TASK, METHOD, 5))
    with pytest.raises(RunLockedError, match=rf"another process \(PID {pid}\) is writing"):
        _run(out, 4, resume=True)
    with pytest.raises(RunLockedError, match=rf"PID {pid}"):  # checked before any worker
        run_many(TASK, METHOD, [4, 5], 4, out, resume=True, workers=2, config=FAST, progress=False)
    assert not run_dir(out, TASK, METHOD, 4).joinpath("progress.csv").exists()
    assert _rows(run_dir(out, TASK, METHOD, 5)) == before


def test_the_cli_refuses_a_locked_run_in_one_line_with_exit_2(held: tuple[Path, int]) -> None:
    out, pid = held
    argv = [*TRAIN[:4], "--env", TASK, "--method", METHOD, "--seeds", "5", "--episodes", "4"]
    done = subprocess.run(
        [*argv, "--out", str(out), "--resume", "--no-progress"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and f"(PID {pid}) is writing this run" in lines[0], done.stderr


def test_the_lock_is_free_again_when_its_holder_dies(held: tuple[Path, int]) -> None:
    out, pid = held
    os.kill(pid, signal.SIGKILL)
    directory = run_dir(out, TASK, METHOD, 5)

    # the kernel drops a dead process's flock shortly after it exits
    _wait_until(lambda: _unlocked(directory), "the lock to be released")
    _run(out, 4, resume=True)
    assert len(_rows(run_dir(out, TASK, METHOD, 5))) == 4


_FAILING_ENV = textwrap.dedent(
    """
    import gymnasium as gym
    import numpy as np


    class Failing(gym.Env):
        '''A 1-D point whose run seeded with 1 fails at its first reset.'''

        observation_space = gym.spaces.Box(-10.0, 10.0, (2,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            if seed == 1:
                raise RuntimeError("Failing: simulated failure")
            self.x, self.t = 0.0, 0
            return np.array([self.x, 0.0], np.float32), {}

        def step(self, a):
            self.x += 0.1 * float(a[0])
            self.t += 1
            obs = np.array([self.x, self.t / 5], np.float32)
            return obs, -abs(self.x), False, self.t >= 5, {}


    gym.register("Failing-v0", entry_point="failing_env:Failing")
    """
)


@pytest.mark.parametrize("workers", [1, 2])
def test_a_failing_run_leaves_the_others_to_finish_with_any_number_of_workers(
    tmp_path: Path, workers: int
) -> None:
    # With one worker the first failure ended the command (exit 2 for some errors, the later
    # runs never ran); now both counts of workers finish the other runs, name the failed
    # one in one line (exit 1) and print the summary of the runs that completed.
    (tmp_path / "failing_env.py").write_text(_FAILING_ENV)
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    out = tmp_path / "runs"
    argv = [
        sys.executable, "-m", "adrctl.cli", "train", "--import", "failing_env", "--env",
        "Failing-v0", "--method", "ddpg", "--seeds", "0-2", "--episodes", "3", "--workers",
        str(workers), "--no-progress", "--out", str(out),
    ]  # fmt: skip
    done = subprocess.run(argv, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert done.returncode == 1, done.stderr
    lines = [ln for ln in done.stderr.strip().splitlines() if "Warning" not in ln]
    assert len(lines) == 1, done.stderr
    assert "1 of 3 runs failed: Failing-v0/ddpg/seed1: RuntimeError: Failing: simulated" in lines[0]
    for seed in (0, 2):
        assert len(_rows(run_dir(out, "Failing-v0", "ddpg", seed))) == 3
    rows = [ln for ln in done.stdout.splitlines() if ln.startswith("| Failing-v0 | ddpg |")]
    assert [int(r.split("|")[3]) for r in rows] == [0, 2]  # the summary of the finished runs


def test_a_second_signal_stops_at_once_with_its_own_exit_status_and_resume_advice() -> None:
    # it was a bare KeyboardInterrupt: exit 130 "interrupted" even for a second SIGTERM
    from adrctl.commands import exit_status, report_error
    from adrctl.rl._procs import stop_on_signals, stop_requested

    with pytest.raises(RunInterrupted) as info, stop_on_signals():
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop_requested() == signal.SIGTERM  # the first: a request, no exception
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(1.0)  # the handler raises here
    exc = info.value
    assert (exc.signum, exc.at_once, exit_status(exc)) == (signal.SIGTERM, True, 143)
    assert "second SIGTERM; continue with --resume" in str(exc)
    assert report_error("train", exc) == 143
    assert stop_requested() == 0  # the handlers are restored, the request cleared


def test_a_lock_file_that_is_a_symlink_or_a_fifo_is_refused_and_its_target_kept(
    tmp_path: Path,
) -> None:
    # os.open followed the link, and the lock's ftruncate emptied the target, even when the
    # command was then refused; a FIFO gave "[Errno 22] Invalid argument" naming no file
    from adrctl.rl._procs import run_lock

    folder = tmp_path / "run"
    folder.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("important")
    (folder / "run.lock").symlink_to(victim)
    for call in (lambda: run_lock(folder).__enter__(), lambda: check_unlocked(folder)):
        with pytest.raises(
            FileExistsError, match=r"run\.lock: expected the run's lock file, found a symlink"
        ):
            call()
    assert victim.read_text() == "important"
    (folder / "run.lock").unlink()
    os.mkfifo(folder / "run.lock")
    for call in (lambda: run_lock(folder).__enter__(), lambda: check_unlocked(folder)):
        with pytest.raises(FileExistsError, match="found a special file"):
            call()
    (folder / "run.lock").unlink()
    with run_lock(folder):  # a regular lock file is made anew
        assert (folder / "run.lock").read_text() == f"{os.getpid()}\n"
