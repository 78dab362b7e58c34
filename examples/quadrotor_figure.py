"""The README's nonlinear figure: quadrotor altitude and thrusts with and without the layer.

Random thrusts hover ± 30 % (the same ones for both), from rest, on the RK4 model of
`adrctl.models.planar_quadrotor`; the task asks for pz = 1 m at t = 20 and theta = 0 at t = 5…10.
With the nonlinear safety layer (`NonlinearSafetyLayer`, default spread) every episode meets the
constraints on the model; without it, none does.

Run: `python examples/quadrotor_figure.py [--quick] [--episodes N] [--output PATH]`. Writes the
PNG (default docs/quadrotor-nonlinear.png; with --quick a temporary file) and prints
"expected vs found" check lines; exits with status 1 if a check fails.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from adrctl.models import hover_thrust, planar_quadrotor, quadrotor_altitude
from adrctl.solvers.nonlinear import NonlinearityWarning, NonlinearSafetyLayer


def episodes(count: int, seed: int = 0) -> dict[str, np.ndarray]:
    """States and thrusts of `count` episodes, with ("layer") and without ("raw") the layer."""
    model = planar_quadrotor()
    schedule = quadrotor_altitude(model)
    layer = NonlinearSafetyLayer(model, schedule)
    hover, rng = hover_thrust(), np.random.default_rng(seed)
    out = {name: [] for name in ("layer_xs", "layer_us", "raw_xs", "raw_us")}
    for _ in range(count):
        actions = hover * rng.uniform(0.7, 1.3, (schedule.horizon, 2))
        layer.reset()
        x, xs, us = np.zeros(6), [np.zeros(6)], []
        for t, a in enumerate(actions):
            u = layer.correct(t, x, a).action
            x = model.step(x, u)
            xs.append(x)
            us.append(u)
        out["layer_xs"].append(np.array(xs))
        out["layer_us"].append(np.array(us))
        out["raw_xs"].append(model.rollout(np.zeros(6), actions))
        out["raw_us"].append(actions)
    return {k: np.array(v) for k, v in out.items()}


def violation(xs: np.ndarray) -> np.ndarray:
    """Per episode: sqrt((pz_20 - 1)^2 + sum_{t=5..10} theta_t^2), on the model."""
    return np.sqrt((xs[:, 20, 1] - 1.0) ** 2 + np.sum(xs[:, 5:11, 2] ** 2, axis=1))


def figure(data: dict[str, np.ndarray], path: Path) -> None:
    """Altitude (top) and thrusts (bottom) of every episode, both ways, side by side."""
    hover = hover_thrust()
    t = np.arange(21) * 0.05
    fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex=True, sharey="row")
    for col, (name, title) in enumerate((("raw", "random thrusts"), ("layer", "with the layer"))):
        ax = axes[0, col]
        for xs in data[f"{name}_xs"]:
            ax.plot(t, xs[:, 1], color="tab:blue", alpha=0.3, lw=1)
        ax.axhline(1.0, color="k", ls="--", lw=0.8)
        ax.plot([1.0], [1.0], "ko")
        ax.set_title(f"{title}: altitude pz [m]")
        ax = axes[1, col]
        for us in data[f"{name}_us"]:
            ax.step(t[:-1], us.max(axis=1) / hover, where="post", color="tab:red", alpha=0.3, lw=1)
            ax.step(t[:-1], us.min(axis=1) / hover, where="post", color="tab:orange", alpha=0.3)
        ax.set_title("larger / smaller thrust [x hover]")
        ax.set_xlabel("time [s]")
    fig.suptitle("Planar quadrotor: pz = 1 m at t = 1 s, level at t = 0.25…0.5 s (RK4 model)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Make the figure and check the violations."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="5 episodes, temporary output")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--output", type=Path, default=Path("docs/quadrotor-nonlinear.png"))
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore", NonlinearityWarning)
    count = 5 if args.quick else args.episodes
    data = episodes(count)
    path = Path(tempfile.mkdtemp()) / "quadrotor.png" if args.quick else args.output
    path.parent.mkdir(parents=True, exist_ok=True)
    figure(data, path)
    with_layer, raw = violation(data["layer_xs"]), violation(data["raw_xs"])
    thrust = float(data["layer_us"].max() / hover_thrust())
    print(f"figure written to {path}")
    checks = [
        ("worst violation with the layer", "<= 1e-9", with_layer.max(), with_layer.max() <= 1e-9),
        ("smallest violation without it", "> 1e-2", raw.min(), raw.min() > 1e-2),
        ("largest thrust with the layer [x hover]", "<= 10", thrust, thrust <= 10),
    ]
    for label, expected, found, ok in checks:
        print(f"{label}: expected {expected}, found {found:.3g} [{'ok' if ok else 'FAILED'}]")
    return 0 if all(ok for *_, ok in checks) else 1


if __name__ == "__main__":
    sys.exit(main())
