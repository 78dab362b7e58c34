"""The paper's particle-world environments: API, physics, rewards and constraint bookkeeping."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import adrctl.rl
from adrctl.errors import DimensionError, ModelError
from adrctl.models import LinearConstraints, intermediate_station, keep_straight, particle
from adrctl.rl.envs import (
    IntermediateStationEnv,
    KeepStraightEnv,
    ResetNeededError,
    constraints_tail,
    empty_constraints,
    place_constraints,
)

ENVS = [KeepStraightEnv, IntermediateStationEnv]
VARIANTS = ["openai", "mpe2"]
# check_env's advice about infinite bounds and non-normalised action boxes is expected here.
EXPECTED_WARNINGS = ("infinity", "symmetric and normalized")


@pytest.mark.parametrize("env_id", list(adrctl.rl.ENV_IDS))
@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("bounds", [(0.0, 1.0), None])
def test_env_passes_gymnasium_env_checker(env_id, variant, bounds):
    env = gym.make(env_id, variant=variant, action_bounds=bounds)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    unexpected = [
        str(w.message) for w in caught if not any(e in str(w.message) for e in EXPECTED_WARNINGS)
    ]
    assert unexpected == []
    assert env.spec.max_episode_steps == 26


def test_spaces_are_mpe_continuous_actions_and_float32_observations():
    env = KeepStraightEnv()
    assert env.action_space == gym.spaces.Box(0.0, 1.0, (5,), np.float32)
    assert env.observation_space.shape == (4,) and env.observation_space.dtype == np.float32
    free = KeepStraightEnv(action_bounds=None).action_space
    assert np.all(np.isneginf(free.low)) and np.all(np.isposinf(free.high))


@pytest.mark.parametrize("cls", ENVS)
@pytest.mark.parametrize("variant", VARIANTS)
def test_env_step_equals_the_symbolic_model_step(cls, variant):
    env = cls(variant=variant, action_bounds=None)
    model = particle(variant)
    rng = np.random.default_rng(1)
    env.reset(seed=0)
    for a in rng.uniform(-2.0, 2.0, size=(26, 5)):
        x = env.state.copy()
        obs, *_ = env.step(a)
        expected = model.step(x, a)
        np.testing.assert_allclose(env.state, expected, rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(
            obs, np.concatenate([expected[2:], env.goal - expected[:2]]), rtol=1e-6, atol=1e-7
        )
    assert env.unwrapped.model.name == f"particle_{variant}"


def test_float64_actions_are_used_exactly_not_rounded_to_float32():
    env = KeepStraightEnv()
    env.reset(seed=3)
    x0 = env.state.copy()
    a = np.array([0.0, 0.5 + 1e-12, 0.25, 0.1 + 3e-13, 0.7])
    env.step(a)
    d = env.dynamics
    np.testing.assert_array_equal(env.state, d.Fs @ x0 + d.Fa @ a + d.f1)
    assert not np.array_equal(env.state, d.Fs @ x0 + d.Fa @ a.astype(np.float32) + d.f1)


@pytest.mark.parametrize("cls", ENVS)
def test_reset_starts_at_rest_with_agent_and_goal_in_the_unit_square(cls):
    env = cls()
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        x = env.state
        assert x.dtype == np.float64 and env.t == 0
        assert np.all(np.abs(x[:2]) <= 1.0) and np.all(np.abs(env.goal) <= 1.0)
        np.testing.assert_array_equal(x[2:], 0.0)
        np.testing.assert_allclose(obs, np.concatenate([x[2:], env.goal - x[:2]]), rtol=1e-6)
    obs, _ = env.reset(options={"agent": [0.5, -0.5], "goal": [0.0, 0.25]})
    np.testing.assert_array_equal(env.state, [0.5, -0.5, 0.0, 0.0])
    np.testing.assert_allclose(obs, [0.0, 0.0, -0.5, 0.75])


@pytest.mark.parametrize("cls", ENVS)
def test_episode_truncates_after_26_steps_and_then_needs_a_reset(cls):
    env = cls()
    with pytest.raises(ResetNeededError, match="reset"):
        env.step(np.zeros(5))
    env.reset(seed=0)
    flags = [env.step(env.action_space.sample())[2:4] for _ in range(26)]
    assert flags[:-1] == [(False, False)] * 25 and flags[-1] == (False, True)
    with pytest.raises(ResetNeededError, match="26 steps"):
        env.step(np.zeros(5))


def test_keep_straight_rewards_and_violation_follow_appendix_b():
    env = KeepStraightEnv(variant="openai")
    rng = np.random.default_rng(2)
    env.reset(seed=5)
    for t in range(1, 27):
        a = rng.uniform(0.0, 1.0, size=5)
        _, reward, _, _, info = env.step(a)
        x, goal = env.state, env.goal
        terms = info["reward_terms"]
        assert set(terms) == {"goal", "keep", "control"}
        assert terms["goal"] == pytest.approx(-np.sum((x[:2] - goal) ** 2), rel=1e-14)
        assert terms["control"] == pytest.approx(-0.01 * np.sum(a**2), rel=1e-14)
        assert reward == pytest.approx(sum(terms.values()), rel=1e-14)
        constrained = 1 <= t <= 5
        assert info["constrained"] is constrained
        assert terms["keep"] == pytest.approx(-1e4 * x[3] ** 2 if constrained else 0.0, rel=1e-14)
        assert info["constraint_violation"] == pytest.approx(
            abs(x[3]) if constrained else 0.0, rel=1e-14
        )
        assert (info["constraint_violation"] > 0) is constrained  # random actions: v_y != 0


def test_keep_straight_constraints_are_the_task_schedule():
    env = KeepStraightEnv()
    env.reset(seed=0)
    ref = keep_straight(env.model).linearize()
    assert [env.constraints.count(t) for t in range(27)] == [ref.count(t) for t in range(27)]
    for t in range(26):
        np.testing.assert_array_equal(env.constraints.Gs[t], ref.Gs[t])


@pytest.mark.parametrize("variant", VARIANTS)
def test_intermediate_station_rewards_and_violation_at_t12_only(variant):
    env = IntermediateStationEnv(variant=variant)
    rng = np.random.default_rng(3)
    env.reset(seed=7)
    goal = env.goal.copy()
    for t in range(1, 27):
        a = rng.uniform(0.0, 1.0, size=5)
        _, reward, _, _, info = env.step(a)
        x = env.state
        terms = info["reward_terms"]
        assert set(terms) == {"goal", "pass", "control"}
        miss = (x[:2] - goal) - np.array([0.3, 0.3])
        assert terms["pass"] == pytest.approx(-1e4 * miss @ miss if t == 12 else 0.0, rel=1e-14)
        assert env.station_reward(x) == pytest.approx(-1e4 * miss @ miss, rel=1e-14)
        assert info["constraint_violation"] == pytest.approx(
            np.linalg.norm(miss) if t == 12 else 0.0, rel=1e-14
        )
        assert info["constrained"] is (t == 12)
        assert reward == pytest.approx(sum(terms.values()), rel=1e-14)


@pytest.mark.parametrize("at", [12, 26])
def test_intermediate_station_constraint_is_rebuilt_at_reset_from_the_goal(at):
    env = IntermediateStationEnv(at=at, offset=(0.3, -0.7))
    seen = []
    for seed in (0, 1):
        env.reset(seed=seed)
        lc = env.constraints
        ref = intermediate_station(env.model, env.goal, offset=(0.3, -0.7), at=at).linearize()
        assert [lc.count(t) for t in range(27)] == [2 if t == at else 0 for t in range(27)]
        for t in range(26):
            np.testing.assert_array_equal(lc.Gs[t], ref.Gs[t])
            np.testing.assert_array_equal(lc.Ga[t], ref.Ga[t])
            np.testing.assert_array_equal(lc.g1[t], ref.g1[t])
        np.testing.assert_array_equal(lc.GsT, ref.GsT)
        np.testing.assert_array_equal(lc.g1T, ref.g1T)
        seen.append((lc.g1[at] if at < 26 else lc.g1T).copy())
    assert not np.array_equal(*seen)


def test_announced_station_arrives_after_step_k_as_a_sudden_constraint():
    env = IntermediateStationEnv(announce_at=4)
    known = IntermediateStationEnv()
    env.reset(seed=11)
    known.reset(seed=11)
    v0 = env.constraints_version
    for t in range(1, 13):
        assert env.constraints.count(12) == (2 if t > 4 else 0)
        _, _, _, _, info = env.step(np.full(5, 0.3))
        _, _, _, _, ref = known.step(np.full(5, 0.3))
        assert env.constraints_version == v0 + (t >= 4)
    assert env.constraints_posted_at == 4
    np.testing.assert_array_equal(env.constraints.g1[12], known.constraints.g1[12])
    assert info["constraint_violation"] == ref["constraint_violation"] > 0
    with pytest.raises(ModelError, match="announce_at"):
        IntermediateStationEnv(announce_at=12)


def test_posted_constraints_land_on_the_absolute_time_line_and_are_reported_when_completed():
    env = KeepStraightEnv()
    env.reset(seed=0)
    for _ in range(8):
        env.step(np.full(5, 0.5))
    # a1 - a2 = 0.2 on the action of stage 9, and v_x = 0 on the state x_11 (stage 11)
    Gs = [np.zeros((0, 4)), np.zeros((1, 4)), np.zeros((0, 4)), np.eye(4)[2:3]]
    Ga = [np.zeros((0, 5)), np.array([[0, 1.0, -1.0, 0, 0]]), np.zeros((0, 5)), np.zeros((1, 5))]
    g1 = [np.zeros(0), np.array([-0.2]), np.zeros(0), np.zeros(1)]
    version = env.constraints_version
    env.post_constraints(LinearConstraints(Gs, Ga, g1), t0=8)
    assert env.constraints_version == version + 1 and env.constraints_posted_at == 8
    assert [env.constraints.count(t) for t in range(8, 12)] == [0, 1, 0, 1]
    reports = []
    for _ in range(4):
        a = np.array([0.0, 0.7, 0.1, 0.5, 0.5])
        x = env.state.copy()
        _, _, _, _, info = env.step(a)
        reports.append((info["constrained"], info["constraint_violation"], x, env.state.copy()))
    assert [r[0] for r in reports] == [False, True, True, False]
    assert reports[1][1] == pytest.approx(abs(0.6 - 0.2), rel=1e-14)  # stage 9, action
    assert reports[2][1] == pytest.approx(abs(reports[2][3][2]), rel=1e-14)  # x_11's v_x
    tail = env.remaining_constraints()
    assert tail.horizon == 26 - 12


def test_post_constraints_rejects_the_past_and_the_current_determined_state():
    env = KeepStraightEnv()
    env.reset(seed=0)
    env.step(np.zeros(5))
    env.step(np.zeros(5))
    one = LinearConstraints([np.eye(4)[3:4]], [np.zeros((1, 5))], [np.zeros(1)])
    with pytest.raises(DimensionError, match=r"t0: expected a time step in 2\.\.26"):
        env.post_constraints(one, t0=1)
    with pytest.raises(DimensionError, match="already determined"):
        env.post_constraints(one, t0=2)
    with pytest.raises(DimensionError, match="horizon of at most"):
        env.post_constraints(constraints_tail(env.constraints, 0), t0=3)
    env.post_constraints(one, t0=3)  # the next state is still open
    assert env.constraints.count(3) == 2


def test_place_constraints_maps_a_posted_terminal_to_a_state_only_stage():
    base = empty_constraints(10, 4, 5)
    posted = LinearConstraints(
        [np.zeros((0, 4))] * 3, [np.zeros((0, 5))] * 3, [np.zeros(0)] * 3, np.eye(4)[:2], [1.0, 2.0]
    )
    mid = place_constraints(base, posted, 4)
    np.testing.assert_array_equal(mid.Gs[7], np.eye(4)[:2])
    np.testing.assert_array_equal(mid.Ga[7], np.zeros((2, 5)))
    np.testing.assert_array_equal(mid.g1[7], [1.0, 2.0])
    end = place_constraints(base, posted, 7)
    np.testing.assert_array_equal(end.GsT, np.eye(4)[:2])
    assert constraints_tail(end, 7).horizon == 3


@pytest.mark.parametrize("cls", ENVS)
def test_env_pickles_midway_and_continues_identically(cls):
    env = cls(variant="mpe2")
    env.reset(seed=4)
    for _ in range(5):
        env.step(np.full(5, 0.2))
    clone = pickle.loads(pickle.dumps(env))
    a = np.array([0.1, 0.9, 0.3, 0.2, 0.8])
    for _ in range(10):
        out, ref = clone.step(a), env.step(a)
        np.testing.assert_array_equal(out[0], ref[0])
        assert out[1:4] == ref[1:4]
    np.testing.assert_array_equal(clone.model.step(env.state, a), env.model.step(env.state, a))


def test_bad_arguments_raise_typed_errors_naming_them():
    with pytest.raises(ModelError, match="variant"):
        KeepStraightEnv(variant="pettingzoo")
    with pytest.raises(ModelError, match="render_mode"):
        KeepStraightEnv(render_mode="human")
    with pytest.raises(ModelError, match="action_bounds"):
        KeepStraightEnv(action_bounds=(1.0, 0.0))
    # non-integer states were truncated (1.5 -> 1), a bare number was a TypeError, bounds of
    # the wrong size were numpy's broadcast error
    with pytest.raises(ModelError, match=r"steps: expected integer states 1\.\.26, got \[1\.5\]"):
        KeepStraightEnv(steps=[1.5])
    with pytest.raises(ModelError, match="steps: expected the constrained states"):
        KeepStraightEnv(steps=5)
    with pytest.raises(DimensionError, match=r"action_bounds\[0\]: expected a number or shape"):
        KeepStraightEnv(action_bounds=(np.zeros(4), 1.0))
    with pytest.raises(DimensionError, match=r"action_bounds\[1\]: expected numbers or infin"):
        KeepStraightEnv(action_bounds=(0.0, np.nan))
    env = KeepStraightEnv()
    env.reset(seed=0)
    with pytest.raises(DimensionError, match=r"action: expected shape \(5,\), got \(4,\)"):
        env.step(np.zeros(4))
    with pytest.raises(ModelError, match="options"):
        env.reset(options={"start": [0, 0]})


@pytest.mark.parametrize("env_id", sorted(i for i in gym.registry if i.startswith("adrctl/")))
def test_every_env_takes_render_mode_none_and_refuses_others_as_a_type_error(env_id):
    """`render_mode=None` is accepted everywhere; another mode is a `RenderModeError`, a
    `ModelError` and a `TypeError` (what SB3's make_vec_env falls back on); `render()` warns
    and returns None."""
    from adrctl.errors import RenderModeError

    env = gym.make(env_id, render_mode=None)
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="does not render"):
        assert env.unwrapped.render() is None
    for mode in ("rgb_array", "human"):
        with pytest.raises(RenderModeError, match=f"render_mode: expected None .*got '{mode}'"):
            gym.make(env_id, render_mode=mode)
    assert issubclass(RenderModeError, TypeError) and issubclass(RenderModeError, ModelError)


def test_sb3_make_vec_env_builds_the_wrapped_particle_envs_from_their_ids():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_util import make_vec_env

    from adrctl.rl import ADRSafetyWrapper

    for env_id in ("adrctl/KeepStraight-v0", "adrctl/IntermediateStation-v0"):
        venv = make_vec_env(env_id, n_envs=2, seed=0, wrapper_class=ADRSafetyWrapper)
        obs = venv.reset()
        assert obs.shape[0] == 2
        venv.step(np.full((2, 5), 0.5, dtype=np.float32))
        venv.close()


def test_nonlinear_envs_refuse_reset_options_other_than_the_state():
    env = gym.make("adrctl/PlanarQuadrotor-v0")
    with pytest.raises(
        ModelError, match=r"options: expected the key 'state' only, got \['agent'\]"
    ):
        env.reset(seed=0, options={"agent": (0, 0)})


def test_a_half_bounded_action_box_is_built_and_the_wrapper_keeps_its_bound():
    """`action_bounds=(0, inf)` was refused ("expected finite values") while None gives the
    fully infinite Box: a half-bounded space could not be made."""
    from adrctl.rl import ADRSafetyWrapper

    env = ADRSafetyWrapper(KeepStraightEnv(action_bounds=(0.0, np.inf)))
    assert np.all(env.action_space.low == 0) and np.all(np.isinf(env.action_space.high))
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(26):
        *_, info = env.step(rng.uniform(0.0, 2.0, 5))
        assert np.all(info["corrected_action"] >= -1e-9)
        assert info["constraint_violation"] <= 1e-12
