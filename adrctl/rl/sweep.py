"""Sweeps on Ray Tune: a grid or sampled search over any `RunSpec` field, seeds included.

A sweep file (TOML)::

    name = "lr-sweep"                 # optional; the Tune experiment name
    num_samples = 1                   # draws of the sampled fields (each a config per grid point)
    sample_seed = 0                   # optional; seeds the draws (the same configs on resume)
    max_concurrent = 2                # optional; trials at a time
    cpus_per_trial = 1

    [base]                            # a RunSpec (see adrctl.rl.spec); its seeds are a grid axis
    env = "keep-straight"
    method = "ddpg+adr"
    seeds = [0, 1]
    episodes = 200

    [grid]                            # every combination is a config
    method = ["ddpg", "ddpg+adr"]
    "ddpg.actor_lr" = [1e-2, 1e-3]

    [sample]                          # drawn once per sample (num_samples)
    "ddpg.tau" = { loguniform = [0.001, 0.05] }   # or uniform, randint, choice

The sampled fields are drawn before the sweep starts (`draw_samples`, from ``sample_seed``),
``num_samples`` times; each draw is one more config at every grid point, and every seed of
``base.seeds`` runs that same config, so the quartiles across seeds are of one config
(Tune's own sampling would draw anew per trial, that is per seed). ``randint = [low, high]``
excludes ``high``, as in Tune.

One Tune trial is one (config, seed). It writes the usual run folder under
``out_dir/runs/<config tag>/`` (`adrctl.rl.runs`) and reports every episode to Tune
(``episode``, ``return``, ``violation_sum``, ``max_violation``). A trial always resumes
its run folder, so a sweep interrupted and restored with Tune's restore finishes with the
runs an uninterrupted sweep gives. At the end, `summarize_sweep` gives the median and
quartiles across seeds per config, written to ``summary.md`` and ``summary.json``, and
``sweep.png`` plots the learning curves grouped by config.

Ray is an optional extra (``pip install "adrctl[sweep]"``): this module imports it only
when a sweep runs. Environments must be importable in Ray's workers: give them as
"module:EnvId" or list their modules in ``base.imports`` (on a cluster, installed on
every node).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import signal
import statistics
import threading
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from adrctl._validation import check_integer, check_number
from adrctl.errors import ConfigError
from adrctl.rl._procs import check_unlocked
from adrctl.rl.runs import (
    RunSummary,
    find_runs,
    logged_rows,
    read_json_object,
    run_dir,
    summarize,
)
from adrctl.rl.spec import RunSpec, read_toml

INSTALL_HINT = 'Ray Tune is not installed; pip install "adrctl[sweep]"'
"""The one line shown when a sweep is asked for without Ray."""

SAMPLERS: tuple[str, ...] = ("uniform", "loguniform", "randint", "choice")
"""Distributions of the ``[sample]`` table."""

MAX_TRIALS = 100_000
"""Most trials (configs x seeds) of one sweep: every config is listed before Tune starts."""

_TOP_KEYS = (
    "name",
    "num_samples",
    "sample_seed",
    "max_concurrent",
    "cpus_per_trial",
    "base",
    "grid",
    "sample",
)


@dataclass(frozen=True)
class SweepSpec:
    """A sweep: a base `RunSpec`, grid axes, sampled fields, and Tune settings."""

    base: RunSpec
    """The spec every trial starts from; its `seeds` are one more grid axis."""
    grid: dict[str, list[Any]] = field(default_factory=dict)
    """Field (dotted for table fields, e.g. "ddpg.tau") -> the values of the grid."""
    sample: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Field -> one distribution, e.g. ``{"loguniform": [1e-4, 1e-2]}``."""
    name: str = "sweep"
    """Tune experiment name (a folder under ``out_dir/tune``)."""
    num_samples: int = 1
    """Draws of the sampled fields, each one config per grid point (1 without them)."""
    sample_seed: int = 0
    """Seed of the draws (`draw_samples`): the same configs on every run and resume."""
    max_concurrent: int | None = None
    """Trials at a time; None: as many as the CPUs allow."""
    cpus_per_trial: float = 1.0
    """CPUs Tune reserves per trial."""

    def __post_init__(self) -> None:
        if not isinstance(self.base, RunSpec):
            raise ConfigError(f"base: expected a RunSpec, got {type(self.base).__name__}")
        for key in ("grid", "sample"):
            value = getattr(self, key)
            if not isinstance(value, Mapping):
                raise ConfigError(
                    f"{key}: expected a table (a mapping of fields), got {value!r} "
                    f"({type(value).__name__})"
                )
        for key, values in self.grid.items():
            if not isinstance(values, list) or not values:
                raise ConfigError(
                    f"grid.{key}: expected a non-empty list of values, got {values!r}"
                )
            if key in ("seeds", "seed"):
                raise ConfigError(f"grid.{key}: seeds come from base.seeds")
            seen: set[str] = set()
            for value in values:  # one folder per config: a repeated value is a clash
                whole = isinstance(value, float) and value.is_integer()  # 32.0 is 32
                text = json.dumps(int(value) if whole else value, sort_keys=True)
                if text in seen:
                    raise ConfigError(
                        f"grid.{key}: the value {value!r} is given twice (every config of a "
                        "sweep must differ; repeat a config through base.seeds)"
                    )
                seen.add(text)
        for key, dist in self.sample.items():
            if key in ("seeds", "seed"):
                raise ConfigError(f"sample.{key}: seeds come from base.seeds")
            if not isinstance(dist, Mapping) or len(dist) != 1 or next(iter(dist)) not in SAMPLERS:
                raise ConfigError(
                    f"sample.{key}: expected one of {{{', '.join(SAMPLERS)} = [...]}}, got {dist!r}"
                )
        for key, dist in self.sample.items():  # bad bounds fail here, before Ray starts
            kind, args = next(iter(dist.items()))
            if not isinstance(args, list) or not args:
                raise ConfigError(f"sample.{key}: {kind} expects a list, got {args!r}")
            _draw(np.random.default_rng(0), f"sample.{key}", kind, args)
        both = set(self.grid) & set(self.sample)
        if both:
            raise ConfigError(f"grid and sample: {', '.join(sorted(both))} given in both")
        for key in [*self.grid, *self.sample]:  # every field must exist in a RunSpec
            example = self.grid[key][0] if key in self.grid else _example(self.sample[key])
            self.base.replace(**{key: example})
        from adrctl.rl.methods import TABLES, uses_table

        methods = self.grid.get("method", [self.base.method])
        for key in [*self.grid, *self.sample]:  # a table no method uses would be ignored
            table = key.split(".", 1)[0]
            if table in TABLES and not any(
                uses_table(self.base.replace(method=m), table) for m in methods
            ):
                where = "grid" if key in self.grid else "sample"
                raise ConfigError(
                    f"{where}.{key}: the method(s) {', '.join(map(str, methods))} do not use "
                    f"the [{table}] options, so every config would run the same"
                )
        check_integer("num_samples", self.num_samples, low=1, error=ConfigError)
        if self.num_samples > 1 and not self.sample:
            raise ConfigError(
                f"num_samples: {self.num_samples} draws need [sample] fields; without them every "
                "draw is the same config (repeat a config through base.seeds)"
            )
        check_integer("sample_seed", self.sample_seed, low=0, error=ConfigError)
        if self.max_concurrent is not None:
            check_integer("max_concurrent", self.max_concurrent, low=1, error=ConfigError)
        check_number(  # Ray counts resources in steps of 1e-4; below 0.01 Tune fails
            "cpus_per_trial", self.cpus_per_trial, low=0.01, error=ConfigError
        )
        if (
            not isinstance(self.name, str)
            or not self.name.strip()
            or self.name in (".", "..")
            or any(c in self.name for c in "/\\")
        ):
            raise ConfigError(
                f"name: expected a non-empty name without '/' (a folder under tune/), "
                f"got {self.name!r}"
            )
        trials = _trial_count(self)
        if trials > MAX_TRIALS:
            seeds = len(self.base.seeds)
            raise ConfigError(
                f"num_samples and grid: {trials // seeds} configs x {seeds} seeds = {trials} "
                f"trials, expected at most {MAX_TRIALS} in one sweep; split it into several "
                "sweeps"
            )


