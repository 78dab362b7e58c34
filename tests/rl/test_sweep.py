"""Sweeps on a local Ray: a tiny grid x seeds, and a sweep killed and resumed to the same runs."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import re
import shutil
import signal
import statistics
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from adrctl.errors import CheckpointError, ConfigError
from adrctl.rl.experiment import RunSpec, run_spec
from adrctl.rl.methods import NoUpdatesWarning
from adrctl.rl.runs import CSV_COLUMNS, ProgressRepairedWarning, find_runs, summarize
from adrctl.rl.sweep import (
    INSTALL_HINT,
    SweepSpec,
    check_grid,
    config_tag,
    configs,
    draw_samples,
    load_sweep,
    run_sweep,
)

ray = pytest.importorskip("ray", reason='the sweep extra: pip install "adrctl[sweep]"')

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SWEEP = """\
name = "tiny"

[base]
env = "keep-straight"
method = "ddpg"
seeds = [0, 1]
episodes = {episodes}

[base.ddpg]
batch_size = 32
learning_starts = 104
update_every = 5
buffer_size = 5000

[grid]
"ddpg.actor_lr" = [1e-2, 1e-3]
"""


@pytest.fixture(scope="module")
def ray_address():
    """One small local Ray for the module (2 CPUs, no dashboard, an 80 MB object store)."""
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        object_store_memory=80 * 1024**2,
        configure_logging=False,
        log_to_driver=False,
    )
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


def _rows(path: Path) -> list[tuple[str, ...]]:
    keep = [c for c in CSV_COLUMNS if c != "wall_time"]
    with open(path, newline="") as f:
        return [tuple(r[c] for c in keep) for r in csv.DictReader(f)]


def _direct(sweep: SweepSpec, tmp: Path) -> dict[tuple[str, int], list[tuple[str, ...]]]:
    """The oracle: every (config, seed) of the sweep run in this process, without Ray."""
    out = {}
    for lr in sweep.grid["ddpg.actor_lr"]:
        overrides = {"ddpg.actor_lr": lr}
        for seed in sweep.base.seeds:
            spec = sweep.base.replace(**overrides, seeds=[seed])
            d = run_spec(spec, seed, tmp / config_tag(overrides), progress=False)
            out[(config_tag(overrides), seed)] = _rows(d / "progress.csv")
    return out


def _sweep_rows(out: Path) -> dict[tuple[str, int], list[tuple[str, ...]]]:
    rows = {}
    for tag_dir in (out / "runs").iterdir():
        for log in find_runs(tag_dir):
            rows[(tag_dir.name, log.seed)] = _rows(log.directory / "progress.csv")
    return rows


def test_tiny_sweep_writes_run_folders_reports_to_tune_and_summarizes_seeds(
    tmp_path: Path, ray_address: str
) -> None:
    (tmp_path / "sweep.toml").write_text(SWEEP.format(episodes=6))
    sweep = load_sweep(tmp_path / "sweep.toml")
    result = run_sweep(sweep, tmp_path / "out")
    assert result.complete
    # Every trial's run folder is the run a plain run_spec gives.
    oracle = _direct(sweep, tmp_path / "direct")
    assert _sweep_rows(tmp_path / "out") == oracle
    # Tune got one report per episode of every trial.
    reports = sorted((tmp_path / "out" / "tune" / "tiny").glob("trial-*/result.json"))
    assert len(reports) == 4
    assert all(len(p.read_text().splitlines()) == 6 for p in reports)
    # Median and quartiles per config across the two seeds, from the run summaries.
    assert [c.overrides for c in result.configs] == [
        {"ddpg.actor_lr": 0.001},
        {"ddpg.actor_lr": 0.01},
    ]
    for c in result.configs:
        finals = [summarize(log).final_return for log in find_runs(tmp_path / "out/runs" / c.tag)]
        assert c.seeds == (0, 1)
        assert c.final_return[1] == pytest.approx(statistics.median(finals), rel=1e-12)
        assert c.final_return[0] <= c.final_return[1] <= c.final_return[2]
    table = result.summary_path.read_text()
    assert "ddpg.actor_lr=0.001 | 2 |" in table and "ddpg.actor_lr=0.01 | 2 |" in table
    assert result.figure is not None and result.figure.stat().st_size > 10_000
    with pytest.raises(FileExistsError, match="resume"):
        run_sweep(sweep, tmp_path / "out")
    # A finished trial's log cut short after the sweep: Tune never reruns a finished trial, so
    # the resume repairs it from the run's checkpoint (it reported "incomplete" forever before).
    victim = sorted((tmp_path / "out" / "runs").glob("*/*/*/seed0/progress.csv"))[0]
    victim.write_text("".join(victim.read_text().splitlines(keepends=True)[:3]))
    with pytest.warns(ProgressRepairedWarning):
        again = run_sweep(sweep, tmp_path / "out", resume=True, plot=False)
    assert again.complete
    assert _sweep_rows(tmp_path / "out") == oracle
    # A finished trial's run folder, and a whole config's folder (its overrides.json too),
    # deleted after the sweep: the resume reruns them (they stayed missing before).
    runs = tmp_path / "out" / "runs"
    shutil.rmtree(sorted(runs.glob("*/*/*/seed1"))[0])
    shutil.rmtree(runs / "ddpg.actor_lr=0.01")
    assert not again.summary_path.read_text().startswith("**Incomplete")
    again = run_sweep(sweep, tmp_path / "out", resume=True, plot=False)
    assert again.complete and [len(c.seeds) for c in again.configs] == [2, 2]
    assert _sweep_rows(tmp_path / "out") == oracle


def _wait_until_quiet(out: Path, seconds: float = 2.0) -> None:
    """Wait until no run folder under `out` changes for `seconds`."""

    def snapshot() -> dict[Path, int]:
        return {p: p.stat().st_size for p in out.glob("runs/*/*/*/seed*/progress.csv")}

    before = snapshot()
    for _ in range(60):
        time.sleep(seconds)
        now = snapshot()
        if now == before:
            return
        before = now


def _signal_midway(cmd: list[str], out: Path, signum: int) -> tuple[int, str]:
    """Run the sweep command, send `signum` once a run logged 5 episodes: (status, stderr)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            logged = [len(_rows(p)) for p in out.glob("runs/*/*/*/seed*/progress.csv")]
            if any(n >= 5 for n in logged):
                break
            time.sleep(0.2)
        assert proc.poll() is None, "the sweep ended before it could be interrupted"
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=30)
    return proc.returncode, err


