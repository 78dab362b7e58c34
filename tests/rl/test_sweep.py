"""Sweeps on a local Ray: a tiny grid x seeds, and a sweep killed and resumed to the same runs."""

from __future__ import annotations

import csv
import json
import os
import signal
import statistics
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from adrctl.errors import ConfigError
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
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            logged = [len(_rows(p)) for p in out.glob("runs/*/*/*/seed*/progress.csv")]
            if any(n >= 5 for n in logged):
                break
            time.sleep(0.2)
        assert proc.poll() is None, "the sweep ended before it could be interrupted"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
        if proc.stderr is not None:
            proc.stderr.close()
    _wait_until_quiet(out)  # the killed driver's trials stop with it
    unfinished = [p for p in out.glob("runs/*/*/*/seed*/progress.csv") if len(_rows(p)) < episodes]
    assert unfinished, "every run had finished before the kill"
    sweep = load_sweep(tmp_path / "sweep.toml")
    result = run_sweep(sweep, out, resume=True, plot=False)
    assert result.complete
    assert _sweep_rows(out) == _direct(sweep, tmp_path / "direct")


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
