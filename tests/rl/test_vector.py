"""The vector safety wrappers execute, env by env, what the single-env ADRSafetyWrapper executes.

The oracle of every comparison is a vector env of single-wrapped envs (gymnasium's
`SyncVectorEnv`, SB3's `DummyVecEnv` of `ADRSafetyWrapper`s), driven with the same seeds and
actions: same statuses, same info values, the same executed actions (to round-off: a batched
matrix product sums in another order than a mat-vec).
"""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import adrctl.rl
from adrctl.errors import (
    ConfigError,
    ConstraintMissWarning,
    DimensionError,
    ModelError,
    ResetNeededError,
    SolverError,
    WrapperOrderError,
)
from adrctl.models.linear import LinearConstraints
from adrctl.rl import ADRSafetyWrapper, ADRVectorSafetyWrapper
from adrctl.rl.sb3 import ADRVecEnvWrapper
from adrctl.solvers import SafetyLayer
from adrctl.solvers.action_sets import Box

TASKS = ("adrctl/KeepStraight-v0", "adrctl/IntermediateStation-v0")
BOUNDS = {"bounded": (0.0, 1.0), "unbounded": None}
N = 5  # >= 4: groups of fewer rows run `correct` per row, here the batched path runs too
STEPS = 60  # more than two 26-step episodes: covers the autoresets


def _maker(env_id: str, bounds: Any, single: bool, **kwargs: Any) -> Any:
    def make() -> gym.Env[Any, Any]:
        import adrctl.rl  # a spawned worker must register the environments itself

        del adrctl
        env = gym.make(env_id, action_bounds=bounds, **kwargs)
        return ADRSafetyWrapper(env) if single else env

    return make


def _actions(rng: np.random.Generator, bounds: Any, n: int = N) -> np.ndarray:
    if bounds is None:
        return rng.standard_normal((n, 5)).astype(np.float32)
    return rng.uniform(0.0, 1.0, (n, 5)).astype(np.float32)


def _assert_same_step(got: dict[str, Any], want: dict[str, Any], where: str) -> None:
    """The vector wrapper's info arrays against the single-wrapped vector env's."""
    assert list(got["safety_status"]) == list(want["safety_status"]), where
    assert list(got["qp_status"]) == list(want["qp_status"]), where
    for key in ("policy_action", "corrected_action"):
        assert got[key].dtype == np.float64 and got[key].shape == want[key].shape, (key, where)
        scale = 1.0 + np.abs(want[key])
        np.testing.assert_array_less(np.abs(got[key] - want[key]), 1e-12 * scale + 1e-300)
    for key in ("constraint_violation", "violation_to_go", "adr_residual"):
        np.testing.assert_allclose(got[key], want[key], rtol=1e-9, atol=1e-10, err_msg=key)
    for key in ("policy_action", "corrected_action", "safety_status", "violation_to_go"):
        assert got[f"_{key}"].all() and want[f"_{key}"].all(), (key, where)


# ------------------------------------------------------------------ gymnasium vector envs


