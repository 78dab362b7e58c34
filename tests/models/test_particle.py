"""The particle model: "openai" against the original MPE code, "mpe2" against the real mpe2."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from adrctl.errors import ModelError
from adrctl.models import particle

FAST = settings(max_examples=30, deadline=None)


def original_mpe_step(
    s: np.ndarray, a: np.ndarray, dt: float = 0.1, d: float = 0.25, m: float = 1.0, k: float = 5.0
) -> np.ndarray:
    """The OpenAI multi-agent particle code (core.py / environment.py), one agent, no noise."""
    p, v = s[:2].copy(), s[2:].copy()
    u = k * np.array([a[1] - a[2], a[3] - a[4]])
    v = v * (1 - d)
    v += u / m * dt
    p += v * dt
    return np.concatenate([p, v])


states = hnp.arrays(np.float64, 4, elements=st.floats(-5.0, 5.0, allow_nan=False))
actions = hnp.arrays(np.float64, 5, elements=st.floats(-2.0, 2.0, allow_nan=False))


@FAST
@given(s=states, a=actions)
def test_openai_variant_is_the_original_recurrence(s: np.ndarray, a: np.ndarray) -> None:
    np.testing.assert_allclose(particle("openai").step(s, a), original_mpe_step(s, a), atol=1e-12)


def test_openai_variant_is_the_default() -> None:
    assert particle().name == "particle_openai"


def test_openai_variant_follows_the_original_recurrence_over_an_episode() -> None:
    m = particle("openai")
    rng = np.random.default_rng(0)
    us = rng.uniform(0.0, 1.0, size=(200, 5))
    xs = m.rollout([0.2, -0.7, 0.1, 0.4], us)
    s = np.array([0.2, -0.7, 0.1, 0.4])
    for t in range(200):
        s = original_mpe_step(s, us[t])
        np.testing.assert_allclose(xs[t + 1], s, rtol=0, atol=1e-12)


@FAST
@given(
    s=states,
    a=actions,
    dt=st.floats(0.01, 0.5),
    damping=st.floats(0.0, 0.9),
    mass=st.floats(0.2, 5.0),
    sensitivity=st.floats(0.5, 10.0),
)
def test_openai_variant_uses_its_parameters(
    s: np.ndarray, a: np.ndarray, dt: float, damping: float, mass: float, sensitivity: float
) -> None:
    m = particle("openai", dt=dt, damping=damping, mass=mass, sensitivity=sensitivity)
    ref = original_mpe_step(s, a, dt=dt, d=damping, m=mass, k=sensitivity)
    np.testing.assert_allclose(m.step(s, a), ref, rtol=1e-13, atol=1e-12)


@pytest.mark.parametrize("variant", ["openai", "mpe2"])
def test_action_zero_is_unused_and_the_force_map_has_rank_two(variant: str) -> None:
    lin = particle(variant).linearize()  # type: ignore[arg-type]
    np.testing.assert_array_equal(lin.Fa[:, 0], np.zeros(4))
    assert np.linalg.matrix_rank(lin.Fa) == 2
    # Opposite pushes cancel: a1 = a2 and a3 = a4 span, with a0, the 3-D null space.
    null = np.array([[1, 0, 0, 0, 0], [0, 1, 1, 0, 0], [0, 0, 0, 1, 1]], dtype=float).T
    np.testing.assert_array_equal(lin.Fa @ null, np.zeros((4, 3)))


def test_openai_moves_the_position_in_the_same_step_and_mpe2_does_not() -> None:
    openai, mpe2 = particle("openai").linearize(), particle("mpe2").linearize()
    # openai: p_{t+1} = p_t + dt (1-d) v_t + dt² u/m; mpe2: p_{t+1} = p_t + dt v_t.
    np.testing.assert_allclose(openai.Fa[:2, 1:], 0.05 * np.array([[1, -1, 0, 0], [0, 0, 1, -1]]))
    np.testing.assert_array_equal(mpe2.Fa[:2], np.zeros((2, 5)))
    np.testing.assert_allclose(openai.Fs[:2, 2:], 0.075 * np.eye(2))
    np.testing.assert_allclose(mpe2.Fs[:2, 2:], 0.1 * np.eye(2))
    # and mpe2 pushes the other way: +x is a2 (not a1).
    np.testing.assert_allclose(mpe2.Fa[2:, 1:], -openai.Fa[2:, 1:])


def test_variant_and_parameters_are_checked() -> None:
    with pytest.raises(ModelError, match=r"^variant: expected one of \('openai', 'mpe2'\)"):
        particle("pettingzoo")  # type: ignore[arg-type]
    with pytest.raises(ModelError, match=r"^dt: expected a finite positive value, got 0.0"):
        particle(dt=0.0)
    with pytest.raises(ModelError, match=r"^mass: expected a finite positive value, got -1.0"):
        particle(mass=-1.0)
    with pytest.raises(ModelError, match=r"^damping: expected a value in \[0, 1\), got 1.0"):
        particle(damping=1.0)
    with pytest.raises(ModelError, match=r"^damping: expected a value in \[0, 1\), got nan"):
        particle(damping=float("nan"))
    with pytest.raises(ModelError, match=r"^dt: expected a finite positive value, got inf"):
        particle(dt=float("inf"))
    with pytest.raises(ModelError, match=r"^sensitivity: expected a finite value, got nan"):
        particle(sensitivity=float("nan"))


# --- against the real mpe2 package -----------------------------------------------------------


def make_simple_env(max_cycles: int) -> tuple[Any, Any]:
    from mpe2 import simple_v3

    env = simple_v3.env(continuous_actions=True, max_cycles=max_cycles)
    env.reset(seed=7)
    return env, env.unwrapped.world


def agent_state(world: Any) -> np.ndarray:
    agent = world.agents[0]
    return np.concatenate([agent.state.p_pos, agent.state.p_vel]).astype(np.float64)


def test_mpe2_simple_world_has_the_physics_the_model_assumes() -> None:
    env, world = make_simple_env(5)
    agent = world.agents[0]
    assert (world.dt, world.damping, agent.mass) == (0.1, 0.25, 1.0)
    assert agent.accel is None  # mpe2 then uses sensitivity 5.0
    assert agent.max_speed is None and agent.u_noise is None
    assert not agent.collide and agent.silent
    space = env.action_space(env.agents[0])
    assert space.shape == (5,) and space.dtype == np.float32
    np.testing.assert_array_equal(space.low, np.zeros(5))
    np.testing.assert_array_equal(space.high, np.ones(5))


def run_against_mpe2(
    env: Any, world: Any, actions: np.ndarray, model_actions: np.ndarray, v0: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Step mpe2 and the model from one state; return the (T+1, 4) mpe2 and model states."""
    world.agents[0].state.p_vel = np.array(v0, dtype=np.float64)
    x0 = agent_state(world)
    env_states = [x0]
    for a in actions:
        env.step(a)
        env_states.append(agent_state(world))
    xs = particle("mpe2").rollout(x0, model_actions)
    return np.vstack(env_states), xs


