"""Every bad command line is one line on stderr, naming the option, with its exact exit status.

One row per case: the arguments, the exit status, and a pattern the single stderr line
must match. Bad options with several seeds are refused in the parent before any worker
starts (exit 2, not 1 "runs failed"); a full disk (ENOSPC, from /dev/full) is exit 1;
Ctrl-C is exit 130 and SIGTERM 143, each with one line.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from adrctl.cli import main
from adrctl.rl.runs import CSV_COLUMNS

TRAIN = ["train", "--env", "keep-straight", "--method", "ddpg", "--episodes", "2", "--no-progress"]


def _setup(tmp: Path) -> dict[str, str]:
    """Files the rows refer to: {FILE} a plain file, {BINARY}/{GARBAGE} runs dirs, {RUNS}."""
    (tmp / "file").write_text("not a folder")
    binary = tmp / "binary" / "t" / "m" / "seed0"
    binary.mkdir(parents=True)
    (binary / "progress.csv").write_bytes(bytes(range(256)) * 4)
    garbage = tmp / "garbage" / "t" / "m" / "seed0"
    garbage.mkdir(parents=True)
    header = ",".join(CSV_COLUMNS)
    (garbage / "progress.csv").write_text(f"{header}\n0,1,0,0,0.1,1\n\x00garbage\n1,2,0,0,0.2,2\n")
    (tmp / "list.json").write_text("[1, 2]")
    (tmp / "empty.toml").write_text("")
    (tmp / "spec3.json").write_text('{"spec": 3}')
    badcfg = tmp / "badcfg" / "t" / "m" / "seed0"
    badcfg.mkdir(parents=True)
    (badcfg / "progress.csv").write_text(f"{header}\n0,1,0,0,0.1,1\n")
    (badcfg / "config.json").write_text('{"task": "t", "seed":')  # cut short
    return {
        "LIST": str(tmp / "list.json"),
        "EMPTY": str(tmp / "empty.toml"),
        "SPEC3": str(tmp / "spec3.json"),
        "BADCFG": str(tmp / "badcfg"),
        "FILE": str(tmp / "file"),
        "BINARY": str(tmp / "binary"),
        "GARBAGE": str(tmp / "garbage"),
        "RUNS": str(tmp / "runs"),
        "PNG": str(tmp / "fig.png"),
    }


CASES: list[tuple[str, list[str], int, str]] = [
    (
        "validate no seeds",
        ["validate", "--seeds", "0"],
        2,
        r"^adrctl validate: --seeds: expected an integer >= 1, got 0",
    ),
    (
        "validate a task the model ignores",
        ["validate", "--model", "random", "--task", "intermediate-station"],
        2,
        r"--task: not used with --model random",
    ),
    (
        "validate an error injection the quadrotor cannot take",
        ["validate", "--model", "quadrotor", "--inject-error", "dynamics"],
        2,
        r"--inject-error: not available with --model quadrotor",
    ),
    (
        "demo episodes not a number",
        ["demo", "--episodes", "abc", "--no-train"],
        2,
        r"--episodes: expected an integer >= 1, got 'abc'",
    ),
    (
        "plot output of an unknown format",
        ["plot", "{RUNS}", "-o", "{FILE}.txt"],
        2,
        r"^adrctl plot: -o/--output: expected a file ending in \.png",
    ),
    (
        "train safety options for a method without the safety layer",
        [
            "train",
            "--env",
            "keep-straight",
            "--method",
            "ddpg",
            "--episodes",
            "2",
            "--safety-option",
            "lookahead=false",
        ],
        2,
        r"^adrctl train: --safety-option: the method\(s\) ddpg run no safety layer",
    ),
    (
        "reproduce into a file",
        ["reproduce", "--quick", "--out", "{FILE}"],
        2,
        r"^adrctl reproduce: --out: expected a folder, got the file '.*file'",
    ),
    (
        "train zero episodes on the command line",
        ["train", "--env", "keep-straight", "--method", "ddpg", "--episodes", "0"],
        2,
        r"^adrctl train: --episodes: expected an integer >= 1, got 0",
    ),
    (
        "validate negative seed",
        ["validate", "--seed", "-1"],
        2,
        r"--seed: expected an integer >= 0, got -1",
    ),
    (
        "validate more seeds than memory holds",
        ["validate", "--model", "quadrotor", "--seeds", "1000000000000"],
        2,
        r"^adrctl validate: --seeds: expected an integer <= 10,000, got 1000000000000",
    ),
    (
        "demo more episodes than memory holds",
        ["demo", "--no-train", "--episodes", "1000000000000"],
        2,
        r"^adrctl demo: --episodes: expected an integer <= 10,000,000, got 1000000000000",
    ),
    (
        "bench more threads than an int holds",
        ["bench", "--tiny", "--only", "online", "--threads", "5000000000"],
        2,
        r"^adrctl bench: --threads: expected an integer in 0\.\.1024",
    ),
    (
        "bench json and markdown to one file",
        ["bench", "--tiny", "--only", "online", "--output", "{RUNS}.x", "--markdown", "{RUNS}.x"],
        2,
        r"^adrctl bench: --markdown: the same file as --output",
    ),
    (
        "demo negative seed",
        ["demo", "--seed", "-1", "--no-train"],
        2,
        r"--seed: expected an integer >= 0, got -1",
    ),
    (
        "demo unwritable out",
        ["demo", "--out", "{FILE}/demo"],
        2,
        r"--out: cannot write into .*file/demo: Not a directory",
    ),
    (
        "plot binary csv",
        ["plot", "{BINARY}", "-o", "{PNG}"],
        2,
        r"binary/t/m/seed0/progress\.csv: not a progress log \(binary content\)",
    ),
    (
        "plot garbage row",
        ["plot", "{GARBAGE}", "-o", "{PNG}"],
        2,
        r"progress\.csv, line 3: malformed row",
    ),
    (
        "train huge seed range",
        [*TRAIN, "--seeds", "0-99999999"],
        2,
        r"--seeds: seeds: expected at most 10000 seeds",
    ),
    (
        "train seed too large",
        [*TRAIN, "--seeds", "4294967296"],
        2,
        r"--seeds: seeds: expected seeds <= 4294967295",
    ),
    (
        "train buffer below warm-up, several seeds",
        [*TRAIN, "--seeds", "0-2", "--set", "ddpg.buffer_size=10", "--out", "{RUNS}"],
        2,
        r"DDPGConfig\.buffer_size: expected at least the warm-up of 26624",
    ),
    (
        "train an option table the method does not use",
        [*TRAIN, "--set", "sb3.learning_rate=1", "--out", "{RUNS}"],
        2,
        r"^adrctl train: --set sb3.learning_rate: the method\(s\) ddpg do not use the \[sb3\] "
        r"options, so the value would be ignored",
    ),
    (
        "train shaping options without shaping",
        [*TRAIN, "--set", "shaping.until=5", "--out", "{RUNS}"],
        2,
        r"--set shaping.until: the method\(s\) ddpg do not use the \[shaping\] options",
    ),
    (
        "train bad checkpoint interval, several seeds",
        [*TRAIN, "--seeds", "0-2", "--checkpoint-every", "0", "--out", "{RUNS}"],
        2,
        r"--checkpoint-every: expected an integer >= 1, got 0",
    ),
    (
        "train no workers, several seeds",
        [*TRAIN, "--seeds", "0-2", "--workers", "0", "--out", "{RUNS}"],
        2,
        r"^adrctl train: --workers: expected an integer >= 1, got 0",
    ),
    (
        "reproduce empty out",
        ["reproduce", "--quick", "--out", ""],
        2,
        r"^adrctl reproduce: --out: expected a folder, got an empty path ''",
    ),
    (
        "demo empty out",
        ["demo", "--out", ""],
        2,
        r"^adrctl demo: --out: expected a folder, got an empty path ''",
    ),
    (
        "train one-step on a nonlinear env",
        [
            "train",
            "--env",
            "adrctl/PlanarQuadrotor-v0",
            "--method",
            "ddpg+adr-onestep",
            "--episodes",
            "2",
            "--seeds",
            "0-1",
            "--out",
            "{RUNS}",
        ],
        2,
        r"^adrctl train: lookahead: expected True for a nonlinear model",
    ),
    (
        "train in-actor on a nonlinear env, before any run",
        [
            "train",
            "--env",
            "adrctl/PlanarQuadrotor-v0",
            "--method",
            "ddpg+adr-inactor",
            "--episodes",
            "2",
            "--seeds",
            "0-1",
            "--out",
            "{RUNS}",
        ],
        2,
        r"^adrctl train: env: safety=\"in-actor\" needs a linear model",
    ),
    (
        "train absurd episodes",
        [*TRAIN, "--episodes", "99999999999999999999999", "--out", "{RUNS}"],
        2,
        r"^adrctl train: --episodes: expected at most 1_000_000_000, got 99_999_999_",
    ),
    (
        "train empty out",
        [*TRAIN, "--out", ""],
        2,
        r"^adrctl train: --out: expected a folder, got an empty path ''",
    ),
    (
        "train bad gamma, several seeds",
        [*TRAIN, "--seeds", "0-2", "--set", "ddpg.gamma=2.0", "--out", "{RUNS}"],
        2,
        r"DDPGConfig\.gamma: expected a value in \[0, 1\]",
    ),
    (
        "train unknown safety option, several seeds",
        [
            "train",
            "--env",
            "keep-straight",
            "--method",
            "ddpg+adr",
            "--episodes",
            "2",
            "--seeds",
            "0-2",
            "--safety-option",
            "nope=1",
            "--out",
            "{RUNS}",
        ],
        2,
        r"safety: unknown option 'nope'",
    ),
    (
        "train unknown env",
        [*TRAIN, "--env", "keep-curvy", "--out", "{RUNS}"],
        2,
        r"env: expected one of keep-straight",
    ),
    (
        "train unwritable out",
        [*TRAIN, "--seeds", "0-2", "--out", "{FILE}/runs"],
        2,
        r"--out: cannot write into .*file/runs: Not a directory",
    ),
    (
        "train missing episodes",
        ["train", "--env", "keep-straight", "--method", "ddpg"],
        2,
        r"expected --episodes",
    ),
    (
        "train bad episodes",
        [*TRAIN, "--episodes", "zero"],
        2,
        r"argument --episodes: invalid int value: 'zero'",
    ),
    (
        "reproduce unwritable out",
        ["reproduce", "--quick", "--out", "{FILE}/r"],
        2,
        r"--out: cannot write into .*file/r: Not a directory",
    ),
    ("unknown command", ["frobnicate"], 2, r"argument COMMAND: invalid choice: 'frobnicate'"),
    # found by a reliability audit: each was a Python traceback (exit 1) before
    (
        "train env option the env does not take",
        [*TRAIN, "--set", "env_options.foo=3", "--out", "{RUNS}"],
        2,
        r"env_options: adrctl/KeepStraight-v0 does not accept them: .*'foo'",
    ),
    (
        "train fallback not a list",
        [*TRAIN, "--method", "ddpg+adr", "--safety-option", "fallback=3", "--out", "{RUNS}"],
        2,
        r"fallback: expected a sequence of names, got 3",
    ),
    (
        "train imports not a list",
        [*TRAIN, "--set", "imports=3", "--out", "{RUNS}"],
        2,
        r"imports: expected a list of module names, got 3",
    ),
    (
        "train shaping potential not callable",
        [
            *TRAIN,
            "--method",
            "ddpg+shaping",
            "--set",
            "shaping.potential=os:path",
            "--out",
            "{RUNS}",
        ],
        2,
        r"shaping\.potential: expected a callable potential\(obs\), got module",
    ),
    (
        "train config a JSON list",
        ["train", "--config", "{LIST}"],
        2,
        r"list\.json: expected a JSON object \(the run spec\), got list",
    ),
    (
        "train config spec not an object",
        ["train", "--config", "{SPEC3}"],
        2,
        r"expected `spec` to be an object, got int",
    ),
    (
        "train empty config",
        ["train", "--config", "{EMPTY}"],
        2,
        r"empty\.toml: the file sets no field; expected at least env and method",
    ),
    (
        "plot damaged config.json",
        ["plot", "{BADCFG}", "-o", "{PNG}"],
        2,
        r"seed0/config\.json: cannot read the run's config: Expecting value",
    ),
]


def _run_main(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    try:
        status = main(argv)
    except SystemExit as exc:  # argparse's own errors
        status = int(exc.code or 0)
    captured = capsys.readouterr()
    return status, captured.out, captured.err


@pytest.mark.parametrize(
    ("argv", "status", "pattern"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_a_bad_command_line_is_one_line_with_its_exit_status(
    argv: list[str], status: int, pattern: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    paths = _setup(tmp_path)
    argv = [a.format(**paths) for a in argv]
    found, out, err = _run_main(argv, capsys)
    lines = err.strip().splitlines()
    assert (found, len(lines)) == (status, 1), err
    assert lines[0].startswith("adrctl"), lines[0]
    assert re.search(pattern, lines[0]), lines[0]
    assert out == ""
    assert not list(tmp_path.glob("runs/**/progress.csv"))  # nothing ran


def test_bad_workers_are_refused_before_the_out_folder_is_made(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "new"
    status, _, err = _run_main([*TRAIN, "--workers", "0", "--out", str(out)], capsys)
    assert status == 2 and "--workers" in err
    assert not out.exists()
    status, _, err = _run_main(
        ["reproduce", "--quick", "--workers", "0", "--out", str(out)], capsys
    )
    assert status == 2 and "adrctl reproduce: --workers: expected an integer >= 1, got 0" in err
    assert not out.exists()


def test_an_existing_run_without_resume_is_refused_before_any_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [*TRAIN, "--seeds", "0-1", "--workers", "1", "--out", str(tmp_path)]
    assert _run_main(argv, capsys)[0] == 0
    status, out, err = _run_main([*TRAIN, "--seeds", "0-2", "--out", str(tmp_path)], capsys)
    assert status == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert re.search(r"seed0 already holds a run; pass --resume to continue it", err)
    assert not (tmp_path / "keep-straight" / "ddpg" / "seed2" / "progress.csv").exists()


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_full_disk_is_one_line_with_exit_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """/dev/full answers every write with ENOSPC: a real full disk for one file."""
    run = tmp_path / "keep-straight" / "ddpg" / "seed0"
    run.mkdir(parents=True)
    (run / "progress.csv").symlink_to("/dev/full")
    status, _, err = _run_main([*TRAIN, "--out", str(tmp_path), "--resume"], capsys)
    lines = err.strip().splitlines()
    assert (status, len(lines)) == (1, 1), err
    assert re.search(
        rf"adrctl train: no space left on device writing {re.escape(str(run))}; free space and "
        "run again",
        lines[0],
    )


def _rows(path: Path) -> int:
    return max(0, len(path.read_text().splitlines()) - 1) if path.exists() else 0


@pytest.mark.parametrize(("sig", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_ctrl_c_or_sigterm_during_training_is_one_line(
    tmp_path: Path, sig: signal.Signals, status: int
) -> None:
    """The signal goes to the whole process group, as a terminal's Ctrl-C does."""
    argv = ["demo", "--episodes", "10", "--train-episodes", "5000", "--out", str(tmp_path)]
    proc = subprocess.Popen(
        [sys.executable, "-m", "adrctl.cli", *argv],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group
    )
    log = tmp_path / "runs" / "keep-straight" / "ddpg" / "seed0" / "progress.csv"
    try:
        deadline = time.monotonic() + 300
        while _rows(log) < 2:  # the workers are training
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, "gave up waiting for the training to start"
            time.sleep(0.05)
        os.killpg(proc.pid, sig)
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == status, err
    *bar, last = err.replace("\r", "\n").strip().splitlines()
    assert all(line.startswith("2 runs:") for line in bar), err  # the progress bar only
    name = signal.Signals(sig).name
    assert last == (
        f"adrctl demo: interrupted by {name}; every run stopped at a checkpoint, "
        "continue with --resume"
    )


