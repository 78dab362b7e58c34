"""solve_kkt on singular KKT matrices: SuperLU must never see one (it can segfault)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np

from adrctl.solvers.kkt import solve_kkt
from adrctl.solvers.lqr import ConstrainedLQR
from adrctl.solvers.validate import random_problem

# Redundant rows make this problem's full KKT matrix (46 x 46, rank 35) exactly singular;
# scipy 1.17.1's splu segfaulted on it (in most processes; the crash depends on the heap).
CRASHER = {
    "nx": 1,
    "nu": 1,
    "horizon": 9,
    "redundant": True,
    "cross": False,
    "affine": False,
    "terminal": False,
    "time_varying": True,
}
CRASHER_SEED = 2422


def test_singular_full_kkt_matrix_does_not_crash_the_interpreter():
    # In a child process: a segfault there fails this test instead of killing pytest.
    code = textwrap.dedent(
        f"""
        from adrctl.solvers.kkt import solve_kkt
        from adrctl.solvers.validate import random_problem
        p = random_problem({CRASHER_SEED}, **{CRASHER!r})
        for _ in range(20):
            sol = solve_kkt(p.dynamics, p.constraints, p.Q, p.R, p.Qf, p.x0, N=p.N)
        print(len(sol.extras["dropped_rows"]))
        """
    )
    done = subprocess.run(
        [sys.executable, "-X", "faulthandler", "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert int(done.stdout.split()[-1]) > 0  # the redundant rows were detected and dropped


def test_singular_full_kkt_matrix_is_solved_through_the_rank_revealing_path():
    p = random_problem(CRASHER_SEED, **CRASHER)
    sol = solve_kkt(p.dynamics, p.constraints, p.Q, p.R, p.Qf, p.x0, N=p.N)
    assert sol.extras["dropped_rows"]  # not the all-rows fast path
    ref = ConstrainedLQR(p.dynamics, p.constraints, p.Q, p.R, p.Qf, N=p.N).rollout(p.x0)
    scale = max(1.0, float(np.abs(ref.xs).max()))
    assert np.abs(sol.xs - ref.xs).max() <= 1e-8 * scale
    assert np.abs(sol.us - ref.us).max() <= 1e-8 * scale
    assert p.constraints.violation(sol.xs, sol.us).max(initial=0.0) <= 1e-9 * scale
