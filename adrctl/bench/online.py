"""Figure 1: the online correction of one step, ADR against the alternatives.

All methods return the same action: the Euclidean projection of the policy action `a` onto the
actions from which every remaining constraint can still be met, `{a : Na a + Ns x + n1 = 0}`
(ADR's stacked constraint at the stage). They differ in what they do per step:

- `adr`: `ADRPlan.correct(t, x, a)`, input checks included (one mat-vec on `[a; x; 1]`).
- `matvec`: the floor, one bare numpy mat-vec `W @ v` of the same size: `W = [M K k]` of shape
  (nu, nu + nx + 1), `v = [a; x; 1]` prepared in advance (`matvec_dot`: the same as `W.dot(v)`,
  which skips the `@` operator's dispatch and is what `correct` calls).
- `qp`: the OptLayer-style layer, the projection solved per step as a QP through
  `qpsolvers.solve_qp` (P = I, q = -a, A = the non-zero rows of Na, b = -(Ns x + n1)) with the
  fastest installed backend (all are timed once, the fastest is used).
- `dalal`: the closed-form safety layer of Dalal et al. (2018) for one linear constraint
  `g^T a + c(x) = 0`: `a - lambda g` with `lambda = (g^T a + c(x)) / (g^T g)`, `g` the one non-zero
  row of Na, `c(x)` its row of `Ns x + n1` (bare numpy, no input checks). Only where the stacked
  constraint has a single non-zero row (keep straight, the single-row random problem).
- `kkt_resolve`: the MPC-style safety filter, a full-horizon re-solve per step:
  `min ||u_t - a||^2 + eps sum_{j>t} ||u_j||^2` over the remaining horizon subject to the dynamics
  from `x` and every remaining constraint, by `adrctl.solvers.solve_kkt` (built and solved
  from scratch each step, as the filter must when x and a change; the variable is shifted,
  `u_t = a + v`, because `solve_kkt` takes no linear cost term). `eps = 1e-9` makes the future
  actions unique and moves `u_t` by O(eps).
- `kkt_prefactored`: the same KKT system with its matrix factorised once per stage (sparse LU)
  so that a step is one right-hand side and one back-substitution: the fastest form of that
  filter, reported for information (no target).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import qpsolvers
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from adrctl._validation import FloatArray
from adrctl.bench._timing import Method, compare
from adrctl.bench.figure import Figure, FigureResult, Sizes, SummaryRow, Table, Target, worst
from adrctl.bench.problems import Problem, online_problems, rollout_states
from adrctl.errors import SolverError
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.solvers.adr import ADRPlan
from adrctl.solvers.kkt import solve_kkt
from adrctl.solvers.lexqp import DEFAULT_OPTIONS

#: Weight of the future actions in the KKT filters (makes them unique; biases u_t by O(eps)).
KKT_EPS = 1e-9

_SPARSE_BACKENDS = frozenset({"clarabel", "osqp", "scs", "highs", "piqp", "proxqp"})


def _stage_rows(plan: ADRPlan, k: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The non-zero rows of the stacked constraint `Na a + Ns x + n1 = 0` at stage k."""
    Na, Ns, n1 = plan.Na[k], plan.Ns[k], plan.n1[k]
    keep = np.any(Na != 0.0, axis=1)
    return (
        np.ascontiguousarray(Na[keep]),
        np.ascontiguousarray(Ns[keep]),
        np.ascontiguousarray(n1[keep]),
    )


