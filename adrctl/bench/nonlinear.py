"""Figure 8: the nonlinear safety layer per step against an IPOPT safety filter of the same problem.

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

from adrctl.bench._timing import Method, compare
from adrctl.bench.figure import Figure, FigureResult, Sizes, SummaryRow, Table, Target
from adrctl.models import hover_thrust, planar_quadrotor, quadrotor_altitude
from adrctl.models.constraints import ConstraintSchedule
from adrctl.models.horizon import Evaluator, HorizonFunctions
from adrctl.models.symbolic import SymbolicModel
from adrctl.solvers.nonlinear import DEFAULT_SPREAD, NonlinearSafetyLayer


@dataclass(frozen=True)
class NonlinearConfig:
    """Sizes of the nonlinear figure."""

    episodes: int
    """Quadrotor episodes of 20 steps, each filter on the same policy actions."""
    seed: int = 0
    """Seed of the policy's random thrusts."""
    map_rounds: int = 15
    """Interleaved rounds of the Function.map comparison."""
    map_batch_seconds: float = 2e-3
    """Target duration of one timed batch of that comparison [s]."""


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
        self.evaluation_seconds = 0.0
        """Time the last solve spent in its CasADi function evaluations (IPOPT's statistics)."""

    def reset(self) -> None:
        """Forget the warm start."""
        self._guess = None

    def correct(self, t: int, x: np.ndarray, a: np.ndarray) -> np.ndarray:
        """The filter's action at step t (warm-started from the previous solution, shifted)."""
        nu, n = self.model.nu, self.horizon - t
        guess = np.tile(a, n) if self._guess is None else self._guess
        sol = self.solvers[t](x0=guess, p=np.concatenate([x, a]), lbg=0.0, ubg=0.0)
        U = np.array(sol["x"]).ravel()
        stats = self.solvers[t].stats()
        self.evaluation_seconds = sum(
            v for key, v in stats.items() if key.startswith("t_wall_nlp_") and math.isfinite(v)
        )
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
    compiled = NonlinearSafetyLayer(model, schedule, compile=True).prepare()
    ipopt = IpoptFilter(model, schedule, DEFAULT_SPREAD)
    rng = np.random.default_rng(config.seed)
    filters: dict[str, Any] = {
        "layer": layer.correct,
        "compiled": compiled.correct,
        "ipopt": ipopt.correct,
    }
    times: dict[str, list[float]] = {name: [] for name in [*filters, "ipopt_internal"]}
    violations: dict[str, list[float]] = {name: [] for name in filters}
    thrust = dict.fromkeys(filters, 0.0)
    statuses: dict[str, dict[str, int]] = {"layer": {}, "compiled": {}}
    for episode in range(config.episodes):
        layer.reset()
        compiled.reset()
        ipopt.reset()
        states = {name: [np.zeros(6)] for name in filters}
        for t in range(schedule.horizon):
            a = hover * rng.uniform(0.7, 1.3, 2)
            names = list(filters)
            shift = (episode + t) % len(names)
            order = names[shift:] + names[:shift]
            for name in order:
                x = states[name][-1]
                start = time.perf_counter_ns()
                out = filters[name](t, x, a)
                times[name].append((time.perf_counter_ns() - start) * 1e-9)
                if name == "ipopt":
                    times["ipopt_internal"].append(times[name][-1] - ipopt.evaluation_seconds)
                else:
                    counts = statuses[name]
                    counts[out.status] = counts.get(out.status, 0) + 1
                    out = out.action
                thrust[name] = max(thrust[name], float(np.max(out)) / hover)
                states[name].append(model.step(x, out))
        for name in filters:
            violations[name].append(_violation(np.array(states[name])))

    def ratio(num: str, den: str) -> float:
        per_step = [i / m for i, m in zip(times[num], times[den], strict=True) if m > 0]
        return statistics.median(per_step) if per_step else math.nan

    return {
        "problem": "planar quadrotor, pz = 1 at t = 20, theta = 0 at t = 5..10, "
        "random thrusts hover ± 30 %",
        "episodes": config.episodes,
        "spread": DEFAULT_SPREAD,
        "median_us": {name: statistics.median(v) * 1e6 for name, v in times.items()},
        "p95_us": {name: float(np.percentile(v, 95)) * 1e6 for name, v in times.items()},
        "ipopt_over_layer": ratio("ipopt", "layer"),
        "ipopt_over_compiled": ratio("ipopt", "compiled"),
        "ipopt_internal_over_compiled": ratio("ipopt_internal", "compiled"),
        "violation_median": {name: float(np.median(v)) for name, v in violations.items()},
        "violation_p95": {name: float(np.percentile(v, 95)) for name, v in violations.items()},
        "max_thrust_over_hover": thrust,
        "layer_statuses": statuses,
    }


