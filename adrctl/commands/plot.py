"""`adrctl plot`: learning curves of runs (Figs. 5 and 6 of the paper)."""

from __future__ import annotations

import argparse
from pathlib import Path

from adrctl.commands import report_error
from adrctl.rl.plots import plot_runs


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `adrctl plot`."""
    parser.add_argument("runs", help="directory of runs (as written by adrctl train)")
    parser.add_argument("-o", "--output", default="fig.png", help="PNG file (default %(default)s)")
    parser.add_argument("--task", default=None, help="plot only this task (default: all)")
    parser.add_argument(
        "--smooth",
        type=int,
        default=None,
        help="moving-average window in episodes (default: 1/50 of the longest run)",
    )


def command(args: argparse.Namespace) -> int:
    """Run `adrctl plot`; print the path written. Returns the exit code."""
    if Path(args.output).suffix.lower() != ".png":
        report_error("plot", ValueError(f"-o/--output: expected a .png file, got {args.output}"))
        return 2
    try:
        out = plot_runs(args.runs, args.output, task=args.task, smooth=args.smooth)
    except (ValueError, OSError) as exc:  # bad input: a missing directory, task or window
        report_error("plot", exc)
        return 2
    print(out)
    return 0