class QPProjection:
    """Per-step QP projection of `a` onto `{a : Na a + Ns x + n1 = 0}` through qpsolvers.

    Args:
        plan: the ADR plan whose stacked constraint is used (zero rows dropped).
        t: the stage (absolute time).
        solver: a name in `qpsolvers.available_solvers`; tolerances of
            `adrctl.solvers.lexqp.DEFAULT_OPTIONS`.
    """

    def __init__(self, plan: ADRPlan, t: int, solver: str) -> None:
        if solver not in qpsolvers.available_solvers:
            raise SolverError(
                f"solver: expected one of {qpsolvers.available_solvers}, got {solver!r}"
            )
        self.solver = solver
        self.options = dict(DEFAULT_OPTIONS.get(solver, {}))
        A, self.Ns, self.n1 = _stage_rows(plan, t - plan.t0)
        eye = np.eye(plan.nu)
        if solver in _SPARSE_BACKENDS:
            self.P: Any = sp.csc_matrix(eye)
            self.A: Any = sp.csc_matrix(A)
        else:
            self.P, self.A = eye, A

    def __call__(self, x: FloatArray, a: FloatArray) -> FloatArray:
        """The projected action (raises `SolverError` when the backend finds none)."""
        out = qpsolvers.solve_qp(
            self.P, -a, A=self.A, b=-(self.Ns @ x + self.n1), solver=self.solver, **self.options
        )
        if out is None:
            raise SolverError(f"qpsolvers/{self.solver} found no solution")
        return np.asarray(out, dtype=np.float64)


class DalalLayer:
    """Closed-form single-constraint safety layer (Dalal et al., 2018), equality form.

    For one linear constraint `g^T a + c(x) = 0` with `c(x) = w^T x + c0`:
    `a* = a - lambda* g`, `lambda* = (g^T a + c(x)) / (g^T g)`.

    Raises:
        SolverError: the stacked constraint at `t` has not exactly one non-zero row.
    """

    def __init__(self, plan: ADRPlan, t: int) -> None:
        A, Ns, n1 = _stage_rows(plan, t - plan.t0)
        if A.shape[0] != 1:
            raise SolverError(
                f"DalalLayer: expected one non-zero constraint row at t={t}, found {A.shape[0]}"
            )
        self.g = A[0].copy()
        self.w = Ns[0].copy()
        self.c0 = float(n1[0])
        self.inv_gg = 1.0 / float(self.g @ self.g)

    def __call__(self, x: FloatArray, a: FloatArray) -> FloatArray:
        """The corrected action `a - lambda* g`."""
        g = self.g
        lam = (g.dot(a) + self.w.dot(x) + self.c0) * self.inv_gg
        out: FloatArray = a - lam * g
        return out


def _tail(
    constraints: LinearConstraints, k: int, shift_g1: FloatArray | None = None
) -> LinearConstraints:
    """Stages k..T-1 and the terminal rows; stage k's offset replaced by `shift_g1` if given."""
    g1 = list(constraints.g1[k:])
    if shift_g1 is not None:
        g1[0] = shift_g1
    return LinearConstraints(
        constraints.Gs[k:],
        constraints.Ga[k:],
        g1,
        constraints.GsT,
        constraints.g1T,
        nx=constraints.nx,
        nu=constraints.nu,
    )


class KKTResolve:
    """MPC-style safety filter: `solve_kkt` over the remaining horizon, from scratch, per step.

    Minimises `||u_t - a||^2 + eps sum_{j>t} ||u_j||^2` subject to the dynamics from `x` and all
    remaining constraints, with `u_t = a + v` (cost `||v||^2`), and returns `u_t`.
    """

    def __init__(self, plan: ADRPlan, t: int, eps: float = KKT_EPS) -> None:
        self.k = k = t - plan.t0
        self.constraints = plan.constraints
        self.steps = plan.dynamics[k:]
        n = len(self.steps)
        nx, nu = plan.nx, plan.nu
        self.Q = np.zeros((nx, nx))
        self.R = [np.eye(nu)] + [eps * np.eye(nu)] * (n - 1)

    def __call__(self, x: FloatArray, a: FloatArray) -> FloatArray:
        """The filtered action u_t."""
        lc, k = self.constraints, self.k
        d0 = self.steps[0]
        dyn = [LinearDynamics(d0.Fs, d0.Fa, d0.f1 + d0.Fa @ a), *self.steps[1:]]
        cons = _tail(lc, k, lc.g1[k] + lc.Ga[k] @ a)
        traj = solve_kkt(dyn, cons, self.Q, self.R, self.Q, x)
        out: FloatArray = traj.us[0] + a
        return out


