"""Warnings as one line for the command line: ``adrctl train: NoUpdatesWarning: ...``.

Python's default format adds the file, the line number and the source line of the code that
warned, which on a terminal reads like part of a traceback. The command line replaces
`warnings.formatwarning` while a command runs (and in its pool workers); `warnings`' filters
and recording (`catch_warnings(record=True)`, `pytest.warns`) are untouched.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator
from typing import Any

_PREFIX: list[str] = []  # the prefix in use (empty: Python's own format)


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
    install(text)
    try:
        yield
    finally:
        _PREFIX.pop()
        warnings.formatwarning = old


def _format(
    message: Warning | str, category: type[Warning], filename: str, lineno: int, line: Any = None
) -> str:
    text = " ".join(str(message).split())
    return f"{prefix() or 'adrctl'}: {category.__name__}: {text}\n"


__all__ = ["install", "one_line_warnings", "prefix"]
