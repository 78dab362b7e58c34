"""`adrctl plot`: learning curves of runs (Figs. 5 and 6 of the paper), one line per setup."""

from __future__ import annotations

import argparse

from adrctl.commands import option_names, reports_errors
from adrctl.rl.plots import FORMATS, plot_runs


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `adrctl plot`."""
    parser.add_argument("runs", help="directory of runs (as written by adrctl train or sweep)")
    parser.add_argument(
        "-o",
        "--output",
        default="fig.png",
        help=f"output file, {' '.join(FORMATS)} (default: %(default)s)",
    )
    parser.add_argument("--task", default=None, help="plot only this task (default: all)")
    parser.add_argument(
        "--smooth",
        type=int,
        default=None,
        help="moving-average window in episodes (default: 1/50 of the longest run)",
    )
    parser.add_argument(
        "--reward-scale",
        choices=("auto", "linear", "symlog"),
        default="auto",
        help="reward axis; auto: symlog when one curve would hide another (default: %(default)s)",
    )


@reports_errors("plot")
def command(args: argparse.Namespace) -> int:
    """Run `adrctl plot`; print the path written. Returns the exit code (2: bad input)."""
    names = {"runs_dir": "runs", "out": "-o/--output", "smooth": "--smooth", "task": "--task"}
    with option_names(names | {"reward_scale": "--reward-scale"}):
        out = plot_runs(
            args.runs,
            args.output,
            task=args.task,
            smooth=args.smooth,
            reward_scale=getattr(args, "reward_scale", "auto"),
        )
    print(out)
    return 0
