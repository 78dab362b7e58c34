"""The README's "Nonlinear models" examples run and print what the README says."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _section_blocks() -> list[str]:
    text = README.read_text()
    section = text[text.index("## Nonlinear models") :]
    return re.findall(r"```python\n(.*?)```", section, re.S)


def _run(code: str, tmp_path: Path) -> str:
    script = tmp_path / "snippet.py"
    script.write_text(code)
    done = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=300, check=True
    )
    return done.stdout


def test_quadrotor_snippet_meets_the_altitude_on_the_model(tmp_path):
    first = _section_blocks()[0]
    status, residual, miss = _run(first, tmp_path).split()
    assert status == "exact" and float(residual) <= 1e-10 and float(miss) <= 1e-9


def test_validation_snippet_on_a_hand_written_model_passes(tmp_path):
    second = _section_blocks()[1]
    assert _run(second, tmp_path).strip().endswith("PASSED")
