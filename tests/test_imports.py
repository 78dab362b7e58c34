"""`import adrctl`, `adrctl.models` and `adrctl.solvers` stay light: no torch, no gymnasium.

Each check runs in a fresh interpreter, since this test session may already have imported them.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

HEAVY = ("torch", "gymnasium", "stable_baselines3", "pettingzoo", "mpe2")


def loaded_after(statement: str) -> list[str]:
    code = (
        "import json, sys\n"
        f"{statement}\n"
        f"heavy = {HEAVY!r}\n"
        "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules} & set(heavy))))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0, done.stderr
    return list(json.loads(done.stdout.strip().splitlines()[-1]))


@pytest.mark.parametrize(
    "statement",
    [
        "import adrctl",
        "import adrctl.models",
        "import adrctl.solvers",
        "import adrctl, adrctl.models, adrctl.solvers",
        "from adrctl.models import particle, cartpole, ConstraintSchedule; particle().linearize()",
    ],
)
def test_core_imports_do_not_load_torch_or_gymnasium(statement: str) -> None:
    assert loaded_after(statement) == []


def test_the_check_sees_heavy_imports() -> None:
    # The probe itself works: importing gymnasium directly is reported.
    assert "gymnasium" in loaded_after("import gymnasium")


def test_package_exposes_its_version() -> None:
    done = subprocess.run(
        [sys.executable, "-c", "import adrctl; print(adrctl.__version__)"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    parts = done.stdout.strip().split(".")
    assert len(parts) >= 2 and all(p.isdigit() for p in parts[:2])


def test_the_documented_import_paths_of_moved_names_hold() -> None:
    # the changelog promises STATUSES from adrctl.solvers (it was missing), and the module of
    # adrctl.rl.reproduce (whose attribute is the function) through a from-import
    from adrctl.rl.reproduce import check_claims, claims_markdown  # noqa: F401
    from adrctl.solvers import STATUSES
    from adrctl.solvers.correction import STATUSES as HOME

    assert STATUSES is HOME and "not converged" in STATUSES
    assert callable(check_claims)
