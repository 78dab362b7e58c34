"""`adrctl demo`: the main job, end to end, in about two minutes.

1. model: the MPE particle physics as a CasADi model and its exact linear data;
2. plan: ADR for "keep it straight" (v_y = 0 at t = 1…5);
3. rollouts: 1,000 random-action episodes, worst violation with and without ADR;
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np

from adrctl.models import keep_straight, particle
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


def rollout_figures(episodes: int = 1000, seed: int = 0, variant: str = "openai") -> RolloutFigures:
    """Keep straight on the particle model: random rollouts with and without ADR."""
    model = particle(variant)  # type: ignore[arg-type]
    dynamics = model.linearize()
    constraints = keep_straight(model).linearize()
    plan = ADRPlan(dynamics, constraints)
    return RolloutFigures(
        episodes=episodes,
        worst_uncorrected=random_rollouts(dynamics, constraints, None, episodes, seed),
        worst_corrected=random_rollouts(dynamics, constraints, plan, episodes, seed),
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `adrctl demo`."""
    parser.add_argument("--episodes", type=int, default=1000, help="random-action rollouts")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--variant", choices=["openai", "mpe2"], default="openai")


def command(args: argparse.Namespace) -> int:
    """Run the demo; exit status 1 when ADR leaves a violation above 1e-12."""
    start = time.perf_counter()
    model = particle(args.variant)
    dyn = model.linearize()
    print(f"1. model   {model}")
    print(f"           Fs {dyn.Fs.shape}, Fa {dyn.Fa.shape}, f1 {dyn.f1.shape}")
    constraints = keep_straight(model).linearize()
    plan = ADRPlan(dyn, constraints)
    ranks = [plan.rank[t] for t in range(constraints.horizon)]
    print(f"2. plan    keep straight: v_y = 0 at t = 1..5; rank of Na per step {ranks[:8]}...")
    figs = rollout_figures(args.episodes, args.seed, args.variant)
    print(f"3. rollouts ({figs.episodes} random-action episodes), worst violation")
    print(f"           {'without ADR':>14} {figs.worst_uncorrected:10.3e}")
    print(f"           {'with ADR':>14} {figs.worst_corrected:10.3e}")
    print(f"done in {time.perf_counter() - start:.1f} s")
    return 0 if figs.worst_corrected <= 1e-12 else 1
