"""Figure 6: `ADRLayer` (adrctl.rl.torch) forward + backward on torch batches, actions/s on the CPU.

Compared side by side at each N (torch on the bench's thread count, float64):

- `layer`: `torch.autograd.grad(layer(t, X, A), A, G)`, one time `t` shared by the rows, input
  checks included: the forward pass and the gradient in the actions (what training an actor
  through the layer costs; the states are data, no gradient);
- `layer_rows`: the same with one time per row (`t` an integer tensor of shape (N,), uniform
  over the plan's stages and two times outside it), which groups the rows by stage;
- `gemm`: one bare torch product `Y @ WT` forward and its gradient in `Y`, with
  `Y = [A X 1]` (N, nu + nx + 1) prepared in advance: the same multiply-adds as the layer's
  forward, without its checks and its split into two products;
- `numpy_gemm`: the same two products (`y @ wt`, then `g @ wt.T`) in numpy on the same data,
  without autograd: the floor of the layer's CPU path;
- `autograd_floor`: `torch.autograd.grad(A * 1.0, A, G)`, a differentiable torch operation
  with next to no arithmetic: autograd's fixed cost per forward + backward (graph, engine);
- `function_floor`: `torch.autograd.grad(nop(A), A, G)` with a custom `torch.autograd.Function`
  that computes nothing (forward: an uninitialised tensor of A's shape; backward: the
  gradient passed through): the fixed cost of any layer written as a custom autograd
  function (Python `apply` and `backward`, the engine, `torch.autograd.grad`'s own checks),
  before a single multiply-add;
- `bare_function`: a custom `torch.autograd.Function` that computes the layer's products in
  numpy (`a M^T + x K^T + k` forward, `g M` backward) with no checks, no stage lookup and no
  caches: the least a layer built on torch autograd and numpy's products costs here.

The torch GEMM is no floor on the CPU: for a tall float64 matrix times a 10 x 5 or 5 x 5 one
torch's product (MKL) is several times slower than numpy's (OpenBLAS), so the layer, which
computes through numpy on zero-copy views of the tensors on the CPU, can beat it; what stays
above the numpy floor is autograd's fixed cost per call (the graph, the engine), the input
checks and the split into two products plus an addition.

When `bare_function` alone misses the target, no autograd layer with these products can meet
it on the machine: the bound is then autograd's fixed cost plus numpy's products, not the
layer's own work (its checks and caches are `layer` over `bare_function`). `function_floor`
says how much of the target's time per call (N / 50 M, 82 µs at 4,096 rows) is left for the
arithmetic at all.

Reported as actions per second (N / time of forward + backward). The target (>= 50 M actions/s
at 4,096 rows) is checked on the paper's keep-straight task (nu = 5, nx = 4); on the random
problem with nx = nu = 10 even the bare GEMM is slower than that, so it is reported against its
GEMM only. Every run also checks the layer against `plan.correct_batch` (shared time) and
`plan.correct` (time per row), and its gradient in the actions against `G M_t` (shared time).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from adrctl.bench._timing import Method, compare
from adrctl.bench.figure import (
    Figure,
    FigureResult,
    Sizes,
    SummaryRow,
    Table,
    Target,
    largest,
)
from adrctl.bench.problems import keep_straight_problem, random_problem
from adrctl.solvers.adr import ADRPlan

#: Target throughput of forward + backward at the largest N on keep straight [actions/s].
TARGET_ACTIONS_PER_S = 5e7
TARGET_PROBLEM = "keep_straight"


@dataclass(frozen=True)
class TorchLayerConfig:
    """Sizes of the torch-layer figure."""

    rounds: int
    """Interleaved rounds per number of rows."""
    batch_seconds: float
    """Target duration of one timed batch of calls [s]."""
    sizes: tuple[int, ...] = (64, 1024, 4096)
    """Numbers of rows N."""


def measure(config: TorchLayerConfig) -> dict[str, Any]:
    """The figure's record: actions/s of forward + backward per problem and N, agreement."""
    import torch

    from adrctl.rl.torch import ADRLayer

    problems = [
        keep_straight_problem(),
        random_problem(
            "random10", nx=10, nu=10, horizon=20, state_rows=2, mixed_rows=2, terminal_rows=3
        ),
    ]
    out: dict[str, Any] = {}
    for problem in problems:
        plan = ADRPlan(problem.dynamics, problem.constraints)
        layer = ADRLayer(plan)
        t = next(k for k in range(1, plan.horizon) if plan.rank[k] > 0)
        amap = plan.affine_map(t)
        WT = torch.from_numpy(np.ascontiguousarray(np.hstack([amap.M, amap.K, amap.k[:, None]]).T))
        rng = np.random.default_rng(0)
        generator = torch.Generator().manual_seed(0)
        rows: dict[str, Any] = {}
        bare = _bare_function(amap)
        nop = _nop_function()
        for n in config.sizes:
            X = torch.from_numpy(rng.standard_normal((n, plan.nx)))
            A = torch.from_numpy(rng.standard_normal((n, plan.nu))).requires_grad_(True)
            G = torch.from_numpy(rng.standard_normal((n, plan.nu)))
            ts = torch.randint(-1, plan.horizon + 1, (n,), generator=generator)
            Y = torch.cat([A.detach(), X, torch.ones(n, 1, dtype=X.dtype)], 1).requires_grad_(True)
            env = {"torch": torch, "layer": layer, "t": t, "ts": ts, "X": X, "A": A, "G": G}
            env.update({"Y": Y, "WT": WT, "np": np, "y": Y.detach().numpy(), "g": G.numpy()})
            env.update({"wt": WT.numpy(), "w": np.ascontiguousarray(WT.numpy().T)})
            bias = np.tile(amap.k, (n, 1))
            env.update({"bare": bare, "bias": bias, "nop": nop})
            methods = {
                "layer": Method("torch.autograd.grad(layer(t, X, A), A, G)", env),
                "layer_rows": Method("torch.autograd.grad(layer(ts, X, A), A, G)", env),
                "gemm": Method("torch.autograd.grad(Y @ WT, Y, G)", env),
                "numpy_gemm": Method("np.matmul(y, wt), np.matmul(g, w)", env),
                "autograd_floor": Method("torch.autograd.grad(A * 1.0, A, G)", env),
                "bare_function": Method("torch.autograd.grad(bare(A, X, bias), A, G)", env),
                "function_floor": Method("torch.autograd.grad(nop(A), A, G)", env),
            }
            tm = compare(methods, rounds=config.rounds, batch_seconds=config.batch_seconds)
            m = min(n, 64)
            with torch.no_grad():
                got = layer(t, X[:m], A[:m]).numpy()
                got_bare = bare(A[:m], X[:m], bias[:m]).numpy()
                got_rows = layer(ts[:m], X[:m], A[:m]).numpy()
            A_m = A.detach()[:m].clone().requires_grad_(True)
            (grad_a,) = torch.autograd.grad(layer(t, X[:m], A_m), A_m, G[:m])
            grad_ref = G[:m].numpy() @ amap.M  # d(M a + K x + k)/da applied to G
            Xn, An = X[:m].numpy(), A.detach()[:m].numpy()
            ref = plan.correct_batch(t, Xn, An)
            ref_rows = np.vstack(
                [
                    plan.correct(int(s), x, a)
                    for s, x, a in zip(ts[:m].tolist(), Xn, An, strict=True)
                ]
            )
            rows[str(n)] = {
                "median_us": {name: tm.median(name) * 1e6 for name in methods},
                "actions_per_s": {name: n / tm.median(name) for name in methods},
                "ratios": {
                    "layer_over_gemm": tm.ratio("layer", "gemm"),
                    "layer_rows_over_gemm": tm.ratio("layer_rows", "gemm"),
                    "layer_over_numpy_gemm": tm.ratio("layer", "numpy_gemm"),
                    "layer_over_bare_function": tm.ratio("layer", "bare_function"),
                    "autograd_floor_over_layer": tm.ratio("autograd_floor", "layer"),
                    "function_floor_over_layer": tm.ratio("function_floor", "layer"),
                },
                "agreement": largest(
                    [
                        np.abs(got - ref),
                        np.abs(got_rows - ref_rows),
                        np.abs(grad_a.numpy() - grad_ref),
                    ]
                ),
                "bare_agreement": float(np.max(np.abs(got_bare - ref))),
            }
        out[problem.name] = {
            "description": problem.description,
            "stage": t,
            "nx": plan.nx,
            "nu": plan.nu,
            "rounds": config.rounds,
            "torch_threads": int(torch.get_num_threads()),
            "sizes": rows,
        }
    return out


