"""The method registry: a learning algorithm, optionally behind a wrapper, run episode by episode.

A `Method` is an algorithm ("ddpg", "sb3-td3", "sb3-sac") and a wrapper ("none", "adr":
`ADRSafetyWrapper`, "shaping": `RewardShapingWrapper`) with default wrapper options. The
registered methods:

==================  =========  ========  =====================================
name                algorithm  wrapper   wrapper options
==================  =========  ========  =====================================
ddpg                ddpg       none
ddpg+adr            ddpg       adr       the wrapper's defaults (lookahead)
ddpg+adr-onestep    ddpg       adr       ``lookahead=False`` (one-step, Sec. 5.2)
ddpg+adr-inactor    ddpg       adr       defaults; ``DDPGConfig(safety="in-actor")``
ddpg+shaping        ddpg       shaping
sb3-td3, sb3-sac    TD3, SAC   none
sb3-td3+adr, ...    TD3, SAC   adr
==================  =========  ========  =====================================

`register_method` adds your own (import its module in every worker with ``imports``).

Every algorithm runs as a `Learner`: one episode per call, a checkpoint payload, and a
restore that continues exactly where the checkpoint was taken (same torch thread count).
Stable-Baselines3 algorithms train at the end of each episode (``train_freq=(1,
"episode")``, ``gradient_steps=-1``: one gradient step per environment step of the
episode), so that a run is a sequence of whole episodes; SB3 stores the policy's raw
action in its replay buffer (its own behaviour), DDPG the executed one.
"""

from __future__ import annotations

import ast
import contextlib
import importlib
import inspect
import math
import os
import random
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, Protocol

import gymnasium as gym
import numpy as np
import torch

from adrctl.errors import AdrctlError, ConfigError
from adrctl.rl.ddpg import DDPG, EpisodeStats, in_actor_plan, run_episode
from adrctl.rl.spec import TASKS, RunSpec, env_id, error_place, import_modules

Algorithm = Literal["ddpg", "sb3-td3", "sb3-sac"]
WrapperKind = Literal["none", "adr", "shaping"]

ALGORITHMS: tuple[str, ...] = ("ddpg", "sb3-td3", "sb3-sac")
WRAPPERS: tuple[str, ...] = ("none", "adr", "shaping")


class NoUpdatesWarning(UserWarning):
    """A run whose warm-up is longer than the run: it will make zero gradient updates."""


