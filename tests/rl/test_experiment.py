"""Experiments: run layout, per-episode CSV, checkpoints, resume, parallel runs, CLI, reproduce."""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import adrctl.rl  # noqa: F401  (registers the environments)
from adrctl.commands import reproduce as reproduce_cmd
from adrctl.commands import train as train_cmd
from adrctl.errors import ConfigError
from adrctl.rl.checkpoint import read_checkpoint
from adrctl.rl.ddpg import DDPGConfig
from adrctl.rl.experiment import RunSpec, parse_seeds, run_experiment, run_many, run_specs
from adrctl.rl.reproduce import QUICK_SETUP, ReproduceSetup, check_claims, reproduce
from adrctl.rl.runs import CSV_COLUMNS, ProgressRepairedWarning, find_runs, run_dir, summarize

FULL = os.environ.get("ADRCTL_EXPERIMENT", "").lower() == "full"

# Small enough to update within a few episodes of 26 steps: resume must restore real learning.
FAST = DDPGConfig(batch_size=32, learning_starts=104, update_every=5, buffer_size=5000)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _rows(directory: Path) -> list[dict[str, str]]:
    with open(directory / "progress.csv", newline="") as f:
        return list(csv.DictReader(f))


def _results(directory: Path) -> list[tuple[str, ...]]:
    """Every column but wall_time, as written (exact text of the floats)."""
    keep = [c for c in CSV_COLUMNS if c != "wall_time"]
    return [tuple(row[c] for c in keep) for row in _rows(directory)]


def _checkpoint_tensors(directory: Path) -> dict[str, torch.Tensor]:
    agent = read_checkpoint(directory / "checkpoint.pt").learner["agent"]
    out = {}
    for net in ("actor", "critic", "actor_target", "critic_target"):
        for name, value in agent[net].items():
            out[f"{net}.{name}"] = value
    for opt in ("actor_optimizer", "critic_optimizer"):
        for k, st in agent[opt]["state"].items():
            out[f"{opt}.{k}.exp_avg_sq"] = st["exp_avg_sq"]
    for name in ("obs", "actions", "rewards", "next_obs", "dones"):
        out[f"buffer.{name}"] = agent["buffer"][name]
    out["torch_rng"] = agent["torch_rng"]
    return out


# -------------------------------------------------------------------------- seeds, CLI


@pytest.mark.parametrize(
    ("text", "seeds"),
    [
        ("0-4", [0, 1, 2, 3, 4]),
        ("3", [3]),
        ("0,2,5-7", [0, 2, 5, 6, 7]),
        (" 4 , 1-2 ", [1, 2, 4]),
        ("1-3,2-4", [1, 2, 3, 4]),
        ("7-7", [7]),
    ],
)
def test_parse_seeds_reads_ranges_and_lists(text: str, seeds: list[int]) -> None:
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize("text", ["", "4-2", "a", "1,,2", "-1", "0-x", "1.5"])
def test_parse_seeds_rejects_malformed_text(text: str) -> None:
    with pytest.raises(ValueError, match="seeds"):
        parse_seeds(text)


def test_train_arguments_accept_repeats_comma_lists_and_ranges() -> None:
    parser = argparse.ArgumentParser()
    train_cmd.add_arguments(parser)
    args = parser.parse_args(
        [
            "--task",
            "keep-straight",
            "--method",
            "ddpg,ddpg+adr",
            "--method",
            "ddpg",
            "--seeds",
            "0-2,5",
            "--episodes",
            "3",
        ]
    )
    assert args.seeds == [0, 1, 2, 5]
    assert args.method == ["ddpg,ddpg+adr", "ddpg"]
    assert (args.out, args.workers, args.variant, args.resume) == ("runs", 2, None, False)
    with pytest.raises(SystemExit):
        parser.parse_args(["--task", "keep-straight", "--method", "ddpg", "--seeds", "3-1"])


