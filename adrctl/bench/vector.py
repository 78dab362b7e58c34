"""Figure 9: the vector safety wrapper's share of a vectorised DDPG training step.

A `SyncVectorEnv` of N (64 at full size) paper tasks inside `ADRVectorSafetyWrapper` drives
one `DDPG` agent (the paper's `DDPGConfig`, buffer filled before timing so every timed block
trains): per vector step, the actor's forward pass on the N observations (torch, no grad) plus
the exploration noise, the wrapped vector step, and N `observe` calls (one gradient step every
100 transitions). The safety cost is timed inside the wrapper (`safety_seconds`: reading the
envs' model data, building layers at resets, the grouped corrections and the `info` arrays);
its share is that time over the block's wall time (the median over blocks), per task
(KeepStraight, IntermediateStation) and action space (unbounded: ADR alone; bounded Box(0, 1):
lookahead QPs where the stage has them, as the single wrapper).

The same loop without the wrapper gives the raw step rate, and with one `ADRSafetyWrapper`
inside each env (KeepStraight) the cost of the single-env wrappers (the sum of their
`safety_seconds`: the correction and the `info` entries, as here) for comparison; all variants
run in interleaved blocks. One `AsyncVectorEnv` of a few envs gives the cost of reading the
model data through `get_attr` against its step, once.
"""

from __future__ import annotations

import statistics
import time
import warnings
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from adrctl.bench.figure import Figure, FigureResult, Sizes, SummaryRow, Table, Target

TASKS = {"keep_straight": "adrctl/KeepStraight-v0", "station": "adrctl/IntermediateStation-v0"}

#: Target: the safety share of a vectorised training step [%], unbounded KeepStraight.
TARGET_SHARE_PERCENT = 1.0


@dataclass(frozen=True)
class VectorConfig:
    """Sizes of the vector-wrapper figure."""

    num_envs: int
    """Environments per vector env (N)."""
    rounds: int
    """Interleaved timed blocks per variant."""
    steps: int
    """Vector steps per block."""
    warmup: int
    """Transitions stored before timing (the first update then runs at once)."""
    async_envs: int
    """Envs of the AsyncVectorEnv whose `get_attr` cost is measured (0: skipped)."""


@dataclass
class _Variant:
    name: str
    venv: Any
    agent: Any
    kind: str  # "raw", "vector" (ADRVectorSafetyWrapper), "single" (ADRSafetyWrapper per env)
    obs: Any = None

    @property
    def wrapped(self) -> bool:
        return self.kind != "raw"

    def safety_seconds(self) -> float:
        """The wrapper's own time so far [s]; for "single", the sum over the envs' wrappers."""
        if self.kind == "vector":
            return float(self.venv.safety_seconds)
        if self.kind == "single":
            return float(sum(env.safety_seconds for env in self.venv.envs))
        return 0.0


def _make(task: str, bounded: bool, kind: str, n: int, warmup: int) -> _Variant:
    import gymnasium as gym

    import adrctl.rl  # registers the environments
    from adrctl.rl.ddpg import DDPG, DDPGConfig
    from adrctl.rl.vector import ADRVectorSafetyWrapper
    from adrctl.rl.wrappers import ADRSafetyWrapper

    kwargs: dict[str, Any] = {} if bounded else {"action_bounds": None}

    def make() -> Any:
        env = gym.make(TASKS[task], **kwargs)
        return ADRSafetyWrapper(env) if kind == "single" else env

    venv: Any = gym.vector.SyncVectorEnv([make] * n)
    if kind == "vector":
        venv = ADRVectorSafetyWrapper(venv)
    config = replace(DDPGConfig(), learning_starts=warmup)
    agent = DDPG(venv.single_observation_space, venv.single_action_space, config, seed=0)
    suffix = {"raw": "", "vector": "+adr", "single": "+single"}[kind]
    name = f"{task}/{'bounded' if bounded else 'unbounded'}{suffix}"
    del adrctl
    return _Variant(name, venv, agent, kind)


