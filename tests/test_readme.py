"""The README's quick start and example are what a new user types: check they stay true."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", README.read_text(), re.S)


def test_quick_start_is_two_commands_install_demo_and_tests():
    (quick,) = [b for b in _blocks("bash") if "adrctl demo" in b]
    lines = [ln for ln in quick.strip().splitlines() if ln.strip()]
    assert len(lines) == 2
    assert "pip install" in lines[0] and lines[0].rstrip().endswith("adrctl demo")
    ci = (README.parent / ".ci" / "run").read_text()
    assert lines[1].strip() in ci


def test_readme_example_runs_and_prints_the_linear_data(tmp_path):
    (example,) = _blocks("python")[:1]
    script = tmp_path / "example.py"
    script.write_text(example)
    out = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=120, check=True
    ).stdout
    assert "Fs =" in out and "GsT =" in out
    # the terminal constraint (end at (1, 0)) shows as two rows with g1T = (-1, 0)
    assert "rows=[1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 2]" in out
    g1T = re.search(r"g1T = \[(.*?)\]", out).group(1)
    np.testing.assert_allclose(np.array(g1T.split(), dtype=float), [-1.0, 0.0])


def test_adr_and_wrapper_examples_run_and_meet_the_constraint(tmp_path):
    blocks = _blocks("python")[1:3]  # the ADR and wrapper examples; later sections test theirs
    assert len(blocks) == 2
    script = tmp_path / "more.py"
    script.write_text(
        blocks[0]
        + "\nimport numpy as np\n"
        + "x1 = model.step([0.2, -0.5, 0.0, 0.0], a_hat)\n"
        + "print('vy1', abs(x1[3]))\n"
        + blocks[1]
    )
    out = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=120, check=True
    ).stdout.splitlines()
    assert float(out[0].split()[1]) <= 1e-15
    violation, status = out[1].split()[:2]
    assert float(violation) <= 1e-12 and status in {"inside", "optimal"}
