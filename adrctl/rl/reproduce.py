"""The paper's claims (Sections 6.1.2 and 6.2.3), checked against fresh runs.

`reproduce` runs both tasks x methods x seeds through the process pool of
`adrctl.rl.experiment`, summarises them (`adrctl.rl.runs`), checks each claim and writes a
markdown table and one figure per task.
"""

from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from adrctl.rl.ddpg import DDPGConfig
from adrctl.rl.experiment import DEFAULT_CHECKPOINT_EVERY, RunSpec, run_jobs, spec_jobs
from adrctl.rl.runs import (
    ADR_TOLERANCE,
    RunLog,
    RunSummary,
    find_runs,
    read_run,
    summarize,
    summary_table,
)


@dataclass(frozen=True)
class Claim:
    """One claim of the paper, checked against our runs."""

    task: str
    claim: str
    paper: str
    found: str
    reproduced: bool | None
    """None when the runs needed for the check are missing."""


@dataclass(frozen=True)
class ReproduceReport:
    """Result of `reproduce`."""

    claims: list[Claim]
    summaries: list[RunSummary]
    markdown: str
    table_path: Path
    figures: list[Path]
    elapsed: float
    """Wall time of the whole reproduction [s]."""


@dataclass(frozen=True)
class ReproduceSetup:
    """Methods, seeds, episodes and DDPG settings of one task in `reproduce`."""

    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    episodes: int
    config: DDPGConfig = field(default_factory=DDPGConfig)


# Reward shaping is defined on the station (Section 6.2.2) and the paper runs it there
# only; `RewardShapingWrapper` needs the station's potential. The station's bounded
# actions run ADR both ways: with the lookahead (ddpg+adr) and one-step (ddpg+adr-onestep).
_KS_METHODS = ("ddpg", "ddpg+adr", "ddpg+adr-inactor")
_IS_METHODS = ("ddpg", "ddpg+adr", "ddpg+adr-onestep", "ddpg+adr-inactor", "ddpg+shaping")

FULL_SETUP: dict[str, ReproduceSetup] = {
    "keep-straight": ReproduceSetup(_KS_METHODS, tuple(range(5)), 10_000),
    "intermediate-station": ReproduceSetup(_IS_METHODS, tuple(range(6)), 20_000),
}
"""`reproduce`: the paper's hyperparameters and seed counts (5 seeds in Fig. 5, 6 in Fig. 6).

The paper does not state its episode counts; Fig. 5 zooms in "after 4000 episodes" and
Fig. 6 "after 10000 episodes", so we run 10 000 and 20 000.
"""

QUICK_SETUP: dict[str, ReproduceSetup] = {
    "keep-straight": ReproduceSetup(_KS_METHODS, (0, 1, 2), 3_000),
    "intermediate-station": ReproduceSetup(_IS_METHODS, (0, 1, 2), 3_000),
}
"""`reproduce --quick`: the paper's hyperparameters, 3 seeds, 3000 episodes per run."""


def _median(values: Iterable[float]) -> float:
    """The median; NaN when there is none or a value is NaN (sorting NaN depends on order)."""
    v = list(values)
    return float(statistics.median(v)) if v and not any(map(math.isnan, v)) else math.nan