class KKTPrefactored:
    """The KKT system of `KKTResolve` with its matrix factorised once (sparse LU, SuperLU).

    Variables `z = [x_t..x_T, u_t..u_{T-1}]`; rows: `x_t = x`, the dynamics, the remaining stage
    rows (stage t's state-only rows are fixed by `x` and left out) and the terminal rows. A step
    sets `x` and `a` in the right-hand side and back-substitutes.

    Raises:
        SolverError: dependent constraint rows (the KKT matrix is singular).
    """

    def __init__(self, plan: ADRPlan, t: int, eps: float = KKT_EPS) -> None:
        k = t - plan.t0
        lc = plan.constraints
        steps = plan.dynamics[k:]
        N = len(steps)
        nx, nu = plan.nx, plan.nu
        nz = (N + 1) * nx + N * nu
        self.nz = nz

        def xs(j: int) -> slice:
            return slice(j * nx, (j + 1) * nx)

        def us(j: int) -> slice:
            start = (N + 1) * nx + j * nu
            return slice(start, start + nu)

        rows: list[FloatArray] = []
        rhs: list[FloatArray] = []

        def add(blocks: list[tuple[slice, FloatArray]], b: FloatArray) -> None:
            row = np.zeros((b.shape[0], nz))
            for sl, block in blocks:
                row[:, sl] = block
            rows.append(row)
            rhs.append(b)

        add([(xs(0), np.eye(nx))], np.zeros(nx))  # x_t = x, filled per step
        for j, d in enumerate(steps):
            add([(xs(j + 1), np.eye(nx)), (xs(j), -d.Fs), (us(j), -d.Fa)], d.f1.copy())
        for j in range(N):
            Gs, Ga, g1 = lc.Gs[k + j], lc.Ga[k + j], lc.g1[k + j]
            if j == 0:  # state-only rows at the current stage are fixed by x
                keep = np.any(Ga != 0.0, axis=1)
                Gs, Ga, g1 = Gs[keep], Ga[keep], g1[keep]
            if Gs.shape[0]:
                add([(xs(j), Gs), (us(j), Ga)], -g1)
        if lc.GsT.shape[0]:
            add([(xs(N), lc.GsT)], -lc.g1T)
        A = np.vstack(rows)
        if np.linalg.matrix_rank(A) < A.shape[0]:
            raise SolverError("KKTPrefactored: dependent constraint rows (singular KKT matrix)")
        h = np.zeros(nz)
        h[us(0)] = 2.0
        for j in range(1, N):
            h[us(j)] = 2.0 * eps
        As = sp.csc_matrix(A)
        kkt = sp.bmat([[sp.diags(h), As.T], [As, None]], format="csc")
        self.lu = spla.splu(kkt)
        self.rhs0 = np.concatenate([np.zeros(nz), np.concatenate(rhs)])
        self.u0 = slice(us(0).start, us(0).stop)
        self.x0 = slice(nz, nz + nx)

    def __call__(self, x: FloatArray, a: FloatArray) -> FloatArray:
        """The filtered action u_t."""
        rhs = self.rhs0.copy()
        rhs[self.u0] = 2.0 * a
        rhs[self.x0] = x
        out: FloatArray = self.lu.solve(rhs)[self.u0]
        return out


@dataclass
class OnlineCase:
    """One problem of figure 1: the plan, the timed stage and its alternative layers."""

    problem: Problem
    plan: ADRPlan
    t: int
    states: FloatArray
    actions: FloatArray
    layers: dict[str, Callable[[FloatArray, FloatArray], FloatArray]] = field(default_factory=dict)
    qp_backends: dict[str, QPProjection] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)

    def adr(self, x: FloatArray, a: FloatArray) -> FloatArray:
        """ADR's correction at the case's stage."""
        return self.plan.correct(self.t, x, a)


