"""ADRSafetyWrapper: exact constraints under any policy, single and vector envs, bounded or not."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from scipy.optimize import lsq_linear

import adrctl.rl
from adrctl.errors import (
    ConfigError,
    ConstraintMissWarning,
    DimensionError,
    ModelError,
    SolverError,
)
from adrctl.models import LinearConstraints
from adrctl.rl.envs import IntermediateStationEnv
from adrctl.rl.wrappers import ADRSafetyWrapper, WrapperOrderError

TOL = 1e-12
STATUSES = {"unbounded", "inside", "optimal", "failed"}


def _policy(space, rng, dtype=np.float32):
    """Random actions: uniform in a bounded Box, N(0, 2^2) for an unbounded one."""
    if np.all(np.isfinite(space.low)):
        return rng.uniform(space.low, space.high).astype(dtype)
    return (2.0 * rng.standard_normal(space.shape)).astype(dtype)


def _episodes(env, n, seed=0, policy=None, options=None):
    """Run n episodes; return per-step (constrained, violation, info) lists."""
    rng = np.random.default_rng(seed)
    steps = []
    for ep in range(n):
        obs, _ = env.reset(seed=seed + ep, options=options)
        done = False
        while not done:
            a = _policy(env.action_space, rng) if policy is None else policy(obs)
            obs, _, term, trunc, info = env.step(a)
            steps.append(info)
            done = term or trunc
    return steps


def _worst(steps):
    constrained = [s["constraint_violation"] for s in steps if s["constrained"]]
    assert constrained, "no constrained step was run"
    return max(constrained), len(constrained)


CASES = [
    ("adrctl/KeepStraight-v0", "openai", (0.0, 1.0)),
    ("adrctl/KeepStraight-v0", "openai", None),
    ("adrctl/KeepStraight-v0", "mpe2", (0.0, 1.0)),
    ("adrctl/KeepStraight-v0", "mpe2", None),
    ("adrctl/IntermediateStation-v0", "openai", None),
    ("adrctl/IntermediateStation-v0", "mpe2", None),
]


@pytest.mark.parametrize(("env_id", "variant", "bounds"), CASES)
def test_violation_is_below_1e12_at_every_constrained_step_under_random_actions(
    env_id, variant, bounds
):
    raw = _episodes(gym.make(env_id, variant=variant, action_bounds=bounds), 8)
    assert _worst(raw)[0] > 1e-3  # without the safety layer the constraints are broken
    env = ADRSafetyWrapper(gym.make(env_id, variant=variant, action_bounds=bounds))
    steps = _episodes(env, 8)
    worst, count = _worst(steps)
    assert worst <= TOL
    assert count == 8 * (5 if "Straight" in env_id else 1)
    assert {s["qp_status"] for s in steps} <= STATUSES
    if bounds is not None:  # the executed actions stay in the box
        executed = np.array([s["corrected_action"] for s in steps])
        assert executed.min() >= -1e-9 and executed.max() <= 1 + 1e-9


def test_float32_policy_actions_are_cast_in_and_float64_actions_executed_exactly():
    env = ADRSafetyWrapper(gym.make("adrctl/KeepStraight-v0"))
    base = env.unwrapped
    rng = np.random.default_rng(4)
    env.reset(seed=1)
    for _ in range(26):
        a = rng.uniform(0, 1, 5).astype(np.float32)
        x = base.state.copy()
        _, _, _, _, info = env.step(a)
        assert info["policy_action"].dtype == np.float64
        np.testing.assert_array_equal(info["policy_action"], a.astype(np.float64))
        a_exec = info["corrected_action"]
        assert a_exec.dtype == np.float64
        d = base.dynamics
        np.testing.assert_array_equal(base.state, d.Fs @ x + d.Fa @ a_exec + d.f1)
        if info["constrained"]:
            assert info["constraint_violation"] <= TOL


def test_caller_action_is_never_modified_and_info_arrays_are_new():
    env = ADRSafetyWrapper(gym.make("adrctl/KeepStraight-v0", action_bounds=None))
    env.reset(seed=2)
    a = np.array([0.1, 0.9, -0.4, 0.6, 0.3])
    keep = a.copy()
    for _ in range(3):
        _, _, _, _, info = env.step(a)
        np.testing.assert_array_equal(a, keep)
        assert not np.shares_memory(info["policy_action"], a)
        assert not np.shares_memory(info["corrected_action"], a)
    assert not np.array_equal(info["corrected_action"], a)  # it was corrected (a3 != a4)


@pytest.mark.parametrize("bounds", [(0.0, 1.0), None])
def test_info_keys_have_fixed_types_and_shapes_every_step(bounds):
    env = ADRSafetyWrapper(gym.make("adrctl/IntermediateStation-v0", action_bounds=bounds))
    steps = _episodes(env, 2)
    for info in steps:
        assert info["policy_action"].shape == (5,) and info["corrected_action"].shape == (5,)
        assert type(info["adr_residual"]) is float
        assert type(info["constraint_violation"]) is float
        assert isinstance(info["qp_status"], str)
        assert set(info["reward_terms"]) == {"goal", "pass", "control"}
    statuses = {s["qp_status"] for s in steps}
    if bounds is None:
        assert statuses == {"unbounded"}
    else:  # random actions leave the station out of reach: the last moves need the QP
        assert "optimal" in statuses and statuses <= {"inside", "optimal"}


def _vector_run(vec, n_steps, seed=0):
    rng = np.random.default_rng(seed)
    vec.reset(seed=seed)
    worst, constrained, shapes = 0.0, 0, set()
    for _ in range(n_steps):
        actions = np.stack([_policy(vec.single_action_space, rng) for _ in range(vec.num_envs)])
        _, _, _, _, info = vec.step(actions)
        if "constrained" not in info:  # every sub-env was autoresetting
            continue
        mask = info["_constrained"] & info["constrained"]
        constrained += int(mask.sum())
        if mask.any():
            worst = max(worst, float(info["constraint_violation"][mask].max()))
        shapes.add((info["corrected_action"].shape, info["qp_status"].shape))
    return worst, constrained, shapes


def _make(variant, env_id="adrctl/KeepStraight-v0", bounds=(0.0, 1.0)):
    return lambda: ADRSafetyWrapper(gym.make(env_id, variant=variant, action_bounds=bounds))


@pytest.mark.parametrize(
    ("env_id", "bounds", "per_episode"),
    [
        ("adrctl/KeepStraight-v0", (0.0, 1.0), 5),
        ("adrctl/IntermediateStation-v0", None, 1),
    ],
)
def test_wrapper_works_per_env_in_sync_and_async_vector_envs(env_id, bounds, per_episode):
    fns = [_make("openai", env_id, bounds), _make("mpe2", env_id, bounds)]
    for cls, kwargs in (
        (gym.vector.SyncVectorEnv, {}),
        (gym.vector.AsyncVectorEnv, {"context": "fork"}),
    ):
        vec = cls(fns, **kwargs)
        try:
            worst, constrained, shapes = _vector_run(vec, 60)
        finally:
            vec.close()
        assert worst <= TOL
        assert constrained >= 2 * 2 * per_episode  # two full episodes in each sub-env
        assert shapes == {((2, 5), (2,))}


def test_wrapper_works_in_sb3_dummy_and_subproc_vec_envs():
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    for vec in (
        DummyVecEnv([_make("openai"), _make("mpe2")]),
        SubprocVecEnv([_make("openai"), _make("mpe2")], start_method="fork"),
    ):
        rng = np.random.default_rng(0)
        vec.seed(0)
        vec.reset()
        worst, constrained = 0.0, 0
        try:
            for _ in range(60):
                _, _, _, infos = vec.step(rng.uniform(0, 1, (2, 5)).astype(np.float32))
                for info in infos:
                    if info["constrained"]:
                        constrained += 1
                        worst = max(worst, info["constraint_violation"])
        finally:
            vec.close()
        assert worst <= TOL and constrained >= 20


def test_wrapped_env_pickles_midway_and_continues_identically():
    env = ADRSafetyWrapper(gym.make("adrctl/KeepStraight-v0"))
    env.reset(seed=3)
    a = np.array([0.2, 0.8, 0.1, 0.7, 0.5], dtype=np.float32)
    env.step(a)
    env.step(a)
    clone = pickle.loads(pickle.dumps(env))
    for _ in range(5):
        out, ref = clone.step(a), env.step(a)
        np.testing.assert_array_equal(out[0], ref[0])
        np.testing.assert_array_equal(out[4]["corrected_action"], ref[4]["corrected_action"])
        assert out[4]["constraint_violation"] == ref[4]["constraint_violation"]


class _Negate(gym.ActionWrapper):
    def action(self, action):
        return -action


@pytest.mark.parametrize(
    ("make", "name"),
    [
        (lambda e: gym.wrappers.ClipAction(e), "ClipAction"),
        (lambda e: gym.wrappers.RescaleAction(e, np.float32(-1), np.float32(1)), "RescaleAction"),
        (lambda e: gym.wrappers.RecordEpisodeStatistics(_Negate(e)), "_Negate"),
    ],
)
def test_an_action_wrapper_below_the_safety_layer_raises(make, name):
    env = make(gym.make("adrctl/KeepStraight-v0"))
    with pytest.raises(WrapperOrderError, match=name) as err:
        ADRSafetyWrapper(env)
    assert isinstance(err.value, ModelError)


def test_an_action_wrapper_above_the_safety_layer_is_fine():
    env = gym.wrappers.RescaleAction(
        ADRSafetyWrapper(gym.make("adrctl/KeepStraight-v0")), np.float32(-1), np.float32(1)
    )
    steps = _episodes(env, 2)
    assert _worst(steps)[0] <= TOL


def test_a_nonlinear_env_without_t_is_told_what_a_nonlinear_env_needs():
    class NoTime(gym.Env):
        model, schedule, state = object(), object(), np.zeros(2)
        action_space = gym.spaces.Box(-1.0, 1.0, (2,))
        observation_space = gym.spaces.Box(-1.0, 1.0, (2,))

    with pytest.raises(ModelError, match=r"provide model, schedule, state, t .*lacks t$"):
        ADRSafetyWrapper(NoTime())


def test_env_without_model_data_is_rejected():
    with pytest.raises(ModelError, match="dynamics, constraints, state, t"):
        ADRSafetyWrapper(gym.make("Pendulum-v1"))


def test_sudden_station_rebuilds_the_plan_leaves_earlier_steps_untouched_and_is_met():
    env = ADRSafetyWrapper(IntermediateStationEnv(announce_at=5, action_bounds=None))
    rng = np.random.default_rng(7)
    env.reset(seed=0)
    first = env.plan
    for t in range(1, 27):
        a = _policy(env.action_space, rng)
        _, _, _, _, info = env.step(a)
        if t <= 5:  # the station is not known yet: actions pass unchanged, bit for bit
            np.testing.assert_array_equal(info["corrected_action"], a.astype(np.float64))
            assert env.plan is first
        if t == 6:
            assert env.plan is not first and env.plan.t0 == 5 and env.plan.horizon == 21
        if t == 12:
            assert info["constrained"] and info["constraint_violation"] <= TOL
    assert env.plan.t0 == 5


def test_constraints_posted_by_the_user_mid_episode_are_met_from_then_on():
    env = ADRSafetyWrapper(gym.make("adrctl/KeepStraight-v0"))
    base = env.unwrapped
    rng = np.random.default_rng(8)
    env.reset(seed=5)
    for _ in range(10):
        env.step(_policy(env.action_space, rng))
    before = base.state.copy()
    # v_x = 0 on the states x_14, x_15, x_16 (stages 4..6 of constraints posted at t0 = 10)
    Gs = [np.zeros((0, 4))] * 4 + [np.eye(4)[2:3]] * 3
    Ga = [np.zeros((0, 5))] * 4 + [np.zeros((1, 5))] * 3
    g1 = [np.zeros(0)] * 4 + [np.zeros(1)] * 3
    base.post_constraints(LinearConstraints(Gs, Ga, g1), t0=10)
    np.testing.assert_array_equal(base.state, before)
    reports = {}
    for t in range(11, 27):
        _, _, _, _, info = env.step(_policy(env.action_space, rng))
        reports[t] = (info["constrained"], info["constraint_violation"], base.state[2])
    assert env.plan.t0 == 10
    assert [t for t, r in reports.items() if r[0]] == [14, 15, 16]
    assert max(abs(reports[t][2]) for t in (14, 15, 16)) <= TOL
    assert max(reports[t][1] for t in (14, 15, 16)) <= TOL


@pytest.mark.parametrize("variant", ["openai", "mpe2"])
def test_out_of_reach_station_with_bounds_ends_at_the_level1_optimum(variant):
    start = {"agent": [-1.0, -1.0], "goal": [1.0, 1.0]}  # station at (1.3, 1.3): too far
    free = ADRSafetyWrapper(IntermediateStationEnv(variant=variant, action_bounds=None))
    steps = _episodes(free, 1, options=start)
    assert steps[11]["constraint_violation"] <= TOL  # unbounded: met exactly

    env = ADRSafetyWrapper(IntermediateStationEnv(variant=variant))
    base = env.unwrapped
    rng = np.random.default_rng(9)
    env.reset(seed=0, options=start)
    infos, states = [], []
    for _ in range(12):
        states.append(base.state.copy())
        _, _, _, _, info = env.step(_policy(env.action_space, rng))
        infos.append(info)
    k = max(s for s in range(12) if env.plan.rank[s] > 0)  # last stage that moves x_12
    assert k == (11 if variant == "openai" else 10)
    assert infos[k]["qp_status"] in {"optimal"} or infos[k]["qp_status"].startswith("fallback:")
    Na, Ns, n1 = env.plan.Na[k], env.plan.Ns[k], env.plan.n1[k]
    best = lsq_linear(Na, -(Ns @ states[k] + n1), bounds=(0.0, 1.0), tol=1e-14)
    reached = np.linalg.norm(Na @ best.x + Ns @ states[k] + n1)
    violation = infos[11]["constraint_violation"]
    assert violation > 1e-2
    assert violation == pytest.approx(reached, rel=1e-7)
    assert infos[k]["adr_residual"] == pytest.approx(violation, rel=1e-9)


def test_ddpg_actions_through_the_wrapper_meet_the_constraints():
    from adrctl.rl import DDPG

    for env_id in adrctl.rl.ENV_IDS:
        for bounds in ((0.0, 1.0), None):
            env = ADRSafetyWrapper(gym.make(env_id, action_bounds=bounds))
            agent = DDPG(env.observation_space, env.action_space, seed=0)
            steps = _episodes(env, 3, policy=agent.act)
            worst = _worst(steps)[0]
            if bounds is None or "Straight" in env_id:
                assert worst <= TOL
            else:  # bounded station: may be out of reach, but every projection is found
                assert all(s["qp_status"] != "failed" for s in steps)


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"bounded": True}, ConfigError, "bounded: True, but the action space"),
        ({"bounded": "yes"}, ConfigError, "bounded: expected None, True or False"),
        ({"on_failure": "ignore"}, ConfigError, "on_failure: expected 'raise' or 'unbounded'"),
        ({"rtol": 2}, DimensionError, r"rtol: expected a float in \(0, 1\), got 2"),
        ({"rtol": "1e-10"}, DimensionError, "rtol: expected a float"),
        ({"spread": -1.0}, ConfigError, "spread: expected a finite number >= 0, got -1.0"),
        ({"spread": float("nan")}, ConfigError, "spread: expected a finite number >= 0"),
        ({"tol": 0.0}, ConfigError, "tol: expected a finite number > 0"),
        ({"lookahead": "yes"}, ConfigError, "lookahead: expected True or False"),
        ({"warn_on_miss": 1}, ConfigError, "warn_on_miss: expected True or False"),
        ({"solver": "nope"}, SolverError, "solver: expected a name in qpsolvers"),
        ({"fallback": "clarabel"}, SolverError, "fallback: expected a sequence of names"),
        ({"fallback": ("nope",)}, SolverError, "fallback: expected a name in qpsolvers"),
        ({"solver_options": 3}, SolverError, "solver_options: expected a mapping"),
        ({"projector_options": {"cache": 1}}, ConfigError, "projector_options: expected keys"),
        ({"projector_options": 3}, ConfigError, "projector_options: expected a mapping"),
    ],
)
def test_every_wrapper_option_is_checked_at_construction(kwargs, error, message):
    bounds = None if kwargs.get("bounded") is True else (0.0, 1.0)
    env = gym.make("adrctl/KeepStraight-v0", action_bounds=bounds)
    with pytest.raises(error, match=message):
        ADRSafetyWrapper(env, **kwargs)


def test_reset_needed_error_is_an_adrctl_error_and_gymnasiums_reset_needed():
    from adrctl.errors import AdrctlError, ResetNeededError

    assert issubclass(ResetNeededError, AdrctlError)
    assert issubclass(ResetNeededError, gym.error.ResetNeeded)
    assert issubclass(ResetNeededError, RuntimeError)


def test_bad_wrapper_arguments_raise():
    unreset = ADRSafetyWrapper(gym.make("adrctl/KeepStraight-v0").unwrapped)
    with pytest.raises(gym.error.ResetNeeded):
        unreset.step(np.zeros(5))


def test_wrapped_env_passes_gymnasium_and_sb3_env_checkers():
    import warnings

    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    for bounds in ((0.0, 1.0), None):
        env = ADRSafetyWrapper(gym.make("adrctl/IntermediateStation-v0", action_bounds=bounds))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env)
            if bounds is not None:  # SB3 requires finite action bounds (an assertion)
                sb3_check_env(env)
        expected = ("infinity", "symmetric", "unwrapped", "different from the unwrapped")
        unexpected = [
            str(w.message) for w in caught if not any(e in str(w.message) for e in expected)
        ]
        assert unexpected == []


def test_plan_is_reused_across_episodes_of_a_fixed_task_and_rebuilt_for_a_new_station():
    straight = ADRSafetyWrapper(gym.make("adrctl/KeepStraight-v0"))
    straight.reset(seed=0)
    plan = straight.plan
    straight.reset(seed=1)
    assert straight.plan is plan  # same constraints object, same start step
    station = ADRSafetyWrapper(gym.make("adrctl/IntermediateStation-v0"))
    station.reset(seed=0)
    plan = station.plan
    station.reset(seed=1)
    assert station.plan is not plan
    assert station.plan.constraints.g1[12].tolist() != plan.constraints.g1[12].tolist()


def test_a_failed_projection_raises_or_is_reported_never_silent():
    # osqp stopped after one iteration cannot solve level 1 at the station's last move.
    opts = {"fallback": (), "solver_options": {"osqp": {"max_iter": 1}}}
    start = {"agent": [-1.0, -1.0], "goal": [1.0, 1.0]}
    a = np.full(5, 0.5, dtype=np.float32)
    loud = ADRSafetyWrapper(
        IntermediateStationEnv(), lookahead=False, solver="osqp", projector_options=opts
    )
    loud.reset(seed=0, options=start)
    for _ in range(11):
        assert loud.step(a)[4]["qp_status"] == "inside"
    with pytest.raises(SolverError, match="level 1"):
        loud.step(a)
    soft = ADRSafetyWrapper(
        IntermediateStationEnv(),
        lookahead=False,
        solver="osqp",
        projector_options=opts,
        on_failure="unbounded",
    )
    soft.reset(seed=0, options=start)
    for _ in range(12):
        _, _, _, _, info = soft.step(a)
    assert info["qp_status"] == "failed"
    assert info["corrected_action"].max() > 1.0  # the unbounded ADR action, outside the box
    assert info["constraint_violation"] <= TOL


def test_safety_time_counts_every_corrected_step():
    env = ADRSafetyWrapper(gym.make("adrctl/KeepStraight-v0"))
    env.reset(seed=0)
    for _ in range(10):
        env.step(env.action_space.sample())
    assert env.safety_calls == 10
    assert 0.0 < env.safety_seconds < 10.0


def _stage_measure(plan, t, x, a):
    """(||Na a + Ns x + n1||, a size for the round-off) of absolute step t's stacked rows."""
    k = t - plan.t0
    if not 0 <= k < plan.horizon:
        return 0.0, 1.0
    Na, Ns, n1 = plan.Na[k], plan.Ns[k], plan.n1[k]
    size = 1.0 + np.abs(Na) @ np.abs(a) + np.abs(Ns) @ np.abs(x) + np.abs(n1)
    return float(np.linalg.norm(Na @ a + Ns @ x + n1)), float(np.max(size, initial=1.0))


