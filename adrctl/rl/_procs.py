"""Process hygiene of runs: workers that die with their parent, clean stops, run-folder locks.

- `die_with_parent` (in a pool worker): the kernel sends SIGKILL to the worker when its
  parent dies (``prctl(PR_SET_PDEATHSIG)`` on Linux, through ctypes), and a watchdog
  thread exits the worker when the pipe from its parent closes (every platform). A kill
  of the parent alone (``kill -9``, ``timeout``, ``docker stop``) leaves no worker behind.
- `stop_on_signals` (in the parent): the first SIGINT or SIGTERM asks every run to stop
  after its current episode, at a fresh checkpoint, so the stop is resumable; runs then
  raise `RunInterrupted`. A second signal raises `KeyboardInterrupt` at once (the last
  periodic checkpoint still resumes).
- `run_lock` (around every write to a run folder): an exclusive `fcntl.flock` on
  ``run.lock`` that records the holder's PID; a second writer gets `RunLockedError`.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import multiprocessing as mp
import multiprocessing.connection
import os
import signal
import stat
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from adrctl.errors import AdrctlError

if sys.platform != "win32":
    import fcntl

LOCK_NAME = "run.lock"
"""Name of the lock file inside a run folder."""

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


class RunLockedError(AdrctlError, RuntimeError):
    """A run folder is being written by another live process (its PID is in the message)."""


class RunInterrupted(KeyboardInterrupt):
    """Runs stopped on a signal, each at a checkpoint: ``--resume`` continues them exactly.

    With `at_once` (a second signal) they stopped where they were: ``--resume`` continues
    from each run's last periodic checkpoint, redoing the episodes after it.
    """

    def __init__(self, signum: int = signal.SIGINT, *, at_once: bool = False) -> None:
        super().__init__(int(signum))
        self.signum = int(signum)
        self.at_once = bool(at_once)

    def __str__(self) -> str:
        name = signal.Signals(self.signum).name
        if self.at_once:
            return (
                f"interrupted at once by a second {name}; continue with --resume (each run "
                "from its last checkpoint)"
            )
        return f"interrupted by {name}; every run stopped at a checkpoint, continue with --resume"


class _StopState:
    """The stop request of this process (a signal number, 0 for none)."""

    def __init__(self) -> None:
        self.signum = 0
        self.shared: Any = None  # a multiprocessing Value shared with the parent (workers)
        self.depth = 0


_STATE = _StopState()


def stop_requested() -> int:
    """The signal that asked this process's runs to stop, or 0."""
    if _STATE.signum:
        return _STATE.signum
    if _STATE.shared is not None:
        return int(_STATE.shared.value)
    return 0


@contextlib.contextmanager
def stop_on_signals(shared: Any = None) -> Iterator[None]:
    """Turn SIGINT and SIGTERM into a stop request while the block runs (main thread only).

    Args:
        shared: a ``multiprocessing.Value("i")`` that receives the signal number, so
            that pool workers see the request too.

    Nested uses keep the outer handlers; outside the main thread this does nothing.
    """
    if threading.current_thread() is not threading.main_thread() or _STATE.depth:
        _STATE.depth += 1
        try:
            yield
        finally:
            _STATE.depth -= 1
        return

    def handler(signum: int, frame: Any) -> None:
        if _STATE.signum:  # the second signal: stop now
            raise RunInterrupted(signum, at_once=True)
        _STATE.signum = signum
        if shared is not None:
            shared.value = signum

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    _STATE.depth = 1
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        _STATE.depth = 0
        _STATE.signum = 0


def die_with_parent(parent_pid: int, shared_stop: Any = None) -> None:
    """Make this (worker) process die with its parent; call first in the worker.

    Also ignores SIGINT (a Ctrl-C reaches the whole process group; the parent turns it
    into a stop request in `shared_stop`) and turns SIGTERM sent to the worker itself
    into a stop request of every run (through `shared_stop`, which the parent reads too):
    the whole pool stops at checkpoints, as on a SIGTERM to the parent.
    """
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)
    parent = mp.parent_process()
    sentinel = None if parent is None else parent.sentinel
    if sentinel is not None:
        threading.Thread(target=_exit_when_ready, args=(sentinel,), daemon=True).start()
    _STATE.shared = shared_stop
    _STATE.depth = 1  # the worker's handlers are these; `stop_on_signals` leaves them
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def on_term(signum: int, frame: Any) -> None:
        _STATE.signum = signum
        if shared_stop is not None and not shared_stop.value:
            shared_stop.value = signum

    signal.signal(signal.SIGTERM, on_term)


@contextlib.contextmanager
def children_ignore_sigint() -> Iterator[None]:
    """Start processes inside this block: they begin with SIGINT ignored (main thread only).

    An ignored signal stays ignored across ``exec``, and Python then installs no
    KeyboardInterrupt handler, so a Ctrl-C to the process group while a worker is still
    importing does not kill it; the parent alone decides how to stop.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def _exit_when_ready(sentinel: Any) -> None:
    multiprocessing.connection.wait([sentinel])  # ready: the parent's end of the pipe closed
    os._exit(1)


def _holder(path: Path) -> str:
    with contextlib.suppress(OSError, ValueError):
        pid = int(path.read_text().strip())
        return f"PID {pid}"
    return "a process that has not written its PID yet"


def _refused(directory: Path) -> RunLockedError:
    return RunLockedError(
        f"{directory}: another process ({_holder(directory / LOCK_NAME)}) is writing this "
        "run; wait for it to end or stop it, then resume"
    )


def _open_lock(path: Path, flags: int) -> int:
    """Open the lock file itself: never through a symlink, and only a regular file.

    A `run.lock` that is a symlink would have the lock's writes empty its target (even when
    the command is then refused), a FIFO or a device would block or fail without a name.

    Raises:
        FileExistsError: `path` is a symlink or not a regular file, naming it.
    """
    try:
        fd = os.open(path, flags | os.O_NOFOLLOW | os.O_NONBLOCK, 0o644)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise FileExistsError(
                f"{path}: expected the run's lock file, found a symlink; remove it (it is "
                "made anew)"
            ) from exc
        raise
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise FileExistsError(
            f"{path}: expected the run's lock file, found a special file; remove it (it is "
            "made anew)"
        )
    return fd


@contextlib.contextmanager
def run_lock(directory: str | os.PathLike[str]) -> Iterator[None]:
    """Hold the exclusive lock of a run folder (created if needed) while the block runs.

    Raises:
        RunLockedError: another live process holds it; the message names its PID.
    """
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise FileExistsError(f"{directory}: a file is where the run folder goes; move it away")
    directory.mkdir(parents=True, exist_ok=True)
    if sys.platform == "win32":  # no flock: runs are not locked there
        yield
        return
    fd = _open_lock(directory / LOCK_NAME, os.O_RDWR | os.O_CREAT)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            raise _refused(directory) from exc
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        try:
            yield
        finally:
            os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # releases the lock


def check_unlocked(directory: str | os.PathLike[str]) -> None:
    """Raise `RunLockedError` if a live process holds the run folder's lock (no lock kept)."""
    path = Path(directory) / LOCK_NAME
    if sys.platform == "win32" or not path.exists():
        return
    fd = _open_lock(path, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            raise _refused(Path(directory)) from exc
        fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


__all__ = [
    "LOCK_NAME",
    "RunInterrupted",
    "RunLockedError",
    "check_unlocked",
    "children_ignore_sigint",
    "die_with_parent",
    "run_lock",
    "stop_on_signals",
    "stop_requested",
]
