"""The `adrctl` command: a thin layer over the library; every command is also a Python call.

Each subcommand lives in its own module of `adrctl.commands` (with `add_arguments(parser)`
and `command(args) -> int`), imported only when that subcommand runs, so `adrctl --help`
and `adrctl validate` never load torch.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from typing import NoReturn

# name: (module with add_arguments and command, help line)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("adrctl.commands.demo", "end-to-end run: model, plan, validation, training, plot"),
    "validate": ("adrctl.commands.validate", "compare ADR with constrained LQR and KKT"),
    "train": ("adrctl.commands.train", "train a method on a task or your own env"),
    "plot": ("adrctl.commands.plot", "plot learning curves of runs (Figs. 5, 6)"),
    "reproduce": ("adrctl.commands.reproduce", "rerun the paper's experiments, table of claims"),
    "sweep": ("adrctl.commands.sweep", "grid or sampled search of run specs on Ray Tune"),
    "bench": ("adrctl.commands.bench", "speed of ADR against the alternatives, as ratios"),
}


class _OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (with a pointer to --help), exit 2."""

    def error(self, message: str) -> NoReturn:
        """Print ``PROG: error: MESSAGE (see PROG --help)`` on stderr and exit with 2."""
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; only the `selected` subcommand's module is imported."""
    from adrctl import __version__

    parser = _OneLineParser(
        prog="adrctl",
        description="Action Decomposition Regular: safe RL under equality constraints.",
    )
    parser.add_argument("--version", action="version", version=f"adrctl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_text, description=help_text)
        if name == selected:
            importlib.import_module(module).add_arguments(sp)
    return parser


def _modules_from_cwd() -> None:
    """Let `module:EnvId` and `--import` find a module of the current folder.

    As `python -m` does; a console script has its own folder on `sys.path`, not the current
    one. The folder is appended, so it never shadows an installed package; spawned workers get the
    same `sys.path`, and so do Ray's workers (Ray passes them the driver's).
    """
    here = os.getcwd()
    if "" not in sys.path and here not in sys.path:
        sys.path.append(here)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the `adrctl` command line; returns the exit status.

    Errors are one line on stderr with the exit status of `adrctl.commands.exit_status`
    (2 for bad input, 1 for failed runs or a full disk, 130 for Ctrl-C, 143 for SIGTERM);
    only unexpected exceptions (bugs) show a traceback.
    """
    from adrctl._warnings import one_line_warnings
    from adrctl.commands import exit_status, report_error, sigterm_interrupts

    _modules_from_cwd()
    args_in = list(sys.argv[1:] if argv is None else argv)
    selected = next((a for a in args_in if not a.startswith("-")), None)
    name = selected if selected in COMMANDS else None
    try:
        with sigterm_interrupts(), one_line_warnings(f"adrctl {name}" if name else "adrctl"):
            parser = build_parser(name)
            args = parser.parse_args(args_in)
            module, _help = COMMANDS[args.command]
            return int(importlib.import_module(module).command(args) or 0)
    except (Exception, KeyboardInterrupt) as exc:
        if exit_status(exc) is None:
            raise
        return report_error(name or "", exc)


if __name__ == "__main__":
    sys.exit(main())
