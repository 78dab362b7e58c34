"""The `adrctl` command line: help, version, and the demo's own verdict."""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys
from pathlib import Path

import pytest
import tomllib

from adrctl import __version__
from adrctl.cli import COMMANDS, main


def test_help_lists_every_command_without_importing_torch():
    code = (
        "import sys\n"
        "from adrctl.cli import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "print('torch' in sys.modules, 'gymnasium' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    for name in COMMANDS:
        assert name in out
    assert out.strip().endswith("False False")


def test_version_flag_prints_the_package_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert __version__ in capsys.readouterr().out


def test_unknown_command_is_rejected_with_usage(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["no-such-command"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_demo_runs_end_to_end_and_reports_exact_constraints(tmp_path):
    """The main job: model, plan, validation and a short DDPG vs DDPG+ADR run with a plot."""
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "adrctl.cli",
            "demo",
            "--train-episodes",
            "1100",
            "--episodes",
            "300",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    text = out.stdout
    without = float(text.split("without ADR")[1].split()[0])
    with_adr = float(text.split("with ADR")[1].split()[0])
    assert without > 1e-3 and with_adr <= 1e-12
    assert "PASSED" in text and "all checks passed" in text
    rows = {ln.split()[0]: ln.split() for ln in text.splitlines() if ln.strip().startswith("ddpg")}
    assert set(rows) == {"ddpg", "ddpg+adr"}
    assert float(rows["ddpg+adr"][3]) <= 1e-12  # worst episode violation with ADR
    assert int(rows["ddpg+adr"][4]) == 1100  # every episode at round-off
    assert (tmp_path / "keep-straight.png").stat().st_size > 10_000


def test_demo_without_training_stops_after_validation(tmp_path):
    assert main(["demo", "--no-train", "--episodes", "200", "--out", str(tmp_path)]) == 0
    assert not (tmp_path / "runs").exists()


DOCUMENTED = ("demo", "validate", "train", "plot", "reproduce", "sweep", "bench")
DOCS = Path(__file__).resolve().parents[1] / "docs" / "commands"


def _parser(name: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=f"adrctl {name}")
    importlib.import_module(COMMANDS[name][0]).add_arguments(parser)
    return parser


@pytest.mark.parametrize("name", DOCUMENTED)
def test_each_command_has_a_docs_page_with_every_option_and_its_default(name: str) -> None:
    page = (DOCS / f"{name}.md").read_text()
    for action in _parser(name)._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        for option in action.option_strings or [action.dest]:
            assert f"`{option}`" in page, option
        if action.option_strings and action.default not in (None, False, [], argparse.SUPPRESS):
            first = f"| `{action.option_strings[0]}`"
            row = next(ln for ln in page.splitlines() if ln.startswith(first))
            assert str(action.default) in row.rsplit("|", 2)[1], row


@pytest.mark.parametrize("name", ["demo", "train"])
def test_help_shows_the_defaults(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main([name, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for action in _parser(name)._actions:
        if action.option_strings and action.default not in (None, False, [], argparse.SUPPRESS):
            assert f"(default: {action.default})" in text, action.option_strings


def test_the_config_examples_of_the_docs_are_valid_files(tmp_path: Path) -> None:
    from adrctl.rl.spec import RunSpec
    from adrctl.rl.sweep import load_sweep

    def toml_block(page: str) -> str:
        return page.split("```toml\n", 1)[1].split("```", 1)[0]

    run = tomllib.loads(toml_block((DOCS / "train.md").read_text()))
    spec = RunSpec.from_dict(run)
    assert spec.method == "ddpg+adr" and spec.seeds == (0, 1, 2)
    (tmp_path / "lr.toml").write_text(toml_block((DOCS / "sweep.md").read_text()))
    sweep = load_sweep(tmp_path / "lr.toml")
    assert set(sweep.grid) == {"method", "ddpg.actor_lr"} and set(sweep.sample) == {"ddpg.tau"}


def test_json_output_is_strict_json_with_null_for_non_finite_numbers():
    """`--json` of train, reproduce, sweep and validate: a NaN episode is null, not NaN
    (which `json.dumps` writes and strict parsers refuse)."""
    import json

    from adrctl.commands import json_text

    value = {"mean_return": float("nan"), "rows": [1.5, float("inf"), (2, -float("inf"))]}
    text = json_text(value, indent=2)

    def refuse(name: str) -> None:
        raise ValueError(name)

    assert json.loads(text, parse_constant=refuse) == {
        "mean_return": None,
        "rows": [1.5, None, [2, None]],
    }
