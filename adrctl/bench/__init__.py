"""`adrctl bench`: the speed of ADR against the alternatives, measured side by side, as ratios.

Figures (one module each; see their docstrings for exactly what is timed):

1. `online`: one step's correction, ADR `correct()` against a per-step QP projection
   (qpsolvers, fastest installed backend), a full-horizon KKT re-solve (MPC-style filter), one
   bare mat-vec (the floor) and the closed-form single-constraint layer of Dalal et al. (2018).
2. `batch`: `correct_batch` for 1, 64, 1,024 and 4,096 environments, actions/s.
3. `backward`: the backward pass against the horizon (T = 100 ... 10,000), with ConstrainedLQR
   and solve_kkt on the same problems; seconds, scaling exponent, per-step time.
4. `bounded`: the lexicographic QP of bounded actions per qpsolvers backend; the fast path.
5. `overhead`: KeepStraight steps/s with and without ADRSafetyWrapper, DDPG training steps/s,
   the wrapper's own share of the training time.

Every figure times its methods in the same loop (interleaved rounds, medians); `machine`
records where the numbers come from; `TARGETS` are checked and reported as met or missed.

Python use::

    from adrctl.bench import QUICK, run_benchmarks, format_table
    results = run_benchmarks(QUICK)        # one JSON-compatible dict
    print(format_table(results))
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from adrctl.bench.machine import describe, machine_info
from adrctl.bench.threads import limit_threads
from adrctl.errors import ConfigError

FIGURES = ("online", "batch", "backward", "bounded", "overhead")


@dataclass(frozen=True)
class BenchConfig:
    """Sizes of one benchmark run (`FULL`, `QUICK` or the smoke-test size `TINY`)."""

    name: str
    """Label stored in the results."""
    rounds: int
    """Figure 1: interleaved rounds of the compared methods."""
    backend_rounds: int
    """Figure 1: rounds of the QP backend selection."""
    batch_seconds: float
    """Target duration of one timed batch of calls [s]."""
    samples: int
    """Figure 1: (x, a) samples of the agreement check."""
    batch_rounds: int
    """Figure 2: rounds per number of environments."""
    batch_sizes: tuple[int, ...]
    """Figure 2: numbers of environments."""
    horizons: tuple[int, ...]
    """Figure 3: horizons T."""
    backward_repeats: int
    """Figure 3: runs per horizon and method."""
    backward_cap: float
    """Figure 3: a method slower than this [s] at one horizon is not run at longer ones."""
    lexqp_samples: int
    """Figure 4: bounded projection problems per backend."""
    fast_rounds: int
    """Figure 4: rounds of the fast-path timing."""
    env_rounds: int
    """Figure 5: blocks per environment variant."""
    env_episodes: int
    """Figure 5: episodes per environment block."""
    ddpg_rounds: int
    """Figure 5: blocks per DDPG variant."""
    ddpg_episodes: int
    """Figure 5: episodes per DDPG block (a multiple of 50: whole multiples of the 100-step
    update period, so every block does the same number of updates)."""
    ddpg_warmup: int
    """Figure 5: transitions in the replay buffer before timing (DDPG's learning_starts)."""


FULL = BenchConfig(
    name="full",
    rounds=61,
    backend_rounds=31,
    batch_seconds=5e-4,
    samples=32,
    batch_rounds=41,
    batch_sizes=(1, 64, 1024, 4096),
    horizons=(100, 200, 500, 1000, 2000, 5000, 10000),
    backward_repeats=3,
    backward_cap=20.0,
    lexqp_samples=1000,
    fast_rounds=61,
    env_rounds=21,
    env_episodes=20,
    ddpg_rounds=15,
    ddpg_episodes=50,
    ddpg_warmup=2048,
)

QUICK = BenchConfig(
    name="quick",
    rounds=21,
    backend_rounds=11,
    batch_seconds=5e-4,
    samples=8,
    batch_rounds=15,
    batch_sizes=(1, 64, 1024, 4096),
    horizons=(100, 300, 1000, 3000, 10000),
    backward_repeats=3,
    backward_cap=1.0,
    lexqp_samples=150,
    fast_rounds=21,
    env_rounds=7,
    env_episodes=10,
    ddpg_rounds=5,
    ddpg_episodes=50,
    ddpg_warmup=1100,
)

TINY = BenchConfig(
    name="tiny",
    rounds=3,
    backend_rounds=2,
    batch_seconds=1e-4,
    samples=4,
    batch_rounds=3,
    batch_sizes=(1, 64, 1024, 4096),
    horizons=(20, 40, 80),
    backward_repeats=1,
    backward_cap=1.0,
    lexqp_samples=12,
    fast_rounds=3,
    env_rounds=2,
    env_episodes=2,
    ddpg_rounds=2,
    ddpg_episodes=4,
    ddpg_warmup=64,
)

CONFIGS = {c.name: c for c in (FULL, QUICK, TINY)}


# ------------------------------------------------------------------------------------ targets


@dataclass(frozen=True)
class Target:
    """One target of issue 7: `value` compared with `threshold` ("<=" or ">=")."""

    name: str
    description: str
    value: float
    threshold: float
    comparison: str
    detail: str

    @property
    def met(self) -> bool:
        """Whether the value meets the threshold (NaN never does)."""
        if not math.isfinite(self.value):
            return False
        if self.comparison == "<=":
            return self.value <= self.threshold
        return self.value >= self.threshold

    def to_dict(self) -> dict[str, Any]:
        """JSON form, with `met`."""
        d = asdict(self)
        d["met"] = self.met
        return d


def _worst(
    items: dict[str, Any], key: Callable[[Any], float | None], lower_is_better: bool
) -> tuple[float, str]:
    """The worst value over problems (max when lower is better) and where it occurred."""
    vals = [(v, name) for name, row in items.items() if (v := key(row)) is not None]
    if not vals:
        return math.nan, "n/a"
    v, name = (max if lower_is_better else min)(vals)
    return float(v), name


def evaluate_targets(results: dict[str, Any]) -> list[Target]:
    """The issue's targets, checked on the figures present in `results`."""
    out: list[Target] = []
    fig = results.get("figures", {})
    online = fig.get("online")
    if online:
        v, where = _worst(online, lambda r: r["ratios"]["adr_over_matvec"], True)
        vd, _ = _worst(online, lambda r: r["ratios"]["adr_over_matvec_dot"], True)
        out.append(
            Target(
                "correct_vs_matvec",
                "correct() <= 4x one bare mat-vec W @ v (input checks included)",
                v,
                4.0,
                "<=",
                f"worst problem: {where}; against W.dot(v) (no @ dispatch) the worst is {vd:.2f}x",
            )
        )
        v, where = _worst(online, lambda r: r["ratios"]["qp_over_adr"], False)
        backends = {name: row["qp_backend"] for name, row in online.items()}
        out.append(
            Target(
                "correct_vs_qp",
                ">= 5x faster than the per-step QP projection (qpsolvers, fastest backend)",
                v,
                5.0,
                ">=",
                f"worst problem: {where}; fastest backends: {backends}",
            )
        )
        v, where = _worst(online, lambda r: r["ratios"]["dalal_over_adr"], False)
        out.append(
            Target(
                "correct_vs_dalal",
                "no slower than the closed-form single-constraint layer (Dalal et al. 2018)",
                v,
                1.0,
                ">=",
                f"time(dalal) / time(adr), worst problem: {where} (single-row problems only)",
            )
        )
        v, where = _worst(online, lambda r: r["ratios"]["kkt_resolve_over_adr"], False)
        vp, wp = _worst(online, lambda r: r["ratios"]["kkt_prefactored_over_adr"], False)
        out.append(
            Target(
                "correct_vs_kkt",
                ">= 100x faster than the per-step full-horizon KKT re-solve",
                v,
                100.0,
                ">=",
                f"worst problem: {where}; against a pre-factorised KKT (back-substitution only) "
                f"the worst is {vp:.1f}x ({wp})",
            )
        )
    batch = fig.get("batch")
    if batch:
        largest = {name: row["sizes"][max(row["sizes"], key=int)] for name, row in batch.items()}
        v, where = _worst(largest, lambda r: r["actions_per_s"]["correct_batch"], False)
        n = max(int(k) for k in next(iter(batch.values()))["sizes"])
        out.append(
            Target(
                "batched_throughput",
                f"correct_batch >= 20 M actions/s at {n} environments",
                v,
                2e7,
                ">=",
                f"worst problem: {where}",
            )
        )
    backward = fig.get("backward")
    if backward:
        adr = backward["methods"]["adr"]
        out.append(
            Target(
                "backward_exponent",
                "backward-pass scaling exponent <= 1.1 (log-log fit over T)",
                adr["exponent"],
                1.1,
                "<=",
                f"lqr {backward['methods']['lqr']['exponent']:.2f}, "
                f"kkt {backward['methods']['kkt']['exponent']:.2f}",
            )
        )
        out.append(
            Target(
                "backward_flat",
                "per-step backward time flat in T: per-step(T_max) / per-step(T_min) <= 1.5",
                adr["per_step_last_over_first"],
                1.5,
                "<=",
                "per-step µs: "
                + ", ".join(f"T={T}: {us:.0f}" for T, us in adr["per_step_us"].items()),
            )
        )
    rl = fig.get("overhead")
    if rl:
        for kind in ("unbounded", "bounded"):
            row = rl["ddpg"]["variants"][f"{kind}+adr"]
            counter = row.get("safety_seconds_fraction")
            value = counter if counter is not None else row["wrapper_step_fraction"]
            source = "wrapper.safety_seconds" if counter is not None else "step minus inner step"
            out.append(
                Target(
                    f"wrapper_share_{kind}",
                    f"wrapper's own cost <= 2 % of DDPG training time ({kind} actions)",
                    value,
                    0.02,
                    "<=",
                    f"measured as {source}; with the plan rebuilds at reset: "
                    f"{row['wrapper_step_and_reset_fraction']:.2%}",
                )
            )
    bounded = fig.get("bounded")
    if bounded and "daqp" in bounded["backends"]:
        d = bounded["backends"]["daqp"]
        out.append(
            Target(
                "lexqp_daqp",
                "lexicographic QP with daqp: median <= 100 µs per step (a_hat outside the box)",
                d["median_us"],
                100.0,
                "<=",
                f"success rate {d['success_rate']:.1%}",
            )
        )
        out.append(
            Target(
                "lexqp_fast_path",
                "lexicographic QP fast path (a_hat inside the box): median <= 5 µs",
                bounded["fast_path"]["median_us"],
                5.0,
                "<=",
                f"{bounded['fast_path']['fast_path_over_matvec']:.1f}x one bare mat-vec",
            )
        )
    return out


# -------------------------------------------------------------------------------------- run


def run_benchmarks(
    config: BenchConfig,
    figures: Sequence[str] = FIGURES,
    *,
    threads: int = 1,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the selected figures with `config`; return one JSON-compatible dict.

    Args:
        config: sizes (`FULL`, `QUICK`, `TINY` or your own `BenchConfig`).
        figures: names from `FIGURES`.
        threads: BLAS and torch threads during the run (see `adrctl.bench.threads`); 0 keeps
            the libraries' defaults.
        progress: called with a line of text before each figure (e.g. `print` to stderr).

    Raises:
        ValueError: an unknown figure name.
    """
    unknown = [f for f in figures if f not in FIGURES]
    if unknown:
        raise ConfigError(f"figures: expected names from {FIGURES}, got {unknown}")
    start = time.perf_counter()
    results: dict[str, Any] = {
        "config": asdict(config),
        "machine": machine_info(),
        "figures": {},
        "seconds": {},
    }
    with limit_threads(threads, torch="overhead" in figures) as state:
        results["threads"] = {"requested": threads, "during_run": state}
        for name in figures:
            if progress is not None:
                progress(f"adrctl bench: figure {FIGURES.index(name) + 1} ({name}) ...")
            t0 = time.perf_counter()
            results["figures"][name] = _run_figure(name, config)
            results["seconds"][name] = time.perf_counter() - t0
    results["targets"] = [t.to_dict() for t in evaluate_targets(results)]
    results["elapsed_seconds"] = time.perf_counter() - start
    with contextlib.suppress(OSError):
        results["machine"]["load_average_end"] = [round(v, 2) for v in os.getloadavg()]
    clean: dict[str, Any] = _jsonable(results)
    return clean


def _jsonable(obj: Any) -> Any:
    """Plain JSON types: numpy scalars to Python, NaN and infinities to None, keys to str."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, int):
        return int(obj)
    try:
        value = float(obj)
    except (TypeError, ValueError):
        return str(obj)
    if hasattr(obj, "dtype") and getattr(obj.dtype, "kind", "") in "iu":
        return int(obj)
    return value if math.isfinite(value) else None


def _run_figure(name: str, c: BenchConfig) -> dict[str, Any]:
    if name == "online":
        from adrctl.bench import online

        return online.run(c.rounds, c.backend_rounds, c.batch_seconds, c.samples)
    if name == "batch":
        from adrctl.bench import batch

        return batch.run(c.batch_rounds, c.batch_seconds, c.batch_sizes)
    if name == "backward":
        from adrctl.bench import backward

        return backward.run(c.horizons, repeats=c.backward_repeats, cap_seconds=c.backward_cap)
    if name == "bounded":
        from adrctl.bench import bounded

        return bounded.run(c.lexqp_samples, c.fast_rounds, c.batch_seconds)
    from adrctl.bench import overhead

    return overhead.run(c.env_rounds, c.env_episodes, c.ddpg_rounds, c.ddpg_episodes, c.ddpg_warmup)


# ------------------------------------------------------------------------------------ tables


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        if v != 0 and (abs(v) >= 1e5 or abs(v) < 1e-3):
            return f"{v:.{digits - 1}e}"
        return f"{v:.{digits}g}"
    return str(v)


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]], markdown: bool) -> list[str]:
    cells = [[str(h) for h in header]] + [[_fmt(c) for c in row] for row in rows]
    if markdown:
        lines = ["| " + " | ".join(cells[0]) + " |", "|" + "|".join("---" for _ in header) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in cells[1:]]
        return lines
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cells[0], widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in cells[1:]]
    return lines


