"""Figure 7: the lookahead safety layer per step on the intermediate station, against MPC filters.

Problem: the paper's intermediate station (particle, openai variant, `Box(0, 1)` actions,
p = goal + (0.3, 0.3) at x_12). Samples: every lookahead step of random-policy episodes from
random starts and goals, kept where the station is reachable inside the box (status
"lookahead"), so that every method below solves the same problem and has the same answer,
the action closest to the policy's among the plans that meet the station within the box:

* `lookahead`: `SafetyLayer(..., Box(0, 1)).correct(t, x, a)` with daqp (matrices built once
  per stage; per step two vectors and, here, one QP);
* `one_step`: the paper's Section 5.2 correction, `SafetyLayer(..., lookahead=False)`;
* `mpc_qpsolvers`: a condensed MPC safety filter rebuilt every step: the prediction over the
  remaining moves condensed from the dynamics and constraints, then `min ||u_0 - a||^2`
  s.t. the constraint rows met and every move in the box, one daqp QP through qpsolvers;
* `casadi_ipopt`: the same filter as a CasADi `Opti` problem (built once per stage, not
  timed), solved with IPOPT at each sample.

Median µs per call (single calls, interleaved in chunks as in `_timing.time_chunks`), the
paired ratios, and the largest difference of each method's current action to the lookahead's.
Also the wrapper's share of DDPG+ADR training time on the station (short run: the lookahead
wrapper's `safety_seconds` over the wall time of whole training episodes).
"""

from __future__ import annotations

import statistics
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from adrctl._validation import FloatArray
from adrctl.bench._timing import time_chunks
from adrctl.bench.figure import (
    Figure,
    FigureResult,
    Sizes,
    SummaryRow,
    Table,
    Target,
    largest,
)
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.solvers.action_sets import Box
from adrctl.solvers.safety import SafetyLayer

#: Targets of issue 10: median lookahead step [µs], and its share of the rebuilt MPC filter.
STEP_TARGET_US = 100.0
MPC_RATIO_TARGET = 0.5
#: Largest difference to the lookahead's actions for the MPC comparison to count.
MPC_AGREEMENT = 1e-8


@dataclass(frozen=True)
class LookaheadConfig:
    """Sizes of the lookahead figure."""

    episodes: int
    """Random-policy station episodes whose lookahead steps are the samples."""
    chunks: int
    """Chunks of samples per method (the interleaving of `time_chunks`)."""
    casadi_samples: int
    """Samples also solved by the CasADi/IPOPT filter (each needs an Opti build)."""
    ddpg_episodes: int
    """DDPG+ADR training episodes on the station for the wrapper's share (0: skipped)."""
    seed: int = 0


@dataclass(frozen=True)
class Sample:
    """One lookahead step: the layers of its episode, time, state and the policy's action."""

    layer: SafetyLayer
    one_step: SafetyLayer
    dynamics: LinearDynamics
    constraints: LinearConstraints
    t: int
    x: FloatArray
    a: FloatArray


def station_samples(episodes: int, seed: int = 0) -> list[Sample]:
    """The lookahead steps of `episodes` random-policy station episodes where it is reachable."""
    from adrctl.models import intermediate_station, particle

    model = particle("openai")
    dyn = model.linearize()
    box = Box(0.0, 1.0, (5,))
    rng = np.random.default_rng(seed)
    template = intermediate_station(model, np.zeros(2)).linearize()
    out: list[Sample] = []
    previous: SafetyLayer | None = None
    for _ in range(episodes):
        goal = rng.uniform(-1.0, 1.0, 2)
        g1 = list(template.g1)
        g1[12] = template.g1[12] - template.Gs[12][:, 0:2] @ goal
        lc = LinearConstraints(template.Gs, template.Ga, g1, template.GsT, template.g1T)
        layer = SafetyLayer(dyn, lc, box, reuse=previous)
        one_step = SafetyLayer(dyn, lc, box, lookahead=False)
        previous = layer
        x = np.concatenate([rng.uniform(-1.0, 1.0, 2), np.zeros(2)])
        for t in range(12):
            a = rng.uniform(0.0, 1.0, 5)
            c = layer.correct(t, x, a)
            if c.status == "lookahead":
                out.append(Sample(layer, one_step, dyn, lc, t, x.copy(), a))
            x = dyn.Fs @ x + dyn.Fa @ c.action + dyn.f1
    return out