def test_a_killed_sweep_resumes_with_tune_restore_to_the_same_runs(
    tmp_path: Path, ray_address: str
) -> None:
    """Kill the driver mid-sweep (SIGKILL), restore: same run folders as the plain runs."""
    episodes = 30
    (tmp_path / "sweep.toml").write_text(SWEEP.format(episodes=episodes))
    out = tmp_path / "out"
    cmd = [
        sys.executable, "-m", "adrctl.cli", "sweep", str(tmp_path / "sweep.toml"),
        "--out", str(out), "--address", ray_address, "--no-plot",
    ]  # fmt: skip
    _signal_midway(cmd, out, signal.SIGKILL)
    _wait_until_quiet(out)  # the killed driver's trials stop with it
    unfinished = [p for p in out.glob("runs/*/*/*/seed*/progress.csv") if len(_rows(p)) < episodes]
    assert unfinished, "every run had finished before the kill"
    sweep = load_sweep(tmp_path / "sweep.toml")
    result = run_sweep(sweep, out, resume=True, plot=False)
    assert result.complete
    assert _sweep_rows(out) == _direct(sweep, tmp_path / "direct")


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("num_samples = [1]", r"num_samples: expected an integer >= 1, got \[1\]"),
        ('num_samples = "abc"', r"num_samples: expected an integer >= 1, got 'abc'"),
        ("num_samples = 2.7", r"num_samples: expected an integer >= 1, got 2\.7"),
        ("num_samples = 1000000000", r"1000000000 configs x 2 seeds = .* at most 100000"),
        ("cpus_per_trial = [1]", r"cpus_per_trial: expected .*got \[1\]"),
        ('cpus_per_trial = "x"', r"cpus_per_trial: expected .*got 'x'"),
        ("max_concurrent = 1.5", r"max_concurrent: expected an integer >= 1, got 1\.5"),
        ("max_concurrent = true", r"max_concurrent: expected an integer >= 1, got True"),
        ('max_concurrent = "a"', r"max_concurrent: expected an integer >= 1, got 'a'"),
        ("sample_seed = -1", r"sample_seed: expected an integer >= 0, got -1"),
        ("name = 5", r"name: expected a non-empty name without '/'.*got 5"),
        ('name = "../up"', r"name: expected a non-empty name without '/'"),
        ("grid = [1, 2]", r"grid: expected a table \(\[grid\]\), got \[1, 2\]"),
        ("sample = 5", r"sample: expected a table \(\[sample\]\), got 5"),
        (
            '[sample]\n"ddpg.tau" = { uniform = [0.01, inf] }',
            r"sample\.ddpg\.tau: uniform expects finite bounds",
        ),
    ],
)
def test_malformed_sweep_files_name_the_key_and_the_value(
    text: str, pattern: str, tmp_path: Path
) -> None:
    """Each was a raw TypeError, an unnamed conversion message or silently accepted before."""
    base = SWEEP.format(episodes=2).replace('[grid]\n"ddpg.actor_lr" = [1e-2, 1e-3]\n', "")
    if text.startswith("["):
        body = base + text + "\n"
    else:  # a top-level key goes before the first table
        body = base.replace('name = "tiny"\n', f'name = "tiny"\n{text}\n')
        if text.startswith("name"):
            body = body.replace('name = "tiny"\n', "", 1)
    if text.startswith("num_samples") and "[1]" not in text and "abc" not in text:
        body += '[sample]\n"ddpg.tau" = { uniform = [0.01, 0.02] }\n'
    (tmp_path / "sweep.toml").write_text(body)
    with pytest.raises(ConfigError, match=pattern) as err:
        load_sweep(tmp_path / "sweep.toml")
    assert str(err.value).startswith(str(tmp_path / "sweep.toml"))