def _example(dist: Mapping[str, Any]) -> Any:
    kind, args = next(iter(dist.items()))
    if not isinstance(args, list) or not args:
        raise ConfigError(f"sample: {kind} expects a list, got {args!r}")
    return args[0]


def load_sweep(path: str | os.PathLike[str]) -> SweepSpec:
    """Read a `SweepSpec` from a TOML file; unknown keys raise `ConfigError` naming them."""
    p = Path(path)
    data = read_toml(p)
    for key in data:
        if key not in _TOP_KEYS:
            raise ConfigError(f"{p}: unknown key {key!r}; expected one of {', '.join(_TOP_KEYS)}")
    if "base" not in data:
        raise ConfigError(f"{p}: expected a [base] table (a run spec)")
    for key in ("base", "grid", "sample"):
        if key in data and not isinstance(data[key], Mapping):
            raise ConfigError(
                f"{p}: {key}: expected a table ([{key}]), got {data[key]!r} "
                f"({type(data[key]).__name__})"
            )
    base = RunSpec.from_dict(data["base"], where=f"{p} [base]")
    try:
        return SweepSpec(
            base=base,
            grid=dict(data.get("grid", {})),
            sample=dict(data.get("sample", {})),
            name=data.get("name", p.stem),
            num_samples=data.get("num_samples", 1),
            sample_seed=data.get("sample_seed", 0),
            max_concurrent=data.get("max_concurrent"),
            cpus_per_trial=data.get("cpus_per_trial", 1.0),
        )
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from None