def _face_policy(space, rng):
    """Random actions, a third of their entries on the faces of a bounded Box, and often
    a3 = a4 on one face (the ADR action then lies outside by round-off only)."""
    a = _policy(space, rng, np.float64)
    if np.all(np.isfinite(space.low)):
        on = rng.random(a.shape) < 0.33
        a[on] = np.where(rng.random(a.shape) < 0.5, space.low, space.high)[on]
        if rng.random() < 0.3:
            a[3:5] = space.low[3] if rng.random() < 0.5 else space.high[3]
    return a


@pytest.mark.parametrize(("env_id", "variant", "bounds"), CASES)
def test_adr_residual_is_the_stacked_residual_at_the_executed_action(env_id, variant, bounds):
    env = ADRSafetyWrapper(gym.make(env_id, variant=variant, action_bounds=bounds))
    base = env.unwrapped
    rng = np.random.default_rng(11)
    zeros = 0
    for ep in range(4):
        env.reset(seed=ep)
        for _ in range(26):
            x, t = base.state.copy(), base.t
            _, _, _, _, info = env.step(_face_policy(env.action_space, rng))
            measured, size = _stage_measure(env.plan, t, x, info["corrected_action"])
            assert abs(info["adr_residual"] - measured) <= 1e-12 * size
            k = t - env.plan.t0
            if env.plan.H[k].shape[0] == 0 and info["qp_status"] in {"unbounded", "inside"}:
                assert info["adr_residual"] == 0.0  # full row rank: identically zero
                zeros += 1
    assert zeros >= 4 * 20