def test_train_command_runs_each_task_method_and_seed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    parser = argparse.ArgumentParser()
    train_cmd.add_arguments(parser)
    argv = "--task keep-straight --method ddpg,ddpg+adr --seeds 0-1 --episodes 3 --workers 1"
    args = parser.parse_args([*argv.split(), "--out", str(tmp_path), "--no-progress"])
    assert train_cmd.command(args) == 0
    table = capsys.readouterr().out
    for method in ("ddpg", "ddpg+adr"):
        for seed in (0, 1):
            d = run_dir(tmp_path, "keep-straight", method, seed)
            assert len(_rows(d)) == 3
            assert (d / "checkpoint.pt").exists() and (d / "config.json").exists()
            assert f"| keep-straight | {method} | {seed} | 3 |" in table
    bad = parser.parse_args([*argv.replace("ddpg,", "td3,").split(), "--out", str(tmp_path)])
    assert train_cmd.command(bad) == 2
    assert "td3" in capsys.readouterr().err


# ------------------------------------------------------------------ runs and resume


def test_run_logs_one_row_per_episode_with_the_original_return(tmp_path: Path) -> None:
    d = run_experiment(
        "intermediate-station", "ddpg+shaping", 0, 4, tmp_path, config=FAST, progress=False
    )
    assert d == run_dir(tmp_path, "intermediate-station", "ddpg+shaping", 0)
    rows = _rows(d)
    assert [int(r["episode"]) for r in rows] == [0, 1, 2, 3]
    assert list(rows[0]) == list(CSV_COLUMNS)
    # No update runs in episode 0 (warm-up 104 steps), so plain DDPG with the same seed takes
    # the same actions there and must log the same original return. Potential-based shaping
    # only moves the station penalty in time: its undiscounted sum telescopes to the original.
    plain = run_experiment(
        "intermediate-station", "ddpg", 0, 1, tmp_path, config=FAST, progress=False
    )
    assert rows[0]["return"] == _rows(plain)[0]["return"]
    for r in rows:
        assert float(r["train_return"]) == pytest.approx(float(r["return"]), rel=1e-9)
    assert float(rows[0]["violation_sum"]) > 0


def test_existing_run_needs_resume(tmp_path: Path) -> None:
    run_experiment("keep-straight", "ddpg", 0, 1, tmp_path, config=FAST, progress=False)
    with pytest.raises(FileExistsError, match="resume"):
        run_experiment("keep-straight", "ddpg", 0, 2, tmp_path, config=FAST, progress=False)
    with pytest.raises(FileExistsError, match="resume"):
        run_many("keep-straight", "ddpg", [0], 2, tmp_path, config=FAST, progress=False)


@pytest.mark.parametrize("damage", ["garbage", "deleted", "another setup"])
def test_resume_of_a_finished_run_rewrites_a_damaged_config_from_its_checkpoint(
    damage: str, tmp_path: Path
) -> None:
    """config.json was rewritten only when the episode count grew: damaged, it stayed so."""
    directory = run_experiment("keep-straight", "ddpg", 0, 2, tmp_path, config=FAST, progress=False)
    path = directory / "config.json"
    original = path.read_text()
    if damage == "garbage":
        path.write_text("{not json")
    elif damage == "deleted":
        path.unlink()
    else:
        path.write_text(original.replace('"batch_size": 32', '"batch_size": 64'))
    with pytest.warns(ProgressRepairedWarning, match="rewritten from the checkpoint"):
        run_experiment(
            "keep-straight", "ddpg", 0, 2, tmp_path, config=FAST, resume=True, progress=False
        )
    assert json.loads(path.read_text()) == json.loads(original)
    assert summarize(find_runs(tmp_path)[0]).episodes == 2


def test_resume_rejects_a_checkpoint_of_another_setup(tmp_path: Path) -> None:
    run_experiment("keep-straight", "ddpg", 0, 2, tmp_path, config=FAST, progress=False)
    default = DDPGConfig()
    for run in (run_experiment, run_many):
        seed: Any = [0] if run is run_many else 0
        with pytest.raises(ConfigError, match="another setup") as err:
            run("keep-straight", "ddpg", seed, 4, tmp_path, resume=True, progress=False)
        message = str(err.value)
        # Each differing field is named with both values; the fields that agree are not.
        for name in ("batch_size", "learning_starts", "update_every", "buffer_size"):
            here, there = getattr(default, name), getattr(FAST, name)
            assert f"ddpg.{name}: {here!r} here, {there!r} in the checkpoint" in message
        assert "actor_lr" not in message and "checkpoint.pt" in message


