"""Run specs and the method registry: config files, your own env in every worker, SB3 methods."""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import adrctl.rl  # noqa: F401  (registers the environments)
from adrctl.cli import main
from adrctl.errors import ConfigError
from adrctl.rl.checkpoint import read_checkpoint
from adrctl.rl.ddpg import DDPGConfig
from adrctl.rl.experiment import RunSpec, run_spec, run_specs
from adrctl.rl.methods import METHODS, NoUpdatesWarning, make_env, safety_options
from adrctl.rl.runs import CSV_COLUMNS, find_runs, run_dir
from adrctl.rl.spec import load_spec

ROOT = Path(__file__).resolve().parents[2]
FAST = {"batch_size": 32, "learning_starts": 52, "update_every": 5, "buffer_size": 5000}

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture
def own_task(monkeypatch: pytest.MonkeyPatch):
    """The README's own env (examples/own_task.py) importable here and in spawned workers."""
    monkeypatch.syspath_prepend(str(ROOT / "examples"))
    import own_task

    return own_task


def _rows(directory: Path) -> list[tuple[str, ...]]:
    keep = [c for c in CSV_COLUMNS if c != "wall_time"]
    with open(directory / "progress.csv", newline="") as f:
        return [tuple(r[c] for c in keep) for r in csv.DictReader(f)]


# ----------------------------------------------------------------------- config files


def test_train_config_file_runs_and_config_json_is_the_resolved_spec(tmp_path: Path) -> None:
    (tmp_path / "run.toml").write_text(
        'env = "keep-straight"\nmethod = "ddpg+adr"\nseeds = "0-1"\nepisodes = 3\n'
        "[ddpg]\nbatch_size = 32\nlearning_starts = 52\n"
    )
    out = tmp_path / "runs"
    argv = ["train", "--config", str(tmp_path / "run.toml"), "--out", str(out), "--workers", "1"]
    assert main([*argv, "--no-progress", "--episodes", "4"]) == 0  # the command line wins
    spec = load_spec(tmp_path / "run.toml", episodes=4)
    for seed in (0, 1):
        meta = json.loads(
            (run_dir(out, "keep-straight", "ddpg+adr", seed) / "config.json").read_text()
        )
        assert meta["spec"] == spec.replace(seeds=[seed]).to_dict()
        assert RunSpec.from_dict(meta["spec"]) == spec.replace(seeds=[seed])
        assert meta["spec"]["ddpg"]["batch_size"] == 32 and meta["spec"]["episodes"] == 4
    assert sorted((log.seed, len(log.returns)) for log in find_runs(out)) == [(0, 4), (1, 4)]


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("epsiodes = 3", "'epsiodes'"),
        ("[ddpg]\nlr = 0.1", "'ddpg.lr'"),
        ('method = "ddpg"\n[safetyy]\nlookahead = false', "'safetyy'"),
    ],
)
def test_unknown_keys_raise_config_error_naming_the_key(tmp_path: Path, text, key) -> None:
    (tmp_path / "run.toml").write_text(text + "\n")
    with pytest.raises(ConfigError, match=key):
        load_spec(tmp_path / "run.toml")


