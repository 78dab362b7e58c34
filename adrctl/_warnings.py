"""Warnings as one line for the command line: ``adrctl train: NoUpdatesWarning: ...``.

Python's default format adds the file, the line number and the source line of the code that
warned, which on a terminal reads like part of a traceback. The command line replaces
`warnings.formatwarning` while a command runs (and in its pool workers); `warnings`' filters
and recording (`catch_warnings(record=True)`, `pytest.warns`) are untouched.

A category that repeats (a `ConstraintMissWarning` per episode of a long run) prints its
first `LIMIT` warnings in a process, then one line saying that the rest are not shown: a
reproduction run would otherwise print thousands of them. The run logs keep the numbers.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator
from typing import Any

_PREFIX: list[str] = []  # the prefix in use (empty: Python's own format)

#: Warnings of one category printed per process before the rest are not shown.
LIMIT = 10

_SHOWN: dict[str, int] = {}  # per category name: warnings formatted so far


def prefix() -> str | None:
    """The prefix of one-line warnings in this process, None when they are off."""
    return _PREFIX[-1] if _PREFIX else None


def install(text: str) -> None:
    """Format every later warning of this process as one line after `text` (pool workers)."""
    _PREFIX.append(text)
    warnings.formatwarning = _format


@contextlib.contextmanager
def one_line_warnings(text: str) -> Iterator[None]:
    """While the block runs, warnings print as ``TEXT: Category: message``."""
    old = warnings.formatwarning
    counts = dict(_SHOWN)
    _SHOWN.clear()
    install(text)
    try:
        yield
    finally:
        _PREFIX.pop()
        warnings.formatwarning = old
        _SHOWN.clear()
        _SHOWN.update(counts)


def _format(
    message: Warning | str, category: type[Warning], filename: str, lineno: int, line: Any = None
) -> str:
    name = category.__name__
    shown = _SHOWN[name] = _SHOWN.get(name, 0) + 1
    head = f"{prefix() or 'adrctl'}: {name}: "
    if shown > LIMIT + 1:
        return ""  # `showwarning` then writes nothing
    if shown == LIMIT + 1:
        return f"{head}further {name}s of this process are not shown ({LIMIT} were)\n"
    return head + " ".join(str(message).split()) + "\n"


__all__ = ["LIMIT", "install", "one_line_warnings", "prefix"]
