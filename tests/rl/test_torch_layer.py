"""ADRLayer: the plan's correction on torch batches, row by row equal to `plan.correct`,
differentiable (gradcheck), per-row times, pass-through where the plan passes, any device.

CUDA: `test_layer_on_cuda_matches_the_cpu` runs on a CUDA device when torch sees one; without
one it is reported as skipped with the reason "no CUDA device" in pytest's summary (`-ra` is on
in pyproject.toml), never passed silently.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

import adrctl.rl.torch
from adrctl.bench.problems import keep_straight_problem, random_problem
from adrctl.errors import ConfigError, DimensionError, ModelError
from adrctl.models.linear import LinearConstraints
from adrctl.rl.torch import ADRLayer
from adrctl.solvers.adr import ADRPlan

PROBLEMS = {
    "keep_straight": keep_straight_problem,
    "random6": lambda: random_problem(
        "random6", nx=6, nu=4, horizon=12, state_rows=1, mixed_rows=2, terminal_rows=2, seed=5
    ),
}


@pytest.fixture(autouse=True, params=["numpy", "torch"])
def backend(request, monkeypatch) -> str:
    """Both ways of computing on the CPU: numpy on views of the tensors (float32/float64 CPU
    layers; `_NUMPY_ROWS` set to 1 so that small test batches take it) or torch's operations
    (what other devices run; the numpy path switched off)."""
    if request.param == "numpy":
        monkeypatch.setattr(adrctl.rl.torch, "_NUMPY_ROWS", 1)
    else:
        monkeypatch.setattr(adrctl.rl.torch, "_numpy_ready", lambda *values: False)
    return request.param


@pytest.fixture(params=["gathered", "grouped"])
def per_row(request, monkeypatch) -> str:
    """Both ways of a time per row: maps gathered per row (small batches) or rows grouped by
    stage (from `_GROUPED_ROWS` rows; set to 1 here so that small test batches take it)."""
    if request.param == "grouped":
        monkeypatch.setattr(adrctl.rl.torch, "_GROUPED_ROWS", 1)
    return request.param


@pytest.fixture(params=sorted(PROBLEMS))
def plan(request) -> ADRPlan:
    problem = PROBLEMS[request.param]()
    return ADRPlan(problem.dynamics, problem.constraints)


def _batch(plan, n, seed=0, scale=3.0):
    rng = np.random.default_rng(seed)
    X = scale * rng.standard_normal((n, plan.nx))
    A = scale * rng.standard_normal((n, plan.nu))
    return X, A


def _reference(plan, ts, X, A):
    return np.vstack([plan.correct(int(t), x, a) for t, x, a in zip(ts, X, A, strict=True)])


def test_rows_equal_plan_correct_at_every_stage_with_a_shared_time(plan):
    X, A = _batch(plan, 17)
    layer = ADRLayer(plan)
    for t in range(-1, plan.horizon + 2):
        got = layer(t, torch.from_numpy(X), torch.from_numpy(A)).numpy()
        ref = _reference(plan, [t] * len(X), X, A)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12, err_msg=f"t={t}")


def test_rows_equal_plan_correct_with_a_time_per_row(plan, per_row):
    X, A = _batch(plan, 64, seed=1)
    rng = np.random.default_rng(2)
    ts = rng.integers(-2, plan.horizon + 3, size=len(X))
    layer = ADRLayer(plan)
    got = layer(torch.from_numpy(ts), torch.from_numpy(X), torch.from_numpy(A)).numpy()
    np.testing.assert_allclose(got, _reference(plan, ts, X, A), rtol=0, atol=1e-12)


def test_the_corrected_actions_meet_the_stacked_constraint(plan):
    X, A = _batch(plan, 32, seed=3)
    layer = ADRLayer(plan)
    for k in range(plan.horizon):
        if plan.rank[k] == 0:
            continue
        out = layer(k, torch.from_numpy(X), torch.from_numpy(A)).numpy()
        residual = out @ plan.Na[k].T + X @ plan.Ns[k].T + plan.n1[k]
        expected = np.array([plan.expected_residual(k, x) for x in X])
        np.testing.assert_allclose(np.linalg.norm(residual, axis=1), expected, atol=1e-10)


def test_pass_through_stages_return_the_action_bit_for_bit(plan, per_row):
    X, A = _batch(plan, 9, seed=4)
    layer = ADRLayer(plan)
    a = torch.from_numpy(A)
    passing = [k for k in range(plan.horizon) if plan.rank[k] == 0] + [plan.horizon, -5]
    for t in passing:
        out = layer(t, torch.from_numpy(X), a)
        assert torch.equal(out, a), t
        assert out.data_ptr() != a.data_ptr()  # a new tensor, never the caller's
    ts = torch.tensor([passing[0]] * len(A))
    assert torch.equal(layer(ts, torch.from_numpy(X), a), a)


def test_gradcheck_in_actions_and_states_shared_and_per_row_times(plan, per_row):
    X, A = _batch(plan, 5, seed=5)
    layer = ADRLayer(plan)
    x = torch.from_numpy(X).requires_grad_(True)
    a = torch.from_numpy(A).requires_grad_(True)
    t = next(k for k in range(plan.horizon) if plan.rank[k] > 0)
    assert torch.autograd.gradcheck(lambda x, a: layer(t, x, a), (x, a))
    ts = torch.tensor([t, 0, plan.horizon, t + 1, -1])
    assert torch.autograd.gradcheck(lambda x, a: layer(ts, x, a), (x, a))


def test_gradcheck_of_offset_and_correct_with_offset_in_every_input(plan, per_row):
    # Grouped per-row times go through the layer's custom autograd function: gradcheck its
    # backward in the states, the actions and the offset, against finite differences; a
    # shared time and gathered per-row maps check the plain-torch paths the same way.
    X, A = _batch(plan, 6, seed=11)
    layer = ADRLayer(plan)
    x = torch.from_numpy(X).requires_grad_(True)
    a = torch.from_numpy(A).requires_grad_(True)
    offset = torch.from_numpy(_batch(plan, 6, seed=12)[1]).requires_grad_(True)
    t = next(k for k in range(plan.horizon) if plan.rank[k] > 0)
    ts = torch.tensor([t, 0, plan.horizon, t, -1, 1])
    for times in (t, ts):
        assert torch.autograd.gradcheck(lambda x, s=times: layer.offset(s, x), (x,))
        assert torch.autograd.gradcheck(
            lambda a, o, s=times: layer.correct_with_offset(s, a, o), (a, offset)
        )
    assert torch.autograd.gradgradcheck(lambda x, a: layer(ts, x, a), (x, a))
    assert torch.autograd.gradgradcheck(lambda x, a: layer(t, x, a), (x, a))


def _explicit(plan, ts, x, a):
    """`M_t a + K_t x + k_t` row by row in plain torch (autograd), identity where the plan
    passes: the reference of the layer's CPU paths."""
    nu, nx = plan.nu, plan.nx
    Ms, Ks, ks = [], [], []
    for t in ts.tolist():
        j = t - plan.t0
        if 0 <= j < plan.horizon and plan.rank[j] > 0:
            amap = plan.affine_map(t)
            M, K, k = amap.M, amap.K, amap.k
        else:
            M, K, k = np.eye(nu), np.zeros((nu, nx)), np.zeros(nu)
        Ms.append(M), Ks.append(K), ks.append(k)
    M, K, k = (torch.from_numpy(np.stack(v)) for v in (Ms, Ks, ks))
    return (M @ a.unsqueeze(2) + K @ x.unsqueeze(2)).squeeze(2) + k