def test_unknown_wrapper_option_is_refused_before_anything_runs(tmp_path: Path, capsys) -> None:
    spec = RunSpec(method="ddpg+adr", episodes=2, safety={"lookahed": False})
    with pytest.raises(ConfigError, match="lookahed"):
        run_specs(spec, tmp_path, workers=1, progress=False)
    argv = ["train", "--env", "keep-straight", "--method", "ddpg+adr", "--episodes", "2"]
    assert main([*argv, "--safety-option", "lookahed=false", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "lookahed" in err and len(err.strip().splitlines()) == 1
    assert not any(tmp_path.iterdir())


def test_adr_onestep_is_the_wrapper_without_lookahead_and_options_override_it() -> None:
    onestep = RunSpec(env="intermediate-station", method="ddpg+adr-onestep")
    assert safety_options(onestep) == {"lookahead": False}
    assert safety_options(onestep.replace(**{"safety.lookahead": True})) == {"lookahead": True}
    for spec, expected in ((onestep, False), (onestep.replace(method="ddpg+adr"), True)):
        env = make_env(spec)
        env.reset(seed=0)
        env.step(env.action_space.sample())
        assert env.layer.lookahead is expected
        env.close()


# ------------------------------------------------------------------ warm-up, updates


@pytest.mark.parametrize(
    ("warmup", "every", "buffer", "transitions"),
    [(52, 5, 5000, 260), (1, 1, 10, 7), (50, 7, 50, 500), (26624, 100, 10**6, 7800), (5, 5, 5, 5)],
)
def test_expected_updates_counts_what_the_update_rule_does(warmup, every, buffer, transitions):
    config = DDPGConfig(learning_starts=warmup, update_every=every, buffer_size=buffer)
    brute = sum(1 for t in range(1, transitions + 1) if min(t, buffer) >= warmup and t % every == 0)
    assert config.expected_updates(transitions) == brute


def test_expected_updates_match_the_agent_after_a_run(tmp_path: Path) -> None:
    spec = RunSpec(episodes=6, ddpg=DDPGConfig(**FAST))
    d = run_spec(spec, 0, tmp_path, progress=False)
    agent = read_checkpoint(d / "checkpoint.pt").learner["agent"]
    assert agent["updates"] == spec.ddpg.expected_updates(6 * 26) > 0


def test_a_run_without_updates_warns_before_its_first_episode(tmp_path: Path) -> None:
    """The paper's warm-up (26 624 transitions) outlasts a 300-episode run: say so first."""
    spec = RunSpec(episodes=300)
    assert spec.ddpg.expected_updates(300 * 26) == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error", NoUpdatesWarning)
        with pytest.raises(NoUpdatesWarning, match="zero gradient updates"):
            run_spec(spec, 0, tmp_path, progress=False)
    assert _rows(run_dir(tmp_path, "keep-straight", "ddpg", 0)) == []  # nothing ran


# ------------------------------------------------------------- your own env, workers


def test_module_env_ids_and_run_time_registrations_work_in_every_worker(
    tmp_path: Path, own_task
) -> None:
    """Issue 12: spawned workers lost run-time registrations and said "not registered"."""
    gym.register("AdHocLine-v0", entry_point=own_task.LineEnv, max_episode_steps=20)
    try:
        specs = [
            RunSpec(env="own_task:Line-v0", method="ddpg+adr", seeds=[0, 1], episodes=3),
            RunSpec(env="AdHocLine-v0", method="ddpg+adr", seeds=[0], episodes=3),
        ]
        assert len(run_specs(specs, tmp_path, workers=2, progress=False)) == 3
    finally:
        gym.registry.pop("AdHocLine-v0")
    logs = find_runs(tmp_path)
    assert sorted(log.task for log in logs) == ["AdHocLine-v0", *["own_task:Line-v0"] * 2]
    for log in logs:
        assert len(log.returns) == 3 and log.max_violation.max() <= 1e-12


def test_import_option_registers_a_plain_id_in_every_worker(tmp_path: Path, own_task) -> None:
    argv = ["train", "--import", "own_task", "--env", "Line-v0", "--method", "ddpg,ddpg+adr"]
    argv += ["--seeds", "0-1", "--episodes", "2", "--out", str(tmp_path), "--no-progress"]
    assert main(argv) == 0
    assert len(find_runs(tmp_path)) == 4


def test_the_console_script_finds_a_module_of_the_current_folder(tmp_path: Path) -> None:
    """The README's `adrctl train --env own_task:Line-v0` from own_task.py's folder: a console
    script has its own folder on sys.path, not the current one (it said "No module named")."""
    shutil.copy(ROOT / "examples" / "own_task.py", tmp_path)
    script = Path(sys.executable).parent / "adrctl"
    argv = [str(script), "train", "--env", "own_task:Line-v0", "--method", "ddpg+adr"]
    argv += ["--seeds", "0-1", "--episodes", "2", "--workers", "2", "--no-progress"]
    argv += ["--set", "ddpg.learning_starts=20", "--out", "runs"]
    done = subprocess.run(
        argv,
        cwd=tmp_path,
        env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"},
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    logs = find_runs(tmp_path / "runs")
    assert len(logs) == 2 and all(log.max_violation.max() <= 1e-12 for log in logs)


@pytest.mark.parametrize(
    ("source", "pattern"),
    [
        ("def broken(:\n", r"imports: importing 'broken_mod' raised SyntaxError: .*broken_mod\.py"),
        (
            "\n\nraise RuntimeError('boom')\n",
            r"imports: importing 'broken_mod' raised RuntimeError: boom \(at .*broken_mod\.py:3\)",
        ),
        (  # a script's exit at import ended the command with status 0 and nothing run
            "import sys\nsys.exit(0)\n",
            r"imports: importing 'broken_mod' raised SystemExit: 0 \(at .*broken_mod\.py:2\)",
        ),
    ],
)
def test_an_error_inside_a_users_module_names_it_and_its_place(
    source: str, pattern: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A SyntaxError was a traceback (exit 1), a RuntimeError did not say which module."""
    (tmp_path / "broken_mod.py").write_text(source)
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ConfigError, match=pattern):
        run_specs(RunSpec(env="broken_mod:Env-v0"), tmp_path / "runs", progress=False)
    with pytest.raises(ConfigError, match=r"expected a module name such as 'own_task'.*'\./x'"):
        run_specs(RunSpec(env="./x:Env-v0"), tmp_path / "runs", progress=False)


def test_an_unknown_env_names_the_fixes(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="--import MODULE"):
        run_specs(RunSpec(env="NoSuchEnv-v3"), tmp_path, progress=False)
    with pytest.raises(ConfigError, match="no_such_module"):
        run_specs(RunSpec(env="no_such_module:Env-v0"), tmp_path, progress=False)


# ---------------------------------------------------------------- Stable-Baselines3


def test_sb3_runs_leave_no_logger_folder_per_episode(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SB3's default logger made an empty SB3-<date> folder in the temp dir at every learn()."""
    import tempfile

    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    sb3 = {"learning_starts": 52, "batch_size": 32, "policy_kwargs": {"net_arch": [16]}}
    spec = RunSpec(method="sb3-td3+adr", episodes=4, checkpoint_every=2, sb3=sb3)
    run_spec(spec, 0, tmp_path / "runs", progress=False)
    more = spec.replace(episodes=6)  # resumed from the checkpoint: a loaded model
    run_spec(more, 0, tmp_path / "runs", resume=True, progress=False)
    assert len(find_runs(tmp_path / "runs")[0].returns) == 6
    assert sorted(p.name for p in scratch.iterdir() if p.name.startswith("SB3-")) == []


@pytest.mark.parametrize("method", ["sb3-sac+adr", "sb3-td3"])
def test_sb3_methods_write_the_run_layout_and_resume_exactly(tmp_path: Path, method) -> None:
    sb3 = {"learning_starts": 52, "batch_size": 32, "policy_kwargs": {"net_arch": [32, 32]}}
    spec = RunSpec(method=method, episodes=6, checkpoint_every=2, sb3=sb3)
    whole = run_spec(spec, 0, tmp_path / "whole", progress=False)
    run_spec(spec.replace(episodes=3), 0, tmp_path / "part", progress=False)
    resumed = run_spec(spec, 0, tmp_path / "part", resume=True, progress=False)
    assert len(_rows(resumed)) == 6 and _rows(resumed) == _rows(whole)
    files = sorted(p.name for p in resumed.iterdir())
    assert files == [
        "checkpoint.pt",
        "config.json",
        "progress.csv",
        "run.lock",
        "sb3-buffer-6.pkl",
        "sb3-model-6.zip",
    ]
    violations = np.array([float(r[2]) for r in _rows(resumed)])
    if method.endswith("+adr"):
        assert violations.max() <= 1e-12


def test_sb3_options_the_runner_sets_are_refused() -> None:
    env = make_env(RunSpec(method="sb3-sac"))
    from adrctl.rl.methods import SB3Learner

    with pytest.raises(ConfigError, match="train_freq"):
        SB3Learner(RunSpec(method="sb3-sac", sb3={"train_freq": 4}), env, 0, "sb3-sac")
    with pytest.raises(ConfigError, match="learning_rat"):
        SB3Learner(RunSpec(method="sb3-sac", sb3={"learning_rat": 1e-3}), env, 0, "sb3-sac")
    env.close()


@pytest.mark.parametrize(("bounds", "half"), [(None, 0.5), ((-2.0, 3.0), 2.5)])
def test_sb3_td3_explores_with_sigma_times_the_half_width(bounds, half) -> None:
    # SB3 adds the noise in its scaled space [-1, 1]: sigma * half there gave sigma * half^2
    # in the env's units (0.025 on Box(0, 1), 0.625 on Box(-2, 3), against 0.05 and 0.25)
    from adrctl.rl.methods import make_learner

    opts = {} if bounds is None else {"action_bounds": bounds}
    sb3 = {"learning_starts": 0, "gradient_steps": 0, "action_noise": 0.1}
    spec = RunSpec(env="keep-straight", method="sb3-td3", episodes=1, env_options=opts, sb3=sb3)
    env = make_env(spec)
    learner = make_learner(spec, env, 0)
    executed: list[np.ndarray] = []
    step = env.step

    def recording(a):
        executed.append(np.array(a, dtype=float))
        return step(a)

    env.step = recording  # type: ignore[method-assign]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(4):
            learner.episode(0 if not executed else None)
    buffer = learner.model.replay_buffer
    n = buffer.pos
    deterministic = learner.model.predict(buffer.observations[:n, 0], deterministic=True)[0]
    noise = np.array(executed[:n]) - deterministic
    low, high = env.action_space.low, env.action_space.high
    inside = (np.array(executed[:n]) > low + 1e-6) & (np.array(executed[:n]) < high - 1e-6)
    std = noise[inside].std()  # away from the bounds, where SB3 clips
    assert 0.85 * 0.1 * half <= std <= 1.15 * 0.1 * half
    env.close()


@pytest.mark.parametrize("method", ["sb3-td3", "sb3-sac"])
@pytest.mark.parametrize("sigma", [-1.0, float("nan"), float("inf"), "0.1", True])
def test_a_bad_sb3_action_noise_is_a_config_error_for_td3_and_sac(method, sigma) -> None:
    """SAC passed any value to SB3 (an AttributeError inside the run); TD3 took -1, NaN and
    inf (numpy's error, a NaN action, every action at a bound)."""
    from adrctl.rl.methods import make_learner

    spec = RunSpec(env="keep-straight", method=method, episodes=1, sb3={"action_noise": sigma})
    env = make_env(spec)
    with pytest.raises(ConfigError, match=r"sb3.action_noise: expected a finite number σ >= 0"):
        make_learner(spec, env, 0)
    env.close()


def test_sac_takes_a_number_as_its_action_noise_and_none_by_default() -> None:
    from stable_baselines3.common.noise import NormalActionNoise

    from adrctl.rl.methods import make_learner

    for sb3, want in (({}, None), ({"action_noise": 0.2}, 0.2)):
        spec = RunSpec(env="keep-straight", method="sb3-sac", episodes=1, sb3=sb3)
        env = make_env(spec)
        noise = make_learner(spec, env, 0).model.action_noise
        if want is None:
            assert noise is None
        else:
            assert isinstance(noise, NormalActionNoise)
            np.testing.assert_array_equal(noise._sigma, np.full(5, want))
        env.close()


def test_the_registry_holds_the_methods_of_issue_12() -> None:
    assert set(METHODS) >= {
        "ddpg",
        "ddpg+adr",
        "ddpg+adr-onestep",
        "ddpg+shaping",
        "sb3-td3",
        "sb3-td3+adr",
        "sb3-sac",
        "sb3-sac+adr",
    }


def test_the_readme_shows_the_example_env_and_sweep_file() -> None:
    """README "Your own task" is examples/own_task.py: the env code and the sweep file."""
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## Your own task", 1)[1].split("\n## ", 1)[0]
    example = (ROOT / "examples" / "own_task.py").read_text()
    env_code = example[example.index("HORIZON, GOAL =") : example.index('SWEEP = """')].strip()
    assert env_code in section
    sweep = example.split('SWEEP = """\\\n', 1)[1].split('"""', 1)[0]
    assert sweep.replace("{episodes}", "300") in section


def test_shaping_potential_from_the_spec_is_loaded_by_name(tmp_path: Path, monkeypatch) -> None:
    (tmp_path / "my_potential.py").write_text(
        "def phi(x):\n    return -float(x[0] ** 2 + x[1] ** 2)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    spec = RunSpec(method="ddpg+shaping", shaping={"potential": "my_potential:phi"})
    env = make_env(spec)
    env.reset(seed=0)
    total = 0.0
    for _ in range(26):
        _, _, _, _, info = env.step(env.action_space.sample())
        total += info["shaping_reward"]
    x = env.unwrapped.state
    assert total == pytest.approx(-(x[0] ** 2 + x[1] ** 2), rel=1e-12)  # telescopes to φ(s_T)
    env.close()
    with pytest.raises(ConfigError, match="my_potential:nope"):
        make_env(spec.replace(**{"shaping.potential": "my_potential:nope"}))


@pytest.mark.parametrize(
    ("text", "argv", "missing"),
    [
        ("episodes = 2", [], "env, method"),
        ('env = "keep-straight"', [], "method, episodes"),
        ('task = "keep-straight"\nmethod = "ddpg"', [], "episodes"),
        ("episodes = 2", ["--env", "keep-straight"], "method"),
    ],
)
def test_a_config_file_without_env_method_or_episodes_is_refused_unless_given(
    tmp_path: Path, capsys, text, argv, missing
) -> None:
    """The command line needs --env, --method and --episodes; a config file that lacks one of
    them (and a command line that does not give it) used to run the default silently."""
    (tmp_path / "run.toml").write_text(text + "\n")
    out = tmp_path / "runs"
    cmd = ["train", "--config", str(tmp_path / "run.toml"), "--out", str(out), *argv]
    assert main([*cmd, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"run.toml: expected {missing} in the file" in err
    assert not out.exists()


def test_a_spec_files_seeds_are_checked_as_the_command_lines():
    # seeds = [1.5] ran seed 1; 2**40 passed while --seeds 4294967296 is refused
    base = dict(env="keep-straight", method="ddpg", episodes=3)
    cases = [([1.5], "expected a list of integers"), ([True], "expected a list of"),
             ([2**40], "expected seeds <= 4294967295"), ([0, 0], "expected distinct")]  # fmt: skip
    for seeds, want in cases:
        with pytest.raises(ConfigError, match="seeds: " + want):
            RunSpec(**base, seeds=seeds)
    assert RunSpec(**base, seeds=range(3)).seeds == (0, 1, 2)
    assert RunSpec(**base, seeds=np.arange(2)).seeds == (0, 1)


def test_a_bad_value_in_a_config_file_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "run.toml"
    for body, want in (
        ('episodes = "30"', r"episodes: expected an integer >= 1, got '30'"),
        ("episodes = 3\n[ddpg]\nbatch_size = 0", r"DDPGConfig\.batch_size: expected"),
        ("episodes = 3\nseeds = [1.5]", "seeds: expected a list of integers"),
    ):
        path.write_text(f'env = "keep-straight"\nmethod = "ddpg"\n{body}\n')
        with pytest.raises(ConfigError, match=rf"^{re.escape(str(path))}: {want}"):
            load_spec(path)
