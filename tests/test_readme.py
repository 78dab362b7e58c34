"""The README's quick start and example are what a new user types: check they stay true."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import tomllib

README = Path(__file__).resolve().parents[1] / "README.md"


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", README.read_text(), re.S)


def _extras(command: str) -> set[str]:
    (found,) = re.findall(r'-e "\.\[([^\]]*)\]"', command)
    return {name.strip() for name in found.split(",")}


def test_quick_start_is_two_commands_install_demo_and_tests():
    (quick,) = [b for b in _blocks("bash") if "adrctl demo" in b]
    lines = [ln for ln in quick.strip().splitlines() if ln.strip()]
    assert len(lines) == 2
    assert "pip install" in lines[0] and lines[0].rstrip().endswith("adrctl demo")
    ci = (README.parent / ".ci" / "run").read_text()
    assert lines[1].strip() in ci
    # the quick start installs what CI installs, so its test command passes on a fresh
    # machine: the dev tools and Ray Tune (the sweep tests need it)
    ci_install = next(ln for ln in ci.splitlines() if "pip install" in ln and "-e" in ln)
    assert _extras(lines[0]) == _extras(ci_install) == {"dev", "sweep"}
    pyproject = tomllib.loads((README.parent / "pyproject.toml").read_text())
    assert _extras(lines[0]) <= set(pyproject["project"]["optional-dependencies"])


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


def _section_blocks(title: str) -> list[str]:
    text = README.read_text()
    section = text.split(f"\n## {title}\n", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", section, re.S)


def test_adr_and_wrapper_examples_run_and_meet_the_constraint(tmp_path):
    (adr,) = _section_blocks("ADR in five lines")
    (wrapper,) = _section_blocks("Safe RL: the wrapper and training through it")
    script = tmp_path / "more.py"
    script.write_text(
        adr
        + "\nimport numpy as np\n"
        + "x1 = model.step([0.2, -0.5, 0.0, 0.0], a_hat)\n"
        + "print('vy1', abs(x1[3]))\n"
        + wrapper
    )
    out = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=120, check=True
    ).stdout.splitlines()
    assert float(out[0].split()[1]) <= 1e-15
    violation, status, to_go = out[1].split()
    # the first move of keep straight completes no constrained state yet, but its correction
    # must leave v_y = 0 reachable at t = 1..5 inside Box(0, 1)
    assert float(violation) <= 1e-12 and float(to_go) <= 1e-9
    assert status in {"exact", "inside", "projected", "lookahead"}