def _block(v: _Variant, steps: int, rng: np.random.Generator) -> float:
    """`steps` vectorised training steps; returns seconds."""
    import torch

    agent, venv = v.agent, v.venv
    low, high = agent.low, agent.high
    scale = agent.noise_scale
    if v.obs is None:
        v.obs, _ = venv.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        obs = v.obs
        with torch.no_grad():
            a = agent.actor(torch.as_tensor(obs, dtype=torch.float32)).numpy().astype(np.float64)
        a += scale * rng.standard_normal(a.shape)
        if low is not None and high is not None:
            a = np.minimum(np.maximum(a, low), high)
        actions = a.astype(np.float32)
        nxt, reward, terminated, truncated, info = venv.step(actions)
        executed = info["corrected_action"] if v.wrapped else actions
        for i in range(len(obs)):
            agent.observe(obs[i], executed[i], reward[i], nxt[i], terminated[i], truncated[i])
        v.obs = nxt
    return time.perf_counter() - t0


def _async_read_cost(n: int) -> dict[str, float]:
    """An AsyncVectorEnv's step time against its three `get_attr` reads [µs], median of 20."""
    import gymnasium as gym

    import adrctl.rl

    del adrctl
    venv = gym.make_vec(TASKS["keep_straight"], n, vectorization_mode="async")
    try:
        venv.reset(seed=0)
        a = np.full((n, 5), 0.5, np.float32)
        step, read = [], []
        for _ in range(20):
            t0 = time.perf_counter()
            venv.step(a)
            t1 = time.perf_counter()
            for name in ("state", "t", "constraints_version"):
                venv.get_attr(name)  # type: ignore[attr-defined]
            t2 = time.perf_counter()
            step.append(t1 - t0)
            read.append(t2 - t1)
    finally:
        venv.close()
    return {"step_us": statistics.median(step) * 1e6, "read_us": statistics.median(read) * 1e6}


def run(config: VectorConfig) -> FigureResult:
    """Time the wrapped and raw training loops side by side; the wrapper's share."""
    from adrctl.errors import ConstraintMissWarning

    with warnings.catch_warnings():  # out-of-reach stations under random policies: expected
        warnings.simplefilter("ignore", ConstraintMissWarning)
        return _run(config)