def _bare_function(amap: Any) -> Any:
    """`apply` of a custom autograd function with the layer's numpy products and nothing else.

    `bare(A, X, bias)`: forward `a M^T + x K^T + bias` on numpy views, backward `g M`; no
    checks, no stage lookup (the bench's floor of a layer on autograd and numpy, not product
    code).
    """
    import torch

    MT = np.ascontiguousarray(amap.M.T)
    KT = np.ascontiguousarray(amap.K.T)
    M = np.ascontiguousarray(amap.M)

    class Bare(torch.autograd.Function):
        @staticmethod
        def forward(ctx: Any, a: Any, x: Any, bias: np.ndarray) -> Any:
            out = np.matmul(x.numpy(), KT)
            out += bias
            out += np.matmul(a.detach().numpy(), MT)
            return torch.from_numpy(out)

        @staticmethod
        def backward(ctx: Any, g: Any) -> Any:
            return torch.from_numpy(np.matmul(g.numpy(), M)), None, None

    return Bare.apply


def _nop_function() -> Any:
    """`apply` of a custom autograd function that computes nothing (the bench's floor).

    Forward: an uninitialised tensor of the input's shape; backward: the gradient unchanged.
    """
    import torch

    class Nop(torch.autograd.Function):
        @staticmethod
        def forward(ctx: Any, a: Any) -> Any:
            return a.new_empty(a.shape)

        @staticmethod
        def backward(ctx: Any, g: Any) -> Any:
            return g

    return Nop.apply


