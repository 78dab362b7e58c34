"""`SymbolicModel`: discrete-time dynamics defined with CasADi, linearised by CasADi Jacobians.

The step map and its Jacobians are built once, as named `casadi.Function`s, and evaluated with
numbers afterwards. `linearize(x, a)` returns `LinearDynamics(Fs, Fa, f1)` with
`f1 = f(x̄, ā) − Fs x̄ − Fa ā`; for a model that is affine in (x, u) the data are constant and
exact (`f1 = f(0, 0)`), whatever the point.
"""

from __future__ import annotations

import copy
import re
from collections import Counter
from collections.abc import Callable
from typing import Any, Literal

import casadi as cs
import numpy as np

from adrctl._validation import FloatArray, check_array
from adrctl.errors import DimensionError, ModelError
from adrctl.models.linear import LinearDynamics

Symbolic = Any  # casadi.SX or casadi.MX


def check_symbol(name: str, sym: Symbolic) -> int:
    """Return the length of the column symbol `sym`, or raise a typed error naming `name`."""
    if not isinstance(sym, (cs.SX, cs.MX)):
        raise ModelError(f"{name}: expected a CasADi SX or MX symbol, got {type(sym).__name__}")
    if not sym.is_valid_input():
        raise ModelError(f"{name}: expected purely symbolic entries (cs.SX.sym), got an expression")
    if sym.size2() != 1:
        raise DimensionError(f"{name}: expected a column symbol of shape (n, 1), got {sym.shape}")
    return int(sym.size1())


def _symbol_key(sym: Symbolic) -> int:
    # Symbols are told apart by identity, not by name: two `SX.sym("x")` are different symbols.
    return int(sym.element_hash()) if isinstance(sym, cs.SX) else hash(sym)


def free_symbols(expr: Symbolic, *allowed: Symbolic) -> list[str]:
    """Names of the symbols of `expr` that are none of the entries of `allowed`.

    Symbols are compared by identity, so a different symbol that merely shares a name with an
    allowed one (say the `x` of another model) is reported as free.
    """
    known = {_symbol_key(s) for a in allowed for s in cs.symvar(a)}
    return sorted({str(s) for s in cs.symvar(expr) if _symbol_key(s) not in known})


def function_name(*parts: str) -> str:
    """A valid CasADi function name from `parts` (letters, digits, single underscores)."""
    text = re.sub(r"_+", "_", re.sub(r"[^0-9A-Za-z]", "_", "_".join(parts))).strip("_")
    return text if text[:1].isalpha() else f"f_{text}".rstrip("_")


def _check_distinct(name: str, sym: Symbolic) -> None:
    """Raise `ModelError` if an entry of the column symbol `sym` appears more than once."""
    if sum(int(p.numel()) for p in cs.symvar(sym)) == int(sym.numel()):
        return
    if isinstance(sym, cs.SX):
        entries = [sym[i] for i in range(sym.size1())]
        counts = Counter(_symbol_key(e) for e in entries)
        twice = sorted({str(e) for e in entries if counts[_symbol_key(e)] > 1})
        raise ModelError(
            f"{name}: expected distinct symbols, got {', '.join(twice)} more than once"
        )
    raise ModelError(f"{name}: expected distinct symbols, got a symbol more than once")


def check_inputs(x: Symbolic, u: Symbolic) -> tuple[int, int]:
    """Return `(nx, nu)` of the column symbols `x`, `u`: one CasADi type, no shared entry."""
    nx, nu = check_symbol("x", x), check_symbol("u", u)
    _check_distinct("x", x)
    _check_distinct("u", u)
    if type(x) is not type(u):
        raise ModelError(
            f"u: expected a CasADi {type(x).__name__} symbol like x, got {type(u).__name__}"
        )
    in_x = {_symbol_key(s) for s in cs.symvar(x)}
    shared = sorted({str(s) for s in cs.symvar(u) if _symbol_key(s) in in_x})
    if shared:
        raise ModelError(f"u: shares symbols with x: {', '.join(shared)}")
    return nx, nu