def format_summary(results: dict[str, Any], *, markdown: bool = True) -> str:
    """One compact table of the headline numbers (for the project README)."""
    fig = results["figures"]
    rows: list[list[Any]] = []
    for name, r in fig.get("online", {}).items():
        mu, ra = r["median_us"], r["ratios"]
        what = f"one step, {name}"
        adr = f"{mu['adr']:.3g} µs"
        alts = [
            ("one bare mat-vec W @ v (floor)", mu["matvec"], f"ADR {ra['adr_over_matvec']:.3g}x"),
            (f"QP projection, qpsolvers/{r['qp_backend']}", mu["qp"], ra["qp_over_adr"]),
            ("Dalal et al. closed form", mu.get("dalal"), ra.get("dalal_over_adr")),
            ("KKT re-solve, solve_kkt", mu["kkt_resolve"], ra["kkt_resolve_over_adr"]),
            ("KKT, pre-factorised LU", mu["kkt_prefactored"], ra["kkt_prefactored_over_adr"]),
        ]
        for label, value, ratio in alts:
            if value is None:
                continue
            shown = ratio if isinstance(ratio, str) else f"{ratio:.3g}x ADR's time"
            rows.append([what, adr, label, f"{value:.3g} µs", shown])
            what, adr = "", ""
    for name, r in fig.get("batch", {}).items():
        n = max(r["sizes"], key=int)
        row = r["sizes"][n]
        aps = row["actions_per_s"]
        rows.append(
            [
                f"correct_batch, {n} envs, {name}",
                f"{aps['correct_batch'] / 1e6:.3g} M actions/s",
                "one bare GEMM (floor)",
                f"{aps['gemm'] / 1e6:.3g} M actions/s",
                f"ADR {row['ratios']['correct_batch_over_gemm']:.3g}x",
            ]
        )
    b = fig.get("backward")
    if b:
        adr_m = b["methods"]["adr"]
        T = max(adr_m["seconds"], key=int)
        what = f"backward pass, T = {T}"
        adr_cell = f"{adr_m['seconds'][T]:.3g} s (exponent {adr_m['exponent']:.2f})"
        for name, label in (("lqr", "ConstrainedLQR"), ("kkt", "solve_kkt")):
            mth = b["methods"][name]
            if T in mth["seconds"]:
                alt = f"{mth['seconds'][T]:.3g} s (exponent {mth['exponent']:.2f})"
                ratio = f"{mth['seconds'][T] / adr_m['seconds'][T]:.3g}x ADR's time"
            else:
                alt, ratio = "skipped", ""
            rows.append([what, adr_cell, label, alt, ratio])
            what, adr_cell = "", ""
    bq = fig.get("bounded")
    if bq and "daqp" in bq["backends"]:
        d = bq["backends"]["daqp"]
        fast = bq["fast_path"]["median_us"]
        rows.append(["bounded step, lexicographic QP", f"{d['median_us']:.3g} µs (daqp)",
                     "fast path (a_hat inside)", f"{fast:.3g} µs", ""])  # fmt: skip
    o = fig.get("overhead")
    if o:
        for kind in ("unbounded", "bounded"):
            row = o["ddpg"]["variants"][f"{kind}+adr"]
            share = row.get("safety_seconds_fraction")
            share = row["wrapper_step_fraction"] if share is None else share
            env_row = o["env"]["variants"][f"{kind}+adr"]
            rows.append(
                [f"ADRSafetyWrapper, {kind}", f"{share:.1%} of DDPG training time",
                 "env steps/s without wrapper", f"{o['env']['variants'][kind]['steps_per_s']:.3g}",
                 f"{env_row['slowdown']:.3g}x with it"]
            )  # fmt: skip
    lines = _table(["measure", "ADR", "alternative", "its figure", "ratio"], rows, markdown)
    targets = results.get("targets", [])
    missed = [t["name"] for t in targets if not t["met"]]
    lines.append("")
    lines.append(
        f"Targets met: {len(targets) - len(missed)} of {len(targets)}"
        + (f" (missed: {', '.join(missed)})" if missed else "")
        + f". {results['config']['name']} run, {results['elapsed_seconds']:.0f} s; "
        f"{describe(results['machine'])}."
    )
    return "\n".join(lines)