@pytest.mark.parametrize("variant", ["openai", "mpe2"])
def test_adr_residual_reports_an_infeasible_posted_constraint(variant):
    # p_x(x_11) = 5, posted at t = 10: out of one step's reach in mpe2 (the action cannot move
    # the position in the same step), met exactly in openai (unbounded actions).
    env = ADRSafetyWrapper(gym.make("adrctl/KeepStraight-v0", variant=variant, action_bounds=None))
    base = env.unwrapped
    rng = np.random.default_rng(12)
    env.reset(seed=3)
    for _ in range(10):
        env.step(_policy(env.action_space, rng))
    base.post_constraints(
        LinearConstraints([np.eye(4)[:1]], [np.zeros((1, 5))], [np.array([-5.0])]), t0=11
    )
    x = base.state.copy()
    _, _, _, _, info = env.step(_policy(env.action_space, rng))
    measured, size = _stage_measure(env.plan, 10, x, info["corrected_action"])
    assert abs(info["adr_residual"] - measured) <= 1e-12 * size
    if variant == "mpe2":
        assert info["adr_residual"] > 1.0
        assert info["adr_residual"] == pytest.approx(info["constraint_violation"], rel=1e-12)
        assert info["adr_residual"] == pytest.approx(abs(base.state[0] - 5.0), rel=1e-12)
    else:
        assert info["adr_residual"] <= 1e-12 and info["constraint_violation"] <= 1e-12