@dataclass(frozen=True)
class Method:
    """A registered method: an algorithm behind an optional wrapper."""

    name: str
    """Name used in specs, on the command line and in the run layout."""
    algorithm: Algorithm
    """"ddpg" (`adrctl.rl.ddpg.DDPG`), "sb3-td3" or "sb3-sac" (Stable-Baselines3)."""
    wrapper: WrapperKind = "none"
    """"none", "adr" (`ADRSafetyWrapper`) or "shaping" (`RewardShapingWrapper`)."""
    wrapper_options: dict[str, Any] = field(default_factory=dict)
    """Default keyword arguments of the wrapper; a spec's `safety` table overrides them."""
    description: str = ""
    """One line for help texts."""
    ddpg_options: dict[str, Any] = field(default_factory=dict)
    """`DDPGConfig` fields this method sets over the spec's (e.g. ``{"safety": "in-actor"}``)."""

    def __post_init__(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise ConfigError(
                f"algorithm: expected one of {', '.join(ALGORITHMS)}, got {self.algorithm!r}"
            )
        if self.wrapper not in WRAPPERS:
            raise ConfigError(
                f"wrapper: expected one of {', '.join(WRAPPERS)}, got {self.wrapper!r}"
            )


METHODS: dict[str, Method] = {}
"""Registered methods by name."""


def register_method(method: Method, *, replace: bool = False) -> Method:
    """Add `method` to `METHODS`; an existing name is an error unless `replace`."""
    if method.name in METHODS and not replace and METHODS[method.name] != method:
        raise ConfigError(f"method: {method.name!r} is already registered")
    METHODS[method.name] = method
    return method


for _method in (
    Method("ddpg", "ddpg", description="DDPG on the plain env"),
    Method("ddpg+adr", "ddpg", "adr", description="DDPG through ADRSafetyWrapper"),
    Method(
        "ddpg+adr-onestep",
        "ddpg",
        "adr",
        {"lookahead": False},
        description="DDPG through ADRSafetyWrapper(lookahead=False), the one-step projection",
    ),
    Method(
        "ddpg+adr-inactor",
        "ddpg",
        "adr",
        ddpg_options={"safety": "in-actor"},
        description="DDPG+ADR trained through the layer (ADRLayer in the actor loss and target)",
    ),
    Method("ddpg+shaping", "ddpg", "shaping", description="DDPG with potential-based shaping"),
    Method("sb3-td3", "sb3-td3", description="Stable-Baselines3 TD3 on the plain env"),
    Method("sb3-td3+adr", "sb3-td3", "adr", description="SB3 TD3 through ADRSafetyWrapper"),
    Method("sb3-sac", "sb3-sac", description="Stable-Baselines3 SAC on the plain env"),
    Method("sb3-sac+adr", "sb3-sac", "adr", description="SB3 SAC through ADRSafetyWrapper"),
):
    register_method(_method)


#: The option tables of a `RunSpec` that only some methods read (`uses_table`).
TABLES: tuple[str, ...] = ("ddpg", "sb3", "shaping", "safety")


def uses_table(spec: RunSpec, table: str) -> bool:
    """Whether the spec's method reads its `table` options (one of `TABLES`).

    Other tables (env_options, ...) are read by every method.

    `adrctl train --set` and a sweep's grid refuse a table that no method of theirs reads:
    its values would be recorded and ignored.
    """
    method = get_method(spec.method, spec.imports)
    if table == "ddpg":
        return method.algorithm == "ddpg"
    if table == "sb3":
        return method.algorithm != "ddpg"
    if table == "shaping":
        return method.wrapper == "shaping"
    if table == "safety":
        return method.wrapper == "adr"
    return True


def get_method(name: str, imports: tuple[str, ...] = ()) -> Method:
    """The registered method `name` (after importing `imports`, which may register it)."""
    import_modules(imports)
    if name not in METHODS:
        raise ConfigError(
            f"method: expected one of {', '.join(METHODS)} (or one registered by an "
            f"imported module), got {name!r}"
        )
    return METHODS[name]


# ----------------------------------------------------------------------------- envs


def _load_object(text: str, what: str) -> Any:
    module, colon, name = text.partition(":")
    if not colon:
        raise ConfigError(f"{what}: expected 'module:name', got {text!r}")
    try:
        obj = importlib.import_module(module)
        for part in name.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"{what}: cannot load {text!r}: {exc}") from exc
    return obj


def _check_options(what: str, options: dict[str, Any], target: Callable[..., Any]) -> None:
    params = inspect.signature(target).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return
    allowed = [n for n in params if n not in ("self", "env")]
    for key in options:
        if key not in allowed:
            raise ConfigError(
                f"{what}: unknown option {key!r} for {getattr(target, '__qualname__', target)}; "
                f"expected one of {', '.join(allowed)}"
            )


def safety_options(spec: RunSpec) -> dict[str, Any]:
    """The `ADRSafetyWrapper` keyword arguments of a spec: the method's, then `spec.safety`."""
    return {**get_method(spec.method, spec.imports).wrapper_options, **spec.safety}


def make_env(spec: RunSpec, gym_spec: gym.envs.registration.EnvSpec | None = None) -> gym.Env:
    """The spec's environment, wrapped for its method.

    Args:
        spec: the run spec (env, variant, env_options, method, safety, shaping).
        gym_spec: the registered `EnvSpec` to make instead of looking the id up (a worker
            process gets the parent's, since run-time registrations are not inherited).
    """
    method = get_method(spec.method, spec.imports)
    kwargs = dict(spec.env_options)
    if spec.env in TASKS:
        kwargs.setdefault("variant", spec.variant)
    if gym_spec is None:
        gym_spec = gym.spec(env_id(spec.env, spec.imports))
    try:
        env: gym.Env = gym.make(gym_spec, **kwargs)
    except TypeError as exc:  # an option the env's constructor does not take
        raise ConfigError(f"env_options: {gym_spec.id} does not accept them: {exc}") from exc
    if method.wrapper == "adr":
        from adrctl.rl.wrappers import ADRSafetyWrapper

        options = safety_options(spec)
        _check_options("safety", options, ADRSafetyWrapper.__init__)
        env = ADRSafetyWrapper(env, **options)
    elif method.wrapper == "shaping":
        from adrctl.rl.shaping import RewardShapingWrapper

        options = dict(spec.shaping)
        _check_options("shaping", options, RewardShapingWrapper.__init__)
        if isinstance(options.get("potential"), str):
            options["potential"] = _load_object(options["potential"], "shaping.potential")
            if not callable(options["potential"]):
                raise ConfigError(
                    f"shaping.potential: expected a callable potential(obs), got "
                    f"{type(options['potential']).__name__} from {spec.shaping['potential']!r}"
                )
        env = RewardShapingWrapper(env, **options)
    return env