def test_resume_before_the_first_checkpoint_refuses_another_setup_and_keeps_the_logs(
    tmp_path: Path,
) -> None:
    """A run killed before its first checkpoint has logged episodes and a config.json only:
    resumed with another setup it used to be replaced silently (its logs truncated); it is
    refused now, naming the fields, and the same setup starts over as before."""
    directory = run_experiment("keep-straight", "ddpg", 0, 2, tmp_path, config=FAST, progress=False)
    (directory / "checkpoint.pt").unlink()
    logs = (directory / "progress.csv").read_text()
    other = DDPGConfig(**{**FAST.to_dict(), "gamma": 0.5})
    with pytest.raises(ConfigError, match="another setup") as err:
        run_experiment(
            "keep-straight", "ddpg", 0, 3, tmp_path, config=other, resume=True, progress=False
        )
    message = str(err.value)
    assert "config.json: the run was started with another setup" in message
    assert "ddpg.gamma: 0.5 here, 0.95 in the config.json" in message
    assert (directory / "progress.csv").read_text() == logs
    with pytest.warns(UserWarning, match="logged episode"):  # the same setup: redone
        run_experiment(
            "keep-straight", "ddpg", 0, 3, tmp_path, config=FAST, resume=True, progress=False
        )
    assert summarize(find_runs(tmp_path)[0]).episodes == 3


def test_a_config_whose_spec_is_not_an_object_is_repaired_from_the_checkpoint(
    tmp_path: Path,
) -> None:
    directory = run_experiment("keep-straight", "ddpg", 0, 2, tmp_path, config=FAST, progress=False)
    path = directory / "config.json"
    original = json.loads(path.read_text())
    path.write_text(json.dumps({**original, "spec": 5}))
    assert find_runs(tmp_path)  # read, not a crash
    with pytest.warns(ProgressRepairedWarning, match="rewritten from the checkpoint"):
        run_experiment(
            "keep-straight", "ddpg", 0, 2, tmp_path, config=FAST, resume=True, progress=False
        )
    assert json.loads(path.read_text()) == original


