"""Figure 7: the nonlinear safety layer per step against an IPOPT safety filter of the same problem.

Problem: the planar quadrotor task (`planar_quadrotor`, `quadrotor_altitude`: pz = 1 m at t = 20,
theta = 0 at t = 5…10), random thrusts hover ± 30 % from rest, corrected at the real state on the
RK4 model. Both filters solve, at every step k, the same problem over the remaining moves:

    min ||a_k - a||^2 + spread * sum_{j>k} ||a_j - a||^2  s.t. every remaining constraint = 0,

the layer (`NonlinearSafetyLayer`, default spread) by its re-plan and Newton steps, the baseline
by a CasADi `nlpsol` IPOPT solve (single shooting, one solver built per start stage before the
timing, warm-started from its own previous solution shifted, tolerances 1e-10), the approach of
MPC safety filters. Both run side by side on the same episodes and policy actions, step by step
in alternating order; each call is timed alone (`perf_counter_ns`). The per-step ratio is the
median over steps of `time(IPOPT) / time(layer)` at the same step. Each filter's episode
violation is `sqrt((pz_20 - 1)^2 + sum_{t=5..10} theta_t^2)` on the model.
"""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import dataclass
from typing import Any

import casadi as cs
import numpy as np

from adrctl.bench.figure import Figure, FigureResult, Sizes, SummaryRow, Table, Target
from adrctl.models import hover_thrust, planar_quadrotor, quadrotor_altitude
from adrctl.models.constraints import ConstraintSchedule
from adrctl.models.symbolic import SymbolicModel
from adrctl.solvers.nonlinear import DEFAULT_SPREAD, NonlinearSafetyLayer


@dataclass(frozen=True)
class NonlinearConfig:
    """Sizes of the nonlinear figure."""

    episodes: int
    """Quadrotor episodes of 20 steps, each filter on the same policy actions."""
    seed: int = 0
    """Seed of the policy's random thrusts."""


class IpoptFilter:
    """A nonlinear MPC safety filter: IPOPT on the remaining horizon, one `nlpsol` per stage."""

    def __init__(self, model: SymbolicModel, schedule: ConstraintSchedule, spread: float) -> None:
        self.model, self.horizon = model, schedule.horizon
        T, nu = schedule.horizon, model.nu
        step = model.function()
        rows = [
            cs.Function(f"rows_{t}", [model.x, model.u], [schedule.expression(t)])
            for t in range(T + 1)
        ]
        opts: dict[str, Any] = {
            "print_time": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.tol": 1e-10,
            "ipopt.constr_viol_tol": 1e-10,
        }
        self.solvers = []
        for k in range(T):
            n = T - k
            U = cs.SX.sym("U", nu * n)
            p = cs.SX.sym("p", model.nx + nu)
            x, a = p[: model.nx], p[model.nx :]
            g: list[Any] = []
            cost: Any = 0
            for j in range(n):
                u = U[j * nu : (j + 1) * nu]
                g.append(rows[k + j](x, u))
                cost += (1.0 if j == 0 else spread) * cs.sumsqr(u - a)
                x = step(x, u)
            g.append(rows[T](x, cs.SX.zeros(nu)))
            nlp: dict[str, Any] = {"x": U, "p": p, "f": cost, "g": cs.vertcat(*g)}
            self.solvers.append(cs.nlpsol(f"ipopt_filter_{k}", "ipopt", nlp, opts))
        self._guess: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the warm start."""
        self._guess = None

    def correct(self, t: int, x: np.ndarray, a: np.ndarray) -> np.ndarray:
        """The filter's action at step t (warm-started from the previous solution, shifted)."""
        nu, n = self.model.nu, self.horizon - t
        guess = np.tile(a, n) if self._guess is None else self._guess
        sol = self.solvers[t](x0=guess, p=np.concatenate([x, a]), lbg=0.0, ubg=0.0)
        U = np.array(sol["x"]).ravel()
        self._guess = U[nu:] if n > 1 else None
        return U[:nu].copy()


def _violation(xs: np.ndarray) -> float:
    return float(np.sqrt((xs[20, 1] - 1.0) ** 2 + np.sum(xs[5:11, 2] ** 2)))


