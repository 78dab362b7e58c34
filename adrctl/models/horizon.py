"""`HorizonFunctions`: the remaining horizon of a model and its constraints as CasADi functions.

For a start stage k and the n = T - k remaining actions stacked in `U = [u_k; ...; u_{T-1}]`,
`residual(k)` is a named `casadi.Function` `(x, U) -> (c, J, X)`:

- `c`: every constraint row of the stages k..T, stacked stage after stage, evaluated along the
  model's rollout `x_k = x`, `x_{j+1} = f(x_j, u_j)` (the terminal rows on `x_T`);
- `J = dc/dU`, the condensed Jacobian (the sensitivities of the rows to every remaining action);
- `X`: the predicted states `x_k..x_T`, shape (nx, n + 1).

`values(k)` is `(x, U) -> (c, X)`, the residual alone (cheaper, for chord steps), and
`newton(k)` is `(x, U, lam) -> (c, J, X, L)` with `L = sum_i lam_i d^2 c_i / dU^2`, the constraints'
part of the Lagrangian's Hessian, for Newton steps.

One call evaluates the rollout, the constraints and their Jacobians along the whole remaining
horizon, so the per-step cost of a Gauss-Newton iteration is one CasADi call however long the
horizon. `casadi.Function.map` is not used: a map of the stage functions would return the
per-stage Jacobian blocks, which the condensing (the products along the rollout) and the
curvature would then chain in numpy at every iteration, the Python work this path avoids;
here CasADi does the chaining inside one SX function. The functions are built once per start
stage, on first use, and cached; nothing is built on the hot path afterwards. Their outputs
are dense, so that `Evaluator` can evaluate them through CasADi's buffer interface into
preallocated numpy arrays (about 10 us a call, against 35-80 us for a call with numpy
arguments).
"""

from __future__ import annotations

from typing import Any

import casadi as cs
import numpy as np

from adrctl.errors import ModelError
from adrctl.models.constraints import ConstraintSchedule
from adrctl.models.symbolic import SymbolicModel, function_name


class HorizonFunctions:
    """Rollout, constraint residuals and condensed Jacobians of a schedule, per start stage.

    Args:
        model: the (nonlinear) dynamics.
        schedule: equality constraints of `model` over the horizon T.

    Attributes:
        horizon: T.
        rows: number of constraint rows at each step 0..T.
    """

    def __init__(self, model: SymbolicModel, schedule: ConstraintSchedule) -> None:
        if not isinstance(model, SymbolicModel):
            raise ModelError(f"model: expected a SymbolicModel, got {type(model).__name__}")
        if not isinstance(schedule, ConstraintSchedule):
            raise ModelError(
                f"schedule: expected a ConstraintSchedule, got {type(schedule).__name__}"
            )
        if schedule.model is not model:
            raise ModelError(
                f"schedule: built on another model object ({schedule.model!r}), not on {model!r}"
            )
        self.model, self.schedule = model, schedule
        self.horizon = T = schedule.horizon
        self.rows = [schedule.rows(t) for t in range(T + 1)]
        x, u = model.x, model.u
        self._stage = [
            cs.Function(function_name(model.name, f"rows_{t}"), [x, u], [schedule.expression(t)])
            for t in range(T + 1)
        ]
        self._step = model.function()
        self._cache: dict[int, Any] = {}
        self._newton: dict[int, Any] = {}
        self._values: dict[int, Any] = {}

    def remaining_rows(self, k: int) -> int:
        """Number of constraint rows of the stages k..T."""
        return sum(self.rows[k:])

    def residual(self, k: int) -> Any:
        """The function `(x, U) -> (c, J, X)` for start stage `k` (0 <= k < T); see module doc."""
        if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k < self.horizon:
            raise ModelError(f"k: expected a start stage in 0..{self.horizon - 1}, got {k!r}")
        fun = self._cache.get(k)
        if fun is None:
            fun = self._cache[k] = self._build(k)
        return fun

    def values(self, k: int) -> Any:
        """The function `(x, U) -> (c, X)` for start stage `k`: residual and states only."""
        fun = self._values.get(k)
        if fun is None:
            x, U = cs.SX.sym("x", self.model.nx), cs.SX.sym("U", self.model.nu * (self.horizon - k))
            c, _, X = self.residual(k)(x, U)
            fun = self._values[k] = cs.Function(
                function_name(self.model.name, f"values_{k}"),
                [x, U],
                [c, X],
                ["x", "U"],
                ["c", "X"],
            )
        return fun

    def newton(self, k: int) -> Any:
        """The function `(x, U, lam) -> (c, J, X, L)` for start stage `k`; see module doc."""
        fun = self._newton.get(k)
        if fun is None:
            res = self.residual(k)
            x, U = cs.SX.sym("x", self.model.nx), cs.SX.sym("U", self.model.nu * (self.horizon - k))
            lam = cs.SX.sym("lam", self.remaining_rows(k))
            c, J, X = res(x, U)
            L = cs.hessian(cs.dot(lam, c), U)[0]
            fun = self._newton[k] = cs.Function(
                function_name(self.model.name, f"newton_{k}"),
                [x, U, lam],
                [c, J, X, cs.densify(L)],
                ["x", "U", "lam"],
                ["c", "J", "X", "L"],
            )
        return fun

    def _build(self, k: int) -> Any:
        m, T = self.model, self.horizon
        n = T - k
        x = cs.SX.sym("x", m.nx)
        U = cs.SX.sym("U", m.nu * n)
        states = [x]
        rows = []
        for j in range(n):
            u = U[j * m.nu : (j + 1) * m.nu]
            rows.append(self._stage[k + j](states[-1], u))
            states.append(self._step(states[-1], u))
        rows.append(self._stage[T](states[-1], cs.SX.zeros(m.nu)))
        c = cs.vertcat(*rows)
        return cs.Function(
            function_name(m.name, f"horizon_{k}"),
            [x, U],
            [cs.densify(c), cs.densify(cs.jacobian(c, U)), cs.densify(cs.horzcat(*states))],
            ["x", "U"],
            ["c", "J", "X"],
        )


class Evaluator:
    """Evaluates a dense-output `casadi.Function` into preallocated float64 arrays (no copies).

    `evaluate(*args)` copies the arguments in, runs the function and returns its outputs as
    arrays of their CasADi shapes; the arrays are overwritten by the next call.
    """

    def __init__(self, fun: Any) -> None:
        self.fun = fun
        self._buffer, self._run = fun.buffer()
        self._args = [np.zeros(fun.size_in(i)[::-1]) for i in range(fun.n_in())]
        self._outs = [np.zeros(fun.size_out(i)[::-1]) for i in range(fun.n_out())]
        for i, arr in enumerate(self._args):
            self._buffer.set_arg(i, memoryview(arr))  # type: ignore[arg-type]
        for i, arr in enumerate(self._outs):
            if fun.nnz_out(i) != arr.size:
                raise ModelError(f"{fun.name()}: output {i} is sparse; build it with cs.densify")
            self._buffer.set_res(i, memoryview(arr))  # type: ignore[arg-type]
        # CasADi stores column-major: the transposed views have the CasADi shapes.
        self.outputs = [arr.T for arr in self._outs]

    def evaluate(self, *args: Any) -> list[Any]:
        """The outputs at `args` (views into the evaluator's arrays, valid until the next call)."""
        for arr, value in zip(self._args, args, strict=True):
            arr.reshape(-1)[:] = np.ravel(value)
        self._run()
        return self.outputs


__all__ = ["Evaluator", "HorizonFunctions"]