@pytest.mark.parametrize("mode", ["sync", "async"])
@pytest.mark.parametrize("bounds", BOUNDS.values(), ids=BOUNDS.keys())
@pytest.mark.parametrize("env_id", TASKS)
def test_vector_wrapper_executes_the_single_wrappers_actions_env_by_env(env_id, bounds, mode):
    cls = gym.vector.SyncVectorEnv if mode == "sync" else gym.vector.AsyncVectorEnv
    venv = ADRVectorSafetyWrapper(cls([_maker(env_id, bounds, False) for _ in range(N)]))
    oracle = gym.vector.SyncVectorEnv([_maker(env_id, bounds, True) for _ in range(N)])
    try:
        obs, info = venv.reset(seed=7)
        obs_o, info_o = oracle.reset(seed=7)
        np.testing.assert_array_equal(obs, obs_o)
        assert list(info["safety_status"]) == ["reset"] * N
        np.testing.assert_allclose(info["violation_to_go"], info_o["violation_to_go"], atol=1e-10)
        rng = np.random.default_rng(0)
        statuses = set()
        for step in range(STEPS):
            a = _actions(rng, bounds)
            a_before = a.copy()
            obs, reward, term, trunc, info = venv.step(a)
            obs_o, reward_o, term_o, trunc_o, info_o = oracle.step(a)
            np.testing.assert_array_equal(a, a_before)  # the caller's actions are untouched
            np.testing.assert_allclose(obs, obs_o, rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(reward, reward_o, rtol=1e-9, atol=1e-9)
            np.testing.assert_array_equal(term | trunc, term_o | trunc_o)
            _assert_same_step(info, info_o, f"step {step}")
            statuses |= set(info["safety_status"])
        # The right paths ran: the autoreset steps, and the task's correction.
        assert "reset" in statuses
        assert statuses & ({"lookahead"} if bounds else {"exact"})
    finally:
        venv.close()
        oracle.close()


def test_equal_constraints_share_one_layer_and_a_new_station_per_env_gets_its_own():
    keep = ADRVectorSafetyWrapper(
        gym.vector.SyncVectorEnv([_maker(TASKS[0], None, False) for _ in range(4)])
    )
    keep.reset(seed=0)
    assert len({id(layer) for layer in keep.safety.layers}) == 1
    station = ADRVectorSafetyWrapper(
        gym.vector.SyncVectorEnv([_maker(TASKS[1], None, False) for _ in range(4)])
    )
    station.reset(seed=0)
    assert len({id(layer) for layer in station.safety.layers}) == 4  # one goal per env
    # ... but one set of matrices (the goal is an offset): their plans were retargeted.
    assert len({id(layer.plan.matrices) for layer in station.safety.layers}) == 1


@pytest.mark.parametrize("lookahead", [True, False], ids=["lookahead", "one-step"])
@pytest.mark.parametrize("bounded", [True, False], ids=["bounded", "unbounded"])
def test_correct_rows_of_layers_with_other_offsets_is_each_layers_correct(bounded, lookahead):
    box = Box(np.zeros(5), np.ones(5)) if bounded else None
    first: SafetyLayer | None = None
    layers = []
    env = gym.make(TASKS[1]).unwrapped
    for seed in range(6):  # six goals: six offsets, one set of matrices (and dynamics object)
        env.reset(seed=seed)
        layer = SafetyLayer(env.dynamics, env.constraints, box, lookahead=lookahead, reuse=first)
        first = first or layer
        layers.append(layer)
    assert len({id(layer.plan.matrices) for layer in layers}) == 1
    assert len({np.concatenate(layer.plan.n1).tobytes() for layer in layers}) == 6
    rng = np.random.default_rng(5)
    seen = set()
    for t in range(-1, 28):
        X = rng.standard_normal((6, 4))
        X[0] *= 1e3  # "infeasible" where constraints bite
        A = rng.uniform(-0.5, 1.5, (6, 5))
        got = layers[0].correct_rows(t, X, A, layers)
        for i in range(6):
            want = layers[i].correct(t, X[i], A[i])
            assert got.status[i] == want.status, (t, i)
            np.testing.assert_allclose(
                got.actions[i], want.action, rtol=1e-12, atol=1e-12 * (1 + np.abs(X[i]).max())
            )
            assert got.violation[i] == pytest.approx(want.violation, rel=1e-9, abs=1e-12)
            assert got.violation_to_go[i] == pytest.approx(
                want.violation_to_go, rel=1e-9, abs=1e-12
            )
            seen.add(want.status)
    assert "infeasible" in seen
    assert seen & ({"lookahead", "inside", "projected"} if bounded else {"exact"})
    env = gym.make(TASKS[1]).unwrapped
    env.reset(seed=0)
    other = SafetyLayer(env.dynamics, env.constraints, box, lookahead=lookahead)  # own matrices
    with pytest.raises(ConfigError, match="layers"):
        layers[0].correct_rows(12, X[:2], A[:2], [layers[1], other])
    with pytest.raises(DimensionError, match="layers"):
        layers[0].correct_rows(12, X[:2], A[:2], layers[:1])


def test_envs_at_different_times_and_with_posted_constraints_match_the_single_wrapper():
    """DISABLED autoreset: env 1 restarts mid-episode (its own t), env 0 gets a sudden
    constraint (its own layer); the groups still execute the single wrapper's actions."""
    env_id, bounds = TASKS[0], None
    kwargs = {"autoreset_mode": gym.vector.AutoresetMode.DISABLED}
    n = 6  # env 0: its own constraints; env 1: its own time; envs 2-5: one batched group
    venv = ADRVectorSafetyWrapper(
        gym.vector.SyncVectorEnv([_maker(env_id, bounds, False) for _ in range(n)], **kwargs)
    )
    oracle = gym.vector.SyncVectorEnv([_maker(env_id, bounds, True) for _ in range(n)], **kwargs)
    venv.reset(seed=3)
    oracle.reset(seed=3)
    rng = np.random.default_rng(1)
    # "vx = 0.2 at every remaining step", posted at t = 4 in env 0 of both.
    rows = LinearConstraints(
        [np.array([[0.0, 0.0, 1.0, 0.0]])] * 10,
        [np.zeros((1, 5))] * 10,
        [np.array([-0.2])] * 10,
        nx=4,
        nu=5,
    )
    for step in range(20):
        if step == 4:
            venv.unwrapped.envs[0].unwrapped.post_constraints(rows, t0=5)
            oracle.envs[0].unwrapped.post_constraints(rows, t0=5)
        if step == 6:
            mask = np.array([False, True, False, False, False, False])
            _, info = venv.reset(options={"reset_mask": mask.copy()})
            _, info_o = oracle.reset(options={"reset_mask": mask.copy()})
            assert list(info["_safety_status"]) == list(mask)
            assert info["safety_status"][1] == info_o["safety_status"][1] == "reset"
        a = _actions(rng, bounds, n)
        _, _, _, _, info = venv.step(a)
        _, _, _, _, info_o = oracle.step(a)
        _assert_same_step(info, info_o, f"step {step}")
        if step >= 7:
            assert len(set(venv.safety.T.tolist())) == 2  # env 1 runs behind the others
        if 4 <= step <= 13:  # x_5 ... x_14: the posted constraint holds in env 0
            assert abs(venv.unwrapped.envs[0].unwrapped.state[2] - 0.2) < 1e-10
    layers = venv.safety.layers
    assert layers[0] is not layers[2] and all(layers[i] is layers[2] for i in range(1, n))


def test_the_action_after_an_episode_end_is_not_corrected_and_reports_the_reset():
    venv = ADRVectorSafetyWrapper(
        gym.vector.SyncVectorEnv([_maker(TASKS[1], None, False) for _ in range(2)])
    )
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(26):
        _, _, _, trunc, _ = venv.step(_actions(rng, None, 2))
    assert trunc.all()
    steps, env_steps = venv.safety.steps, venv.safety.env_steps
    a = np.full((2, 5), 7.0, np.float32)
    _, _, _, _, info = venv.step(a)
    assert list(info["safety_status"]) == ["reset", "reset"]
    np.testing.assert_array_equal(info["policy_action"], 0.0)
    np.testing.assert_array_equal(info["corrected_action"], 0.0)
    base = [e.unwrapped for e in venv.unwrapped.envs]
    assert [b.t for b in base] == [0, 0]
    for i, b in enumerate(base):  # the reset info's violation_to_go is the new plan's
        layer = venv.safety.layers[i]
        assert layer.t0 == 0
        assert info["violation_to_go"][i] == layer.violation_to_go(0, b.state)
    assert (venv.safety.steps, venv.safety.env_steps) == (steps + 1, env_steps)  # not counted
    _, _, _, _, info = venv.step(_actions(rng, None, 2))
    assert set(info["safety_status"]) <= {"exact", "pass"}


def test_float32_actions_are_cast_and_float64_actions_sent_to_the_envs():
    venv = ADRVectorSafetyWrapper(
        gym.vector.SyncVectorEnv([_maker(TASKS[0], None, False) for _ in range(2)])
    )
    venv.reset(seed=0)
    seen: list[np.ndarray] = []
    inner = venv.unwrapped.envs[0].unwrapped
    original = inner.step

    def spy(action: Any) -> Any:
        seen.append(action)
        return original(action)

    inner.step = spy  # type: ignore[method-assign]
    a = np.random.default_rng(0).standard_normal((2, 5)).astype(np.float32)
    _, _, _, _, info = venv.step(a)
    assert seen[0].dtype == np.float64
    np.testing.assert_array_equal(seen[0], info["corrected_action"][0])
    np.testing.assert_array_equal(info["policy_action"], a.astype(np.float64))


def test_missed_constraints_warn_once_per_episode_and_env():
    venv = ADRVectorSafetyWrapper(
        gym.vector.SyncVectorEnv(
            [_maker(TASKS[1], (0.0, 0.01), False) for _ in range(2)]  # station out of reach
        )
    )
    venv.reset(seed=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(12):
            venv.step(np.zeros((2, 5), np.float32))
    missed = [w for w in caught if issubclass(w.category, ConstraintMissWarning)]
    assert len(missed) == 2
    assert {"env 0" in str(w.message) for w in missed} == {True, False}
    quiet = ADRVectorSafetyWrapper(
        gym.vector.SyncVectorEnv([_maker(TASKS[1], (0.0, 0.01), False) for _ in range(2)]),
        warn_on_miss=False,
    )
    quiet.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConstraintMissWarning)
        for _ in range(12):
            _, _, _, _, info = quiet.step(np.zeros((2, 5), np.float32))
    assert "infeasible" in set(info["safety_status"])  # reported, not warned


# ------------------------------------------------------------------ SB3 VecEnvs


@pytest.mark.parametrize("cls", [DummyVecEnv, SubprocVecEnv], ids=["dummy", "subproc"])
@pytest.mark.parametrize("bounds", BOUNDS.values(), ids=BOUNDS.keys())
@pytest.mark.parametrize("env_id", TASKS)
def test_sb3_wrapper_executes_the_single_wrappers_actions_env_by_env(env_id, bounds, cls):
    makers = [_maker(env_id, bounds, False) for _ in range(N)]
    inner = cls(makers, start_method="fork") if cls is SubprocVecEnv else cls(makers)
    venv = ADRVecEnvWrapper(inner)
    oracle = DummyVecEnv([_maker(env_id, bounds, True) for _ in range(N)])
    try:
        venv.seed(5)
        oracle.seed(5)
        np.testing.assert_array_equal(venv.reset(), oracle.reset())
        for i in range(N):
            assert venv.reset_infos[i]["safety_status"] == "reset"
            assert venv.reset_infos[i]["violation_to_go"] == pytest.approx(
                oracle.reset_infos[i]["violation_to_go"], abs=1e-10
            )
        rng = np.random.default_rng(2)
        statuses = set()
        for step in range(STEPS):
            a = _actions(rng, bounds)
            obs, reward, done, infos = venv.step(a)
            obs_o, reward_o, done_o, infos_o = oracle.step(a)
            np.testing.assert_allclose(obs, obs_o, rtol=1e-6, atol=1e-6)
            # DummyVecEnv keeps rewards in float32, SubprocVecEnv in float64.
            np.testing.assert_allclose(reward, reward_o, rtol=1e-6, atol=1e-6)
            np.testing.assert_array_equal(done, done_o)
            for i in range(N):
                got, want = infos[i], infos_o[i]
                where = f"step {step}, env {i}"
                assert got["safety_status"] == want["safety_status"], where
                assert got["qp_status"] == want["qp_status"], where
                for key in ("policy_action", "corrected_action"):
                    np.testing.assert_allclose(got[key], want[key], rtol=1e-12, atol=1e-12)
                for key in ("constraint_violation", "violation_to_go", "adr_residual"):
                    assert got[key] == pytest.approx(want[key], rel=1e-9, abs=1e-10), where
                statuses.add(got["safety_status"])
                if done[i]:
                    assert venv.reset_infos[i]["safety_status"] == "reset"
                    assert venv.reset_infos[i]["violation_to_go"] == pytest.approx(
                        oracle.reset_infos[i]["violation_to_go"], abs=1e-10
                    )
        assert statuses & ({"lookahead"} if bounds else {"exact"})
    finally:
        venv.close()
        oracle.close()


# ------------------------------------------------------------------ SafetyLayer.correct_rows


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # the 1e300 row
@pytest.mark.parametrize("lookahead", [True, False], ids=["lookahead", "one-step"])
@pytest.mark.parametrize("bounded", [True, False], ids=["bounded", "unbounded"])
@pytest.mark.parametrize("env_id", TASKS)
def test_correct_rows_is_correct_row_by_row(env_id, bounded, lookahead):
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    box = Box(np.zeros(5), np.ones(5)) if bounded else None
    layer = SafetyLayer(env.dynamics, env.constraints, box, lookahead=lookahead)
    rng = np.random.default_rng(4)
    seen = set()
    for t in range(-1, 28):
        X = rng.standard_normal((6, 4))
        X[0] *= 1e3  # far from any feasible state: "infeasible" where constraints bite
        A = rng.uniform(-0.5, 1.5, (6, 5))
        A[1] = 0.5  # inside the box
        if bounded:  # huge actions come near the box first, as in `correct`
            A[2] = [1e300, -1e300, 0.5, 2e6, -1e8]
        got = layer.correct_rows(t, X, A)
        for i in range(6):
            want = layer.correct(t, X[i], A[i])
            assert got.status[i] == want.status, (t, i)
            np.testing.assert_allclose(
                got.actions[i], want.action, rtol=1e-12, atol=1e-12 * (1 + np.abs(X[i]).max())
            )
            assert got.violation[i] == pytest.approx(want.violation, rel=1e-9, abs=1e-12)
            assert got.violation_to_go[i] == pytest.approx(
                want.violation_to_go, rel=1e-9, abs=1e-12
            )
            if i in got.corrections:  # rows that ran `correct` are exactly its result
                np.testing.assert_array_equal(got.actions[i], want.action)
            seen.add(want.status)
    assert "infeasible" in seen
    expected = {"lookahead"} if lookahead else {"inside", "projected"}
    assert seen & (expected if bounded else {"exact"})


@pytest.mark.parametrize("bounds", BOUNDS.values(), ids=BOUNDS.keys())
def test_the_one_group_path_and_the_grouped_path_agree_row_by_row(bounds):
    """All envs at one t with one layer take one `correct_rows`; with env 0 left out the
    others go through the grouping. Same state, same actions: the same rows."""
    n = 6
    venv = ADRVectorSafetyWrapper(
        gym.vector.SyncVectorEnv([_maker(TASKS[0], bounds, False) for _ in range(n)])
    )
    venv.reset(seed=5)
    safety = venv.safety
    rng = np.random.default_rng(2)
    rest = np.ones(n, dtype=bool)
    rest[0] = False
    for step in range(12):  # the constrained stages 0..5 and free ones
        a = _actions(rng, bounds, n)
        one = safety.correct(a)
        grouped = safety.correct(a, rest)
        assert list(grouped.status[1:]) == list(one.status[1:]), step
        assert list(grouped.qp_status[1:]) == list(one.qp_status[1:]), step
        assert grouped.status[0] == "reset" and not grouped.active[0]
        scale = 1.0 + np.abs(one.corrected_action[1:])
        np.testing.assert_array_less(
            np.abs(grouped.corrected_action[1:] - one.corrected_action[1:]), 1e-12 * scale
        )
        np.testing.assert_allclose(grouped.violation[1:], one.violation[1:], atol=1e-12)
        np.testing.assert_allclose(grouped.violation_to_go[1:], one.violation_to_go[1:], atol=1e-12)
        venv.step(a)
    venv.close()


def test_a_constraint_posted_to_every_env_is_read_on_the_one_group_path():
    """A sudden constraint in all envs at once (every `constraints_version` changes, all
    envs still share one layer and one t) gives the single wrapper's actions."""
    n = 5
    venv = ADRVectorSafetyWrapper(
        gym.vector.SyncVectorEnv([_maker(TASKS[0], None, False) for _ in range(n)])
    )
    oracle = gym.vector.SyncVectorEnv([_maker(TASKS[0], None, True) for _ in range(n)])
    venv.reset(seed=11)
    oracle.reset(seed=11)
    rows = LinearConstraints(
        [np.array([[0.0, 0.0, 1.0, 0.0]])] * 6, [np.zeros((1, 5))] * 6, [np.array([-0.3])] * 6
    )
    rng = np.random.default_rng(3)
    for step in range(14):
        if step == 7:
            for sub, sub_o in zip(venv.unwrapped.envs, oracle.envs, strict=True):
                sub.unwrapped.post_constraints(rows, t0=8)
                sub_o.unwrapped.post_constraints(rows, t0=8)
        a = _actions(rng, None, n)
        _, _, _, _, info = venv.step(a)
        _, _, _, _, info_o = oracle.step(a)
        _assert_same_step(info, info_o, f"step {step}")
        layers = venv.safety.layers
        assert all(layer is layers[0] for layer in layers)  # one layer: the one-group path
        if 7 <= step <= 12:  # x_8 ... x_13: vx = 0.3 in every env
            vx = [sub.unwrapped.state[2] for sub in venv.unwrapped.envs]
            np.testing.assert_allclose(vx, 0.3, atol=1e-10)
    assert layers[0].t0 == 7  # planned again from the step the constraint was posted at
    venv.close()
    oracle.close()


def test_info_arrays_of_a_step_are_not_changed_by_the_next_step():
    """Every value array in `info` is new at each step; the `_key` masks are shared, all True
    and read-only (so nothing written to them can leak into the next step)."""
    venv = ADRVectorSafetyWrapper(
        gym.vector.SyncVectorEnv([_maker(TASKS[0], None, False) for _ in range(4)])
    )
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    _, _, _, _, first = venv.step(_actions(rng, None, 4))
    kept = {key: value.copy() for key, value in first.items() if key != "reward_terms"}
    for _ in range(3):
        _, _, _, _, info = venv.step(_actions(rng, None, 4))
        for key in ("policy_action", "corrected_action", "violation_to_go", "adr_residual"):
            assert info[key] is not first[key]
    for key, value in kept.items():
        np.testing.assert_array_equal(first[key], value, err_msg=key)
    mask = first["_corrected_action"]
    assert mask.all() and not mask.flags.writeable
    venv.close()


def test_states_of_the_wrong_size_raise_a_dimension_error_naming_the_sub_env():
    """States of 5 and 3 entries (8 = 2 x 4 in all) are not two states of 4."""
    venv = ADRVectorSafetyWrapper(
        gym.vector.SyncVectorEnv([_maker(TASKS[0], None, False) for _ in range(2)])
    )
    venv.reset(seed=0)
    base = [sub.unwrapped for sub in venv.unwrapped.envs]
    base[0].state, base[1].state = np.zeros(5), np.zeros(3)
    with pytest.raises(
        DimensionError,
        match=r"env: sub-env 0: state: expected a real array "
        r"of shape \(4,\), got shape \(5,\)",
    ):
        venv.step(np.zeros((2, 5), np.float32))
    base[0].state = np.zeros(4)
    with pytest.raises(DimensionError, match=r"sub-env 1: state: .* got shape \(3,\)"):
        venv.step(np.zeros((2, 5), np.float32))
    base[1].state = np.array(["a", "b", "c", "d"])
    with pytest.raises(DimensionError, match=r"sub-env 1: state: .* got dtype <U1"):
        venv.step(np.zeros((2, 5), np.float32))
    base[1].state = None
    with pytest.raises(DimensionError, match=r"sub-env 1: state: .* got NoneType"):
        venv.step(np.zeros((2, 5), np.float32))
    venv.close()


@pytest.mark.parametrize("lookahead", [True, False], ids=["lookahead", "one-step"])
@pytest.mark.parametrize("bounded", [True, False], ids=["bounded", "unbounded"])
@pytest.mark.parametrize("env_id", TASKS)
def test_violation_to_go_rows_is_violation_to_go_row_by_row(env_id, bounded, lookahead):
    env = gym.make(env_id).unwrapped
    env.reset(seed=1)
    box = Box(np.zeros(5), np.ones(5)) if bounded else None
    layer = SafetyLayer(env.dynamics, env.constraints, box, lookahead=lookahead)
    rng = np.random.default_rng(6)
    for t in range(-1, 28):
        X = rng.standard_normal((5, 4))
        got = layer.violation_to_go_rows(t, X)
        assert got.shape == (5,) and got.dtype == np.float64
        want = [layer.violation_to_go(t, x) for x in X]
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    with pytest.raises(DimensionError, match=r"X: expected shape"):
        layer.violation_to_go_rows(0, np.zeros((2, 3)))


def test_correct_rows_checks_its_inputs():
    env = gym.make(TASKS[0]).unwrapped
    env.reset(seed=0)
    layer = SafetyLayer(env.dynamics, env.constraints)
    with pytest.raises(DimensionError, match=r"X: expected shape"):
        layer.correct_rows(0, np.zeros((2, 3)), np.zeros((2, 5)))
    with pytest.raises(DimensionError, match=r"A: expected"):
        layer.correct_rows(0, np.zeros((2, 4)), np.zeros((3, 5)))
    with pytest.raises(DimensionError, match=r"A: expected finite"):
        layer.correct_rows(0, np.zeros((1, 4)), np.full((1, 5), np.nan))


@pytest.mark.filterwarnings("ignore::adrctl.errors.ConstraintMissWarning")  # the (0, 0.05) box
@pytest.mark.parametrize(
    ("env_id", "bounds", "mode"),
    [
        (TASKS[0], None, "sync"),
        (TASKS[1], (0.0, 1.0), "sync"),
        (TASKS[1], (0.0, 0.05), "sync"),  # out of reach: violation_to_go > 0 at the resets
        (TASKS[1], None, "async"),
    ],
)
def test_same_step_autoreset_gives_the_single_wrappers_final_and_reset_info(env_id, bounds, mode):
    """SAME_STEP: the ended envs reset inside step; their final step's keys go to
    `final_info`, their reset keys to the top level, as with a single wrapper in each env."""
    cls = gym.vector.SyncVectorEnv if mode == "sync" else gym.vector.AsyncVectorEnv
    same = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}
    limits = [None, 17, 11, 23, 9]  # time limits end the episodes at different steps
    venv = ADRVectorSafetyWrapper(
        cls([_maker(env_id, bounds, False, max_episode_steps=k) for k in limits], **same)
    )
    oracle = gym.vector.SyncVectorEnv(
        [_maker(env_id, bounds, True, max_episode_steps=k) for k in limits], **same
    )
    try:
        venv.reset(seed=3)
        oracle.reset(seed=3)
        rng = np.random.default_rng(1)
        ended_steps = mixed = 0
        for step in range(STEPS):
            a = _actions(rng, bounds)
            obs, reward, term, trunc, info = venv.step(a)
            obs_o, reward_o, term_o, trunc_o, info_o = oracle.step(a)
            np.testing.assert_allclose(obs, obs_o, rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(reward, reward_o, rtol=1e-9, atol=1e-9)
            ended = term | trunc
            np.testing.assert_array_equal(ended, term_o | trunc_o)
            _assert_same_step(info, info_o, f"step {step}")
            if ended.any():
                ended_steps += 1
                mixed += not ended.all()
                rows = np.flatnonzero(ended)
                assert set(info["safety_status"][rows]) == {"reset"}
                assert not info["corrected_action"][rows].any()
                final, final_o = info["final_info"], info_o["final_info"]
                for key in ("safety_status", "qp_status"):
                    assert list(final[key][rows]) == list(final_o[key][rows]), (key, step)
                    np.testing.assert_array_equal(final[f"_{key}"], ended)
                for key in ("policy_action", "corrected_action", "constraint_violation",
                            "violation_to_go", "adr_residual"):  # fmt: skip
                    np.testing.assert_allclose(
                        final[key][rows], final_o[key][rows], rtol=1e-9, atol=1e-10,
                        err_msg=f"final_info {key}, step {step}",
                    )  # fmt: skip
                assert "reset" not in set(final["safety_status"][rows])
            else:
                assert "reset" not in set(info["safety_status"])
        assert ended_steps >= 5 and mixed >= 5  # envs ending while others run
    finally:
        venv.close()
        oracle.close()


# ------------------------------------------------------------------ errors


def test_bad_vector_envs_and_options_raise_typed_errors():
    sync = gym.vector.SyncVectorEnv([_maker(TASKS[0], None, False)] * 2)
    with pytest.raises(ModelError, match="expected a gymnasium VectorEnv"):
        ADRVectorSafetyWrapper(gym.make(TASKS[0]))  # type: ignore[arg-type]
    with pytest.raises(ModelError, match="expected an SB3 VecEnv"):
        ADRVecEnvWrapper(sync)  # type: ignore[arg-type]
    with pytest.raises(WrapperOrderError, match="ClipAction"):
        ADRVectorSafetyWrapper(gym.wrappers.vector.ClipAction(sync))
    clipped = gym.vector.SyncVectorEnv([lambda: gym.wrappers.ClipAction(gym.make(TASKS[0]))] * 2)
    with pytest.raises(WrapperOrderError, match="ClipAction"):
        ADRVectorSafetyWrapper(clipped)
    twice = gym.vector.SyncVectorEnv([_maker(TASKS[0], None, True)] * 2)
    with pytest.raises(ConfigError, match="env: sub-env 0: expected no ADRSafetyWrapper"):
        ADRVectorSafetyWrapper(twice)
    with pytest.raises(ConfigError, match="venv: sub-env 0: expected no ADRSafetyWrapper"):
        ADRVecEnvWrapper(DummyVecEnv([_maker(TASKS[0], None, True)] * 2))
    plain = gym.vector.SyncVectorEnv([lambda: gym.make("Pendulum-v1")] * 2)
    with pytest.raises(ModelError, match="dynamics, constraints, state, t"):
        ADRVectorSafetyWrapper(plain)
    with pytest.raises(ConfigError, match="on_failure"):
        ADRVectorSafetyWrapper(sync, on_failure="ignore")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="spread"):
        ADRVectorSafetyWrapper(sync, spread=-1.0)
    with pytest.raises(ConfigError, match="warn_on_miss"):
        ADRVectorSafetyWrapper(sync, warn_on_miss="no")  # type: ignore[arg-type]
    venv = ADRVectorSafetyWrapper(sync)
    with pytest.raises(ResetNeededError, match="reset"):
        venv.step(np.zeros((2, 5), np.float32))
    venv.reset(seed=0)
    with pytest.raises(DimensionError, match=r"actions: expected shape \(2, 5\)"):
        venv.step(np.zeros((3, 5), np.float32))
    with pytest.raises(DimensionError, match="actions: expected finite"):
        venv.step(np.full((2, 5), np.nan, np.float32))