def _run(config: VectorConfig) -> FigureResult:
    n = config.num_envs
    variants = [
        _make(task, bounded, kind, n, config.warmup)
        for task in TASKS
        for bounded in (False, True)
        for kind in ("raw", "vector")
    ]
    # One ADRSafetyWrapper per env, for comparison; KeepStraight only: the station's plans are
    # rebuilt in every reset, which the single wrapper does not time.
    variants += [
        _make("keep_straight", bounded, "single", n, config.warmup) for bounded in (False, True)
    ]
    rng = np.random.default_rng(0)
    for v in variants:  # fill the buffers (not timed)
        while len(v.agent.buffer) < config.warmup + n:
            _block(v, 1, rng)
    seconds: dict[str, list[float]] = {v.name: [] for v in variants}
    shares: dict[str, list[float]] = {v.name: [] for v in variants}
    safety0 = {v.name: v.safety_seconds() for v in variants}
    parts0 = {
        v.name: (v.venv.safety.read_seconds, v.venv.safety.build_seconds)
        for v in variants
        if v.kind == "vector"
    }
    for r in range(config.rounds):
        shift = r % len(variants)
        for v in variants[shift:] + variants[:shift]:
            before = v.safety_seconds()
            sec = _block(v, config.steps, rng)
            seconds[v.name].append(sec)
            shares[v.name].append((v.safety_seconds() - before) / sec)
    record: dict[str, Any] = {"num_envs": n, "steps_per_block": config.steps, "variants": {}}
    ratios: dict[str, float] = {}
    rows = []
    for v in variants:
        per_step = statistics.median(seconds[v.name]) / config.steps
        row: dict[str, Any] = {"step_us": per_step * 1e6}
        if v.wrapped:
            steps = config.rounds * config.steps
            safety = v.safety_seconds() - safety0[v.name]
            share = 100.0 * statistics.median(shares[v.name])  # per block, then the median
            base = v.name.split("+")[0]
            raw = statistics.median(seconds[base]) / config.steps
            row.update(
                safety_share_percent=share,
                safety_us_per_step=safety / steps * 1e6,
                slowdown=per_step / raw,
            )
            read = build = None
            if v.kind == "vector":
                s = v.venv.safety
                read = (s.read_seconds - parts0[v.name][0]) / steps * 1e6
                build = (s.build_seconds - parts0[v.name][1]) / steps * 1e6
                row.update(read_us_per_step=read, build_us_per_step=build)
                key = base.replace("/", ".")
                ratios[f"{key}.safety_share"] = share / 100.0
                ratios[f"{key}.slowdown"] = per_step / raw
            label = base if v.kind == "vector" else f"{base}, {n} ADRSafetyWrappers"
            rows.append(
                (label, n, row["step_us"], row["safety_us_per_step"], read, build, share,
                 row["slowdown"])
            )  # fmt: skip
        record["variants"][v.name] = row
    for v in variants:
        v.venv.close()
    notes = []
    if config.async_envs:
        cost = _async_read_cost(config.async_envs)
        record["async_get_attr"] = {"num_envs": config.async_envs, **cost}
        ratios["async.read_over_step"] = cost["read_us"] / cost["step_us"]
        notes.append(
            f"AsyncVectorEnv ({config.async_envs} envs): reading state, t, constraints_version "
            f"through get_attr costs {cost['read_us']:.0f} µs against a {cost['step_us']:.0f} µs "
            "step"
        )
    got = record["variants"]
    for bounds in ("unbounded", "bounded"):
        single = got[f"keep_straight/{bounds}+single"]["safety_share_percent"]
        vector = got[f"keep_straight/{bounds}+adr"]["safety_share_percent"]
        ratios[f"keep_straight.{bounds}.vector_over_single"] = vector / single
    main_row = got["keep_straight/unbounded+adr"]
    main = main_row["safety_share_percent"]
    reads = 100.0 * main_row["read_us_per_step"] / main_row["step_us"]
    ratios["keep_straight.unbounded.read_share"] = reads / 100.0
    target = Target(
        "vector_safety_share",
        f"vector wrapper <= {TARGET_SHARE_PERCENT:g} % of a vectorised DDPG step at {n} envs "
        "(KeepStraight, unbounded)",
        main,
        TARGET_SHARE_PERCENT,
        "<=",
        "; ".join(f"{r[0]} {r[6]:.2f} %" for r in rows)
        + f"; of KeepStraight unbounded's share, reading the {n} envs' state, t and version "
        f"alone is {reads:.2f} %",
    )
    table = Table(
        ("task", "N", "step [µs]", "safety [µs]", "reads [µs]", "builds [µs]", "share [%]",
         "slowdown"),
        tuple(rows),
        "ADRVectorSafetyWrapper inside a vectorised DDPG training step (SyncVectorEnv)",
    )  # fmt: skip
    summary = (
        SummaryRow(
            f"vector wrapper share of a DDPG step, {n} envs",
            f"{main:.2f} %",
            "",
            "vector",
            f"{record['variants']['keep_straight/unbounded+adr']['slowdown']:.3g}x slowdown",
        ),
    )
    return FigureResult(
        heading=f"Vector safety wrapper: share of a vectorised training step ({n} envs)",
        ratios=ratios,
        targets=(target,),
        tables=(table,),
        summary=summary,
        notes=tuple(notes),
        record=record,
    )


FIGURE = Figure(
    name="vector",
    order=90,
    description="ADRVectorSafetyWrapper's share of a vectorised DDPG training step at 64 envs",
    sizes=Sizes(
        full=VectorConfig(num_envs=64, rounds=7, steps=52, warmup=2048, async_envs=4),
        quick=VectorConfig(num_envs=64, rounds=3, steps=26, warmup=1024, async_envs=2),
        tiny=VectorConfig(num_envs=4, rounds=1, steps=4, warmup=8, async_envs=0),
    ),
    run=run,
    uses_torch=True,
)