@pytest.mark.parametrize("rows", [300, 700])
def test_the_layer_equals_the_explicit_expression_and_its_autograd(plan, rows):
    # 300 rows: per-row maps gathered; 700: rows grouped by stage (numpy or torch by `backend`).
    X, A = _batch(plan, rows, seed=14)
    G = torch.from_numpy(_batch(plan, rows, seed=15)[1])
    layer = ADRLayer(plan)
    t = next(k for k in range(plan.horizon) if plan.rank[k] > 0)
    rng = np.random.default_rng(16)
    for ts in (torch.full((rows,), t), torch.from_numpy(rng.integers(-2, plan.horizon + 3, rows))):
        times = [t, ts] if bool((ts == t).all()) else [ts]
        x = torch.from_numpy(X).requires_grad_(True)
        a = torch.from_numpy(A).requires_grad_(True)
        ref = _explicit(plan, ts, x, a)
        ref_x, ref_a = torch.autograd.grad(ref, (x, a), G)
        for s in times:
            out = layer(s, x, a)
            np.testing.assert_allclose(out.detach().numpy(), ref.detach().numpy(), atol=1e-12)
            got_x, got_a = torch.autograd.grad(out, (x, a), G)
            np.testing.assert_allclose(got_a.numpy(), ref_a.numpy(), atol=1e-12)
            np.testing.assert_allclose(got_x.numpy(), ref_x.numpy(), atol=1e-12)
            # Only the gradient asked for: the actions alone, as in training an actor.
            (only_a,) = torch.autograd.grad(layer(s, x.detach(), a), a, G)
            np.testing.assert_allclose(only_a.numpy(), ref_a.numpy(), atol=1e-12)
            offset = layer.offset(s, x)
            np.testing.assert_allclose(
                layer.correct_with_offset(s, a, offset).detach().numpy(),
                ref.detach().numpy(),
                atol=1e-12,
            )


def _layer_of_another_plan(plan: ADRPlan) -> ADRLayer:
    """A layer of a random plan of `plan`'s sizes and t0 (other maps at every stage)."""
    other = random_problem(
        "other", nx=plan.nx, nu=plan.nu, horizon=plan.horizon, state_rows=1, mixed_rows=1,
        terminal_rows=1, seed=21,
    )  # fmt: skip
    source = ADRLayer(ADRPlan(other.dynamics, other.constraints))
    source.t0 = plan.t0
    return source


