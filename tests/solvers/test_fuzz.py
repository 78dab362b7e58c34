"""Standing fuzz suite: ADR, ConstrainedLQR and solve_kkt against one dense least-squares oracle.

Seeded random problems over the whole horizon, four kinds (one in four cases each):

- "plain": random stable dynamics, mixed rows of unit-order size, feasible by construction;
- "scaled": the same with every row multiplied by 10**U(-6, 6) (rows of sizes 1e-6 ... 1e6);
- "deficient": rank-deficient Fa and Ga, redundant rows (random combinations), feasible;
- "infeasible": contradictory rows (a row repeated with another offset) and a random start,
  half of them also badly scaled.

The oracle is independent of the planners: every stage and terminal row is written as a
function of the stacked actions (the states eliminated through the dynamics, a dense matrix
`G u = d`), weighted by `LinearConstraints.equilibrate` (the documented least-squares metric;
every weight is 1 unless a row is below 1e-3 of the largest) and solved by `numpy.linalg.lstsq`.

Guarantees checked (README "Guarantees"): on a feasible problem every row is met to 1e-9 of its
own size by the ADR-corrected rollout of any policy and by the ConstrainedLQR rollout (by
solve_kkt to 1e-8), `plan.feasible(x0)` holds and LQR and KKT agree; on an infeasible one the
corrected rollout attains the oracle's least-squares optimum (to 1e-9 of the size of the
terms), `plan.feasible(x0)` is false and LQR and KKT raise `InfeasibleError`.

CI runs `SHORT_CASES` cases; `ADRCTL_EXPERIMENT=full` runs `FULL_CASES`.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass

import numpy as np
import pytest
import scipy.linalg

from adrctl.errors import InfeasibleError
from adrctl.models.linear import LinearConstraints, LinearDynamics
from adrctl.solvers.adr import ADRPlan
from adrctl.solvers.kkt import solve_kkt
from adrctl.solvers.lqr import ConstrainedLQR

FULL = os.environ.get("ADRCTL_EXPERIMENT", "").lower() == "full"
SHORT_CASES = 400
FULL_CASES = 10_000
CASES = FULL_CASES if FULL else SHORT_CASES
KINDS = ("plain", "scaled", "deficient", "infeasible")
CHUNKS = 4
ROW_TOL = 1e-9  # each row met to ROW_TOL of its own size (ADR, ConstrainedLQR)
# solve_kkt: the tolerance of `adrctl validate` (violation_kkt). On rank-deficient stacks its
# dense path drops dependent rows of the condensed Jacobian; a dropped row nearly dependent on
# kept ones is then met only to about 1e-9 (seen once in 10,000 cases: 1.05e-9).
KKT_ROW_TOL = 1e-8
LS_TOL = 1e-9  # least-squares optimum attained to LS_TOL of the size of the terms
MAX_CONDITION = 1e6  # LQR and KKT optima are compared on rows conditioned better than this
INFEASIBLE_GAP = 1e-6  # an oracle optimum above this (relative) is an infeasible case

pytestmark = pytest.mark.experiment


@dataclass(frozen=True)
class Case:
    seed: int
    kind: str
    dynamics: list[LinearDynamics]
    constraints: LinearConstraints
    x0: np.ndarray
    feasible_by_construction: bool


def _low_rank(rng: np.random.Generator, rows: int, cols: int) -> np.ndarray:
    rank = int(rng.integers(0, min(rows, cols) + 1))
    return rng.standard_normal((rows, rank)) @ rng.standard_normal((rank, cols))


def make_case(seed: int) -> Case:
    """The problem of one seed; the kind cycles through KINDS."""
    rng = np.random.default_rng(seed)
    kind = KINDS[seed % len(KINDS)]
    nx, nu, T = int(rng.integers(1, 6)), int(rng.integers(1, 5)), int(rng.integers(1, 11))
    deficient = kind == "deficient"
    scaled = kind == "scaled" or (kind == "infeasible" and rng.random() < 0.5)
    steps = []
    for _ in range(T if rng.random() < 0.5 else 1):
        Fs = rng.standard_normal((nx, nx))
        Fs *= rng.uniform(0.5, 1.0) / max(np.linalg.norm(Fs, 2), 1e-300)
        Fa = _low_rank(rng, nx, nu) if deficient else rng.standard_normal((nx, nu))
        steps.append(LinearDynamics(Fs, Fa, rng.standard_normal(nx)))
    steps = steps * T if len(steps) == 1 else steps
    x_ref = rng.standard_normal(nx)
    us_ref = rng.standard_normal((T, nu))
    xs_ref = [x_ref]
    for t in range(T):
        xs_ref.append(steps[t].Fs @ xs_ref[-1] + steps[t].Fa @ us_ref[t] + steps[t].f1)

    def rows_of(c: int, cols: int) -> np.ndarray:
        return _low_rank(rng, c, cols) if deficient else rng.standard_normal((c, cols))

    Gs, Ga, g1 = [], [], []
    for t in range(T):
        c = int(rng.integers(1, nu + 2)) if rng.random() < 0.6 else 0
        A, B = rng.standard_normal((c, nx)), rows_of(c, nu)
        if deficient and c:
            mix = rng.standard_normal((int(rng.integers(1, 3)), c))
            A, B = np.vstack([A, mix @ A]), np.vstack([B, mix @ B])
        Gs.append(A)
        Ga.append(B)
        g1.append(-(A @ xs_ref[t] + B @ us_ref[t]))
    GsT = rng.standard_normal((int(rng.integers(0, nx + 1)), nx))
    if deficient and GsT.shape[0]:
        GsT = np.vstack([GsT, rng.standard_normal((1, GsT.shape[0])) @ GsT])
    g1T = -(GsT @ xs_ref[T])
    x0 = x_ref
    if kind == "infeasible":
        stages = [t for t in range(T) if Gs[t].shape[0]]
        if stages and (GsT.shape[0] == 0 or rng.random() < 0.7):
            t = stages[int(rng.integers(0, len(stages)))]
            Gs[t], Ga[t] = np.vstack([Gs[t], Gs[t][:1]]), np.vstack([Ga[t], Ga[t][:1]])
            size = float(np.hypot(np.linalg.norm(Gs[t][0]), np.linalg.norm(Ga[t][0])))
            g1[t] = np.concatenate([g1[t], g1[t][:1] + size])
        elif GsT.shape[0]:
            GsT = np.vstack([GsT, GsT[:1]])
            g1T = np.concatenate([g1T, g1T[:1] + np.linalg.norm(GsT[0])])
        else:  # no rows at all: a state row at t = 0 that x_ref misses
            Gs[0] = rng.standard_normal((1, nx))
            Ga[0] = np.zeros((1, nu))
            g1[0] = -(Gs[0] @ x_ref) + 1.0
        x0 = x_ref + rng.standard_normal(nx) * float(rng.random() < 0.5)
    if scaled:  # every row rescaled to a coefficient size in 1e-6 ... 1e6 (close within a stage)
        exponents = rng.uniform(-6, 6, T + 1)

        def sizes(t: int, G: np.ndarray, rows: int) -> np.ndarray:
            own = np.linalg.norm(G, axis=1)
            target = 10.0 ** np.clip(exponents[t] + rng.uniform(-1, 1, rows), -6, 6)
            return np.where(own > 0, target / np.where(own > 0, own, 1.0), 1.0)

        for t in range(T):
            w = sizes(t, np.hstack([Gs[t], Ga[t]]), Gs[t].shape[0])
            Gs[t], Ga[t], g1[t] = w[:, None] * Gs[t], w[:, None] * Ga[t], w * g1[t]
        w = sizes(T, GsT, GsT.shape[0])
        GsT, g1T = w[:, None] * GsT, w * g1T
    lc = LinearConstraints(Gs, Ga, g1, GsT, g1T, nx=nx, nu=nu)
    return Case(seed, kind, steps, lc, x0, kind != "infeasible")


# ---------------------------------------------------------------- the oracle


def condensed_rows(case: Case) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`(G, d, w)`: every row as `G u - d` in the stacked actions u, and its weight."""
    lc, steps = case.constraints, case.dynamics
    T, nx, nu = lc.horizon, lc.nx, lc.nu
    weights = lc.equilibrate().weights
    Xu = np.zeros((nx, T * nu))  # d x_t / d u
    xc = case.x0.copy()  # x_t for u = 0
    G, d, w = [], [], []
    for t in range(T + 1):
        if t == T:
            G.append(lc.GsT @ Xu)
            d.append(-lc.g1T - lc.GsT @ xc)
        else:
            block = lc.Gs[t] @ Xu
            block[:, t * nu : (t + 1) * nu] += lc.Ga[t]
            G.append(block)
            d.append(-lc.g1[t] - lc.Gs[t] @ xc)
            Xu = steps[t].Fs @ Xu
            Xu[:, t * nu : (t + 1) * nu] += steps[t].Fa
            xc = steps[t].Fs @ xc + steps[t].f1
        w.append(weights[t])
    return np.vstack(G), np.concatenate(d), np.concatenate(w)