def map_comparison(rounds: int, batch_seconds: float) -> dict[str, Any]:
    """The horizon's linearisation at stage 0 two ways, timed side by side [µs per call].

    - `condensed`: the layer's one call of `HorizonFunctions.residual(0)` (rows, condensed
      Jacobian, states) through the buffer interface;
    - `mapped`: a `Function.mapaccum` rollout and the stage Jacobians `(A_j, B_j)` of every
      step through `Function.map`, in one MX function through the same interface, then the
      state sensitivities `dx_j / dU` chained in numpy (what the condensed Jacobian is made of;
      the constraint rows are not even applied, so this is a lower bound of that design);
    - `mapped_calls`: the mapped function's call alone, without the chaining.

    Both give the same sensitivities (`agreement`: the largest difference of the terminal
    state's sensitivity, against the condensed Jacobian's altitude row).
    """
    model = planar_quadrotor()
    schedule = quadrotor_altitude(model)
    functions = HorizonFunctions(model, schedule)
    nx, nu, n = model.nx, model.nu, schedule.horizon
    step: Any = model.function()
    xs, us = cs.MX.sym("x", nx), cs.MX.sym("U", nu, n)
    stage = cs.Function(
        "stage",
        [model.x, model.u],
        [cs.jacobian(step(model.x, model.u), v) for v in (model.x, model.u)],
    ).map(n)
    states = step.mapaccum(n)(xs, us)
    A, B = stage(cs.horzcat(xs, states[:, :-1]), us)
    mapped = Evaluator(cs.Function("mapped", [xs, us], [cs.densify(e) for e in (states, A, B)]))
    condensed = Evaluator(functions.residual(0))
    x0 = np.zeros(nx)
    U = hover_thrust() * (1.0 + 0.1 * np.sin(np.arange(n * nu)))

    def chained() -> np.ndarray:
        _, A_, B_ = mapped.evaluate(x0, U)
        S = np.zeros((nx, n * nu))
        for j in range(n):
            S = A_[:, j * nx : (j + 1) * nx] @ S
            S[:, j * nu : (j + 1) * nu] += B_[:, j * nu : (j + 1) * nu]
        return S

    env = {"condensed": condensed, "mapped": mapped, "chained": chained, "x0": x0, "U": U}
    tm = compare(
        {
            "condensed": Method("condensed.evaluate(x0, U)", env),
            "mapped": Method("chained()", env),
            "mapped_calls": Method("mapped.evaluate(x0, U)", env),
        },
        rounds=rounds,
        batch_seconds=batch_seconds,
    )
    terminal = chained()[1]  # d pz_T / dU
    J = condensed.evaluate(x0, U)[1]
    return {
        "median_us": {
            name: tm.median(name) * 1e6 for name in ("condensed", "mapped", "mapped_calls")
        },
        "mapped_over_condensed": tm.ratio("mapped", "condensed"),
        "agreement": float(np.max(np.abs(terminal - J[-1]))),
    }