@pytest.mark.parametrize("kind", ["async", "subproc"])
def test_remote_envs_without_model_data_are_rejected_and_stay_usable(kind):
    makers = [lambda: gym.make("Pendulum-v1")] * 2
    if kind == "async":
        venv: Any = gym.vector.AsyncVectorEnv(makers)
        with pytest.raises(ModelError, match="dynamics, constraints, state, t"):
            ADRVectorSafetyWrapper(venv)
        venv.reset(seed=0)  # the workers are still alive
    else:
        venv = SubprocVecEnv(makers, start_method="fork")
        with pytest.raises(ModelError, match="dynamics, constraints, state, t"):
            ADRVecEnvWrapper(venv)
        venv.reset()
    venv.close()


def test_exported_names():
    assert adrctl.rl.ADRVectorSafetyWrapper is ADRVectorSafetyWrapper
    assert "ADRVectorSafetyWrapper" in adrctl.rl.__all__


@pytest.mark.parametrize("on_failure", ["raise", "unbounded"])
def test_a_failed_qp_raises_or_executes_the_single_wrappers_fallback(on_failure):
    # osqp stopped after one iteration cannot solve level 1 at the station's last move.
    options = {
        "lookahead": False,
        "solver": "osqp",
        "fallback": (),
        "solver_options": {"osqp": {"max_iter": 1}},
        "on_failure": on_failure,
    }
    start = {"agent": [-1.0, -1.0], "goal": [1.0, 1.0]}

    def make() -> gym.Env[Any, Any]:
        return adrctl.rl.IntermediateStationEnv()

    venv = ADRVectorSafetyWrapper(gym.vector.SyncVectorEnv([make] * 2), **options)
    oracle = gym.vector.SyncVectorEnv([lambda: ADRSafetyWrapper(make(), **options)] * 2)
    venv.reset(seed=0, options=start)
    oracle.reset(seed=0, options=start)
    a = np.full((2, 5), 0.5, dtype=np.float32)
    for _ in range(11):
        _, _, _, _, info = venv.step(a)
        _assert_same_step(info, oracle.step(a)[4], "before the failure")
    if on_failure == "raise":
        with pytest.raises(SolverError, match="level 1"):
            venv.step(a)
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConstraintMissWarning)
        _, _, _, _, info = venv.step(a)
        _assert_same_step(info, oracle.step(a)[4], "the failed step")
    assert list(info["qp_status"]) == ["failed", "failed"]
    assert info["corrected_action"].max() > 1.0  # ADR's unbounded action, outside the box