def test_a_sweep_of_a_module_in_the_current_folder_runs_from_the_console_script(
    tmp_path: Path,
) -> None:
    """The driver found no module of the current folder (Ray's workers get its sys.path)."""
    root = Path(__file__).resolve().parents[2]
    shutil.copy(root / "examples" / "own_task.py", tmp_path)
    (tmp_path / "s.toml").write_text(
        'name = "own"\n[base]\nenv = "own_task:Line-v0"\nmethod = "ddpg+adr"\nseeds = [0]\n'
        "episodes = 2\n[base.ddpg]\nlearning_starts = 20\n"
    )
    script = Path(sys.executable).parent / "adrctl"
    done = subprocess.run(
        [str(script), "sweep", "s.toml", "--out", "sw", "--no-plot"],
        cwd=tmp_path,
        env={k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "RAY_ADDRESS")},
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    (log,) = find_runs(tmp_path / "sw" / "runs" / "base")
    assert len(log.returns) == 2 and log.max_violation.max() <= 1e-12


def test_an_empty_out_is_refused_not_taken_for_the_current_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from adrctl.cli import main

    (tmp_path / "sweep.toml").write_text(SWEEP.format(episodes=2))
    monkeypatch.chdir(tmp_path)
    assert main(["sweep", "sweep.toml", "--out", ""]) == 2
    assert "--out: expected a folder, got an empty path ''" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sweep.toml"]  # nothing written


