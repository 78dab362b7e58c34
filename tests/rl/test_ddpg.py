"""DDPG: defaults, acting, update schedule, state round trip, episode loop, learning."""

from __future__ import annotations

import io
from dataclasses import replace
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from adrctl.errors import ConfigError, DimensionError
from adrctl.rl.ddpg import DDPG, DDPGConfig, ReplayBuffer, run_episode

OBS = gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)
BOX = gym.spaces.Box(0.0, 1.0, (5,), np.float32)
FREE = gym.spaces.Box(-np.inf, np.inf, (5,), np.float32)
SMALL = DDPGConfig(batch_size=16, learning_starts=16, update_every=4, buffer_size=1000)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _feed(agent: DDPG, n: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(n):
        obs = rng.normal(size=4)
        agent.observe(obs, agent.act(obs), float(rng.normal()), rng.normal(size=4), False, False)


def _params(agent: DDPG) -> list[torch.Tensor]:
    nets = (agent.actor, agent.critic, agent.actor_target, agent.critic_target)
    return [p.detach().clone() for net in nets for p in net.parameters()]


def test_defaults_are_the_papers_and_maddpgs_hyperparameters() -> None:
    cfg = DDPGConfig()
    assert (cfg.actor_lr, cfg.critic_lr, cfg.gamma, cfg.batch_size) == (1e-2, 1e-2, 0.95, 1024)
    assert cfg.hidden_sizes == (64, 64)
    assert (cfg.buffer_size, cfg.episode_length) == (1_000_000, 26)
    assert (cfg.update_every, cfg.tau, cfg.grad_clip, cfg.actor_reg) == (100, 0.01, 0.5, 1e-3)
    assert cfg.warmup == 1024 * 26  # MADDPG: batch_size * max_episode_len
    assert cfg.store == "executed"
    agent = DDPG(OBS, BOX)
    linear = [m for m in agent.actor.net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linear] == [(4, 64), (64, 64), (64, 5)]
    assert sum(isinstance(m, torch.nn.ReLU) for m in agent.critic.net) == 2


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"gamma": 1.5}, "gamma"),
        ({"batch_size": 0}, "batch_size"),
        ({"tau": 0.0}, "tau"),
        ({"store": "raw"}, "store"),
        ({"hidden_sizes": ()}, "hidden_sizes"),
        ({"grad_clip": -1.0}, "grad_clip"),
    ],
)
def test_config_rejects_bad_values_naming_the_field(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        DDPGConfig(**kwargs)


def test_config_dict_round_trip() -> None:
    cfg = DDPGConfig(hidden_sizes=(32, 16), store="policy", learning_starts=7)
    assert DDPGConfig.from_dict(cfg.to_dict()) == cfg


def test_spaces_are_checked() -> None:
    with pytest.raises(DimensionError, match="action_space"):
        DDPG(OBS, gym.spaces.Discrete(3))
    mixed = gym.spaces.Box(np.array([0, -np.inf], np.float32), np.array([1, np.inf], np.float32))
    with pytest.raises(DimensionError, match="all bounds finite or all infinite"):
        DDPG(OBS, mixed)
    with pytest.raises(DimensionError, match="obs: expected 4 entries"):
        DDPG(OBS, BOX).act(np.zeros(3))


def test_bounded_actions_are_float32_inside_the_box_and_match_the_torch_actor() -> None:
    agent = DDPG(OBS, BOX, SMALL, seed=1)
    rng = np.random.default_rng(0)
    for _ in range(50):
        obs = 3 * rng.normal(size=4)
        a = agent.act(obs)
        assert a.dtype == np.float32 and a.shape == (5,)
        assert np.all(a >= BOX.low) and np.all(a <= BOX.high)
        greedy = agent.act(obs, explore=False)
        with torch.no_grad():
            ref = agent.actor(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()
        np.testing.assert_allclose(greedy, ref, atol=1e-6)


def test_unbounded_actions_are_the_scaled_linear_output() -> None:
    agent = DDPG(OBS, FREE, DDPGConfig(action_scale=3.0), seed=2)
    obs = np.array([0.5, -1.0, 2.0, 0.1])
    with torch.no_grad():
        z = agent.actor.pre_squash(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()
    np.testing.assert_allclose(agent.act(obs, explore=False), 3.0 * z, rtol=1e-5, atol=1e-6)
    assert not np.array_equal(agent.act(obs), agent.act(obs))  # noise is drawn per call


def test_numpy_policy_follows_the_actor_through_updates_and_loading() -> None:
    agent = DDPG(OBS, BOX, SMALL, seed=3)
    obs = np.array([0.3, -0.2, 0.7, 1.1])
    before = agent.act(obs, explore=False)
    _feed(agent, 40)
    assert agent.updates > 0
    after = agent.act(obs, explore=False)
    with torch.no_grad():
        ref = agent.actor(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()
    np.testing.assert_allclose(after, ref, atol=1e-6)
    assert not np.allclose(before, after)
    fresh = DDPG(OBS, BOX, SMALL, seed=99)
    fresh.load_state_dict(agent.state_dict())
    np.testing.assert_array_equal(fresh.act(obs, explore=False), after)


def test_updates_run_every_update_every_steps_once_warm() -> None:
    cfg = DDPGConfig(batch_size=8, learning_starts=50, update_every=10, buffer_size=500)
    agent = DDPG(OBS, BOX, cfg)
    _feed(agent, 103)
    expected = sum(1 for step in range(1, 104) if step >= 50 and step % 10 == 0)
    assert agent.steps == 103
    assert agent.updates == expected == 6


def test_update_moves_targets_by_tau_towards_the_networks() -> None:
    agent = DDPG(OBS, BOX, SMALL, seed=4)
    _feed(agent, 15)  # below warm-up: no update yet
    assert agent.updates == 0
    target_before = [p.detach().clone() for p in agent.critic_target.parameters()]
    losses = agent.update()
    assert set(losses) == {"critic_loss", "actor_loss", "q_mean"}
    tau = SMALL.tau
    for tb, p, tp in zip(
        target_before, agent.critic.parameters(), agent.critic_target.parameters(), strict=True
    ):
        torch.testing.assert_close(tp, (1 - tau) * tb + tau * p.detach())


def test_state_dict_round_trip_continues_bitwise_identically() -> None:
    a = DDPG(OBS, BOX, SMALL, seed=5)
    _feed(a, 60, seed=1)
    blob = io.BytesIO()
    torch.save(a.state_dict(), blob)
    blob.seek(0)
    b = DDPG(OBS, BOX, SMALL, seed=123)  # different seed: everything must come from the state
    b.load_state_dict(torch.load(blob, weights_only=True))
    assert (b.steps, b.updates, len(b.buffer)) == (a.steps, a.updates, len(a.buffer))
    for pa, pb in zip(_params(a), _params(b), strict=True):
        assert torch.equal(pa, pb)
    # The same future: same noise, same minibatches, same parameters.
    _feed(a, 40, seed=2)
    _feed(b, 40, seed=2)
    obs = np.ones(4)
    np.testing.assert_array_equal(a.act(obs), b.act(obs))
    for pa, pb in zip(_params(a), _params(b), strict=True):
        assert torch.equal(pa, pb)
    sa, sb = a.actor_optimizer.state_dict()["state"], b.actor_optimizer.state_dict()["state"]
    for k in sa:
        assert torch.equal(sa[k]["exp_avg"], sb[k]["exp_avg"])


def test_load_state_dict_rejects_another_config() -> None:
    state = DDPG(OBS, BOX, SMALL).state_dict()
    with pytest.raises(ValueError, match="DDPGConfig differs"):
        DDPG(OBS, BOX, DDPGConfig()).load_state_dict(state)


def test_replay_buffer_wraps_around_and_round_trips() -> None:
    buf = ReplayBuffer(2, 1, capacity=5)
    for i in range(7):
        buf.add(np.full(2, i), np.full(1, i), float(i), np.full(2, i + 1), i == 6)
    assert (len(buf), buf.pos) == (5, 2)
    assert sorted(buf.rewards.tolist()) == [2.0, 3.0, 4.0, 5.0, 6.0]  # the oldest two overwritten
    other = ReplayBuffer(2, 1, capacity=5)
    other.load_state_dict(buf.state_dict())
    np.testing.assert_array_equal(other.obs, buf.obs)
    np.testing.assert_array_equal(other.dones, buf.dones)
    assert (len(other), other.pos) == (5, 2)
    with pytest.raises(DimensionError, match="capacity"):
        ReplayBuffer(2, 1, capacity=6).load_state_dict(buf.state_dict())


class _HalvingSafetyLayer(gym.Wrapper[Any, Any, Any, Any]):
    """Test wrapper in the role of a safety layer and a shaping wrapper on Pendulum.

    Executes half the policy action, doubles the reward it returns, and reports what it
    did in info like `ADRSafetyWrapper` / `RewardShapingWrapper` do.
    """

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        super().__init__(env)
        self.log: list[dict[str, Any]] = []

    def step(self, action: Any) -> Any:
        executed = 0.5 * np.asarray(action, dtype=np.float64)
        obs, reward, terminated, truncated, info = self.env.step(executed.astype(np.float32))
        violation = float(abs(executed[0]))
        info = dict(info, corrected_action=executed, policy_action=np.array(action))
        info.update(original_reward=float(reward), constraint_violation=violation)
        self.log.append({"policy": np.array(action), "executed": executed, "reward": reward})
        return obs, 2.0 * float(reward), terminated, truncated, info


@pytest.mark.parametrize("store", ["executed", "policy"])
def test_run_episode_stores_the_executed_action_unless_told_otherwise(store: str) -> None:
    env = _HalvingSafetyLayer(gym.make("Pendulum-v1", max_episode_steps=30))
    cfg = DDPGConfig(store=store, learning_starts=10_000, buffer_size=10_000)  # type: ignore[arg-type]
    agent = DDPG(env.observation_space, env.action_space, cfg, seed=0)
    stats = run_episode(env, agent, seed=0)
    assert stats.length == len(env.log) == 30 == len(agent.buffer)
    key = "executed" if store == "executed" else "policy"
    stored = np.array([row[key] for row in env.log], dtype=np.float32)
    np.testing.assert_array_equal(agent.buffer.actions[:30], stored)


def test_run_episode_reports_original_return_and_violations() -> None:
    env = _HalvingSafetyLayer(gym.make("Pendulum-v1", max_episode_steps=20))
    agent = DDPG(env.observation_space, env.action_space, SMALL, seed=0)
    stats = run_episode(env, agent, seed=3)
    original = [float(row["reward"]) for row in env.log]
    violations = [abs(float(row["executed"][0])) for row in env.log]
    assert stats.episode_return == pytest.approx(sum(original), rel=1e-12)
    assert stats.train_return == pytest.approx(2 * sum(original), rel=1e-12)
    assert stats.violation_sum == pytest.approx(sum(violations), rel=1e-12)
    assert stats.max_violation == max(violations)
    assert stats.wall_time > 0


def test_run_episode_without_learning_stores_nothing() -> None:
    env = gym.make("Pendulum-v1", max_episode_steps=10)
    agent = DDPG(env.observation_space, env.action_space, SMALL, seed=0)
    stats = run_episode(env, agent, learn=False, explore=False, seed=0)
    assert (stats.length, len(agent.buffer), agent.steps) == (10, 0, 0)
    assert stats.violation_sum == 0.0  # Pendulum posts no constraint_violation


def test_buffer_holds_the_corrected_actions_of_the_adr_wrapper() -> None:
    """Keep straight inside ADR: stored actions satisfy v_y = 0 (a3 = a4 from rest)."""
    import adrctl.rl  # noqa: F401  (registers the environments)
    from adrctl.rl.wrappers import ADRSafetyWrapper

    env = ADRSafetyWrapper(gym.make("adrctl/KeepStraight-v0"))
    agent = DDPG(env.observation_space, env.action_space, SMALL, seed=0)
    stats = run_episode(env, agent, learn=True, seed=0)
    assert stats.max_violation <= 1e-12
    first = agent.buffer.actions[:5]  # the five constrained moves
    np.testing.assert_allclose(first[:, 3], first[:, 4], atol=1e-6)
    raw = DDPG(env.observation_space, env.action_space, replace(SMALL, store="policy"), seed=0)
    run_episode(env, raw, seed=0)
    assert np.abs(raw.buffer.actions[:5, 3] - raw.buffer.actions[:5, 4]).max() > 1e-3


def test_short_seeded_run_learns_pendulum() -> None:
    """Later returns beat early ones: DDPG swings the pendulum up within 25 episodes."""
    env = gym.make("Pendulum-v1")
    cfg = DDPGConfig(
        actor_lr=1e-3,
        critic_lr=1e-3,
        gamma=0.99,
        batch_size=128,
        tau=0.005,
        update_every=1,
        learning_starts=1000,
        episode_length=200,
    )
    agent = DDPG(env.observation_space, env.action_space, cfg, seed=0)
    returns = [
        run_episode(env, agent, seed=0 if ep == 0 else None).episode_return for ep in range(25)
    ]
    early, late = np.mean(returns[:5]), np.mean(returns[-5:])
    assert late > early + 500, (early, late)
    greedy = [run_episode(env, agent, explore=False, learn=False).episode_return for _ in range(3)]
    assert np.mean(greedy) > early + 500


@pytest.mark.parametrize(
    ("options", "warmup"),
    [({"buffer_size": 10_000}, 26_624), ({"learning_starts": 501, "buffer_size": 500}, 501)],
)
def test_a_buffer_smaller_than_the_warm_up_is_refused(options: dict, warmup: int) -> None:
    with pytest.raises(
        ConfigError, match=rf"buffer_size: expected at least the warm-up of {warmup}"
    ):
        DDPGConfig(**options)
    assert DDPGConfig(**{**options, "buffer_size": warmup}).warmup == warmup  # equal is fine


def test_an_action_wrapper_above_the_safety_wrapper_is_refused_at_the_first_step():
    # RescaleAction above it: the buffer stored [0, 1] actions for a [-1, 1] actor (0.71 off)
    import warnings

    import adrctl.rl  # noqa: F401  (registers the environments)
    from adrctl.rl.wrappers import ADRSafetyWrapper

    env = gym.wrappers.RescaleAction(
        ADRSafetyWrapper(gym.make("adrctl/KeepStraight-v0")), -1.0, 1.0
    )
    for safety in ("wrapper", "in-actor"):
        agent = DDPG(env.observation_space, env.action_space, DDPGConfig(safety=safety), seed=0)
        with pytest.raises(ConfigError, match="an action wrapper above the safety wrapper changed"):
            run_episode(env, agent, seed=0)
        assert len(agent.buffer) == 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        agent = DDPG(env.observation_space, env.action_space, DDPGConfig(store="policy"), seed=0)
        assert run_episode(env, agent, seed=0).length == 26  # its own actions: one space


def test_numpy_scalars_in_the_config_become_python_numbers_and_bad_types_are_named():
    cfg = DDPGConfig(
        exploration_noise=np.float32(0.2), batch_size=np.int64(16), learning_starts=np.int64(20)
    )
    assert type(cfg.exploration_noise) is float and type(cfg.batch_size) is int
    assert cfg.to_dict()["batch_size"] == 16
    agent = DDPG(gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-1, 1, (2,)), cfg, seed=0)
    buffer = io.BytesIO()
    torch.save(agent.state_dict(), buffer)  # weights_only load failed on numpy scalars
    buffer.seek(0)
    torch.load(buffer, weights_only=True)
    for name, value in (("grad_clip", "abc"), ("grad_clip", True), ("action_scale", "x"),
                        ("action_scale", True)):  # fmt: skip
        with pytest.raises(ConfigError, match=f"DDPGConfig.{name}: expected a number"):
            DDPGConfig(**{name: value})


def test_a_float64_box_gets_actions_inside_its_own_bounds():
    # a float32 clip gave 0.1f > 0.1: 165 of 200 noisy actions were outside the box
    space = gym.spaces.Box(np.array([-0.1, 0.3]), np.array([0.1, 0.7]), dtype=np.float64)
    agent = DDPG(gym.spaces.Box(-1, 1, (3,)), space, DDPGConfig(exploration_noise=5.0), seed=0)
    rng = np.random.default_rng(0)
    assert all(space.contains(agent.act(rng.standard_normal(3))) for _ in range(200))


def test_bad_seeds_bounds_buffers_transitions_and_states_are_named():
    B = gym.spaces.Box
    obs, act = B(-1, 1, (3,)), B(-1, 1, (2,))
    big = np.finfo(np.float32).max
    with pytest.raises(DimensionError, match="high - low is finite in float32"):
        DDPG(obs, B(-big, big, (2,)), DDPGConfig(), seed=0)  # the actor gave inf
    for seed in (-1, 3.7, True, "5", 2**64):
        with pytest.raises(ConfigError, match="seed: expected an integer"):
            DDPG(obs, act, DDPGConfig(), seed=seed)  # type: ignore[arg-type]
    with pytest.raises(
        ConfigError, match=r"DDPGConfig\.buffer_size: 10,000,000,000,000 transitions"
    ):
        DDPG(obs, act, DDPGConfig(buffer_size=10**13, learning_starts=5), seed=0)
    agent = DDPG(obs, act, DDPGConfig(), seed=0)
    with pytest.raises(DimensionError, match="reward: expected a finite number, got nan"):
        agent.observe(np.zeros(3), np.zeros(2), float("nan"), np.zeros(3), False, False)
    with pytest.raises(DimensionError, match="obs: expected 3 entries, got 4"):
        agent.observe(np.zeros(4), np.zeros(2), 0.0, np.zeros(3), False, False)
    with pytest.raises(DimensionError, match="action: expected 2 entries, got 3"):
        agent.observe(np.zeros(3), np.zeros(3), 0.0, np.zeros(3), False, False)
    assert len(agent.buffer) == 0
    agent.observe(np.zeros(3), np.zeros(2), 0.0, np.full(3, np.inf), True, False)
    with pytest.raises(DimensionError, match="update: the replay buffer holds a non-finite"):
        agent.update()
    unit = DDPG(obs, B(0, 1, (2,)), DDPGConfig(), seed=0)
    with pytest.raises(ConfigError, match=r"state: saved for another action space \(actor low"):
        DDPG(obs, B(-5, 5, (2,)), DDPGConfig(), seed=0).load_state_dict(unit.state_dict())
    with pytest.raises(ConfigError, match="state: saved for another observation or action size"):
        DDPG(B(-1, 1, (4,)), B(0, 1, (2,)), DDPGConfig(), seed=0).load_state_dict(unit.state_dict())
