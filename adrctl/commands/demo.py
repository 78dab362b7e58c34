"""`adrctl demo`: the main job, end to end, in about two minutes.

1. model: the MPE particle physics as a CasADi model and its exact linear data;
2. plan: ADR for "keep it straight" (v_y = 0 at t = 1…5);
3. rollouts: random-action episodes, worst violation with and without ADR;
4. validation: ADR against the equality-constrained LQR and the full KKT solve;
5. training: a short DDPG vs DDPG+ADR run on keep straight (one seed each, in parallel),
   a table of returns and violations, and a figure of the learning curves (`--out`).

Steps 1-4 take about a second; step 5 dominates (paper hyperparameters: DDPG learns only
after 26,624 warm-up transitions, 1,024 episodes, so the default 5,000 episodes show the
first stage of learning, not convergence; `adrctl reproduce` runs the long experiments).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from adrctl.commands import check_int, check_output_dir, reports_errors
from adrctl.demo import rollout_figures
from adrctl.models import keep_straight, particle
from adrctl.solvers.adr import ADRPlan


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `adrctl demo`."""
    parser.add_argument(
        "--episodes",
        type=_positive_int,
        default=1000,
        help="random-action rollouts (default: %(default)s)",
    )
    parser.add_argument(
        "--train-episodes",
        type=_positive_int,
        default=5000,
        help="DDPG training episodes per method (default: %(default)s)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed (default: %(default)s)")
    parser.add_argument(
        "--variant",
        choices=["openai", "mpe2"],
        default="openai",
        help="particle physics (default: %(default)s)",
    )
    parser.add_argument(
        "--out",
        default="demo-output",
        help="runs and plot [directory] (default: %(default)s)",
    )
    parser.add_argument("--no-train", action="store_true", help="stop after the validation")


def _training(args: argparse.Namespace) -> tuple[str, Path, float]:
    """Step 5: train DDPG and DDPG+ADR; return a table, the plot path and ADR's worst violation."""
    from adrctl.rl.experiment import run_many
    from adrctl.rl.plots import plot_runs
    from adrctl.rl.runs import find_runs, summarize

    runs = Path(args.out) / "runs"
    methods = ["ddpg", "ddpg+adr"]
    run_many(
        "keep-straight",
        methods,
        [args.seed],
        args.train_episodes,
        runs,
        workers=2,
        resume=True,
        variant=args.variant,
    )
    summaries = sorted(
        (summarize(log) for log in find_runs(runs) if log.seed == args.seed),
        key=lambda s: s.method,
    )
    lines = [
        f"   {'method':<10} {'episodes':>8} {'return, last 10 %':>18} "
        f"{'violation, worst episode':>25} {'episodes <= 1e-12':>19}"
    ]
    worst_adr = 0.0
    for s in summaries:
        lines.append(
            f"   {s.method:<10} {s.episodes:>8} {s.final_return:>18.4g} "
            f"{s.max_violation:>25.3e} {s.exact_episodes:>19}"
        )
        if s.method == "ddpg+adr":
            worst_adr = s.max_violation
    png = plot_runs(runs, Path(args.out) / "keep-straight.png", task="keep-straight")
    return "\n".join(lines), png, worst_adr


@reports_errors("demo")
def command(args: argparse.Namespace) -> int:
    """Run the demo; exit status 1 when ADR leaves a violation above 1e-12 or validation fails."""
    from adrctl.solvers.validate import validate

    check_int("--seed", args.seed, 0)
    check_int("--episodes", args.episodes, 1, 10_000_000)  # its states are held in memory
    if not args.no_train:
        check_output_dir("--out", args.out)
    start = time.perf_counter()
    model = particle(args.variant)
    dyn = model.linearize()
    print(f"1. model      {model}")
    print(f"              Fs {dyn.Fs.shape}, Fa {dyn.Fa.shape}, f1 {dyn.f1.shape}")
    constraints = keep_straight(model).linearize()
    plan = ADRPlan(dyn, constraints)
    ranks = [plan.rank[t] for t in range(constraints.horizon)]
    print(f"2. plan       keep straight: v_y = 0 at t = 1..5; rank of Na per step {ranks[:8]}...")
    print(f"              free direction count at t = 0: {plan.Z[0].shape[1]} of {dyn.nu}")
    figs = rollout_figures(dyn, constraints, plan, args.episodes, args.seed)
    print(f"3. rollouts   {figs.episodes} episodes of uniform [0, 1] actions (ADR unbounded)")
    print("              worst constraint violation")
    print(f"              {'without ADR':>12} {figs.worst_uncorrected:10.3e}")
    print(f"              {'with ADR':>12} {figs.worst_corrected:10.3e}")
    report = validate("particle", "keep-straight", seeds=1, seed=args.seed, variant=args.variant)
    print("4. validation ADR vs equality-constrained LQR vs full KKT solve")
    print("\n".join("   " + line for line in report.table().splitlines()))
    ok = figs.worst_corrected <= 1e-12 and report.passed
    if not args.no_train:
        print(
            f"5. training   DDPG vs DDPG+ADR on keep straight, {args.train_episodes} episodes"
            " each\n              actions in Box(0, 1): ADR with the lookahead correction"
        )
        table, png, worst_adr = _training(args)
        print(table)
        print(f"   learning curves: {png}")
        ok = ok and worst_adr <= 1e-12
    print(f"done in {time.perf_counter() - start:.1f} s: {'all checks passed' if ok else 'FAILED'}")
    return 0 if ok else 1