# ------------------------------------------------------------------ sub-env chains and model data


def _shifted() -> gym.Env[Any, Any]:
    """KeepStraight behind an action wrapper that moves every action (re-breaks constraints)."""
    import adrctl.rl

    del adrctl
    env = gym.make(TASKS[0], action_bounds=None)
    shift = np.array([0.0, 0.0, 0.0, 0.3, 0.0])
    return gym.wrappers.TransformAction(env, lambda a: a + shift, env.action_space)


class _Clock(gym.Wrapper):
    """A logging wrapper with its own `t` (elapsed seconds), which `get_attr` finds first."""

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        super().__init__(env)
        self.t = 0.0

    def step(self, action: Any) -> Any:
        self.t += 0.1
        return self.env.step(action)


def _clocked() -> gym.Env[Any, Any]:
    import adrctl.rl

    del adrctl
    return _Clock(gym.make(TASKS[1], action_bounds=None))


def _remote(kind: str, makers: list[Any]) -> Any:
    """A vector env of `makers` of the given kind (the SB3 ones wrapped as the user would)."""
    from stable_baselines3.common.vec_env import VecNormalize

    if kind == "gym-async":
        return gym.vector.AsyncVectorEnv(makers)
    if kind == "sb3-normalized-dummy":
        return VecNormalize(DummyVecEnv(makers))
    if kind == "sb3-subproc":
        return SubprocVecEnv(makers, start_method="fork")
    return VecNormalize(SubprocVecEnv(makers, start_method="fork"))