def draw_samples(sweep: SweepSpec) -> list[dict[str, Any]]:
    """The sampled fields' values, `num_samples` draws from `sample_seed` (empty: no fields).

    Distributions as Tune's: ``uniform = [low, high]``, ``loguniform = [low, high]`` (uniform in
    the logarithm), ``randint = [low, high]`` (integers, ``high`` excluded), ``choice =
    [values...]``.

    Raises:
        ConfigError: bounds that are not numbers, or empty or inverted ranges.
    """
    if not sweep.sample:
        return []
    rng = np.random.default_rng(sweep.sample_seed)
    draws: list[dict[str, Any]] = []
    for _ in range(sweep.num_samples):
        draw: dict[str, Any] = {}
        for key, dist in sweep.sample.items():
            kind, args = next(iter(dist.items()))
            draw[key] = _draw(rng, f"sample.{key}", kind, args)
        draws.append(draw)
    return draws


def _draw(rng: np.random.Generator, name: str, kind: str, args: list[Any]) -> Any:
    if kind == "choice":
        return args[int(rng.integers(len(args)))]
    if len(args) != 2 or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in args
    ):
        raise ConfigError(f"{name}: {kind} expects [low, high], two numbers, got {args!r}")
    low, high = args
    if not (math.isfinite(low) and math.isfinite(high)):
        raise ConfigError(f"{name}: {kind} expects finite bounds, got {args!r}")
    if kind == "randint":
        if not (isinstance(low, int) and isinstance(high, int) and low < high):
            raise ConfigError(f"{name}: randint expects integers low < high, got {args!r}")
        return int(rng.integers(low, high))
    if kind == "loguniform" and not 0 < low < high:
        raise ConfigError(f"{name}: loguniform expects 0 < low < high, got {args!r}")
    if not low < high:
        raise ConfigError(f"{name}: {kind} expects low < high, got {args!r}")
    if kind == "loguniform":
        return float(math.exp(rng.uniform(math.log(low), math.log(high))))
    return float(rng.uniform(low, high))


def configs(sweep: SweepSpec) -> list[dict[str, Any]]:
    """Every config of the sweep: the grid's combinations, each with every draw of samples."""
    import itertools

    keys = list(sweep.grid)
    draws = draw_samples(sweep) or [{}]
    out: dict[str, dict[str, Any]] = {}  # a draw repeated (`choice`) is one config, run once
    for values in itertools.product(*(sweep.grid[k] for k in keys)):
        for draw in draws:
            config = {**dict(zip(keys, values, strict=True)), **draw}
            out.setdefault(json.dumps(config, sort_keys=True), config)
    return list(out.values())


def check_tags(sweep: SweepSpec) -> list[str]:
    """The folder names (`config_tag`) of the sweep's configs, one per config.

    Raises:
        ConfigError: two configs whose names coincide ("north east" and "northeast", 1 and
            1.0 in a sample), naming both.
    """
    tags: dict[str, dict[str, Any]] = {}
    for config in configs(sweep):
        tag = config_tag(config)
        if tag in tags:
            raise ConfigError(
                f"grid and sample: the configs {tags[tag]} and {config} would share the folder "
                f"runs/{tag}; make their values differ in more than spaces, '/' or ':'"
            )
        tags[tag] = config
    return list(tags)


