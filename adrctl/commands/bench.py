"""`adrctl bench`: options, the human tables and the JSON output of `adrctl.bench`."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from adrctl._stdout import stdout_fd_to
from adrctl.bench import BenchRun, Table, figure_names, run_benchmarks
from adrctl.bench.machine import describe
from adrctl.errors import AdrctlError, ConfigError


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        if v != 0 and (abs(v) >= 1e5 or abs(v) < 1e-3):
            return f"{v:.{digits - 1}e}"
        return f"{v:.{digits}g}"
    return str(v)


def _render(header: Sequence[str], rows: Sequence[Sequence[Any]], markdown: bool) -> list[str]:
    cells = [[str(h) for h in header]] + [[_fmt(c) for c in row] for row in rows]
    if markdown:
        lines = ["| " + " | ".join(cells[0]) + " |", "|" + "|".join("---" for _ in header) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in cells[1:]]
        return lines
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cells[0], widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in cells[1:]]
    return lines


def _table(table: Table, markdown: bool) -> list[str]:
    lines = [table.caption, ""] if table.caption else []
    return lines + _render(table.header, table.rows, markdown)


def format_summary(run: BenchRun, *, markdown: bool = True) -> str:
    """One compact table of the headline numbers (for the project README)."""
    rows = [
        (s.measure, s.adr, s.alternative, s.figure, s.ratio)
        for fr in run.figures
        for s in fr.result.summary
    ]
    lines = _render(("measure", "ADR", "alternative", "its figure", "ratio"), rows, markdown)
    missed = [t.name for t in run.targets if not t.met]
    lines.append("")
    lines.append(
        f"Targets met: {len(run.targets) - len(missed)} of {len(run.targets)}"
        + (f" (missed: {', '.join(missed)})" if missed else "")
        + f". {run.size} run, {run.elapsed_seconds:.0f} s; {describe(dict(run.machine))}."
    )
    return "\n".join(lines)


def format_table(run: BenchRun, *, markdown: bool = False) -> str:
    """The human-readable tables of a run (plain text, or Markdown with `markdown=True`)."""
    h = "### " if markdown else ""
    lines = [f"{h}adrctl bench ({run.size}), {run.elapsed_seconds:.0f} s", ""]
    lines.append(f"Machine: {describe(dict(run.machine))}.")
    if markdown:
        lines += ["", f"{h}Summary", "", format_summary(run, markdown=True), ""]
    lines.append(
        f"Threads during the run: {run.threads.get('requested')} "
        "(BLAS and torch; 0 = library defaults). Ratios of two methods timed side by side are "
        "medians of per-round ratios; slowdowns and the ratios of the QP backends and of the "
        "backward pass are ratios of medians."
    )
    for i, fr in enumerate(run.figures, start=1):
        lines += ["", f"{h}{i}. {fr.result.heading}", ""]
        for k, table in enumerate(fr.result.tables):
            if k:
                lines.append("")
            lines += _table(table, markdown)
        lines += list(fr.result.notes)
    targets = run.targets
    if targets:
        lines += ["", f"{h}Targets", ""]
        rows = [
            (t.name, t.description, f"{t.comparison} {_fmt(t.threshold)}", t.value,
             "met" if t.met else "MISSED")
            for t in targets
        ]  # fmt: skip
        lines += _render(("target", "what", "threshold", "value", "result"), rows, markdown)
        lines.append("")
        lines += [
            f"- {t.name}: {t.detail}" + (f" (not counted: {t.invalid})" if t.invalid else "")
            for t in targets
        ]
    if run.failed:
        names = ", ".join(f.name for f in run.failed)
        lines += ["", f"Failed figures (not in the tables): {names}"]
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `adrctl bench`."""
    names = ",".join(figure_names())
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="smaller sizes, ends within 2 minutes")
    size.add_argument(
        "--tiny", action="store_true", help="smoke-test sizes (seconds; the numbers mean little)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--only",
        metavar="FIGURES",
        default=None,
        help=f"comma-separated figures to run (default: all of {names})",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="BLAS and torch threads during the run; 0 keeps the libraries' defaults "
        "(default: 1, see adrctl.bench.threads)",
    )
    parser.add_argument(
        "--output", metavar="PATH", type=Path, help="also write the JSON object to PATH"
    )
    parser.add_argument(
        "--markdown", metavar="PATH", type=Path, help="also write the tables as Markdown to PATH"
    )


def parse_only(text: str | None) -> list[str] | None:
    """The figure names of `--only` (None: all).

    Raises:
        ConfigError: no name, or an unknown one.
    """
    if text is None:
        return None
    names = [part.strip() for part in text.split(",") if part.strip()]
    known = figure_names()
    if not names:
        raise ConfigError(f"--only: expected comma-separated names from {known}, got {text!r}")
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ConfigError(f"--only: expected names from {known}, got {unknown}")
    return names


#: The most threads `--threads` asks the libraries for (OpenBLAS caps at 64 anyway).
MAX_THREADS = 1024


def check_output_path(option: str, path: Path | None) -> None:
    """Refuse an output path that cannot be written, before any benchmark runs.

    Raises:
        ConfigError: the folder is missing or not writable, or the path is a folder.
    """
    if path is None:
        return
    folder = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise ConfigError(f"{option}: expected a file path, got the folder {str(path)!r}")
    if not folder.is_dir():
        raise ConfigError(f"{option}: the folder {str(folder)!r} does not exist")
    if not os.access(folder, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise ConfigError(f"{option}: {str(path)!r} is not writable")


def command(args: argparse.Namespace) -> int:
    """Run `adrctl bench`; 0 (targets are reported, not enforced), 2 on a bad option.

    1 when a figure raised: the finished figures are still printed and written, the failed
    ones named on stderr (with their traceback).
    """
    size = "quick" if args.quick else "tiny" if args.tiny else "full"
    try:
        figures = parse_only(args.only)
        if not 0 <= args.threads <= MAX_THREADS:
            raise ConfigError(
                f"--threads: expected an integer in 0..{MAX_THREADS} (0: library defaults), "
                f"got {args.threads}"
            )
        check_output_path("--output", args.output)
        check_output_path("--markdown", args.markdown)
        if args.output and args.markdown and args.output.resolve() == args.markdown.resolve():
            raise ConfigError(
                f"--markdown: the same file as --output ({str(args.output)!r}); the tables "
                "would replace the JSON"
            )
    except AdrctlError as exc:
        print(f"adrctl bench: {exc}", file=sys.stderr)
        return 2

    def progress(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    with stdout_fd_to(2) if args.json else contextlib.nullcontext():  # C output too
        run = run_benchmarks(size, figures, threads=args.threads, progress=progress)
    text = json.dumps(run.to_json(), indent=1, allow_nan=False)
    try:
        if args.output:
            args.output.write_text(text + "\n", encoding="utf-8")
        if args.markdown:
            args.markdown.write_text(format_table(run, markdown=True) + "\n", encoding="utf-8")
    except OSError as exc:
        print(f"adrctl bench: cannot write the results: {exc}", file=sys.stderr)
        return 1
    print(text if args.json else format_table(run))
    for failure in run.failed:
        print(failure.traceback, end="", file=sys.stderr)
        print(f"adrctl bench: figure {failure.name} failed: {failure.error}", file=sys.stderr)
    return 1 if run.failed else 0


__all__ = ["add_arguments", "check_output_path", "command", "format_summary", "format_table"]