def test_a_sweep_folder_in_use_needs_resume_in_the_command_lines_words(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], ray_address: str
) -> None:
    from adrctl.cli import main

    (tmp_path / "sweep.toml").write_text(SWEEP.format(episodes=2))
    (tmp_path / "out" / "tune" / "tiny").mkdir(parents=True)  # what an earlier sweep leaves
    assert main(["sweep", str(tmp_path / "sweep.toml"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "already holds a sweep; pass --resume to" in err


def test_resume_over_a_damaged_checkpoint_fails_naming_it_before_ray_starts(
    tmp_path: Path,
) -> None:
    """Before, the trial failed inside Ray and the error line was Ray's wrapper text."""
    (tmp_path / "sweep.toml").write_text(SWEEP.format(episodes=3))
    sweep = load_sweep(tmp_path / "sweep.toml")
    out = tmp_path / "out"
    overrides = {"ddpg.actor_lr": 0.01}
    spec = sweep.base.replace(**overrides, seeds=[0])
    d = run_spec(spec, 0, out / "runs" / config_tag(overrides), progress=False)
    ckpt = d / "checkpoint.pt"
    ckpt.write_bytes(ckpt.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match=re.escape(str(ckpt))):
        run_sweep(sweep, out, resume=True, plot=False)
    assert not (out / "tune").exists()  # Tune never started


def test_a_failed_trials_line_is_its_own_error_without_rays_wrapper() -> None:
    from ray.exceptions import RayTaskError
    from ray.tune import Result

    from adrctl.rl.sweep import _error_line

    cause = CheckpointError("/runs/seed0/checkpoint.pt: truncated or padded")
    error = RayTaskError("ImplicitFunc.train", "Traceback (most recent call last):\n  ...", cause)
    assert "\x1b[" in str(error)  # Ray's own text: colour codes, the remote function, a PID
    result = Result(
        metrics={"config": {"overrides": {}, "seed": 0}}, checkpoint=None, error=error, path="/x"
    )
    assert _error_line(result) == (
        "{} seed 0: CheckpointError: /runs/seed0/checkpoint.pt: truncated or padded"
    )


def test_the_summary_of_an_interrupted_sweep_marks_its_partial_configs(tmp_path: Path) -> None:
    """A run stopped mid-way and a seed that never ran make their config incomplete."""
    from adrctl.rl.sweep import summarize_sweep, sweep_markdown

    spec = RunSpec(episodes=4, seeds=[0], ddpg=RunSpec().ddpg)
    run_spec(spec, 0, tmp_path / "runs" / "base", progress=False)

    class StopError(Exception):
        pass

    def stop_after_two(episode: int, stats: object) -> None:
        if episode == 1:
            raise StopError

    with pytest.raises(StopError):
        run_spec(spec, 1, tmp_path / "runs" / "base", progress=False, on_episode=stop_after_two)
    (config,) = summarize_sweep(tmp_path)
    assert config.seeds == (0, 1) and not config.complete  # seed 1 logged 2 of 4
    assert "| base (incomplete) | 2 |" in sweep_markdown([config])
    run_spec(spec, 1, tmp_path / "runs" / "base", resume=True, progress=False)
    (config,) = summarize_sweep(tmp_path)
    assert config.complete and "| base | 2 |" in sweep_markdown([config])
    (config,) = summarize_sweep(tmp_path, seeds=[0, 1, 2])  # seed 2 never ran
    assert not config.complete


def test_sweep_files_name_unknown_keys_and_fields() -> None:
    base = RunSpec(episodes=3)
    with pytest.raises(ConfigError, match=r"ddpg\.nope"):
        SweepSpec(base=base, grid={"ddpg.nope": [1, 2]})
    with pytest.raises(ConfigError, match="unknown key 'learning_rate'"):
        SweepSpec(base=base, grid={"learning_rate": [1, 2]})
    with pytest.raises(ConfigError, match=r"sample\.ddpg\.tau"):
        SweepSpec(base=base, sample={"ddpg.tau": {"gaussian": [0, 1]}})


def test_a_bad_grid_value_is_refused_before_ray_starts(tmp_path: Path) -> None:
    sweep = SweepSpec(base=RunSpec(episodes=2), grid={"method": ["ddpg", "ddpg+nope"]})
    with pytest.raises(ConfigError, match="ddpg\\+nope"):
        check_grid(sweep)
    sweep = SweepSpec(base=RunSpec(method="ddpg+adr"), grid={"safety.lookahed": [True]})
    with pytest.raises(ConfigError, match="lookahed"):
        check_grid(sweep)


def test_without_ray_the_command_says_how_to_install_it_in_one_line(tmp_path: Path) -> None:
    (tmp_path / "sweep.toml").write_text(SWEEP.format(episodes=2))
    code = textwrap.dedent(
        f"""
        import sys
        sys.modules["ray"] = None  # as if the extra were not installed
        from adrctl.cli import main
        sys.exit(main(["sweep", {str(tmp_path / "sweep.toml")!r}, "--out", {str(tmp_path)!r}]))
        """
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"adrctl sweep: {INSTALL_HINT}"
    assert 'pip install "adrctl[sweep]"' in proc.stderr


def test_summary_json_lists_each_config_with_its_seeds(tmp_path: Path) -> None:
    """summary.json is what examples and scripts read; it mirrors the table."""
    out = tmp_path / "out"
    spec = RunSpec(episodes=3, seeds=[0], ddpg=RunSpec().ddpg)
    for seed in (0, 1):
        run_spec(spec, seed, out / "runs" / "base", progress=False)
    from adrctl.rl.sweep import summarize_sweep

    (config,) = summarize_sweep(out)
    assert (config.tag, config.seeds, config.overrides) == ("base", (0, 1), {})
    assert json.loads(json.dumps(config.final_return)) == list(config.final_return)


def test_sampled_fields_are_drawn_once_per_sample_and_shared_by_its_seeds(
    tmp_path: Path, ray_address: str
) -> None:
    """A sampled field is one value per draw, run by every seed: each config of the summary
    has all the seeds (Tune's own sampling would draw per trial, i.e. per seed)."""
    text = SWEEP.format(episodes=3).replace('[grid]\n"ddpg.actor_lr" = [1e-2, 1e-3]\n', "")
    text = text.replace('name = "tiny"', 'name = "sampled"\nnum_samples = 2\nsample_seed = 7')
    (tmp_path / "sweep.toml").write_text(
        text + '[sample]\n"ddpg.tau" = { loguniform = [0.001, 0.05] }\n'
    )
    sweep = load_sweep(tmp_path / "sweep.toml")
    draws = draw_samples(sweep)
    assert draws == draw_samples(sweep)  # the same configs on every run (and resume)
    assert len({d["ddpg.tau"] for d in draws}) == 2
    result = run_sweep(sweep, tmp_path / "out", plot=False)
    assert result.complete
    assert sorted(c.overrides["ddpg.tau"] for c in result.configs) == sorted(
        d["ddpg.tau"] for d in draws
    )
    assert all(c.seeds == (0, 1) for c in result.configs)


def test_draws_follow_their_distributions_and_bad_bounds_are_refused() -> None:
    base = RunSpec(episodes=3)
    sample = {
        "ddpg.tau": {"loguniform": [1e-3, 1e-1]},
        "ddpg.gamma": {"uniform": [0.9, 0.99]},
        "ddpg.batch_size": {"randint": [8, 10]},
        "method": {"choice": ["ddpg", "ddpg+adr"]},
    }
    draws = draw_samples(SweepSpec(base=base, sample=sample, num_samples=200, sample_seed=1))
    assert len(draws) == 200
    assert all(1e-3 <= d["ddpg.tau"] < 1e-1 and 0.9 <= d["ddpg.gamma"] < 0.99 for d in draws)
    assert {d["ddpg.batch_size"] for d in draws} == {8, 9}  # high excluded, as Tune's
    assert {d["method"] for d in draws} == {"ddpg", "ddpg+adr"}
    taus = sorted(d["ddpg.tau"] for d in draws)  # uniform in the logarithm: median near 1e-2
    assert 5e-3 < taus[100] < 2e-2
    grid = SweepSpec(base=base, grid={"ddpg.actor_lr": [1e-2, 1e-3]}, sample=sample, num_samples=3)
    assert len(configs(grid)) == 6
    for bad, message in (
        ({"loguniform": [0.0, 1.0]}, "loguniform expects 0 < low < high"),
        ({"uniform": [1.0, 0.5]}, "uniform expects low < high"),
        ({"randint": [1.5, 3]}, "randint expects integers low < high"),
    ):
        with pytest.raises(ConfigError, match=rf"sample\.ddpg\.tau: {message}"):
            SweepSpec(base=base, sample={"ddpg.tau": bad})
    with pytest.raises(ConfigError, match="num_samples: 3 draws need \\[sample\\] fields"):
        SweepSpec(base=base, num_samples=3)


def test_a_config_that_never_updates_warns_in_the_driver_before_the_sweep() -> None:
    sweep = SweepSpec(base=RunSpec(episodes=5), grid={"ddpg.actor_lr": [1e-2]})
    with pytest.warns(NoUpdatesWarning, match="zero gradient updates"):
        check_grid(sweep)


@pytest.mark.parametrize(
    ("argv", "cpus_per_trial", "message"),
    [
        (["--num-cpus", "0"], 1, "--num-cpus: expected an integer >= 1, got 0"),
        (["--num-cpus", "-1"], 1, "--num-cpus: expected an integer >= 1, got -1"),
        ([], 4, "cpus_per_trial: 4 CPUs per trial, but the local Ray has 2 (--num-cpus)"),
        (["--address", "foo"], 1, "--address: expected auto, ray://host:port or host:port"),
    ],
)
def test_ray_settings_under_which_no_trial_could_start_exit_2_before_ray_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv, cpus_per_trial, message
) -> None:
    from adrctl.cli import main

    text = SWEEP.format(episodes=2).replace('name = "tiny"', f"cpus_per_trial = {cpus_per_trial}")
    (tmp_path / "sweep.toml").write_text(text)
    assert main(["sweep", str(tmp_path / "sweep.toml"), "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "o").exists()  # refused before the sweep folder or Ray


def test_resume_of_a_folder_without_a_sweep_warns_and_starts_it(
    tmp_path: Path, ray_address: str
) -> None:
    (tmp_path / "sweep.toml").write_text(
        SWEEP.format(episodes=2).replace('[grid]\n"ddpg.actor_lr" = [1e-2, 1e-3]\n', "")
    )
    with pytest.warns(UserWarning, match="--resume: no sweep to restore in .*; starting it"):
        result = run_sweep(
            load_sweep(tmp_path / "sweep.toml"), tmp_path / "o", resume=True, plot=False
        )
    assert result.complete


def test_config_folders_keep_sampled_floats_apart_and_typed_ones_short() -> None:
    assert config_tag({"ddpg.actor_lr": 1e-3}) == "ddpg.actor_lr=0.001"
    close = [config_tag({"ddpg.tau": v}) for v in (0.0123451, 0.0123454)]
    assert close == ["ddpg.tau=0.0123451", "ddpg.tau=0.0123454"]  # 4 digits would merge them


def test_a_run_that_failed_before_its_first_episode_leaves_its_config_incomplete(
    tmp_path: Path,
) -> None:
    """Before, its header-only progress.csv made the summary raise "no episodes logged", which
    hid the trial's own error and wrote no summary at all."""
    import gymnasium as gym

    from adrctl.rl.envs.keep_straight import KeepStraightEnv
    from adrctl.rl.sweep import summarize_sweep, sweep_markdown

    class FailsForSeed1(KeepStraightEnv):  # type: ignore[misc]
        def reset(self, *, seed: int | None = None, options: object = None) -> object:
            if seed is not None:
                self.first_seed = seed
            return super().reset(seed=seed, options=options)

        def step(self, action: object) -> object:
            if getattr(self, "first_seed", None) == 1:
                raise ValueError("a bug in the user's step")
            return super().step(action)

    gym.register("FailsForSeed1-v0", entry_point=FailsForSeed1, max_episode_steps=26)
    try:
        spec = RunSpec(env="FailsForSeed1-v0", method="ddpg", episodes=2, seeds=[0])
        run_spec(spec, 0, tmp_path / "runs" / "base", progress=False)
        with pytest.raises(ValueError, match="a bug in the user's step"):
            run_spec(spec, 1, tmp_path / "runs" / "base", progress=False)
    finally:
        gym.registry.pop("FailsForSeed1-v0")
    (config,) = summarize_sweep(tmp_path, seeds=[0, 1])
    assert config.seeds == (0,) and not config.complete
    assert "| base (incomplete) | 1 |" in sweep_markdown([config])


def _sweep_file(tmp_path: Path, grid: str, extra: str = "") -> SweepSpec:
    text = SWEEP.format(episodes=2).replace('"ddpg.actor_lr" = [1e-2, 1e-3]\n', grid + "\n")
    (tmp_path / "s.toml").write_text(extra + text)
    return load_sweep(tmp_path / "s.toml")


@pytest.mark.parametrize(
    ("grid", "pattern"),
    [
        (
            '"ddpg.actor_lr" = [1e-3, 1e-3]',
            r"grid\.ddpg\.actor_lr: the value 0\.001 is given twice",
        ),
        (
            '"ddpg.batch_size" = [32, 32.0]',
            r"grid\.ddpg\.batch_size: the value 32\.0 is given twice",
        ),
        ('"seeds" = [[0], [1]]', r"grid\.seeds: seeds come from base\.seeds"),
    ],
)
def test_a_grid_value_given_twice_is_refused_naming_it(tmp_path: Path, grid, pattern) -> None:
    """Two equal configs shared one run folder: one trial failed on the other's lock, and
    the sweep could never finish."""
    with pytest.raises(ConfigError, match=pattern):
        _sweep_file(tmp_path, grid)


def test_sampled_seeds_and_tiny_cpu_shares_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"sample\.seeds: seeds come from base\.seeds"):
        _sweep_file(tmp_path, "[sample]\nseeds = { choice = [[0], [1]] }")
    with pytest.raises(ConfigError, match=r"cpus_per_trial: expected .*0\.01"):
        _sweep_file(tmp_path, "", extra="cpus_per_trial = 0.00001\n")


def test_repeated_draws_are_one_config_and_the_trial_count_says_so(tmp_path: Path) -> None:
    from adrctl.rl.sweep import _trial_count

    text = SWEEP.format(episodes=2).replace(
        '[grid]\n"ddpg.actor_lr" = [1e-2, 1e-3]\n',
        '[sample]\n"ddpg.batch_size" = { choice = [16, 32] }\n',
    )
    (tmp_path / "c.toml").write_text("num_samples = 6\n" + text)
    sweep = load_sweep(tmp_path / "c.toml")
    draws = [d["ddpg.batch_size"] for d in draw_samples(sweep)]
    assert len(draws) == 6 and set(draws) == {16, 32}  # repeats among the draws
    assert sorted(c["ddpg.batch_size"] for c in configs(sweep)) == [16, 32]
    assert _trial_count(sweep) == 2 * 2  # configs x seeds


def test_configs_whose_folder_names_coincide_are_refused_naming_both(tmp_path: Path) -> None:
    from adrctl.rl.sweep import check_tags

    sweep = _sweep_file(tmp_path, '"env_options.label" = ["north east", "northeast"]')
    with pytest.raises(ConfigError, match=r"would share the folder runs/env_options\.label="):
        check_tags(sweep)


def test_grid_keys_of_a_table_the_method_does_not_use_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"grid\.sb3\.learning_rate: the method\(s\) ddpg do "
                       r"not use the \[sb3\] options"):  # fmt: skip
        _sweep_file(tmp_path, '"sb3.learning_rate" = [1e-3, 1e-4]')
    sweep = _sweep_file(tmp_path, '"method" = ["ddpg", "sb3-td3"]\n"sb3.learning_rate" = [1e-3]')
    assert len(configs(sweep)) == 2  # one of the methods reads it


def test_a_folder_holds_one_sweep_another_or_an_edited_one_is_refused(tmp_path: Path) -> None:
    """A second sweep (or the same file edited) in one --out mixed its runs into the first's
    summary ("3 of 2 runs finished") and never completed."""
    from adrctl.rl.sweep import _check_manifest, check_tags

    out = tmp_path / "out"
    out.mkdir()
    first = _sweep_file(tmp_path, '"ddpg.actor_lr" = [1e-2, 1e-3]')
    _check_manifest(first, out, check_tags(first), resume=False)
    assert json.loads((out / "sweep.json").read_text())["name"] == "tiny"
    _check_manifest(first, out, check_tags(first), resume=True)  # the same sweep resumes
    with pytest.raises(FileExistsError, match="already holds this sweep"):
        _check_manifest(first, out, check_tags(first), resume=False)
    edited = _sweep_file(tmp_path, '"ddpg.actor_lr" = [1e-2, 1e-4]')
    want = r"holds another sweep \(configs: 1 not in it \(ddpg\.actor_lr=0\.0001\), 1 only in it"
    with pytest.raises(ConfigError, match=want + r" \(ddpg\.actor_lr=0\.001\)\)"):
        _check_manifest(edited, out, check_tags(edited), resume=True)
    renamed = _sweep_file(tmp_path, '"ddpg.actor_lr" = [1e-2, 1e-3]')
    renamed = dataclasses.replace(renamed, name="other")
    with pytest.raises(ConfigError, match=r"name: 'tiny' there, 'other' here"):
        _check_manifest(renamed, out, check_tags(renamed), resume=False)
    bare = tmp_path / "bare"  # no record (an older sweep): foreign config folders refused
    (bare / "runs" / "ddpg.actor_lr=0.5").mkdir(parents=True)
    with pytest.raises(ConfigError, match=r"holds runs of configs this sweep does not have "
                       r"\(ddpg\.actor_lr=0\.5\)"):  # fmt: skip
        _check_manifest(first, bare, check_tags(first), resume=True)


def test_sigterm_stops_the_sweep_with_143_and_a_summary_and_json_stays_json(
    tmp_path: Path, ray_address: str
) -> None:
    """SIGTERM exited 15 with Ray's crash dump; now Tune stops, the summary is written and the
    exit status is 143. Tune's own lines never reach stdout, so `--json` parses."""
    (tmp_path / "sweep.toml").write_text(SWEEP.format(episodes=30))
    out = tmp_path / "out"
    cmd = [
        sys.executable, "-m", "adrctl.cli", "sweep", str(tmp_path / "sweep.toml"),
        "--out", str(out), "--address", ray_address, "--no-plot",
    ]  # fmt: skip
    status, err = _signal_midway(cmd, out, signal.SIGTERM)
    assert status == 143, err
    assert "SIGTERM received" not in err
    assert "Incomplete sweep" in (out / "summary.md").read_text()
    _wait_until_quiet(out)
    done = subprocess.run([*cmd, "--resume", "--json"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr

    def refuse(name: str) -> None:
        raise ValueError(name)

    rows = json.loads(done.stdout, parse_constant=refuse)
    assert len(rows) == 2 and all(r["complete"] for r in rows)