def check_grid(sweep: SweepSpec) -> None:
    """Build every config's env and learner once, before any trial runs.

    Bad names, options and wrappers fail here, and a config whose warm-up outlasts its run
    warns here (`NoUpdatesWarning`), in the driver, where the user sees it.
    """
    from adrctl.rl.methods import make_env, preflight_learner, setup_check, warn_if_no_updates

    for overrides in configs(sweep):
        spec = sweep.base.replace(**overrides)
        with setup_check(spec):
            env = make_env(spec)
            try:
                warn_if_no_updates(spec, preflight_learner(spec, env, spec.seeds[0]), env)
            finally:
                env.close()


def config_tag(overrides: Mapping[str, Any]) -> str:
    """A folder name for one config: "key=value,..." (sorted), or a hash when too long."""
    if not overrides:
        return "base"
    text = ",".join(f"{k}={_short(v)}" for k, v in sorted(overrides.items()))
    text = text.replace("/", "_").replace(":", "_").replace(" ", "")
    if len(text) > 100:
        digest = hashlib.sha1(json.dumps(overrides, sort_keys=True).encode()).hexdigest()[:10]
        return f"config-{digest}"
    return text


def _short(value: Any) -> str:
    """A value for a folder name: a float in 4 digits where that is exact, else in full.

    Two sampled values that agree in 4 digits must not share a folder.
    """
    if isinstance(value, float):
        text = f"{value:.4g}"
        return text if float(text) == value else repr(value)
    return str(value)


def _import_ray() -> Any:
    # Tune's newer console output prints tables even at verbose=0; the library prints nothing.
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")
    try:
        import ray
        from ray import tune  # noqa: F401
    except ImportError as exc:
        raise ImportError(INSTALL_HINT) from exc
    return ray


def _param_space(sweep: SweepSpec) -> dict[str, Any]:
    from ray import tune

    space: dict[str, Any] = {
        "overrides": tune.grid_search(configs(sweep)),
        "seed": tune.grid_search(list(sweep.base.seeds)),
    }
    return space


def _trial(config: dict[str, Any]) -> None:
    """One Tune trial: one run folder of (config, seed), every episode reported to Tune."""
    from ray import tune

    from adrctl.rl.experiment import run_spec

    base = RunSpec.from_dict(config["base"])
    overrides = dict(config["overrides"])
    seed = int(config["seed"])
    spec = base.replace(**overrides, seeds=[seed])
    out = Path(config["out_dir"]) / "runs" / config_tag(overrides)
    _write_overrides(out, overrides, seed)

    def report(episode: int, stats: Any) -> None:
        tune.report(
            {
                "episode": episode,
                "return": stats.episode_return,
                "violation_sum": stats.violation_sum,
                "max_violation": stats.max_violation,
            }
        )

    run_spec(spec, seed, out, resume=True, progress=False, on_episode=report)


@dataclass(frozen=True)
class ConfigSummary:
    """One config of a sweep across its seeds: median and quartiles of the run summaries."""

    tag: str
    """The config's folder under ``runs/``."""
    overrides: dict[str, Any]
    """The fields this config sets over the base spec."""
    seeds: tuple[int, ...]
    """Seeds found."""
    final_return: tuple[float, float, float]
    """(25 %, median, 75 %) across seeds of the mean return over the last 10 % of episodes."""
    mean_return: tuple[float, float, float]
    """(25 %, median, 75 %) across seeds of the mean return over all episodes."""
    mean_violation: tuple[float, float, float]
    """(25 %, median, 75 %) across seeds of the mean per-episode violation sum."""
    max_violation: float
    """Largest per-episode violation sum over all seeds."""
    complete: bool = True
    """Every run logged all the episodes its config.json asks for, and (with the sweep's
    seeds given to `summarize_sweep`) every seed has a run."""


@dataclass(frozen=True)
class SweepResult:
    """What `run_sweep` leaves: per-config summaries and the files written."""

    configs: list[ConfigSummary]
    complete: bool
    """False when Tune stopped before every trial finished (resume with ``resume=True``)."""
    errors: list[str]
    """One line per failed trial (resume with ``resume=True`` retries them)."""
    out_dir: Path
    summary_path: Path
    figure: Path | None


def _quartiles(values: Sequence[float]) -> tuple[float, float, float]:
    """(q1, median, q3); all NaN when a value is NaN (sorting NaN depends on the order)."""
    if any(map(math.isnan, values)):
        return (math.nan, math.nan, math.nan)
    v = sorted(values)
    if len(v) == 1:
        return (v[0], v[0], v[0])
    q = statistics.quantiles(v, n=4, method="inclusive")
    return (q[0], statistics.median(v), q[2])


