"""`adrctl train`: run every (env, method, seed) of a spec and print one summary row per run.

Options given on the command line override the `--config` file; without a file, `--env`
and `--method` are needed. Several envs or methods (repeated, or comma lists) give one
spec per pair.
"""

from __future__ import annotations

import argparse
import shlex
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from adrctl.commands import check_int, check_output_dir, json_text, option_names, reports_errors
from adrctl.errors import ConfigError
from adrctl.rl.experiment import RunsFailedError, RunSpec, run_specs
from adrctl.rl.methods import METHODS, TABLES, get_method, uses_table
from adrctl.rl.runs import read_run, summarize, summary_table
from adrctl.rl.spec import (
    DEFAULT_CHECKPOINT_EVERY,
    TASKS,
    VARIANTS,
    load_spec,
    parse_seeds,
    toml_value,
)


def _split(values: Sequence[str] | None) -> list[str]:
    """Items of repeatable, comma-separated options, in order, without repeats."""
    out: list[str] = []
    for value in values or []:
        for item in value.split(","):
            item = item.strip()
            if item and item not in out:
                out.append(item)
    return out


def _seeds_type(text: str) -> list[int]:
    try:
        return parse_seeds(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def parse_option(text: str) -> tuple[str, Any]:
    """Parse "key=value"; the value is read as TOML (true, 1e-3, "text", [1, 2]), else text."""
    key, eq, value = text.partition("=")
    if not eq or not key.strip():
        raise argparse.ArgumentTypeError(f"expected key=value, got {text!r}")
    return key.strip(), toml_value(value)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `adrctl train`."""
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        help="run spec file (TOML, or JSON); the options below override it (default: none)",
    )
    parser.add_argument(
        "--env",
        "--task",
        dest="env",
        action="append",
        default=None,
        help=f"env: {' | '.join(TASKS)}, a gymnasium id or module:EnvId; repeatable or a "
        "comma list (required without --config)",
    )
    parser.add_argument(
        "--method",
        action="append",
        default=None,
        help=f"method: {' | '.join(METHODS)}; repeatable or a comma list "
        "(required without --config)",
    )
    parser.add_argument(
        "--import",
        dest="imports",
        action="append",
        default=None,
        metavar="MODULE",
        help="module to import in every worker first (registers envs or methods); repeatable",
    )
    parser.add_argument(
        "--seeds",
        type=_seeds_type,
        default=None,
        help="seeds, e.g. 0-4 or 0,2,5-7 (default: the config's, else 0)",
    )
    parser.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="episodes per run (required without --config)",
    )
    parser.add_argument(
        "--safety-option",
        type=parse_option,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="ADRSafetyWrapper option, e.g. lookahead=false; repeatable (default: none)",
    )
    parser.add_argument(
        "--set",
        type=parse_option,
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="any RunSpec field, dotted for tables: ddpg.batch_size=64, sb3.learning_rate=1e-3",
    )
    parser.add_argument("--out", default="runs", help="output directory (default: %(default)s)")
    parser.add_argument("--resume", action="store_true", help="continue from the checkpoints")
    parser.add_argument(
        "--workers", type=int, default=2, help="parallel processes (default: %(default)s)"
    )
    parser.add_argument(
        "--variant",
        choices=VARIANTS,
        default=None,
        help="particle physics of the built-in tasks (default: the config's, else openai)",
    )
    parser.add_argument(
        "--checkpoint-every",
        type=int,
        default=None,
        help=f"episodes between checkpoints (default: the config's, else "
        f"{DEFAULT_CHECKPOINT_EVERY})",
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def specs_from_args(args: argparse.Namespace) -> list[RunSpec]:
    """The run specs an `adrctl train` command line asks for."""
    overrides: dict[str, Any] = dict(args.set)
    for name in ("seeds", "episodes", "variant", "checkpoint_every"):
        value = getattr(args, name)
        if value is not None:
            overrides[name] = value
    if args.imports:
        overrides["imports"] = _split(args.imports)
    for key, value in args.safety_option:
        overrides[f"safety.{key}"] = value
    envs, methods = _split(args.env), _split(args.method)
    if args.config is not None:  # what the command line does not give, the file must
        on_line = {"env": envs, "method": methods, "episodes": args.episodes is not None}
        base = load_spec(args.config, required=[n for n, v in on_line.items() if not v])
    else:
        missing = [f"--{n}" for n, v in (("env", envs), ("method", methods)) if not v] + (
            ["--episodes"] if args.episodes is None else []
        )
        if missing:
            raise ValueError(f"expected {', '.join(missing)} (or --config FILE)")
        base = RunSpec(env=envs[0], method=methods[0])
    given = {n: "--" + n.replace("_", "-") for n in ("seeds", "episodes", "variant",
             "checkpoint_every") if getattr(args, n) is not None}  # fmt: skip
    with option_names(given):
        base = base.replace(**overrides) if overrides else base
    specs = [
        base.replace(env=e, method=m)
        for e in (envs or [base.env])
        for m in (methods or [base.method])
    ]
    if args.safety_option and not any(_has_safety(spec) for spec in specs):
        names = sorted({spec.method for spec in specs})
        raise ConfigError(
            f"--safety-option: the method(s) {', '.join(names)} run no safety layer (no ADR "
            "wrapper), so the options would be ignored; pick a method with +adr"
        )
    for key, _ in args.set:  # a table no method of the command uses would be ignored
        table = key.split(".", 1)[0]
        if table in TABLES and not any(uses_table(s, table) for s in specs):
            names = sorted({spec.method for spec in specs})
            raise ConfigError(
                f"--set {key}: the method(s) {', '.join(names)} do not use the [{table}] "
                "options, so the value would be ignored"
            )
    return specs


def _has_safety(spec: RunSpec) -> bool:
    """Whether the spec's method wraps the env in the ADR safety layer (its safety options)."""
    return get_method(spec.method, spec.imports).wrapper == "adr"


@reports_errors("train")
def command(args: argparse.Namespace) -> int:
    """Run `adrctl train`; print one summary row per run. Returns the exit code.

    Every option is checked, and every run's folder and checkpoint vetted, before any
    run starts (exit 2); 1 when a run failed (the others complete); 130/143 on Ctrl-C or
    SIGTERM, with every run stopped at a checkpoint for ``--resume``.
    """
    specs = specs_from_args(args)
    check_int("--workers", args.workers, 1)  # before --out is made
    check_output_dir("--out", args.out)
    try:
        dirs = run_specs(
            specs, args.out, workers=args.workers, resume=args.resume, progress=not args.no_progress
        )
    except RunsFailedError as exc:  # the runs that completed are summarised, then the error
        if exc.finished:
            _print_summary(args, exc.finished)
        raise
    _print_summary(args, dirs)
    return 0


def _print_summary(args: argparse.Namespace, dirs: list[Path]) -> None:
    """One summary row per run of `dirs` (this command's runs only, not others in --out)."""
    logs = [read_run(d) for d in dirs]
    summaries = [summarize(log) for log in logs if log is not None]
    if args.json:
        print(json_text([asdict(s) for s in summaries], indent=2))
    else:
        print(summary_table(summaries))
        hint = f"adrctl plot {shlex.quote(str(args.out))} -o fig.png"  # pasted into a shell
        print(f"\nruns in {Path(args.out)}; plot them with: {hint}")
