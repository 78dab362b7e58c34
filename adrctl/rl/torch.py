"""`ADRLayer`: the ADR correction as a differentiable torch module, for batches on any device.

ADR's correction at stage t is one affine map per stage, `a_hat = M_t a + K_t x + k_t`
(`ADRPlan.affine_map`; `M_t = Z_t Z_t^T` keeps the free directions of the action). The layer
stacks these maps once, as buffers of shape (T + 1, nu, nu), (T + 1, nu, nx) and (T + 1, nu),
the extra slot T being the identity that every time outside the plan maps to, and applies them
with one batched product. Because the map is affine, the layer is differentiable in `a` and `x`
(`d a_hat / d a = M_t`), so a policy can be trained through it: the gradient then moves only
the free directions, those that the constraints leave to the policy.

It applies the exact equality correction of the plan only. Action bounds (the lexicographic QP)
and a `SafetyLayer`'s lookahead are not part of it: they are not one affine map. In training,
keep `ADRSafetyWrapper` (or the `SafetyLayer`) on the environment so that the executed action
also meets them.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import nn

from adrctl.errors import DimensionError, ModelError

_PLAN_ATTRIBUTES = ("affine_map", "horizon", "t0", "nx", "nu", "rank")

#: Cached repeated biases (stage, rows) before the cache is emptied.
_BIAS_CACHE = 256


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


class ADRLayer(nn.Module):
    """ADR's correction `layer(t, x, a) = M_t a + K_t x + k_t` on batches, differentiable.

    Row i of `layer(t, x, a)` equals `plan.correct(t_i, x[i], a[i])`: in float64 to round-off
    (the tests check 1e-12), and bit for bit the action where the plan passes it unchanged
    (stages of rank 0 and times outside the plan). `t` is an int, shared by the rows, or an
    integer tensor of shape (N,), one time per row.

    Precision: the buffers are float64 by default; `dtype=torch.float32` (or `.to(torch.float32)`)
    computes in float32, whose correction carries a round-off of about 1e-7 times the size of
    the terms `|M_t a| + |K_t x| + |k_t|` (float32's unit round-off 6e-8 times a small multiple of
    nu + nx), so the constraints are then met to about 1e-6 of that size, not to 1e-12. Inputs of
    another floating dtype are cast to the layer's; the output has the layer's dtype.

    Device: the buffers move with `.to(device)`; inputs must be on the layer's device.

    Args:
        plan_or_layer: an `ADRPlan`, or an object whose `.plan` is one (a `SafetyLayer`); only
            its equality correction is used (see the module docstring).
        dtype: floating dtype of the buffers and the computation.
        device: where the buffers live (default: the CPU).
        check_finite: refuse non-finite `x` or `a` with a `DimensionError` (one reduction per
            input; on a GPU it synchronises). Off, a NaN passes through as NaN.

    Raises:
        ModelError: `plan_or_layer` is neither a plan nor holds one.
    """

    MT: torch.Tensor
    """M_t transposed per stage, (T + 1, nu, nu); slot T is the identity."""
    KT: torch.Tensor
    """K_t transposed per stage, (T + 1, nx, nu); slot T is zero."""
    k: torch.Tensor
    """k_t per stage, (T + 1, nu); slot T is zero."""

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
        plan = _plan_of(plan_or_layer)
        self.t0 = int(plan.t0)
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
        #: Stages (relative) at which the correction can change an action (rank > 0).
        self.constrained = tuple(bool(plan.rank[j] > 0) for j in range(T))
        for name, value in (("MT", MT), ("KT", KT), ("k", k)):
            self.register_buffer(name, torch.tensor(value, dtype=dtype, device=device))
        self._refresh()

    def _refresh(self) -> None:
        """Cache the per-stage views, device and dtype (the hot path reads them per call)."""
        self._stages = [(self.MT[j], self.KT[j], self.k[j]) for j in range(self.horizon + 1)]
        self._device = self.k.device
        self._dtype = self.k.dtype
        self._bias: dict[tuple[int, int], torch.Tensor] = {}

    def _apply(self, fn: Any, recurse: bool = True) -> ADRLayer:
        """`nn.Module._apply` (behind `.to`, `.cuda`, `.double`), then the caches refreshed."""
        super()._apply(fn, recurse)
        self._refresh()
        return self

    def extra_repr(self) -> str:
        """The plan's sizes, for `print(layer)`."""
        return f"horizon={self.horizon}, nx={self.nx}, nu={self.nu}, t0={self.t0}"

    # -- inputs ----------------------------------------------------------------------------------

    def _tensor(self, name: str, value: Any, width: int, rows: int | None) -> torch.Tensor:
        """`value` as a (rows, width) tensor of the layer's dtype, after the checks."""
        if not isinstance(value, torch.Tensor):
            raise DimensionError(f"{name}: expected a torch.Tensor, got {type(value).__name__}")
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
        # One sum is finite when every entry is (it may overflow: then the precise check).
        if (
            self.check_finite
            and not math.isfinite(float(value.detach().sum()))
            and not bool(torch.isfinite(value).all())
        ):
            raise DimensionError(f"{name}: expected finite entries, found NaN or infinity")
        return value if value.dtype == self._dtype else value.to(self._dtype)

    def _stage(self, t: Any, rows: int) -> int | torch.Tensor:
        """Slot index per row: t - t0 inside the plan, T (the identity) outside."""
        T = self.horizon
        if isinstance(t, torch.Tensor):
            if t.dtype.is_floating_point or t.dtype.is_complex or t.dtype == torch.bool:
                raise DimensionError(f"t: expected an integer tensor, got dtype {t.dtype}")
            if t.ndim == 0:
                return self._stage(int(t), rows)
            if t.shape != (rows,):
                raise DimensionError(f"t: expected shape ({rows},) or an int, got {tuple(t.shape)}")
            rel = t.to(device=self._device, dtype=torch.int64) - self.t0
            inside = (rel >= 0) & (rel < T)
            return torch.where(inside, rel, torch.full_like(rel, T))
        if isinstance(t, bool) or not isinstance(t, (int, np.integer)):
            raise DimensionError(f"t: expected an integer time step or tensor, got {t!r}")
        j = int(t) - self.t0
        return j if 0 <= j < T else T

    # -- the correction --------------------------------------------------------------------------

    def offset(self, t: int | torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """The state part of the correction, `K_t x + k_t`, shape (N, nu)."""
        x = self._tensor("x", x, self.nx, None)
        return self._offset(self._stage(t, len(x)), x)

    def _bias_rows(self, j: int, rows: int) -> torch.Tensor:
        """`k_j` repeated on `rows` rows, contiguous, cached (a few sizes per stage).

        Adding it is a same-shape add, about 4x faster on the CPU than broadcasting `k_j`, and
        torch's `addmm` with a bias is slower still.
        """
        key = (j, rows)
        bias = self._bias.get(key)
        if bias is None:
            if len(self._bias) >= _BIAS_CACHE:
                self._bias.clear()
            bias = self._bias[key] = self._stages[j][2].expand(rows, self.nu).contiguous()
        return bias

    def _offset(self, j: int | torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        if isinstance(j, int):
            out = x @ self._stages[j][1]
            out += self._bias_rows(j, len(x))
        else:
            out = torch.bmm(x.unsqueeze(1), self.KT[j]).squeeze(1)
            out += self.k[j]
        return out

    def correct_with_offset(
        self, t: int | torch.Tensor, a: torch.Tensor, offset: torch.Tensor
    ) -> torch.Tensor:
        """`M_t a + offset`: the correction with its state part given, shape (N, nu).

        `offset` is `K_t x + k_t`, e.g. `plan.correct(t, x, 0)` from a plan with the same `M_t`
        whose offsets moved (a new goal). `forward` is this with `offset(t, x)`.
        """
        a = self._tensor("a", a, self.nu, None)
        offset = self._tensor("offset", offset, self.nu, len(a))
        return self._correct(self._stage(t, len(a)), a, offset)

    def _correct(
        self, j: int | torch.Tensor, a: torch.Tensor, offset: torch.Tensor
    ) -> torch.Tensor:
        if isinstance(j, int):
            if j == self.horizon or not self.constrained[j]:
                return a + offset  # M_t = I here
            out = a @ self._stages[j][0]
        else:
            out = torch.bmm(a.unsqueeze(1), self.MT[j]).squeeze(1)
        out += offset
        return out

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
        x = self._tensor("x", x, self.nx, len(a))
        j = self._stage(t, len(a))
        if isinstance(j, int) and (j == self.horizon or not self.constrained[j]):
            return a.clone()  # the plan passes actions unchanged here: bit for bit
        return self._correct(j, a, self._offset(j, x))


__all__ = ["ADRLayer"]