def test_loading_a_state_dict_replaces_the_cached_maps(plan):
    # The layer caches copies of its maps (repeated biases, M_t and K_t for the backward):
    # writing the buffers in place (load_state_dict) must not leave them stale.
    source = _layer_of_another_plan(plan)
    layer = ADRLayer(plan)
    X, A = _batch(plan, 40, seed=17)
    x, a = torch.from_numpy(X), torch.from_numpy(A).requires_grad_(True)
    t = plan.t0 + next(k for k in range(plan.horizon) if plan.rank[k] > 0)
    before = layer(t, x, a)
    layer.load_state_dict(source.state_dict())
    after, want = layer(t, x, a), source(t, x, a)
    assert not torch.allclose(before, after)
    np.testing.assert_array_equal(after.detach().numpy(), want.detach().numpy())
    g = torch.ones_like(after)
    np.testing.assert_array_equal(
        torch.autograd.grad(after, a, g)[0].numpy(), torch.autograd.grad(want, a, g)[0].numpy()
    )


def test_a_loaded_state_dict_brings_its_stages_and_t0_at_every_time(plan, per_row):
    # the pass-through table (which stages change actions) and t0 stayed the old plan's: a
    # stage constrained only in the loaded plan passed actions unchanged
    late = LinearConstraints(
        [np.zeros((0, plan.nx))] * (plan.horizon - 3) + [np.eye(1, plan.nx)] * 3,
        [np.zeros((0, plan.nu))] * (plan.horizon - 3) + [np.eye(1, plan.nu)] * 3,
        [np.zeros(0)] * (plan.horizon - 3) + [np.array([0.5])] * 3,
        nx=plan.nx, nu=plan.nu,
    )  # fmt: skip
    other = ADRPlan(plan.dynamics, late, t0=plan.t0 + 2)
    layer = ADRLayer(plan)
    layer.load_state_dict(ADRLayer(other).state_dict())
    assert layer.t0 == other.t0
    X, A = _batch(plan, 9, seed=3)
    x, a = torch.from_numpy(X), torch.from_numpy(A)
    times = range(plan.t0 - 1, other.t0 + other.horizon + 2)
    for t in times:
        np.testing.assert_allclose(
            layer(t, x, a).numpy(), _reference(other, [t] * 9, X, A), rtol=0, atol=1e-12,
            err_msg=f"t={t}",
        )  # fmt: skip
    ts = torch.tensor([list(times)[i % len(times)] for i in range(9)])
    np.testing.assert_allclose(
        layer(ts, x, a).numpy(), _reference(other, ts.tolist(), X, A), rtol=0, atol=1e-12
    )


def test_a_state_dict_of_a_layer_of_other_sizes_is_refused(plan):
    other = random_problem(
        "other", nx=plan.nx, nu=plan.nu, horizon=plan.horizon + 1, state_rows=1, mixed_rows=1,
        terminal_rows=1, seed=2,
    )  # fmt: skip
    state = ADRLayer(ADRPlan(other.dynamics, other.constraints)).state_dict()
    with pytest.raises((ModelError, RuntimeError), match=r"horizon|size mismatch"):
        ADRLayer(plan).load_state_dict(state)


def test_a_layer_built_or_moved_under_inference_mode_works_and_trains_outside_it(plan):
    X, A = _batch(plan, 5, seed=4)
    t = plan.t0 + next(k for k in range(plan.horizon) if plan.rank[k] > 0)
    with torch.inference_mode():
        layer = ADRLayer(plan)
        inside = layer(t, torch.from_numpy(X), torch.from_numpy(A))
        layer = layer.to(torch.float64)
        converted = ADRLayer(plan).float()  # a conversion there: new buffers, still normal
    np.testing.assert_allclose(inside.numpy(), _reference(plan, [t] * 5, X, A), atol=1e-12)
    assert not any(b.is_inference() for b in converted.buffers())
    M = plan.affine_map(t).M
    for net, dtype, tol in ((layer, torch.float64, 1e-12), (converted, torch.float32, 1e-6)):
        a = torch.from_numpy(A).to(dtype).requires_grad_(True)
        out = net(t, torch.from_numpy(X).to(dtype), a)
        (grad,) = torch.autograd.grad(out.sum(), a)
        np.testing.assert_allclose(grad.numpy(), np.ones((5, plan.nu)) @ M, rtol=0, atol=tol)


def test_a_time_tensor_with_one_stage_equals_the_shared_time(plan, per_row):
    X, A = _batch(plan, 11, seed=13)
    layer = ADRLayer(plan)
    x, a = torch.from_numpy(X), torch.from_numpy(A)
    for t in (0, 1, plan.horizon - 1, plan.horizon + 4):
        ts = torch.full((len(X),), t)
        got, ref = layer(ts, x, a).numpy(), layer(t, x, a).numpy()
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
        got, ref = layer.offset(ts, x).numpy(), layer.offset(t, x).numpy()
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)