def summarize_sweep(
    out_dir: str | os.PathLike[str],
    seeds: Sequence[int] | None = None,
    tags: Sequence[str] | None = None,
) -> list[ConfigSummary]:
    """Median and quartiles across seeds per config, from the run folders under ``runs/``.

    `seeds`: the sweep's seeds; a config that lacks a run of one of them is not `complete`
    (None: only partial runs make a config incomplete). `tags`: the configs' folders to read
    (None: every folder under ``runs/``).
    """
    root = Path(out_dir) / "runs"
    if not root.is_dir():
        raise FileNotFoundError(f"out_dir: expected a sweep folder with runs/, got {out_dir}")
    configs = []
    folders = (
        sorted(p for p in root.iterdir() if p.is_dir())
        if tags is None
        else [root / tag for tag in sorted(tags) if (root / tag).is_dir()]
    )
    for tag_dir in folders:
        found = find_runs(tag_dir)
        logs = [log for log in found if len(log.episode)]  # a run that failed at once: none
        if not logs:
            continue
        by_seed: dict[int, RunSummary] = {}
        for log in logs:
            if log.seed in by_seed:
                raise ConfigError(f"{tag_dir}: seed {log.seed} appears twice")
            by_seed[log.seed] = summarize(log)
        overrides_path = tag_dir / "overrides.json"
        overrides = (
            read_json_object(overrides_path, "the trial's overrides")
            if overrides_path.exists()
            else {}
        )
        sums = [by_seed[s] for s in sorted(by_seed)]
        configs.append(
            ConfigSummary(
                tag=tag_dir.name,
                overrides=overrides,
                seeds=tuple(sorted(by_seed)),
                final_return=_quartiles([s.final_return for s in sums]),
                mean_return=_quartiles([s.mean_return for s in sums]),
                mean_violation=_quartiles([s.mean_violation for s in sums]),
                max_violation=float(np.max([s.max_violation for s in sums])),  # NaN kept
                complete=len(logs) == len(found)
                and not any(log.incomplete for log in logs)
                and (seeds is None or set(seeds) <= set(by_seed)),
            )
        )
    return configs


def sweep_markdown(configs: Sequence[ConfigSummary]) -> str:
    """The per-config summary as a markdown table."""
    lines = [
        "| config | seeds | return, last 10 % (median [25 %, 75 %]) | return, all | "
        "violation per episode, mean | max violation |",
        "|---|---:|---|---|---|---:|",
    ]

    def fmt(q: tuple[float, float, float], spec: str) -> str:
        return f"{q[1]:{spec}} [{q[0]:{spec}}, {q[2]:{spec}}]"

    for c in configs:
        tag = c.tag if c.complete else f"{c.tag} (incomplete)"
        lines.append(
            f"| {tag} | {len(c.seeds)} | {fmt(c.final_return, '.4g')} | "
            f"{fmt(c.mean_return, '.4g')} | {fmt(c.mean_violation, '.3g')} | "
            f"{c.max_violation:.3g} |"
        )
    return "\n".join(lines) + "\n"