def get_env_rng_state(env: gym.Env) -> dict[str, Any]:
    """The state of the environment's `np_random` (for checkpoints)."""
    return dict(env.unwrapped.np_random.bit_generator.state)


def set_env_rng_state(env: gym.Env, state: dict[str, Any]) -> None:
    """Restore `get_env_rng_state`'s result."""
    bit_generator = getattr(np.random, str(state["bit_generator"]))()
    bit_generator.state = state
    env.unwrapped.np_random = np.random.Generator(bit_generator)


def episode_steps(env: gym.Env) -> int | None:
    """Steps per episode when the env declares a time limit (`max_episode_steps`), else None."""
    spec = env.spec
    steps = None if spec is None else spec.max_episode_steps
    return None if steps is None else int(steps)


# -------------------------------------------------------------------------- learners


class Learner(Protocol):
    """One algorithm on one env, driven one episode at a time."""

    def episode(self, seed: int | None) -> EpisodeStats:
        """Run and learn from one episode; `seed` resets the env at the first one."""
        ...

    def checkpoint(self, directory: Path, episodes: int) -> dict[str, Any]:
        """A payload for checkpoint.pt (side files go into `directory`)."""
        ...

    def restore(self, directory: Path, payload: dict[str, Any]) -> None:
        """Continue from `checkpoint`'s payload."""
        ...

    def expected_updates(self, transitions: int) -> int:
        """Gradient updates a run of `transitions` environment steps makes."""
        ...


class DDPGLearner:
    """`adrctl.rl.ddpg.DDPG` with `run_episode`."""

    def __init__(self, spec: RunSpec, env: gym.Env, seed: int) -> None:
        self.env = env
        options = get_method(spec.method, spec.imports).ddpg_options
        config = replace(spec.ddpg, **options) if options else spec.ddpg
        self.agent = DDPG(env.observation_space, env.action_space, config, seed=seed)

    def episode(self, seed: int | None) -> EpisodeStats:
        """One episode of `run_episode`."""
        return run_episode(self.env, self.agent, seed=seed)

    def checkpoint(self, directory: Path, episodes: int) -> dict[str, Any]:
        """Agent state and the env's RNG."""
        return {"agent": self.agent.state_dict(), "env_rng": get_env_rng_state(self.env)}

    def restore(self, directory: Path, payload: dict[str, Any]) -> None:
        """Load the agent and the env's RNG."""
        self.agent.load_state_dict(payload["agent"])
        set_env_rng_state(self.env, payload["env_rng"])

    def expected_updates(self, transitions: int) -> int:
        """`DDPGConfig.expected_updates`."""
        return self.agent.config.expected_updates(transitions)


