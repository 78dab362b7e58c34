"""Hypothesis strategies for random linear-constrained problems with a known feasible trajectory.

Every problem is built around a reference trajectory (x0, us_ref -> xs_ref): each stage and the
terminal constraint get their offsets g1 from it, so x0 is feasible by construction (unless
`contradictory=True` adds a row that contradicts another one). Dynamics have ||Fs||_2 <= 1 so
long rollouts stay bounded.

Use in a test of this folder through the session fixtures (no import of this file needed):

    @settings(max_examples=30, deadline=None)
    @given(data=st.data())
    def test_something(data, linear_problems):
        problem = data.draw(linear_problems(kind="state", terminal=True))

`problem_tools` gives the plain builders (`random_dynamics`, `constraints_along`,
`rollout_open_loop`, `RandomProblem`) for deterministic cases.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from hypothesis import strategies as st
from hypothesis.strategies import SearchStrategy

from adrctl.models.linear import LinearConstraints, LinearDynamics

KINDS = ("state", "action", "mixed", "any")
# Default option strategies (module-level so they are built once).
SIZES = st.integers(1, 8)
HORIZONS = st.integers(1, 40)
ANY_KIND = st.sampled_from(KINDS)
DENSITIES = st.sampled_from([1.0, 0.5, 0.2, 0.0])
BOOLS = st.booleans()


@dataclass(frozen=True)
class RandomProblem:
    """A random problem and a trajectory (xs_ref, us_ref) that meets all its constraints."""

    dynamics: LinearDynamics | list[LinearDynamics]
    constraints: LinearConstraints
    x0: np.ndarray
    xs_ref: np.ndarray
    us_ref: np.ndarray
    feasible: bool
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def steps(self) -> list[LinearDynamics]:
        return self.constraints.check_dynamics(self.dynamics)

    @property
    def horizon(self) -> int:
        return self.constraints.horizon

    @property
    def nx(self) -> int:
        return self.constraints.nx

    @property
    def nu(self) -> int:
        return self.constraints.nu


def low_rank(rng: np.random.Generator, rows: int, cols: int, rank: int) -> np.ndarray:
    """A random (rows, cols) matrix of the given rank (0 gives zeros)."""
    rank = max(0, min(rank, rows, cols))
    return rng.standard_normal((rows, rank)) @ rng.standard_normal((rank, cols))


def random_dynamics(
    rng: np.random.Generator,
    nx: int,
    nu: int,
    *,
    affine: bool = True,
    fa_rank: int | None = None,
    norm: float | None = None,
    orthogonal: bool = False,
) -> LinearDynamics:
    """Random `x+ = Fs x + Fa a + f1` with `||Fs||_2 = norm` (default uniform in [0.5, 1]).

    `orthogonal=True` makes `Fs` a multiple of an orthogonal matrix (no direction decays).
    """
    Fs = rng.standard_normal((nx, nx))
    if orthogonal:
        Fs = np.linalg.qr(Fs)[0]
    norm = float(rng.uniform(0.5, 1.0)) if norm is None else norm
    Fs *= norm / max(np.linalg.norm(Fs, 2), 1e-300)
    Fa = rng.standard_normal((nx, nu)) if fa_rank is None else low_rank(rng, nx, nu, fa_rank)
    f1 = rng.standard_normal(nx) if affine else np.zeros(nx)
    return LinearDynamics(Fs=Fs, Fa=Fa, f1=f1)


def rollout_open_loop(
    steps: Sequence[LinearDynamics], x0: np.ndarray, us: np.ndarray
) -> np.ndarray:
    """States x_0..x_T of the open-loop actions `us` (T rows)."""
    xs = np.empty((len(steps) + 1, x0.shape[0]))
    xs[0] = x0
    for t, d in enumerate(steps):
        xs[t + 1] = d.Fs @ xs[t] + d.Fa @ us[t] + d.f1
    return xs


def _stage_rows(
    rng: np.random.Generator,
    kind: str,
    nx: int,
    nu: int,
    rows: int,
    ga_rank_deficient: bool,
) -> tuple[np.ndarray, np.ndarray]:
    if kind == "any":
        kind = str(rng.choice(["state", "action", "mixed"]))
    Gs = np.zeros((rows, nx)) if kind == "action" else rng.standard_normal((rows, nx))
    if kind == "state":
        Ga = np.zeros((rows, nu))
    elif ga_rank_deficient:
        Ga = low_rank(rng, rows, nu, int(rng.integers(0, max(1, min(rows, nu)))))
    else:
        Ga = rng.standard_normal((rows, nu))
    return Gs, Ga


def constraints_along(
    rng: np.random.Generator,
    xs: np.ndarray,
    us: np.ndarray,
    *,
    kind: str = "mixed",
    density: float = 0.5,
    max_rows: int | None = None,
    redundant: bool = False,
    ga_rank_deficient: bool = False,
    terminal: bool = True,
    contradictory: bool = False,
) -> LinearConstraints:
    """Random constraints met by the trajectory (xs, us).

    Args:
        kind: "state" (Ga = 0), "action" (Gs = 0), "mixed", or "any" (drawn per stage).
        density: probability that a stage has constraints.
        max_rows: most rows per stage (default min(nx + nu, 6)).
        redundant: append linear combinations of a stage's rows (consistent offsets).
        ga_rank_deficient: Ga of rank below min(rows, nu).
        terminal: add a terminal constraint (1..nx+1 rows; more than nx are redundant).
        contradictory: duplicate one row with its offset shifted by 1 (infeasible).
    """
    T, nu = us.shape
    nx = xs.shape[1]
    max_rows = min(nx + nu, 6) if max_rows is None else max_rows
    Gs_list, Ga_list, g1_list = [], [], []
    for t in range(T):
        rows = int(rng.integers(1, max_rows + 1)) if rng.random() < density else 0
        Gs, Ga = _stage_rows(rng, kind, nx, nu, rows, ga_rank_deficient)
        if redundant and rows:
            mix = rng.standard_normal((int(rng.integers(1, 3)), rows))
            Gs, Ga = np.vstack([Gs, mix @ Gs]), np.vstack([Ga, mix @ Ga])
        Gs_list.append(Gs)
        Ga_list.append(Ga)
        g1_list.append(-(Gs @ xs[t] + Ga @ us[t]))
    GsT = rng.standard_normal((int(rng.integers(1, nx + 2)), nx)) if terminal else None
    if GsT is not None and redundant:
        GsT = np.vstack([GsT, rng.standard_normal((1, GsT.shape[0])) @ GsT])
    g1T = None if GsT is None else -(GsT @ xs[T])
    if contradictory:
        stages = [t for t in range(T) if Gs_list[t].shape[0]]
        if GsT is not None and (not stages or rng.random() < 0.3):
            GsT = np.vstack([GsT, GsT[:1]])
            g1T = np.concatenate([g1T, g1T[:1] + 1.0])
        else:
            if not stages:  # make one constrained stage to contradict
                t = int(rng.integers(0, T))
                Gs, Ga = _stage_rows(rng, "mixed", nx, nu, 1, False)
                Gs_list[t], Ga_list[t] = Gs, Ga
                g1_list[t] = -(Gs @ xs[t] + Ga @ us[t])
                stages = [t]
            t = stages[int(rng.integers(0, len(stages)))]
            Gs_list[t] = np.vstack([Gs_list[t], Gs_list[t][:1]])
            Ga_list[t] = np.vstack([Ga_list[t], Ga_list[t][:1]])
            g1_list[t] = np.concatenate([g1_list[t], g1_list[t][:1] + 1.0])
    return LinearConstraints(Gs_list, Ga_list, g1_list, GsT, g1T, nx=nx, nu=nu)


def _value(draw: Any, option: Any) -> Any:
    return draw(option) if isinstance(option, SearchStrategy) else option


@st.composite
def linear_problems(
    draw: Any,
    *,
    nx: int | SearchStrategy[int] = SIZES,
    nu: int | SearchStrategy[int] = SIZES,
    horizon: int | SearchStrategy[int] = HORIZONS,
    kind: str | SearchStrategy[str] = ANY_KIND,
    density: float | SearchStrategy[float] = DENSITIES,
    redundant: bool | SearchStrategy[bool] = BOOLS,
    ga_rank_deficient: bool | SearchStrategy[bool] = BOOLS,
    fa_rank_deficient: bool | SearchStrategy[bool] = BOOLS,
    terminal: bool | SearchStrategy[bool] = BOOLS,
    affine: bool | SearchStrategy[bool] = BOOLS,
    time_varying: bool | SearchStrategy[bool] = BOOLS,
    contradictory: bool | SearchStrategy[bool] = False,
    orthogonal_fs: bool | SearchStrategy[bool] = False,
) -> RandomProblem:
    """A `RandomProblem`; every option is a fixed value or a strategy to draw it from.

    Options are those of `random_dynamics` and `constraints_along`, plus `time_varying`
    (a list of T dynamics) and `orthogonal_fs` (Fs = orthogonal, norm 1: nothing decays).
    """
    opts = {
        "nx": _value(draw, nx),
        "nu": _value(draw, nu),
        "horizon": _value(draw, horizon),
        "kind": _value(draw, kind),
        "density": _value(draw, density),
        "redundant": _value(draw, redundant),
        "ga_rank_deficient": _value(draw, ga_rank_deficient),
        "fa_rank_deficient": _value(draw, fa_rank_deficient),
        "terminal": _value(draw, terminal),
        "affine": _value(draw, affine),
        "time_varying": _value(draw, time_varying),
        "contradictory": _value(draw, contradictory),
        "orthogonal_fs": _value(draw, orthogonal_fs),
        "seed": draw(st.integers(0, 2**32 - 1)),
    }
    rng = np.random.default_rng(opts["seed"])
    n_x, n_u, T = opts["nx"], opts["nu"], opts["horizon"]

    def one() -> LinearDynamics:
        fa_rank = int(rng.integers(0, min(n_x, n_u))) if opts["fa_rank_deficient"] else None
        return random_dynamics(
            rng,
            n_x,
            n_u,
            affine=opts["affine"],
            fa_rank=fa_rank,
            norm=1.0 if opts["orthogonal_fs"] else None,
            orthogonal=opts["orthogonal_fs"],
        )

    dynamics: LinearDynamics | list[LinearDynamics]
    dynamics = [one() for _ in range(T)] if opts["time_varying"] else one()
    steps = [dynamics] * T if isinstance(dynamics, LinearDynamics) else dynamics
    x0 = rng.standard_normal(n_x)
    us = rng.standard_normal((T, n_u))
    xs = rollout_open_loop(steps, x0, us)
    lc = constraints_along(
        rng,
        xs,
        us,
        kind=opts["kind"],
        density=opts["density"],
        redundant=opts["redundant"],
        ga_rank_deficient=opts["ga_rank_deficient"],
        terminal=opts["terminal"],
        contradictory=opts["contradictory"],
    )
    return RandomProblem(dynamics, lc, x0, xs, us, not opts["contradictory"], opts)


@pytest.fixture(scope="session", name="linear_problems")
def _linear_problems_fixture() -> Any:
    """The `linear_problems(**options)` strategy factory (draw with `st.data()`)."""
    return linear_problems


@pytest.fixture(scope="session", name="problem_tools")
def _problem_tools_fixture() -> SimpleNamespace:
    """Plain builders for deterministic random problems."""
    return SimpleNamespace(
        RandomProblem=RandomProblem,
        random_dynamics=random_dynamics,
        constraints_along=constraints_along,
        rollout_open_loop=rollout_open_loop,
        low_rank=low_rank,
        KINDS=KINDS,
    )