def _condensed(
    dyn: LinearDynamics, lc: LinearConstraints, t: int
) -> tuple[FloatArray, FloatArray, FloatArray, int]:
    """Rows `A u + B x + e` of every constraint from stage t on, over the moves that matter."""
    nx, nu, T = lc.nx, lc.nu, lc.horizon
    last = max(k for k in range(T + 1) if lc.count(k))
    m = last - t  # the station's row is state-only: the moves t .. last-1
    Gam, Phi, phi = np.zeros((nx, m * nu)), np.eye(nx), np.zeros(nx)
    A, B, e = [], [], []
    for j in range(m + 1):
        k = t + j
        Gs = lc.Gs[k] if k < T else lc.GsT
        if Gs.shape[0]:
            Aj = Gs @ Gam
            if k < T and j < m:
                Aj[:, j * nu : (j + 1) * nu] += lc.Ga[k]
            A.append(Aj)
            B.append(Gs @ Phi)
            e.append(Gs @ phi + (lc.g1[k] if k < T else lc.g1T))
        if j < m:
            Gam = dyn.Fs @ Gam
            Gam[:, j * nu : (j + 1) * nu] += dyn.Fa
            Phi, phi = dyn.Fs @ Phi, dyn.Fs @ phi + dyn.f1
    return np.vstack(A), np.vstack(B), np.concatenate(e), m


def mpc_filter(sample: Sample) -> FloatArray:
    """The condensed MPC safety filter, rebuilt from the model at this step (daqp, qpsolvers)."""
    import qpsolvers

    A, B, e, m = _condensed(sample.dynamics, sample.constraints, sample.t)
    n = m * 5
    weights = np.zeros(n)
    weights[:5] = 1.0
    q = -2.0 * weights * np.tile(sample.a, m)
    problem = qpsolvers.Problem(
        np.diag(2.0 * weights), q, None, None, A, -(B @ sample.x + e), np.zeros(n), np.ones(n)
    )
    sol = qpsolvers.solve_problem(problem, "daqp", eps_prox=1e-3, eta_prox=1e-12)
    if not sol.found or sol.x is None:
        return np.full(5, np.nan)
    return np.asarray(sol.x[:5], dtype=np.float64)


def casadi_filter(sample: Sample) -> Callable[[Sample], FloatArray]:
    """The same filter as a CasADi Opti/IPOPT problem for the sample's stage (built here)."""
    import casadi as cs

    A, B, e, m = _condensed(sample.dynamics, sample.constraints, sample.t)
    opti = cs.Opti()
    u = opti.variable(m * 5)
    x = opti.parameter(B.shape[1])
    a = opti.parameter(5)
    opti.minimize(cs.sumsqr(u[:5] - a))
    opti.subject_to(cs.mtimes(cs.DM(A), u) + cs.mtimes(cs.DM(B), x) + cs.DM(e) == 0)
    opti.subject_to(opti.bounded(0, u, 1))
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "tol": 1e-10})

    def solve(s: Sample) -> FloatArray:
        opti.set_value(x, s.x)
        opti.set_value(a, s.a)
        try:
            sol = opti.solve()
        except RuntimeError:
            return np.full(5, np.nan)
        return np.asarray(sol.value(u), dtype=np.float64).reshape(-1)[:5]

    return solve