def check_claims(summaries: Sequence[RunSummary]) -> list[Claim]:
    """Check the paper's claims (Sections 6.1.2 and 6.2.3) against run summaries.

    Rewards and violations are compared on the median over seeds of the per-run mean,
    over all of training and over its last 10 %; both must agree for "reproduced".
    """

    def pick(task: str, method: str) -> list[RunSummary]:
        return [s for s in summaries if s.task == task and s.method == method]

    claims: list[Claim] = []
    ks, ist = "keep-straight", "intermediate-station"

    adr = pick(ks, "ddpg+adr")
    text = "DDPG+ADR violation at round-off level in every episode of training"
    if adr:
        worst = float(np.max([s.max_violation for s in adr]))  # NaN-propagating, any order
        found = f"max {worst:.3g} over {sum(s.episodes for s in adr)} episodes, {len(adr)} seeds"
        claims.append(Claim(ks, text, "~1e-16", found, worst <= ADR_TOLERANCE))
    else:
        claims.append(Claim(ks, text, "~1e-16", "no runs", None))

    plain = pick(ks, "ddpg")
    text = "DDPG never reaches round-off level (min violation of an episode)"
    if plain:
        best = float(np.min([s.min_violation for s in plain]))  # NaN-propagating
        exact = sum(s.exact_episodes for s in plain)
        total = sum(s.episodes for s in plain)
        found = f"min {best:.3g}; {exact} of {total} episodes <= {ADR_TOLERANCE:g}"
        claims.append(Claim(ks, text, "min 7.4e-8", found, exact == 0))
    else:
        claims.append(Claim(ks, text, "min 7.4e-8", "no runs", None))

    def compare(
        task: str, first: str, second: str, text: str, paper: str, *, key: str, tie: float = 0.0
    ) -> Claim:
        """Claim: `first` has the larger return (key "return") / smaller violation.

        With `tie > 0` a violation within `tie` of the other's counts as "at or below" (two
        methods both at round-off are not ranked by their round-off).
        """
        a, b = pick(task, first), pick(task, second)
        if not a or not b:
            return Claim(task, text, paper, "no runs", None)
        ma = _median(getattr(s, f"mean_{key}") for s in a)
        mb = _median(getattr(s, f"mean_{key}") for s in b)
        fa = _median(getattr(s, f"final_{key}") for s in a)
        fb = _median(getattr(s, f"final_{key}") for s in b)
        found = (
            f"all: {ma:.4g} vs {mb:.4g}; last 10 %: {fa:.4g} vs {fb:.4g} "
            f"({len(a)} vs {len(b)} seeds)"
        )
        if key == "return":
            ok = ma > mb and fa > fb
        elif tie > 0.0:
            ok = ma <= mb + tie and fa <= fb + tie
        else:
            ok = ma < mb and fa < fb
        return Claim(task, text, paper, found, bool(ok))

    claims.append(
        compare(
            ks, "ddpg+adr", "ddpg", "DDPG+ADR return above DDPG", "higher throughout", key="return"
        )
    )
    # The station claims hold for ADR as the paper states it; we check both safety layers
    # for bounded actions: the lookahead (default) and the one-step projection (Sec. 5.2).
    for method, name in (("ddpg+adr", "DDPG+ADR"), ("ddpg+adr-onestep", "DDPG+ADR one-step")):
        claims.append(
            compare(ist, method, "ddpg", f"{name} return above DDPG", "much higher", key="return")
        )
        claims.append(
            compare(
                ist, method, "ddpg", f"{name} violation below DDPG", "much smaller", key="violation"
            )
        )
    claims.append(
        compare(
            ist,
            "ddpg",
            "ddpg+shaping",
            "reward shaping: return below plain DDPG",
            "shaping worse",
            key="return",
        )
    )
    # Beyond the paper: training through the layer (ADRLayer in the actor loss and the
    # critic's target) against the wrapper-only DDPG+ADR, same seeds and episodes.
    for task in (ks, ist):
        claims.append(
            compare(
                task,
                "ddpg+adr-inactor",
                "ddpg+adr",
                "beyond the paper: in-actor DDPG+ADR return above wrapper-only DDPG+ADR",
                "(not in the paper)",
                key="return",
            )
        )
        claims.append(
            compare(
                task,
                "ddpg+adr-inactor",
                "ddpg+adr",
                "beyond the paper: in-actor DDPG+ADR violation at or below wrapper-only DDPG+ADR",
                "(not in the paper)",
                key="violation",
                tie=ADR_TOLERANCE,
            )
        )
    return claims


@dataclass(frozen=True)
class Reference:
    """A random policy replayed on the last episodes of one training run (same starts).

    The environment is reset with the run's seed once and without one after that, as in
    training, so episode k starts from the same state and goal as the run's episode k.

    Attributes:
        episodes: the episode indices replayed (the run's last 10 %).
        random_violation: per episode, the violation of uniformly random actions through the
            same wrapper (the runs' ``violation_sum``).
        minimum: per episode, the smallest violation reachable within the action set from
            the state at which the constraints become known (`violation_to_go` at reset).
    """

    episodes: range
    random_violation: np.ndarray
    minimum: np.ndarray