class _ResetRecorder(gym.Wrapper):
    """Remembers the env's RNG state just before each reset (SB3 resets inside its step)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.rng_before_reset: dict[str, Any] | None = None

    def reset(self, **kwargs: Any) -> Any:
        self.rng_before_reset = get_env_rng_state(self.env)
        return self.env.reset(**kwargs)


# SB3 keyword arguments the runner sets itself.
_SB3_FIXED = ("policy", "env", "seed", "verbose", "train_freq", "device", "_init_setup_model")


class SB3Learner:
    """A Stable-Baselines3 off-policy algorithm (TD3 or SAC), one `learn` call per episode.

    ``sb3`` options are the algorithm's keyword arguments, except those the runner sets
    (policy "MlpPolicy", seed, verbose 0, device "cpu", ``train_freq=(1, "episode")``);
    ``gradient_steps`` defaults to -1 (one per environment step). ``action_noise`` is a
    finite number σ >= 0: Gaussian noise of σ times the action box half-width (TD3's default
    0.1; SAC none unless given, as in SB3).
    """

    def __init__(self, spec: RunSpec, env: gym.Env, seed: int, algorithm: str) -> None:
        try:
            from stable_baselines3 import SAC, TD3
            from stable_baselines3.common.callbacks import BaseCallback
            from stable_baselines3.common.noise import NormalActionNoise
            from stable_baselines3.common.vec_env import DummyVecEnv
        except ImportError as exc:
            raise ConfigError(
                f"method: {spec.method!r} needs Stable-Baselines3: pip install stable-baselines3"
            ) from exc
        cls = TD3 if algorithm == "sb3-td3" else SAC
        options = dict(spec.sb3)
        for key in options:
            if key in _SB3_FIXED:
                raise ConfigError(f"sb3: option {key!r} is set by the runner; remove it")
        _check_options("sb3", options, cls.__init__)
        options.setdefault("gradient_steps", -1)
        sigma = options.pop("action_noise", 0.1 if cls is TD3 else None)
        if sigma is not None:  # SAC explores by its own policy: noise only when asked for
            if (
                isinstance(sigma, bool)
                or not isinstance(sigma, int | float)
                or not (math.isfinite(sigma) and sigma >= 0)
            ):
                raise ConfigError(
                    f"sb3.action_noise: expected a finite number σ >= 0 (Gaussian noise of σ "
                    f"action half-widths), got {sigma!r}"
                )
            # SB3 adds the noise in its scaled action space [-1, 1] (half-width 1), then
            # maps back to the box: sigma there is sigma half-widths in the env's units.
            n = int(np.asarray(env.action_space.low).size)  # type: ignore[attr-defined]
            options["action_noise"] = NormalActionNoise(np.zeros(n), np.full(n, float(sigma)))
        self.recorder = _ResetRecorder(env)
        self.env = env
        self.venv = DummyVecEnv([lambda: self.recorder])
        self.cls = cls
        self.model = cls(
            "MlpPolicy",
            self.venv,
            seed=seed,
            verbose=0,
            device="cpu",
            train_freq=(1, "episode"),
            **options,
        )
        self._quiet_logger()
        self._stats: dict[str, float] = {}

        learner = self

        class _Stats(BaseCallback):
            def _on_step(self) -> bool:
                info = self.locals["infos"][0]
                reward = float(self.locals["rewards"][0])
                s = learner._stats
                violation = float(info.get("constraint_violation", 0.0))
                s["return"] += float(info.get("original_reward", reward))
                s["train_return"] += reward
                s["violation_sum"] += violation
                s["max_violation"] = max(s["max_violation"], violation)
                s["length"] += 1
                return True

        self.callback = _Stats()

    def _quiet_logger(self) -> None:
        """A logger with no output and no folder, unless the options ask for TensorBoard.

        SB3's default logger (verbose 0) makes an empty ``SB3-<date>`` folder in the temporary
        directory at every `learn`, that is at every episode here.
        """
        if getattr(self.model, "tensorboard_log", None) is None:
            from stable_baselines3.common.logger import Logger

            self.model.set_logger(Logger(folder=None, output_formats=[]))

    def episode(self, seed: int | None) -> EpisodeStats:
        """One episode: `learn` for one step with an episode-long rollout, then its updates."""
        start = time.perf_counter()
        self._stats = dict.fromkeys(
            ("return", "train_return", "violation_sum", "max_violation", "length"), 0.0
        )
        self.model.learn(1, callback=self.callback, reset_num_timesteps=False)
        s = self._stats
        return EpisodeStats(
            episode_return=s["return"],
            train_return=s["train_return"],
            violation_sum=s["violation_sum"],
            max_violation=s["max_violation"],
            length=int(s["length"]),
            wall_time=time.perf_counter() - start,
        )

    def checkpoint(self, directory: Path, episodes: int) -> dict[str, Any]:
        """Model and buffer files named by episode count, plus every RNG the run draws from."""
        model_file, buffer_file = f"sb3-model-{episodes}.zip", f"sb3-buffer-{episodes}.pkl"
        self.model.save(directory / model_file)
        self.model.save_replay_buffer(directory / buffer_file)
        np_state: Any = np.random.get_state()
        return {
            "model_file": model_file,
            "buffer_file": buffer_file,
            "torch_rng": torch.get_rng_state(),
            "numpy_rng": {
                "keys": torch.from_numpy(np_state[1].astype(np.int64)),
                "pos": int(np_state[2]),
                "has_gauss": int(np_state[3]),
                "cached_gaussian": float(np_state[4]),
            },
            "python_rng": repr(random.getstate()),
            "action_space_rng": dict(self.model.action_space.np_random.bit_generator.state),
            "env_rng_before_reset": self.recorder.rng_before_reset,
        }

    def restore(self, directory: Path, payload: dict[str, Any]) -> None:
        """Load model and buffer, restore the RNGs, and redo the reset that followed."""
        from stable_baselines3.common.vec_env import DummyVecEnv

        self.model = self.cls.load(directory / payload["model_file"], env=None, device="cpu")
        self._quiet_logger()
        self.model.load_replay_buffer(directory / payload["buffer_file"])
        # A fresh vector env: the first one holds the seed for its first reset.
        self.venv = DummyVecEnv([lambda: self.recorder])
        self.model.set_env(self.venv, force_reset=True)
        torch.set_rng_state(payload["torch_rng"])
        state = payload["numpy_rng"]
        keys = state["keys"].numpy().astype(np.uint32)
        np.random.set_state(
            ("MT19937", keys, state["pos"], state["has_gauss"], state["cached_gaussian"])
        )
        random.setstate(ast.literal_eval(payload["python_rng"]))
        space_rng = self.model.action_space.np_random.bit_generator
        space_rng.state = payload["action_space_rng"]
        if payload["env_rng_before_reset"] is not None:
            set_env_rng_state(self.env, payload["env_rng_before_reset"])

    def expected_updates(self, transitions: int) -> int:
        """Zero when the run never passes ``learning_starts`` [transitions], else > 0."""
        starts = int(self.model.learning_starts)
        return 0 if transitions <= starts else transitions - starts


def make_learner(spec: RunSpec, env: gym.Env, seed: int) -> Learner:
    """The `Learner` of the spec's method on `env`."""
    method = get_method(spec.method, spec.imports)
    if method.algorithm == "ddpg":
        return DDPGLearner(spec, env, seed)
    return SB3Learner(spec, env, seed, method.algorithm)