def run_sweep(
    sweep: SweepSpec,
    out_dir: str | os.PathLike[str],
    *,
    address: str | None = None,
    resume: bool = False,
    num_cpus: int | None = 2,
    object_store_memory: int = 80 * 1024**2,
    plot: bool = True,
) -> SweepResult:
    """Run the sweep on Ray Tune, then summarize it across seeds and plot it.

    Args:
        sweep: the sweep.
        out_dir: sweep folder: ``runs/`` (run folders), ``tune/`` (Tune's state),
            ``summary.md``, ``summary.json``, ``sweep.png``.
        address: None starts a local Ray instance; "auto" or "ray://host:port" joins a
            running cluster (then `num_cpus` and `object_store_memory` are the cluster's,
            and `out_dir` must be on storage that every node sees).
        resume: restore the interrupted Tune experiment in `out_dir` (finished trials are
            kept, unfinished and errored ones continue from their run folders).
        num_cpus: CPUs of the local instance.
        object_store_memory: object store of the local instance [bytes].
        plot: write ``sweep.png``.

    Raises:
        ImportError: Ray Tune is not installed (the message says how to install it).
        ConfigError: an address that is none of the forms above, `num_cpus` below 1, or a
            `cpus_per_trial` larger than the local instance's CPUs (no trial could start:
            Tune would wait for ever).
    """
    check_ray_settings(sweep, address, num_cpus)
    ray = _import_ray()
    from ray import tune

    tags = check_tags(sweep)
    check_grid(sweep)
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    _check_manifest(sweep, out, tags, resume)
    if resume:  # damaged checkpoints and other setups fail here, before Ray starts
        _check_run_folders(sweep, out)
    storage = out / "tune"
    experiment = storage / sweep.name
    started_here = False
    terminated: list[int] = []  # SIGTERM during the sweep: Tune stops, then the caller's handler
    handler = _own_sigterm(terminated)
    if not ray.is_initialized():
        if address is None:
            ray.init(
                num_cpus=num_cpus,
                include_dashboard=False,
                object_store_memory=object_store_memory,
                configure_logging=False,
                log_to_driver=False,
            )
        else:
            ray.init(address=address, configure_logging=False, log_to_driver=False)
        started_here = True
    if handler is not None:  # ray.init's own SIGTERM handler exits 15 with a crash dump
        signal.signal(signal.SIGTERM, handler[0])
    try:
        trainable = tune.with_resources(_trial, {"cpu": float(sweep.cpus_per_trial)})
        if resume and not tune.Tuner.can_restore(str(experiment)):
            warnings.warn(
                f"--resume: no sweep to restore in {experiment}; starting it",
                UserWarning,
                stacklevel=2,
            )
        if resume and tune.Tuner.can_restore(str(experiment)):
            tuner = tune.Tuner.restore(
                str(experiment), trainable, resume_unfinished=True, resume_errored=True
            )
        else:
            if experiment.exists() and not resume:
                raise FileExistsError(
                    f"{experiment} already holds a sweep; pass resume=True (--resume) to "
                    "continue it or choose another out_dir"
                )
            space = _param_space(sweep)
            space["base"] = sweep.base.to_dict()
            space["out_dir"] = str(out)
            tuner = tune.Tuner(
                trainable,
                param_space=space,
                tune_config=tune.TuneConfig(
                    num_samples=1,  # the draws are configs of the grid (`configs`)
                    max_concurrent_trials=sweep.max_concurrent,
                    trial_dirname_creator=lambda trial: f"trial-{trial.trial_id}",
                    reuse_actors=True,
                ),
                run_config=tune.RunConfig(name=sweep.name, storage_path=str(storage), verbose=0),
            )
        try:
            grid = tuner.fit()
        except KeyboardInterrupt:
            if not terminated:
                raise
            grid = None  # stopped by SIGTERM: summarised below, then handed on
        errors = (
            []
            if grid is None
            else [_error_line(grid[i]) for i in range(len(grid)) if grid[i].error is not None]
        )
        tune_finished = grid is not None and not errors and grid.num_terminated == len(grid)
    finally:
        if started_here:
            ray.shutdown()
        if handler is not None:
            signal.signal(signal.SIGTERM, handler[1])
    if resume and tune_finished:  # not after an interrupt: those trials resume with Tune
        _finish_damaged_runs(sweep, out)
    finished, total = _finished_runs(out, tags), _trial_count(sweep)
    complete = not errors and finished == total
    configs = (
        summarize_sweep(out, seeds=sweep.base.seeds, tags=tags) if (out / "runs").is_dir() else []
    )
    markdown = sweep_markdown(configs)
    if not complete:
        markdown = (
            f"**Incomplete sweep: {finished} of {total} runs finished**; the rows marked "
            "(incomplete) hold partial or missing runs. Continue it with `--resume`.\n\n" + markdown
        )
    summary_path = out / "summary.md"
    summary_path.write_text(markdown)
    (out / "summary.json").write_text(
        json.dumps([dataclasses.asdict(c) for c in configs], indent=2) + "\n"
    )
    figure = None
    if plot and configs:
        from adrctl.rl.plots import plot_runs

        folders = [out / "runs" / tag for tag in tags]
        own = [log for folder in folders if folder.is_dir() for log in find_runs(folder)]
        figure = plot_runs(own, out / "sweep.png")
    if terminated and handler is not None:  # the summary is written: now the caller's way
        previous = handler[1]
        if callable(previous):
            previous(terminated[0], None)
        raise KeyboardInterrupt(terminated[0])
    return SweepResult(configs, complete, errors, out, summary_path, figure)