def test_the_gradient_in_the_action_is_the_projection_onto_the_free_directions(plan):
    X, A = _batch(plan, 3, seed=6)
    layer = ADRLayer(plan)
    t = next(k for k in range(plan.horizon) if plan.rank[k] > 0)
    a = torch.from_numpy(A).requires_grad_(True)
    g = torch.randn(3, plan.nu, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    layer(t, torch.from_numpy(X), a).backward(g)
    Z = plan.Z[t]
    np.testing.assert_allclose(a.grad.numpy(), g.numpy() @ (Z @ Z.T), atol=1e-12)
    # No gradient leaves the constrained directions P.
    np.testing.assert_allclose(a.grad.numpy() @ plan.P[t], 0.0, atol=1e-12)


def test_torch_func_vmap_and_jacrev_give_the_rows_and_the_map_m(plan):
    """Under `torch.func` transforms (no value can be branched on) the layer still corrects:
    vmap over single rows equals the batch, and the per-row Jacobian in `a` is `M_t`."""
    X, A = _batch(plan, 5, seed=8)
    layer = ADRLayer(plan)
    t = next(k for k in range(plan.horizon) if plan.rank[k] > 0)
    x, a = torch.from_numpy(X), torch.from_numpy(A)

    def one(xi, ai):
        return layer(t, xi[None], ai[None])[0]

    rows = torch.func.vmap(one)(x, a)
    np.testing.assert_allclose(rows.numpy(), _reference(plan, [t] * 5, X, A), atol=1e-12)
    jac = torch.func.vmap(torch.func.jacrev(one, argnums=1))(x, a)
    M = plan.affine_map(t).M
    np.testing.assert_allclose(jac.numpy(), np.broadcast_to(M, (5, *M.shape)), atol=1e-14)


@pytest.mark.filterwarnings("error::UserWarning")  # no batching-rule fallback either
def test_vmap_over_a_time_per_row_gives_each_rows_correction(plan):
    """vmap with `t` among the mapped inputs: each call sees a 0-d time tensor (no `.item()`
    under vmap: it used to raise torch's RuntimeError)."""
    X, A = _batch(plan, 6, seed=9)
    layer = ADRLayer(plan)
    ts = torch.tensor([0, 1, 2, plan.horizon - 1, plan.horizon, -1])
    x, a = torch.from_numpy(X), torch.from_numpy(A)

    def one(ti, xi, ai):
        return layer(ti, xi[None], ai[None])[0]

    rows = torch.func.vmap(one)(ts, x, a)
    np.testing.assert_allclose(rows.numpy(), _reference(plan, ts.numpy(), X, A), atol=1e-12)
    jac = torch.func.vmap(torch.func.jacrev(one, argnums=2))(ts, x, a)
    for i, ti in enumerate(ts.tolist()):
        want = plan.affine_map(ti).M  # the identity where the rows pass
        np.testing.assert_allclose(jac[i].numpy(), want, atol=1e-14, err_msg=f"t = {ti}")


def test_correct_with_offset_is_forward_with_the_state_part_given(plan, per_row):
    X, A = _batch(plan, 8, seed=7)
    layer = ADRLayer(plan)
    x, a = torch.from_numpy(X), torch.from_numpy(A)
    ts = torch.arange(8) % (plan.horizon + 1)
    offset = torch.from_numpy(_reference(plan, ts.numpy(), X, np.zeros_like(A)))
    np.testing.assert_allclose(layer.offset(ts, x).numpy(), offset.numpy(), atol=1e-12)
    np.testing.assert_allclose(
        layer.correct_with_offset(ts, a, offset).numpy(), layer(ts, x, a).numpy(), atol=1e-12
    )


def test_a_safety_layer_is_accepted_through_its_plan_attribute(plan):
    class HoldsAPlan:  # what SafetyLayer exposes: the ADRPlan as `.plan`
        def __init__(self, plan):
            self.plan = plan

    X, A = _batch(plan, 4, seed=8)
    x, a = torch.from_numpy(X), torch.from_numpy(A)
    assert torch.equal(ADRLayer(HoldsAPlan(plan))(1, x, a), ADRLayer(plan)(1, x, a))
    with pytest.raises(ModelError, match="plan_or_layer: expected an ADRPlan"):
        ADRLayer(object())


def test_float32_meets_the_stated_round_off_and_casts_inputs(plan):
    X, A = _batch(plan, 256, seed=9)
    layer32 = ADRLayer(plan, dtype=torch.float32)
    t = next(k for k in range(plan.horizon) if plan.rank[k] > 0)
    amap = plan.affine_map(t)
    # Half the rows: large actions along the constrained directions, which the correction
    # removes (the result is small; the round-off scales with the inputs, not the result).
    constrained = np.eye(plan.nu) - amap.M
    big = A.copy()
    big[::2] = 1e3 * A[::2] @ constrained.T
    out = layer32(t, torch.from_numpy(X).float(), torch.from_numpy(big).float())
    assert out.dtype == torch.float32
    ref = _reference(plan, [t] * len(X), X.astype(np.float32), big.astype(np.float32))
    size = np.abs(big) @ np.abs(amap.M.T) + np.abs(X) @ np.abs(amap.K.T) + np.abs(amap.k)
    assert np.all(np.abs(out.numpy() - ref) <= 1e-6 * (size + 1e-30))
    # float64 inputs to a float32 layer are cast; `.to(float64)` switches the computation.
    assert layer32(t, torch.from_numpy(X), torch.from_numpy(A)).dtype == torch.float32
    layer64 = layer32.to(torch.float64)
    got = layer64(t, torch.from_numpy(X), torch.from_numpy(A)).numpy()
    assert np.max(np.abs(got - _reference(plan, [t] * len(X), X, A))) < 1e-6  # float32 plan data
    np.testing.assert_allclose(
        ADRLayer(plan)(t, torch.from_numpy(X), torch.from_numpy(A)).numpy(),
        _reference(plan, [t] * len(X), X, A),
        atol=1e-12,
    )


@pytest.mark.parametrize(
    ("call", "error", "message"),
    [
        (lambda f, x, a: f(1, x.numpy(), a), DimensionError, "x: expected a torch.Tensor"),
        (lambda f, x, a: f(1, x[:, :2], a), DimensionError, r"x: expected shape \(7, 4\)"),
        (lambda f, x, a: f(1, x, a.T), DimensionError, r"a: expected shape \(N, 5\)"),
        (lambda f, x, a: f(1, x, a.int()), DimensionError, "a: expected a floating tensor"),
        (lambda f, x, a: f(1.5, x, a), DimensionError, "t: expected an integer time step"),
        (lambda f, x, a: f(torch.ones(7), x, a), DimensionError, "t: expected an integer tensor"),
        (lambda f, x, a: f(torch.ones(3, dtype=torch.int64), x, a), DimensionError,
         r"t: expected shape \(7,\)"),
        (lambda f, x, a: f(1, x, a.index_fill(0, torch.tensor([2]), float("nan"))),
         DimensionError, "a: expected finite entries"),
        (lambda f, x, a: f(1, x.index_fill(0, torch.tensor([0]), float("inf")), a),
         DimensionError, "x: expected finite entries"),
    ],
)  # fmt: skip
def test_bad_inputs_are_typed_errors_naming_the_argument(call, error, message):
    problem = keep_straight_problem()
    layer = ADRLayer(ADRPlan(problem.dynamics, problem.constraints))
    x = torch.zeros(7, 4, dtype=torch.float64)
    a = torch.ones(7, 5, dtype=torch.float64)
    with pytest.raises(error, match=message):
        call(layer, x, a)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"device": "nope"}, "device: expected a torch device available here, got 'nope'"),
        ({"check_finite": "no"}, "check_finite: expected True or False, got 'no'"),
        ({"dtype": torch.int64}, "dtype: expected a floating torch dtype"),
    ],
)
def test_bad_options_are_typed_errors_naming_the_option(options, message):
    problem = keep_straight_problem()
    plan = ADRPlan(problem.dynamics, problem.constraints)
    error = ModelError if "dtype" in options else ConfigError
    with pytest.raises(error, match=message):
        ADRLayer(plan, **options)


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA present: the device is available")
def test_a_cuda_layer_without_cuda_is_a_config_error():
    problem = keep_straight_problem()
    with pytest.raises(ConfigError, match="device: expected a torch device available here"):
        ADRLayer(ADRPlan(problem.dynamics, problem.constraints), device="cuda")


