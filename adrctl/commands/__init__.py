"""The `adrctl` subcommands: argparse and printing only, one module per command.

Each module has `add_arguments(parser)` and `command(args) -> int` (the exit status) and
calls the library for everything else; `adrctl.cli` imports a module only when its command
runs, so `adrctl --help` loads neither torch nor gymnasium.
"""

from __future__ import annotations

import sys


def report_error(name: str, exc: BaseException) -> None:
    """Print `exc` as one line on stderr, prefixed with the command name (``adrctl NAME: ...``)."""
    print(f"adrctl {name}: {exc}", file=sys.stderr)


__all__ = ["report_error"]
