"""DDPG (Lillicrap et al., 2015) in torch, with the paper's hyperparameters as defaults.

Read top to bottom: config, networks, replay buffer, agent (act, observe, update,
state), and the episode loop `run_episode`.

The paper (Appendix C) fixes Adam with learning rate 1e-2, discount 0.95, batch 1024,
two hidden layers of 64 ReLU units, a buffer of 1e6 transitions and 26-step episodes,
and says it builds on the MADDPG code (Lowe et al., 2017, github.com/openai/maddpg).
Everything the paper leaves open is taken from that code where it has an answer:

- one gradient step every 100 environment steps (`maddpg.py`: ``if not t % 100 == 0``),
  only once the buffer holds ``batch_size * max_episode_len`` transitions (26 624 with the
  defaults, i.e. 1024 episodes of warm-up: ``max_replay_buffer_len``);
- Polyak target update with rate ``tau = 0.01`` (``polyak = 1.0 - 1e-2``) after every
  gradient step, for actor and critic;
- gradient clipping to norm 0.5 *per parameter tensor* (``minimize_and_clip`` uses
  ``tf.clip_by_norm`` on each variable's gradient, not a global norm);
- actor regularisation ``1e-3 * mean(z**2)`` on the actor's pre-squash output ``z``
  (``p_reg`` in ``p_train``), which keeps the squashing away from saturation;
- Glorot-uniform weights and zero biases (``tf.contrib.layers.fully_connected`` defaults);
- the critic sees ``(obs, action)`` and the actor loss is ``-mean Q(s, mu(s))`` on the
  same minibatch, critic first, then actor, then both targets.

Where MADDPG has no answer for a deterministic actor on a continuous ``Box`` we choose,
and document:

- exploration: Gaussian noise of standard deviation ``exploration_noise`` times the
  half-width of the action box (TD3's convention; MADDPG samples its stochastic
  Gumbel-softmax / Gaussian policy head instead), clipped to the box; the same noisy
  policy acts during warm-up (as in MADDPG, which never samples uniform actions);
- output squashing: ``low + (high - low) * (tanh(z) + 1) / 2`` for a bounded ``Box``;
  an unbounded ``Box`` gets a linear output ``action_scale * z`` (``action_scale`` also
  sets the noise scale there); a ``Box`` with some infinite and some finite bounds is
  rejected;
- the target action is the deterministic target actor's (DDPG), not a sample;
- ``terminated`` stops bootstrapping, ``truncated`` (the 26-step time limit) does not.

The replay buffer stores the *executed* action by default (``store="executed"``): with a
safety layer the environment runs the corrected action, and the critic learns the value of
what was executed, Q(s, a_executed), which in-actor training needs (its actor loss and target
pass the actor's action through the layer). Storing the raw policy action
(``store="policy"``, Stable-Baselines3's behaviour and that of the ``sb3-*+adr`` methods) is
consistent too: the correction then counts as part of the environment, and the critic learns
Q(s, a_policy) of the wrapped environment. `run_episode` passes ``info["corrected_action"]``
when present.

Training through the safety layer (``safety="in-actor"``): with ``ADRSafetyWrapper`` on the
environment, the actor's output also passes through `adrctl.rl.torch.ADRLayer` inside the
update, for the actor loss, ``-Q(s, ADR_t(x, mu(s)))``, and for the critic's target,
``Q'(s', ADR_{t+1}(x', mu'(s')))``; the buffer stores the executed action. So the critic is
asked about actions that meet the constraints, and the actor's gradient moves only the free
directions (``d ADR / d a = Z Z^T``). The time and state of a transition are not in the
observation, so the buffer also keeps, per transition, the time ``t`` and the state part of the
correction ``K_t x + k_t`` (``plan.correct(t, x, 0)`` with the wrapper's plan), for ``s`` and
``s'``; the action part ``M_t = Z_t Z_t^T`` comes from the agent's `ADRLayer`. Plans whose
offsets change between episodes (a new goal) are fine; a plan with other ``M_t`` (other
constraint matrices, a constraint posted mid-episode) is refused. Only the exact equality
correction is differentiated: with action bounds the executed action is the wrapper's QP
answer (stored), while the loss uses the unbounded correction. See `SafetyInputs`.

Reproducibility: `DDPG` owns a torch generator (network initialisation) and a numpy
generator (exploration noise, minibatch indices); `state_dict` holds both, the networks,
targets, optimisers, buffer contents and counters, so a restored agent continues exactly
as the original. The numpy generator is seeded with ``[seed, 0xDD96]`` so its stream
differs from an environment seeded with the same integer. torch runs on the CPU; the
thread count is left to the caller (results are bitwise reproducible for a fixed count).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from adrctl._validation import check_array, check_integer
from adrctl.errors import ConfigError, DimensionError
from adrctl.rl.torch import ADRLayer

StoreMode = Literal["executed", "policy"]
SafetyMode = Literal["wrapper", "in-actor"]

# Largest difference of two plans' action maps M_t that counts as the same map.
_SAME_MAP_TOL = 1e-12

# Mixed into the seed of the agent's numpy generator so that it never draws the same
# stream as an environment reset with the same integer seed.
_RNG_SALT = 0xDD96


def in_actor_plan(env: gym.Env[Any, Any]) -> Any:
    """The `ADRPlan` of the `ADRSafetyWrapper` in `env` (reset), which in-actor safety applies.

    Raises:
        ConfigError: no safety wrapper in `env`, its nonlinear layer (no plan), or no reset yet.
    """
    try:
        plan = env.get_wrapper_attr("plan")
    except AttributeError as exc:
        raise ConfigError(
            'env: safety="in-actor" needs ADRSafetyWrapper on the environment (its plan), '
            f"found none in {env}"
        ) from exc
    if plan is None:
        try:  # ADRSafetyWrapper's nonlinear layer, None for linear models
            nonlinear = env.get_wrapper_attr("nonlinear") is not None
        except AttributeError:
            nonlinear = False
        if nonlinear:
            raise ConfigError(
                'env: safety="in-actor" needs a linear model (one ADR plan per episode, '
                "whose affine map ADRLayer applies); this env's safety wrapper runs the "
                'nonlinear layer: use DDPGConfig(safety="wrapper") (method ddpg+adr)'
            )
        raise ConfigError("env: the safety wrapper has no plan yet; reset the env first")
    return getattr(plan, "plan", plan)  # a SafetyLayer holds its ADRPlan as `.plan`


#: The widest hidden layer `DDPGConfig.hidden_sizes` accepts.
MAX_WIDTH = 65_536
#: The most weights between consecutive hidden layers (2**26: 256 MB per float32 network).
MAX_HIDDEN_WEIGHTS = 2**26


@dataclass(frozen=True)
class DDPGConfig:
    """Hyperparameters of `DDPG`; defaults are the paper's (Appendix C) and MADDPG's."""

    actor_lr: float = 1e-2
    """Adam learning rate of the actor (paper: 1e-2)."""
    critic_lr: float = 1e-2
    """Adam learning rate of the critic (paper: 1e-2)."""
    gamma: float = 0.95
    """Discount factor (paper: 0.95)."""
    batch_size: int = 1024
    """Minibatch size of one gradient step (paper: 1024)."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden ReLU layer widths of actor and critic (paper: two layers of 64)."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity in transitions (paper: 1e6)."""
    episode_length: int = 26
    """Episode length [steps]; only used for the default warm-up (paper: 26)."""
    update_every: int = 100
    """Transitions (environment steps) between gradient steps (MADDPG: 100)."""
    learning_starts: int | None = None
    """Transitions stored before the first update [transitions]; None: batch_size *
    episode_length, 26 624 with the defaults (MADDPG's rule)."""
    tau: float = 0.01
    """Polyak rate of the target networks, applied after every update (MADDPG: 0.01)."""
    exploration_noise: float = 0.1
    """Gaussian noise std as a fraction of the action box half-width (our choice)."""
    grad_clip: float | None = 0.5
    """Max gradient norm per parameter tensor; None disables (MADDPG: 0.5)."""
    actor_reg: float = 1e-3
    """Weight of mean(z**2) on the actor's pre-squash output z (MADDPG: 1e-3)."""
    action_scale: float = 1.0
    """Unbounded Box only: action = action_scale * z and the noise scale (our choice)."""
    store: StoreMode = "executed"
    """Action written to the buffer: "executed" (corrected, default) or "policy" (raw)."""
    safety: SafetyMode = "wrapper"
    """Where the safety layer acts: "wrapper" (only in the environment, ADRSafetyWrapper) or
    "in-actor" (also inside the update: the actor's output passes through ADRLayer for the
    actor loss and the critic's target; needs ADRSafetyWrapper and store="executed")."""

    def __post_init__(self) -> None:
        for name in ("batch_size", "buffer_size", "episode_length", "update_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ConfigError(f"DDPGConfig.{name}: expected an integer, got {value!r}")
        numbers = ["actor_lr", "critic_lr", "gamma", "tau", "exploration_noise", "actor_reg",
                   "action_scale"]  # fmt: skip
        if self.grad_clip is not None:
            numbers.append("grad_clip")
        for name in numbers:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(
                value, (int, float, np.integer, np.floating)
            ):
                raise ConfigError(f"DDPGConfig.{name}: expected a number, got {value!r}")
        if not isinstance(self.hidden_sizes, (tuple, list)):
            raise ConfigError(
                f"DDPGConfig.hidden_sizes: expected a tuple of widths, got {self.hidden_sizes!r}"
            )
        positive = {
            "actor_lr": self.actor_lr,
            "critic_lr": self.critic_lr,
            "batch_size": self.batch_size,
            "buffer_size": self.buffer_size,
            "episode_length": self.episode_length,
            "update_every": self.update_every,
            "action_scale": self.action_scale,
        }
        for name, value in positive.items():
            # (ints are finite; `math.isfinite` of one beyond float's range would overflow)
            if not (value > 0 and (isinstance(value, (int, np.integer)) or math.isfinite(value))):
                raise ConfigError(
                    f"DDPGConfig.{name}: expected a finite positive value, got {value!r}"
                )
        if not 0.0 <= self.gamma <= 1.0:
            raise ConfigError(f"DDPGConfig.gamma: expected a value in [0, 1], got {self.gamma!r}")
        if not 0.0 < self.tau <= 1.0:
            raise ConfigError(f"DDPGConfig.tau: expected a value in (0, 1], got {self.tau!r}")
        for name, value in (
            ("exploration_noise", self.exploration_noise),
            ("actor_reg", self.actor_reg),
        ):
            if not (value >= 0 and math.isfinite(value)):
                raise ConfigError(f"DDPGConfig.{name}: expected a finite value >= 0, got {value!r}")
        if self.grad_clip is not None and not (
            self.grad_clip > 0 and math.isfinite(self.grad_clip)
        ):
            raise ConfigError(
                "DDPGConfig.grad_clip: expected a finite positive value or None, "
                f"got {self.grad_clip!r}"
            )
        if self.learning_starts is not None and (
            isinstance(self.learning_starts, bool)
            or not isinstance(self.learning_starts, int | np.integer)
            or self.learning_starts < 1
        ):
            raise ConfigError(
                "DDPGConfig.learning_starts: expected an integer >= 1 or None, "
                f"got {self.learning_starts!r}"
            )
        if self.buffer_size < self.warmup:
            raise ConfigError(
                f"DDPGConfig.buffer_size: expected at least the warm-up of {self.warmup} "
                "transitions (learning_starts, else batch_size * episode_length), got "
                f"{self.buffer_size}; no update would ever run"
            )
        if self.store not in ("executed", "policy"):
            raise ConfigError(
                f'DDPGConfig.store: expected "executed" or "policy", got {self.store!r}'
            )
        if self.safety not in ("wrapper", "in-actor"):
            raise ConfigError(
                f'DDPGConfig.safety: expected "wrapper" or "in-actor", got {self.safety!r}'
            )
        if self.safety == "in-actor" and self.store != "executed":
            raise ConfigError(
                'DDPGConfig.store: safety="in-actor" learns from the executed action, expected '
                f'store="executed", got {self.store!r}'
            )
        widths = self.hidden_sizes
        if not widths or not all(
            not isinstance(h, bool) and isinstance(h, (int, np.integer)) and h >= 1 for h in widths
        ):
            raise ConfigError(
                "DDPGConfig.hidden_sizes: expected one or more positive integer widths, "
                f"got {widths!r}"
            )
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in widths))
        # numpy scalars as Python numbers: config.json and torch.load(weights_only=True) of a
        # state_dict holding them failed (int64 is not JSON, numpy scalars are not weights)
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.integer):
                object.__setattr__(self, f.name, int(value))
            elif isinstance(value, np.floating):
                object.__setattr__(self, f.name, float(value))
        weights = sum(a * b for a, b in itertools.pairwise(self.hidden_sizes))
        if max(self.hidden_sizes) > MAX_WIDTH or weights > MAX_HIDDEN_WEIGHTS:
            raise ConfigError(
                f"DDPGConfig.hidden_sizes: expected widths of at most {MAX_WIDTH:,} and at most "
                f"{MAX_HIDDEN_WEIGHTS:,} weights between hidden layers (each network is held "
                f"four times, with its target and Adam's moments), got {self.hidden_sizes!r}"
            )

    @property
    def warmup(self) -> int:
        """Transitions needed before the first update (`learning_starts` or MADDPG's rule)."""
        if self.learning_starts is not None:
            return self.learning_starts
        return self.batch_size * self.episode_length

    def expected_updates(self, transitions: int) -> int:
        """Gradient updates `DDPG` makes over a run of `transitions` environment steps.

        An update follows step t (t = 1, 2, ...) when t is a multiple of `update_every`
        and the buffer holds at least `warmup` transitions (min(t, buffer_size)).
        """
        first = max(1, self.warmup)
        if first > min(int(transitions), self.buffer_size):
            return 0
        return int(transitions) // self.update_every - (first - 1) // self.update_every

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-compatible dict of the fields."""
        d = asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DDPGConfig:
        """Inverse of `to_dict`."""
        d = dict(d)
        if "hidden_sizes" in d:
            d["hidden_sizes"] = tuple(d["hidden_sizes"])
        return cls(**d)


# --------------------------------------------------------------------------- networks


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _glorot_(module: nn.Module, generator: torch.Generator) -> None:
    """Glorot-uniform weights and zero biases, as MADDPG's fully connected layers."""
    for layer in module.modules():
        if isinstance(layer, nn.Linear):
            nn.init.xavier_uniform_(layer.weight, generator=generator)
            nn.init.zeros_(layer.bias)