def format_table(results: dict[str, Any], *, markdown: bool = False) -> str:
    """The human-readable tables of a run (plain text, or Markdown with `markdown=True`)."""
    h = "### " if markdown else ""
    lines: list[str] = []
    m = results["machine"]
    lines.append(
        f"{h}adrctl bench ({results['config']['name']}), {results['elapsed_seconds']:.0f} s"
    )
    lines.append("")
    lines.append(f"Machine: {describe(m)}.")
    if markdown:
        lines += ["", f"{h}Summary", "", format_summary(results, markdown=True), ""]
    threads = results.get("threads", {})
    lines.append(
        f"Threads during the run: {threads.get('requested')} "
        "(BLAS and torch; 0 = library defaults). Ratios are medians of per-round ratios of "
        "methods timed side by side."
    )
    fig = results["figures"]
    if "online" in fig:
        lines += ["", f"{h}1. Online correction per step (median µs per call)", ""]
        rows = []
        for name, r in fig["online"].items():
            mu = r["median_us"]
            rows.append(
                [
                    name,
                    f"{r['nx']}/{r['nu']}/{r['nonzero_rows']}",
                    mu["adr"],
                    mu["matvec"],
                    mu["matvec_dot"],
                    f"{mu['qp']:.3g} ({r['qp_backend']})",
                    mu.get("dalal"),
                    mu["kkt_prefactored"],
                    mu["kkt_resolve"],
                ]
            )
        lines += _table(
            ["problem", "nx/nu/rows", "ADR", "W @ v", "W.dot(v)", "QP", "Dalal", "KKT LU", "KKT"],
            rows,
            markdown,
        )
        lines += ["", "Ratios (how many times ADR's time; first column: ADR over the floor):", ""]
        rows = [
            [
                name,
                r["ratios"]["adr_over_matvec"],
                r["ratios"]["adr_over_matvec_dot"],
                r["ratios"]["qp_over_adr"],
                r["ratios"]["dalal_over_adr"],
                r["ratios"]["kkt_prefactored_over_adr"],
                r["ratios"]["kkt_resolve_over_adr"],
                max(r["agreement"].values()),
            ]
            for name, r in fig["online"].items()
        ]
        lines += _table(
            [
                "problem",
                "ADR / W@v",
                "ADR / W.dot",
                "QP / ADR",
                "Dalal / ADR",
                "KKT LU / ADR",
                "KKT / ADR",
                "max diff",
            ],
            rows,
            markdown,
        )
    if "batch" in fig:
        lines += ["", f"{h}2. Batched correction (actions/s)", ""]
        rows = []
        for name, r in fig["batch"].items():
            for n, size in r["sizes"].items():
                aps = size["actions_per_s"]
                rows.append(
                    [name, n, aps["correct_batch"], aps.get("loop"), aps["gemm"],
                     size["ratios"]["correct_batch_over_gemm"]]
                )  # fmt: skip
        lines += _table(
            ["problem", "N", "correct_batch", "loop of correct", "one GEMM", "batch / GEMM"],
            rows,
            markdown,
        )
    if "backward" in fig:
        b = fig["backward"]
        lines += ["", f"{h}3. Backward pass vs horizon (seconds; {b['problem']})", ""]
        rows = []
        for T in b["horizons"]:
            cells: list[Any] = [T]
            for name in ("adr", "lqr", "kkt"):
                mth = b["methods"][name]
                cells.append(mth["seconds"].get(str(T)))
                cells.append(mth["per_step_us"].get(str(T)))
            rows.append(cells)
        rows.append(
            ["exponent", b["methods"]["adr"]["exponent"], "", b["methods"]["lqr"]["exponent"],
             "", b["methods"]["kkt"]["exponent"], ""]
        )  # fmt: skip
        lines += _table(
            ["T", "ADR s", "ADR µs/step", "LQR s", "LQR µs/step", "KKT s", "KKT µs/step"],
            rows,
            markdown,
        )
        for name in ("adr", "lqr", "kkt"):
            for T, why in b["methods"][name]["skipped"].items():
                lines.append(f"- {name} skipped at T = {T}: {why}")
    if "bounded" in fig:
        bq = fig["bounded"]
        lines += [
            "",
            f"{h}4. Lexicographic QP per step ({bq['samples']} problems; {bq['problem']})",
            "",
        ]
        ref = bq["reference"]
        rows = [
            [name, r["median_us"], r["success_rate"], r["worst_equality_residual"],
             r["worst_box_violation"], r[f"max_diff_vs_{ref}"]]
            for name, r in bq["backends"].items()
        ]  # fmt: skip
        lines += _table(
            ["backend", "median µs", "success", "worst residual", "worst box violation",
             f"max diff vs {ref}"],
            rows,
            markdown,
        )  # fmt: skip
        fp = bq["fast_path"]
        lines.append("")
        lines.append(
            f"Fast path (a_hat inside the box, no QP): {fp['median_us']:.3g} µs "
            f"({fp['fast_path_over_matvec']:.3g}x one 5x5 mat-vec)."
        )
    if "overhead" in fig:
        o = fig["overhead"]
        lines += ["", f"{h}5. RL overhead (KeepStraight)", ""]
        rows = []
        for name, r in o["env"]["variants"].items():
            rows.append([f"env {name}", r["steps_per_s"], r.get("slowdown"),
                         r.get("wrapper_step_us"), None])  # fmt: skip
        for name, r in o["ddpg"]["variants"].items():
            share = r.get("safety_seconds_fraction")
            if share is None:
                share = r.get("wrapper_step_fraction")
            rows.append([f"DDPG {name}", r["steps_per_s"], r.get("slowdown"), None,
                         None if share is None else f"{share:.2%}"])  # fmt: skip
        lines += _table(
            ["run", "steps/s", "slowdown", "wrapper µs/step", "wrapper share of training"],
            rows,
            markdown,
        )
    targets = results.get("targets", [])
    if targets:
        lines += ["", f"{h}Targets", ""]
        rows = [
            [t["name"], t["description"], f"{t['comparison']} {_fmt(t['threshold'])}",
             t["value"], "met" if t["met"] else "MISSED"]
            for t in targets
        ]  # fmt: skip
        lines += _table(["target", "what", "threshold", "value", "result"], rows, markdown)
        lines.append("")
        for t in targets:
            lines.append(f"- {t['name']}: {t['detail']}")
    return "\n".join(lines)


