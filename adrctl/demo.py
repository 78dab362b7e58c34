"""The numbers behind `adrctl demo` (the command itself is `adrctl.commands.demo`).

The demo runs the main job end to end, in about two minutes:

1. model: the MPE particle physics as a CasADi model and its exact linear data;
2. plan: ADR for "keep it straight" (v_y = 0 at t = 1…5);
3. rollouts: 1,000 random-action episodes, worst violation with and without ADR;
4. validation: ADR against the equality-constrained LQR and the full KKT solve;
5. training: a short DDPG vs DDPG+ADR run on keep straight (one seed each, in parallel),
   a table of returns and violations, and a PNG of the learning curves (`--out`).

Steps 1-4 take about a second; step 5 dominates (paper hyperparameters: DDPG learns only
after 1,024 warm-up episodes, so the default 5,000 episodes show the first stage of learning,
not convergence; `adrctl reproduce` runs the long experiments).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.solvers.adr import ADRPlan


@dataclass(frozen=True)
class RolloutFigures:
    """Worst constraint violation over random-action rollouts, with and without ADR."""

    episodes: int
    worst_uncorrected: float
    worst_corrected: float


def random_rollouts(
    dynamics: LinearDynamics,
    constraints: LinearConstraints,
    plan: ADRPlan | None,
    episodes: int,
    seed: int,
) -> float:
    """Worst per-stage violation over `episodes` batched rollouts of uniform [0, 1]^nu actions.

    Starts are uniform in [-1, 1]² with zero velocity (the particle tasks' start); with `plan`,
    every action is corrected by `plan.correct_batch` before the step.
    """
    rng = np.random.default_rng(seed)
    T = constraints.horizon
    X = np.zeros((episodes, dynamics.nx))
    X[:, :2] = rng.uniform(-1.0, 1.0, size=(episodes, 2))
    worst = 0.0
    for t in range(T):
        A = rng.uniform(0.0, 1.0, size=(episodes, dynamics.nu))
        if plan is not None:
            A = plan.correct_batch(t, X, A)
        if constraints.count(t):
            r = X @ constraints.Gs[t].T + A @ constraints.Ga[t].T + constraints.g1[t]
            worst = max(worst, float(np.linalg.norm(r, axis=1).max()))
        X = X @ dynamics.Fs.T + A @ dynamics.Fa.T + dynamics.f1
    if constraints.count(T):
        r = X @ constraints.GsT.T + constraints.g1T
        worst = max(worst, float(np.linalg.norm(r, axis=1).max()))
    return worst


def rollout_figures(
    dynamics: LinearDynamics,
    constraints: LinearConstraints,
    plan: ADRPlan,
    episodes: int = 1000,
    seed: int = 0,
) -> RolloutFigures:
    """The same random rollouts without and with the plan's correction."""
    return RolloutFigures(
        episodes=episodes,
        worst_uncorrected=random_rollouts(dynamics, constraints, None, episodes, seed),
        worst_corrected=random_rollouts(dynamics, constraints, plan, episodes, seed),
    )
