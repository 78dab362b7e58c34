"""Point the process's stdout file descriptor elsewhere for a while (C libraries print there)."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator


@contextlib.contextmanager
def stdout_fd_to(target: int | str) -> Iterator[None]:
    """For the block, send what is written to stdout's file descriptor to `target`.

    `target` is a file descriptor (2: stderr) or a path opened for writing (`os.devnull`).
    C code (IPOPT's banner, osqp's "Polishing not needed") writes to the descriptor, past
    `sys.stdout`. Without a real descriptor (stdout captured in memory) nothing changes.
    """
    sys.stdout.flush()
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        yield
        return
    saved = os.dup(fd)
    opened = os.open(target, os.O_WRONLY) if isinstance(target, str) else None
    source = target if opened is None else opened
    try:
        os.dup2(int(source), fd)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, fd)
        os.close(saved)
        if opened is not None:
            os.close(opened)


__all__ = ["stdout_fd_to"]