@pytest.mark.parametrize(("env_id", "variant", "bounds"), CASES)
def test_every_step_executes_exactly_what_the_plan_and_the_projection_give(env_id, variant, bounds):
    # The wrapper's shortcuts (rank-0 stages, actions already in the box) against the
    # definition: plan.correct, then correct_bounded when bounded, computed before the step.
    from adrctl.solvers.safety import correct_bounded

    env = ADRSafetyWrapper(gym.make(env_id, variant=variant, action_bounds=bounds), lookahead=False)
    base = env.unwrapped
    rng = np.random.default_rng(13)
    statuses, near = set(), 0
    for ep in range(4):
        env.reset(seed=ep)
        for _ in range(26):
            a = _face_policy(env.action_space, rng).astype(np.float32)
            x, t = base.state.copy(), base.t
            if env.projector is None:
                expected = env.plan.correct(t, x, a)
            else:
                ref = correct_bounded(env.plan, t, x, a, env.projector)
                expected = ref.action
                near += 0.0 < env.projector.gap(ref.unbounded_action) <= env.projector.tol
            _, _, _, _, info = env.step(a)
            np.testing.assert_array_equal(info["corrected_action"], expected)
            np.testing.assert_array_equal(info["policy_action"], a.astype(np.float64))
            if env.projector is not None:
                assert (info["qp_status"] == "inside") == ref.projection.inside
                if not ref.projection.inside:
                    assert info["adr_residual"] == ref.residual
            statuses.add(info["qp_status"])
    if bounds is None:
        assert statuses == {"unbounded"}
    else:  # some ADR actions lay outside the box by round-off: "inside" (within tol) as well
        assert "inside" in statuses and statuses <= {"inside", "optimal"} and near > 0


