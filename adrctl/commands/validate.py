"""`adrctl validate`: ADR against the equality-constrained LQR and the full KKT solve."""

from __future__ import annotations

import argparse

from adrctl.commands import check_int, json_text, reports_errors
from adrctl.errors import ConfigError
from adrctl.solvers.validate import INJECTIONS, MAX_SEEDS, MODELS, TASKS, validate


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the `adrctl validate` options to `parser`."""
    parser.add_argument(
        "--model",
        choices=MODELS,
        default="particle",
        help="system to validate on (default: %(default)s)",
    )
    parser.add_argument(
        "--task",
        choices=TASKS,
        default=None,
        help="constraint task, not for random or quadrotor (default: keep-straight)",
    )
    parser.add_argument(
        "--seeds", type=int, default=3, help="number of seeds (default: %(default)s)"
    )
    parser.add_argument("--seed", type=int, default=0, help="first seed (default: %(default)s)")
    parser.add_argument(
        "--inject-error",
        choices=INJECTIONS,
        default=None,
        help="feed KKT and ADR deliberately inconsistent data; validation must then fail",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")


@reports_errors("validate")
def command(args: argparse.Namespace) -> int:
    """Run `adrctl validate`: exit status 0 when all figures pass, 1 otherwise, 2 on bad input."""
    if args.task is not None and args.model in ("random", "quadrotor"):
        raise ConfigError(
            f"--task: not used with --model {args.model} (its constraints are its own), "
            f"got {args.task}"
        )
    if args.inject_error is not None and args.model == "quadrotor":
        raise ConfigError(
            "--inject-error: not available with --model quadrotor (validated against IPOPT), "
            f"got {args.inject_error}"
        )
    report = validate(
        model=args.model,
        task=args.task or "keep-straight",
        seeds=check_int("--seeds", args.seeds, 1, MAX_SEEDS),
        seed=check_int("--seed", args.seed, 0),
        inject_error=args.inject_error,
    )
    if args.json:
        print(json_text(report.to_dict()))
    else:
        print(report.table())
    return 0 if report.passed else 1
