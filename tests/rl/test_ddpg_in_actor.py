"""DDPG with safety="in-actor": the actor's output goes through ADRLayer in the update; the
actions used by the actor loss and the critic's target meet the constraints, gradients flow
through the layer (only in the free directions), and learning steps run."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import adrctl.rl  # noqa: F401  (registers the environments)
from adrctl.errors import ConfigError
from adrctl.rl.ddpg import DDPG, DDPGConfig, run_episode
from adrctl.rl.wrappers import ADRSafetyWrapper

IN_ACTOR = DDPGConfig(
    batch_size=32, learning_starts=32, update_every=4, buffer_size=2000, safety="in-actor"
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _env(task: str = "adrctl/KeepStraight-v0", **kwargs) -> gym.Env:
    return ADRSafetyWrapper(gym.make(task, **kwargs))


def _collect(env, agent, episodes: int, seed: int = 0):
    """Run episodes as run_episode does, recording the true (t, x, t', x') of every stored row."""
    base = env.unwrapped
    rows = []
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        done = False
        while not done:
            t, x = base.t, np.array(base.state, dtype=np.float64)
            action = agent.act(obs)
            next_obs, reward, term, trunc, info = env.step(action)
            safety = agent.safety_inputs(env, t, x)
            agent.observe(
                obs, info["corrected_action"], reward, next_obs, term, trunc, safety=safety
            )
            rows.append((t, x, base.t, np.array(base.state, dtype=np.float64)))
            obs, done = next_obs, term or trunc
    return rows


def _residuals(plan, ts, xs, actions):
    """|Na a + Ns x + n1| - expected residual, per constrained row (0 when the plan is exact)."""
    out = []
    for t, x, a in zip(ts, xs, actions, strict=True):
        k = t - plan.t0
        if 0 <= k < plan.horizon and plan.rank[k] > 0:
            r = np.linalg.norm(plan.Na[k] @ a + plan.Ns[k] @ x + plan.n1[k])
            out.append(abs(r - plan.expected_residual(t, x)))
    return np.array(out)


def test_config_needs_the_executed_action_and_a_known_mode():
    with pytest.raises(ConfigError, match='store: safety="in-actor" learns from the executed'):
        DDPGConfig(safety="in-actor", store="policy")
    with pytest.raises(ConfigError, match='safety: expected "wrapper" or "in-actor"'):
        DDPGConfig(safety="inside")
    assert DDPGConfig.from_dict(IN_ACTOR.to_dict()) == IN_ACTOR


@pytest.mark.parametrize("bounds", [None, "default"], ids=["unbounded", "bounded"])
def test_the_actions_of_the_actor_loss_and_the_critic_target_meet_the_constraints(bounds):
    env = _env(**({} if bounds == "default" else {"action_bounds": None}))
    agent = DDPG(env.observation_space, env.action_space, IN_ACTOR, seed=0)
    rows = _collect(env, agent, episodes=2)
    plan = env.get_wrapper_attr("plan")
    buf, n = agent.buffer, len(rows)
    assert n == len(buf) == 52
    np.testing.assert_array_equal(buf.t[:n], [r[0] for r in rows])
    np.testing.assert_array_equal(buf.t_next[:n], [r[2] for r in rows])
    with torch.no_grad():
        mu = agent.actor(torch.from_numpy(buf.obs[:n]))
        loss_actions = agent.corrected(
            mu, torch.from_numpy(buf.t[:n]), torch.from_numpy(buf.offset[:n])
        )
        mu_next = agent.actor_target(torch.from_numpy(buf.next_obs[:n]))
        target_actions = agent.corrected(
            mu_next, torch.from_numpy(buf.t_next[:n]), torch.from_numpy(buf.offset_next[:n])
        )
    xs = [r[1] for r in rows]
    res = _residuals(plan, buf.t[:n], xs, loss_actions.numpy())
    assert len(res) >= 8 and res.max() < 1e-10
    res_next = _residuals(plan, buf.t_next[:n], [r[3] for r in rows], target_actions.numpy())
    assert len(res_next) >= 8 and res_next.max() < 1e-10
    # Without the layer the actor's own output does not meet them.
    raw = _residuals(plan, buf.t[:n], xs, mu.double().numpy())
    assert raw.max() > 1e-3


def test_gradients_flow_through_the_layer_only_in_the_free_directions():
    env = _env(action_bounds=None)
    agent = DDPG(env.observation_space, env.action_space, IN_ACTOR, seed=1)
    _collect(env, agent, episodes=1)
    plan = env.get_wrapper_attr("plan")
    n = len(agent.buffer)
    buf = agent.buffer
    obs = torch.from_numpy(buf.obs[:n])
    mu = agent.actor(obs)
    mu.retain_grad()
    action = agent.corrected(mu, torch.from_numpy(buf.t[:n]), torch.from_numpy(buf.offset[:n]))
    loss = -agent.critic(obs, action.float()).mean()
    agent.actor.zero_grad()
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.actor.parameters())
    grad = mu.grad.double().numpy()
    scale = np.abs(grad).max()
    for i, t in enumerate(buf.t[:n]):
        if 0 <= t < plan.horizon and plan.rank[t] > 0:
            # The constrained directions P_t get no gradient: the layer removes them.
            assert np.abs(grad[i] @ plan.P[t]).max() <= 1e-6 * scale
        else:
            assert np.abs(grad[i]).max() > 0


def test_run_episode_learns_in_actor_with_finite_losses():
    env = _env()
    agent = DDPG(env.observation_space, env.action_space, IN_ACTOR, seed=2)
    before = [p.detach().clone() for p in agent.actor.parameters()]
    stats = [run_episode(env, agent, seed=0)] + [run_episode(env, agent) for _ in range(2)]
    assert agent.updates > 0
    assert all(np.isfinite(v) for v in stats[-1].losses.values())
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.actor.parameters(), strict=True))
    # The buffer holds the executed actions: the stored ones meet the constraints.
    assert stats[-1].max_violation < 1e-9


def test_new_goals_are_accepted_and_other_constraint_matrices_refused():
    station = _env("adrctl/IntermediateStation-v0")
    agent = DDPG(station.observation_space, station.action_space, IN_ACTOR, seed=3)
    for seed in range(3):  # a new goal per episode: other offsets, same M_t
        run_episode(station, agent, seed=seed)
    straight = _env()
    straight.reset(seed=0)
    with pytest.raises(ConfigError, match="same action map M_t"):
        agent.attach_plan(straight.get_wrapper_attr("plan"))


def test_in_actor_needs_the_safety_wrapper_and_safety_inputs():
    env = gym.make("adrctl/KeepStraight-v0")
    agent = DDPG(env.observation_space, env.action_space, IN_ACTOR, seed=4)
    with pytest.raises(ConfigError, match="needs ADRSafetyWrapper"):
        run_episode(env, agent, seed=0)
    with pytest.raises(ConfigError, match="observe: safety: expected SafetyInputs"):
        agent.observe(np.zeros(4), np.zeros(5), 0.0, np.zeros(4), False, False)
    plain = DDPG(env.observation_space, env.action_space, DDPGConfig(), seed=4)
    with pytest.raises(ConfigError, match='attach_plan: needs DDPGConfig\\(safety="in-actor"\\)'):
        plain.attach_plan(object())


def test_state_round_trip_keeps_the_safety_inputs():
    env = _env()
    agent = DDPG(env.observation_space, env.action_space, IN_ACTOR, seed=5)
    _collect(env, agent, episodes=1)
    again = DDPG(env.observation_space, env.action_space, IN_ACTOR, seed=9)
    again.load_state_dict(agent.state_dict())
    n = len(agent.buffer)
    for name in ("t", "t_next", "offset", "offset_next"):
        np.testing.assert_array_equal(
            getattr(again.buffer, name)[:n], getattr(agent.buffer, name)[:n]
        )


def test_a_loaded_agent_refuses_a_plan_with_other_maps_than_its_buffer():
    """The state keeps the maps M_t the buffer's offsets were stored under: a restored agent
    refuses another task's plan as the live one does, and accepts the same task's."""
    env = _env()
    agent = DDPG(env.observation_space, env.action_space, IN_ACTOR, seed=6)
    run_episode(env, agent, seed=0)
    state = agent.state_dict()
    other = _env("adrctl/KeepStraight-v0", steps=range(3, 9))
    other.reset(seed=0)
    with pytest.raises(ConfigError, match="same action map M_t"):  # the live agent
        agent.attach_plan(other.get_wrapper_attr("plan"))
    restored = DDPG(env.observation_space, env.action_space, IN_ACTOR, seed=7)
    restored.load_state_dict(state)
    with pytest.raises(ConfigError, match=r"same action map M_t.*from the loaded state"):
        restored.attach_plan(other.get_wrapper_attr("plan"))
    restored = DDPG(env.observation_space, env.action_space, IN_ACTOR, seed=7)
    restored.load_state_dict(torch.load(_saved(state), weights_only=True))
    run_episode(env, restored, seed=1)  # the same task: accepted, and it learns on
    assert restored.safety_layer is not None
    assert restored.state_dict()["safety_maps"]["t0"] == state["safety_maps"]["t0"]


def _saved(state):
    import io

    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return buffer


def test_in_actor_on_a_nonlinear_env_says_it_needs_a_linear_model():
    env = ADRSafetyWrapper(gym.make("adrctl/CartPoleUpright-v0"))
    agent = DDPG(env.observation_space, env.action_space, IN_ACTOR, seed=8)
    with pytest.raises(ConfigError, match='in-actor" needs a linear model'):
        run_episode(env, agent, seed=0)