def run(config: NonlinearConfig) -> FigureResult:
    """The nonlinear figure: measure, then its ratios, targets, tables and summary."""
    r = measure(config)
    mapping = map_comparison(config.map_rounds, config.map_batch_seconds)
    r["map_comparison"] = mapping
    med, p95 = r["median_us"], r["p95_us"]
    vmed, vp95 = r["violation_median"], r["violation_p95"]

    def note(layer: str) -> str:
        lower = vp95[layer] <= max(vp95["ipopt"], 1e-9)
        return f"violation p95 {vp95[layer]:.2g} (layer) vs {vp95['ipopt']:.2g} (IPOPT)" + (
            "" if lower else ": the layer's is HIGHER"
        )

    targets = (
        Target(
            "nonlinear_vs_ipopt",
            "compiled nonlinear layer per step >= 5x faster than an IPOPT safety filter, "
            "IPOPT's CasADi function evaluations not counted",
            r["ipopt_internal_over_compiled"],
            5.0,
            ">=",
            note("compiled") + f"; {r['ipopt_over_compiled']:.3g}x with them counted",
        ),
        Target(
            "nonlinear_vs_ipopt_vm",
            "nonlinear layer per step >= 5x faster than an IPOPT safety filter, both through "
            "CasADi's virtual machine (the defaults)",
            r["ipopt_over_layer"],
            5.0,
            ">=",
            note("layer"),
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
    labels = {
        "layer": "layer (CasADi VM)",
        "compiled": "layer, compile=True",
        "ipopt": "IPOPT (CasADi VM)",
    }
    rows: list[tuple[Any, ...]] = [
        (labels[name], med[name], p95[name], vmed[name], vp95[name],
         r["max_thrust_over_hover"][name])
        for name in ("layer", "compiled", "ipopt")
    ]  # fmt: skip
    rows.append(
        ("IPOPT without its function evaluations", med["ipopt_internal"], p95["ipopt_internal"],
         None, None, None)
    )  # fmt: skip
    table = Table(
        ("filter", "median µs", "p95 µs", "violation median", "violation p95", "max thrust/hover"),
        tuple(rows),
    )
    mm = mapping["median_us"]
    map_table = Table(
        ("linearisation of the horizon (stage 0)", "µs per call"),
        (
            ("condensed SX function, one call (the layer's)", mm["condensed"]),
            ("Function.map stage Jacobians + numpy chaining", mm["mapped"]),
            ("  the mapped call alone", mm["mapped_calls"]),
        ),
        caption="Function.map against the condensed function (sensitivities agree to "
        f"{mapping['agreement']:.1e}):",
    )
    summary = (
        SummaryRow(
            "nonlinear step (quadrotor)",
            f"{med['layer']:.3g} µs ({med['compiled']:.3g} compiled)",
            "IPOPT safety filter",
            f"{med['ipopt']:.3g} µs ({med['ipopt_internal']:.3g} without evaluations)",
            f"{r['ipopt_over_layer']:.3g}x ({r['ipopt_internal_over_compiled']:.3g}x compiled, "
            "evaluations not counted)",
        ),
    )
    return FigureResult(
        heading=f"Nonlinear safety layer per step ({r['episodes']} episodes; {r['problem']})",
        ratios={
            "ipopt_over_layer": r["ipopt_over_layer"],
            "ipopt_over_compiled": r["ipopt_over_compiled"],
            "ipopt_internal_over_compiled": r["ipopt_internal_over_compiled"],
            "mapped_over_condensed": mapping["mapped_over_condensed"],
        },
        targets=targets,
        tables=(table, map_table),
        summary=summary,
        notes=("", f"Layer statuses: {r['layer_statuses']}."),
        record=r,
    )


FIGURE = Figure(
    name="nonlinear",
    order=80,
    description="the nonlinear safety layer per step against an IPOPT safety filter (quadrotor)",
    sizes=Sizes(
        full=NonlinearConfig(episodes=40),
        quick=NonlinearConfig(episodes=8),
        tiny=NonlinearConfig(episodes=1, map_rounds=3, map_batch_seconds=2e-4),
    ),
    run=run,
)


__all__ = ["FIGURE", "IpoptFilter", "NonlinearConfig", "map_comparison", "measure", "run"]