def build_case(problem: Problem, *, samples: int = 8, seed: int = 0) -> OnlineCase:
    """Plan `problem`, pick its stage and set up every alternative layer.

    The timed stage is the first constrained stage (rank > 0) after t = 0, so that the
    stage has its state-only rows too and the KKT re-solve a long remaining horizon. States
    are sampled from ADR rollouts (they meet the state-only rows), actions are standard normal.
    """
    plan = ADRPlan(problem.dynamics, problem.constraints)
    ranked = [k for k in range(plan.horizon) if plan.rank[k] > 0]
    if not ranked:
        raise SolverError(f"{problem.name}: no constrained stage to time")
    t = next((k for k in ranked if k >= 1), ranked[0])
    rng = np.random.default_rng(seed)
    states = rollout_states(plan, problem.x0, rng, samples)[:, t, :]
    actions = rng.standard_normal((samples, plan.nu))
    case = OnlineCase(problem, plan, t, states, actions)
    for name in qpsolvers.available_solvers:
        case.qp_backends[name] = QPProjection(plan, t, name)
    try:
        case.layers["dalal"] = DalalLayer(plan, t)
    except SolverError as exc:
        case.skipped["dalal"] = str(exc)
    case.layers["kkt_resolve"] = KKTResolve(plan, t)
    case.layers["kkt_prefactored"] = KKTPrefactored(plan, t)
    return case


def agreement(case: OnlineCase) -> dict[str, float]:
    """Largest difference `max |layer(x, a) - adr(x, a)|` over the case's samples, per layer.

    Relative to `1 + |adr|` (the inf-norm); QP backends appear as `qp:<name>`.
    """
    layers: dict[str, Callable[[FloatArray, FloatArray], FloatArray]] = dict(case.layers)
    layers.update({f"qp:{n}": f for n, f in case.qp_backends.items()})
    out: dict[str, float] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name, layer in layers.items():
            worst = 0.0
            for x, a in zip(case.states, case.actions, strict=True):
                ref = case.adr(x, a)
                try:
                    got = layer(x, a)
                except SolverError:
                    worst = math.inf
                    break
                diff = float(np.max(np.abs(got - ref))) / (1.0 + float(np.max(np.abs(ref))))
                if not math.isfinite(diff):  # a NaN action (max would drop it) or inf
                    worst = math.inf
                    break
                worst = max(worst, diff)
            out[name] = worst
    return out


