"""Every script in examples/ runs in its short form and its checks hold.

Convention for examples (each new script in examples/ is picked up automatically):

- it accepts `--quick` for a short run (well under a minute on 2 cores);
- it prints one line per check, of the form
  `<what>: expected <value>, found <value> [ok]` (or `[FAILED]`);
- it exits with status 0 when every check holds and non-zero otherwise.

The scripts run in a subprocess from the repository root with `MPLBACKEND=Agg`.
"""

from __future__ import annotations

import functools
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))
CHECK = re.compile(
    r"^(?P<what>.+): expected (?P<expected>.+), found (?P<found>.+) \[(ok|FAILED)\]$"
)


def test_examples_exist():
    assert any(p.name == "sb3_td3_keep_straight.py" for p in EXAMPLES)


@functools.cache
def _run(script: Path) -> subprocess.CompletedProcess[str]:
    """Run one example with --quick (once per test session)."""
    return subprocess.run(
        [sys.executable, str(script), "--quick"],
        cwd=ROOT,
        env={**os.environ, "MPLBACKEND": "Agg"},
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.mark.parametrize("script", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_example_runs_quick_and_every_check_holds(script):
    proc = _run(script)
    lines = proc.stdout.splitlines()
    checks = [m for m in map(CHECK.match, lines) if m]
    report = f"stdout:\n{proc.stdout}\nstderr:\n{proc.stderr[-3000:]}"
    assert proc.returncode == 0, report
    assert checks, f"no 'expected ..., found ... [ok]' line\n{report}"
    failed = [m.group(0) for m in checks if m.group(0).endswith("[FAILED]")]
    assert failed == [], report


def test_td3_example_reports_machine_precision_violation():
    proc = _run(ROOT / "examples" / "sb3_td3_keep_straight.py")
    assert proc.returncode == 0, proc.stderr[-3000:]
    found = {}
    for m in filter(None, map(CHECK.match, proc.stdout.splitlines())):
        found[m.group("what")] = m.group("found")
    worst = float(found["worst violation at constrained steps during training"])
    assert 0.0 <= worst <= 1e-12
    count = int(found["constrained steps during training"].split()[0])
    assert count == 5 * (400 // 26) + min(5, 400 % 26)
