"""`adrctl sweep`: a grid or sampled search over RunSpec fields on Ray Tune, then a summary."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import shlex
import sys
from pathlib import Path

from adrctl.commands import check_output_dir, json_text, report_error


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `adrctl sweep`."""
    parser.add_argument("file", type=Path, help="sweep file (TOML: [base], [grid], [sample])")
    parser.add_argument("--out", default=None, help="sweep folder (default: sweeps/<file name>)")
    parser.add_argument(
        "--address",
        default=None,
        help="Ray cluster to join: auto, ray://host:port or host:port (default: start a local Ray)",
    )
    parser.add_argument(
        "--num-cpus", type=int, default=2, help="CPUs of the local Ray (default: %(default)s)"
    )
    parser.add_argument(
        "--resume", action="store_true", help="restore the interrupted sweep in --out"
    )
    parser.add_argument("--no-plot", action="store_true", help="skip sweep.png")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def command(args: argparse.Namespace) -> int:
    """Run `adrctl sweep`; print the per-config table. Exit 0 done, 1 incomplete, 2 bad input."""
    try:
        from adrctl.rl.sweep import check_ray_settings, load_sweep, run_sweep

        sweep = load_sweep(args.file)
        # run_sweep's own checks, first here so that the messages name the options
        check_ray_settings(sweep, args.address, args.num_cpus, ("--address", "--num-cpus"))
        out = check_output_dir(
            "--out", Path("sweeps") / args.file.stem if args.out is None else args.out
        )
        with contextlib.redirect_stdout(sys.stderr):  # Tune's own lines: never in the table
            result = run_sweep(
                sweep,
                out,
                address=args.address,
                resume=args.resume,
                num_cpus=args.num_cpus,
                plot=not args.no_plot,
            )
    except ImportError as exc:  # Ray is an optional extra
        report_error("sweep", exc)
        return 2
    except (ValueError, OSError) as exc:
        report_error("sweep", exc)
        return 2
    if args.json:
        print(json_text([dataclasses.asdict(c) for c in result.configs], indent=2))
    else:
        print(result.summary_path.read_text(), end="")
        extra = f"; figure: {result.figure}" if result.figure else ""
        print(f"\nsweep in {result.out_dir}; table: {result.summary_path}{extra}")
    if not result.complete:
        again = f" --out {shlex.quote(str(args.out))}" if args.out is not None else ""
        failed = (
            f"{len(result.errors)} trials failed ({result.errors[0]}); " if result.errors else ""
        )
        report_error(
            "sweep",
            RuntimeError(
                f"incomplete: {failed}continue with: adrctl sweep {args.file}{again} --resume"
            ),
        )
        return 1
    return 0
