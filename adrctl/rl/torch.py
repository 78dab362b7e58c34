"""`ADRLayer`: the ADR correction as a differentiable torch module, for batches on any device.

ADR's correction at stage t is one affine map per stage, `a_hat = M_t a + K_t x + k_t`
(`ADRPlan.affine_map`; `M_t = Z_t Z_t^T` keeps the free directions of the action). The layer
stacks these maps once, as buffers of shape (T + 1, nu, nu), (T + 1, nu, nx) and (T + 1, nu),
the extra slot T being the identity that every time outside the plan maps to. A time shared by
the rows is two matrix products. With a time per row, a large batch (from `_GROUPED_ROWS`
rows) is grouped by stage and each group is two products, rows at stages that pass actions
unchanged (rank 0, or outside the plan) are copied; a small one gathers each row's maps and
applies them with batched products (the identity for rows that pass).

On the CPU (float32 and float64 layers) a shared time from `_NUMPY_ROWS` rows and the grouped
rows compute forward and backward by numpy on zero-copy views of the tensors, inside custom
autograd functions: torch's CPU product of a tall (N, 5) matrix by a small one is several
times slower than numpy's. Other devices and dtypes, tensor subclasses, `torch.func`
transforms and forward-mode AD (`torch.autograd.forward_ad`) use torch's operations (with a
time per row, the gathered maps at any batch size); the results agree to round-off.

Because the map is affine, the layer is differentiable in `a` and `x` (`d a_hat / d a = M_t`),
so a policy can be trained through it: the gradient then moves only the free directions,
those that the constraints leave to the policy.

It applies the exact equality correction of the plan only. Action bounds (the lexicographic QP)
and a `SafetyLayer`'s lookahead are not part of it: they are not one affine map. In training,
keep `ADRSafetyWrapper` (or the `SafetyLayer`) on the environment so that the executed action
also meets them.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from adrctl._validation import check_flag
from adrctl.errors import ConfigError, DimensionError, ModelError

_PLAN_ATTRIBUTES = ("affine_map", "horizon", "t0", "nx", "nu", "rank")

#: Cached repeated biases (stage, rows) before the cache is emptied.
_BIAS_CACHE = 256

#: Rows from which the CPU path computes by numpy (`_NumpyShared`, and grouped rows); below,
#: torch's operations, whose fixed cost per call is lower (measured crossover of forward +
#: backward with a shared time near 512 rows on one thread).
_NUMPY_ROWS = 512

#: Rows from which a batch with a time per row is grouped by stage; below, each row's maps are
#: gathered and applied by a batched product (grouping costs a sort and a few operations per
#: stage, which small batches do not repay; measured crossover near 600 rows on the CPU).
_GROUPED_ROWS = 512


def _plan_of(plan_or_layer: Any) -> Any:
    """The ADRPlan: the argument itself, or its `.plan` (a `SafetyLayer`), checked by duck type."""
    plan = plan_or_layer
    if not all(hasattr(plan, name) for name in _PLAN_ATTRIBUTES):
        plan = getattr(plan_or_layer, "plan", None)
    if plan is None or not all(hasattr(plan, name) for name in _PLAN_ATTRIBUTES):
        raise ModelError(
            "plan_or_layer: expected an ADRPlan or an object with an ADRPlan as `.plan` (a "
            f"SafetyLayer), got {type(plan_or_layer).__name__}"
        )
    return plan


class _Arrays(NamedTuple):
    """One stage's maps as numpy arrays (float32 or float64 layers on the CPU)."""

    MT: np.ndarray
    """M_t transposed, (nu, nu): a view of the layer's buffer."""
    M: np.ndarray
    """M_t, (nu, nu), contiguous (`grad_a = g M`)."""
    KT: np.ndarray
    """K_t transposed, (nx, nu): a view of the layer's buffer."""
    K: np.ndarray
    """K_t, (nu, nx), contiguous (`grad_x = g K`)."""
    bias: np.ndarray | None
    """k_t repeated on the rows, (N, nu) (a view of `_Group.bias`); None where k_t = 0."""


class _Group(NamedTuple):
    """One stage's maps and the rows they correct (or each row's own maps, gathered)."""

    MT: torch.Tensor
    """M_t transposed, (nu, nu); gathered per row: (N, nu, nu)."""
    KT: torch.Tensor
    """K_t transposed, (nx, nu); gathered per row: (N, nx, nu)."""
    bias: torch.Tensor
    """k_t, (nu,), or one row per row of the batch, (N, nu), when the group holds all rows."""
    rows: slice
    """The stage's rows in `_Stages.order` (with no order: in the batch)."""
    arrays: _Arrays | None = None
    """The same maps as numpy views, for the CPU path (`_NumpyShared`); None: torch only."""


#: Named inputs `(("a", a), ("x", x))`, for the finiteness check's message.
_Named = tuple[tuple[str, torch.Tensor], ...]

#: Marks a missing cache entry (None is a cached value: the actions pass).
_UNKNOWN: Any = object()

#: numpy views of the inputs `(a, x, offset)` on the CPU path (None where the input is None).
_Views = tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]


class _Stages(NamedTuple):
    """Where the rows of a batch are corrected: the stages, each with its rows."""

    groups: list[_Group]
    """The stages that change some row; rows of no group pass (M = I, K = 0, k = 0)."""
    order: torch.Tensor | None
    """The rows of the groups, sorted by stage, (n,) int64; None: one group of all rows."""


def _times(value: torch.Tensor, W: torch.Tensor) -> torch.Tensor:
    """Rows of `value` times `W`: one matrix (nu or nx, nu), or one per row (N, ., nu)."""
    if W.ndim == 2:
        return value.mm(W)
    return torch.bmm(value.unsqueeze(1), W).squeeze(1)