KINDS = ("gym-async", "sb3-normalized-dummy", "sb3-subproc", "sb3-normalized-subproc")


def _wrap(venv: Any) -> Any:
    if isinstance(venv, gym.vector.VectorEnv):
        return ADRVectorSafetyWrapper(venv)
    return ADRVecEnvWrapper(venv)


#: (maker, error, message) of sub-env chains refused, by the kinds of vector env that refuse
#: them. Before, an action wrapper was only found in a plain SyncVectorEnv or DummyVecEnv
#: (the others corrected actions that the sub-envs then moved: an env-measured violation of
#: 0.15 at "exact"); and get_attr returned the first `t` of the chain, the Clock's 2.5 s
#: instead of step 25, so the station's constraint "passed" with a violation of 1.18.
REFUSED = [
    (kind, _shifted, WrapperOrderError, r"TransformAction|action wrapper") for kind in KINDS
] + [
    (kind, _clocked, ModelError, r"sub-env 0 is read through get_attr, and .*`t`")
    for kind in KINDS
    if kind != "sb3-normalized-dummy"  # read in-process on `unwrapped`: nothing is hidden
]


@pytest.mark.parametrize(("kind", "maker", "error", "match"), REFUSED)
def test_sub_env_chains_that_would_break_the_correction_are_refused(kind, maker, error, match):
    venv = _remote(kind, [maker] * 2)
    try:
        with pytest.raises(error, match=match):
            _wrap(venv)
    finally:
        venv.close()


@pytest.mark.parametrize("kind", ["gym-sync", "sb3-normalized-dummy"])
def test_in_process_envs_are_read_on_unwrapped_so_a_clock_wrapper_changes_nothing(kind):
    from stable_baselines3.common.vec_env import VecNormalize

    rng = np.random.default_rng(0)
    actions = [rng.standard_normal((2, 5)).astype(np.float32) for _ in range(26)]
    if kind == "gym-sync":
        venv: Any = ADRVectorSafetyWrapper(gym.vector.SyncVectorEnv([_clocked] * 2))
        venv.reset(seed=0)
        infos = [venv.step(a)[4] for a in actions]
        violation = [info["constraint_violation"] for info in infos]
        status = [list(info["safety_status"]) for info in infos]
    else:
        venv = ADRVecEnvWrapper(VecNormalize(DummyVecEnv([_clocked] * 2)))
        venv.reset()
        steps = [venv.step(a)[3] for a in actions]
        violation = [[i["constraint_violation"] for i in infos] for infos in steps]
        status = [[i["safety_status"] for i in infos] for infos in steps]
    venv.close()
    # the station's constraints are planned (statuses "exact", not "pass") and met, as
    # measured by the envs themselves
    assert sum(s.count("exact") for s in status) >= 2
    assert float(np.max(violation)) < 1e-9


def test_an_env_without_constraints_version_leaves_version_tracking_on_for_the_others():
    # one such env switched the tracking off for all: a constraint posted to another env
    # was never planned (its vx ran to 0.96 against 0.2, status "pass")
    class NoVersion(gym.Env):  # a user's linear env with fixed constraints, no version
        def __init__(self) -> None:
            self.inner = gym.make(TASKS[0], action_bounds=None).unwrapped
            self.action_space = self.inner.action_space
            self.observation_space = self.inner.observation_space

        dynamics = property(lambda s: s.inner.dynamics)
        constraints = property(lambda s: s.inner.constraints)
        state = property(lambda s: s.inner.state)
        t = property(lambda s: s.inner.t)

        def reset(self, seed: Any = None, options: Any = None) -> Any:
            return self.inner.reset(seed=seed)

        def step(self, a: Any) -> Any:
            return self.inner.step(a)

    plain = _maker(TASKS[0], None, False)
    venv = ADRVectorSafetyWrapper(gym.vector.SyncVectorEnv([NoVersion, plain]))
    ref = gym.vector.SyncVectorEnv(
        [lambda: ADRSafetyWrapper(NoVersion()), _maker(TASKS[0], None, True)]
    )
    venv.reset(seed=3)
    ref.reset(seed=3)
    vx = LinearConstraints(
        [np.array([[0.0, 0.0, 1.0, 0.0]])] * 10, [np.zeros((1, 5))] * 10, [np.array([-0.2])] * 10,
        nx=4, nu=5,
    )  # fmt: skip
    rng = np.random.default_rng(1)
    for step in range(10):
        if step == 4:  # "vx = 0.2 from t = 5" posted to env 1 of both
            venv.env.unwrapped.envs[1].unwrapped.post_constraints(vx, t0=5)
            ref.envs[1].unwrapped.post_constraints(vx, t0=5)
        a = rng.standard_normal((2, 5))
        got, want = venv.step(a)[4], ref.step(a)[4]
        _assert_same_step(got, want, f"step {step}")
    state = venv.env.unwrapped.envs[1].unwrapped.state
    assert abs(state[2] - 0.2) < 1e-12
    np.testing.assert_allclose(state, ref.envs[1].unwrapped.state, rtol=0, atol=1e-12)