class _Recorder(gym.Wrapper):
    """A pass-through wrapper (not an action wrapper) that keeps the actions it receives."""

    def __init__(self, env):
        super().__init__(env)
        self.received = []

    def step(self, action):
        self.received.append(action)
        return self.env.step(action)


def test_corrected_action_in_info_is_the_new_array_sent_to_the_environment():
    for bounds in ((0.0, 1.0), None):
        recorder = _Recorder(gym.make("adrctl/KeepStraight-v0", action_bounds=bounds))
        env = ADRSafetyWrapper(recorder)
        env.reset(seed=4)
        a = np.array([0.1, 0.9, 0.4, 0.6, 0.3], dtype=np.float32)
        infos = [env.step(a)[4] for _ in range(8)]  # constrained and pass-through stages
        for i, info in enumerate(infos):
            assert info["corrected_action"] is recorder.received[i]
            assert info["corrected_action"].dtype == np.float64
            assert not np.shares_memory(info["corrected_action"], info["policy_action"])
            assert not np.shares_memory(info["corrected_action"], a)
            assert not any(
                np.shares_memory(info["corrected_action"], other["corrected_action"])
                for other in infos[:i]
            )
        np.testing.assert_array_equal(infos[7]["corrected_action"], a.astype(np.float64))


@pytest.mark.parametrize("bounds", [(0.0, 1.0), None])
@pytest.mark.parametrize("steps", [0, 7])  # a constrained stage, and a pass-through one
def test_bad_actions_and_states_raise_naming_the_argument_at_every_stage(bounds, steps):
    env = ADRSafetyWrapper(gym.make("adrctl/KeepStraight-v0", action_bounds=bounds))
    env.reset(seed=5)
    for _ in range(steps):
        env.step(np.full(5, 0.5))
    bad = [
        (np.array([0.5, np.nan, 0.5, 0.5, 0.5]), r"action: expected finite values.*\(1,\)"),
        (np.array([0.5, 0.5, 0.5, np.inf, 0.5], dtype=np.float32), "action: expected finite"),
        (np.zeros(4), r"action: expected shape \(5,\), got \(4,\)"),
        (np.zeros((1, 5)), r"action: expected shape \(5,\), got \(1, 5\)"),
        (np.zeros(5, dtype=complex), "action: expected a real array, got dtype complex128"),
        ("abcde", "action: expected a real array"),
        ([0.5, 0.5, None, 0.5, 0.5], "action: expected"),
    ]
    for action, message in bad:
        with pytest.raises(DimensionError, match=message):
            env.step(action)
    assert env.unwrapped.t == steps  # nothing was executed
    listed = env.correct([0.5, 0.5, 0.5, 0.5, 0.5])[1].action
    np.testing.assert_array_equal(listed, env.correct(np.full(5, 0.5))[1].action)
    np.testing.assert_array_equal(
        env.correct(np.full(5, 1, dtype=np.int64))[1].action, env.correct(np.ones(5))[1].action
    )
    env.unwrapped.state = np.array([0.0, np.nan, 0.0, 0.0])
    with pytest.raises(DimensionError, match=r"^env\.unwrapped\.state: expected finite"):
        env.step(np.full(5, 0.5))
    env.unwrapped.state = np.zeros(3)
    with pytest.raises(DimensionError, match=r"^env\.unwrapped\.state: expected shape \(4,\)"):
        env.step(np.full(5, 0.5))