@pytest.mark.parametrize(
    ("task", "method"),
    [
        ("keep-straight", "ddpg+adr"),
        ("intermediate-station", "ddpg"),
        ("intermediate-station", "ddpg+shaping"),
    ],
)
def test_resume_continues_to_the_uninterrupted_result(
    tmp_path: Path, task: str, method: str
) -> None:
    """N episodes in one go == N/2, then resume to N: same CSV rows, same parameters, buffer."""
    n = 24
    whole = run_experiment(
        task, method, 3, n, tmp_path / "whole", checkpoint_every=5, config=FAST, progress=False
    )
    part = tmp_path / "parts"
    run_experiment(task, method, 3, n // 2, part, checkpoint_every=5, config=FAST, progress=False)
    halves = run_experiment(
        task, method, 3, n, part, resume=True, checkpoint_every=5, config=FAST, progress=False
    )
    assert len(_results(halves)) == n
    assert _results(halves) == _results(whole)
    a, b = _checkpoint_tensors(whole), _checkpoint_tensors(halves)
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    wall = [float(r["wall_time"]) for r in _rows(halves)]
    assert wall == sorted(wall)  # counted over both segments


def test_resume_drops_rows_written_after_the_last_checkpoint(tmp_path: Path) -> None:
    whole = run_experiment(
        "keep-straight",
        "ddpg",
        1,
        12,
        tmp_path / "whole",
        checkpoint_every=4,
        config=FAST,
        progress=False,
    )
    part = tmp_path / "part"
    d = run_experiment(
        "keep-straight", "ddpg", 1, 8, part, checkpoint_every=4, config=FAST, progress=False
    )
    # Rows of episodes 8 and 9 that a run wrote before dying, with no checkpoint after them.
    with open(d / "progress.csv", "a", newline="") as f:
        f.write("8,-1.0,0.0,0.0,0.0,-1.0\n9,-2.0,0.0,0.0,0.0,-2.0\n")
    run_experiment(
        "keep-straight",
        "ddpg",
        1,
        12,
        part,
        resume=True,
        checkpoint_every=4,
        config=FAST,
        progress=False,
    )
    assert _results(d) == _results(whole)


def test_resume_without_a_checkpoint_starts_over_says_so_and_redoes_the_same_rows(
    tmp_path: Path,
) -> None:
    d = run_experiment("keep-straight", "ddpg", 0, 3, tmp_path, config=FAST, progress=False)
    before = _results(d)
    (d / "checkpoint.pt").unlink()  # deleted, or killed before its first checkpoint
    with pytest.warns(UserWarning, match=r"checkpoint.pt: not found .* its 3 logged episode"):
        run_experiment("keep-straight", "ddpg", 0, 3, tmp_path, resume=True, config=FAST)
    assert _results(d) == before
    assert (d / "checkpoint.pt").exists()


def test_finished_run_resumes_to_itself(tmp_path: Path) -> None:
    d = run_experiment("keep-straight", "ddpg", 0, 3, tmp_path, config=FAST, progress=False)
    before = (d / "progress.csv").read_text()
    run_experiment("keep-straight", "ddpg", 0, 3, tmp_path, resume=True, config=FAST)
    assert (d / "progress.csv").read_text() == before


def test_resume_with_fewer_episodes_leaves_the_run_as_it_is_and_says_so(tmp_path: Path) -> None:
    # config.json was rewritten to the smaller count while the logs kept 3 episodes
    d = run_experiment("keep-straight", "ddpg", 0, 3, tmp_path, config=FAST, progress=False)
    files = {n: (d / n).read_bytes() for n in ("progress.csv", "config.json", "checkpoint.pt")}
    with pytest.warns(UserWarning, match="already has 3 episodes, more than the 2 asked for"):
        run_experiment("keep-straight", "ddpg", 0, 2, tmp_path, resume=True, config=FAST)
    assert {n: (d / n).read_bytes() for n in files} == files


def test_a_failed_checkpoint_write_leaves_no_temporary_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a full disk during the write left a checkpoint.pt.tmp behind (and the disk full)
    from adrctl.rl import checkpoint as ckpt

    def full_disk(*args: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ckpt.os, "fsync", full_disk)
    with pytest.raises(OSError, match="No space left"):
        ckpt.write_checkpoint(
            tmp_path / "checkpoint.pt", episodes=1, wall_time=0.0, meta={}, learner={},
            progress="",
        )  # fmt: skip
    assert list(tmp_path.iterdir()) == []


KILL_CONFIG = DDPGConfig(batch_size=128, learning_starts=104, update_every=1, buffer_size=5000)
_KILLED_RUN = textwrap.dedent(
    """
    import sys
    from adrctl.rl.ddpg import DDPGConfig
    from adrctl.rl.experiment import run_experiment
    cfg = DDPGConfig(batch_size=128, learning_starts=104, update_every=1, buffer_size=5000)
    run_experiment("keep-straight", "ddpg+adr", 2, int(sys.argv[2]), sys.argv[1],
                   checkpoint_every=7, config=cfg, progress=False)
    """
)


def test_killed_run_keeps_its_flushed_rows_and_resumes_to_the_same_result(
    tmp_path: Path,
) -> None:
    """SIGKILL mid-run: every finished episode is in the CSV; resume gives the full result."""
    n = 40
    script = tmp_path / "run.py"
    script.write_text(_KILLED_RUN)
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, str(script), str(killed), str(n)])
    d = run_dir(killed, "keep-straight", "ddpg+adr", 2)
    try:
        while proc.poll() is None:
            if (d / "progress.csv").exists() and len(_rows(d)) >= 10:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the run finished before it could be interrupted"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    seen = _results(d)
    assert 10 <= len(seen) < n

    # The same run here, uninterrupted (one torch thread in both processes: same numbers).
    whole = run_experiment(
        "keep-straight",
        "ddpg+adr",
        2,
        n,
        tmp_path / "whole",
        checkpoint_every=7,
        config=KILL_CONFIG,
        progress=False,
    )
    reference = _results(whole)
    assert seen == reference[: len(seen)]  # flushed rows, bitwise the uninterrupted ones
    run_experiment(
        "keep-straight",
        "ddpg+adr",
        2,
        n,
        killed,
        resume=True,
        checkpoint_every=7,
        config=KILL_CONFIG,
        progress=False,
    )
    assert _results(d) == reference