def condition(case: Case) -> float:
    """`sigma_max / sigma_r` of the weighted condensed rows (sigma_r: the smallest above 1e-10)."""
    G, _, w = condensed_rows(case)
    sig = np.linalg.svd(w[:, None] * G, compute_uv=False) if G.size else np.zeros(0)
    if not sig.size or sig[0] == 0.0:
        return 1.0
    return float(sig[0] / sig[sig > 1e-10 * sig[0]][-1])


def oracle_optimum(case: Case) -> tuple[float, float]:
    """`(optimum, scale)`: min over u of the weighted ||G u - d||, and the size of its terms."""
    G, d, w = condensed_rows(case)
    WG, Wd = w[:, None] * G, w * d
    if WG.shape[1] == 0:
        return float(np.linalg.norm(Wd)), 1.0 + float(np.linalg.norm(Wd))
    u = scipy.linalg.lstsq(WG, Wd, cond=1e-13)[0]
    optimum = float(np.linalg.norm(WG @ u - Wd))
    return optimum, 1.0 + float(np.linalg.norm(WG, 2) * np.linalg.norm(u) + np.linalg.norm(Wd))


def row_violations(lc: LinearConstraints, xs: np.ndarray, us: np.ndarray) -> float:
    """Largest |row residual| / (size of the row's terms) over every stage and terminal row."""
    worst = 0.0
    for t in range(lc.horizon + 1):
        if t < lc.horizon:
            res = lc.Gs[t] @ xs[t] + lc.Ga[t] @ us[t] + lc.g1[t]
            size = (
                np.linalg.norm(lc.Gs[t], axis=1) * np.linalg.norm(xs[t])
                + np.linalg.norm(lc.Ga[t], axis=1) * np.linalg.norm(us[t])
                + np.abs(lc.g1[t])
            )
        else:
            res = lc.GsT @ xs[t] + lc.g1T
            size = np.linalg.norm(lc.GsT, axis=1) * np.linalg.norm(xs[t]) + np.abs(lc.g1T)
        if res.size:
            worst = max(worst, float(np.max(np.abs(res) / np.maximum(size, 1e-300))))
    return worst