def _state_part(group: _Group, x: torch.Tensor) -> torch.Tensor:
    """`K x + k` on the rows of one stage: the offset of the correction."""
    out = _times(x, group.KT)
    out += group.bias
    return out


def _action_part(group: _Group, a: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """`M a + offset` on the rows of one stage: the correction, its offset given."""
    out = _times(a, group.MT)
    out += offset
    return out


def _correct(
    group: _Group, a: torch.Tensor | None, x: torch.Tensor | None, offset: torch.Tensor | None
) -> torch.Tensor:
    """`M a + K x + k` on the rows of one stage, or its parts.

    `offset`, when given, replaces `K x + k`; with `a` None the result is the offset alone.
    """
    if offset is None:
        if x is None:
            raise DimensionError("the correction needs `x` or an offset")  # internal misuse
        offset = _state_part(group, x)
    return offset if a is None else _action_part(group, a, offset)


def _cat(parts: list[torch.Tensor]) -> torch.Tensor:
    return parts[0] if len(parts) == 1 else torch.cat(parts)


def _array(value: torch.Tensor) -> np.ndarray:
    """A CPU tensor as a numpy array sharing its memory (no copy)."""
    return value.detach().numpy()


def _numpy_correct(
    arrays: _Arrays, a: np.ndarray | None, x: np.ndarray | None, offset: np.ndarray | None
) -> np.ndarray:
    """`_correct` in numpy: `M a + K x + k` on the rows of one stage, or its parts.

    The same operations in the same order as the torch path (`(K x + k)` first, then `M a`
    added to it), each pass writing into the result or one scratch array; the addition of
    `k_t` is left out where it is zero (the result then differs at most in the sign of a zero).
    """
    if offset is None:
        if x is None:
            raise DimensionError("the correction needs `x` or an offset")  # internal misuse
        offset = np.matmul(x, arrays.KT)
        if arrays.bias is not None:
            offset += arrays.bias
    if a is None:
        return offset
    out = np.matmul(a, arrays.MT)
    out += offset
    return out


def _transformed() -> bool:
    """Whether a `torch.func` transform or a forward-mode AD level (`dual_level`) is active.

    Under either, the layer computes with torch's operations only: its custom autograd
    functions have no forward-mode rule (`jvp`) nor `setup_context`, and numpy would drop
    the tangents.
    """
    return bool(torch._C._are_functorch_transforms_active()) or (
        getattr(torch.autograd.forward_ad, "_current_level", -1) >= 0
    )


def _numpy_ready(*values: torch.Tensor | None) -> bool:
    """Whether plain strided tensors can go through numpy (no subclass, transform or dual level)."""
    if _transformed():
        return False
    for v in values:
        if v is not None and (type(v) is not torch.Tensor or v.layout is not torch.strided):
            return False
    return True


_is_legacy_batched = getattr(torch._C._functorch, "is_legacy_batchedtensor", lambda value: False)


def _numpy_grad(grad: torch.Tensor) -> bool:
    """Whether a backward's incoming gradient can go through numpy.

    Not under transforms (as `_numpy_ready`), nor for the batched gradients of
    `torch.autograd.grad(..., is_grads_batched=True)` (legacy batched tensors, no storage).
    """
    return _numpy_ready(grad) and not _is_legacy_batched(grad)


def _dense(name: str, value: torch.Tensor) -> torch.Tensor:
    """`value` as a strided tensor: sparse layouts made dense, nested tensors refused."""
    if value.is_nested:
        raise DimensionError(f"{name}: expected a dense (strided) tensor, got a nested tensor")
    return value if value.layout is torch.strided else value.to_dense()


def _refuse_non_finite(*named: tuple[str, torch.Tensor]) -> None:
    """The precise finiteness check (after a non-finite sum): name the first bad input."""
    for name, value in named:
        if not bool(torch.isfinite(value).all()):
            raise DimensionError(f"{name}: expected finite entries, found NaN or infinity")


def _check_output(out: np.ndarray, named: _Named) -> None:
    """Refuse non-finite inputs after the fact, from the correction `out` they gave.

    IEEE arithmetic carries a NaN or an infinity of an input into every entry of its row of
    `M a + K x + k` (NaN * 0 is NaN, inf * 0 is NaN, and BLAS computes every product), so a
    finite output means finite inputs: one dot product of the output with itself (written
    just before, in cache) instead of one per input. A non-finite one (or an overflow of the
    squares, from entries of 1e154 in float64) takes the precise check of the inputs, which
    lets finite inputs pass (an overflowing correction is then inf, as torch's). Called
    with numpy's warnings off.
    """
    flat = out.reshape(-1)
    if not math.isfinite(float(np.dot(flat, flat))):
        _refuse_non_finite(*named)


def _group_arrays(stages: _Stages) -> list[_Arrays] | None:
    """Each group's maps as numpy arrays (the CPU path); None if a group has none."""
    arrays = [group.arrays for group in stages.groups]
    return None if any(v is None for v in arrays) else arrays  # type: ignore[return-value]


def _numpy_products(
    rows: np.ndarray, slices: list[slice], matrices: list[np.ndarray]
) -> np.ndarray:
    """Each slice of `rows` times its matrix, in place in one array: `rows[r] @ W`."""
    out = np.empty((len(rows), matrices[0].shape[1]), dtype=rows.dtype)
    for r, W in zip(slices, matrices, strict=True):
        np.matmul(rows[r], W, out=out[r])
    return out


def _numpy_rows(
    stages: _Stages,
    maps: list[_Arrays],
    nu: int,
    a: np.ndarray | None,
    x: np.ndarray | None,
    offset: np.ndarray | None,
) -> np.ndarray:
    """`_RowStages.forward` in numpy: each row through its stage's map, the others passed."""
    if a is not None:
        out = a.copy() if offset is None else a + offset
    elif x is not None:
        out = np.zeros((len(x), nu), dtype=x.dtype)
    else:
        raise DimensionError("the correction needs `a` or `x`")  # internal misuse
    if stages.order is None:
        raise DimensionError("_RowStages needs the rows' order")  # internal misuse
    rows = _array(stages.order)
    a, x, offset = (None if v is None else np.take(v, rows, axis=0) for v in (a, x, offset))
    out[rows] = np.concatenate(
        [
            _numpy_correct(
                arrays,
                None if a is None else a[group.rows],
                None if x is None else x[group.rows],
                None if offset is None else offset[group.rows],
            )
            for group, arrays in zip(stages.groups, maps, strict=True)
        ]
    )
    return out


class _RowStages(torch.autograd.Function):
    """Each row through its stage's map (`_correct`), rows of no group passed (M = I, K = 0).

    Used with a time per row: the rows of the groups are gathered once, sorted by stage, so
    that each stage is two products on a slice; one autograd node for all of them. The
    backward is `grad_a = g M`, `grad_x = g K`, `grad_offset = g` row by row, each computed
    only when its input needs it (`ctx.needs_input_grad`). On the CPU (float32 or float64)
    forward and backward run numpy on zero-copy views (see `_NumpyShared`), except a
    backward under `create_graph`, which stays torch's so that it is differentiable itself.
    """

    @staticmethod
    def forward(
        ctx: Any,
        stages: _Stages,
        nu: int,
        a: torch.Tensor | None,
        x: torch.Tensor | None,
        offset: torch.Tensor | None,
        views: _Views | None,
    ) -> torch.Tensor:
        ctx.stages = stages
        ctx.nx = None if x is None else x.shape[1]
        maps = _group_arrays(stages)
        if maps is not None and views is not None:
            return torch.from_numpy(_numpy_rows(stages, maps, nu, *views))
        # The rows that pass: a, a + offset, or the zero offset of `layer.offset`.
        if a is not None:
            out = a.clone() if offset is None else a + offset
        elif x is not None:
            out = x.new_zeros(len(x), nu)
        else:
            raise DimensionError("the correction needs `a` or `x`")  # internal misuse
        order = stages.order
        if order is None:
            raise DimensionError("_RowStages needs the rows' order")  # internal misuse
        a, x, offset = (None if v is None else v.index_select(0, order) for v in (a, x, offset))
        parts = [
            _correct(
                group,
                None if a is None else a[group.rows],
                None if x is None else x[group.rows],
                None if offset is None else offset[group.rows],
            )
            for group in stages.groups
        ]
        out.index_copy_(0, order, _cat(parts))
        return out

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        _, _, need_a, need_x, need_offset, _ = ctx.needs_input_grad
        groups, order = ctx.stages
        grad_a = grad_x = None
        maps = _group_arrays(ctx.stages)
        if maps is not None and not torch.is_grad_enabled() and _numpy_grad(grad):
            # numpy on the CPU; under `create_graph` torch's below, differentiable itself.
            g_all = _array(grad)
            rows = _array(order)
            g_s = np.take(g_all, rows, axis=0)
            slices = [group.rows for group in groups]
            with np.errstate(over="ignore", invalid="ignore"):
                if need_a:
                    out = g_all.copy()
                    out[rows] = _numpy_products(g_s, slices, [m.M for m in maps])
                    grad_a = torch.from_numpy(out)
                if need_x:
                    out = np.zeros((len(g_all), ctx.nx), dtype=g_all.dtype)
                    out[rows] = _numpy_products(g_s, slices, [m.K for m in maps])
                    grad_x = torch.from_numpy(out)
            return None, None, grad_a, grad_x, (grad if need_offset else None), None
        g = grad.index_select(0, order)
        if need_a:
            grad_a = grad.clone()
            grad_a.index_copy_(0, order, _cat([g[gr.rows].mm(gr.MT.T) for gr in groups]))
        if need_x:
            grad_x = grad.new_zeros(len(grad), ctx.nx)
            grad_x.index_copy_(0, order, _cat([g[gr.rows].mm(gr.KT.T) for gr in groups]))
        return None, None, grad_a, grad_x, (grad if need_offset else None), None


class _NumpyShared(torch.autograd.Function):
    """One stage's correction of all rows computed by numpy on the CPU (a shared time).

    torch's CPU product of a tall (N, 5) float64 matrix by a (5, 5) one is several times
    slower than numpy's (measured 78 against 12 µs at 4,096 rows on one thread): forward and
    backward run numpy on zero-copy views of the tensors. The backward is `grad_a = g M`,
    `grad_x = g K`, `grad_offset = g`, each computed only when its input needs it; under
    `create_graph` (double backward) it is torch's, so that it is differentiable itself.
    """

    @staticmethod
    def forward(
        ctx: Any,
        group: _Group,
        a: torch.Tensor | None,
        x: torch.Tensor | None,
        offset: torch.Tensor | None,
        views: _Views,
        check: _Named | None,
    ) -> torch.Tensor:
        ctx.group = group
        arrays = group.arrays
        if arrays is None:
            raise DimensionError("_NumpyShared needs the stage's arrays")  # internal misuse
        out = _numpy_correct(arrays, *views)
        if check is not None:
            _check_output(out, check)
        return torch.from_numpy(out)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        need_a, need_x, need_offset = ctx.needs_input_grad[1:4]
        group: _Group = ctx.group
        arrays = group.arrays
        grad_a = grad_x = None
        if torch.is_grad_enabled() or arrays is None or not _numpy_grad(grad):
            if need_a:
                grad_a = grad.mm(group.MT.T)
            if need_x:
                grad_x = grad.mm(group.KT.T)
        else:
            g = _array(grad)
            with np.errstate(over="ignore", invalid="ignore"):
                if need_a:
                    grad_a = torch.from_numpy(np.matmul(g, arrays.M))
                if need_x:
                    grad_x = torch.from_numpy(np.matmul(g, arrays.K))
        return None, grad_a, grad_x, (grad if need_offset else None), None, None


class _Passed(torch.autograd.Function):
    """Rows that all pass: `a` copied (or the zero offset), with a zero gradient in `x`.

    Where every row passes (M = I, K = 0, k = 0) the result does not involve `x`; recorded
    when `x` needs a gradient, so that `d/dx` is zero there as on the paths that correct some
    rows, instead of autograd's "not used in the graph" (see `_passed`).
    """

    @staticmethod
    def forward(ctx: Any, a: torch.Tensor | None, x: torch.Tensor, nu: int) -> torch.Tensor:
        ctx.x_shape = x.shape
        return a.clone() if a is not None else x.new_zeros(len(x), nu)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        need_a, need_x, _ = ctx.needs_input_grad
        return (grad if need_a else None), (grad.new_zeros(ctx.x_shape) if need_x else None), None


def _passed(a: torch.Tensor | None, x: torch.Tensor | None, nu: int) -> torch.Tensor:
    """The result where every row passes: a copy of `a` (bit for bit) or zeros (an offset)."""
    if x is not None and x.requires_grad and torch.is_grad_enabled() and not _transformed():
        return _Passed.apply(a, x, nu)
    if a is not None:
        return a.clone()
    if x is None:
        raise DimensionError("the correction needs `a` or `x`")  # internal misuse
    return x.new_zeros(len(x), nu)


def _correct_rows(
    stages: _Stages,
    nu: int,
    a: torch.Tensor | None,
    x: torch.Tensor | None,
    offset: torch.Tensor | None,
    views: _Views | None,
) -> torch.Tensor:
    """The correction (or its parts, as `_correct`) of rows at `stages`.

    `views`: the inputs' numpy views (`ADRLayer._views`), None off the CPU path.

    One stage for all rows (a shared time) goes through numpy on the CPU from `_NUMPY_ROWS`
    rows (`_NumpyShared`; without a gradient to record, numpy directly), elsewhere through
    plain torch operations; several groups go through `_RowStages` (numpy on the CPU).
    """
    if stages.order is not None:
        return _RowStages.apply(stages, nu, a, x, offset, views)
    group = stages.groups[0]
    arrays = group.arrays
    rows = len(a) if a is not None else len(x) if x is not None else 0
    if arrays is None or views is None or rows < _NUMPY_ROWS:
        return _correct(group, a, x, offset)
    if torch.is_grad_enabled() and any(v is not None and v.requires_grad for v in (a, x, offset)):
        return _NumpyShared.apply(group, a, x, offset, views, None)
    return torch.from_numpy(_numpy_correct(arrays, *views))


class ADRLayer(nn.Module):
    """ADR's correction `layer(t, x, a) = M_t a + K_t x + k_t` on batches, differentiable.

    Row i of `layer(t, x, a)` equals `plan.correct(t_i, x[i], a[i])`: in float64 to round-off
    (the tests check 1e-12), and bit for bit the action where the plan passes it unchanged
    (stages of rank 0 and times outside the plan). `t` is an int, shared by the rows, or an
    integer tensor of shape (N,), one time per row. With a time per row, batches from 512 rows
    are grouped by stage (a sort of the rows' stages and, on a GPU, one synchronisation for
    the group sizes), then each group costs two small products; smaller batches gather each
    row's maps (no synchronisation).

    Precision: the buffers are float64 by default; `dtype=torch.float32` (or `.to(torch.float32)`)
    computes in float32, whose correction carries a round-off of about 1e-7 times
    `|M_t| |a| + |K_t| |x| + |k_t|`, with entrywise absolute values (float32's unit round-off
    6e-8 times a small multiple of nu + nx): the size of the inputs through the maps, not of the
    result. An action mostly along the constrained directions, which the correction removes,
    keeps an error of about 1e-7 |a|; the constraints are met to that scale, not to 1e-12. Inputs of
    another floating dtype are cast to the layer's; the output has the layer's dtype. Sparse
    inputs are made dense (`to_dense`, through which the gradient flows); nested tensors are
    refused.

    Device: the buffers move with `.to(device)`; inputs must be on the layer's device.

    Args:
        plan_or_layer: an `ADRPlan`, or an object whose `.plan` is one (a `SafetyLayer`); only
            its equality correction is used (see the module docstring).
        dtype: floating dtype of the buffers and the computation.
        device: where the buffers live (default: the CPU).
        check_finite: refuse non-finite `x` or `a` with a `DimensionError` (one sum per input;
            on the CPU path with a shared time one dot product of the output, which carries
            any NaN or infinity of the inputs; on a GPU it synchronises). Off, a NaN passes
            through as NaN. Under `torch.func` transforms (`vmap`, `jacrev`, ...) the check is
            skipped, since a transform cannot branch on values; a NaN then propagates.

    Raises:
        ModelError: `plan_or_layer` is neither a plan nor holds one; `dtype` is not floating.
        ConfigError: `check_finite` is not a bool; `device` is unknown or not available here.
    """

    MT: torch.Tensor
    """M_t transposed per stage, (T + 1, nu, nu); slot T is the identity."""
    KT: torch.Tensor
    """K_t transposed per stage, (T + 1, nx, nu); slot T is zero."""
    k: torch.Tensor
    """k_t per stage, (T + 1, nu); slot T is zero."""
    group_of: torch.Tensor
    """Per time `t0 - 1 ... t0 + T`: the stage that corrects it, T where the action passes."""
    stage_ids: torch.Tensor
    """0 ... T, the stages' numbers (to find their rows in a sorted batch)."""

    def __init__(
        self,
        plan_or_layer: Any,
        *,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
        check_finite: bool = True,
    ) -> None:
        super().__init__()
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ModelError(f"dtype: expected a floating torch dtype, got {dtype!r}")
        check_flag("check_finite", check_finite)
        if device is not None:
            try:  # an unknown name or a device this torch cannot use (CUDA absent)
                torch.empty(0, device=device)
            except (RuntimeError, AssertionError, TypeError, ValueError) as exc:
                raise ConfigError(
                    f"device: expected a torch device available here, got {device!r} ({exc})"
                ) from exc
        plan = _plan_of(plan_or_layer)
        self._t0 = int(plan.t0)
        self.horizon = T = int(plan.horizon)
        self.nx, self.nu = nx, nu = int(plan.nx), int(plan.nu)
        self.check_finite = bool(check_finite)
        MT = np.zeros((T + 1, nu, nu))
        KT = np.zeros((T + 1, nx, nu))
        k = np.zeros((T + 1, nu))
        for j in range(T):
            amap = plan.affine_map(self.t0 + j)
            MT[j], KT[j], k[j] = amap.M.T, amap.K.T, amap.k
        MT[T] = np.eye(nu)
        #: Stages (relative) at which the correction can change an action (rank > 0), as the
        #: maps say (`_refresh` reads them from the buffers, so a loaded state dict sets them).
        self.constrained = tuple(bool(plan.rank[j] > 0) for j in range(T))
        # Normal tensors also when built under `torch.inference_mode` (a layer made there can
        # still be trained through outside it).
        with torch.inference_mode(False):
            for name, value in (("MT", MT), ("KT", KT), ("k", k)):
                self.register_buffer(name, torch.tensor(value, dtype=dtype, device=device))
            for name, ints in (("group_of", [T] * (T + 2)), ("stage_ids", range(T + 1))):
                table = torch.tensor(list(ints), dtype=torch.int64, device=device)
                self.register_buffer(name, table, persistent=False)
        self._refresh()

    def _refresh(self) -> None:
        """Cache the per-stage views, device and dtype (the hot path reads them per call).

        On the CPU in float32 or float64 also each stage's maps as numpy arrays (views of the
        buffers, and contiguous copies of M_t and K_t for the backward). The caches hold copies
        (the repeated biases, M_t, K_t): `_check_buffers` rebuilds them when a buffer changed
        in place (`load_state_dict`, `copy_`) or was replaced.
        """
        self._stages = [(self.MT[j], self.KT[j], self.k[j]) for j in range(self.horizon + 1)]
        self._device = self.k.device
        self._pass_table()
        self._dtype = self.k.dtype
        self._bias: dict[tuple[int, int], _Stages] = {}
        #: `_forward_numpy`'s stage per (t, rows): the group, or None where the actions pass.
        self._shared: dict[tuple[int, int], _Group | None] = {}
        self._arrays: list[_Arrays] | None = None
        if self._device.type == "cpu" and self._dtype in (torch.float32, torch.float64):
            MT, KT, k = _array(self.MT), _array(self.KT), _array(self.k)
            self._arrays = [
                _Arrays(
                    MT[j],
                    np.ascontiguousarray(MT[j].T),
                    KT[j],
                    np.ascontiguousarray(KT[j].T),
                    k[j] if k[j].any() else None,
                )
                for j in range(self.horizon + 1)
            ]
            self._group_of = _array(self.group_of)
        self._versions = self._buffer_versions()

    def _pass_table(self) -> None:
        """`constrained` and `group_of` from the maps in the buffers (identity maps pass).

        On the meta device (no data) the plan's ranks, as built, are kept.
        """
        T = self.horizon
        with torch.inference_mode(False), torch.no_grad():
            if self.MT.device.type != "meta":
                eye = torch.eye(self.nu, dtype=self.MT.dtype, device=self.MT.device)
                changes = (
                    (self.MT[:T] != eye).flatten(1).any(1)
                    | (self.KT[:T] != 0).flatten(1).any(1)
                    | (self.k[:T] != 0).any(1)
                )
                self.constrained = tuple(bool(c) for c in changes.tolist())
            group_of = [T] + [j if self.constrained[j] else T for j in range(T)] + [T]
            self.group_of = torch.tensor(group_of, dtype=torch.int64, device=self.MT.device)

    @property
    def t0(self) -> int:
        """The plan's first absolute time step (stage 0); setting it refreshes the caches."""
        return self._t0

    @t0.setter
    def t0(self, value: int) -> None:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ModelError(f"t0: expected an integer time step, got {value!r}")
        self._t0 = int(value)
        if "k" in self._buffers:  # after __init__: the caches hold absolute times
            self._refresh()

    def get_extra_state(self) -> dict[str, int]:
        """The plan's first time `t0` and sizes, saved in `state_dict` with the maps."""
        return {"t0": self.t0, "horizon": self.horizon, "nx": self.nx, "nu": self.nu}

    def set_extra_state(self, state: Any) -> None:
        """Take `t0` from a state dict of a layer of the same sizes (`load_state_dict`).

        Raises:
            ModelError: a state of a layer with another horizon, nx or nu, or no such state.
        """
        sizes = {"horizon": self.horizon, "nx": self.nx, "nu": self.nu}
        if not isinstance(state, dict) or {k: state.get(k) for k in sizes} != sizes:
            raise ModelError(
                f"state_dict: expected the extra state of an ADRLayer with {sizes}, got {state!r}"
            )
        t0 = state.get("t0")
        if type(t0) is not int:
            raise ModelError(f"state_dict: expected an integer t0, got {t0!r}")
        self.t0 = t0  # refreshes the caches

    def _buffer_versions(self) -> tuple[int, ...]:
        """Identity, storage and version counter of each map buffer (any write changes one).

        The storage address catches `buffer.data = other`, which keeps identity and version.

        Inference tensors (made under `torch.inference_mode`, where only in-place writes made
        there are invisible) have no version counter: -1.
        """
        buffers = self._buffers
        MT, KT, k = buffers["MT"], buffers["KT"], buffers["k"]
        if MT is None or KT is None or k is None:
            raise ModelError("ADRLayer: its buffers MT, KT and k must stay tensors")
        if MT.is_inference() or KT.is_inference() or k.is_inference():
            return (id(MT), MT.data_ptr(), id(KT), KT.data_ptr(), id(k), k.data_ptr(), -1)
        return (
            *(id(MT), MT.data_ptr(), MT._version),
            *(id(KT), KT.data_ptr(), KT._version),
            *(id(k), k.data_ptr(), k._version),
        )

    def _check_buffers(self) -> None:
        """Rebuild the caches if a map buffer changed since they were built."""
        if self._buffer_versions() != self._versions:
            self._refresh()

    def _apply(self, fn: Any, recurse: bool = True) -> ADRLayer:
        """`nn.Module._apply` (behind `.to`, `.cuda`, `.double`), then the caches refreshed.

        The buffers stay normal tensors under `torch.inference_mode` (so the layer can be
        trained through outside it), and a conversion to a dtype that is not floating is
        refused before any buffer changes.

        Raises:
            ModelError: the conversion would give a dtype that is not floating (complex, int).
        """
        with torch.inference_mode(False), torch.no_grad():
            probe = fn(self.k.detach()[:0])
            if isinstance(probe, torch.Tensor) and not probe.dtype.is_floating_point:
                raise ModelError(f"dtype: expected a floating torch dtype, got {probe.dtype}")
            super()._apply(fn, recurse)
        self._refresh()
        return self

    def extra_repr(self) -> str:
        """The plan's sizes, for `print(layer)`."""
        return f"horizon={self.horizon}, nx={self.nx}, nu={self.nu}, t0={self.t0}"

    # -- inputs ----------------------------------------------------------------------------------

    def _tensor(self, name: str, value: Any, width: int, rows: int | None) -> torch.Tensor:
        """`value` as a (rows, width) tensor of the layer's dtype, after the checks.

        Fast then precise: a plain strided tensor of the layer's dtype, device and shape
        returns at once; anything else goes through the checks that name what is wrong (or
        cast it). A sparse tensor is made dense (`to_dense`, differentiable); a nested one is
        refused. Finiteness is checked apart, by `_check_finite`, except that a cast to a
        narrower dtype (float64 to float16) which overflows finite entries is refused here,
        with the range (with `check_finite`).
        """
        if (
            type(value) is torch.Tensor
            and value.layout is torch.strided
            and not value.is_nested
            and value.dtype is self._dtype
            and value.ndim == 2
            and value.shape[1] == width
            and (rows is None or value.shape[0] == rows)
            and value.device == self._device
        ):
            return value
        if not isinstance(value, torch.Tensor):
            raise DimensionError(f"{name}: expected a torch.Tensor, got {type(value).__name__}")
        value = _dense(name, value)
        if not value.is_floating_point():
            raise DimensionError(f"{name}: expected a floating tensor, got dtype {value.dtype}")
        if value.device != self._device:
            raise DimensionError(
                f"{name}: expected a tensor on {self._device} (the layer's device), "
                f"got one on {value.device}"
            )
        expected = (rows if rows is not None else "N", width)
        if value.ndim != 2 or value.shape[1] != width or (rows is not None and len(value) != rows):
            raise DimensionError(
                f"{name}: expected shape ({expected[0]}, {width}), got {tuple(value.shape)}"
            )
        if value.dtype == self._dtype:
            return value
        cast = value.to(self._dtype)
        if (
            self.check_finite
            and torch.finfo(self._dtype).max < torch.finfo(value.dtype).max
            and not torch._C._are_functorch_transforms_active()
            and not bool(torch.isfinite(cast).all())
            and bool(torch.isfinite(value).all())
        ):
            raise DimensionError(
                f"{name}: expected entries within the range of the layer's dtype {self._dtype} "
                f"(|value| <= {torch.finfo(self._dtype).max:.6g}), found "
                f"{float(value.detach().abs().max()):.6g}"
            )
        return cast

    def _views(
        self, a: torch.Tensor | None, x: torch.Tensor | None, offset: torch.Tensor | None
    ) -> _Views | None:
        """The inputs as numpy views for the CPU path, or None: torch's operations."""
        if self._arrays is None or not _numpy_ready(a, x, offset):
            return None
        return (
            None if a is None else _array(a),
            None if x is None else _array(x),
            None if offset is None else _array(offset),
        )

    def _check_finite(self, *named: tuple[str, torch.Tensor], views: _Views | None = None) -> None:
        """Refuse NaN or infinite entries: one sum per input, the precise check only on a miss.

        Finite sums mean every entry is finite; an infinite one may also be an overflow of
        finite entries, hence the precise check of each input then. (One sum per input and
        Python's addition of the results: on the CPU cheaper than one more torch addition.) On
        the CPU path (`views`, the same inputs as numpy arrays) the sum is BLAS's dot product
        of each input with itself, about 2x faster there than numpy's or torch's sum; its
        squares overflow from entries of 1e154 (float64), which the precise check then lets
        pass (`_corrected` calls it with numpy's warnings off).
        """
        if not self.check_finite or torch._C._are_functorch_transforms_active():
            return  # under `torch.func` transforms no value can be branched on (see `forward`)
        total = 0.0
        if views is not None:
            for array in views:
                if array is not None:
                    flat = array.reshape(-1)
                    total += float(np.dot(flat, flat))
        else:
            for _, value in named:
                total += float(value.detach().sum())
        if not math.isfinite(total):
            _refuse_non_finite(*named)

    def _stages_at(self, t: Any, rows: int) -> _Stages | None:
        """The stages that correct the rows at times `t`, each with its rows; None: all pass."""
        self._check_buffers()
        T = self.horizon
        if isinstance(t, torch.Tensor):
            t = _dense("t", t)
            if t.dtype.is_floating_point or t.dtype.is_complex or t.dtype == torch.bool:
                raise DimensionError(f"t: expected an integer tensor, got dtype {t.dtype}")
            if t.device.type == "meta":
                raise DimensionError("t: expected a tensor with data, got one on the meta device")
            if t.ndim == 0:
                if torch._C._are_functorch_transforms_active():  # `vmap` over t: no `.item()`
                    return self._sorted_stages(t.reshape(1).expand(rows))
                return self._stages_at(int(t), rows)
            if t.shape != (rows,):
                raise DimensionError(f"t: expected shape ({rows},) or an int, got {tuple(t.shape)}")
            return self._sorted_stages(t)
        if isinstance(t, bool) or not isinstance(t, (int, np.integer)):
            raise DimensionError(f"t: expected an integer time step or tensor, got {t!r}")
        j = int(t) - self.t0
        if 0 <= j < T and self.constrained[j]:
            return self._all_rows(j, rows)
        return None

    def _sorted_stages(self, t: torch.Tensor) -> _Stages | None:
        """Rows grouped by the stage that corrects them (`t` one time per row), sorted once.

        Batches under `_GROUPED_ROWS` rows, and any batch under a `torch.func` transform or
        forward-mode AD, gather each row's maps instead (the identity for rows that pass), one
        group of all rows with per-row maps.
        """
        T = self.horizon
        if len(t) >= _GROUPED_ROWS and self._arrays is not None and _numpy_ready(t):
            return self._sorted_stages_numpy(t)
        transformed = _transformed()
        # Time -> slot: `group_of` covers t0 - 1 ... t0 + T; clamping sends the rest to its ends.
        shifted = t.to(device=self._device, dtype=torch.int64) - (self.t0 - 1)
        stage = self.group_of[shifted.clamp(0, T + 1)]  # no in-place op: vmap has no rule
        if len(t) < _GROUPED_ROWS or transformed:  # grouping uses `_RowStages`: no jvp
            return _Stages(
                [_Group(self.MT[stage], self.KT[stage], self.k[stage], slice(None))], None
            )
        corrected = (stage < T).nonzero().squeeze(1)
        if not len(corrected):
            return None
        stage, order = torch.sort(stage.index_select(0, corrected))
        if len(corrected) == len(t) and bool(stage[0] == stage[-1]):
            return self._all_rows(int(stage[0]), len(t))
        bounds = torch.searchsorted(stage, self.stage_ids).tolist()
        groups = []
        for j in range(T):
            if bounds[j] < bounds[j + 1]:
                MT, KT, k = self._stages[j]
                groups.append(_Group(MT, KT, k, slice(bounds[j], bounds[j + 1])))
        return _Stages(groups, corrected.index_select(0, order))

    def _sorted_stages_numpy(self, t: torch.Tensor) -> _Stages | None:
        """`_sorted_stages` of a large batch on the CPU, in numpy, with the stages' arrays."""
        T = self.horizon
        arrays = self._arrays
        if arrays is None:
            raise DimensionError("_sorted_stages_numpy needs the CPU arrays")  # internal misuse
        shifted = _array(t.to(device=self._device, dtype=torch.int64)) - (self.t0 - 1)
        np.maximum(shifted, 0, out=shifted)
        np.minimum(shifted, T + 1, out=shifted)
        stage = np.take(self._group_of, shifted)
        corrected = np.flatnonzero(stage < T)
        if not len(corrected):
            return None
        stage = np.take(stage, corrected)
        counts = np.bincount(stage, minlength=T)
        if len(corrected) == len(t) and counts.max() == len(t):
            return self._all_rows(int(stage[0]), len(t))
        order = np.argsort(stage, kind="stable")
        bounds = [0, *np.cumsum(counts).tolist()]
        groups = []
        for j in range(T):
            if bounds[j] < bounds[j + 1]:
                MT, KT, k = self._stages[j]
                groups.append(_Group(MT, KT, k, slice(bounds[j], bounds[j + 1]), arrays[j]))
        return _Stages(groups, torch.from_numpy(corrected[order]))

    def _all_rows(self, j: int, rows: int) -> _Stages:
        """Stage `j` on all `rows` rows, its bias `k_j` repeated on them.

        A same-shape add of the repeated bias is about 4x faster on the CPU than broadcasting
        `k_j`, and torch's `addmm` with a bias is slower still; the repeats are cached (a few
        sizes per stage). Under a `torch.func` transform or forward-mode AD nothing is cached
        (a tensor made there belongs to the transform) and `k_j` is broadcast.
        """
        if _transformed():  # tensors made here are the transform's: neither cached nor numpy
            MT, KT, k = self._stages[j]
            return _Stages([_Group(MT, KT, k, slice(None))], None)
        key = (j, rows)
        stages = self._bias.get(key)
        if stages is None:
            if len(self._bias) >= _BIAS_CACHE:
                self._bias.clear()
            MT, KT, k = self._stages[j]
            bias = k.expand(rows, self.nu).contiguous()
            arrays = None
            if self._arrays is not None:
                arrays = self._arrays[j]
                if arrays.bias is not None:  # the same-shape add is faster in numpy too
                    arrays = arrays._replace(bias=_array(bias))
            group = _Group(MT, KT, bias, slice(None), arrays)
            stages = self._bias[key] = _Stages([group], None)
        return stages

    # -- the correction --------------------------------------------------------------------------

    def _corrected(
        self,
        t: int | torch.Tensor,
        a: torch.Tensor | None,
        x: torch.Tensor | None,
        offset: torch.Tensor | None,
        named: tuple[tuple[str, torch.Tensor], ...],
    ) -> torch.Tensor | None:
        """The checks, then the correction (or its parts) of checked inputs; None: all pass.

        The CPU path (numpy) starts at `_NUMPY_ROWS` rows; on it numpy's floating-point
        warnings are off (an overflow of huge inputs
        gives inf without a warning, as torch's operations do).
        """
        rows = len(named[0][1])
        views = self._views(a, x, offset) if rows >= _NUMPY_ROWS else None
        if views is None:
            self._check_finite(*named)
            stages = self._stages_at(t, rows)
            return None if stages is None else _correct_rows(stages, self.nu, a, x, offset, None)
        with np.errstate(over="ignore", invalid="ignore"):
            self._check_finite(*named, views=views)
            stages = self._stages_at(t, rows)
            return None if stages is None else _correct_rows(stages, self.nu, a, x, offset, views)

    def _forward_numpy(self, t: int, rows: int, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """`forward` at a shared int time on the CPU path (checked plain tensors, many rows).

        `_corrected` cut to what this case needs: the stage looked up once per (t, rows), one
        `np.errstate` around the products and the autograd node, and the finiteness check on
        the output (`_check_output`: one dot product instead of one per input).
        """
        self._check_buffers()
        key = (t, rows)
        group = self._shared.get(key, _UNKNOWN)
        if group is _UNKNOWN:
            if len(self._shared) >= _BIAS_CACHE:
                self._shared.clear()
            stages = self._stages_at(t, rows)
            group = self._shared[key] = None if stages is None else stages.groups[0]
        views = (_array(a), _array(x), None)
        check = (("a", a), ("x", x)) if self.check_finite else None
        with np.errstate(over="ignore", invalid="ignore"):
            if group is None or group.arrays is None:
                if check is not None:
                    self._check_finite(*check, views=views)
                # The plan passes actions unchanged here, bit for bit.
                return _passed(a, x, self.nu) if group is None else _correct(group, a, x, None)
            if torch.is_grad_enabled() and (a.requires_grad or x.requires_grad):
                return _NumpyShared.apply(group, a, x, None, views, check)
            out = _numpy_correct(group.arrays, *views)
            if check is not None:
                _check_output(out, check)
            return torch.from_numpy(out)

    def offset(self, t: int | torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """The state part of the correction, `K_t x + k_t`, shape (N, nu)."""
        x = self._tensor("x", x, self.nx, None)
        out = self._corrected(t, None, x, None, (("x", x),))
        return _passed(None, x, self.nu) if out is None else out

    def correct_with_offset(
        self, t: int | torch.Tensor, a: torch.Tensor, offset: torch.Tensor
    ) -> torch.Tensor:
        """`M_t a + offset`: the correction with its state part given, shape (N, nu).

        `offset` is `K_t x + k_t`, e.g. `plan.correct(t, x, 0)` from a plan with the same `M_t`
        whose offsets moved (a new goal). `forward` is this with `offset(t, x)`.
        """
        a = self._tensor("a", a, self.nu, None)
        offset = self._tensor("offset", offset, self.nu, len(a))
        out = self._corrected(t, a, None, offset, (("a", a), ("offset", offset)))
        return a + offset if out is None else out

    def forward(self, t: int | torch.Tensor, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """The corrected actions, shape (N, nu): row i is `plan.correct(t_i, x[i], a[i])`.

        Args:
            t: absolute time step, an int shared by the rows or an integer tensor (N,).
            x: states, (N, nx).
            a: actions, (N, nu).

        Raises:
            DimensionError: wrong types, dtypes, shapes or device; non-finite entries (with
                `check_finite`).
        """
        a = self._tensor("a", a, self.nu, None)
        rows = a.shape[0]  # (`len` of a tensor is a Python method, slower)
        x = self._tensor("x", x, self.nx, rows)
        if (
            type(t) is int
            and rows >= _NUMPY_ROWS
            and self._arrays is not None
            and _numpy_ready(a, x)
        ):
            return self._forward_numpy(t, rows, x, a)
        out = self._corrected(t, a, x, None, (("a", a), ("x", x)))
        # None: the plan passes actions unchanged here, bit for bit.
        return _passed(a, x, self.nu) if out is None else out


__all__ = ["ADRLayer"]
