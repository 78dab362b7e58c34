"""Validate ADR against equality-constrained LQR and the full KKT solve (`adrctl validate`).

Per seed (a new initial state, goal or random problem) the figures are:

(i)   `lqr_kkt_xs`, `lqr_kkt_us`, `lqr_kkt_cost`: ConstrainedLQR vs solve_kkt, max difference of
      states and actions (relative to max(1, max |.|)) and of the cost (relative to max(1, |J|));
(ii)  `violation_lqr`, `violation_kkt`, `violation_adr`: worst constraint violation (2-norm per
      stage) of the LQR rollout, the KKT solution and of ADR-corrected random-action rollouts;
(iii) `adr_fixed_point`: max |plan.correct(t, x*_t, u*_t) - u*_t| along the optimal trajectory
      (every feasible trajectory meets the stacked constraint, so the optimum is a fixed point);
(iv)  `adr_lqr_constraint_part`: max |P' plan.correct(t, x*_t, a) - P' u*_t| for random actions a,
      P = plan.P[t]: ADR's constraint part of the action equals the LQR's at the same state.

Each figure is the maximum over seeds and passes when it is at most its tolerance.

Your own problem: `validate(dynamics, constraints, Q, R, Qf, x0s)` runs the same four figures on
your linear data, one "seed" per initial state of `x0s`.

Nonlinear models (`validate(model, schedule, Q, R, Qf, x0s)` with a `SymbolicModel` and a
`ConstraintSchedule`, and the built-in `model="quadrotor"`): the reference is a CasADi
`Opti`/IPOPT solve of the same equality-constrained optimal-control problem
(`min sum x'Qx + u'Ru + x_T'Qf x_T` on the model's dynamics and constraints) and the figures are

(i)   `nlp_violation`: worst constraint violation of the NLP optimum on the model;
(ii)  `violation_layer`: worst violation on the model of `NonlinearSafetyLayer`-corrected
      random-action rollouts (actions around the optimum's);
(iii) `layer_fixed_point`: max |layer.correct(t, x*_t, u*_t) - u*_t| (relative) along the
      optimum, with `spread = 0` (the optimum is feasible, so its action needs no correction);
(iv)  `layer_fixed_point_violation`: the predicted nonlinear residual of those corrections.

Deliberately inconsistent input (`inject_error`, CLI `--inject-error`), to check that the
validation can fail: "constraint" shifts the offset g1 of the first constraint row by 0.1 in the
data given to solve_kkt and ADR (ConstrainedLQR and the violation figures keep the true one);
"dynamics" scales Fa by 1.01 in the data given to solve_kkt and ADR (the rollouts use the
true dynamics). Either must make figures fail.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from adrctl._validation import FloatArray, check_integer, check_number
from adrctl.errors import AdrctlError, ConfigError, DimensionError
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.solvers.kkt import solve_kkt
from adrctl.solvers.lqr import ConstrainedLQR, _stage_weights
from adrctl.solvers.trajectory import Trajectory

MODELS = ("particle", "double-integrator", "random", "quadrotor")
TASKS = ("keep-straight", "intermediate-station")
INJECTIONS = ("constraint", "dynamics")

TOLERANCES: dict[str, float] = {
    "lqr_kkt_xs": 1e-8,
    "lqr_kkt_us": 1e-8,
    "lqr_kkt_cost": 1e-8,
    "violation_lqr": 1e-8,
    "violation_kkt": 1e-8,
    "violation_adr": 1e-8,
    "adr_fixed_point": 1e-9,
    "adr_lqr_constraint_part": 1e-9,
}
"""Default tolerance of every figure (override any with `validate(tolerances=...)`)."""

DESCRIPTIONS: dict[str, str] = {
    "lqr_kkt_xs": "(i) LQR vs KKT, states (rel.)",
    "lqr_kkt_us": "(i) LQR vs KKT, actions (rel.)",
    "lqr_kkt_cost": "(i) LQR vs KKT, cost (rel.)",
    "violation_lqr": "(ii) constraint violation, LQR",
    "violation_kkt": "(ii) constraint violation, KKT",
    "violation_adr": "(ii) constraint violation, ADR random actions",
    "adr_fixed_point": "(iii) ADR fixed point at the optimum",
    "adr_lqr_constraint_part": "(iv) P'u, ADR vs LQR",
}

NONLINEAR_TOLERANCES: dict[str, float] = {
    "nlp_violation": 1e-8,
    "violation_layer": 1e-8,
    "layer_fixed_point": 1e-7,
    "layer_fixed_point_violation": 1e-9,
}
"""Default tolerance of every nonlinear figure (IPOPT converges to about 1e-9 relative)."""

NONLINEAR_DESCRIPTIONS: dict[str, str] = {
    "nlp_violation": "(i) constraint violation, IPOPT optimum (model)",
    "violation_layer": "(ii) constraint violation, layer, random actions (model)",
    "layer_fixed_point": "(iii) nonlinear layer fixed point at the optimum",
    "layer_fixed_point_violation": "(iv) predicted residual of those corrections",
}


@dataclass(frozen=True)
class Problem:
    """An equality-constrained LQ problem: data, weights, initial state, a feasible reference."""

    dynamics: list[LinearDynamics]
    constraints: LinearConstraints
    Q: Any
    R: Any
    Qf: FloatArray
    x0: FloatArray
    N: Any = None
    xs_ref: FloatArray | None = None
    us_ref: FloatArray | None = None


#: The most seeds one validation takes (`validate_builtin`, `adrctl validate --seeds`).
MAX_SEEDS = 10_000


def _generator(seed: int | np.random.Generator) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(check_integer("seed", seed, low=0, error=ConfigError))


def random_problem(
    seed: int | np.random.Generator,
    *,
    nx: int = 4,
    nu: int = 3,
    horizon: int = 10,
    max_rows: int | None = None,
    redundant: bool = True,
    cross: bool = True,
    affine: bool = True,
    terminal: bool = True,
    time_varying: bool = True,
) -> Problem:
    """A random stable system with random mixed constraints, feasible from x0 by construction.

    Dynamics have spectral radius 0.95 (bounded states); a random reference trajectory from x0
    defines the offsets g1, so it meets every constraint. Stage rows are mixed: state-only,
    action-only and mixed rows. `redundant` appends a random combination of the rows of each
    constrained stage (and a scaled copy of a terminal row). Weights come from one random
    positive definite matrix per step `[[Q, N], [N', R]]` (R non-diagonal; `cross=False` drops N).

    Args:
        seed: an int or a numpy Generator.
        nx: state size.
        nu: action size.
        horizon: number of stages T.
        max_rows: most independent rows per stage (default nu + 1, so some stages are
            over-determined in the action and leave a constraint-to-go).
        redundant: append dependent rows.
        cross: include a state-action cross weight N.
        affine: include a nonzero affine term f1.
        terminal: include terminal constraints.
        time_varying: per-step dynamics and weights (lists) instead of constant ones.
    """
    rng = _generator(seed)
    nx = check_integer("nx", nx, low=1, error=ConfigError)
    nu = check_integer("nu", nu, low=1, error=ConfigError)
    T = check_integer("horizon", horizon, low=0, error=ConfigError)
    max_rows = (
        nu + 1
        if max_rows is None
        else check_integer("max_rows", max_rows, low=1, error=ConfigError)
    )

    def one_system() -> LinearDynamics:
        A = rng.normal(size=(nx, nx))
        rho = float(np.max(np.abs(np.linalg.eigvals(A))))
        A *= 0.95 / max(rho, 1e-12)
        B = rng.normal(size=(nx, nu))
        f1 = 0.3 * rng.normal(size=nx) if affine else np.zeros(nx)
        return LinearDynamics(A, B, f1)

    def one_weight() -> tuple[FloatArray, FloatArray, FloatArray]:
        L = rng.normal(size=(nx + nu, nx + nu))
        M = L @ L.T / (nx + nu) + 0.1 * np.eye(nx + nu)
        N = M[:nx, nx:] if cross else np.zeros((nx, nu))
        R = M[nx:, nx:]
        Q = M[:nx, :nx] if cross else M[:nx, :nx] + 0.0
        return Q, R, N

    first = one_system()
    dynamics = [one_system() if time_varying and t else first for t in range(T)]
    x0 = rng.normal(size=nx)
    xs = np.empty((T + 1, nx))
    us = rng.normal(size=(T, nu))
    xs[0] = x0
    for t in range(T):
        xs[t + 1] = dynamics[t].step(xs[t], us[t])

    Gs: list[FloatArray] = []
    Ga: list[FloatArray] = []
    g1: list[FloatArray] = []
    for t in range(T):
        c = int(rng.integers(0, max_rows + 1))
        gs = rng.normal(size=(c, nx))
        ga = rng.normal(size=(c, nu))
        kinds = rng.integers(0, 3, size=c)  # 0 mixed, 1 state-only, 2 action-only
        gs[kinds == 2] = 0.0
        ga[kinds == 1] = 0.0
        if redundant and c:
            w = rng.normal(size=c)
            gs = np.vstack([gs, w @ gs])
            ga = np.vstack([ga, w @ ga])
        Gs.append(gs)
        Ga.append(ga)
        g1.append(-(gs @ xs[t] + ga @ us[t]))
    if terminal:
        GsT = rng.normal(size=(int(rng.integers(1, nx + 1)), nx))
        if redundant:
            GsT = np.vstack([GsT, 2.0 * GsT[0]])
        g1T = -GsT @ xs[T]
    else:
        GsT, g1T = np.zeros((0, nx)), np.zeros(0)
    lc = LinearConstraints(Gs, Ga, g1, GsT, g1T, nx=nx, nu=nu)

    weights = [one_weight() for _ in range(T if time_varying else 1)]
    if time_varying:
        Q: Any = [w[0] for w in weights]
        R: Any = [w[1] for w in weights]
        N: Any = [w[2] for w in weights] if cross else None
    else:
        Q, R = weights[0][0], weights[0][1]
        N = weights[0][2] if cross else None
    Lf = rng.normal(size=(nx, nx))
    Qf = Lf @ Lf.T / nx + 0.1 * np.eye(nx)
    return Problem(dynamics, lc, Q, R, Qf, x0, N=N, xs_ref=xs, us_ref=us)


def physical_problem(model: str, task: str, seed: int, variant: str = "openai") -> Problem:
    """The particle or double-integrator model under a paper task, with a random start (and goal).

    Cost: `Q = diag(1, 1, 0.1, 0.1)`, `Qf = 10 Q`, and a non-diagonal positive definite
    `R = 0.01 (I + 0.3·11'/nu)` (control effort, as the paper's 0.01 ||a||²).
    """
    from adrctl.models import double_integrator, particle
    from adrctl.models.tasks import EPISODE_LENGTH, intermediate_station, keep_straight

    rng = _generator(seed)
    if model == "particle":
        m = particle(variant=variant)  # type: ignore[arg-type]  # checked by particle()
    elif model == "double-integrator":
        m = double_integrator(n=2, dt=0.1)
    else:
        raise DimensionError(f"model: expected one of {MODELS}, got {model!r}")
    horizon = EPISODE_LENGTH
    if task == "keep-straight":
        sched = keep_straight(m, horizon=horizon)
    elif task == "intermediate-station":
        goal = rng.uniform(-1.0, 1.0, size=2)
        sched = intermediate_station(m, goal, horizon=horizon)
    else:
        raise DimensionError(f"task: expected one of {TASKS}, got {task!r}")
    lc = sched.linearize()
    nx, nu = m.nx, m.nu
    lin = m.linearize(np.zeros(nx), np.zeros(nu))
    x0 = np.concatenate([rng.uniform(-1.0, 1.0, size=2), rng.uniform(-0.5, 0.5, size=nx - 2)])
    Q = np.diag([1.0, 1.0, 0.1, 0.1])
    R = 0.01 * (np.eye(nu) + 0.3 * np.ones((nu, nu)) / nu)
    return Problem([lin] * horizon, lc, Q, R, 10.0 * Q, x0)


def _perturbed(
    problem: Problem, inject: str | None
) -> tuple[list[LinearDynamics], LinearConstraints]:
    """The dynamics and constraints handed to solve_kkt and ADR (wrong on purpose if `inject`)."""
    dyn, lc = problem.dynamics, problem.constraints
    if inject is None:
        return dyn, lc
    if inject == "dynamics":
        if not any(np.any(d.Fa) for d in dyn[: lc.horizon]):
            raise ConfigError(
                "inject_error: 'dynamics' scales Fa, and this problem has no step with a "
                "nonzero Fa: nothing would change (the figures could not fail)"
            )
        return [LinearDynamics(d.Fs, 1.01 * d.Fa, d.f1) for d in dyn], lc
    g1 = [np.array(g) for g in lc.g1]
    g1T = np.array(lc.g1T)
    for t in range(lc.horizon):
        if g1[t].size:
            g1[t][0] += 0.1
            break
    else:
        if not g1T.size:
            raise ConfigError(
                "inject_error: 'constraint' shifts a constraint row, and this problem has "
                "none: nothing would change (the figures could not fail)"
            )
        g1T[0] += 0.1
    perturbed = LinearConstraints(list(lc.Gs), list(lc.Ga), g1, lc.GsT, g1T, nx=lc.nx, nu=lc.nu)
    return dyn, perturbed


@dataclass(frozen=True)
class Figure:
    """One validation figure: its value (max over seeds) against its tolerance."""

    name: str
    value: float
    tolerance: float
    description: str = ""

    @property
    def passed(self) -> bool:
        """Within tolerance (a NaN or infinite value fails)."""
        return math.isfinite(self.value) and self.value <= self.tolerance


@dataclass(frozen=True)
class ValidationReport:
    """All figures of one validation run; `passed` when every figure is within tolerance."""

    model: str
    task: str
    seeds: int
    inject_error: str | None
    figures: tuple[Figure, ...]
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def passed(self) -> bool:
        """Every figure within its tolerance."""
        return all(f.passed for f in self.figures)

    def figure(self, name: str) -> Figure:
        """The figure called `name`."""
        for f in self.figures:
            if f.name == name:
                return f
        raise KeyError(name)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (non-finite values become strings "inf"/"nan")."""

        def num(v: float) -> float | str:
            return v if math.isfinite(v) else str(v)

        return {
            "model": self.model,
            "task": self.task,
            "seeds": self.seeds,
            "inject_error": self.inject_error,
            "passed": self.passed,
            "figures": {
                f.name: {
                    "value": num(f.value),
                    "tolerance": f.tolerance,
                    "passed": f.passed,
                    "description": f.description,
                }
                for f in self.figures
            },
            "notes": list(self.notes),
        }

    def table(self) -> str:
        """A human-readable table, one figure per line, and the verdict."""
        head = f"adrctl validate: model={self.model} task={self.task} seeds={self.seeds}"
        if self.inject_error:
            head += f" inject_error={self.inject_error}"
        width = max(len(f.description or f.name) for f in self.figures)
        lines = [head, f"{'figure':<{width}}  {'value':>10}  {'tolerance':>9}  result"]
        for f in self.figures:
            label = f.description or f.name
            lines.append(
                f"{label:<{width}}  {f.value:>10.3g}  {f.tolerance:>9.3g}  "
                f"{'ok' if f.passed else 'FAIL'}"
            )
        lines.extend(f"note: {n}" for n in self.notes)
        lines.append("PASSED" if self.passed else "FAILED")
        return "\n".join(lines)


def _rel(a: FloatArray, b: FloatArray) -> float:
    if a.size == 0:
        return 0.0
    return float(np.abs(a - b).max() / max(1.0, float(np.abs(b).max())))


def _seed_figures(
    problem: Problem, inject: str | None, rng: np.random.Generator, rollouts: int
) -> tuple[dict[str, float], list[str]]:
    """Figures of one seed; a part that raises an `AdrctlError` leaves its figures at inf."""
    from adrctl.solvers.adr import ADRPlan

    lc = problem.constraints
    T = lc.horizon
    out = dict.fromkeys(TOLERANCES, math.inf)
    notes: list[str] = []
    try:
        lqr = ConstrainedLQR(problem.dynamics, lc, problem.Q, problem.R, problem.Qf, N=problem.N)
        opt = lqr.rollout(problem.x0)
    except AdrctlError as exc:
        return out, [f"ConstrainedLQR: {type(exc).__name__}: {exc}"]
    out["violation_lqr"] = float(lc.violation(opt.xs, opt.us).max())
    dyn_ref, lc_ref = _perturbed(problem, inject)

    try:
        kkt = solve_kkt(dyn_ref, lc_ref, problem.Q, problem.R, problem.Qf, problem.x0, N=problem.N)
        out["lqr_kkt_xs"] = _rel(opt.xs, kkt.xs)
        out["lqr_kkt_us"] = _rel(opt.us, kkt.us)
        out["lqr_kkt_cost"] = abs(opt.cost - kkt.cost) / max(1.0, abs(kkt.cost))
        out["violation_kkt"] = float(lc.violation(kkt.xs, kkt.us).max())
    except AdrctlError as exc:
        notes.append(f"solve_kkt: {type(exc).__name__}: {exc}")

    try:
        plan = ADRPlan(dyn_ref, lc_ref)
        scale_u = max(1.0, float(np.abs(opt.us).max())) if T else 1.0
        fixed, part = 0.0, 0.0
        for t in range(T):
            x, u = opt.xs[t], opt.us[t]
            fixed = max(fixed, float(np.abs(plan.correct(t, x, u) - u).max()) / scale_u)
            P = np.asarray(plan.P[t])
            a = rng.normal(size=lc.nu) * scale_u
            corrected = plan.correct(t, x, a)
            part = max(part, float(np.abs(P.T @ corrected - P.T @ u).max(initial=0.0)) / scale_u)
        out["adr_fixed_point"] = fixed
        out["adr_lqr_constraint_part"] = part
        worst = 0.0
        for _ in range(rollouts):
            xs = np.empty((T + 1, lc.nx))
            us = np.empty((T, lc.nu))
            xs[0] = problem.x0
            for t in range(T):
                us[t] = plan.correct(t, xs[t], rng.normal(size=lc.nu) * scale_u)
                xs[t + 1] = problem.dynamics[t].step(xs[t], us[t])
            worst = max(worst, float(lc.violation(xs, us).max()))
        out["violation_adr"] = worst
    except AdrctlError as exc:
        notes.append(f"ADRPlan: {type(exc).__name__}: {exc}")
    return out, notes


def validate(*args: Any, **kwargs: Any) -> ValidationReport:
    """The validation figures on a built-in model, or on your own problem.

    - `validate(model="particle", task="keep-straight", seeds=3, ...)`: a built-in model
      ("particle", "double-integrator", "random" or the nonlinear "quadrotor"); see
      `validate_builtin`.
    - `validate(dynamics, constraints, Q, R, Qf, x0s, ...)`: your linear problem; see
      `validate_problem`.
    - `validate(model, schedule, Q, R, Qf, x0s, ...)` with a `SymbolicModel` and a
      `ConstraintSchedule`: your nonlinear problem against IPOPT; see `validate_nonlinear`.
    """
    from adrctl.models.symbolic import SymbolicModel

    first = args[0] if args else kwargs.get("model", kwargs.get("dynamics"))
    if isinstance(first, SymbolicModel):
        return validate_nonlinear(*args, **kwargs)
    if first is None or isinstance(first, str):
        return validate_builtin(*args, **kwargs)
    return validate_problem(*args, **kwargs)


def validate_builtin(
    model: str = "particle",
    task: str = "keep-straight",
    seeds: int = 3,
    *,
    seed: int = 0,
    inject_error: str | None = None,
    rollouts: int = 5,
    tolerances: Mapping[str, float] | None = None,
    variant: str = "openai",
) -> ValidationReport:
    """Compare ADR, ConstrainedLQR and solve_kkt on a model and task over several seeds.

    Args:
        model: "particle" (MPE, the paper's), "double-integrator", "random" (a random stable
            system with random mixed, redundant and terminal constraints; `task` is then unused)
            or "quadrotor" (the nonlinear planar quadrotor and its task, against IPOPT; `task`
            unused, `inject_error` refused).
        task: "keep-straight" or "intermediate-station" (the paper's Appendix B tasks).
        seeds: number of seeds (each: a new start, goal or random problem).
        seed: first seed.
        inject_error: None, "constraint" or "dynamics": feed solve_kkt and ADR deliberately
            inconsistent data (see the module docstring); the report must then fail.
        rollouts: ADR-corrected random-action rollouts per seed.
        tolerances: overrides of `TOLERANCES` entries.
        variant: the particle model's variant ("openai" or "mpe2"; `adrctl demo --variant`).

    Returns:
        A `ValidationReport` with every figure as the maximum over seeds. A solver error on a
        seed (e.g. the injected data became infeasible) fails the affected figures (value inf)
        and is recorded in `notes`.
    """
    if model not in MODELS:
        raise DimensionError(f"model: expected one of {MODELS}, got {model!r}")
    if task not in TASKS:
        raise DimensionError(f"task: expected one of {TASKS}, got {task!r}")
    if inject_error is not None and inject_error not in INJECTIONS:
        raise DimensionError(
            f"inject_error: expected None or one of {INJECTIONS}, got {inject_error!r}"
        )
    if (
        isinstance(seeds, bool)
        or not isinstance(seeds, (int, np.integer))
        or not 1 <= seeds <= MAX_SEEDS
    ):
        raise DimensionError(f"seeds: expected an integer in 1..{MAX_SEEDS:,}, got {seeds!r}")
    seeds = int(seeds)
    check_integer("seed", seed, low=0, error=ConfigError)
    check_integer("rollouts", rollouts, low=1, error=ConfigError)
    if tolerances is not None and not isinstance(tolerances, Mapping):
        raise ConfigError(
            f"tolerances: expected a mapping of figure names to numbers, "
            f"got {type(tolerances).__name__}"
        )
    if model == "quadrotor":
        if inject_error is not None:
            raise ConfigError(
                f"inject_error: not available with model 'quadrotor' (validated against IPOPT), "
                f"got {inject_error!r}"
            )
        return _quadrotor(seeds, seed, rollouts, tolerances)
    tol = _tolerances(TOLERANCES, tolerances)

    worst = dict.fromkeys(TOLERANCES, 0.0)
    notes: list[str] = []
    for s in range(seed, seed + seeds):
        problem = (
            random_problem(s) if model == "random" else physical_problem(model, task, s, variant)
        )
        rng = np.random.default_rng(10_000 + s)
        figures, seed_notes = _seed_figures(problem, inject_error, rng, rollouts)
        notes.extend(f"seed {s}: {n}" for n in seed_notes)
        for name, value in figures.items():
            worst[name] = max(worst[name], value) if math.isfinite(value) else math.inf
    figures_out = tuple(
        Figure(name, worst[name], tol[name], DESCRIPTIONS[name]) for name in TOLERANCES
    )
    return ValidationReport(
        model=model,
        task="random" if model == "random" else task,
        seeds=seeds,
        inject_error=inject_error,
        figures=figures_out,
        notes=tuple(notes),
    )


def _tolerances(defaults: Mapping[str, float], overrides: Mapping[str, float] | None) -> dict:
    tol = dict(defaults)
    for name, value in (overrides or {}).items():
        if name not in tol:
            raise DimensionError(f"tolerances: expected keys among {sorted(tol)}, got {name!r}")
        tol[name] = check_number(f"tolerances[{name!r}]", value, low=0.0, error=ConfigError)
    return tol


def _initial_states(x0s: Any, nx: int) -> FloatArray:
    from adrctl._validation import check_array

    x0s = check_array("x0s", x0s, None)
    if x0s.ndim == 1:
        x0s = x0s[None, :]
    if x0s.ndim != 2 or x0s.shape[1] != nx or x0s.shape[0] == 0:
        raise DimensionError(f"x0s: expected shape (N, {nx}) with N >= 1, got {x0s.shape}")
    return x0s


def validate_problem(
    dynamics: LinearDynamics | Sequence[LinearDynamics],
    constraints: LinearConstraints,
    Q: Any,
    R: Any,
    Qf: Any,
    x0s: Any,
    *,
    N: Any = None,
    seed: int = 0,
    inject_error: str | None = None,
    rollouts: int = 5,
    tolerances: Mapping[str, float] | None = None,
) -> ValidationReport:
    """The four figures of `adrctl validate` on your own linear problem, one per start in `x0s`.

    Args:
        dynamics: one `LinearDynamics` or one per stage.
        constraints: the `LinearConstraints` over the horizon.
        Q: state cost weight, as for `ConstrainedLQR`.
        R: action cost weight.
        Qf: terminal state cost weight; None: Q (the last one when per step).
        x0s: initial states, shape (N, nx) (or one state, (nx,)).
        N: the optional state-action cross term of the cost.
        seed: seed of the random actions of figures (ii) and (iv).
        inject_error: as for `validate_builtin`.
        rollouts: ADR-corrected random-action rollouts per start.
        tolerances: overrides of `TOLERANCES` entries.

    Raises:
        DimensionError: bad shapes (of the weights too), an unknown injection or tolerance
            name.
        ConfigError: a tolerance that is not a number >= 0, or an `inject_error` that would
            change nothing (no constraint row, or no nonzero Fa).
    """
    from adrctl.models.linear import expand_dynamics

    check_integer("seed", seed, low=0, error=ConfigError)
    check_integer("rollouts", rollouts, low=1, error=ConfigError)
    if not isinstance(constraints, LinearConstraints):
        raise DimensionError(
            f"constraints: expected LinearConstraints, got {type(constraints).__name__}"
        )
    if inject_error is not None and inject_error not in INJECTIONS:
        raise DimensionError(
            f"inject_error: expected None or one of {INJECTIONS}, got {inject_error!r}"
        )
    steps = expand_dynamics(dynamics, constraints.horizon)
    starts = _initial_states(x0s, constraints.nx)
    tol = _tolerances(TOLERANCES, tolerances)
    # Bad weights are bad input (DimensionError), not failed figures; Qf=None means Q.
    Qf = _stage_weights(Q, R, N, Qf, constraints.horizon, constraints.nx, constraints.nu)[3]
    worst = dict.fromkeys(TOLERANCES, 0.0)
    notes: list[str] = []
    for i, x0 in enumerate(starts):
        problem = Problem(steps, constraints, Q, R, Qf, x0, N=N)
        rng = np.random.default_rng(seed + i)
        figures, seed_notes = _seed_figures(problem, inject_error, rng, rollouts)
        notes.extend(f"x0s[{i}]: {n}" for n in seed_notes)
        for name, value in figures.items():
            worst[name] = max(worst[name], value) if math.isfinite(value) else math.inf
    return ValidationReport(
        model="user",
        task="user",
        seeds=len(starts),
        inject_error=inject_error,
        figures=tuple(Figure(n, worst[n], tol[n], DESCRIPTIONS[n]) for n in TOLERANCES),
        notes=tuple(notes),
    )


def solve_nlp(
    model: Any, schedule: Any, Q: Any, R: Any, Qf: Any, x0: Any, us_guess: Any = None
) -> Trajectory:
    """The equality-constrained optimal-control problem on a nonlinear model, by IPOPT.

    `min sum_t x_t'Q x_t + u_t'R u_t + x_T'Qf x_T` subject to `x_{t+1} = f(x_t, u_t)` (the
    model), `x_0 = x0` and every constraint of `schedule`, by CasADi `Opti` (multiple shooting,
    IPOPT, tolerance 1e-12), started from `us_guess` (default zeros) rolled out on the model.

    Raises:
        SolverError: IPOPT did not converge.
    """
    import casadi as cs

    from adrctl.errors import SolverError

    T, nx, nu = schedule.horizon, model.nx, model.nu
    guess = np.zeros((T, nu)) if us_guess is None else np.asarray(us_guess, dtype=np.float64)
    xs_guess = model.rollout(x0, guess)
    opti = cs.Opti()
    X, U = opti.variable(nx, T + 1), opti.variable(nu, T)
    step = model.function()
    opti.subject_to(X[:, 0] == cs.DM(np.asarray(x0, dtype=np.float64)))
    cost: Any = 0
    Qd, Rd, Qfd = (cs.DM(np.asarray(M, dtype=np.float64)) for M in (Q, R, Qf))
    for t in range(T + 1):
        rows = schedule.rows(t)
        u = U[:, t] if t < T else cs.DM.zeros(nu)
        if rows:
            g = cs.Function("g", [model.x, model.u], [schedule.expression(t)])
            opti.subject_to(g(X[:, t], u) == 0)
        if t < T:
            opti.subject_to(X[:, t + 1] == step(X[:, t], U[:, t]))
            cost += cs.bilin(Qd, X[:, t], X[:, t]) + cs.bilin(Rd, U[:, t], U[:, t])
    cost += cs.bilin(Qfd, X[:, T], X[:, T])
    opti.minimize(cost)
    opti.set_initial(X, xs_guess.T)
    opti.set_initial(U, guess.T)
    opts: dict[str, Any] = {
        "print_time": False,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.tol": 1e-12,
    }
    opti.solver("ipopt", opts)
    try:
        sol = opti.solve()
    except RuntimeError as exc:
        raise SolverError(f"IPOPT: the optimal-control problem did not converge: {exc}") from exc
    xs = np.array(sol.value(X), dtype=np.float64).reshape(nx, T + 1).T
    us = np.array(sol.value(U), dtype=np.float64).reshape(nu, T).T
    return Trajectory(xs, us, float(sol.value(cost)))


def _nonlinear_violation(functions: Any, xs: FloatArray, us: FloatArray) -> float:
    """Worst 2-norm of the constraint rows per step along (xs, us), on the model."""
    out = functions.residual(0)(xs[0], us.ravel())
    c = np.array(out[0], dtype=np.float64).ravel()
    worst, start = 0.0, 0
    for rows in functions.rows:
        if rows:
            worst = max(worst, float(np.linalg.norm(c[start : start + rows])))
        start += rows
    return worst


def validate_nonlinear(
    model: Any,
    schedule: Any,
    Q: Any,
    R: Any,
    Qf: Any,
    x0s: Any,
    *,
    us_guess: Any = None,
    seed: int = 0,
    rollouts: int = 3,
    action_noise: float = 0.3,
    tolerances: Mapping[str, float] | None = None,
    label: str = "user",
) -> ValidationReport:
    """Validate the nonlinear safety layer on a `SymbolicModel` against an IPOPT optimum.

    Per start in `x0s`: `solve_nlp`, then the figures of the module docstring. The random
    actions of (ii) are the optimum's times `1 + action_noise * uniform(-1, 1)`.

    Raises:
        DimensionError: bad shapes or tolerance names; ModelError: a schedule of another model.
    """
    from adrctl.models.horizon import HorizonFunctions
    from adrctl.solvers.nonlinear import NonlinearSafetyLayer

    check_integer("seed", seed, low=0, error=ConfigError)
    check_integer("rollouts", rollouts, low=1, error=ConfigError)
    check_number("action_noise", action_noise, low=0.0, error=ConfigError)
    functions = HorizonFunctions(model, schedule)
    starts = _initial_states(x0s, model.nx)
    tol = _tolerances(NONLINEAR_TOLERANCES, tolerances)
    worst = dict.fromkeys(NONLINEAR_TOLERANCES, 0.0)
    notes: list[str] = []
    fixed_layer = NonlinearSafetyLayer(model, schedule, spread=0.0)
    layer = NonlinearSafetyLayer(model, schedule)
    with warnings.catch_warnings():
        _nonlinear_figures(
            model, schedule, functions, starts, Q, R, Qf, us_guess, seed, rollouts,
            action_noise, fixed_layer, layer, worst, notes,
        )  # fmt: skip
    return ValidationReport(
        model=label if label != "user" else model.name,
        task="user" if label == "user" else "quadrotor-altitude",
        seeds=len(starts),
        inject_error=None,
        figures=tuple(
            Figure(n, worst[n], tol[n], NONLINEAR_DESCRIPTIONS[n]) for n in NONLINEAR_TOLERANCES
        ),
        notes=tuple(notes),
    )


def _nonlinear_figures(
    model: Any,
    schedule: Any,
    functions: Any,
    starts: FloatArray,
    Q: Any,
    R: Any,
    Qf: Any,
    us_guess: Any,
    seed: int,
    rollouts: int,
    action_noise: float,
    fixed_layer: Any,
    layer: Any,
    worst: dict[str, float],
    notes: list[str],
) -> None:
    """Fill `worst` (max over starts) and `notes` with the figures of `validate_nonlinear`."""
    from adrctl.errors import SolverError
    from adrctl.solvers.nonlinear import NonlinearityWarning

    T = schedule.horizon
    for i, x0 in enumerate(starts):
        rng = np.random.default_rng(seed + i)
        try:
            opt = solve_nlp(model, schedule, Q, R, Qf, x0, us_guess)
        except SolverError as exc:
            notes.append(f"x0s[{i}]: {exc}")
            worst.update(dict.fromkeys(worst, math.inf))
            continue
        worst["nlp_violation"] = max(
            worst["nlp_violation"], _nonlinear_violation(functions, opt.xs, opt.us)
        )
        scale_u = max(1.0, float(np.abs(opt.us).max())) if T else 1.0
        for t in range(T):
            fixed_layer.reset()
            c = fixed_layer.correct(t, opt.xs[t], opt.us[t])
            worst["layer_fixed_point"] = max(
                worst["layer_fixed_point"], float(np.abs(c.action - opt.us[t]).max()) / scale_u
            )
            worst["layer_fixed_point_violation"] = max(
                worst["layer_fixed_point_violation"], c.nonlinear_residual
            )
        for _ in range(rollouts):
            layer.reset()
            warnings.simplefilter("ignore", NonlinearityWarning)  # inside catch_warnings
            xs, us = np.empty((T + 1, model.nx)), np.empty((T, model.nu))
            xs[0] = x0
            for t in range(T):
                a = opt.us[t] * (1.0 + action_noise * rng.uniform(-1.0, 1.0, model.nu))
                us[t] = layer.correct(t, xs[t], a).action
                xs[t + 1] = model.step(xs[t], us[t])
            worst["violation_layer"] = max(
                worst["violation_layer"], _nonlinear_violation(functions, xs, us)
            )


def _quadrotor(
    seeds: int, seed: int, rollouts: int, tolerances: Mapping[str, float] | None
) -> ValidationReport:
    """The built-in nonlinear case: planar quadrotor, its task, starts near rest."""
    from adrctl.models import hover_thrust, planar_quadrotor, quadrotor_altitude

    model = planar_quadrotor()
    schedule = quadrotor_altitude(model)
    rng = np.random.default_rng(seed)
    x0s = np.zeros((seeds, model.nx))
    x0s[:, 0] = rng.uniform(-0.5, 0.5, seeds)
    x0s[:, 3:5] = rng.uniform(-0.2, 0.2, (seeds, 2))
    Q = np.diag([0.1, 0.1, 1.0, 0.1, 0.1, 0.1])
    R = 0.01 * np.eye(model.nu)
    guess = np.full((schedule.horizon, model.nu), hover_thrust())
    return validate_nonlinear(
        model, schedule, Q, R, 10 * Q, x0s, us_guess=guess, seed=seed,
        rollouts=min(rollouts, 3), tolerances=tolerances, label="quadrotor",
    )  # fmt: skip


__all__ = [
    "NONLINEAR_TOLERANCES",
    "TOLERANCES",
    "Figure",
    "Problem",
    "ValidationReport",
    "physical_problem",
    "random_problem",
    "solve_nlp",
    "validate",
    "validate_builtin",
    "validate_nonlinear",
    "validate_problem",
]