def weighted_total(case: Case, xs: np.ndarray, us: np.ndarray) -> float:
    """The weighted 2-norm of every row's residual along (xs, us): the oracle's objective."""
    lc = case.constraints
    weights = lc.equilibrate().weights
    parts = [
        weights[t] * (lc.Gs[t] @ xs[t] + lc.Ga[t] @ us[t] + lc.g1[t]) for t in range(lc.horizon)
    ]
    parts.append(weights[-1] * (lc.GsT @ xs[-1] + lc.g1T))
    return float(np.linalg.norm(np.concatenate(parts)))


# ---------------------------------------------------------------- the properties


def check_case(case: Case) -> None:
    lc, T, nx, nu = (
        case.constraints,
        case.constraints.horizon,
        case.constraints.nx,
        case.constraints.nu,
    )
    rng = np.random.default_rng(case.seed + 1)
    optimum, scale = oracle_optimum(case)
    feasible = case.feasible_by_construction
    infeasible = optimum > INFEASIBLE_GAP * scale
    assert not (feasible and infeasible), f"generator: seed {case.seed} is not feasible"
    plan = ADRPlan(case.dynamics, lc)
    policy = 10.0 * rng.standard_normal((T, nu))
    rollout = plan.rollout(case.x0, policy)
    if feasible:
        assert plan.feasible(case.x0), "ADR: feasible() is false"
        worst = row_violations(lc, rollout.xs, rollout.us)
        assert worst <= ROW_TOL, f"ADR: a row is violated by {worst:.3g} of its size"
    else:
        total = weighted_total(case, rollout.xs, rollout.us)
        terms = scale + float(np.linalg.norm(rollout.us)) * max(
            (float(np.linalg.norm(w)) for w in lc.equilibrate().weights), default=1.0
        )
        gap = abs(total - optimum) / terms
        assert gap <= LS_TOL, f"ADR: least-squares total off the oracle's by {gap:.3g}"
        gap = abs(plan.infeasibility(case.x0) - optimum) / terms
        assert gap <= LS_TOL, f"ADR: infeasibility() off the oracle's by {gap:.3g}"
        if infeasible:
            assert not plan.feasible(case.x0), "ADR: feasible() is true"
    Q, R = np.eye(nx), np.eye(nu)
    lqr = ConstrainedLQR(case.dynamics, lc, Q, R)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", scipy.linalg.LinAlgWarning)
        if feasible:
            opt = lqr.rollout(case.x0)
            kkt = solve_kkt(case.dynamics, lc, Q, R, None, case.x0)
            worst = row_violations(lc, opt.xs, opt.us)
            assert worst <= ROW_TOL, f"LQR: a row is violated by {worst:.3g} of its size"
            worst = row_violations(lc, kkt.xs, kkt.us)
            assert worst <= KKT_ROW_TOL, f"KKT: a row is violated by {worst:.3g} of its size"
            # The optimum moves by about (row error) x cond under a row perturbation: compare
            # the two solvers only where the rows are not nearly dependent (seen once in
            # 10,000 cases: cond 2e9, where both meet the rows and the actions differ by 1.4).
            if condition(case) <= MAX_CONDITION:
                gap = float(np.abs(opt.us - kkt.us).max(initial=0.0))
                assert gap <= 1e-6 * (1.0 + float(np.abs(kkt.us).max(initial=0.0))), (
                    f"LQR and KKT actions differ by {gap:.3g}"
                )
                assert abs(opt.cost - kkt.cost) <= 1e-6 * (1.0 + abs(kkt.cost)), "costs differ"
        elif infeasible:
            try:
                lqr.rollout(case.x0)
            except InfeasibleError:
                pass
            else:
                raise AssertionError("LQR: no InfeasibleError")
            try:
                solve_kkt(case.dynamics, lc, Q, R, None, case.x0)
            except InfeasibleError as err:
                gap = abs(err.residual - optimum)
                assert gap <= 1e-6 * optimum + LS_TOL * scale, f"KKT: residual off by {gap:.3g}"
            else:
                raise AssertionError("KKT: no InfeasibleError")


@pytest.mark.parametrize("chunk", range(CHUNKS))
def test_planners_meet_the_dense_least_squares_oracle(chunk: int) -> None:
    failures = []
    for seed in range(chunk, CASES, CHUNKS):
        case = make_case(seed)
        try:
            check_case(case)
        except AssertionError as exc:
            failures.append(f"seed {seed} ({case.kind}): {str(exc).splitlines()[0]}")
    assert not failures, f"{len(failures)} failing cases:\n" + "\n".join(failures[:10])


def test_the_generator_covers_every_kind_and_real_infeasibility() -> None:
    # The suite would be void if the infeasible kind were feasible or the scaled one not scaled.
    kinds = {kind: 0 for kind in KINDS}
    infeasible = scaled = 0
    for seed in range(200):
        case = make_case(seed)
        kinds[case.kind] += 1
        sizes = np.concatenate([np.zeros(0), *case.constraints.row_sizes()])
        scaled += case.kind == "scaled" and sizes.size and sizes.max() / sizes.min() > 1e6
        optimum, scale = oracle_optimum(case)
        infeasible += case.kind == "infeasible" and optimum > INFEASIBLE_GAP * scale
    assert all(n == 50 for n in kinds.values())
    assert scaled >= 30 and infeasible >= 45
