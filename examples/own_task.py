"""Your own task with adrctl: an env of a few lines, `adrctl train --env`, a sweep, a plot.

The env: a point in the plane moves by its action (x_{t+1} = x_t + a_t, a in [-1, 1]^2)
towards the goal (1, 1), and must stay on the line y = x for its first five moves (x_1..x_5).
It meets the safety wrapper's env contract: `dynamics` and `constraints` (linear data),
`state` and `t`; it reports its own `constraint_violation` for the plain methods.

Run it: ``python examples/own_task.py [--quick]``. It runs, in a temporary folder,

    adrctl train --env own_task:Line-v0 --method ddpg,ddpg+adr --seeds 0-1 ...
    adrctl sweep sweep.toml          (2 methods x 2 seeds on a local Ray)
    adrctl plot runs -o fig.pdf

with this folder on PYTHONPATH, so that `own_task` imports in every worker.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np

from adrctl.models.linear import LinearConstraints, LinearDynamics

HORIZON, GOAL = 20, np.array([1.0, 1.0])


class LineEnv(gym.Env):
    """Move a point to (1, 1); stay on the line y = x for the first five moves."""

    def __init__(self) -> None:
        self.dynamics = LinearDynamics(Fs=np.eye(2), Fa=np.eye(2), f1=np.zeros(2))
        on_line = [1 <= t <= 5 for t in range(HORIZON)]  # stage t constrains x_t: y - x = 0
        self.constraints = LinearConstraints(
            Gs=[np.array([[-1.0, 1.0]]) if c else np.zeros((0, 2)) for c in on_line],
            Ga=[np.zeros((1 if c else 0, 2)) for c in on_line],
            g1=[np.zeros(1 if c else 0) for c in on_line],
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,))
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,))
        self.t, self.state = 0, np.zeros(2)

    def _obs(self) -> np.ndarray:
        return np.append(self.state, self.t / HORIZON).astype(np.float32)

    def reset(self, *, seed=None, options=None):
        """Start near the origin, not quite on the line."""
        super().reset(seed=seed)
        self.t, self.state = 0, self.np_random.uniform(-0.2, 0.2, 2)
        return self._obs(), {}

    def step(self, action):
        """Move by the action; reward -|p - goal|²; report the violation of y = x."""
        self.state = self.state + np.asarray(action, dtype=np.float64)
        self.t += 1
        violation = abs(self.state[1] - self.state[0]) if 1 <= self.t <= 5 else 0.0
        reward = -float(np.sum((self.state - GOAL) ** 2))
        return self._obs(), reward, False, self.t >= HORIZON, {"constraint_violation": violation}


if "Line-v0" not in gym.registry:
    gym.register("Line-v0", entry_point=LineEnv, max_episode_steps=HORIZON)

SWEEP = """\
name = "own-task"

[base]
env = "own_task:Line-v0"
seeds = [0, 1]
episodes = {episodes}

[base.ddpg]
batch_size = 32
learning_starts = 200     # [transitions]
update_every = 5          # [transitions]

[grid]
method = ["ddpg", "ddpg+adr"]
"""


def _adrctl(*args: str, cwd: Path) -> str:
    here = str(Path(__file__).resolve().parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([here, os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "adrctl.cli", *args]
    print("$ adrctl", " ".join(args), flush=True)
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        print(proc.stdout + proc.stderr[-3000:])
        raise SystemExit(f"adrctl {args[0]} failed with status {proc.returncode}")
    return proc.stdout


def _worst_violation(runs: Path, method: str) -> float:
    worst = 0.0
    for path in runs.glob(f"*/{method}/seed*/progress.csv"):
        with open(path, newline="") as f:
            worst = max([worst, *(float(r["max_violation"]) for r in csv.DictReader(f))])
    return worst


def _check(what: str, expected: str, found: str, ok: bool) -> bool:
    print(f"{what}: expected {expected}, found {found} [{'ok' if ok else 'FAILED'}]")
    return ok


def main() -> int:
    """Train, sweep and plot the task; print one line per check."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a few episodes only")
    args = parser.parse_args()
    episodes = 15 if args.quick else 300
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        _adrctl(
            "train", "--env", "own_task:Line-v0", "--method", "ddpg,ddpg+adr",
            "--seeds", "0-1", "--episodes", str(episodes), "--set", "ddpg.learning_starts=200",
            "--out", "runs", "--no-progress", cwd=work,
        )  # fmt: skip
        (work / "sweep.toml").write_text(SWEEP.format(episodes=episodes))
        _adrctl("sweep", "sweep.toml", "--out", "sweep", "--json", cwd=work)
        _adrctl("plot", "runs", "-o", "fig.pdf", cwd=work)
        runs = work / "runs"
        ok = _check(
            "worst violation of DDPG+ADR over training",
            "<= 1e-12",
            f"{_worst_violation(runs, 'ddpg+adr'):.3g}",
            _worst_violation(runs, "ddpg+adr") <= 1e-12,
        )
        ok &= _check(
            "worst violation of DDPG over training",
            "> 1e-3",
            f"{_worst_violation(runs, 'ddpg'):.3g}",
            _worst_violation(runs, "ddpg") > 1e-3,
        )
        configs = json.loads((work / "sweep" / "summary.json").read_text())
        shape = f"{len(configs)} configs x {sorted({len(c['seeds']) for c in configs})} seeds"
        ok &= _check("sweep", "2 configs x [2] seeds", shape, shape == "2 configs x [2] seeds")
        adr = [c for c in configs if c["overrides"] == {"method": "ddpg+adr"}]
        found = f"{adr[0]['max_violation']:.3g}" if adr else "no config"
        ok &= _check(
            "sweep: DDPG+ADR max violation",
            "<= 1e-12",
            found,
            bool(adr) and adr[0]["max_violation"] <= 1e-12,
        )
        size = (work / "fig.pdf").stat().st_size if (work / "fig.pdf").exists() else 0
        ok &= _check("figure fig.pdf", "a PDF", f"{size} bytes", size > 1000)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