def test_parallel_runs_match_sequential_ones(tmp_path: Path) -> None:
    par = tmp_path / "par"
    run_many(
        "keep-straight",
        ["ddpg", "ddpg+adr"],
        [0, 1],
        6,
        par,
        workers=2,
        config=FAST,
        progress=False,
    )
    for method, seed in [("ddpg", 0), ("ddpg", 1), ("ddpg+adr", 0), ("ddpg+adr", 1)]:
        d = run_dir(par, "keep-straight", method, seed)
        seq = run_experiment(
            "keep-straight", method, seed, 6, tmp_path / "seq", config=FAST, progress=False
        )
        assert len(_results(d)) == 6
        assert _results(d) == _results(seq)
    seeds = [run_dir(par, "keep-straight", "ddpg", s) for s in (0, 1)]
    assert _results(seeds[0]) != _results(seeds[1])


def test_a_file_where_a_run_folder_goes_is_refused_before_any_run(tmp_path: Path) -> None:
    blocked = run_dir(tmp_path, "keep-straight", "ddpg", 2)
    blocked.parent.mkdir(parents=True)
    blocked.write_text("not a directory")
    with pytest.raises(FileExistsError, match=r"seed2: a file is where the run folder goes"):
        run_many("keep-straight", "ddpg", [0, 1, 2, 3], 2, tmp_path, workers=2, progress=False)
    assert not list(tmp_path.glob("**/progress.csv"))


_FAILING_ENV = textwrap.dedent(
    """
    import gymnasium as gym
    import numpy as np

    class Failing(gym.Env):
        observation_space = gym.spaces.Box(-1.0, 1.0, (2,))
        action_space = gym.spaces.Box(-1.0, 1.0, (2,))

        def reset(self, *, seed=None, options=None):
            if seed == 2:
                raise RuntimeError("seed 2 is broken")
            super().reset(seed=seed)
            return np.zeros(2, dtype=np.float32), {}

        def step(self, action):
            return np.zeros(2, dtype=np.float32), -1.0, False, False, {}

    gym.register("Failing-v0", entry_point=f"{__name__}:Failing", max_episode_steps=5)
    """
)


def test_a_failing_run_is_reported_after_the_others_finish(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "failing_env_mod.py").write_text(_FAILING_ENV)
    monkeypatch.syspath_prepend(str(tmp_path))  # spawned workers get the parent's sys.path
    spec = RunSpec(
        env="Failing-v0", method="ddpg", seeds=(0, 1, 2), episodes=3, imports=("failing_env_mod",)
    )
    # The user's bug is named with its place in the user's module (a worker's traceback).
    line = _FAILING_ENV.splitlines().index(
        next(x for x in _FAILING_ENV.splitlines() if "seed 2 is broken" in x)
    )
    where = re.escape(f"(at {tmp_path / 'failing_env_mod.py'}:{line + 1})")
    with pytest.raises(
        RuntimeError,
        match=r"1 of 3 runs failed: Failing-v0/ddpg/seed2: RuntimeError: seed 2 is broken " + where,
    ):
        run_specs(spec, tmp_path / "runs", workers=2, progress=False)
    for seed in (0, 1):
        assert len(_results(run_dir(tmp_path / "runs", "Failing-v0", "ddpg", seed))) == 3