def test_mpe2_variant_matches_mpe2_step_by_step_on_exact_float32_actions() -> None:
    # Actions on a 1/1024 grid are float32 values whose differences float32 holds exactly,
    # so mpe2 (which subtracts in float32) and the float64 model see the same forces.
    T = 200
    env, world = make_simple_env(T)
    rng = np.random.default_rng(11)
    acts = (rng.integers(0, 1025, size=(T, 5)) / 1024).astype(np.float32)
    got, xs = run_against_mpe2(env, world, acts, acts.astype(np.float64), v0=[0.3, -0.2])
    for t in range(T + 1):
        np.testing.assert_allclose(xs[t], got[t], rtol=0, atol=1e-12, err_msg=f"t = {t}")
    assert np.abs(got[:, 2:]).max() > 0.5  # the agent really moved


def test_mpe2_variant_matches_mpe2_on_sampled_actions() -> None:
    # Generic float32 actions from the env's own space: mpe2 computes a2 − a1 in float32 and
    # casts afterwards, the model in float64; the model matches exactly once it is given the
    # same float32 differences, and to float32 rounding on the raw actions.
    T = 200
    env, world = make_simple_env(T)
    space = env.action_space(env.agents[0])
    space.seed(5)
    acts = np.stack([space.sample() for _ in range(T)])
    assert acts.dtype == np.float32
    rounded = np.zeros((T, 5))
    rounded[:, 2] = (acts[:, 2] - acts[:, 1]).astype(np.float64)
    rounded[:, 4] = (acts[:, 4] - acts[:, 3]).astype(np.float64)
    got, xs_rounded = run_against_mpe2(env, world, acts, rounded, v0=[-0.1, 0.4])
    np.testing.assert_allclose(xs_rounded, got, rtol=0, atol=1e-12)
    xs_raw = particle("mpe2").rollout(got[0], acts.astype(np.float64))
    np.testing.assert_allclose(xs_raw, got, rtol=0, atol=1e-6)


def test_mpe2_variant_follows_mpe2_with_changed_world_parameters() -> None:
    T = 60
    env, world = make_simple_env(T)
    world.dt, world.damping = 0.05, 0.1
    agent = world.agents[0]
    agent.accel, agent.initial_mass = 3.0, 2.0
    rng = np.random.default_rng(2)
    acts = (rng.integers(0, 1025, size=(T, 5)) / 1024).astype(np.float32)
    x0 = agent_state(world)
    got = [x0]
    for a in acts:
        env.step(a)
        got.append(agent_state(world))
    m = particle("mpe2", dt=0.05, damping=0.1, mass=2.0, sensitivity=3.0)
    np.testing.assert_allclose(m.rollout(x0, acts.astype(np.float64)), np.vstack(got), atol=1e-12)


def test_openai_variant_differs_from_mpe2() -> None:
    # The two integrators are not interchangeable: guard against testing the wrong one.
    T = 10
    env, world = make_simple_env(T)
    acts = np.tile(np.array([0, 1, 0, 0, 1], dtype=np.float32), (T, 1))
    x0 = agent_state(world)
    got = [x0]
    for a in acts:
        env.step(a)
        got.append(agent_state(world))
    xs = particle("openai").rollout(x0, acts.astype(np.float64))
    assert np.abs(xs - np.vstack(got)).max() > 0.1
