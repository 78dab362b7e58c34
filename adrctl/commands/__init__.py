"""The `adrctl` subcommands: argparse and printing only, one module per command.

Each module has `add_arguments(parser)` and `command(args) -> int` (the exit status) and
calls the library for everything else; `adrctl.cli` imports a module only when its command
runs, so `adrctl --help` loads neither torch nor gymnasium.

Errors are reported in one place: `report_error` prints one line and `exit_status` maps
the exception to the exit status (`adrctl.cli.main` uses both for every command, and
`reports_errors` lets a command module's `command` return that status itself):

====  ===========================================================================
0     success
1     a run failed or a check failed; a full disk or an I/O error (`OSError` ENOSPC, EIO)
2     bad input: `AdrctlError` (options, refused checkpoints, locked run folders),
      `ValueError`, other `OSError` (missing or unwritable paths)
130   Ctrl-C (SIGINT); 143: SIGTERM (128 + the signal number)
====  ===========================================================================

Any other exception is a bug and keeps its traceback. Warnings print as one line too,
``adrctl NAME: Category: message`` (`adrctl._warnings`, installed by `adrctl.cli.main`).
"""

from __future__ import annotations

import contextlib
import errno
import functools
import json
import math
import os
import signal
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

from adrctl.errors import AdrctlError, ConfigError

_RUNTIME_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EROFS}

F = TypeVar("F", bound=Callable[..., int])


class Interrupted(KeyboardInterrupt):
    """A command stopped by a signal (`adrctl.cli.main` turns SIGTERM into this)."""

    def __init__(self, signum: int = signal.SIGINT) -> None:
        super().__init__(int(signum))
        self.signum = int(signum)

    def __str__(self) -> str:
        return f"interrupted by {signal.Signals(self.signum).name}"


@contextlib.contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """While the block runs (main thread only), SIGTERM raises `Interrupted` like Ctrl-C."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise Interrupted(signum)

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _chain(exc: BaseException) -> list[BaseException]:
    """`exc` and its causes and contexts, outermost first."""
    out: list[BaseException] = []
    current: BaseException | None = exc
    while current is not None and current not in out:
        out.append(current)
        current = current.__cause__ or current.__context__
    return out


def _disk_error(exc: BaseException) -> OSError | None:
    """The full-disk or I/O `OSError` behind `exc`, if any (none behind a `ConfigError`).

    A `ConfigError` already names the option and the path at fault (`check_output_dir`: a
    read-only `--out` is a bad option, exit 2, not a full disk).
    """
    if isinstance(exc, ConfigError):
        return None
    for e in _chain(exc):
        if isinstance(e, OSError) and e.errno in _RUNTIME_ERRNOS:
            return e
    return None


def exit_status(exc: BaseException) -> int | None:
    """The exit status for `exc` (see the module docstring); None for a bug (re-raise it)."""
    if isinstance(exc, KeyboardInterrupt):
        return 128 + int(getattr(exc, "signum", signal.SIGINT))
    if _disk_error(exc) is not None:
        return 1
    if isinstance(exc, AdrctlError | ValueError | OSError):
        return 2
    if isinstance(exc, RuntimeError):
        return 1
    return None


def _message(exc: BaseException) -> str:
    if isinstance(exc, KeyboardInterrupt):
        return str(exc) if getattr(exc, "signum", None) else "interrupted"
    disk = _disk_error(exc)
    if disk is not None:
        where = f" writing {disk.filename}" if disk.filename else ""
        advice = {
            errno.EROFS: "write to a writable place and run again",
            errno.EIO: "check the device and run again",
        }.get(disk.errno or 0, "free space and run again")
        return f"{os.strerror(disk.errno or 0).lower()}{where}; {advice}"
    text = " ".join(str(exc).split())
    # the library's advice in the command line's words
    text = text.replace("pass resume=True (--resume)", "pass --resume")
    return text or type(exc).__name__


def report_error(name: str, exc: BaseException) -> int:
    """Print `exc` as one line on stderr (``adrctl NAME: ...``); return its exit status."""
    prefix = f"adrctl {name}" if name else "adrctl"
    print(f"{prefix}: {_message(exc)}", file=sys.stderr)
    status = exit_status(exc)
    return 1 if status is None else status


def reports_errors(name: str) -> Callable[[F], F]:
    """Decorate a `command(args)`: expected errors become one line and their exit status."""

    def wrap(command: F) -> F:
        @functools.wraps(command)
        def run(*args: Any, **kwargs: Any) -> int:
            try:
                return command(*args, **kwargs)
            except (Exception, KeyboardInterrupt) as exc:
                if exit_status(exc) is None:
                    raise
                return report_error(name, exc)

        return run  # type: ignore[return-value]

    return wrap


@contextlib.contextmanager
def option_names(names: dict[str, str]) -> Iterator[None]:
    """Re-raise API errors that start with a parameter's name under its option's name.

    ``out: expected ...`` becomes ``-o/--output: expected ...``, the same exception type.
    """
    try:
        yield
    except (AdrctlError, ValueError, FileNotFoundError) as exc:
        text = str(exc)
        for name, option in names.items():
            if text.startswith(f"{name}: "):
                renamed = type(exc)(option + text[len(name) :])
                raise renamed.with_traceback(exc.__traceback__) from exc
        raise


def check_int(option: str, value: int, minimum: int, maximum: int | None = None) -> int:
    """`value` if it is at least `minimum` (and at most `maximum`), else a `ConfigError`."""
    if value < minimum:
        raise ConfigError(f"{option}: expected an integer >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ConfigError(f"{option}: expected an integer <= {maximum:,}, got {value}")
    return value


def check_output_dir(option: str, path: str | os.PathLike[str]) -> Path:
    """Create the output folder `path` and check that it takes files, before long work.

    Raises:
        ConfigError: naming `option`, when the folder cannot be made or written to.
    """
    if not str(path).strip():
        raise ConfigError(f"{option}: expected a folder, got an empty path {str(path)!r}")
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"{option}: expected a folder, got the file {str(folder)!r}")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise ConfigError(f"{option}: cannot write into {folder}: {reason}") from exc
    return folder


def json_text(value: Any, indent: int | None = None) -> str:
    """`value` as strict JSON: NaN and infinities become null (`json.dumps` writes NaN).

    A run with a NaN episode (an env that returned one) prints `"mean_return": null`, which
    every JSON parser reads.
    """

    def strict(v: Any) -> Any:
        if isinstance(v, float):
            return v if math.isfinite(v) else None
        if isinstance(v, dict):
            return {k: strict(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [strict(x) for x in v]
        return v

    return json.dumps(strict(value), indent=indent, allow_nan=False)


__all__ = [
    "Interrupted",
    "check_int",
    "check_output_dir",
    "exit_status",
    "json_text",
    "report_error",
    "reports_errors",
    "sigterm_interrupts",
]