#: CasADi operations that are constant or affine on pieces only: their Jacobian can be constant
#: (`cs.is_linear` then says True) while the expression jumps between pieces (`sign`, `floor`,
#: `fmod`, `if_else`, comparisons, logic, `fmin`/`fmax`, ...).
_PIECEWISE_OPS = frozenset(
    getattr(cs, name)
    for name in (
        "OP_SIGN", "OP_FLOOR", "OP_CEIL", "OP_FMOD", "OP_REMAINDER", "OP_IF_ELSE_ZERO",
        "OP_LT", "OP_LE", "OP_EQ", "OP_NE", "OP_NOT", "OP_AND", "OP_OR", "OP_COPYSIGN",
        "OP_FMIN", "OP_FMAX", "OP_FABS",
    )
    if hasattr(cs, name)
)  # fmt: skip


def is_affine(expr: Symbolic, x: Symbolic, u: Symbolic) -> bool:
    """Whether `expr` is affine in (x, u) everywhere, so its linear data at 0 are exact.

    CasADi's `is_linear` checks that the Jacobian is constant, which piecewise operations
    (`sign`, `floor`, `fmod`, `if_else`, ...) also pass: an expression that uses any of them
    counts as nonlinear here and is linearised at the point asked for. An MX expression that
    cannot be expanded to SX (calls of external functions, say) counts as nonlinear too.
    """
    if not cs.is_linear(expr, cs.vertcat(x, u)):
        return False
    fun = cs.Function("affine_check", [x, u], [expr])
    if isinstance(expr, cs.MX):
        try:
            fun = fun.expand()
        except RuntimeError:
            return False
    return not any(fun.instruction_id(k) in _PIECEWISE_OPS for k in range(fun.n_instructions()))


def _holds_casadi(value: Any) -> bool:
    if isinstance(value, (cs.SX, cs.MX)):
        return True
    return isinstance(value, (list, tuple)) and any(_holds_casadi(v) for v in value)


def as_expression(name: str, expr: Any, like: Symbolic) -> Symbolic:
    """Convert finite numbers to a constant CasADi expression of the symbol type of `like`.

    Raises:
        ModelError: `None`, a list of CasADi entries (stack them with `casadi.vertcat`),
            strings, objects or non-finite numbers.
    """
    if isinstance(expr, (cs.SX, cs.MX)):
        if type(expr) is not type(like):
            raise ModelError(
                f"{name}: expected a CasADi {type(like).__name__} expression like the "
                f"symbols, got {type(expr).__name__}"
            )
        return expr
    if _holds_casadi(expr):
        raise ModelError(
            f"{name}: expected one CasADi expression, got a {type(expr).__name__} of CasADi "
            "entries; stack them with casadi.vertcat"
        )
    if isinstance(expr, cs.DM):
        expr = np.array(expr, dtype=np.float64)
    try:
        values = check_array(name, expr)
    except DimensionError as exc:
        found = str(exc).split(", ", 1)[-1]  # "got str", "found nan at index (0,)", ...
        raise ModelError(f"{name}: expected a CasADi expression, {found}") from exc
    return type(like)(cs.DM(values))


