"""Figure 5: the cost of the safety layer in RL, KeepStraight with and without ADRSafetyWrapper.

Environment steps/s: `gym.make("adrctl/KeepStraight-v0", action_bounds=None)` (unbounded
actions, ADR alone) and the default `Box(0, 1)` (bounded: ADR, then the lexicographic QP with
daqp), each raw and wrapped, with pre-drawn float32 actions (standard normal, or uniform in the
box), resets included. DDPG training steps/s: `run_episode(env, agent)` with the paper's
`DDPGConfig` (batch 1024, updates every 100 steps) except `learning_starts` (the buffer is
filled before timing, so every timed block trains), raw and wrapped, bounded and unbounded.

Variants are interleaved block by block (a block is a few whole episodes); the figure is the
median over blocks of steps/s. The wrapper's own cost is measured inside each wrapped run, not as
a difference of two noisy runs: a pass-through `gym.Wrapper` above the safety wrapper times its
`step` and `reset`, one below it times the environment's; the difference is the wrapper's own
time (the lower timer's call overhead, about 0.2 µs, counts against the wrapper). The targets
use the wrapper's own counter (`safety_seconds`: its work in `step`, the correction and the
`info` entries, as the vector wrapper's), which leaves out only those timers' overhead; the
timers' difference is reported beside it. The plan is rebuilt at every reset, so `reset` time
is reported separately from `step` time.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from adrctl.bench.figure import Figure, FigureResult, Sizes, SummaryRow, Table, Target

ENV_ID = "adrctl/KeepStraight-v0"


class _Timer:
    """Accumulated seconds and calls of `step` and `reset` of the wrapped environment."""

    def __init__(self) -> None:
        self.step_seconds = 0.0
        self.reset_seconds = 0.0
        self.steps = 0
        self.resets = 0


def _timed(env: Any, timer: _Timer) -> Any:
    """A pass-through `gym.Wrapper` that adds its inner env's step/reset time to `timer`."""
    import gymnasium as gym

    clock = time.perf_counter

    class StepTimer(gym.Wrapper[Any, Any, Any, Any]):
        def step(self, action: Any) -> Any:
            t0 = clock()
            out = self.env.step(action)
            timer.step_seconds += clock() - t0
            timer.steps += 1
            return out

        def reset(self, **kwargs: Any) -> Any:
            t0 = clock()
            out = self.env.reset(**kwargs)
            timer.reset_seconds += clock() - t0
            timer.resets += 1
            return out

    return StepTimer(env)


@dataclass
class Variant:
    """One environment setup: the env to drive and, when wrapped, the timers around the wrapper."""

    name: str
    env: Any
    outer: _Timer | None = None
    inner: _Timer | None = None
    wrapper: Any = None

    def own_seconds(self) -> tuple[float, float]:
        """The wrapper's own (step, reset) seconds so far (0 when not wrapped)."""
        if self.outer is None or self.inner is None:
            return 0.0, 0.0
        return (
            self.outer.step_seconds - self.inner.step_seconds,
            self.outer.reset_seconds - self.inner.reset_seconds,
        )


def make_variant(bounded: bool, wrapped: bool, seed: int = 0) -> Variant:
    """KeepStraight (bounded Box(0, 1) or unbounded), raw or inside ADRSafetyWrapper."""
    import gymnasium as gym

    import adrctl.rl
    from adrctl.rl.wrappers import ADRSafetyWrapper

    kwargs: dict[str, Any] = {} if bounded else {"action_bounds": None}
    base = gym.make(ENV_ID, **kwargs)
    name = ("bounded" if bounded else "unbounded") + ("+adr" if wrapped else "")
    del adrctl  # registered the environments
    if not wrapped:
        return Variant(name, base)
    outer, inner = _Timer(), _Timer()
    wrapper = ADRSafetyWrapper(_timed(base, inner))
    return Variant(name, _timed(wrapper, outer), outer, inner, wrapper)


def _env_block(variant: Variant, actions: np.ndarray, episodes: int, seed: int) -> float:
    """Run `episodes` episodes with the given actions; return seconds."""
    env = variant.env
    t0 = time.perf_counter()
    i = 0
    for e in range(episodes):
        env.reset(seed=seed + e)
        while True:
            _, _, terminated, truncated, _ = env.step(actions[i % len(actions)])
            i += 1
            if terminated or truncated:
                break
    return time.perf_counter() - t0