def measure(config: NonlinearConfig) -> dict[str, Any]:
    """The figure's record: per-step µs of both filters, their violations and thrusts."""
    model = planar_quadrotor()
    schedule = quadrotor_altitude(model)
    hover = hover_thrust()
    layer = NonlinearSafetyLayer(model, schedule).prepare()  # no function built while timed
    ipopt = IpoptFilter(model, schedule, DEFAULT_SPREAD)
    rng = np.random.default_rng(config.seed)
    times: dict[str, list[float]] = {"layer": [], "ipopt": []}
    violations: dict[str, list[float]] = {"layer": [], "ipopt": []}
    thrust = {"layer": 0.0, "ipopt": 0.0}
    statuses: dict[str, int] = {}
    filters: dict[str, Any] = {"layer": layer.correct, "ipopt": ipopt.correct}
    for episode in range(config.episodes):
        layer.reset()
        ipopt.reset()
        states = {name: [np.zeros(6)] for name in filters}
        for t in range(schedule.horizon):
            a = hover * rng.uniform(0.7, 1.3, 2)
            order = ("layer", "ipopt") if (episode + t) % 2 == 0 else ("ipopt", "layer")
            for name in order:
                x = states[name][-1]
                start = time.perf_counter_ns()
                out = filters[name](t, x, a)
                times[name].append((time.perf_counter_ns() - start) * 1e-9)
                if name == "layer":
                    statuses[out.status] = statuses.get(out.status, 0) + 1
                    out = out.action
                thrust[name] = max(thrust[name], float(np.max(out)) / hover)
                states[name].append(model.step(x, out))
        for name in filters:
            violations[name].append(_violation(np.array(states[name])))
    ratios = [i / m for i, m in zip(times["ipopt"], times["layer"], strict=True) if m > 0]
    return {
        "problem": "planar quadrotor, pz = 1 at t = 20, theta = 0 at t = 5..10, "
        "random thrusts hover ± 30 %",
        "episodes": config.episodes,
        "spread": DEFAULT_SPREAD,
        "median_us": {name: statistics.median(v) * 1e6 for name, v in times.items()},
        "p95_us": {name: float(np.percentile(v, 95)) * 1e6 for name, v in times.items()},
        "ipopt_over_layer": statistics.median(ratios) if ratios else math.nan,
        "violation_median": {name: float(np.median(v)) for name, v in violations.items()},
        "violation_p95": {name: float(np.percentile(v, 95)) for name, v in violations.items()},
        "max_thrust_over_hover": thrust,
        "layer_statuses": statuses,
    }


def run(config: NonlinearConfig) -> FigureResult:
    """The nonlinear figure: measure, then its ratio, targets, table and summary."""
    r = measure(config)
    med, p95 = r["median_us"], r["p95_us"]
    vmed, vp95 = r["violation_median"], r["violation_p95"]
    ratio = r["ipopt_over_layer"]
    equal_or_lower = vp95["layer"] <= max(vp95["ipopt"], 1e-9)
    targets = (
        Target(
            "nonlinear_vs_ipopt",
            "nonlinear layer per step >= 5x faster than an IPOPT safety filter",
            ratio,
            5.0,
            ">=",
            f"violation p95 {vp95['layer']:.2g} (layer) vs {vp95['ipopt']:.2g} (IPOPT)"
            + ("" if equal_or_lower else ": the layer's is HIGHER"),
        ),
        Target(
            "nonlinear_violation_p95",
            "nonlinear violation on the model, 95th percentile over episodes <= 1e-6",
            vp95["layer"],
            1e-6,
            "<=",
            f"median {vmed['layer']:.2g}",
        ),
    )
    table = Table(
        ("filter", "median µs", "p95 µs", "violation median", "violation p95", "max thrust/hover"),
        tuple(
            (name, med[name], p95[name], vmed[name], vp95[name], r["max_thrust_over_hover"][name])
            for name in ("layer", "ipopt")
        ),
    )
    summary = (
        SummaryRow(
            "nonlinear step (quadrotor)",
            f"{med['layer']:.3g} µs",
            "IPOPT safety filter",
            f"{med['ipopt']:.3g} µs",
            f"{ratio:.3g}x",
        ),
    )
    return FigureResult(
        heading=f"Nonlinear safety layer per step ({r['episodes']} episodes; {r['problem']})",
        ratios={"ipopt_over_layer": ratio},
        targets=targets,
        tables=(table,),
        summary=summary,
        notes=("", f"Layer statuses: {r['layer_statuses']}."),
        record=r,
    )


FIGURE = Figure(
    name="nonlinear",
    order=70,
    description="the nonlinear safety layer per step against an IPOPT safety filter (quadrotor)",
    sizes=Sizes(
        full=NonlinearConfig(episodes=40),
        quick=NonlinearConfig(episodes=8),
        tiny=NonlinearConfig(episodes=1),
    ),
    run=run,
)


__all__ = ["FIGURE", "IpoptFilter", "NonlinearConfig", "measure", "run"]
