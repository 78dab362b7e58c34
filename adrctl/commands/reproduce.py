"""`adrctl reproduce`: rerun the paper's experiments and print the table of its claims."""

from __future__ import annotations

import argparse
from dataclasses import asdict

from adrctl.commands import check_int, check_output_dir, json_text, reports_errors
from adrctl.rl.experiment import VARIANTS
from adrctl.rl.reproduce import reproduce


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `adrctl reproduce`."""
    parser.add_argument(
        "--quick", action="store_true", help="short runs: 3 seeds x 3000 episodes per run"
    )
    parser.add_argument(
        "--out", default=None, help="output directory (default: runs/reproduce[-quick])"
    )
    parser.add_argument(
        "--workers", type=int, default=2, help="parallel processes (default: %(default)s)"
    )
    parser.add_argument("--resume", action="store_true", help="continue or reuse runs in --out")
    parser.add_argument(
        "--variant",
        choices=VARIANTS,
        default="openai",
        help="particle physics (default: %(default)s)",
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--json", action="store_true", help="print the claims as JSON")


@reports_errors("reproduce")
def command(args: argparse.Namespace) -> int:
    """Run `adrctl reproduce`; print the claims table and the elapsed time."""
    default = "runs/reproduce-quick" if args.quick else "runs/reproduce"
    out = default if args.out is None else args.out
    check_int("--workers", args.workers, 1)  # before --out is made
    check_output_dir("--out", out)
    report = reproduce(
        out,
        quick=args.quick,
        workers=args.workers,
        resume=args.resume,
        progress=not args.no_progress,
        variant=args.variant,
    )
    if args.json:
        print(
            json_text(
                {
                    "claims": [asdict(c) for c in report.claims],
                    "runs": [asdict(s) for s in report.summaries],
                    "table": str(report.table_path),
                    "figures": [str(p) for p in report.figures],
                    "elapsed": report.elapsed,
                },
                indent=2,
            )
        )
    else:
        print(report.markdown)
        print(f"table: {report.table_path}; figures: {', '.join(map(str, report.figures))}")
        print(f"elapsed: {report.elapsed:.1f} s")
    return 0
