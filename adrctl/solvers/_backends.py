"""Shared QP plumbing: the qpsolvers import, backend names, default settings, one solve.

Also the read-only helper. Each of these has this one home; the projector (`lexqp`) and the
lookahead correction (`lookahead`) import them.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from adrctl._validation import FloatArray
from adrctl.errors import SolverError

#: Tried in this order after the primary backend when `fallback=None` (installed ones only).
DEFAULT_FALLBACK: tuple[str, ...] = ("clarabel", "piqp")

#: Backend settings passed to `qpsolvers.solve_problem` (override with `solver_options=`).
#: Tight tolerances: corrections must be exact to ~1e-9, not to a solver's loose default.
DEFAULT_OPTIONS: dict[str, dict[str, Any]] = {
    "daqp": {"primal_tol": 1e-12},
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
    "piqp": {
        "eps_abs": 1e-12,
        "eps_rel": 0.0,
        "check_duality_gap": True,
        "eps_duality_gap_abs": 1e-12,
        "eps_duality_gap_rel": 0.0,
    },
    # 200 outer iterations: solved problems of the test suite take at most 22; a problem it
    # cannot solve (data of 1e10 with these absolute tolerances) took 8 ms per iteration, so
    # the old 10,000 cost up to 170 s per call.
    "proxqp": {"eps_abs": 1e-12, "eps_rel": 0.0, "max_iter": 200},
    "osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "polish": True, "max_iter": 20000},
}

#: Backends known to accept a positive semi-definite Hessian (daqp through its proximal-point
#: iterations, `eps_prox > 0`). Others (quadprog, unknown ones) need a positive definite one.
PSD_BACKENDS = frozenset(
    {"daqp", "clarabel", "piqp", "proxqp", "osqp", "scs", "cvxopt", "highs", "gurobi", "mosek"}
)

_QP: Any = None


def readonly(arr: FloatArray) -> FloatArray:
    """Mark `arr` read-only (in place) and return it: frozen data shared with callers."""
    arr.setflags(write=False)
    return arr


def qpsolvers() -> Any:
    """qpsolvers, imported on first use: it loads every installed backend (about 0.2 s)."""
    global _QP
    if _QP is None:
        import qpsolvers as module

        _QP = module
    return _QP


def check_backend(name: Any, argname: str) -> str:
    """Return `name` if it is an installed qpsolvers backend, else raise `SolverError`."""
    available = list(qpsolvers().available_solvers)
    if not isinstance(name, str) or name not in available:
        raise SolverError(
            f"{argname}: expected a name in qpsolvers.available_solvers {available}, got {name!r}"
        )
    return name


def backend_chain(solver: Any, fallback: Sequence[str] | None) -> tuple[str, ...]:
    """The checked primary backend followed by the checked fallbacks (without repeats).

    `fallback=None` means `DEFAULT_FALLBACK` restricted to the installed backends.

    Raises:
        SolverError: an unknown name, or a string given for `fallback`.
    """
    primary = check_backend(solver, "solver")
    if fallback is None:
        chain = [s for s in DEFAULT_FALLBACK if s in qpsolvers().available_solvers]
    elif isinstance(fallback, str) or not isinstance(fallback, Sequence):
        raise SolverError(f"fallback: expected a sequence of names, got {fallback!r}")
    else:
        chain = [check_backend(s, "fallback") for s in fallback]
    return (primary, *dict.fromkeys(s for s in chain if s != primary))


def backend_options(
    chain: Sequence[str], solver_options: Mapping[str, Mapping[str, Any]] | None
) -> dict[str, dict[str, Any]]:
    """Per backend of `chain`, `DEFAULT_OPTIONS` updated with the user's `solver_options`.

    Raises:
        SolverError: `solver_options` is not a mapping of backend names to mappings, or it
            names a backend outside `chain` (a misspelt name; options that would never run).
    """
    if solver_options is not None and not isinstance(solver_options, Mapping):
        raise SolverError(
            "solver_options: expected a mapping {backend: {option: value}}, "
            f"got {type(solver_options).__name__}"
        )
    # A misspelt name, or a backend that never runs, would have its options ignored; the
    # default fallbacks are allowed when not installed (one config serves several machines).
    unused = [n for n in solver_options or {} if n not in chain and n not in DEFAULT_FALLBACK]
    if unused:
        raise SolverError(
            f"solver_options: backends {unused} are not in the chain {list(chain)} (solver "
            "and fallback); their options would never be used"
        )
    out: dict[str, dict[str, Any]] = {}
    for name in chain:
        opts = dict(DEFAULT_OPTIONS.get(name, {}))
        extra = (solver_options or {}).get(name, {})
        if not isinstance(extra, Mapping):
            raise SolverError(
                f"solver_options[{name!r}]: expected a mapping of options, "
                f"got {type(extra).__name__}"
            )
        opts.update(extra)
        out[name] = opts
    return out


@dataclass(frozen=True, slots=True)
class QPOutcome:
    """One backend's answer: `x` (None on failure) and a short reason ("ok" on success)."""

    x: FloatArray | None
    why: str