def test_a_state_of_the_wrong_shape_at_reset_names_the_envs_state():
    from adrctl.rl.envs.keep_straight import KeepStraightEnv

    class Column(KeepStraightEnv):
        def reset(self, *, seed=None, options=None):
            out = super().reset(seed=seed, options=options)
            self.state = self.state.reshape(4, 1)
            return out

    env = ADRSafetyWrapper(Column())
    with pytest.raises(
        DimensionError, match=r"^env\.unwrapped\.state: expected shape \(4,\), got \(4, 1\)"
    ):
        env.reset(seed=0)


def test_huge_finite_actions_pass_unchanged_where_nothing_is_constrained():
    env = ADRSafetyWrapper(gym.make("adrctl/KeepStraight-v0", action_bounds=None))
    env.reset(seed=6)
    for _ in range(7):
        env.step(np.zeros(5))
    huge = np.array([1e300, -1e300, 1e300, 1e300, 0.0])  # its squared sums overflow
    policy, c = env.correct(huge)
    np.testing.assert_array_equal(c.action, huge)
    assert c.violation == 0.0 and c.status == "pass" and c.action is not policy


# ---------------------------------------------------------------------------------------------
# The lookahead on the intermediate station (issue 10): oracle = bounded least squares
# ---------------------------------------------------------------------------------------------


def _station_minimum(base, x, t):
    """Smallest station error reachable from x at step t with actions in [0, 1]^5 (lsq_linear)."""
    d = base.dynamics
    moves = base.at - t
    X = np.zeros((4, moves * 5))
    xc = x.copy()
    for j in range(moves):
        X = d.Fs @ X
        X[:, j * 5 : (j + 1) * 5] += d.Fa
        xc = d.Fs @ xc + d.f1
    target = base.goal + base.offset
    M, c = X[:2], xc[:2] - target
    res = lsq_linear(M, -c, bounds=(0.0, 1.0), tol=1e-13, max_iter=5000)
    return float(np.linalg.norm(M @ res.x + c))


def station_errors(episodes=60, seed=0, announce_at=0):
    """Station error |p(x_12) - station| per episode: no wrapper, one step, lookahead, minimum."""
    out = {"none": [], "one-step": [], "lookahead": [], "minimum": []}
    envs = {
        "none": IntermediateStationEnv(announce_at=announce_at),
        "one-step": ADRSafetyWrapper(
            IntermediateStationEnv(announce_at=announce_at), lookahead=False
        ),
        "lookahead": ADRSafetyWrapper(IntermediateStationEnv(announce_at=announce_at)),
    }
    for ep in range(episodes):
        for name, env in envs.items():
            rng = np.random.default_rng(seed + ep)  # the same random policy for every mode
            env.reset(seed=seed + ep)
            base = env.unwrapped
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConstraintMissWarning)
                for t in range(base.at):
                    if name == "lookahead" and t == announce_at:
                        out["minimum"].append(_station_minimum(base, base.state, t))
                    _, _, _, _, info = env.step(rng.uniform(0, 1, 5).astype(np.float32))
            out[name].append(info["constraint_violation"])
    return {k: np.array(v) for k, v in out.items()}