def _own_sigterm(terminated: list[int]) -> tuple[Any, Any] | None:
    """(a SIGTERM handler for the sweep, the one it replaces); None off the main thread.

    The handler records the signal and stops Tune as Ctrl-C does (`KeyboardInterrupt`); once
    the summary is written, `run_sweep` hands the signal to the handler it replaced
    (`adrctl sweep`'s: exit 143), or raises `KeyboardInterrupt` when that is no function.
    """
    if threading.current_thread() is not threading.main_thread():
        return None

    def on_term(signum: int, frame: Any) -> None:
        terminated.append(signum)
        raise KeyboardInterrupt(signum)

    return on_term, signal.getsignal(signal.SIGTERM)


_ADDRESS = re.compile(r"^(auto|(ray://)?[A-Za-z0-9_.\-\[\]:]+:[0-9]{1,5})$")


def check_ray_settings(
    sweep: SweepSpec,
    address: str | None,
    num_cpus: int | None,
    names: tuple[str, str] = ("address", "num_cpus"),
) -> None:
    """Refuse Ray settings under which the sweep could not start, before Ray starts.

    `names`: how the messages name `address` and `num_cpus` (the command line passes its
    options, ``--address`` and ``--num-cpus``).

    Raises:
        ConfigError: see `run_sweep`.
    """
    address_name, cpus_name = names
    if address is not None:
        if not isinstance(address, str) or not _ADDRESS.match(address):
            raise ConfigError(
                f"{address_name}: expected auto, ray://host:port or host:port, got {address!r}"
            )
        return
    if num_cpus is None:
        return
    if isinstance(num_cpus, bool) or not isinstance(num_cpus, int) or num_cpus < 1:
        raise ConfigError(f"{cpus_name}: expected an integer >= 1, got {num_cpus!r}")
    if float(sweep.cpus_per_trial) > num_cpus:
        raise ConfigError(
            f"cpus_per_trial: {sweep.cpus_per_trial:g} CPUs per trial, but the local Ray has "
            f"{num_cpus} ({cpus_name}): no trial could start; lower cpus_per_trial or raise "
            f"{cpus_name}"
        )


_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def _error_line(result: Any) -> str:
    """One line naming a failed trial's config and seed, and its error.

    The error is the trial's own exception (`cause` of Ray's `RayTaskError`, whose own text is
    Ray's wrapper: the remote function, a PID and colour codes), by type and first line.
    """
    config = result.config or {}
    error = result.error
    cause = getattr(error, "cause", None)
    if isinstance(cause, BaseException):
        error = cause
    lines = _ANSI.sub("", str(error)).strip().splitlines()
    text = f"{type(error).__name__}: {lines[0][:300]}" if lines else type(error).__name__
    return f"{config.get('overrides')} seed {config.get('seed')}: {text}"


MANIFEST = "sweep.json"
"""The sweep a folder holds: its name, seeds and configs (their folder names)."""


def _check_manifest(sweep: SweepSpec, out: Path, tags: Sequence[str], resume: bool) -> None:
    """One sweep per folder: refuse another sweep's folder, else record this one's.

    Raises:
        ConfigError: `out` holds another sweep (another name, seeds or configs: an edited
            sweep file too, which Tune would resume with its old configs), or, without a
            record, run folders of configs this sweep does not have.
        FileExistsError: the same sweep without `resume`.
    """
    path = out / MANIFEST
    mine = sorted(tags)
    record: dict[str, Any] = {"name": sweep.name, "seeds": list(sweep.base.seeds), "configs": mine}
    if path.exists():
        found = read_json_object(path, "the sweep's record")
        if found != record:
            have, want = {str(c) for c in found.get("configs", [])}, set(mine)
            diffs = [
                f"{k}: {found.get(k)!r} there, {record[k]!r} here"
                for k in ("name", "seeds")
                if found.get(k) != record[k]
            ]
            if have != want:
                diffs.append(
                    f"configs: {len(want - have)} not in it ({', '.join(sorted(want - have)[:3])})"
                    f", {len(have - want)} only in it ({', '.join(sorted(have - want)[:3])})"
                )
            raise ConfigError(
                f"out_dir: {out} holds another sweep ({'; '.join(diffs)}); a sweep cannot "
                "change once started: choose another out_dir"
            )
        if not resume:
            raise FileExistsError(
                f"{out} already holds this sweep; pass resume=True (--resume) to continue it "
                "or choose another out_dir"
            )
        return
    runs = out / "runs"
    folders = [p.name for p in runs.iterdir() if p.is_dir()] if runs.is_dir() else []
    foreign = sorted(set(folders) - set(tags))
    if foreign:
        raise ConfigError(
            f"out_dir: {runs} holds runs of configs this sweep does not have "
            f"({', '.join(foreign[:3])}{', ...' if len(foreign) > 3 else ''}); choose another "
            "out_dir"
        )
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=2) + "\n")
    os.replace(tmp, path)


