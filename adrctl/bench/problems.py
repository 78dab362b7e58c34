"""The problems the benchmarks run on: the paper's particle tasks and seeded random ones.

Random problems are feasible by construction (every offset is taken from a reference
trajectory) and have `||Fs||_2 <= 1`, so long horizons and closed loops keep bounded states.
States for the online figures come from ADR rollouts, so they meet the stage constraints that
act on the state alone (a full-horizon re-solve from an infeasible state would fail).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from adrctl._validation import FloatArray
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.solvers.adr import ADRPlan


@dataclass(frozen=True)
class Problem:
    """Dynamics, constraints and a feasible start; `name` is the label in the tables."""

    name: str
    dynamics: LinearDynamics
    constraints: LinearConstraints
    x0: FloatArray
    description: str

    @property
    def nx(self) -> int:
        """State dimension."""
        return self.constraints.nx

    @property
    def nu(self) -> int:
        """Action dimension."""
        return self.constraints.nu

    @property
    def horizon(self) -> int:
        """Number of stages T."""
        return self.constraints.horizon


def keep_straight_problem(seed: int = 0) -> Problem:
    """The paper's keep-it-straight task: particle ("openai" physics), v_y = 0 at t = 1..5."""
    from adrctl.models import keep_straight, particle

    model = particle("openai")
    lc = keep_straight(model).linearize()
    rng = np.random.default_rng(seed)
    x0 = np.concatenate([rng.uniform(-1.0, 1.0, 2), np.zeros(2)])
    return Problem(
        "keep_straight",
        model.linearize(),
        lc,
        x0,
        "particle (nx=4, nu=5), v_y = 0 at t = 1..5, T = 26",
    )


def intermediate_station_problem(seed: int = 0) -> Problem:
    """The paper's intermediate-station task: particle position fixed at step 12 (T = 26)."""
    from adrctl.models import intermediate_station, particle

    model = particle("openai")
    rng = np.random.default_rng(seed)
    goal = rng.uniform(-1.0, 1.0, 2)
    lc = intermediate_station(model, goal).linearize()
    x0 = np.concatenate([rng.uniform(-1.0, 1.0, 2), np.zeros(2)])
    return Problem(
        "intermediate_station",
        model.linearize(),
        lc,
        x0,
        "particle (nx=4, nu=5), p = goal + (0.3, 0.3) at t = 12, T = 26",
    )


def random_dynamics(rng: np.random.Generator, nx: int, nu: int, norm: float) -> LinearDynamics:
    """Random affine dynamics with `||Fs||_2 = norm` (bounded states for norm <= 1)."""
    Fs = rng.standard_normal((nx, nx))
    Fs *= norm / np.linalg.norm(Fs, 2)
    Fa = rng.standard_normal((nx, nu)) / np.sqrt(nu)
    f1 = 0.1 * rng.standard_normal(nx)
    return LinearDynamics(Fs=Fs, Fa=Fa, f1=f1)


def random_problem(
    name: str,
    *,
    nx: int,
    nu: int,
    horizon: int,
    state_rows: int,
    mixed_rows: int,
    terminal_rows: int,
    every: int = 1,
    norm: float = 0.9,
    seed: int = 0,
) -> Problem:
    """A seeded random problem, feasible by construction from its `x0`.

    Every `every`-th stage gets `state_rows` rows on the state alone (Ga = 0) and `mixed_rows`
    rows on state and action; the terminal state gets `terminal_rows` rows. Offsets are taken
    from a random reference trajectory, so it meets every row.
    """
    rng = np.random.default_rng(seed)
    dyn = random_dynamics(rng, nx, nu, norm)
    x0 = rng.standard_normal(nx)
    xs = np.empty((horizon + 1, nx))
    us = rng.standard_normal((horizon, nu))
    xs[0] = x0
    for t in range(horizon):
        xs[t + 1] = dyn.Fs @ xs[t] + dyn.Fa @ us[t] + dyn.f1
    Gs: list[FloatArray] = []
    Ga: list[FloatArray] = []
    g1: list[FloatArray] = []
    for t in range(horizon):
        if t % every == 0:
            rows_s = rng.standard_normal((state_rows + mixed_rows, nx))
            rows_a = np.vstack([np.zeros((state_rows, nu)), rng.standard_normal((mixed_rows, nu))])
            if t == 0:  # the start is given: no state-only row at stage 0
                rows_s, rows_a = rows_s[state_rows:], rows_a[state_rows:]
        else:
            rows_s, rows_a = np.zeros((0, nx)), np.zeros((0, nu))
        Gs.append(rows_s)
        Ga.append(rows_a)
        g1.append(-(rows_s @ xs[t] + rows_a @ us[t]))
    GsT = rng.standard_normal((terminal_rows, nx))
    lc = LinearConstraints(Gs, Ga, g1, GsT, -(GsT @ xs[horizon]), nx=nx, nu=nu)
    per = f"{state_rows} state + {mixed_rows} mixed rows" + (
        " at every stage" if every == 1 else f" every {every} stages"
    )
    return Problem(
        name,
        dyn,
        lc,
        x0,
        f"random (nx={nx}, nu={nu}), {per}, {terminal_rows} terminal rows, T = {horizon}, "
        f"||Fs||_2 = {norm}",
    )


def online_problems() -> list[Problem]:
    """The problems of the per-step figure: keep straight and two random nx = nu = 10 ones."""
    return [
        keep_straight_problem(),
        random_problem(
            "random10", nx=10, nu=10, horizon=20, state_rows=2, mixed_rows=2, terminal_rows=3
        ),
        random_problem(
            "random10_single_row",
            nx=10,
            nu=10,
            horizon=20,
            state_rows=1,
            mixed_rows=0,
            terminal_rows=1,
            seed=1,
        ),
    ]


def rollout_states(
    plan: ADRPlan, x0: FloatArray, rng: np.random.Generator, count: int, scale: float = 1.0
) -> FloatArray:
    """States x_0..x_T of `count` ADR rollouts of random actions from `x0`, shape (count, T+1, nx).

    Actions are standard normal times `scale`; every rollout meets all constraints.
    """
    T, nu = plan.horizon, plan.nu
    out = np.empty((count, T + 1, plan.nx))
    for i in range(count):
        out[i] = plan.rollout(x0, scale * rng.standard_normal((T, nu))).xs
    return out


__all__ = [
    "Problem",
    "intermediate_station_problem",
    "keep_straight_problem",
    "online_problems",
    "random_dynamics",
    "random_problem",
    "rollout_states",
]
