"""`adrctl train`: run every (task, method, seed) and print one summary row per run."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path

from adrctl.commands import report_error
from adrctl.rl.experiment import (
    DEFAULT_CHECKPOINT_EVERY,
    METHODS,
    TASKS,
    VARIANTS,
    check_method,
    env_id,
    parse_seeds,
    run_many,
)
from adrctl.rl.runs import find_runs, run_dir, summarize, summary_table


def _split_list(values: Sequence[str] | None, check: Callable[[str], object]) -> list[str]:
    """Items of repeatable, comma-separated options, each passed to `check`, in order."""
    out: list[str] = []
    for value in values or []:
        for item in value.split(","):
            item = item.strip()
            if item and item not in out:
                check(item)
                out.append(item)
    return out


def _seeds_type(text: str) -> list[int]:
    try:
        return parse_seeds(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `adrctl train`."""
    parser.add_argument(
        "--task",
        action="append",
        required=True,
        help=f"task ({' | '.join(TASKS)}); repeatable or a comma list",
    )
    parser.add_argument(
        "--method",
        action="append",
        required=True,
        help=f"method ({' | '.join(METHODS)}); repeatable or a comma list",
    )
    parser.add_argument(
        "--seeds", type=_seeds_type, default=[0], help="seeds, e.g. 0-4 or 0,2,5-7 (default 0)"
    )
    parser.add_argument("--episodes", type=int, required=True, help="episodes per run")
    parser.add_argument("--out", default="runs", help="output directory (default %(default)s)")
    parser.add_argument("--resume", action="store_true", help="continue from the checkpoints")
    parser.add_argument(
        "--workers", type=int, default=2, help="parallel processes (default %(default)s)"
    )
    parser.add_argument(
        "--variant",
        choices=VARIANTS,
        default="openai",
        help="particle physics (default %(default)s)",
    )
    parser.add_argument(
        "--checkpoint-every",
        type=int,
        default=DEFAULT_CHECKPOINT_EVERY,
        help="episodes between checkpoints (default %(default)s)",
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def command(args: argparse.Namespace) -> int:
    """Run `adrctl train`; print one summary row per run. Returns the exit code."""
    try:
        tasks = _split_list(args.task, env_id)
        methods = _split_list(args.method, check_method)
        dirs = run_many(
            tasks,
            methods,
            args.seeds,
            args.episodes,
            args.out,
            workers=args.workers,
            resume=args.resume,
            checkpoint_every=args.checkpoint_every,
            variant=args.variant,
            progress=not args.no_progress,
        )
    except (ValueError, OSError) as exc:  # bad input (values, --out): nothing ran
        report_error("train", exc)
        return 2
    except RuntimeError as exc:  # some runs failed; the others are complete
        report_error("train", exc)
        return 1
    wanted = {str(d) for d in dirs}
    summaries = [
        summarize(log)
        for log in find_runs(args.out)
        if str(run_dir(args.out, log.task, log.method, log.seed)) in wanted
    ]
    if args.json:
        print(json.dumps([asdict(s) for s in summaries], indent=2))
    else:
        print(summary_table(summaries))
        print(f"\nruns in {Path(args.out)}; plot them with: adrctl plot {args.out} -o fig.png")
    return 0
