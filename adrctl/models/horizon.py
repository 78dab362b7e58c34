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
horizon. The functions are built once per start stage, on first use, and cached; nothing is
built on the hot path afterwards. Their outputs are dense, so that `Evaluator` can evaluate them
through CasADi's buffer interface into preallocated numpy arrays (about 10 us a call, against
35-80 us for a call with numpy arguments). Common subexpressions are eliminated (`cse`) in the
functions of up to `CSE_MAX_INSTRUCTIONS` instructions (its build cost grows with the size), and
`compile()` turns every stage's functions into C through `adrctl.models.codegen` (the same
numbers, about ten times faster evaluations of the Newton functions, a one-time build).

`casadi.Function.map` is not used, by measurement: `adrctl bench --only nonlinear` times the
stage-0 linearisation of the quadrotor task both ways. The stage Jacobians `(A_j, B_j)` of a
`Function.map` (after a `Function.mapaccum` rollout, in one MX function through the same buffer
interface) take two to two and a half times the condensed function's single call, and chaining
them into the condensed sensitivities in numpy, which every iteration would need, makes it 8-10
times (14.9 against 114 us in the stored full bench run, 13.3 against 128 us in a quick one;
the constraint rows not even applied). The condensed SX function does that chaining inside
CasADi.
"""

from __future__ import annotations

from typing import Any

import casadi as cs
import numpy as np

from adrctl._validation import check_array
from adrctl.errors import DimensionError, ModelError
from adrctl.models.codegen import compile_functions
from adrctl.models.constraints import ConstraintSchedule
from adrctl.models.symbolic import SymbolicModel, function_name

#: Functions up to this many instructions are rebuilt with common subexpressions eliminated
#: (CasADi's `cse` option: about 15 % fewer instructions, the same values). CSE costs about
#: 10-20 µs per instruction to build, ten times the plain build, so larger functions are kept
#: as built: the cart-pole's (T = 50) Newton function of stage 0 has 569,000 instructions and
#: took 10.7 s with CSE against 1.0 s without, its first episode about 10 minutes in all. Every
#: function of the quadrotor task (at most 24,190) is below the limit.
CSE_MAX_INSTRUCTIONS = 50_000


def _function(name: str, inputs: list[Any], outputs: list[Any], names: tuple[Any, Any]) -> Any:
    """`casadi.Function(name, inputs, outputs, *names)`, with CSE if it is small enough."""
    fun = cs.Function(name, inputs, outputs, *names)
    if fun.n_instructions() <= CSE_MAX_INSTRUCTIONS:
        fun = cs.Function(name, inputs, outputs, *names, {"cse": True})
    return fun


def check_model_and_schedule(model: Any, schedule: Any) -> None:
    """Refuse a pair that is not a `SymbolicModel` and a `ConstraintSchedule` built on it.

    Raises:
        ModelError: naming `model` or `schedule` and what was found.
    """
    if not isinstance(model, SymbolicModel):
        raise ModelError(f"model: expected a SymbolicModel, got {type(model).__name__}")
    if not isinstance(schedule, ConstraintSchedule):
        raise ModelError(f"schedule: expected a ConstraintSchedule, got {type(schedule).__name__}")
    if schedule.model is not model:
        raise ModelError(
            f"schedule: built on another model object ({schedule.model!r}), not on {model!r}"
        )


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
        check_model_and_schedule(model, schedule)
        self.model, self.schedule = model, schedule
        self.version = schedule.version
        self.horizon = T = schedule.horizon
        self.rows = [schedule.rows(t) for t in range(T + 1)]
        x, u = model.x, model.u
        self._stage = [
            cs.Function(function_name(model.name, f"rows_{t}"), [x, u], [schedule.expression(t)])
            for t in range(T + 1)
        ]
        self._step = model.function()
        self._cache: dict[int, Any] = {}
        self._live: dict[int, Any] = {}
        self._newton: dict[int, Any] = {}
        self._values: dict[int, Any] = {}

    def check_current(self) -> None:
        """Raise `ModelError` if constraints were added to the schedule after these functions.

        The functions hold the rows the schedule had when they were built; a later `add` would
        otherwise be ignored silently.
        """
        if self.schedule.version != self.version:
            raise ModelError(
                f"schedule: {self.schedule.version - self.version} constraint(s) were added "
                f"after this layer was built (it has the first {self.version}); build a new "
                "layer from the schedule to use them"
            )

    def _start(self, k: Any) -> int:
        """`k` as an int start stage in 0..T-1 (Python or numpy integer), else `ModelError`.

        Also `check_current`: every per-stage function refuses a schedule grown since.
        """
        self.check_current()
        if isinstance(k, (bool, np.bool_)) or not isinstance(k, (int, np.integer)):
            raise ModelError(
                f"k: expected an integer start stage in 0..{self.horizon - 1}, got {k!r}"
            )
        if not 0 <= int(k) < self.horizon:
            raise ModelError(f"k: expected a start stage in 0..{self.horizon - 1}, got {int(k)}")
        return int(k)

    def terminal(self, x: Any) -> Any:
        """The terminal rows' residual at the final state `x` (a CasADi DM, (rows[T], 1))."""
        x = check_array("x", x, (self.model.nx,))
        return self._stage[self.horizon](x, np.zeros(self.model.nu))

    def remaining_rows(self, k: int) -> int:
        """Number of constraint rows of the stages k..T (`k` a start stage in 0..T-1)."""
        return sum(self.rows[self._start(k) :])

    def residual(self, k: int) -> Any:
        """The function `(x, U) -> (c, J, X)` for start stage `k` (0 <= k < T); see module doc."""
        k = self._start(k)
        fun = self._cache.get(k)
        if fun is None:
            fun = self._cache[k] = self._build(k)
        return fun

    def live_rows(self, k: int) -> Any:
        """The rows of `residual(k)`'s `c` that some remaining action affects, or None: all.

        Structural (from the Jacobian's sparsity), as an index array: the rows of stage k's
        state constraints, for one, depend on no remaining action.
        """
        k = self._start(k)
        self.residual(k)
        return self._live[k]

    def values(self, k: int) -> Any:
        """The function `(x, U) -> (c, X)` for start stage `k`: residual and states only."""
        k = self._start(k)
        fun = self._values.get(k)
        if fun is None:
            x, U = cs.SX.sym("x", self.model.nx), cs.SX.sym("U", self.model.nu * (self.horizon - k))
            c, _, X = self.residual(k)(x, U)
            fun = self._values[k] = _function(
                function_name(self.model.name, f"values_{k}"),
                [x, U],
                [c, X],
                (["x", "U"], ["c", "X"]),
            )
        return fun

    def newton(self, k: int) -> Any:
        """The function `(x, U, lam) -> (c, J, X, L)` for start stage `k`; see module doc."""
        k = self._start(k)
        fun = self._newton.get(k)
        if fun is None:
            res = self.residual(k)
            x, U = cs.SX.sym("x", self.model.nx), cs.SX.sym("U", self.model.nu * (self.horizon - k))
            lam = cs.SX.sym("lam", self.remaining_rows(k))
            c, J, X = res(x, U)
            L = cs.hessian(cs.dot(lam, c), U)[0]
            fun = self._newton[k] = _function(
                function_name(self.model.name, f"newton_{k}"),
                [x, U, lam],
                [c, J, X, cs.densify(L)],
                (["x", "U", "lam"], ["c", "J", "X", "L"]),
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
        J = cs.jacobian(c, U)
        live = np.unique(np.asarray(J.sparsity().row(), dtype=np.int64))
        self._live[k] = None if live.size == c.numel() else live
        return _function(
            function_name(m.name, f"horizon_{k}"),
            [x, U],
            [cs.densify(c), cs.densify(J), cs.densify(cs.horzcat(*states))],
            (["x", "U"], ["c", "J", "X"]),
        )

    def compile(self, **options: Any) -> None:
        """Build every stage's three functions now and replace them by compiled ones.

        `options` go to `adrctl.models.codegen.compile_functions` (`flags`, `jobs`,
        `directory`); one C file per start stage, one cached shared library in all.
        """
        stages = [k for k in range(self.horizon) if self.remaining_rows(k)]
        groups = [[self.residual(k), self.values(k), self.newton(k)] for k in stages]
        if not groups:
            return
        built = compile_functions(groups, name=function_name(self.model.name, "horizon"), **options)
        for k in stages:
            for cache in (self._cache, self._values, self._newton):
                cache[k] = built[cache[k].name()]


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
        self._flat = [arr.reshape(-1) for arr in self._args]

    def evaluate(self, *args: Any) -> list[Any]:
        """The outputs at `args` (views into the evaluator's arrays, valid until the next call).

        Each argument is a vector of the input's size (or an array of its shape, read
        column-major like CasADi).
        """
        if len(args) != len(self._flat):
            raise DimensionError(f"evaluate: expected {len(self._flat)} arguments, got {len(args)}")
        for i, (flat, value) in enumerate(zip(self._flat, args, strict=True)):
            if getattr(value, "ndim", 0) != 1:
                value = np.ravel(value, order="F")
            if value.shape != flat.shape:  # a scalar was broadcast, other sizes numpy's error
                raise DimensionError(
                    f"evaluate: argument {i}: expected {flat.size} values, got {value.size}"
                )
            np.copyto(flat, value)
        self._run()
        return self.outputs


__all__ = ["Evaluator", "HorizonFunctions", "check_model_and_schedule"]