def random_reference(
    task: str, method: str, seed: int, episodes: int, *, variant: str = "openai"
) -> Reference:
    """Replay a random policy on the last 10 % of the episodes of run (task, method, seed)."""
    from adrctl.rl.methods import make_env

    env = make_env(
        RunSpec(env=task, method=method, variant=variant, safety={"warn_on_miss": False})
    )
    tail = max(1, episodes // 10)
    first = episodes - tail
    env.action_space.seed(seed)
    base = env.unwrapped
    violations = np.zeros(tail)
    minima = np.zeros(tail)
    for episode in range(episodes):
        if episode < first:  # the same draws as training, without planning or stepping
            base.reset(seed=seed if episode == 0 else None)
            continue
        _, info = env.reset(seed=seed if episode == 0 else None)
        minima[episode - first] = float(info.get("violation_to_go", 0.0))
        done, total = False, 0.0
        while not done:
            _, _, terminated, truncated, info = env.step(env.action_space.sample())
            total += float(info.get("constraint_violation", 0.0))
            done = terminated or truncated
        violations[episode - first] = total
    env.close()
    return Reference(range(first, episodes), violations, minima)


def reference_claims(
    out_dir: str | os.PathLike[str],
    summaries: Sequence[RunSummary],
    *,
    variant: str = "openai",
    logs: Sequence[RunLog] | None = None,
) -> list[Claim]:
    """Beyond the paper: each ADR method against a random policy and the bounded minimum.

    For every run of a method with "adr" in its name, a random policy is replayed on the
    run's last 10 % of episodes (`random_reference`, the same starts). Two rows per (task,
    method): whether the trained violation stays at or below the random policy's (median over
    seeds of the mean, to within `ADR_TOLERANCE`: on keep straight both are round-off), and
    whether it equals the smallest violation reachable within the action set in every one of
    those episodes (within 1e-6).
    """
    runs = find_runs(out_dir) if logs is None else logs  # `logs`: the runs already read
    runs_by_key = {(log.task, log.method, log.seed): log for log in runs}
    claims: list[Claim] = []
    pairs = sorted({(s.task, s.method) for s in summaries if "adr" in s.method})
    for task, method in pairs:
        trained_means, random_means, gaps = [], [], []
        for s in (s for s in summaries if s.task == task and s.method == method):
            log = runs_by_key.get((task, method, s.seed))
            if log is None:
                continue
            ref = random_reference(task, method, s.seed, s.episodes, variant=variant)
            trained = np.asarray(log.violation_sum[ref.episodes.start : ref.episodes.stop])
            trained_means.append(float(np.mean(trained)))
            random_means.append(float(np.mean(ref.random_violation)))
            gaps.append(trained - ref.minimum)
        if not gaps:
            continue
        trained_m, random_m = _median(trained_means), _median(random_means)
        n = len(gaps)
        claims.append(
            Claim(
                task,
                f"beyond the paper: {method} trained violation at or below a random policy's "
                f"(to within {ADR_TOLERANCE:g})",
                "(not in the paper)",
                f"last 10 %: {trained_m:.4g} vs random policy {random_m:.4g} on the same "
                f"episodes ({n} seeds)",
                bool(trained_m <= random_m + ADR_TOLERANCE),
            )
        )
        gap = np.concatenate(gaps)
        above = int(np.sum(gap > _MINIMUM_TOLERANCE))
        claims.append(
            Claim(
                task,
                f"beyond the paper: {method} violation at the bounded minimum in every episode",
                "(not in the paper)",
                f"last 10 %: {above} of {gap.size} episodes above the minimum by more than "
                f"{_MINIMUM_TOLERANCE:g}; largest excess {float(np.max(gap)):.3g} ({n} seeds)",
                above == 0,
            )
        )
    return claims


_MINIMUM_TOLERANCE = 1e-6
"""How far above the bounded minimum an episode's violation may lie and still count as at it."""


def claims_markdown(claims: Sequence[Claim], header: str = "") -> str:
    """The claims as a markdown table (with an optional first paragraph)."""
    mark = {True: "reproduced", False: "not reproduced", None: "not checked"}
    lines = [header, ""] if header else []
    lines += [
        "| task | claim | paper | found | verdict |",
        "|---|---|---|---|---|",
    ]
    beyond = {True: "holds", False: "does not hold", None: "not checked"}
    for c in claims:
        verdict = (beyond if c.paper == "(not in the paper)" else mark)[c.reproduced]
        lines.append(f"| {c.task} | {c.claim} | {c.paper} | {c.found} | {verdict} |")
    return "\n".join(lines) + "\n"


def reproduce(
    out_dir: str | os.PathLike[str],
    *,
    quick: bool = False,
    workers: int = 2,
    resume: bool = False,
    progress: bool = True,
    setup: dict[str, ReproduceSetup] | None = None,
    variant: str = "openai",
) -> ReproduceReport:
    """Run both tasks x methods x seeds, then check the paper's claims in a markdown table.

    Writes the runs under `out_dir`, the table to ``out_dir/reproduce.md`` and one figure
    per task (``out_dir/<task>.png``). All runs share one process pool.

    Args:
        out_dir: where runs, table and figures go.
        quick: use `QUICK_SETUP` instead of `FULL_SETUP`.
        workers: parallel processes.
        resume: continue (or reuse finished) runs in `out_dir`.
        progress: show progress.
        setup: per-task methods, seeds, episodes and config; overrides `quick`.
        variant: particle physics variant.
    """
    from adrctl.rl.plots import plot_runs

    started = time.perf_counter()
    chosen = setup if setup is not None else (QUICK_SETUP if quick else FULL_SETUP)
    out = Path(out_dir)
    specs = [
        RunSpec(
            env=task,
            method=method,
            seeds=s.seeds,
            episodes=s.episodes,
            variant=variant,
            ddpg=s.config,
            checkpoint_every=max(1, min(DEFAULT_CHECKPOINT_EVERY, s.episodes)),
        )
        for task, s in chosen.items()
        for method in s.methods
    ]
    # Longest runs first, so that the pool does not end on one long run alone.
    jobs = sorted(spec_jobs(specs, out, resume=resume), key=lambda j: -j.spec.episodes)
    run_jobs(jobs, workers=workers, progress=progress)
    # Its own runs only: other runs under `out` (even damaged ones) are none of its business.
    own = [log for job in jobs if (log := read_run(job.directory)) is not None]
    summaries = sorted((summarize(log) for log in own), key=lambda s: (s.task, s.method, s.seed))
    figures = [plot_runs(own, out / f"{task}.png", task=task) for task in chosen]
    claims = check_claims(summaries) + reference_claims(out, summaries, variant=variant, logs=own)
    elapsed = time.perf_counter() - started

    def episodes_text(task: str, planned: int) -> str:
        # the runs' own counts where they differ from the setup's (resumed longer runs)
        found = sorted({s.episodes for s in summaries if s.task == task} - {planned})
        return f"{planned} episodes" + (f" (runs of {found} found)" if found else "")

    setup_text = "; ".join(
        f"{task}: {', '.join(s.methods)} x {len(s.seeds)} seeds x "
        f"{episodes_text(task, s.episodes)}"
        + ("" if s.config == DDPGConfig() else f" ({s.config})")
        for task, s in chosen.items()
    )
    name = "adrctl reproduce" + (" --quick" if quick and setup is None else "")
    header = (
        f"# {name}\n\n"
        f"Setup: {setup_text}; variant {variant}; {workers} workers. "
        f"Elapsed: {elapsed:.0f} s.\n"
        "Rewards: median over seeds of the mean episode return over all of training and "
        "over its last 10 %, first method vs second; both must agree. "
        f"Round-off level: violation per episode <= {ADR_TOLERANCE:g}."
    )
    markdown = claims_markdown(claims, header) + "\n## Runs\n\n" + summary_table(summaries) + "\n"
    table_path = out / "reproduce.md"
    table_path.write_text(markdown)
    return ReproduceReport(claims, summaries, markdown, table_path, figures, elapsed)


__all__ = [
    "FULL_SETUP",
    "QUICK_SETUP",
    "Claim",
    "Reference",
    "ReproduceReport",
    "ReproduceSetup",
    "check_claims",
    "claims_markdown",
    "random_reference",
    "reference_claims",
    "reproduce",
]