class Actor(nn.Module):
    """Deterministic policy mu(s): an MLP whose output z is squashed into the action box."""

    low: torch.Tensor
    high: torch.Tensor

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden_sizes: tuple[int, ...],
        low: NDArray[np.float32] | None,
        high: NDArray[np.float32] | None,
        action_scale: float,
    ) -> None:
        super().__init__()
        self.net = _mlp([obs_dim, *hidden_sizes, act_dim])
        self.bounded = low is not None and high is not None
        lo = np.zeros(act_dim, np.float32) if low is None else low
        hi = np.ones(act_dim, np.float32) if high is None else high
        self.register_buffer("low", torch.as_tensor(lo, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(hi, dtype=torch.float32))
        self.action_scale = float(action_scale)

    def pre_squash(self, obs: torch.Tensor) -> torch.Tensor:
        """The network output z before squashing, shape (batch, act_dim)."""
        out: torch.Tensor = self.net(obs)
        return out

    def squash(self, z: torch.Tensor) -> torch.Tensor:
        """Map z into the action box (bounded) or scale it (unbounded)."""
        if self.bounded:
            return self.low + (self.high - self.low) * (torch.tanh(z) + 1.0) / 2.0
        return self.action_scale * z

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Action mu(s), shape (batch, act_dim)."""
        return self.squash(self.pre_squash(obs))


class Critic(nn.Module):
    """Action value Q(s, a): an MLP on the concatenated observation and action."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes: tuple[int, ...]) -> None:
        super().__init__()
        self.net = _mlp([obs_dim + act_dim, *hidden_sizes, 1])

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q values, shape (batch,)."""
        out: torch.Tensor = self.net(torch.cat([obs, action], dim=-1))
        return out.squeeze(-1)


# ---------------------------------------------------------------------- replay buffer


@dataclass(frozen=True)
class SafetyInputs:
    """What the in-actor safety layer needs of one transition, which the observation lacks."""

    t: int
    """Absolute time step of the state s."""
    offset: NDArray[np.float64]
    """State part of the correction at s, `K_t x + k_t` (`plan.correct(t, x, 0)`), (nu,)."""
    t_next: int
    """Absolute time step of the next state s'."""
    offset_next: NDArray[np.float64]
    """`K_{t+1} x' + k_{t+1}` at s', (nu,)."""


_SAFETY_FIELDS = ("t", "t_next", "offset", "offset_next")


class ReplayBuffer:
    """Preallocated ring buffer of float32 transitions (obs, action, reward, next_obs, done).

    With `safety=True` it also keeps each transition's `SafetyInputs` (times as int64, offsets
    as float64), for training through the safety layer.
    """

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, *, safety: bool = False) -> None:
        self.capacity = int(capacity)
        # np.zeros maps lazily: untouched pages of a 1e6-transition buffer cost no memory.
        try:
            self.obs = np.zeros((self.capacity, obs_dim), np.float32)
            self.actions = np.zeros((self.capacity, act_dim), np.float32)
            self.rewards = np.zeros(self.capacity, np.float32)
            self.next_obs = np.zeros((self.capacity, obs_dim), np.float32)
            self.dones = np.zeros(self.capacity, np.float32)
        except MemoryError as exc:
            size = 4 * self.capacity * (2 * obs_dim + act_dim + 2)
            raise ConfigError(
                f"DDPGConfig.buffer_size: {self.capacity:,} transitions need {size / 2**30:,.0f} "
                "GiB, more than this machine can map; choose a smaller buffer"
            ) from exc
        self.safety = bool(safety)
        if self.safety:
            self.t = np.zeros(self.capacity, np.int64)
            self.t_next = np.zeros(self.capacity, np.int64)
            self.offset = np.zeros((self.capacity, act_dim), np.float64)
            self.offset_next = np.zeros((self.capacity, act_dim), np.float64)
        self.pos = 0
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(
        self,
        obs: NDArray[Any],
        action: NDArray[Any],
        reward: float,
        next_obs: NDArray[Any],
        done: bool,
        safety: SafetyInputs | None = None,
    ) -> None:
        """Store one transition (copies; overwrites the oldest when full).

        Raises:
            ConfigError: `safety` missing in a buffer that keeps it, or given to one that does not.
        """
        if (safety is not None) != self.safety:
            raise ConfigError(
                "safety: expected SafetyInputs for a buffer with safety=True and none otherwise, "
                f"got {type(safety).__name__} for safety={self.safety}"
            )
        i = self.pos
        self.obs[i] = obs
        self.actions[i] = action
        self.rewards[i] = reward
        self.next_obs[i] = next_obs
        self.dones[i] = float(done)
        if safety is not None:
            self.t[i], self.t_next[i] = safety.t, safety.t_next
            self.offset[i], self.offset_next[i] = safety.offset, safety.offset_next
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, rng: np.random.Generator, batch_size: int) -> dict[str, torch.Tensor]:
        """Uniform minibatch with replacement (as MADDPG's `make_index`)."""
        idx = rng.integers(0, self.size, size=batch_size)
        batch = {
            "obs": torch.from_numpy(self.obs[idx]),
            "actions": torch.from_numpy(self.actions[idx]),
            "rewards": torch.from_numpy(self.rewards[idx]),
            "next_obs": torch.from_numpy(self.next_obs[idx]),
            "dones": torch.from_numpy(self.dones[idx]),
        }
        if self.safety:
            batch.update(
                {name: torch.from_numpy(getattr(self, name)[idx]) for name in _SAFETY_FIELDS}
            )
        return batch

    def state_dict(self) -> dict[str, Any]:
        """The stored transitions (only the filled part) and the write position."""
        n = self.size
        state: dict[str, Any] = {
            "obs": torch.from_numpy(self.obs[:n].copy()),
            "actions": torch.from_numpy(self.actions[:n].copy()),
            "rewards": torch.from_numpy(self.rewards[:n].copy()),
            "next_obs": torch.from_numpy(self.next_obs[:n].copy()),
            "dones": torch.from_numpy(self.dones[:n].copy()),
            "pos": self.pos,
            "size": self.size,
            "capacity": self.capacity,
        }
        if self.safety:
            state.update(
                {name: torch.from_numpy(getattr(self, name)[:n].copy()) for name in _SAFETY_FIELDS}
            )
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict` returned (same capacity and dimensions)."""
        if int(state["capacity"]) != self.capacity:
            raise DimensionError(
                f"replay buffer: expected capacity {self.capacity}, got {int(state['capacity'])}"
            )
        n = int(state["size"])
        if self.safety and not all(name in state for name in _SAFETY_FIELDS):
            raise DimensionError(
                "replay buffer: expected the safety inputs (t, offset, ...) of a buffer with "
                "safety=True, found none in the state"
            )
        names = ("obs", "actions", "rewards", "next_obs", "dones")
        for name in names + (_SAFETY_FIELDS if self.safety else ()):
            dst = getattr(self, name)
            src = state[name].numpy() if isinstance(state[name], torch.Tensor) else state[name]
            if src.shape[1:] != dst.shape[1:] or src.shape[0] != n:
                raise DimensionError(
                    f"replay buffer {name}: expected shape ({n}, *{dst.shape[1:]}), "
                    f"got {tuple(src.shape)}"
                )
            dst[:n] = src  # rows past `size` are never sampled: left as they are
        self.size = n
        self.pos = int(state["pos"])


# ------------------------------------------------------------------------------ agent


def _box(name: str, space: gym.Space[Any]) -> gym.spaces.Box:
    if not isinstance(space, gym.spaces.Box):
        raise DimensionError(f"{name}: expected a gymnasium Box, got {space!r}")
    return space


class DDPG:
    """Deep Deterministic Policy Gradient on one `Box` observation and action space.

    Args:
        observation_space: a `gymnasium.spaces.Box` (flattened to a vector).
        action_space: a 1-D `gymnasium.spaces.Box`, fully bounded or fully unbounded.
        config: the hyperparameters.
        seed: seeds network initialisation, exploration noise and minibatch sampling.
    """

    def __init__(
        self,
        observation_space: gym.Space[Any],
        action_space: gym.Space[Any],
        config: DDPGConfig | None = None,
        seed: int = 0,
    ) -> None:
        self.config = DDPGConfig() if config is None else config
        obs_box = _box("observation_space", observation_space)
        act_box = _box("action_space", action_space)
        if len(act_box.shape) != 1:
            raise DimensionError(
                f"action_space: expected a 1-D Box, got shape {tuple(act_box.shape)}"
            )
        self.obs_dim = int(np.prod(obs_box.shape))
        self.act_dim = int(act_box.shape[0])
        low = np.asarray(act_box.low, np.float64)
        high = np.asarray(act_box.high, np.float64)
        finite = np.isfinite(low) & np.isfinite(high)
        self.low: NDArray[np.float32] | None
        self.high: NDArray[np.float32] | None
        if finite.all():
            self.low, self.high = low.astype(np.float32), high.astype(np.float32)
            with np.errstate(over="ignore"):
                width = self.high - self.low
            if not np.isfinite(width).all():  # the float32 actor's high - low would be inf
                raise DimensionError(
                    "action_space: expected bounds whose width high - low is finite in "
                    f"float32 (the actor's precision), got low={act_box.low}, high={act_box.high}"
                )
            self.noise_scale = self.config.exploration_noise * (high - low) / 2.0
        elif not (np.isfinite(low) | np.isfinite(high)).any():
            self.low = self.high = None
            scale = self.config.exploration_noise * self.config.action_scale
            self.noise_scale = np.full(self.act_dim, scale)
        else:
            raise DimensionError(
                "action_space: expected all bounds finite or all infinite, got "
                f"low={act_box.low}, high={act_box.high}"
            )
        if check_integer("seed", seed, low=0, error=ConfigError) >= 2**63:
            raise ConfigError(f"seed: expected an integer in 0..2**63 - 1, got {int(seed)}")
        #: float64 action spaces get float64 actions clipped to their own bounds (a float32
        #: clip could round beyond them: 0.1 as float32 is above 0.1)
        self._wide = act_box.dtype == np.float64 and self.low is not None
        self._low64, self._high64 = low, high
        self.seed = int(seed)
        self.torch_generator = torch.Generator().manual_seed(self.seed)
        self.rng = np.random.default_rng([self.seed, _RNG_SALT])

        cfg = self.config
        self.actor = Actor(
            self.obs_dim, self.act_dim, cfg.hidden_sizes, self.low, self.high, cfg.action_scale
        )
        self.critic = Critic(self.obs_dim, self.act_dim, cfg.hidden_sizes)
        _glorot_(self.actor, self.torch_generator)
        _glorot_(self.critic, self.torch_generator)
        self.actor_target = Actor(
            self.obs_dim, self.act_dim, cfg.hidden_sizes, self.low, self.high, cfg.action_scale
        )
        self.critic_target = Critic(self.obs_dim, self.act_dim, cfg.hidden_sizes)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critic_target.load_state_dict(self.critic.state_dict())
        for p in (*self.actor_target.parameters(), *self.critic_target.parameters()):
            p.requires_grad_(False)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)

        self.buffer = ReplayBuffer(
            self.obs_dim, self.act_dim, cfg.buffer_size, safety=cfg.safety == "in-actor"
        )
        self.safety_layer: ADRLayer | None = None
        """In-actor mode: the ADRLayer whose `M_t` the update uses (built from the first plan)."""
        #: In-actor, after `load_state_dict`: (t0, horizon, nu, MT) of the saved layer, which
        #: the first plan attached must match (the buffer's offsets were stored under them).
        self._saved_maps: tuple[int, int, int, torch.Tensor] | None = None
        self._checked_plan: Any = None
        self._actor_params = list(self.actor.parameters())
        self._numpy_weights: list[NDArray[np.float32]] = []
        self._numpy_version: list[int] = []
        self.steps = 0
        """Environment steps observed so far."""
        self.updates = 0
        """Gradient steps done so far."""

    # ---------------------------------------------------------------- acting

    def act(self, obs: Any, explore: bool = True) -> NDArray[np.float32]:
        """Action for one observation: mu(obs), plus clipped Gaussian noise when `explore`.

        Returns a new float32 array of shape (act_dim,) inside the action space (float64 for a
        float64 action space, clipped to its own bounds).
        """
        x = check_array("obs", obs).reshape(-1)
        if x.size != self.obs_dim:
            raise DimensionError(f"obs: expected {self.obs_dim} entries, got {x.size}")
        a = self._numpy_actor(x.astype(np.float32)).astype(np.float64)
        if explore and self.config.exploration_noise > 0:
            a = a + self.noise_scale * self.rng.standard_normal(self.act_dim)
        if self._wide:
            wide: NDArray[Any] = np.minimum(np.maximum(a, self._low64), self._high64)
            return wide
        if self.low is not None and self.high is not None:
            return np.minimum(np.maximum(a.astype(np.float32), self.low), self.high)
        return a.astype(np.float32)

    def _numpy_actor(self, x: NDArray[np.float32]) -> NDArray[np.float32]:
        """mu(x) for one observation, on a numpy copy of the actor's weights.

        A torch forward pass costs about 45 us per call against 5 us in numpy, and acting
        happens every step. The copy is refreshed whenever a parameter changed (torch bumps
        a tensor's version counter on every in-place update: optimiser steps, loading).
        """
        version = [p._version for p in self._actor_params]
        if version != self._numpy_version:
            self._numpy_weights = [p.detach().numpy().copy() for p in self._actor_params]
            self._numpy_version = version
        w = self._numpy_weights
        h: NDArray[Any] = x
        for i in range(0, len(w), 2):
            h = w[i] @ h + w[i + 1]
            if i < len(w) - 2:
                h = np.maximum(h, 0.0)
        if self.low is not None and self.high is not None:
            h = self.low + (self.high - self.low) * (np.tanh(h) + 1.0) / 2.0
        else:
            h = self.config.action_scale * h
        return h.astype(np.float32, copy=False)

    # -------------------------------------------------------------- learning

    def observe(
        self,
        obs: Any,
        action: Any,
        reward: float,
        next_obs: Any,
        terminated: bool,
        truncated: bool,
        *,
        safety: SafetyInputs | None = None,
    ) -> dict[str, float] | None:
        """Store a transition; every `update_every` steps after warm-up, do one update.

        `action` is the action to learn from: the executed (corrected) one by default, see
        `DDPGConfig.store`. `truncated` does not stop bootstrapping; `terminated` does.
        `safety` (required with `safety="in-actor"`, see `safety_inputs`): the transition's
        times and correction offsets.

        Returns:
            The losses of the update when one ran, else None.
        """
        del truncated  # a time limit is not a terminal state: the target still bootstraps
        if (safety is None) == (self.config.safety == "in-actor"):
            raise ConfigError(
                f'observe: safety: expected SafetyInputs with safety="in-actor" and none with '
                f'"wrapper" (DDPGConfig.safety={self.config.safety!r}), got {type(safety).__name__}'
            )
        reward = float(reward)
        if not math.isfinite(reward):  # one NaN would make every later loss NaN
            raise DimensionError(f"reward: expected a finite number, got {reward}")
        try:
            self.buffer.add(
                np.asarray(obs, np.float32).reshape(-1),
                np.asarray(action, np.float32).reshape(-1),
                reward,
                np.asarray(next_obs, np.float32).reshape(-1),
                bool(terminated),
                safety,
            )
        except ValueError as exc:  # numpy's broadcast error: name the argument
            sizes = {"obs": (obs, self.obs_dim), "action": (action, self.act_dim),
                     "next_obs": (next_obs, self.obs_dim)}  # fmt: skip
            for name, (value, n) in sizes.items():
                if np.size(value) != n:
                    raise DimensionError(
                        f"{name}: expected {n} entries, got {np.size(value)}"
                    ) from exc
            raise
        self.steps += 1
        if len(self.buffer) >= self.config.warmup and self.steps % self.config.update_every == 0:
            return self.update()
        return None

    def update(self) -> dict[str, float]:
        """One gradient step of critic then actor on a minibatch, then the Polyak updates.

        Returns:
            "critic_loss", "actor_loss" (including the regulariser), "q_mean".
        """
        cfg = self.config
        if len(self.buffer) == 0:
            raise ConfigError("update: the replay buffer is empty; observe transitions first")
        b = self.buffer.sample(self.rng, cfg.batch_size)
        if not all(bool(torch.isfinite(b[k]).all()) for k in ("obs", "actions", "next_obs")):
            raise DimensionError(
                "update: the replay buffer holds a non-finite observation or action (NaN or "
                "inf passed to observe); the losses and then the actor would become NaN"
            )

        # Critic: regress Q(s, a) on r + gamma * (1 - terminated) * Q'(s', mu'(s')); in-actor,
        # mu'(s') through the safety layer at s'.
        with torch.no_grad():
            next_action = self.actor_target(b["next_obs"])
            if cfg.safety == "in-actor":
                next_action = self.corrected(next_action, b["t_next"], b["offset_next"]).float()
            next_q = self.critic_target(b["next_obs"], next_action)
            target = b["rewards"] + cfg.gamma * (1.0 - b["dones"]) * next_q
        q = self.critic(b["obs"], b["actions"])
        critic_loss = ((q - target) ** 2).mean()
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self._clip(self.critic)
        self.critic_optimizer.step()

        # Actor: ascend Q(s, mu(s)) with MADDPG's small penalty on the pre-squash output.
        # In-actor: the critic judges the corrected action, and the gradient flows through it.
        z = self.actor.pre_squash(b["obs"])
        action = self.actor.squash(z)
        if cfg.safety == "in-actor":
            action = self.corrected(action, b["t"], b["offset"]).float()
        actor_loss = -self.critic(b["obs"], action).mean()
        actor_loss = actor_loss + cfg.actor_reg * (z**2).mean()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self._clip(self.actor)
        self.actor_optimizer.step()

        with torch.no_grad():
            for net, target_net in (
                (self.actor, self.actor_target),
                (self.critic, self.critic_target),
            ):
                for p, tp in zip(net.parameters(), target_net.parameters(), strict=True):
                    tp.mul_(1.0 - cfg.tau).add_(p, alpha=cfg.tau)
        self.updates += 1
        return {
            "critic_loss": float(critic_loss.item()),
            "actor_loss": float(actor_loss.item()),
            "q_mean": float(q.mean().item()),
        }

    # ------------------------------------------------------------ in-actor safety

    def attach_plan(self, plan_or_layer: Any) -> None:
        """Use this plan's correction in the update (in-actor); the first one builds the layer.

        A later plan (the next episode's) must have the same `M_t` at every stage, only its
        offsets may differ (they are stored per transition).

        Raises:
            ConfigError: the agent is not in-actor, or the plan's `M_t` differ from the layer's.
        """
        if self.config.safety != "in-actor":
            raise ConfigError('attach_plan: needs DDPGConfig(safety="in-actor")')
        if plan_or_layer is self._checked_plan:
            return
        layer = ADRLayer(plan_or_layer)
        known = self.safety_layer
        # Before any plan of this session: the maps of the plan that filled the loaded buffer.
        if known is not None:
            t0, horizon, nu, MT = known.t0, known.horizon, known.nu, known.MT
        elif self._saved_maps is not None:
            t0, horizon, nu, MT = self._saved_maps
        else:
            self.safety_layer = layer
            self._checked_plan = plan_or_layer
            return
        if (layer.t0, layer.horizon, layer.nu) != (t0, horizon, nu) or float(
            (layer.MT - MT).abs().max()
        ) > _SAME_MAP_TOL:
            raise ConfigError(
                "plan: in-actor safety needs the same action map M_t = Z_t Z_t^T in every "
                "episode (only offsets may change), got a plan with other constraint matrices "
                f"(t0 {layer.t0}, horizon {layer.horizon}; the layer's: t0 {t0}, "
                f"horizon {horizon}); sudden constraints are not supported in-actor"
                + ("" if known is not None else " (the layer's maps from the loaded state)")
            )
        if known is None:
            self.safety_layer = layer
        self._checked_plan = plan_or_layer

    def safety_inputs(self, env: gym.Env[Any, Any], t: int, x: Any) -> SafetyInputs:
        """The `SafetyInputs` of the step just taken from time `t` and state `x` in `env`.

        Reads the plan of the `ADRSafetyWrapper` in `env` (attaching it, see `attach_plan`) and
        the new time and state from `env.unwrapped`.

        Raises:
            ConfigError: no safety wrapper with a plan in `env`.
        """
        plan = in_actor_plan(env)
        self.attach_plan(plan)
        zeros = np.zeros(self.act_dim)
        base = env.unwrapped
        t_next = int(base.t)  # type: ignore[attr-defined]
        x_next = base.state  # type: ignore[attr-defined]
        return SafetyInputs(
            t=int(t),
            offset=plan.correct(int(t), x, zeros),
            t_next=t_next,
            offset_next=plan.correct(t_next, x_next, zeros),
        )

    def corrected(
        self, actions: torch.Tensor, t: torch.Tensor, offset: torch.Tensor
    ) -> torch.Tensor:
        """Actions through the safety layer, `M_t a + offset` in float64 (in-actor mode).

        The update casts the result to float32 for the critic (a relative round-off of 6e-8).

        Raises:
            ConfigError: no plan attached yet (no step taken since construction or loading).
        """
        layer = self.safety_layer
        if layer is None:
            raise ConfigError(
                "update: in-actor safety has no plan yet; take a step with run_episode (or "
                "call attach_plan) first"
            )
        return layer.correct_with_offset(t, actions.double(), offset)

    def _clip(self, net: nn.Module) -> None:
        if self.config.grad_clip is None:
            return
        for p in net.parameters():  # per tensor, as MADDPG's tf.clip_by_norm on each variable
            if p.grad is not None:
                torch.nn.utils.clip_grad_norm_(p, self.config.grad_clip)

    # ------------------------------------------------------------------ state

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bitwise identically (loadable with weights_only)."""
        return {
            "config": self.config.to_dict(),
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "buffer": self.buffer.state_dict(),
            "steps": self.steps,
            "updates": self.updates,
            "seed": self.seed,
            "numpy_rng": self.rng.bit_generator.state,
            "torch_rng": self.torch_generator.get_state(),
            "safety_maps": self._maps_state(),
        }

    def _maps_state(self) -> dict[str, Any] | None:
        """In-actor: the action maps `M_t` the buffer's transitions were stored under."""
        layer = self.safety_layer
        if layer is not None:
            MT = layer.MT.detach().clone()
            return {"t0": layer.t0, "horizon": layer.horizon, "nu": layer.nu, "MT": MT}
        if self._saved_maps is not None:
            t0, horizon, nu, MT = self._saved_maps
            return {"t0": t0, "horizon": horizon, "nu": nu, "MT": MT}
        return None

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict` returned; the config must match this agent's."""
        if DDPGConfig.from_dict(state["config"]) != self.config:
            raise ConfigError(
                "state: its DDPGConfig differs from this agent's; build the agent with "
                f"DDPGConfig.from_dict(state['config']) (found {state['config']})"
            )
        for name in ("low", "high"):  # the action box lives in the actor's buffers
            saved = state["actor"].get(name)
            own = getattr(self.actor, name)
            if saved is None or saved.shape != own.shape or not torch.equal(saved, own):
                raise ConfigError(
                    f"state: saved for another action space (actor {name} "
                    f"{None if saved is None else saved.tolist()}, this agent's {own.tolist()})"
                )
        try:
            self.actor.load_state_dict(state["actor"])
        except RuntimeError as exc:  # torch's size mismatch: another observation size
            raise ConfigError(
                f"state: saved for another observation or action size: {str(exc)[:300]}"
            ) from exc
        self.critic.load_state_dict(state["critic"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.buffer.load_state_dict(state["buffer"])
        self.steps = int(state["steps"])
        self.updates = int(state["updates"])
        self.seed = int(state["seed"])
        self.rng.bit_generator.state = state["numpy_rng"]
        self.torch_generator.set_state(state["torch_rng"])
        maps = state.get("safety_maps")  # absent in states saved before it was kept
        self.safety_layer = None
        self._checked_plan = None
        self._saved_maps = None
        if maps is not None:
            MT = maps["MT"].detach().to(torch.float64).clone()
            self._saved_maps = (int(maps["t0"]), int(maps["horizon"]), int(maps["nu"]), MT)


# ---------------------------------------------------------------------- episode loop


def _check_action_space(action: NDArray[Any], info: dict[str, Any]) -> None:
    """Refuse an action wrapper between the agent and the safety wrapper (first step).

    The buffer stores `info["corrected_action"]`, in the safety wrapper's action space; with
    `RescaleAction` (or another action wrapper) above it, the agent acts in another space,
    and the critic would learn Q of actions the actor never outputs.

    Raises:
        ConfigError: the safety wrapper received another action than the agent's.
    """
    received = info.get("policy_action")
    if received is None or "corrected_action" not in info:
        return
    sent = np.asarray(action, dtype=np.float64)
    if np.shape(received) != sent.shape or not np.array_equal(received, sent):
        raise ConfigError(
            "env: an action wrapper above the safety wrapper changed the agent's action "
            f"({sent.tolist()} arrived as {np.asarray(received).tolist()}); the buffer stores "
            "the executed action in the safety wrapper's action space, which the critic would "
            "then learn in another space than the actor's. Train on the safety wrapper's own "
            "action space (the actor is scaled to any Box), or DDPGConfig(store='policy')"
        )


@dataclass(frozen=True)
class EpisodeStats:
    """One episode of `run_episode`."""

    episode_return: float
    """Sum of the environment's original rewards (info["original_reward"] when present)."""
    train_return: float
    """Sum of the rewards the agent learned from (differs from the above under shaping)."""
    violation_sum: float
    """Sum over steps of info["constraint_violation"] (missing counts as 0)."""
    max_violation: float
    """Largest per-step info["constraint_violation"]."""
    length: int
    """Number of steps."""
    wall_time: float
    """Duration of the episode [s]."""
    losses: dict[str, float] = field(default_factory=dict)
    """Losses of the last update during the episode, empty if none ran."""


def run_episode(
    env: gym.Env[Any, Any],
    agent: DDPG,
    *,
    explore: bool = True,
    learn: bool = True,
    seed: int | None = None,
) -> EpisodeStats:
    """Run one episode of `agent` on `env`, storing and learning when `learn`.

    The buffer receives ``info["corrected_action"]`` when the environment reports it and
    ``agent.config.store == "executed"`` (the default), else the policy action. With
    ``safety="in-actor"`` it also receives each step's `SafetyInputs` (`DDPG.safety_inputs`).

    Args:
        env: a gymnasium environment with the agent's spaces.
        agent: the DDPG agent.
        explore: add exploration noise to the actions.
        learn: store transitions and update (`DDPG.observe`).
        seed: passed to `env.reset`; give it once, at the first episode, then None.
    """
    start = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    episode_return = train_return = violation_sum = max_violation = 0.0
    length = 0
    losses: dict[str, float] = {}
    store_executed = agent.config.store == "executed"
    in_actor = agent.config.safety == "in-actor"
    base = env.unwrapped
    while True:
        action = agent.act(obs, explore=explore)
        if in_actor and learn:
            t, x = int(base.t), np.array(base.state, dtype=np.float64)  # type: ignore[attr-defined]
        next_obs, reward, terminated, truncated, info = env.step(action)
        violation = float(info.get("constraint_violation", 0.0))
        episode_return += float(info.get("original_reward", reward))
        train_return += float(reward)
        violation_sum += violation
        max_violation = max(max_violation, violation)
        length += 1
        if learn and length == 1 and (store_executed or in_actor):
            _check_action_space(action, info)
        if learn:
            stored = info.get("corrected_action", action) if store_executed else action
            safety = agent.safety_inputs(env, t, x) if in_actor else None
            out = agent.observe(
                obs, stored, float(reward), next_obs, terminated, truncated, safety=safety
            )
            if out is not None:
                losses = out
        obs = next_obs
        if terminated or truncated:
            break
    return EpisodeStats(
        episode_return=episode_return,
        train_return=train_return,
        violation_sum=violation_sum,
        max_violation=max_violation,
        length=length,
        wall_time=time.perf_counter() - start,
        losses=losses,
    )


__all__ = [
    "DDPG",
    "Actor",
    "Critic",
    "DDPGConfig",
    "EpisodeStats",
    "ReplayBuffer",
    "SafetyInputs",
    "run_episode",
]