def test_sb3_sub_envs_with_other_action_bounds_are_refused():
    # DummyVecEnv takes them; the wrapper used env 0's bounds for all (env 1 executed 1.0
    # in a Box(0, 0.3))
    venv = DummyVecEnv([_maker(TASKS[1], (0.0, 1.0), False), _maker(TASKS[1], (0.0, 0.3), False)])
    with pytest.raises(ModelError, match=r"sub-env 1 has Box\(0.0, 0.3"):
        ADRVecEnvWrapper(venv)


def test_a_vec_env_wrapper_that_handles_the_actions_is_refused_below_the_wrapper():
    from stable_baselines3.common.vec_env import VecCheckNan, VecEnvWrapper

    class Scale(VecEnvWrapper):
        def step_async(self, actions: np.ndarray) -> None:
            self.venv.step_async(2.0 * actions)

        def reset(self) -> Any:
            return self.venv.reset()

        def step_wait(self) -> Any:
            return self.venv.step_wait()

    base = DummyVecEnv([_maker(TASKS[0], None, False)] * 2)
    with pytest.raises(WrapperOrderError, match="Scale"):
        ADRVecEnvWrapper(Scale(base))
    ADRVecEnvWrapper(VecCheckNan(base)).reset()  # checks the actions, changes none


@pytest.mark.parametrize("value", [3.7, None, 3.0 + 0j, "3"])
def test_a_sub_env_time_that_is_no_integer_is_refused_naming_the_sub_env(value):
    venv = ADRVectorSafetyWrapper(gym.vector.SyncVectorEnv([_maker(TASKS[0], None, False)] * 2))
    venv.reset(seed=0)
    venv.env.unwrapped.envs[1].unwrapped.t = value
    with pytest.raises(DimensionError, match="sub-env 1: t: expected an integer time step"):
        venv.safety.correct(np.zeros((2, 5)))


def test_huge_and_numpy_integer_times_pass_as_the_single_wrapper():
    venv = ADRVectorSafetyWrapper(gym.vector.SyncVectorEnv([_maker(TASKS[0], None, False)] * 2))
    venv.reset(seed=0)
    bases = [e.unwrapped for e in venv.env.unwrapped.envs]
    bases[0].t, bases[1].t = np.int32(2), 2**70  # stage 2, and far beyond the plan
    a = np.random.default_rng(0).standard_normal((2, 5))
    c = venv.safety.correct(a)
    assert list(c.status) == ["exact", "pass"]
    np.testing.assert_array_equal(c.corrected_action[1], a[1])
    layer = venv.safety.layers[0]
    assert layer is not None
    want = layer.correct(2, bases[0].state, a[0]).action
    np.testing.assert_allclose(c.corrected_action[0], want, rtol=0, atol=1e-14)


def test_a_non_finite_state_is_reported_naming_the_sub_env():
    venv = ADRVectorSafetyWrapper(gym.vector.SyncVectorEnv([_maker(TASKS[0], None, False)] * 5))
    venv.reset(seed=0)
    venv.env.unwrapped.envs[3].unwrapped.state = np.array([0.0, np.nan, 0.0, 0.0])
    with pytest.raises(DimensionError, match=r"sub-env 3: state: expected finite values"):
        venv.step(np.zeros((5, 5), np.float32))


def test_a_safety_wrapper_inside_sub_envs_in_other_processes_is_refused():
    venv = SubprocVecEnv([_maker(TASKS[0], None, True)] * 2, start_method="fork")
    try:
        with pytest.raises(ConfigError, match="sub-env 0: expected no ADRSafetyWrapper"):
            ADRVecEnvWrapper(venv)
    finally:
        venv.close()


def test_a_tensor_that_requires_grad_is_refused_with_a_typed_error_naming_the_actions():
    import torch

    venv = ADRVectorSafetyWrapper(gym.vector.SyncVectorEnv([_maker(TASKS[0], None, False)] * 2))
    venv.reset(seed=0)
    with pytest.raises(DimensionError, match=r"actions: .*Tensor \(.*requires grad"):
        venv.step(torch.zeros(2, 5, requires_grad=True))
    single = ADRSafetyWrapper(gym.make(TASKS[0], action_bounds=None))
    single.reset(seed=0)
    with pytest.raises(DimensionError, match=r"action: .*Tensor \(.*requires grad"):
        single.step(torch.zeros(5, requires_grad=True))
    assert list(venv.step(torch.zeros(2, 5))[4]["safety_status"]) == ["exact", "exact"]


def test_a_vector_wrapper_between_an_async_vector_env_and_the_safety_wrapper_is_read_through():
    """`RecordEpisodeStatistics` has no `get_attr`/`call` (gymnasium 1.x): the model data was
    then reported missing; it is read on the vector env underneath."""
    from gymnasium.wrappers.vector import RecordEpisodeStatistics

    makers = [_maker(TASKS[0], None, False) for _ in range(2)]
    venv = ADRVectorSafetyWrapper(RecordEpisodeStatistics(gym.vector.AsyncVectorEnv(makers)))
    oracle = gym.vector.SyncVectorEnv([_maker(TASKS[0], None, True) for _ in range(2)])
    try:
        venv.reset(seed=4)
        oracle.reset(seed=4)
        rng = np.random.default_rng(2)
        episodes = 0
        for step in range(30):  # an autoreset too (26-step episodes)
            a = _actions(rng, None, 2)
            info, info_o = venv.step(a)[4], oracle.step(a)[4]
            _assert_same_step(info, info_o, f"step {step}")
            episodes += int(np.sum(info.get("_episode", 0)))
        assert episodes == 2  # the statistics wrapper below saw both episodes end
    finally:
        venv.close()
        oracle.close()


class _ResetTag(gym.Wrapper):
    """A user's wrapper with a key of its own in the reset info."""

    def reset(self, **kwargs: Any) -> Any:
        obs, info = self.env.reset(**kwargs)
        return obs, {**info, "episode_tag": 42}


def test_the_envs_own_reset_info_comes_through_sb3_vec_env_wrappers_below():
    """SB3's VecEnvWrappers (VecMonitor, VecNormalize) keep a stale empty `reset_infos`: the
    env's own reset keys were lost behind them."""
    from stable_baselines3.common.vec_env import VecMonitor

    def make() -> gym.Env[Any, Any]:
        return _ResetTag(gym.make(TASKS[0], action_bounds=None))

    venv = ADRVecEnvWrapper(VecMonitor(DummyVecEnv([make, make])))
    venv.reset()
    assert [i["episode_tag"] for i in venv.reset_infos] == [42, 42]
    assert [i["safety_status"] for i in venv.reset_infos] == ["reset", "reset"]
    rng = np.random.default_rng(0)
    for _ in range(26):  # to the first autoreset
        dones = venv.step(_actions(rng, None, 2))[2]
    assert dones.all()
    assert [i["episode_tag"] for i in venv.reset_infos] == [42, 42]
    venv.close()


