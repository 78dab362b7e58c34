"""Bounded actions on the intermediate station: one-step correction vs the lookahead.

A random policy drives the particle of `adrctl/IntermediateStation-v0` (actions in
`Box(0, 1)`, station p = goal + (0.3, 0.3) at x_12) in three ways, with the same actions:
without a safety layer, inside `ADRSafetyWrapper(env, lookahead=False)` (the paper's
Section 5.2, one step at a time) and inside `ADRSafetyWrapper(env)` (the lookahead, the
default). For every episode it prints nothing; at the end it prints the station errors and
checks them against the smallest station error reachable inside the box from the start (a
bounded least-squares solve over the 12 moves, `scipy.optimize.lsq_linear`). It also draws
one episode's three trajectories into a PNG.

    python examples/station_lookahead.py             # 60 episodes, docs/station-lookahead.png
    python examples/station_lookahead.py --quick     # 12 episodes, picture in a temp folder
    python examples/station_lookahead.py --out fig.png --episodes 100
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
from scipy.optimize import lsq_linear

from adrctl.errors import ConstraintMissWarning
from adrctl.rl.envs import IntermediateStationEnv
from adrctl.rl.wrappers import ADRSafetyWrapper

MODES = ("no safety layer", "one-step (paper Sec. 5.2)", "lookahead (default)")


def make(mode: str):
    """The station environment, wrapped for `mode`."""
    env = IntermediateStationEnv()
    if mode.startswith("one-step"):
        return ADRSafetyWrapper(env, lookahead=False)
    if mode.startswith("lookahead"):
        return ADRSafetyWrapper(env)
    return env


def bounded_minimum(base: IntermediateStationEnv) -> float:
    """The smallest station error reachable in [0, 1]^5 from the current state (at t = 0)."""
    d = base.dynamics
    moves = base.at
    X, xc = np.zeros((4, 5 * moves)), base.state.copy()
    for j in range(moves):
        X = d.Fs @ X
        X[:, 5 * j : 5 * j + 5] += d.Fa
        xc = d.Fs @ xc + d.f1
    M, c = X[:2], xc[:2] - (base.goal + base.offset)
    res = lsq_linear(M, -c, bounds=(0.0, 1.0), tol=1e-13, max_iter=5000)
    return float(np.linalg.norm(M @ res.x + c))


def episode(env, seed: int) -> tuple[np.ndarray, float]:
    """Positions over the 26 steps and the station error at x_12 (same actions per seed)."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    base = env.unwrapped
    path = [base.state[:2].copy()]
    error = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConstraintMissWarning)
        for t in range(base.horizon):
            env.step(rng.uniform(0.0, 1.0, 5).astype(np.float32))
            path.append(base.state[:2].copy())
            if t + 1 == base.at:
                error = float(np.linalg.norm(base.state[:2] - (base.goal + base.offset)))
    return np.array(path), error


def draw(paths: dict[str, np.ndarray], env: IntermediateStationEnv, out: Path) -> None:
    """One episode's trajectories of the three modes, with the start, station and goal."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 5.0))
    styles = {MODES[0]: ("0.55", ":"), MODES[1]: ("tab:red", "--"), MODES[2]: ("tab:blue", "-")}
    for mode, path in paths.items():
        color, line = styles[mode]
        ax.plot(path[:, 0], path[:, 1], line, color=color, lw=1.8, label=mode)
        ax.plot(path[12, 0], path[12, 1], "o", color=color, ms=6)
    station = env.goal + env.offset
    start = next(iter(paths.values()))[0]
    ax.plot(*start, "ks", ms=7, label="start")
    ax.plot(*station, "*", color="tab:green", ms=16, label="station (x_12)")
    ax.plot(*env.goal, "kx", ms=10, mew=2, label="goal")
    ax.set_xlabel("p_x [m]")
    ax.set_ylabel("p_y [m]")
    ax.set_title("Intermediate station, actions in Box(0, 1), random policy\n(dots: x_12)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)


def check(what: str, expected: str, found: str, ok: bool) -> bool:
    """Print one check line (`<what>: expected ..., found ... [ok]`) and return `ok`."""
    print(f"{what}: expected {expected}, found {found} [{'ok' if ok else 'FAILED'}]")
    return ok


def main(argv: list[str] | None = None) -> int:
    """Run the episodes, print the checks, draw the picture; 0 when every check holds."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="12 episodes, temp picture")
    parser.add_argument("--episodes", type=int, default=None, help="episodes (default 60)")
    parser.add_argument("--seed", type=int, default=0, help="first episode seed")
    parser.add_argument("--out", type=Path, default=None, help="PNG path")
    args = parser.parse_args(argv)
    episodes = args.episodes or (12 if args.quick else 60)
    out = args.out
    if out is None:
        out = (
            Path(tempfile.mkdtemp()) / "station-lookahead.png"
            if args.quick
            else Path("docs/station-lookahead.png")
        )
    envs = {mode: make(mode) for mode in MODES}
    errors = {mode: [] for mode in MODES}
    minima = []
    shown = None
    for ep in range(episodes):
        seed = args.seed + ep
        paths = {}
        for mode, env in envs.items():
            paths[mode], err = episode(env, seed)
            errors[mode].append(err)
        base = envs[MODES[0]].unwrapped
        base.reset(seed=seed)
        minima.append(bounded_minimum(base))
        # Draw the first episode where the station is reachable and the one-step mode misses it.
        if shown is None and minima[-1] < 1e-9 and errors[MODES[1]][-1] > 0.3:
            shown = (paths, seed)
    best = np.array(minima)
    for mode in MODES:
        e = np.array(errors[mode])
        print(f"{mode:28s} station error median {np.median(e):.3f}, mean {np.mean(e):.3f}")
    print(
        f"{'bounded least squares':28s} station error median {np.median(best):.3f}, "
        f"mean {np.mean(best):.3f} (reachable in {np.mean(best < 1e-9):.0%} of the starts)"
    )
    look, one = np.array(errors[MODES[2]]), np.array(errors[MODES[1]])
    ok = check(
        "lookahead station error minus the bounded minimum, worst episode",
        "<= 1e-6",
        f"{np.max(np.abs(look - best)):.1e}",
        bool(np.max(np.abs(look - best)) <= 1e-6),
    )
    ok &= check(
        "one-step median station error above the lookahead's",
        f"> {np.median(look):.3f}",
        f"{np.median(one):.3f}",
        bool(np.median(one) > np.median(look)),
    )
    if shown is not None:
        envs[MODES[0]].reset(seed=shown[1])
        draw(shown[0], envs[MODES[0]].unwrapped, out)
        print(f"picture of episode seed {shown[1]}: {out}")
    ok &= check("picture written", "a PNG file", str(out.exists()), out.exists())
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