def _fastest_backend(case: OnlineCase, rounds: int, batch_seconds: float) -> dict[str, float]:
    """Median µs per call of the QP projection with every installed backend (side by side)."""
    x, a = case.states[0], case.actions[0]
    methods = {
        name: Method("qp(x, a)", {"qp": qp, "x": x, "a": a})
        for name, qp in case.qp_backends.items()
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        timings = compare(methods, rounds=rounds, batch_seconds=batch_seconds)
    return {name: timings.median(name) * 1e6 for name in methods}


@dataclass(frozen=True)
class OnlineConfig:
    """Sizes of the online figure."""

    rounds: int
    """Interleaved rounds of the compared methods."""
    backend_rounds: int
    """Rounds of the QP backend selection."""
    batch_seconds: float
    """Target duration of one timed batch of calls [s]."""
    samples: int
    """(x, a) samples of the agreement check."""


def measure(config: OnlineConfig) -> dict[str, Any]:
    """The online figure's record on every online problem: µs per call, ratios, agreement."""
    rounds, backend_rounds = config.rounds, config.backend_rounds
    batch_seconds, samples = config.batch_seconds, config.samples
    out: dict[str, Any] = {}
    for problem in online_problems():
        case = build_case(problem, samples=samples)
        plan, t = case.plan, case.t
        backends = _fastest_backend(case, backend_rounds, batch_seconds)
        best = min(backends, key=backends.__getitem__)
        x, a = case.states[0], case.actions[0]
        amap = plan.affine_map(t)
        W = np.ascontiguousarray(np.hstack([amap.M, amap.K, amap.k[:, None]]))
        v = np.concatenate([a, x, [1.0]])
        env: dict[str, Any] = {"plan": plan, "t": t, "x": x, "a": a, "W": W, "v": v}
        env["qp"] = case.qp_backends[best]
        env.update(case.layers)
        methods = {
            "adr": Method("plan.correct(t, x, a)", env),
            "matvec": Method("W @ v", env),
            "matvec_dot": Method("W.dot(v)", env),
            "qp": Method("qp(x, a)", env),
        }
        for name in ("dalal", "kkt_prefactored", "kkt_resolve"):
            if name in case.layers:
                methods[name] = Method(f"{name}(x, a)", env)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tm = compare(methods, rounds=rounds, batch_seconds=batch_seconds)
        ratios: dict[str, float | None] = {
            "adr_over_matvec": tm.ratio("adr", "matvec"),
            "adr_over_matvec_dot": tm.ratio("adr", "matvec_dot"),
            "qp_over_adr": tm.ratio("qp", "adr"),
            "dalal_over_adr": tm.ratio("dalal", "adr") if "dalal" in methods else None,
            "kkt_resolve_over_adr": tm.ratio("kkt_resolve", "adr"),
            "kkt_prefactored_over_adr": tm.ratio("kkt_prefactored", "adr"),
        }
        out[problem.name] = {
            "description": problem.description,
            "stage": t,
            "remaining_horizon": plan.horizon - t,
            "stacked_rows": int(plan.Na[t].shape[0]),
            "nonzero_rows": int(np.count_nonzero(np.any(plan.Na[t] != 0.0, axis=1))),
            "rank": int(plan.rank[t]),
            "nx": plan.nx,
            "nu": plan.nu,
            "median_us": {name: tm.median(name) * 1e6 for name in methods},
            "spread_iqr": {name: tm.spread(name) for name in methods},
            "calls_per_batch": dict(tm.number),
            "rounds": rounds,
            "ratios": ratios,
            "qp_backend": best,
            "qp_backends_median_us": backends,
            "skipped": dict(case.skipped),
            "agreement": agreement(case),
        }
    return out


def _targets(record: dict[str, Any]) -> tuple[Target, ...]:
    def ratio(name: str) -> dict[str, float | None]:
        return {problem: r["ratios"][name] for problem, r in record.items()}

    v, where = worst(ratio("adr_over_matvec"), True)
    vd, _ = worst(ratio("adr_over_matvec_dot"), True)
    qp, qp_where = worst(ratio("qp_over_adr"), False)
    dalal, dalal_where = worst(ratio("dalal_over_adr"), False)
    kkt, kkt_where = worst(ratio("kkt_resolve_over_adr"), False)
    lu, lu_where = worst(ratio("kkt_prefactored_over_adr"), False)
    backends = {problem: r["qp_backend"] for problem, r in record.items()}
    return (
        Target(
            "correct_vs_matvec",
            "correct() <= 4x one bare mat-vec W @ v (input checks included)",
            v,
            4.0,
            "<=",
            f"worst problem: {where}; against W.dot(v) (no @ dispatch) the worst is {vd:.2f}x",
        ),
        Target(
            "correct_vs_qp",
            ">= 5x faster than the per-step QP projection (qpsolvers, fastest backend)",
            qp,
            5.0,
            ">=",
            f"worst problem: {qp_where}; fastest backends: {backends}",
        ),
        Target(
            "correct_vs_dalal",
            "no slower than the closed-form single-constraint layer (Dalal et al. 2018)",
            dalal,
            1.0,
            ">=",
            f"time(dalal) / time(adr), worst problem: {dalal_where} (single-row problems only)",
        ),
        Target(
            "correct_vs_kkt",
            ">= 100x faster than the per-step full-horizon KKT re-solve",
            kkt,
            100.0,
            ">=",
            f"worst problem: {kkt_where}; against a pre-factorised KKT (back-substitution only) "
            f"the worst is {lu:.1f}x ({lu_where})",
        ),
    )


def _summary(record: dict[str, Any]) -> tuple[SummaryRow, ...]:
    rows: list[SummaryRow] = []
    for name, r in record.items():
        mu, ra = r["median_us"], r["ratios"]
        what, adr = f"one step, {name}", f"{mu['adr']:.3g} µs"
        alternatives = [
            ("one bare mat-vec W @ v (floor)", mu["matvec"], f"ADR {ra['adr_over_matvec']:.3g}x"),
            (f"QP projection, qpsolvers/{r['qp_backend']}", mu["qp"], ra["qp_over_adr"]),
            ("Dalal et al. closed form", mu.get("dalal"), ra.get("dalal_over_adr")),
            ("KKT re-solve, solve_kkt", mu["kkt_resolve"], ra["kkt_resolve_over_adr"]),
            ("KKT, pre-factorised LU", mu["kkt_prefactored"], ra["kkt_prefactored_over_adr"]),
        ]
        for label, value, ratio in alternatives:
            if value is None:
                continue
            shown = ratio if isinstance(ratio, str) else f"{ratio:.3g}x ADR's time"
            rows.append(SummaryRow(what, adr, label, f"{value:.3g} µs", shown))
            what, adr = "", ""
    return tuple(rows)


def _tables(record: dict[str, Any]) -> tuple[Table, ...]:
    times = tuple(
        (
            name,
            f"{r['nx']}/{r['nu']}/{r['nonzero_rows']}",
            r["median_us"]["adr"],
            r["median_us"]["matvec"],
            r["median_us"]["matvec_dot"],
            f"{r['median_us']['qp']:.3g} ({r['qp_backend']})",
            r["median_us"].get("dalal"),
            r["median_us"]["kkt_prefactored"],
            r["median_us"]["kkt_resolve"],
        )
        for name, r in record.items()
    )
    ratios = tuple(
        (
            name,
            r["ratios"]["adr_over_matvec"],
            r["ratios"]["adr_over_matvec_dot"],
            r["ratios"]["qp_over_adr"],
            r["ratios"]["dalal_over_adr"],
            r["ratios"]["kkt_prefactored_over_adr"],
            r["ratios"]["kkt_resolve_over_adr"],
            max(r["agreement"].values()),
        )
        for name, r in record.items()
    )
    return (
        Table(
            ("problem", "nx/nu/rows", "ADR", "W @ v", "W.dot(v)", "QP", "Dalal", "KKT LU", "KKT"),
            times,
        ),
        Table(
            (
                "problem",
                "ADR / W@v",
                "ADR / W.dot",
                "QP / ADR",
                "Dalal / ADR",
                "KKT LU / ADR",
                "KKT / ADR",
                "max diff",
            ),
            ratios,
            caption="Ratios (how many times ADR's time; first column: ADR over the floor):",
        ),
    )


def run(config: OnlineConfig) -> FigureResult:
    """The online figure: measure, then its ratios, targets, tables and summary."""
    record = measure(config)
    ratios = {
        f"{problem}.{name}": value
        for problem, r in record.items()
        for name, value in r["ratios"].items()
        if value is not None
    }
    return FigureResult(
        heading="Online correction per step (median µs per call)",
        ratios=ratios,
        targets=_targets(record),
        tables=_tables(record),
        summary=_summary(record),
        record=record,
    )


FIGURE = Figure(
    name="online",
    order=10,
    description="one step's correction: ADR against a QP projection, a KKT re-solve, Dalal, "
    "a bare mat-vec",
    sizes=Sizes(
        full=OnlineConfig(rounds=61, backend_rounds=31, batch_seconds=5e-4, samples=32),
        quick=OnlineConfig(rounds=21, backend_rounds=11, batch_seconds=5e-4, samples=8),
        tiny=OnlineConfig(rounds=3, backend_rounds=2, batch_seconds=1e-4, samples=4),
    ),
    run=run,
)


__all__ = [
    "FIGURE",
    "KKT_EPS",
    "DalalLayer",
    "KKTPrefactored",
    "KKTResolve",
    "OnlineCase",
    "OnlineConfig",
    "QPProjection",
    "agreement",
    "build_case",
    "measure",
    "run",
]