def test_sparse_inputs_are_made_dense_and_nested_ones_refused(plan, per_row):
    # A sparse COO tensor is a torch.Tensor with another layout: the rows grouped by stage
    # once raised torch's NotImplementedError (no strided views of it); it is now made dense.
    X, A = _batch(plan, 24, seed=9)
    rng = np.random.default_rng(10)
    ts = torch.from_numpy(rng.integers(-1, plan.horizon + 1, size=len(X)))
    t = next(k for k in range(plan.horizon) if plan.rank[k] > 0)
    layer = ADRLayer(plan)
    x, a = torch.from_numpy(X), torch.from_numpy(A)
    for when, ref in ((t, _reference(plan, [t] * len(X), X, A)), (ts, _reference(plan, ts, X, A))):
        for xs, as_ in ((x.to_sparse(), a), (x, a.to_sparse()), (x, a)):
            out = layer(when, xs, as_)
            assert out.layout is torch.strided
            np.testing.assert_allclose(out.numpy(), ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        layer(ts.to_sparse(), x, a).numpy(), _reference(plan, ts, X, A), rtol=0, atol=1e-12
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # nested tensors are a prototype API
        nested = torch.nested.nested_tensor([a[0], a[1]])
    with pytest.raises(DimensionError, match=r"a: expected a dense \(strided\) tensor"):
        layer(t, x[:2], nested)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
@pytest.mark.parametrize("grad", [False, True])
def test_a_non_finite_entry_that_the_maps_ignore_is_still_refused(bad, grad):
    # The CPU path checks the output, not the inputs: a NaN or inf must reach it even where
    # the stage's maps give the entry zero weight (a zero row of M_t^T or K_t^T).
    problem = keep_straight_problem()
    plan = ADRPlan(problem.dynamics, problem.constraints)
    layer = ADRLayer(plan)
    j = next(k for k in range(plan.horizon) if plan.rank[k] > 0)
    with torch.no_grad():
        layer.MT[j, 1] = 0.0
        layer.KT[j, 2] = 0.0
    x = torch.zeros(600, 4, dtype=torch.float64)
    a = torch.ones(600, 5, dtype=torch.float64, requires_grad=grad)
    with pytest.raises(DimensionError, match="x: expected finite entries"):
        layer(layer.t0 + j, x.index_fill(1, torch.tensor([2]), bad), a)
    with pytest.raises(DimensionError, match="a: expected finite entries"):
        layer(layer.t0 + j, x, a.detach().index_fill(1, torch.tensor([1]), bad))
    with pytest.raises(DimensionError, match="a: expected finite entries"):
        bad_a = a.detach().index_fill(0, torch.tensor([599]), bad).requires_grad_(grad)
        layer(layer.t0 + j, x, bad_a)
    assert torch.isfinite(layer(layer.t0 + j, x, a)).all()


@pytest.mark.parametrize("size", [1e200, 1e308])
def test_huge_finite_entries_pass_the_finiteness_check(size):
    # The finiteness sums (or squares) of such inputs overflow; the precise check lets them pass.
    problem = keep_straight_problem()
    plan = ADRPlan(problem.dynamics, problem.constraints)
    layer = ADRLayer(plan)
    a = torch.full((7, 5), size, dtype=torch.float64)
    x = torch.zeros(7, 4, dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning of the layer's own check
        out = layer(1, x, a)
    with np.errstate(over="ignore"):  # plan.correct's own check warns of the overflow
        ref = _reference(plan, [1] * 7, x.numpy(), a.numpy())
    np.testing.assert_allclose(out.numpy(), ref, rtol=1e-12)


def test_an_overflowing_correction_gives_inf_without_a_warning():
    # Finite inputs near the float64 maximum: the correction overflows in some entries; both
    # CPU paths give torch's result (inf there) and no numpy warning.
    problem = keep_straight_problem()
    plan = ADRPlan(problem.dynamics, problem.constraints)
    layer = ADRLayer(plan)
    a = torch.full((300, 5), 1.7e308, dtype=torch.float64, requires_grad=True)
    x = torch.full((300, 4), 1.7e308, dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = layer(1, x, a)
        (grad,) = torch.autograd.grad(out, a, torch.full_like(out, 1e308))
    ref = _explicit(plan, torch.full((300,), 1), x, a)
    assert bool(torch.isinf(ref).any())
    np.testing.assert_array_equal(out.detach().numpy(), ref.detach().numpy())
    (ref_grad,) = torch.autograd.grad(ref, a, torch.full_like(out, 1e308))
    np.testing.assert_array_equal(grad.numpy(), ref_grad.numpy())


def test_layer_on_the_meta_device_refuses_cpu_inputs():
    problem = keep_straight_problem()
    layer = ADRLayer(ADRPlan(problem.dynamics, problem.constraints)).to("meta")
    assert layer.MT.device.type == "meta"
    with pytest.raises(DimensionError, match="a: expected a tensor on meta"):
        layer(1, torch.zeros(2, 4, dtype=torch.float64), torch.zeros(2, 5, dtype=torch.float64))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device: torch.cuda is absent")
def test_layer_on_cuda_matches_the_cpu():
    problem = keep_straight_problem()
    plan = ADRPlan(problem.dynamics, problem.constraints)
    X, A = _batch(plan, 50, seed=10)
    ts = torch.arange(50) % (plan.horizon + 2)
    cpu = ADRLayer(plan)(ts, torch.from_numpy(X), torch.from_numpy(A))
    layer = ADRLayer(plan, device="cuda")
    a = torch.from_numpy(A).cuda().requires_grad_(True)
    out = layer(ts.cuda(), torch.from_numpy(X).cuda(), a)
    assert out.device.type == "cuda"
    np.testing.assert_allclose(out.detach().cpu().numpy(), cpu.numpy(), atol=1e-12)
    out.sum().backward()
    assert a.grad is not None and a.grad.device.type == "cuda"


def test_replacing_a_buffers_data_refreshes_the_cached_maps(plan):
    # `buffer.data = other` keeps the tensor's identity and version counter: the cached
    # views stayed the old maps
    source = _layer_of_another_plan(plan)
    layer = ADRLayer(plan)
    X, A = _batch(plan, 8, seed=5)
    x, a = torch.from_numpy(X), torch.from_numpy(A)
    t = plan.t0 + next(k for k in range(plan.horizon) if plan.rank[k] > 0)
    layer(t, x, a)  # the caches are built
    for name in ("MT", "KT", "k"):
        getattr(layer, name).data = getattr(source, name).detach().clone()
    np.testing.assert_array_equal(layer(t, x, a).numpy(), source(t, x, a).numpy())


@pytest.mark.parametrize("rows", [6, 600])
def test_forward_mode_ad_gives_the_tangent_m_v_with_shared_and_per_row_times(plan, rows):
    """Forward-mode AD (`dual_level`) at any batch size: the tangent of the correction along
    a tangent `V` of the actions is `V M_t^T` row by row (the custom functions have no jvp,
    so the layer computes with torch's operations there)."""
    import torch.autograd.forward_ad as fwad

    X, A = _batch(plan, rows, seed=21)
    V = np.random.default_rng(22).standard_normal(A.shape)
    layer = ADRLayer(plan)
    t = next(k for k in range(plan.horizon) if plan.rank[k] > 0)
    ts = torch.arange(rows) % (plan.horizon + 2) - 1  # every stage, and outside the plan
    for time in (t, ts):
        times = [t] * rows if time is t else ts.tolist()
        with fwad.dual_level():
            dual = fwad.make_dual(torch.from_numpy(A), torch.from_numpy(V))
            out = fwad.unpack_dual(layer(time, torch.from_numpy(X), dual))
        assert out.tangent is not None
        np.testing.assert_allclose(out.primal.numpy(), _reference(plan, times, X, A), atol=1e-12)
        tangent = np.vstack([v @ plan.affine_map(k).M.T for k, v in zip(times, V, strict=True)])
        np.testing.assert_allclose(out.tangent.numpy(), tangent, rtol=0, atol=1e-12)


def test_torch_func_with_a_time_per_row_works_on_large_batches(plan):
    """`torch.func.grad` of a loss through a per-row-time batch of 600 rows (which, outside
    transforms, is grouped by `_RowStages`): the gradient is `M_t^T 1` row by row."""
    X, A = _batch(plan, 600, seed=23)
    layer = ADRLayer(plan)
    ts = torch.arange(600) % (plan.horizon + 2) - 1

    def loss(a):
        return layer(ts, torch.from_numpy(X), a).sum()

    grad = torch.func.grad(loss)(torch.from_numpy(A))
    ones = np.ones(plan.nu)
    ref = np.vstack([ones @ plan.affine_map(k).M for k in ts.tolist()])
    np.testing.assert_allclose(grad.numpy(), ref, rtol=0, atol=1e-12)


def test_setting_t0_moves_the_stages_for_every_batch_size(plan):
    X, A = _batch(plan, 600, seed=24)
    layer = ADRLayer(plan)
    t = next(k for k in range(1, plan.horizon) if plan.rank[k] > 0)
    x, a = torch.from_numpy(X), torch.from_numpy(A)
    before = layer(t, x, a)  # fills the caches of a shared time
    layer.t0 = 1  # stage t - 1 now answers time t
    ref = _reference(plan, [t - 1] * 600, X, A)
    np.testing.assert_allclose(layer(t, x, a).numpy(), ref, atol=1e-12)
    np.testing.assert_allclose(layer(t, x[:5], a[:5]).numpy(), ref[:5], atol=1e-12)
    layer.t0 = 0
    np.testing.assert_allclose(layer(t, x, a).numpy(), before.numpy(), atol=0)
    with pytest.raises(ModelError, match=r"t0: expected an integer time step, got 1\.5"):
        layer.t0 = 1.5


def test_a_conversion_to_a_dtype_that_is_not_floating_is_refused_and_changes_nothing(plan):
    layer = ADRLayer(plan)
    for dtype in (torch.complex128, torch.complex64):  # (torch itself refuses integers)
        with pytest.raises(
            ModelError, match=f"dtype: expected a floating torch dtype, got {dtype}"
        ):
            layer.to(dtype)
    assert all(b.dtype == torch.float64 for b in (layer.MT, layer.KT, layer.k))
    X, A = _batch(plan, 3)
    np.testing.assert_allclose(
        layer(0, torch.from_numpy(X), torch.from_numpy(A)).numpy(),
        _reference(plan, [0] * 3, X, A),
        atol=1e-12,
    )


def test_a_time_tensor_on_the_meta_device_is_a_dimension_error(plan):
    X, A = _batch(plan, 3)
    with pytest.raises(DimensionError, match="t: expected a tensor with data, got one on the meta"):
        ADRLayer(plan)(torch.zeros(3, dtype=torch.int64, device="meta"), torch.from_numpy(X),
                       torch.from_numpy(A))  # fmt: skip


def _wrapped(value) -> bool:
    return torch.is_tensor(value) and torch._C._functorch.is_functorch_wrapped_tensor(value)


@pytest.mark.parametrize("transform", ["jacrev", "jacfwd"])
def test_torch_func_on_a_fresh_layer_gives_the_maps_and_keeps_nothing_of_the_transform(
    plan, transform
):
    """A transform as the very first call (nothing cached yet), at a stage with k_t != 0 where
    there is one: the Jacobians are M_t and K_t row by row, and afterwards the layer holds no
    tensor of the transform (it deep-copies and pickles, as a target network needs)."""
    import copy
    import pickle

    X, A = _batch(plan, 8, seed=11)
    stages = [k for k in range(plan.horizon) if plan.rank[k] > 0]
    t = next((k for k in stages if np.any(plan.affine_map(k).k != 0)), stages[0])
    layer = ADRLayer(plan)
    x, a = torch.from_numpy(X), torch.from_numpy(A)
    jac = getattr(torch.func, transform)
    amap = plan.affine_map(t)
    ja = jac(lambda aa: layer(t, x, aa))(a)  # (8, nu, 8, nu): M_t on the diagonal blocks
    jx = jac(lambda xx: layer(t, xx, a))(x)
    eye = np.eye(len(A))
    np.testing.assert_allclose(ja.numpy(), np.einsum("ij,kl->ikjl", eye, amap.M), atol=1e-14)
    np.testing.assert_allclose(jx.numpy(), np.einsum("ij,kl->ikjl", eye, amap.K), atol=1e-14)
    kept = [v for stages_ in layer._bias.values() for g in stages_.groups for v in g]
    assert not any(_wrapped(v) for v in kept)
    for other in (copy.deepcopy(layer), pickle.loads(pickle.dumps(layer))):
        np.testing.assert_allclose(
            other(t, x, a).numpy(), _reference(plan, [t] * len(A), X, A), atol=1e-12
        )


def test_batched_gradients_give_each_vector_times_m(plan, per_row):
    """`torch.autograd.grad(..., is_grads_batched=True)` (what `jacobian(vectorize=True)` and
    `gradcheck(check_batched_grad=True)` use): each batch of the gradient is `G_i M_t`, on the
    numpy path too (its batched gradients have no storage)."""
    X, A = _batch(plan, 6, seed=12)
    layer = ADRLayer(plan)
    t = next(k for k in range(plan.horizon) if plan.rank[k] > 0)
    M = plan.affine_map(t).M
    G = torch.randn(3, 6, plan.nu, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    for times in (t, torch.tensor([t, 0, t, plan.horizon, t, t + 1])):
        a = torch.from_numpy(A).requires_grad_(True)
        out = layer(times, torch.from_numpy(X), a)
        (got,) = torch.autograd.grad(out, a, G, is_grads_batched=True)
        ms = [plan.affine_map(int(s)).M for s in torch.as_tensor(times).expand(6).tolist()]
        want = np.stack(
            [np.stack([g @ m for g, m in zip(Gi, ms, strict=True)]) for Gi in G.numpy()]
        )
        np.testing.assert_allclose(got.numpy(), want, atol=1e-13)
        if isinstance(times, int):
            np.testing.assert_allclose(got.numpy(), G.numpy() @ M, atol=1e-13)


def test_where_every_row_passes_the_gradient_in_the_state_is_zero_on_every_path(plan, per_row):
    """d/dx = K_t = 0 where the plan passes: a zero gradient, whatever the path (a shared
    time, a time per row, `offset`), never autograd's "not used in the graph"."""
    X, A = _batch(plan, 5, seed=13)
    layer = ADRLayer(plan)
    rank0 = [k for k in range(plan.horizon) if plan.rank[k] == 0]
    passing = [*rank0[:1], plan.horizon + 3, -1]
    for times in [*passing, torch.full((5,), passing[0])]:
        for a_grad in (False, True):
            x = torch.from_numpy(X).requires_grad_(True)
            a = torch.from_numpy(A).requires_grad_(a_grad)
            out = layer(times, x, a)
            assert out.requires_grad and torch.equal(out.detach(), a.detach())
            grads = torch.autograd.grad(out.sum(), [x, a] if a_grad else [x])
            assert torch.equal(grads[0], torch.zeros_like(x))
            if a_grad:
                assert torch.equal(grads[1], torch.ones_like(a))
        x = torch.from_numpy(X).requires_grad_(True)
        (gx,) = torch.autograd.grad(layer.offset(times, x).sum(), x)
        assert torch.equal(gx, torch.zeros_like(x))


def test_entries_beyond_a_narrow_layer_dtype_are_refused_with_the_range(plan):
    layer = ADRLayer(plan, dtype=torch.float16)
    X, A = _batch(plan, 3)
    X[1, 0] = 1e5  # finite in float64, inf in float16
    with pytest.raises(
        DimensionError,
        match=r"x: expected entries within the range of the "
        r"layer's dtype torch.float16 \(\|value\| <= 65504\), found 100000",
    ):
        layer(0, torch.from_numpy(X), torch.from_numpy(A))
    X[1, 0] = np.inf  # non-finite input: the finiteness message
    with pytest.raises(DimensionError, match="x: expected finite entries"):
        layer(0, torch.from_numpy(X), torch.from_numpy(A))