def test_envs_of_other_plan_matrices_are_never_grouped_by_a_packed_key():
    """Groups were keyed `family * 2**31 + t`: an env of family 0 at t + 2**31 shared the group
    of an env of family 1 at t, and the latter passed uncorrected."""
    from adrctl.rl.vector import VectorSafety, local_reader

    envs = [gym.make(TASKS[0], action_bounds=None).unwrapped for _ in range(2)]
    for i, env in enumerate(envs):
        env.reset(seed=i)
    vx = LinearConstraints(  # "vx = 0.2" from t = 1: other matrices, another family
        [np.array([[0.0, 0.0, 1.0, 0.0]])] * 25, [np.zeros((1, 5))] * 25,
        [np.array([-0.2])] * 25, nx=4, nu=5,
    )  # fmt: skip
    envs[1].post_constraints(vx, t0=1)
    safety = VectorSafety(2, envs[0].action_space, local_reader(envs), warn_on_miss=False)
    safety.after_reset([0, 1])
    envs[0].t = 2**31 + envs[1].t
    A = np.ones((2, 5))
    c = safety.correct(A)
    want = safety.layers[1].correct(envs[1].t, envs[1].state, A[1])
    assert c.status[1] == want.status != "pass"
    np.testing.assert_allclose(c.corrected_action[1], want.action, rtol=0, atol=1e-14)


class _SwapEnv(gym.Env[np.ndarray, np.ndarray]):
    """A point with no constraint at first; at t = 3 its `constraints` object is replaced by
    one that asks x + y = 0 at x_4 and x_5. It has no `constraints_version`."""

    horizon = 8

    def __init__(self) -> None:
        from adrctl.models.linear import LinearDynamics

        self.dynamics = LinearDynamics(Fs=np.eye(2), Fa=np.eye(2), f1=np.zeros(2))
        self.constraints = self._rows(())
        self.action_space = gym.spaces.Box(-10.0, 10.0, (2,))
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,))
        self.t, self.state = 0, np.zeros(2)

    def _rows(self, stages: tuple[int, ...]) -> LinearConstraints:
        on = [t in stages for t in range(self.horizon)]
        return LinearConstraints(
            Gs=[np.ones((1, 2)) if c else np.zeros((0, 2)) for c in on],
            Ga=[np.zeros((1 if c else 0, 2)) for c in on],
            g1=[np.zeros(1 if c else 0) for c in on],
        )

    def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
        super().reset(seed=seed)
        self.t, self.state = 0, self.np_random.uniform(-0.2, 0.2, 2)
        self.constraints = self._rows(())
        return self.state.astype(np.float32), {}

    def step(self, action: Any) -> Any:
        self.state = self.state + np.asarray(action, dtype=np.float64)
        self.t += 1
        if self.t == 3:
            self.constraints = self._rows((4, 5))
        return self.state.astype(np.float32), 0.0, False, self.t >= self.horizon, {}


def test_constraints_replaced_mid_episode_without_a_version_are_planned_from_then_on() -> None:
    """Before, the plan of the old constraints stayed in use silently (violation 0.88)."""
    rng = np.random.default_rng(0)
    single = ADRSafetyWrapper(_SwapEnv())
    single.reset(seed=1)
    on_line = []
    for _ in range(6):
        single.step(rng.uniform(-1, 1, 2))
        if single.unwrapped.t in (4, 5):
            on_line.append(abs(float(np.sum(single.unwrapped.state))))
    assert len(on_line) == 2 and max(on_line) <= 1e-12, on_line
    venv = ADRVectorSafetyWrapper(gym.vector.SyncVectorEnv([_SwapEnv] * 3))
    venv.reset(seed=1)
    bases = [e.unwrapped for e in venv.unwrapped.envs]
    for _ in range(6):
        venv.step(rng.uniform(-1, 1, (3, 2)))
        if bases[0].t in (4, 5):
            assert max(abs(float(np.sum(b.state))) for b in bases) <= 1e-12


def test_vector_in_place_changes_and_new_objects_re_plan_as_the_single_wrapper():
    # both the in-place change announced at every reset and a new object without a version
    # increment were ignored by the (constraints, dynamics, t) shortcut
    from test_wrappers import _H, _InPlaceTargetEnv  # tests/rl is on the path (no package)

    from adrctl.models.timeline import place_constraints

    venv = ADRVectorSafetyWrapper(gym.vector.SyncVectorEnv([_InPlaceTargetEnv] * 3))
    venv.reset(seed=0)
    bases = [e.unwrapped for e in venv.unwrapped.envs]
    for _ in range(3):
        for _ in range(_H):
            venv.step(np.zeros((3, 2)))
        for b in bases:
            np.testing.assert_allclose(b.state, b.target, rtol=0, atol=1e-12)
        venv.step(np.zeros((3, 2)))  # the next-step autoreset
    rng = np.random.default_rng(0)
    venv = ADRVectorSafetyWrapper(
        gym.vector.SyncVectorEnv(
            [lambda: gym.make("adrctl/KeepStraight-v0", action_bounds=None)] * 2
        )
    )
    venv.reset(seed=0)
    bases = [e.unwrapped for e in venv.unwrapped.envs]
    for _ in range(3):
        venv.step(rng.uniform(0, 1, (2, 5)))
    posted = LinearConstraints([], [], [], np.array([[1.0, 0, 0, 0]]), np.array([-0.5]), nx=4, nu=5)
    for b in bases:
        b.constraints = place_constraints(b.constraints, posted, 10)
    for _ in range(3, 10):
        info = venv.step(rng.uniform(0, 1, (2, 5)))[4]
    np.testing.assert_allclose([b.state[0] for b in bases], 0.5, rtol=0, atol=1e-12)
    assert list(info["safety_status"]) == ["exact", "exact"]


class _RandomisedKeepStraight(adrctl.rl.envs.KeepStraightEnv):
    """A new `LinearDynamics` of other values at every reset (domain randomisation)."""

    def reset(self, *, seed=None, options=None):
        from adrctl.models.linear import LinearDynamics

        out = super().reset(seed=seed, options=options)
        d = self.model.linearize()
        self.dynamics = LinearDynamics(d.Fs, d.Fa * self.np_random.uniform(0.8, 1.2), d.f1)
        return out


def test_dynamics_drawn_anew_every_episode_keep_the_wrappers_tables_bounded():
    """Every reset brings dynamics of new values: the table that shares equal dynamics
    between layers stays bounded (it grew by one entry per env-episode), and the corrected
    actions are still those of a single wrapper on the same env."""
    n = 4

    def make(single):
        def f():
            env = gym.wrappers.TimeLimit(_RandomisedKeepStraight(action_bounds=None), 3)
            return ADRSafetyWrapper(env) if single else env

        return f

    venv = ADRVectorSafetyWrapper(gym.vector.SyncVectorEnv([make(False)] * n))
    oracle = gym.vector.SyncVectorEnv([make(True)] * n)
    venv.reset(seed=3)
    oracle.reset(seed=3)
    rng = np.random.default_rng(0)
    sizes = []
    for _ in range(4 * 60):  # 60 episodes per env
        a = _actions(rng, None, n)
        _, _, _, _, info = venv.step(a)
        _, _, _, _, want = oracle.step(a)
        ran = info["_corrected_action"]
        np.testing.assert_allclose(
            info["corrected_action"][ran], want["corrected_action"][ran], rtol=1e-12, atol=1e-14
        )
        sizes.append(len(venv.safety._same))
    assert max(sizes) <= 2 * n + 16
    venv.close()
    oracle.close()