def env_steps(rounds: int, episodes: int) -> dict[str, Any]:
    """Environment steps/s, raw and wrapped, unbounded and bounded (interleaved blocks)."""
    rng = np.random.default_rng(0)
    variants = [make_variant(b, w) for b in (False, True) for w in (False, True)]
    acts = {
        False: rng.standard_normal((4096, 5)).astype(np.float32),
        True: rng.uniform(0.0, 1.0, (4096, 5)).astype(np.float32),
    }
    steps = episodes * 26
    rates: dict[str, list[float]] = {v.name: [] for v in variants}
    for v in variants:  # warm-up
        _env_block(v, acts[v.name.startswith("bounded")], 2, 10_000)
    own0 = {v.name: v.own_seconds() for v in variants}
    outer0 = {v.name: (v.outer.step_seconds if v.outer else 0.0) for v in variants}
    inner0 = {
        v.name: (v.inner.step_seconds, v.inner.steps) if v.inner else (0.0, 0) for v in variants
    }
    for r in range(rounds):
        shift = r % len(variants)
        for v in variants[shift:] + variants[:shift]:
            sec = _env_block(v, acts[v.name.startswith("bounded")], episodes, 100 * r)
            rates[v.name].append(steps / sec)
    out: dict[str, Any] = {"episodes_per_block": episodes, "rounds": rounds, "variants": {}}
    for v in variants:
        row: dict[str, Any] = {"steps_per_s": statistics.median(rates[v.name])}
        if v.outer is not None and v.inner is not None:
            step_s = v.own_seconds()[0] - own0[v.name][0]
            reset_s = v.own_seconds()[1] - own0[v.name][1]
            n = rounds * steps
            row["wrapper_step_us"] = step_s / n * 1e6
            row["wrapper_reset_us_per_step"] = reset_s / n * 1e6
            row["wrapper_reset_us"] = reset_s / (rounds * episodes) * 1e6
            inner_s, inner_n = inner0[v.name]
            row["env_step_us"] = (v.inner.step_seconds - inner_s) / (v.inner.steps - inner_n) * 1e6
            row["wrapped_step_us"] = (v.outer.step_seconds - outer0[v.name]) / n * 1e6
        out["variants"][v.name] = row
    _add_slowdowns(out)
    return out


def _add_slowdowns(out: dict[str, Any]) -> None:
    """Add to each wrapped variant its slowdown: raw steps/s over wrapped steps/s."""
    for kind in ("unbounded", "bounded"):
        raw = out["variants"][kind]["steps_per_s"]
        wrapped = out["variants"][f"{kind}+adr"]["steps_per_s"]
        out["variants"][f"{kind}+adr"]["slowdown"] = raw / wrapped


def ddpg_steps(rounds: int, episodes: int, warmup_steps: int) -> dict[str, Any]:
    """DDPG training steps/s, raw and wrapped, and the wrapper's share of the training time."""
    from adrctl.rl.ddpg import DDPG, DDPGConfig, run_episode

    config = replace(DDPGConfig(), learning_starts=warmup_steps)
    variants = [make_variant(b, w) for b in (False, True) for w in (False, True)]
    agents = {
        v.name: DDPG(v.env.observation_space, v.env.action_space, config, seed=0) for v in variants
    }
    for v in variants:  # fill the buffer up to the warm-up (not timed)
        seed: int | None = 0
        while len(agents[v.name].buffer) < warmup_steps + 26:
            run_episode(v.env, agents[v.name], seed=seed)
            seed = None
    base = {
        v.name: (
            v.own_seconds(),
            getattr(v.wrapper, "safety_seconds", None) if v.wrapper is not None else None,
        )
        for v in variants
    }
    rates: dict[str, list[float]] = {v.name: [] for v in variants}
    totals = dict.fromkeys(rates, 0.0)
    updates0 = {name: agents[name].updates for name in agents}
    for r in range(rounds):
        shift = r % len(variants)
        for v in variants[shift:] + variants[:shift]:
            agent = agents[v.name]
            t0 = time.perf_counter()
            steps = 0
            for _ in range(episodes):
                steps += run_episode(v.env, agent).length
            sec = time.perf_counter() - t0
            totals[v.name] += sec
            rates[v.name].append(steps / sec)
    out: dict[str, Any] = {
        "config": {
            "batch_size": config.batch_size,
            "update_every": config.update_every,
            "hidden_sizes": list(config.hidden_sizes),
            "learning_starts": config.learning_starts,
        },
        "episodes_per_block": episodes,
        "rounds": rounds,
        "variants": {},
    }
    for v in variants:
        row: dict[str, Any] = {
            "steps_per_s": statistics.median(rates[v.name]),
            "updates": agents[v.name].updates - updates0[v.name],
        }
        if v.wrapper is not None:
            (s0, r0), counter0 = base[v.name]
            step_s, reset_s = v.own_seconds()
            step_s -= s0
            reset_s -= r0
            total = totals[v.name]
            row["wrapper_step_fraction"] = step_s / total
            row["wrapper_step_and_reset_fraction"] = (step_s + reset_s) / total
            counter = getattr(v.wrapper, "safety_seconds", None)
            if counter is not None and counter0 is not None:
                row["safety_seconds_fraction"] = (float(counter) - float(counter0)) / total
            else:
                row["safety_seconds_fraction"] = None
        out["variants"][v.name] = row
    _add_slowdowns(out)
    return out