def ddpg_share(episodes: int, seed: int = 0) -> dict[str, float]:
    """The lookahead wrapper's share of DDPG+ADR training time on the station (short run)."""
    import gymnasium as gym

    import adrctl.rl  # noqa: F401  (registers the environments)
    from adrctl.errors import ConstraintMissWarning
    from adrctl.rl.ddpg import DDPG, DDPGConfig, run_episode
    from adrctl.rl.wrappers import ADRSafetyWrapper

    env = ADRSafetyWrapper(gym.make("adrctl/IntermediateStation-v0"))
    config = replace(DDPGConfig(), learning_starts=64)
    agent = DDPG(env.observation_space, env.action_space, config, seed=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConstraintMissWarning)
        run_episode(env, agent, seed=seed)
        run_episode(env, agent)
        run_episode(env, agent)  # past the warm-up: updates run from here on
        s0, t0 = env.safety_seconds, time.perf_counter()
        steps = 0
        for _ in range(episodes):
            steps += run_episode(env, agent).length
        total = time.perf_counter() - t0
    safety = env.safety_seconds - s0
    return {
        "share": safety / total,
        "safety_us_per_step": 1e6 * safety / max(steps, 1),
        "steps": float(steps),
        "seconds": total,
    }


def measure(config: LookaheadConfig) -> dict[str, Any]:
    """The figure's record: per-call times, agreement with the lookahead, DDPG share."""
    samples = station_samples(config.episodes, config.seed)
    reference = [s.layer.correct(s.t, s.x, s.a).action for s in samples]
    functions: dict[str, Callable[[Any], Any]] = {
        "lookahead": lambda s: s.layer.correct(s.t, s.x, s.a),
        "one_step": lambda s: s.one_step.correct(s.t, s.x, s.a),
        "mpc_qpsolvers": mpc_filter,
    }
    times = time_chunks(functions, samples, chunks=config.chunks)
    # np.max, not max: a failed filter's NaN must show (Python's max drops a later NaN).
    mpc_dev = largest(
        [np.abs(mpc_filter(s) - ref) for s, ref in zip(samples, reference, strict=True)]
    )
    # CasADi: a subset of samples, each with its own Opti (built before timing).
    picks = samples[:: max(1, len(samples) // max(1, config.casadi_samples))]
    picks = picks[: config.casadi_samples]
    casadi_times: list[float] = []
    casadi_devs: list[Any] = []
    paired: list[float] = []
    for s in picks:
        solve = casadi_filter(s)
        solve(s)  # warm-up
        t0 = time.perf_counter()
        got = solve(s)
        casadi_times.append(time.perf_counter() - t0)
        t1 = time.perf_counter()
        s.layer.correct(s.t, s.x, s.a)
        paired.append((time.perf_counter() - t1) / casadi_times[-1])
        ref = s.layer.correct(s.t, s.x, s.a).action
        casadi_devs.append(np.abs(got - ref))
    casadi_dev = largest(casadi_devs)
    med = {name: statistics.median(v) for name, v in times.items()}
    pairs = [
        lk / mp for lk, mp in zip(times["lookahead"], times["mpc_qpsolvers"], strict=True) if mp
    ]
    one = [lk / os for lk, os in zip(times["lookahead"], times["one_step"], strict=True) if os]
    record: dict[str, Any] = {
        "samples": len(samples),
        "median_us": {name: 1e6 * v for name, v in med.items()},
        "casadi_median_us": 1e6 * statistics.median(casadi_times) if casadi_times else None,
        "casadi_samples": len(casadi_times),
        "lookahead_over_mpc": statistics.median(pairs) if pairs else float("nan"),
        "lookahead_over_one_step": statistics.median(one) if one else float("nan"),
        "lookahead_over_casadi": statistics.median(paired) if paired else float("nan"),
        "max_action_difference": {"mpc_qpsolvers": mpc_dev, "casadi_ipopt": casadi_dev},
    }
    if config.ddpg_episodes:
        record["ddpg"] = ddpg_share(config.ddpg_episodes, config.seed)
    return record


def run(config: LookaheadConfig) -> FigureResult:
    """The lookahead figure: measure, then its ratios, targets, table and summary."""
    r = measure(config)
    us = r["median_us"]
    ratios = {
        "lookahead_over_mpc": r["lookahead_over_mpc"],
        "lookahead_over_one_step": r["lookahead_over_one_step"],
        "lookahead_over_casadi": r["lookahead_over_casadi"],
    }
    targets = (
        Target(
            "lookahead_step_us",
            f"median lookahead step on the station <= {STEP_TARGET_US:g} µs (daqp)",
            us["lookahead"],
            STEP_TARGET_US,
            "<=",
            f"{r['samples']} samples; absolute time, machine-dependent",
        ),
        Target(
            "lookahead_vs_mpc",
            f"lookahead <= {MPC_RATIO_TARGET:g}x a condensed MPC filter rebuilt every step",
            r["lookahead_over_mpc"],
            MPC_RATIO_TARGET,
            "<=",
            f"same answers to {r['max_action_difference']['mpc_qpsolvers']:.1e}",
            ""
            if r["max_action_difference"]["mpc_qpsolvers"] <= MPC_AGREEMENT
            else f"the MPC filter's answers differ by "
            f"{r['max_action_difference']['mpc_qpsolvers']:.3g} > {MPC_AGREEMENT:g} (or failed)",
        ),
    )
    rows: list[tuple[Any, ...]] = [
        ("lookahead (SafetyLayer, daqp)", us["lookahead"], 1.0, 0.0),
        ("one-step (paper Sec. 5.2)", us["one_step"], 1.0 / r["lookahead_over_one_step"], None),
        (
            "condensed MPC filter, rebuilt (qpsolvers/daqp)",
            us["mpc_qpsolvers"],
            1.0 / r["lookahead_over_mpc"],
            r["max_action_difference"]["mpc_qpsolvers"],
        ),
        (
            "CasADi Opti/IPOPT filter",
            r["casadi_median_us"],
            1.0 / r["lookahead_over_casadi"],
            r["max_action_difference"]["casadi_ipopt"],
        ),
    ]
    notes = []
    if "ddpg" in r:
        d = r["ddpg"]
        notes.append(
            f"DDPG+ADR (lookahead) on the station: the wrapper takes {d['share']:.1%} of the "
            f"training time ({d['safety_us_per_step']:.0f} µs per step, {d['steps']:.0f} steps)"
        )
    return FigureResult(
        heading=f"Lookahead safety layer per step (intermediate station, {r['samples']} steps)",
        ratios=ratios,
        targets=targets,
        tables=(
            Table(
                ("method", "median µs", "x lookahead time", "max |a - a_lookahead|"),
                tuple(rows),
            ),
        ),
        summary=(
            SummaryRow(
                "bounded lookahead step (station)",
                f"{us['lookahead']:.0f} µs",
                "condensed MPC filter rebuilt per step",
                f"{us['mpc_qpsolvers']:.0f} µs",
                f"{r['lookahead_over_mpc']:.2f}x",
            ),
        ),
        notes=tuple(notes),
        record=r,
    )


FIGURE = Figure(
    name="lookahead",
    order=70,
    description="the lookahead SafetyLayer per step on the station vs MPC filters",
    sizes=Sizes(
        full=LookaheadConfig(episodes=200, chunks=40, casadi_samples=60, ddpg_episodes=40),
        quick=LookaheadConfig(episodes=60, chunks=20, casadi_samples=20, ddpg_episodes=10),
        tiny=LookaheadConfig(episodes=3, chunks=2, casadi_samples=2, ddpg_episodes=0),
    ),
    run=run,
    uses_torch=True,
)


__all__ = [
    "FIGURE",
    "MPC_RATIO_TARGET",
    "STEP_TARGET_US",
    "LookaheadConfig",
    "Sample",
    "casadi_filter",
    "ddpg_share",
    "measure",
    "mpc_filter",
    "run",
    "station_samples",
]