@pytest.mark.parametrize("raw", ["SameStep", "NextStep", "Disabled"])
def test_an_autoreset_mode_given_as_its_string_value_is_that_mode(raw):
    """`metadata["autoreset_mode"]` as the enum's string value (a third-party vector env)
    behaves as the enum itself: the same statuses, actions and final infos step by step."""
    mode = gym.vector.AutoresetMode(raw)

    def wrapped(metadata_value):
        venv = gym.vector.SyncVectorEnv(
            [lambda: gym.wrappers.TimeLimit(gym.make(TASKS[0]).unwrapped, 2)] * 2,
            autoreset_mode=mode,
        )
        venv.metadata = {**venv.metadata, "autoreset_mode": metadata_value}
        return ADRVectorSafetyWrapper(venv)

    got, want = wrapped(raw), wrapped(mode)
    assert (got._same_step, got._next_step) == (raw == "SameStep", raw == "NextStep")
    got.reset(seed=0)
    want.reset(seed=0)
    for _ in range(5):
        a = np.full((2, 5), 1.5, np.float32)
        *_, term, trunc, info = got.step(a)
        *_, _, _, ref = want.step(a)
        assert list(info["safety_status"]) == list(ref["safety_status"])
        np.testing.assert_array_equal(info["corrected_action"], ref["corrected_action"])
        if "final_info" in ref:
            np.testing.assert_array_equal(
                info["final_info"]["corrected_action"], ref["final_info"]["corrected_action"]
            )
        if raw == "Disabled" and np.any(term | trunc):
            got.reset(options={"reset_mask": term | trunc})
            want.reset(options={"reset_mask": term | trunc})
    got.close()
    want.close()


@pytest.mark.parametrize("raw", ["bogus", 3, None])
def test_an_unknown_autoreset_mode_is_a_config_error_naming_the_metadata_key(raw):
    venv = gym.vector.SyncVectorEnv([_maker(TASKS[0], None, False)] * 2)
    venv.metadata = {**venv.metadata, "autoreset_mode": raw}
    with pytest.raises(ConfigError, match=r"env.metadata\['autoreset_mode'\]: expected a "
                       rf"gymnasium AutoresetMode or one of .*, got {raw!r}"):  # fmt: skip
        ADRVectorSafetyWrapper(venv)
    venv.close()


def test_a_non_finite_action_in_a_row_the_env_ignores_passes_as_with_single_wrappers():
    """NEXT_STEP: the action sent after an episode end is ignored by the env (it resets), so
    a NaN there passes, as through an ADRSafetyWrapper in each sub-env; in a row that steps it
    is refused, naming that row."""

    def make(single):
        def f():
            env = gym.wrappers.TimeLimit(gym.make(TASKS[0], action_bounds=None).unwrapped, 2)
            return ADRSafetyWrapper(env) if single else env

        return f

    for venv in (
        ADRVectorSafetyWrapper(gym.vector.SyncVectorEnv([make(False)] * 3)),
        gym.vector.SyncVectorEnv([make(True)] * 3),
    ):
        venv.reset(seed=0)
        for _ in range(2):
            venv.step(np.zeros((3, 5), np.float32))
        a = np.zeros((3, 5))
        a[0, 0] = np.nan  # every env ended: all rows are ignored
        _, _, _, _, info = venv.step(a)
        assert list(info["safety_status"]) == ["reset"] * 3
        a[0, 0], a[2, 1] = 0.0, np.nan  # now every env steps
        with pytest.raises(DimensionError, match=r"actions?: expected finite"):
            venv.step(a)
        venv.close()


def test_a_sub_env_with_bad_dynamics_or_constraints_is_named_at_reset():
    class Bad(adrctl.rl.envs.KeepStraightEnv):
        def reset(self, *, seed=None, options=None):
            out = super().reset(seed=seed, options=options)
            self.dynamics = 3.0
            return out

    venv = ADRVectorSafetyWrapper(
        gym.vector.SyncVectorEnv([lambda: gym.make(TASKS[0]).unwrapped, lambda: Bad()])
    )
    with pytest.raises(ModelError, match=r"env: sub-env 1: dynamics: expected LinearDynamics "
                       r"or a sequence of them \(one per step\), got float"):  # fmt: skip
        venv.reset(seed=0)
    with pytest.raises(ModelError, match=r"env.unwrapped.dynamics: .* got float"):
        ADRSafetyWrapper(Bad()).reset(seed=0)
    from adrctl.rl.wrappers import dynamics_probe

    with pytest.raises(ModelError, match=r"d: .* got a sequence holding float"):
        dynamics_probe("d", [1.0])
    with pytest.raises(ModelError, match=r"d: .* got an empty sequence"):
        dynamics_probe("d", [])


def test_an_action_wrapper_in_a_dummy_vec_env_sub_env_is_named_with_its_index():
    envs = [_maker(TASKS[0], None, False), lambda: gym.wrappers.ClipAction(gym.make(TASKS[0]))]
    want = r"venv: sub-env 1: expected no action wrapper between ADRVecEnvWrapper and the base"
    with pytest.raises(WrapperOrderError, match=want + " environment, found ClipAction"):
        ADRVecEnvWrapper(DummyVecEnv(envs))


def _repeating(wrap: Any) -> Any:
    def make() -> gym.Env[Any, Any]:
        import adrctl.rl

        del adrctl
        return wrap(gym.make(TASKS[1], action_bounds=None))

    return make


@pytest.mark.parametrize(
    "wrap",
    [
        lambda e: gym.wrappers.RepeatAction(e, 2),
        lambda e: gym.wrappers.MaxAndSkipObservation(e, 2),
        gym.wrappers.Autoreset,
    ],
    ids=["RepeatAction", "MaxAndSkipObservation", "Autoreset"],
)
def test_wrappers_that_repeat_actions_below_are_refused_by_every_wrapper(wrap):
    # one corrected action executed for two steps missed the station by 0.5-1.5 (unbounded)
    make = _repeating(wrap)
    name = type(make()).__name__
    with pytest.raises(WrapperOrderError, match=f"found {name} .* more than once per action"):
        ADRSafetyWrapper(make())
    with pytest.raises(WrapperOrderError, match=f"sub-env 0: .* found {name}"):
        ADRVectorSafetyWrapper(gym.vector.SyncVectorEnv([make] * 2))
    with pytest.raises(WrapperOrderError, match=f"sub-env 0: .* found {name}"):
        ADRVecEnvWrapper(DummyVecEnv([make] * 2))
    venv = SubprocVecEnv([make] * 2, start_method="fork")
    try:
        with pytest.raises(WrapperOrderError, match=r"sub-env 0: .* repeats them"):
            ADRVecEnvWrapper(venv)
    finally:
        venv.close()


def test_sb3_set_attr_of_a_read_name_is_refused_and_others_pass():
    # in a SubprocVecEnv the copy set on the outer wrapper hid the base env's state from the
    # reads: the station was missed by 0.65 and 0.91
    venv = ADRVecEnvWrapper(SubprocVecEnv([_maker(TASKS[1], None, False)] * 2, start_method="fork"))
    try:
        for name in ("state", "t", "constraints", "dynamics", "constraints_version"):
            with pytest.raises(ModelError, match=f"set_attr: '{name}' is read by the safety"):
                venv.set_attr(name, 0)
        venv.set_attr("label", "x")
        assert venv.get_attr("label") == ["x", "x"]
    finally:
        venv.close()
    # sub-envs without wrappers: set_attr sets the base env itself, which the layer reads
    bare = ADRVecEnvWrapper(
        DummyVecEnv([lambda: gym.make(TASKS[1], action_bounds=None).unwrapped] * 2)
    )
    bare.reset()
    bare.set_attr("t", 5)
    assert [env.t for env in bare.unwrapped.envs] == [5, 5]


def test_an_action_space_of_another_size_than_the_dynamics_is_named_at_construction():
    from adrctl.rl.envs import KeepStraightEnv

    class Small(KeepStraightEnv):
        def __init__(self) -> None:
            super().__init__(action_bounds=None)
            self.action_space = gym.spaces.Box(-1.0, 1.0, (4,))

    want = r"expected an action space of .*nu = 5 entries, got Box\(.*\(4 entries\)"
    with pytest.raises(ModelError, match="env: " + want):
        ADRSafetyWrapper(Small())
    with pytest.raises(ModelError, match="env: " + want):
        ADRVectorSafetyWrapper(gym.vector.SyncVectorEnv([Small] * 2))
    with pytest.raises(ModelError, match="env: " + want):
        ADRVecEnvWrapper(DummyVecEnv([Small] * 2))