def _check_run_folders(sweep: SweepSpec, out: Path) -> None:
    """On resume, before Ray starts: every existing run folder of the sweep can resume.

    Raises:
        RunLockedError: a live process writes one of them.
        CheckpointError: a damaged, truncated or foreign checkpoint, naming the file.
        ConfigError: a checkpoint of another setup, naming the fields that differ.
    """
    from adrctl.rl.experiment import check_resumable

    for _, _, seed, spec, d in _sweep_runs(sweep, out):
        if d.is_dir():
            check_unlocked(d)
            check_resumable(d, spec, seed, resume=True)


def _sweep_runs(
    sweep: SweepSpec, out: Path
) -> Iterator[tuple[dict[str, Any], Path, int, RunSpec, Path]]:
    """Every (config, seed) of the sweep: overrides, config folder, seed, spec, run folder."""
    for overrides in configs(sweep):
        tag_dir = out / "runs" / config_tag(overrides)
        for seed in sweep.base.seeds:
            spec = sweep.base.replace(**overrides, seeds=[seed])
            yield overrides, tag_dir, seed, spec, run_dir(tag_dir, spec.env, spec.method, seed)


def _write_overrides(tag_dir: Path, overrides: Mapping[str, Any], seed: int) -> None:
    """The config's ``overrides.json`` (atomic; one writer per seed, the same content)."""
    tag_dir.mkdir(parents=True, exist_ok=True)
    tmp = tag_dir / f"overrides.json.{seed}.tmp"
    tmp.write_text(json.dumps(dict(overrides), indent=2, sort_keys=True) + "\n")
    os.replace(tmp, tag_dir / "overrides.json")


def _trial_count(sweep: SweepSpec) -> int:
    """Trials of the sweep: configs (grid points x distinct draws) x seeds.

    The bound of the grid points times the draws first, so that a huge sweep is refused
    before its configs are listed.
    """
    bound = sweep.num_samples * math.prod(len(v) for v in sweep.grid.values())
    if bound > MAX_TRIALS:
        return bound * len(sweep.base.seeds)
    return len(configs(sweep)) * len(sweep.base.seeds)


def _finish_damaged_runs(sweep: SweepSpec, out: Path) -> None:
    """On resume, once Tune has finished every trial: runs that lost rows or their folder.

    Tune never reruns a finished trial, so such a run (a log cut short, a run folder or a
    config's folder deleted after the sweep) is resumed here in this process, as `adrctl
    train --resume` does: from its checkpoint, which restores the logged rows
    (`ProgressRepairedWarning`), or from the start when it has none.
    """
    from adrctl.rl.experiment import run_spec

    for overrides, tag_dir, seed, spec, d in _sweep_runs(sweep, out):
        if logged_rows(d / "progress.csv") < spec.episodes:
            _write_overrides(tag_dir, overrides, seed)
            run_spec(spec, seed, tag_dir, resume=True, progress=False)


def _finished_runs(out: Path, tags: Sequence[str]) -> int:
    """Run folders of the configs `tags` under ``out/runs`` that logged all their episodes."""
    count = 0
    paths = [p for tag in tags for p in (out / "runs" / tag).glob("**/seed*/config.json")]
    for config_path in paths:
        spec = read_json_object(config_path).get("spec")
        episodes = spec.get("episodes") if isinstance(spec, dict) else None
        if not isinstance(episodes, int):
            raise ConfigError(f"{config_path}: expected spec.episodes, an integer, in it")
        count += logged_rows(config_path.parent / "progress.csv") >= episodes
    return count


__all__ = [
    "INSTALL_HINT",
    "SAMPLERS",
    "ConfigSummary",
    "SweepResult",
    "SweepSpec",
    "check_grid",
    "check_ray_settings",
    "config_tag",
    "configs",
    "draw_samples",
    "load_sweep",
    "run_sweep",
    "summarize_sweep",
    "sweep_markdown",
]