def test_shaping_without_a_station_is_rejected_before_anything_runs(tmp_path: Path) -> None:
    # Reward shaping is defined by the station's potential (Section 6.2.2): keep straight has none.
    with pytest.raises(ValueError, match="shaping_potential"):
        run_many("keep-straight", ["ddpg", "ddpg+shaping"], [0], 2, tmp_path, progress=False)
    assert not any(tmp_path.iterdir())


def test_run_many_returns_the_run_directories_in_order(tmp_path: Path) -> None:
    dirs = run_many(
        "keep-straight",
        ["ddpg+adr", "ddpg"],
        [1, 0],
        2,
        tmp_path,
        workers=1,
        config=FAST,
        progress=False,
    )
    assert [d.relative_to(tmp_path).as_posix() for d in dirs] == [
        "keep-straight/ddpg+adr/seed1",
        "keep-straight/ddpg+adr/seed0",
        "keep-straight/ddpg/seed1",
        "keep-straight/ddpg/seed0",
    ]


def test_unknown_names_are_rejected_before_anything_runs(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="env"):
        run_many("keep-curvy", "ddpg", [0], 1, tmp_path)
    with pytest.raises(ValueError, match="method"):
        run_experiment("keep-straight", "td3", 0, 1, tmp_path)
    with pytest.raises(ValueError, match="episodes"):
        run_experiment("keep-straight", "ddpg", 0, 0, tmp_path)
    assert not any(tmp_path.iterdir())


# ------------------------------------------------------------------------ reproduce


@pytest.mark.experiment
def test_reproduce_reads_its_own_runs_only_so_a_damaged_foreign_log_changes_nothing(
    tmp_path: Path,
) -> None:
    """A damaged progress.csv of a run that is not part of the setup made `reproduce` fail
    after all its training; its own runs are read, tabled and plotted now."""
    foreign = run_dir(tmp_path, "keep-straight", "ddpg+shaping", 7)
    foreign.mkdir(parents=True)
    (foreign / "progress.csv").write_text("episode,return\nnot,a,row\n")
    setup = {"keep-straight": ReproduceSetup(("ddpg",), (0,), 3, FAST)}
    report = reproduce(tmp_path, setup=setup, workers=1, progress=False)
    assert [(s.task, s.method, s.seed, s.episodes) for s in report.summaries] == [
        ("keep-straight", "ddpg", 0, 3)
    ]
    assert all(p.exists() and p.stat().st_size > 0 for p in report.figures)
    assert "seed7" not in report.markdown