def preflight_learner(spec: RunSpec, env: gym.Env, seed: int) -> Learner:
    """The spec's learner on `env`, after one reset of it: checks before any run starts.

    The reset makes the safety wrapper plan (constraint shapes, the state and `t` are read),
    and in-actor safety checks that the wrapper has a plan (a linear model). `env` is for the
    check only: close it afterwards.

    Raises:
        ModelError, DimensionError, ConfigError: what the first episode would raise there.
    """
    env.reset(seed=seed)
    learner = make_learner(spec, env, seed)
    if isinstance(learner, DDPGLearner) and learner.agent.config.safety == "in-actor":
        in_actor_plan(env)
    return learner


@contextlib.contextmanager
def setup_check(spec: RunSpec) -> Any:
    """Errors of the user's code in the setup checks as a `ConfigError` with their place.

    Around building the env, its reset and the learner before any run: a bug there (an
    exception that is not adrctl's, such as a `RuntimeError` in the env's `__init__`) is
    bad input of the command, exit 2, named with its file and line like one at import time.
    """
    try:
        yield
    except AdrctlError:
        raise
    except Exception as exc:
        raise ConfigError(
            f"env {spec.env!r}: the setup check (building it, one reset, the learner) raised "
            f"{type(exc).__name__}: {exc}{error_place(exc)}"
        ) from exc


def warn_if_no_updates(spec: RunSpec, learner: Learner, env: gym.Env) -> None:
    """Warn (`NoUpdatesWarning`) when the run's warm-up outlasts the run."""
    steps = episode_steps(env)
    if steps is None:
        return
    transitions = spec.episodes * steps
    if learner.expected_updates(transitions) == 0:
        warnings.warn(
            f"{spec.env}/{spec.method}: {spec.episodes} episodes x {steps} steps = "
            f"{transitions} transitions will make zero gradient updates (the warm-up is "
            "longer); lower ddpg.learning_starts / sb3.learning_starts [transitions] or "
            "run more episodes",
            NoUpdatesWarning,
            stacklevel=3,
        )


def cleanup_side_files(directory: Path, keep: dict[str, Any]) -> None:
    """Remove SB3 model/buffer files not named in the checkpoint payload `keep`."""
    names = {str(v) for k, v in keep.items() if k in ("model_file", "buffer_file")}
    for old in directory.glob("sb3-*"):
        if old.name not in names:
            with contextlib.suppress(FileNotFoundError):
                os.remove(old)


__all__ = [
    "ALGORITHMS",
    "METHODS",
    "WRAPPERS",
    "DDPGLearner",
    "Learner",
    "Method",
    "NoUpdatesWarning",
    "SB3Learner",
    "cleanup_side_files",
    "episode_steps",
    "get_env_rng_state",
    "get_method",
    "make_env",
    "make_learner",
    "preflight_learner",
    "register_method",
    "safety_options",
    "set_env_rng_state",
    "setup_check",
    "warn_if_no_updates",
]