def test_a_read_only_out_folder_is_a_bad_option_not_a_full_disk(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # `check_output_dir` names --out; EROFS behind it turned it into "free space and run again"
    import errno

    from adrctl.commands import exit_status, report_error
    from adrctl.errors import ConfigError

    cause = OSError(errno.EROFS, "Read-only file system", "/ro/tmpabc")
    bad_option = ConfigError("--out: cannot write into /ro: Read-only file system")
    bad_option.__cause__ = cause
    assert exit_status(bad_option) == 2
    report_error("train", bad_option)
    assert capsys.readouterr().err.strip() == (
        "adrctl train: --out: cannot write into /ro: Read-only file system"
    )
    # a read-only file system met later (no option to name): exit 1, the file and advice
    late = OSError(errno.EROFS, "Read-only file system", "/ro/fig.png")
    assert exit_status(late) == 1
    report_error("plot", late)
    err = capsys.readouterr().err
    assert "writing /ro/fig.png; write to a writable place" in err and "free space" not in err


def test_a_damaged_run_that_is_not_part_of_the_command_does_not_fail_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # the summary used to read every run under --out: exit 2 after training succeeded
    other = tmp_path / "keep-straight" / "ddpg+adr" / "seed0"
    other.mkdir(parents=True)
    (other / "config.json").write_text("garbage")
    (other / "progress.csv").write_text(",".join(CSV_COLUMNS) + "\n")
    status, out, err = _run_main([*TRAIN, "--out", str(tmp_path)], capsys)
    assert status == 0, err
    assert "| keep-straight | ddpg | 0 | 2 |" in out and "ddpg+adr" not in out


def test_warnings_of_a_command_are_one_line_each_without_source_lines(tmp_path: Path) -> None:
    # Python's format added "…/experiment.py:189:" and the source line `_train(spec, ...)`
    for workers in ("1", "2"):
        done = subprocess.run(
            [sys.executable, "-m", "adrctl.cli", *TRAIN, "--seeds", "0-1", "--workers", workers,
             "--out", str(tmp_path / workers)],
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        lines = done.stderr.strip().splitlines()
        # the same warning once per process (Python's "default" filter): the parent, or each
        # of the two workers
        assert len(lines) == (1 if workers == "1" else 2), done.stderr
        for line in lines:
            assert line.startswith("adrctl train: NoUpdatesWarning: keep-straight/ddpg: 2 ")
        assert ".py:" not in done.stderr


def test_a_repeating_warning_category_stops_after_its_limit_with_one_line() -> None:
    """A warning per episode (ConstraintMissWarning on an unreachable station) would print
    thousands of lines in a reproduction run: each category prints LIMIT, then one notice.
    (What `warnings.showwarning` writes is `formatwarning`'s text; "" writes nothing.)"""
    import warnings

    from adrctl._warnings import LIMIT, one_line_warnings
    from adrctl.errors import ConstraintMissWarning

    def show(message, category):
        return warnings.formatwarning(message, category, "x.py", 1)

    with one_line_warnings("adrctl reproduce"):
        texts = [show(f"episode {e}: missed", ConstraintMissWarning) for e in range(LIMIT + 20)]
        other = show("other", UserWarning)  # another category still prints
    assert texts[:LIMIT] == [
        f"adrctl reproduce: ConstraintMissWarning: episode {e}: missed\n" for e in range(LIMIT)
    ]
    assert texts[LIMIT] == (
        f"adrctl reproduce: ConstraintMissWarning: further ConstraintMissWarnings of this "
        f"process are not shown ({LIMIT} were)\n"
    )
    assert set(texts[LIMIT + 1 :]) == {""}
    assert other == "adrctl reproduce: UserWarning: other\n"
    with one_line_warnings("adrctl train"):  # a new command counts afresh
        assert show("again", ConstraintMissWarning).endswith("again\n")


def test_the_train_summarys_plot_hint_is_quoted_for_a_shell(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shlex

    out = tmp_path / "my runs" / "ünï"
    status, stdout, _ = _run_main([*TRAIN, "--out", str(out)], capsys)
    assert status == 0
    hint = stdout.split("plot them with: ", 1)[1].strip()
    assert shlex.split(hint) == ["adrctl", "plot", str(out), "-o", "fig.png"]
