"""Reward shaping baseline: r_F,t = r_pass(s_t) - r_pass(s_{t-1}) for t = 1..12, phi(s_0) = 0."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import adrctl.rl  # noqa: F401  (registers the environments)
from adrctl.errors import ModelError
from adrctl.rl.envs import IntermediateStationEnv, KeepStraightEnv
from adrctl.rl.shaping import RewardShapingWrapper


def _r_pass(x, goal):
    d = np.array([0.3, 0.3]) - (x[:2] - goal)
    return -1e4 * float(d @ d)


def _paired_episode(seed, variant="openai"):
    """One episode of the shaped and the bare env under the same random actions."""
    shaped = RewardShapingWrapper(gym.make("adrctl/IntermediateStation-v0", variant=variant))
    bare = gym.make("adrctl/IntermediateStation-v0", variant=variant)
    shaped.reset(seed=seed)
    bare.reset(seed=seed)
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(26):
        a = rng.uniform(0, 1, 5).astype(np.float32)
        _, r_s, _, _, info_s = shaped.step(a)
        _, r_b, _, _, info_b = bare.step(a)
        rows.append((r_s, info_s, r_b, info_b, shaped.unwrapped.state.copy()))
    return rows, shaped.unwrapped.goal.copy()


@pytest.mark.parametrize("variant", ["openai", "mpe2"])
def test_shaped_reward_follows_the_formula_step_by_step(variant):
    rows, goal = _paired_episode(3, variant)
    phi_prev = 0.0  # phi(s_0) = 0
    for t, (r_s, info_s, r_b, info_b, x) in enumerate(rows, start=1):
        assert info_s["original_reward"] == r_b
        r_pass = info_b["reward_terms"]["pass"]
        if t <= 12:
            phi = _r_pass(x, goal)
            r_F = phi - phi_prev
            phi_prev = phi
        else:
            r_F = 0.0
        assert info_s["shaping_reward"] == pytest.approx(r_F, rel=1e-12, abs=1e-9)
        assert r_s == pytest.approx(r_b - r_pass + r_F, rel=1e-12, abs=1e-9)
        if t != 12:
            assert r_pass == 0.0


def test_shaping_telescopes_to_the_station_penalty_and_keeps_the_return():
    rows, goal = _paired_episode(5)
    r_F = [info_s["shaping_reward"] for _, info_s, *_ in rows]
    r_pass_12 = rows[11][3]["reward_terms"]["pass"]
    assert r_pass_12 < -1.0  # random actions miss the station
    assert sum(r_F[:12]) == pytest.approx(r_pass_12, rel=1e-12)
    assert r_F[12:] == [0.0] * 14
    assert r_F[0] == pytest.approx(_r_pass(rows[0][4], goal), rel=1e-14)  # phi(s_0) = 0
    shaped_return = sum(r for r, *_ in rows)
    original_return = sum(r for _, _, r, *_ in rows)
    assert shaped_return == pytest.approx(original_return, rel=1e-12)
    # ... but spread over the first twelve steps instead of paid at t = 12
    assert rows[0][0] != pytest.approx(rows[0][2])


def test_potential_restarts_from_zero_at_every_reset():
    env = RewardShapingWrapper(IntermediateStationEnv())
    a = np.full(5, 0.5)
    for seed in (0, 1):
        env.reset(seed=seed)
        for _ in range(7):  # stop mid-shaping: the next episode must not see this phi
            _, _, _, _, info = env.step(a)
    env.reset(seed=2)
    _, _, _, _, info = env.step(a)
    assert info["shaping_reward"] == pytest.approx(
        env.unwrapped.station_reward(env.unwrapped.state), rel=1e-14
    )


def test_custom_potential_and_term_on_keep_straight():
    def phi(x):
        return -1e4 * float(x[3]) ** 2

    env = RewardShapingWrapper(KeepStraightEnv(), potential=phi, until=5, term="keep")
    env.reset(seed=4)
    rng = np.random.default_rng(4)
    shaping, states = [], []
    for _ in range(26):
        _, _, _, _, info = env.step(rng.uniform(0, 1, 5))
        shaping.append(info["shaping_reward"])
        states.append(env.unwrapped.state.copy())
    assert sum(shaping[:5]) == pytest.approx(phi(states[4]), rel=1e-12)
    assert shaping[5:] == [0.0] * 21


def test_shaping_needs_a_potential_and_the_reward_term():
    with pytest.raises(ModelError, match="potential"):
        RewardShapingWrapper(KeepStraightEnv())
    env = RewardShapingWrapper(KeepStraightEnv(), potential=lambda x: 0.0, until=3, term="pass")
    env.reset(seed=0)
    with pytest.raises(ModelError, match="'pass'"):
        env.step(np.zeros(5))


def test_without_a_term_the_shaping_is_added_to_the_reward_on_every_step():
    """Ng et al.'s form: r + φ(s_t) − φ(s_{t−1}); the shaping sums to φ(s_T)."""

    def phi(x):
        return -float(x[0] ** 2 + x[1] ** 2)

    plain, shaped = KeepStraightEnv(), RewardShapingWrapper(KeepStraightEnv(), potential=phi)
    plain.reset(seed=3)
    shaped.reset(seed=3)
    rng = np.random.default_rng(3)
    total = 0.0
    for _ in range(26):
        a = rng.uniform(0, 1, 5)
        _, r, _, _, _ = plain.step(a)
        _, rs, _, _, info = shaped.step(a)
        assert rs == pytest.approx(r + info["shaping_reward"], rel=1e-12, abs=1e-12)
        assert info["original_reward"] == r
        total += info["shaping_reward"]
    assert total == pytest.approx(phi(shaped.unwrapped.state), rel=1e-12)


def test_the_station_declares_its_potential_step_and_term():
    env = IntermediateStationEnv()
    env.reset(seed=0)
    x = env.state.copy()
    assert env.shaping_potential(x) == env.station_reward(x)
    assert (env.shaping_until, env.shaping_term) == (env.at, "pass")