def solve_qp(
    backend: str,
    P: Any,
    q: FloatArray,
    G: Any = None,
    h: FloatArray | None = None,
    A: Any = None,
    b: FloatArray | None = None,
    lb: FloatArray | None = None,
    ub: FloatArray | None = None,
    options: Mapping[str, Any] | None = None,
    initvals: FloatArray | None = None,
) -> QPOutcome:
    """Solve `min 1/2 x^T P x + q^T x` s.t. `G x <= h`, `A x = b`, `lb <= x <= ub` once.

    `initvals` is an optional warm start (used by the backends that take one). Any backend
    exception, a "not found" status, or a non-finite or misshaped point is
    returned as a failure with its reason; nothing is raised.
    """
    qp = _QP or qpsolvers()
    opts = options or {}
    try:
        problem = qp.Problem(P, q, G, h, A, b, lb, ub)
        if backend == "daqp":
            sol = qp.solve_problem(problem, backend, initvals=initvals, **opts)
        else:  # clarabel, osqp, ... warn on every non-solved status: we report it instead
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sol = qp.solve_problem(problem, backend, initvals=initvals, **opts)
    except Exception as exc:  # any backend error means "try the next backend"
        return QPOutcome(None, f"{type(exc).__name__}: {exc}")
    if not sol.found or sol.x is None:
        status = ""
        extras = getattr(sol, "extras", None) or {}
        if "status" in extras:
            status = f" ({extras['status']})"
        elif "info" in extras and hasattr(extras["info"], "status"):
            status = f" ({extras['info'].status})"
        return QPOutcome(None, f"no solution found{status}")
    x = np.asarray(sol.x, dtype=np.float64).reshape(-1)
    if x.shape != q.shape or not np.isfinite(x).all():
        return QPOutcome(None, "non-finite or misshaped solution")
    return QPOutcome(x, "ok")


class DaqpQP:
    """A daqp problem with fixed matrices, solved through daqp's own API (no qpsolvers layer).

    `min 1/2 x^T H x + q^T x` s.t. `G x <= h`, `A x = b`, `lb <= x <= ub`, where only `q` and
    `b` change between solves. qpsolvers' per-call work (checks, stacking the constraint rows
    and bounds) is done once here; a solve then costs daqp's own time. It uses the same daqp
    arrays and settings as `qpsolvers.solve_problem(..., "daqp")` would, and is meant for hot
    paths whose matrices depend only on the stage (the lookahead's QPs).
    """

    def __init__(
        self,
        H: FloatArray,
        G: FloatArray | None,
        h: FloatArray | None,
        A: FloatArray | None,
        lb: FloatArray | None,
        ub: FloatArray | None,
        options: Mapping[str, Any],
    ) -> None:
        from ctypes import c_int

        n = H.shape[0]
        ms = n if (lb is not None or ub is not None) else 0
        mineq = 0 if G is None else G.shape[0]
        meq = 0 if A is None else A.shape[0]
        rows = [np.asarray(M, dtype=np.float64) for M in (G, A) if M is not None]
        self.H = np.array(H, dtype=np.float64)  # private writable copies
        self.A = np.vstack(rows) if rows else np.zeros((0, n))
        self.bupper = np.full(ms + mineq + meq, 1e30)
        self.blower = np.full(ms + mineq + meq, -1e30)
        if ub is not None:
            self.bupper[:ms] = np.where(np.isfinite(ub), ub, 1e30)
        if lb is not None:
            self.blower[:ms] = np.where(np.isfinite(lb), lb, -1e30)
        if h is not None:
            self.bupper[ms : ms + mineq] = h
        self.sense = np.zeros(ms + mineq + meq, dtype=c_int)
        self.sense[ms + mineq :] = 5
        self._eq = slice(ms + mineq, ms + mineq + meq)
        self.options = dict(options)

    def solve(
        self, q: FloatArray, b: FloatArray | None = None, start: FloatArray | None = None
    ) -> QPOutcome:
        """Solve with the linear term `q` (and equality right-hand side `b`); never raises."""
        import daqp

        bupper, blower = self.bupper, self.blower
        if b is not None:  # private arrays: daqp reads them during the call only
            bupper[self._eq] = b
            blower[self._eq] = b
        try:
            x, _, flag, _ = daqp.solve(
                self.H, q, self.A, bupper, blower, self.sense, primal_start=start, **self.options
            )
        except Exception as exc:  # any backend error means "try the next backend"
            return QPOutcome(None, f"{type(exc).__name__}: {exc}")
        if flag <= 0:
            return QPOutcome(None, f"no solution found (daqp exitflag {flag})")
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        if x.shape != q.shape or not np.isfinite(x).all():
            return QPOutcome(None, "non-finite or misshaped solution")
        return QPOutcome(x, "ok")


__all__ = [
    "DEFAULT_FALLBACK",
    "DEFAULT_OPTIONS",
    "PSD_BACKENDS",
    "DaqpQP",
    "QPOutcome",
    "backend_chain",
    "backend_options",
    "check_backend",
    "qpsolvers",
    "readonly",
    "solve_qp",
]