# -------------------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `adrctl bench`."""
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="smaller sizes, ends within 2 minutes")
    size.add_argument(
        "--tiny",
        action="store_true",
        help="smoke-test sizes (seconds; the numbers mean little)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--only",
        metavar="FIGURES",
        default=",".join(FIGURES),
        help=f"comma-separated figures to run (default: all of {','.join(FIGURES)})",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="BLAS and torch threads during the run; 0 keeps the libraries' defaults "
        "(default: 1, see adrctl.bench.threads)",
    )
    parser.add_argument("--output", metavar="PATH", help="also write the JSON object to PATH")
    parser.add_argument(
        "--markdown", metavar="PATH", help="also write the tables as Markdown to PATH"
    )


def command(args: argparse.Namespace) -> int:
    """Run `adrctl bench`; returns 0 (the targets are reported, not enforced)."""
    config = QUICK if args.quick else TINY if args.tiny else FULL
    figures = [f.strip() for f in str(args.only).split(",") if f.strip()]
    unknown = [f for f in figures if f not in FIGURES]
    if unknown:
        print(
            f"adrctl bench: --only: expected names from {FIGURES}, got {unknown}", file=sys.stderr
        )
        return 2

    def progress(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    results = run_benchmarks(config, figures, threads=int(args.threads), progress=progress)
    text = json.dumps(results, indent=1, allow_nan=False)
    if args.output:
        with open(args.output, "w", encoding="utf-8") as fh:
            fh.write(text + "\n")
    if args.markdown:
        with open(args.markdown, "w", encoding="utf-8") as fh:
            fh.write(format_table(results, markdown=True) + "\n")
    print(text if args.json else format_table(results))
    return 0


__all__ = [
    "CONFIGS",
    "FIGURES",
    "FULL",
    "QUICK",
    "TINY",
    "BenchConfig",
    "Target",
    "add_arguments",
    "command",
    "evaluate_targets",
    "format_summary",
    "format_table",
    "run_benchmarks",
]