def test_reproduce_writes_the_claims_table_and_keeps_adr_exact(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Short form: tiny runs through `reproduce`. ADRCTL_EXPERIMENT=full: `reproduce --quick`."""
    if FULL:
        parser = argparse.ArgumentParser()
        reproduce_cmd.add_arguments(parser)
        args = parser.parse_args(["--quick", "--out", str(tmp_path), "--no-progress"])
        assert reproduce_cmd.command(args) == 0
        out = capsys.readouterr().out
        assert "elapsed:" in out and (tmp_path / "reproduce.md").read_text() in out
        setup = QUICK_SETUP
        summaries = [summarize(log) for log in find_runs(tmp_path)]
        claims = check_claims(summaries)
    else:
        methods = ("ddpg", "ddpg+adr", "ddpg+adr-inactor", "ddpg+adr-onestep", "ddpg+shaping")
        setup = {
            "keep-straight": ReproduceSetup(methods[:3], (0, 1), 30, FAST),
            "intermediate-station": ReproduceSetup(methods, (0,), 20, FAST),
        }
        report = reproduce(tmp_path, setup=setup, workers=2, progress=False)
        assert report.table_path.read_text() == report.markdown
        assert all(p.exists() and p.stat().st_size > 0 for p in report.figures)
        summaries = report.summaries
        claims = check_claims(summaries)
        # The lookahead reaches the bounded minimum whatever the policy: checked per episode
        # against a random policy replayed on the same starts (violation_to_go at reset).
        at_minimum = {
            (c.task, c.claim.split()[3]): c.reproduced
            for c in report.claims
            if "at the bounded minimum" in c.claim
        }
        assert len(at_minimum) == 5
        for (task, method), holds in at_minimum.items():
            assert holds is (method != "ddpg+adr-onestep"), (task, method)
    verdicts = {(c.task, c.claim): c.reproduced for c in claims}
    assert len(verdicts) == 12 and None not in verdicts.values()
    station = [c for (task, c) in verdicts if task == "intermediate-station"]
    for name in ("DDPG+ADR", "DDPG+ADR one-step"):
        assert f"{name} return above DDPG" in station and f"{name} violation below DDPG" in station
    # By construction, whatever the training does: ADR keeps keep-straight exact.
    exact = [v for (_, c), v in verdicts.items() if "round-off level in every" in c]
    assert exact == [True]
    n_runs = sum(len(s.methods) * len(s.seeds) for s in setup.values())
    assert len(summaries) == n_runs
    adr = [s for s in summaries if s.task == "keep-straight" and s.method == "ddpg+adr"]
    assert adr and all(s.exact_episodes == s.episodes for s in adr)
    plain = [s for s in summaries if s.task == "keep-straight" and s.method == "ddpg"]
    assert plain and all(s.final_violation > 1e-6 for s in plain)
    assert all(np.isfinite(s.mean_return) for s in summaries)


_BROKEN_INIT_ENV = textwrap.dedent(
    """
    import gymnasium as gym


    class BrokenInit(gym.Env):
        def __init__(self):
            raise RuntimeError("boom in __init__")


    gym.register("BrokenInit-v0", entry_point=f"{__name__}:BrokenInit")
    """
)


def test_a_bug_in_the_env_during_the_setup_check_is_bad_input_with_its_place(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # it was "boom in __init__" alone, exit 1, although the setup check runs before any run
    (tmp_path / "broken_init_mod.py").write_text(_BROKEN_INIT_ENV)
    monkeypatch.syspath_prepend(str(tmp_path))
    spec = RunSpec(env="BrokenInit-v0", method="ddpg", episodes=2, imports=("broken_init_mod",))
    line = _BROKEN_INIT_ENV.splitlines().index('        raise RuntimeError("boom in __init__")')
    where = re.escape(f"(at {tmp_path / 'broken_init_mod.py'}:{line + 1})")
    with pytest.raises(
        ConfigError,
        match=r"^env 'BrokenInit-v0': the setup check \(building it, one reset, the learner\) "
        r"raised RuntimeError: boom in __init__ " + where + "$",
    ):
        run_specs(spec, tmp_path / "runs", workers=1, progress=False)
    assert not (tmp_path / "runs").exists()


def test_a_nan_episode_gives_the_same_claims_and_quartiles_in_any_order() -> None:
    # Python's max() and statistics.median dropped or misplaced a NaN that was not first: a
    # claim said "max 4.62e-14 ... reproduced" over a run with an unknown (NaN) violation
    import dataclasses
    import itertools

    from adrctl.rl.runs import RunSummary
    from adrctl.rl.sweep import _quartiles

    def run(seed: int, worst: float, mean: float) -> RunSummary:
        return RunSummary(
            task="keep-straight", method="ddpg+adr", seed=seed, episodes=25,
            mean_return=mean, final_return=mean, mean_violation=worst, final_violation=worst,
            min_violation=worst, max_violation=worst, exact_episodes=25, wall_time=1.0,
        )  # fmt: skip

    runs = [run(0, 4.6e-14, -32.26), run(1, float("nan"), float("nan")), run(2, 3.6e-14, -30.59)]
    plain = [dataclasses.replace(r, method="ddpg", mean_return=-2000.0) for r in runs]
    seen = set()
    for order in itertools.permutations(runs):
        claims = check_claims([*order, *plain])
        first = next(c for c in claims if "round-off level in every episode" in c.claim)
        assert first.found.startswith("max nan") and first.reproduced is False
        seen.add(tuple(c.found for c in claims))
        quartiles = _quartiles([r.mean_return for r in order])
        assert all(math.isnan(q) for q in quartiles)
    assert len(seen) == 1  # the same table whatever the order