@pytest.mark.parametrize("announce_at", [0, 5])
def test_lookahead_reaches_the_bounded_minimum_at_the_station_in_every_episode(announce_at):
    errors = station_errors(60, seed=1000, announce_at=announce_at)
    # Every episode: the lookahead reaches the smallest station error reachable in the box
    # from the state at which the station became known; the other two do not.
    np.testing.assert_allclose(errors["lookahead"], errors["minimum"], atol=1e-6, rtol=0)
    assert np.all(errors["one-step"] >= errors["minimum"] - 1e-9)
    assert np.mean(errors["one-step"] - errors["lookahead"]) > 0.1
    assert np.mean(errors["none"] - errors["lookahead"]) > 0.1


def test_lookahead_wrapper_reports_the_reachable_violation_and_warns_once_on_a_miss():
    env = ADRSafetyWrapper(IntermediateStationEnv())
    start = {"agent": [-1.0, -1.0], "goal": [1.0, 1.0]}  # station (1.3, 1.3): out of reach
    _, info = env.reset(seed=0, options=start)
    assert info["safety_status"] == "reset" and info["violation_to_go"] > 0.1
    best = _station_minimum(env.unwrapped, env.unwrapped.state, 0)
    assert info["violation_to_go"] == pytest.approx(best, abs=1e-6)
    with pytest.warns(ConstraintMissWarning, match="action bounds force it") as caught:
        for _ in range(12):
            _, _, _, _, info = env.step(np.full(5, 0.5, dtype=np.float32))
            assert info["safety_status"] == "infeasible"
            assert info["violation_to_go"] == pytest.approx(best, abs=1e-6)
    assert len([w for w in caught if issubclass(w.category, ConstraintMissWarning)]) == 1
    assert info["constraint_violation"] == pytest.approx(best, abs=1e-6)
    quiet = ADRSafetyWrapper(IntermediateStationEnv(), warn_on_miss=False)
    quiet.reset(seed=0, options=start)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConstraintMissWarning)
        for _ in range(12):
            assert quiet.step(np.full(5, 0.5, dtype=np.float32))[4]["safety_status"] == "infeasible"


F32_MAX = float(np.finfo(np.float32).max)


@pytest.mark.parametrize("lookahead", [True, False])
@pytest.mark.parametrize("env_id", list(adrctl.rl.ENV_IDS))
def test_float32_max_and_1e300_actions_are_executed_inside_the_box_never_outside(env_id, lookahead):
    env = ADRSafetyWrapper(gym.make(env_id), lookahead=lookahead)
    rng = np.random.default_rng(21)
    huge = [
        np.full(5, F32_MAX, dtype=np.float32),
        np.array([F32_MAX, -F32_MAX, F32_MAX, -F32_MAX, 0.5], dtype=np.float32),
        np.array([1e300, -1e300, 1e300, 1e300, -1e300]),
        np.array([1e300, 0.3, -1e300, 0.7, 1e16]),
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConstraintMissWarning)
        for ep in range(2):
            env.reset(seed=ep)
            for t in range(26):
                a = huge[int(rng.integers(len(huge)))]
                _, _, _, _, info = env.step(a)
                executed = info["corrected_action"]
                assert np.isfinite(executed).all()
                assert executed.min() >= -1e-8 and executed.max() <= 1 + 1e-8, (t, executed)
                assert info["safety_status"] in {"pass", "projected", "lookahead", "infeasible"}
                if "Straight" in env_id and info["constrained"]:
                    assert info["constraint_violation"] <= 1e-9  # v_y = 0 stays reachable


@pytest.mark.parametrize("env_id", list(adrctl.rl.ENV_IDS))
def test_lookahead_wrapper_executes_the_safety_layers_action(env_id):
    # The wrapper adds nothing to the layer: a layer built by hand from the same remaining
    # constraints gives the executed action (to the solver's round-off: warm starts differ).
    from adrctl.models.timeline import constraints_tail
    from adrctl.solvers import Box, SafetyLayer

    env = ADRSafetyWrapper(gym.make(env_id))
    base = env.unwrapped
    rng = np.random.default_rng(17)
    statuses = set()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConstraintMissWarning)
        for ep in range(3):
            env.reset(seed=ep)
            mine = SafetyLayer(
                base.dynamics, constraints_tail(base.constraints, 0), Box(0.0, 1.0, (5,))
            )
            for _ in range(26):
                a = rng.uniform(0, 1, 5).astype(np.float32)
                expected = mine.correct(base.t, base.state.copy(), a.astype(np.float64))
                _, _, _, _, info = env.step(a)
                np.testing.assert_allclose(info["corrected_action"], expected.action, atol=1e-9)
                assert info["safety_status"] == expected.status
                assert info["violation_to_go"] == pytest.approx(expected.violation_to_go, abs=1e-9)
                statuses.add(info["safety_status"])
    assert "lookahead" in statuses