#: Largest accepted share of the wrapper's own time in DDPG training time.
SHARE_TARGET = 0.02


@dataclass(frozen=True)
class OverheadConfig:
    """Sizes of the RL-overhead figure."""

    env_rounds: int
    """Blocks per environment variant."""
    env_episodes: int
    """Episodes per environment block."""
    ddpg_rounds: int
    """Blocks per DDPG variant."""
    ddpg_episodes: int
    """Episodes per DDPG block (a multiple of 50 in the full sizes: whole multiples of the
    100-step update period, so every block does the same number of updates)."""
    ddpg_warmup: int
    """Transitions in the replay buffer before timing (DDPG's learning_starts)."""


def measure(config: OverheadConfig) -> dict[str, Any]:
    """The overhead figure's record: env and DDPG steps/s with and without the wrapper."""
    return {
        "env": env_steps(config.env_rounds, config.env_episodes),
        "ddpg": ddpg_steps(config.ddpg_rounds, config.ddpg_episodes, config.ddpg_warmup),
    }


def _share(row: dict[str, Any]) -> tuple[float, str]:
    """The wrapper's share of training time: its own counter, else step minus inner step."""
    counter = row.get("safety_seconds_fraction")
    if counter is not None:
        return float(counter), "wrapper.safety_seconds"
    return float(row["wrapper_step_fraction"]), "step minus inner step"


def run(config: OverheadConfig) -> FigureResult:
    """The overhead figure: measure, then its ratios, targets, table and summary."""
    o = measure(config)
    env, ddpg = o["env"]["variants"], o["ddpg"]["variants"]
    ratios: dict[str, float] = {}
    targets: list[Target] = []
    summary: list[SummaryRow] = []
    for kind in ("unbounded", "bounded"):
        share, source = _share(ddpg[f"{kind}+adr"])
        ratios[f"env.{kind}.slowdown"] = env[f"{kind}+adr"]["slowdown"]
        ratios[f"ddpg.{kind}.slowdown"] = ddpg[f"{kind}+adr"]["slowdown"]
        ratios[f"ddpg.{kind}.wrapper_share"] = share
        targets.append(
            Target(
                f"wrapper_share_{kind}",
                f"wrapper's own cost <= 2 % of DDPG training time ({kind} actions)",
                share,
                SHARE_TARGET,
                "<=",
                f"measured as {source}; with the plan rebuilds at reset: "
                f"{ddpg[f'{kind}+adr']['wrapper_step_and_reset_fraction']:.2%}",
            )
        )
        summary.append(
            SummaryRow(
                f"ADRSafetyWrapper, {kind}",
                f"{share:.1%} of DDPG training time",
                "env steps/s without wrapper",
                f"{env[kind]['steps_per_s']:.3g}",
                f"{env[f'{kind}+adr']['slowdown']:.3g}x with it",
            )
        )
    rows: list[tuple[Any, ...]] = [
        (f"env {name}", r["steps_per_s"], r.get("slowdown"), r.get("wrapper_step_us"), None)
        for name, r in env.items()
    ]
    for name, r in ddpg.items():
        cell = f"{_share(r)[0]:.2%}" if "wrapper_step_fraction" in r else None
        rows.append((f"DDPG {name}", r["steps_per_s"], r.get("slowdown"), None, cell))
    table = Table(
        ("run", "steps/s", "slowdown", "wrapper µs/step", "wrapper share of training"),
        tuple(rows),
    )
    return FigureResult(
        heading="RL overhead (KeepStraight)",
        ratios=ratios,
        targets=tuple(targets),
        tables=(table,),
        summary=tuple(summary),
        record=o,
    )


FIGURE = Figure(
    name="overhead",
    order=50,
    description="KeepStraight and DDPG steps/s with and without ADRSafetyWrapper",
    sizes=Sizes(
        full=OverheadConfig(21, 20, 15, 50, 2048),
        quick=OverheadConfig(7, 10, 5, 50, 1100),
        tiny=OverheadConfig(2, 2, 2, 4, 64),
    ),
    run=run,
    uses_torch=True,
)


__all__ = [
    "ENV_ID",
    "FIGURE",
    "SHARE_TARGET",
    "OverheadConfig",
    "Variant",
    "ddpg_steps",
    "env_steps",
    "make_variant",
    "measure",
    "run",
]