def _positive(value: Any) -> bool:
    """Whether `value` is a finite positive real number (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        return False
    return bool(np.isfinite(value) and value > 0)


def _column(name: str, expr: Symbolic, rows: int | None) -> Symbolic:
    if expr.size2() != 1 and expr.size1() == 1:
        expr = expr.T
    if expr.size2() != 1 or (rows is not None and expr.size1() != rows):
        want = f"({rows}, 1)" if rows is not None else "(n, 1)"
        raise DimensionError(f"{name}: expected shape {want}, got {expr.shape}")
    return expr


class NotPicklable:
    """Mixin of objects holding CasADi SX expressions: `pickle` refused with a `ModelError`.

    SX expressions pickle only inside CasADi's pickle contexts, and CasADi's own error does not
    say what to do. `copy.copy` and `copy.deepcopy` still copy the object (SX expressions
    copy in memory).
    """

    def __reduce_ex__(self, protocol: Any) -> Any:
        raise ModelError(
            f"{type(self).__name__}: cannot be pickled (it holds CasADi SX expressions); "
            "copy.deepcopy works in one process, and other processes should build it "
            "themselves (pass a function that makes it, as gymnasium's env makers do)"
        )

    def __copy__(self) -> Any:
        new = type(self).__new__(type(self))
        new.__dict__.update(self.__dict__)
        return new

    def __deepcopy__(self, memo: dict[int, Any]) -> Any:
        new = type(self).__new__(type(self))
        memo[id(self)] = new
        new.__dict__.update(copy.deepcopy(self.__dict__, memo))
        return new


class SymbolicModel(NotPicklable):
    """Discrete-time dynamics `x_{t+1} = f(x_t, u_t)` from CasADi symbols.

    Build one with `SymbolicModel.discrete` or `SymbolicModel.continuous`.

    Attributes:
        nx: state dimension.
        nu: action dimension.
        x: the state symbol, a column of length nx.
        u: the action symbol, a column of length nu.
        x_next: the step expression in `x`, `u`.
        name: the model's name (prefix of its CasADi functions).
        dt: the time step [s], or None for a model given in discrete time.
        is_linear: whether the step is affine in (x, u), so its linear data are exact everywhere
            (`is_affine`: a constant Jacobian and no piecewise operation such as `sign`).
    """

    def __init__(
        self, x: Symbolic, u: Symbolic, x_next: Symbolic, *, name: str, dt: float | None = None
    ) -> None:
        self.nx, self.nu = check_inputs(x, u)
        if not isinstance(name, str) or not name:
            raise ModelError(f"name: expected a non-empty string, got {name!r}")
        if dt is not None and not _positive(dt):
            raise ModelError(f"dt: expected a positive time step or None, got {dt!r}")
        x_next = _column("x_next", as_expression("x_next", x_next, x), self.nx)
        extra = free_symbols(x_next, x, u)
        if extra:
            raise ModelError(f"x_next: depends on symbols other than x and u: {', '.join(extra)}")
        self.x, self.u, self.x_next, self.name, self.dt = x, u, x_next, str(name), dt
        self.is_linear = is_affine(x_next, x, u)
        self._step = cs.Function(
            function_name(self.name, "step"), [x, u], [x_next], ["x", "u"], ["x_next"]
        )
        self._linearize = cs.Function(
            function_name(self.name, "linearize"),
            [x, u],
            [x_next, cs.jacobian(x_next, x), cs.jacobian(x_next, u)],
            ["x", "u"],
            ["x_next", "Fs", "Fa"],
        )
        self._exact: LinearDynamics | None = None
        if self.is_linear:  # affine: its data are finite everywhere or nowhere
            try:
                self._exact = self._evaluate(np.zeros(self.nx), np.zeros(self.nu))
            except ModelError as exc:
                what = str(exc).rsplit("(", 1)[-1].rstrip(")")
                raise ModelError(
                    f"x_next: the affine step of the model {self.name!r} has a NaN or infinite "
                    f"coefficient ({what})"
                ) from None

    @classmethod
    def discrete(
        cls,
        x: Symbolic,
        u: Symbolic,
        x_next: Symbolic,
        name: str = "model",
        dt: float | None = None,
    ) -> SymbolicModel:
        """Model from a discrete-time step expression `x_next(x, u)`; `dt` [s] is informative."""
        return cls(x, u, x_next, name=name, dt=dt)

    @classmethod
    def continuous(
        cls,
        x: Symbolic,
        u: Symbolic,
        xdot: Symbolic,
        dt: float,
        method: Literal["euler", "rk4"] = "euler",
        name: str = "model",
    ) -> SymbolicModel:
        """Model from an ODE `xdot(x, u)`, discretised with step `dt` [s], `u` held constant.

        `method="euler"` is explicit Euler; `"rk4"` the classical fourth-order Runge-Kutta step.
        """
        nx, _ = check_inputs(x, u)
        if not isinstance(name, str) or not name:
            raise ModelError(f"name: expected a non-empty string, got {name!r}")
        if not _positive(dt):
            raise ModelError(f"dt: expected a positive time step, got {dt!r}")
        xdot = _column("xdot", as_expression("xdot", xdot, x), nx)
        extra = free_symbols(xdot, x, u)
        if extra:
            raise ModelError(f"xdot: depends on symbols other than x and u: {', '.join(extra)}")
        ode = cs.Function(function_name(name, "ode"), [x, u], [xdot])
        h = float(dt)
        if method == "euler":
            x_next = x + h * ode(x, u)
        elif method == "rk4":
            k1 = ode(x, u)
            k2 = ode(x + h / 2 * k1, u)
            k3 = ode(x + h / 2 * k2, u)
            k4 = ode(x + h * k3, u)
            x_next = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        else:
            raise ModelError(f"method: expected 'euler' or 'rk4', got {method!r}")
        return cls(x, u, x_next, name=name, dt=h)

    def _undefined(self, what: str, x: FloatArray, a: FloatArray, values: FloatArray) -> None:
        """Raise `ModelError` when `values` (the step or its Jacobians at (x, a)) are not finite."""
        if not np.isfinite(values).all():
            raise ModelError(
                f"x, a: the model {self.name!r} is undefined at x={x.tolist()}, a={a.tolist()} "
                f"({what} is not finite)"
            )

    def _evaluate(self, x: FloatArray, a: FloatArray) -> LinearDynamics:
        values = [np.array(v, dtype=np.float64) for v in self._linearize(x, a)]
        for what, v in zip(("the step", "d step / dx", "d step / da"), values, strict=True):
            self._undefined(what, x, a, v)
        x_next, Fs, Fa = values[0].ravel(), values[1], values[2]
        f1 = x_next - Fs @ x - Fa @ a
        return LinearDynamics(Fs=Fs, Fa=Fa, f1=f1)

    def step(self, x: Any, a: Any) -> FloatArray:
        """Next state `f(x, a)` as a new array of shape (nx,).

        Raises:
            DimensionError: wrong shapes or non-finite `x`, `a`.
            ModelError: the step is not finite at (x, a) (say `log` of a negative number).
        """
        x = check_array("x", x, (self.nx,))
        a = check_array("a", a, (self.nu,))
        out = np.array(self._step(x, a), dtype=np.float64).ravel()
        self._undefined("the step", x, a, out)
        return out

    def linearize(self, x: Any = None, a: Any = None) -> LinearDynamics:
        """Linear data `(Fs, Fa, f1)` at (x, a); exact, and needs no point, for linear models."""
        if self._exact is not None and x is None and a is None:
            return self._exact
        if self._exact is not None and (x is None or a is None):
            raise ModelError(
                f"x, a: give both or neither; the model {self.name!r} is linear and needs no point"
            )
        if x is None or a is None:
            raise ModelError(
                f"x, a: the model {self.name!r} is nonlinear; linearize needs a point (x, a)"
            )
        x = check_array("x", x, (self.nx,))
        a = check_array("a", a, (self.nu,))
        if self._exact is not None:
            return self._exact
        return self._evaluate(x, a)

    def linearize_along(self, xs: Any, us: Any) -> list[LinearDynamics]:
        """Linear data at each (x_t, u_t) of a nominal trajectory, one per step.

        `us` has T rows; `xs` has T or T+1 rows (a final state is ignored).
        """
        us = check_array("us", us, (None, self.nu))
        T = us.shape[0]
        xs = check_array("xs", xs, (None, self.nx))
        if xs.shape[0] not in (T, T + 1):
            raise DimensionError(
                f"xs: expected shape ({T}, {self.nx}) or ({T + 1}, {self.nx}), got {xs.shape}"
            )
        if self._exact is not None:
            return [self._exact] * T
        return [self._evaluate(xs[t], us[t]) for t in range(T)]

    def rollout(self, x0: Any, us: Any) -> FloatArray:
        """States x_0..x_T, shape (T+1, nx), of the nonlinear model under actions `us`."""
        x = check_array("x0", x0, (self.nx,))
        us = check_array("us", us, (None, self.nu))
        xs = [x]
        for a in us:
            xs.append(np.array(self._step(xs[-1], a), dtype=np.float64).ravel())
            self._undefined("the step", xs[-2], a, xs[-1])
        return np.vstack(xs)

    def function(self) -> Callable[..., Any]:
        """The named CasADi step function `(x, u) -> x_next`."""
        return self._step

    def __repr__(self) -> str:
        kind = "linear" if self.is_linear else "nonlinear"
        return f"SymbolicModel({self.name!r}, nx={self.nx}, nu={self.nu}, dt={self.dt}, {kind})"


__all__ = ["LinearDynamics", "SymbolicModel"]