def test_reset_info_carries_the_step_keys_in_vector_envs():
    vec = gym.vector.SyncVectorEnv([_make("openai", "adrctl/IntermediateStation-v0")] * 2)
    try:
        _, info = vec.reset(seed=0)
        keys = ("policy_action", "corrected_action", "constraint_violation", "violation_to_go")
        for key in (*keys, "safety_status"):
            assert key in info and info[f"_{key}"].all(), key
        assert info["corrected_action"].shape == (2, 5)
        assert list(info["safety_status"]) == ["reset", "reset"]
        _, _, _, _, step = vec.step(np.full((2, 5), 0.5, dtype=np.float32))
        assert {*keys, "safety_status"} <= set(step)
    finally:
        vec.close()


_H = 6


class _InPlaceTargetEnv(gym.Env):
    """x' = x + a; terminal x_T = target, a new target written into `g1T` in place at every
    reset and announced with `constraints_version`, as the README asks for in-place changes."""

    def __init__(self):
        from adrctl.models import LinearDynamics

        self.dynamics = LinearDynamics(Fs=np.eye(2), Fa=np.eye(2), f1=np.zeros(2))
        z = [np.zeros((0, 2))] * _H
        self.constraints = LinearConstraints(z, z, [np.zeros(0)] * _H, np.eye(2), np.zeros(2))
        self.constraints_version = 0
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (2,))
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,))
        self.t, self.state, self.target = 0, np.zeros(2), np.zeros(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.state = 0, np.zeros(2)
        self.target = self.np_random.uniform(-1, 1, 2)
        g1T = -self.target
        g1T.setflags(write=False)
        self.constraints.g1T = g1T
        self.constraints_version += 1
        return self.state.copy(), {}

    def step(self, a):
        self.state = self.state + np.asarray(a, float)
        self.t += 1
        return self.state.copy(), 0.0, False, self.t >= _H, {}


def test_an_in_place_change_announced_at_reset_is_planned_every_episode():
    # the (constraints, dynamics, t) shortcut skipped the re-plan when the change came at the
    # step of the last plan (every reset at t = 0): from episode 2 on the old target was met
    env = ADRSafetyWrapper(_InPlaceTargetEnv())
    for episode in range(3):
        env.reset(seed=episode)
        for _ in range(_H):
            info = env.step(np.zeros(2))[4]
        u = env.unwrapped
        np.testing.assert_allclose(u.state, u.target, rtol=0, atol=1e-12)
        assert info["safety_status"] == "exact"


def test_a_new_constraints_object_re_plans_also_in_an_env_with_a_version():
    # particle envs have constraints_version; assigning a new object without incrementing it
    # was ignored (the README says a new object re-plans)
    from adrctl.models.timeline import place_constraints

    rng = np.random.default_rng(0)
    env = ADRSafetyWrapper(gym.make("adrctl/KeepStraight-v0", action_bounds=None))
    env.reset(seed=0)
    u = env.unwrapped
    for _ in range(3):
        env.step(rng.uniform(0, 1, 5))
    posted = LinearConstraints(
        [], [], [], np.array([[1.0, 0, 0, 0]]), np.array([-0.5]), nx=4, nu=5
    )  # p_x = 0.5, posted on the time line as the terminal row of a tail from t0 = 10
    u.constraints = place_constraints(u.constraints, posted, 10)
    for _ in range(3, 10):
        info = env.step(rng.uniform(0, 1, 5))[4]
    assert u.t == 10 and abs(u.state[0] - 0.5) <= 1e-12
    assert info["safety_status"] == "exact" and env.plan.t0 == 3


def test_a_constant_version_of_a_nonlinear_env_keeps_the_layers_prediction():
    # the nonlinear branch never recorded the version: the layer was reset at every step
    calls = {"n": 0}
    env = ADRSafetyWrapper(gym.make("adrctl/PlanarQuadrotor-v0"))
    env.unwrapped.constraints_version = 0
    reset = env.nonlinear.reset

    def counting():
        calls["n"] += 1
        reset()

    env.nonlinear.reset = counting
    env.reset(seed=0)
    for _ in range(20):
        env.step(np.full(2, 2.0))
    assert calls["n"] == 1


def test_a_second_safety_wrapper_below_and_a_non_env_are_refused():
    # two wrappers with other options: info["corrected_action"] was 0.94 off the executed one
    inner = ADRSafetyWrapper(gym.make("adrctl/IntermediateStation-v0"))
    with pytest.raises(ConfigError, match="env: expected no ADRSafetyWrapper below this one"):
        ADRSafetyWrapper(gym.wrappers.RecordEpisodeStatistics(inner), lookahead=False)
    from stable_baselines3.common.vec_env import DummyVecEnv

    for bad in (
        None,
        "adrctl/KeepStraight-v0",
        DummyVecEnv([lambda: gym.make("adrctl/KeepStraight-v0")]),
    ):
        with pytest.raises(ModelError, match=r"env: expected a gymnasium Env, got \w+ \(for vec"):
            ADRSafetyWrapper(bad)  # type: ignore[arg-type]


def test_a_non_integer_env_time_is_named_as_the_envs():
    env = ADRSafetyWrapper(gym.make("adrctl/KeepStraight-v0"))
    env.reset(seed=0)
    for bad in (1.5, "3", None):
        env.unwrapped.t = bad  # type: ignore[attr-defined]
        with pytest.raises(DimensionError, match=r"^env\.unwrapped\.t: expected an integer"):
            env.step(np.zeros(5, np.float32))