def run(config: TorchLayerConfig) -> FigureResult:
    """The torch-layer figure: measure, then its ratios, target, table and summary."""
    record = measure(config)
    n = str(max(config.sizes))
    ratios: dict[str, float] = {}
    rows: list[tuple[Any, ...]] = []
    summary: list[SummaryRow] = []
    for name, r in record.items():
        for size, row in r["sizes"].items():
            aps = row["actions_per_s"]
            ratios.update({f"{name}.N{size}.{key}": v for key, v in row["ratios"].items()})
            rows.append(
                (name, size, aps["layer"], aps["layer_rows"], aps["gemm"], aps["numpy_gemm"],
                 aps["autograd_floor"], aps["function_floor"], aps["bare_function"],
                 row["ratios"]["layer_over_gemm"], row["ratios"]["layer_rows_over_gemm"],
                 row["ratios"]["layer_over_bare_function"], row["agreement"])
            )  # fmt: skip
        top = r["sizes"][n]
        summary.append(
            SummaryRow(
                f"ADRLayer forward + backward, {n} rows, {name}",
                f"{top['actions_per_s']['layer'] / 1e6:.3g} M actions/s "
                f"({top['actions_per_s']['layer_rows'] / 1e6:.3g} with a time per row)",
                "bare torch GEMM forward + backward",
                f"{top['actions_per_s']['gemm'] / 1e6:.3g} M actions/s",
                f"ADR {top['ratios']['layer_over_gemm']:.3g}x",
            )
        )
    top = record[TARGET_PROBLEM]["sizes"][n]
    budget = int(n) / TARGET_ACTIONS_PER_S * 1e6  # the target's time per call [µs]
    target = Target(
        "torch_layer_throughput",
        f"ADRLayer forward + backward >= 50 M actions/s at {n} rows on the CPU "
        f"({TARGET_PROBLEM}, one time for all rows)",
        top["actions_per_s"]["layer"],
        TARGET_ACTIONS_PER_S,
        ">=",
        f"{top['ratios']['layer_over_gemm']:.2f}x the bare torch GEMM's time, "
        f"{top['ratios']['layer_over_numpy_gemm']:.2f}x numpy's; with a time per row "
        f"{top['actions_per_s']['layer_rows'] / 1e6:.3g} M actions/s; a bare autograd "
        f"function with the same numpy products {top['actions_per_s']['bare_function'] / 1e6:.3g}"
        f" M actions/s, autograd's fixed cost alone {top['median_us']['autograd_floor']:.3g} µs "
        f"({top['actions_per_s']['autograd_floor'] / 1e6:.3g} M); a custom autograd function "
        f"that computes nothing {top['median_us']['function_floor']:.3g} µs "
        f"({top['actions_per_s']['function_floor'] / 1e6:.3g} M), which leaves "
        f"{budget - top['median_us']['function_floor']:.3g} µs of the target's {budget:.3g} µs "
        "per call for the layer's checks and its three products"
        + (
            ", itself below the target in this run (every layer on torch autograd pays it)"
            if top["actions_per_s"]["function_floor"] < TARGET_ACTIONS_PER_S
            else ""
        ),
    )
    table = Table(
        ("problem", "N", "layer", "layer, t per row", "torch GEMM", "numpy GEMM",
         "autograd floor", "function floor", "bare function", "layer / GEMM", "rows / GEMM",
         "layer / bare", "max diff"),
        tuple(rows),
        caption="Forward + backward, actions/s (float64, gradient in the actions):",
    )  # fmt: skip
    return FigureResult(
        heading="ADRLayer (torch) forward + backward",
        ratios=ratios,
        targets=(target,),
        tables=(table,),
        summary=tuple(summary),
        record=record,
    )


FIGURE = Figure(
    name="torch_layer",
    order=60,
    description="ADRLayer forward + backward on torch batches against bare torch and numpy GEMMs",
    sizes=Sizes(
        full=TorchLayerConfig(rounds=41, batch_seconds=5e-3),
        quick=TorchLayerConfig(rounds=15, batch_seconds=5e-3),
        tiny=TorchLayerConfig(rounds=3, batch_seconds=5e-4),
    ),
    run=run,
    uses_torch=True,
)


__all__ = ["FIGURE", "TARGET_ACTIONS_PER_S", "TorchLayerConfig", "measure", "run"]
