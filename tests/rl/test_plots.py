"""Learning-curve figures: two panels per task, log violations, one line per method."""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np
import pytest
from matplotlib.lines import Line2D

from adrctl.commands import plot as plot_cmd
from adrctl.rl.plots import (
    VIOLATION_FLOOR,
    make_figure,
    plot_runs,
    seed_quantiles,
    smooth_curve,
)
from adrctl.rl.runs import CSV_COLUMNS, run_dir

EPISODES = 40


def _write_run(root: Path, task: str, method: str, seed: int, returns, violations) -> None:
    d = run_dir(root, task, method, seed)
    d.mkdir(parents=True)
    with open(d / "progress.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for i, (r, v) in enumerate(zip(returns, violations, strict=True)):
            w.writerow([i, repr(float(r)), repr(float(v)), repr(float(v)), f"{0.1 * i:.3f}", r])


@pytest.fixture
def runs(tmp_path: Path) -> dict[tuple[str, int], tuple[np.ndarray, np.ndarray]]:
    """Three seeds of DDPG (violations > 0) and DDPG+ADR (exact zeros) on keep straight."""
    rng = np.random.default_rng(0)
    data = {}
    for seed in range(3):
        ep = np.arange(EPISODES)
        ddpg = (-1000 + 20 * ep + rng.normal(0, 50, EPISODES), rng.uniform(0.1, 1.0, EPISODES))
        adr = (-100 + 2 * ep + rng.normal(0, 5, EPISODES), np.zeros(EPISODES))
        for method, (r, v) in (("ddpg", ddpg), ("ddpg+adr", adr)):
            _write_run(tmp_path, "keep-straight", method, seed, r, v)
            data[(method, seed)] = (r, v)
    return data


def _method_lines(ax) -> dict[str, Line2D]:
    return {ln.get_label(): ln for ln in ax.get_lines() if not ln.get_label().startswith("_")}


def test_figure_has_a_reward_and_a_log_violation_panel_with_one_line_per_method(
    tmp_path: Path, runs
) -> None:
    fig = make_figure(tmp_path, smooth=1)
    assert len(fig.axes) == 2
    reward_ax, violation_ax = fig.axes
    assert reward_ax.get_yscale() == "linear"
    assert violation_ax.get_yscale() == "log"
    for ax in (reward_ax, violation_ax):
        assert sorted(_method_lines(ax)) == ["DDPG (3 seeds)", "DDPG+ADR (3 seeds)"]


def test_lines_are_the_median_across_seeds_and_zeros_sit_at_the_floor(tmp_path: Path, runs) -> None:
    fig = make_figure(tmp_path, smooth=1)
    reward_ax, violation_ax = fig.axes
    for method, label in (("ddpg", "DDPG (3 seeds)"), ("ddpg+adr", "DDPG+ADR (3 seeds)")):
        returns = np.stack([runs[(method, s)][0] for s in range(3)])
        line = _method_lines(reward_ax)[label]
        np.testing.assert_allclose(line.get_ydata(), np.median(returns, axis=0), rtol=1e-12)
        np.testing.assert_array_equal(line.get_xdata(), np.arange(1, EPISODES + 1))
    adr = _method_lines(violation_ax)["DDPG+ADR (3 seeds)"].get_ydata()
    np.testing.assert_array_equal(adr, np.full(EPISODES, VIOLATION_FLOOR))
    ddpg = _method_lines(violation_ax)["DDPG (3 seeds)"].get_ydata()
    assert np.all(ddpg >= 0.1) and np.all(ddpg <= 1.0)
    bands = violation_ax.collections  # one 25-75 % band per method
    assert len(bands) == 2


def test_smoothing_is_a_trailing_moving_average() -> None:
    np.testing.assert_allclose(smooth_curve(np.array([1.0, 2, 3, 4]), 2), [1, 1.5, 2.5, 3.5])
    np.testing.assert_allclose(smooth_curve(np.array([3.0, 0, 0, 3]), 3), [3, 1.5, 1, 1])
    x = np.arange(7.0)
    np.testing.assert_array_equal(smooth_curve(x, 1), x)


def test_a_non_finite_episode_blanks_only_the_windows_that_hold_it() -> None:
    # the running sum carried one NaN (or inf) to every later point of the seed's curve
    for bad in (np.nan, np.inf):
        x = np.arange(20.0)
        x[5] = bad
        out = smooth_curve(x, 3)
        assert np.flatnonzero(np.isnan(out)).tolist() == [5, 6, 7]
        clean = np.arange(20.0)
        np.testing.assert_allclose(out[8:], smooth_curve(clean, 3)[8:], rtol=0, atol=1e-12)
        np.testing.assert_allclose(out[:5], smooth_curve(clean, 3)[:5], rtol=0, atol=1e-12)


def test_seed_quantiles_use_the_seeds_that_reached_each_episode() -> None:
    med, lo, hi = seed_quantiles([np.array([1.0, 2.0, 3.0]), np.array([3.0, 4.0])])
    np.testing.assert_allclose(med, [2.0, 3.0, 3.0])
    np.testing.assert_allclose(lo, [1.5, 2.5, 3.0])
    np.testing.assert_allclose(hi, [2.5, 3.5, 3.0])


def test_several_tasks_get_a_row_each_and_task_selects_one(tmp_path: Path, runs) -> None:
    _write_run(tmp_path, "intermediate-station", "ddpg+shaping", 0, np.ones(5), np.ones(5))
    assert len(make_figure(tmp_path).axes) == 4
    fig = make_figure(tmp_path, task="intermediate-station")
    assert len(fig.axes) == 2
    assert list(_method_lines(fig.axes[0])) == ["DDPG+shaping (1 seed)"]
    one_task = make_figure(tmp_path / "keep-straight")  # a task's own directory works too
    assert len(one_task.axes) == 2


def test_plot_runs_writes_a_png(tmp_path: Path, runs) -> None:
    out = plot_runs(tmp_path, tmp_path / "figs" / "fig.png", smooth=5)
    assert out == tmp_path / "figs" / "fig.png"
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_command(tmp_path: Path, runs, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    plot_cmd.add_arguments(parser)
    args = parser.parse_args([str(tmp_path), "-o", str(tmp_path / "f.png"), "--smooth", "3"])
    assert plot_cmd.command(args) == 0
    assert capsys.readouterr().out.strip() == str(tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 0


def test_missing_runs_and_bad_smoothing_are_reported(tmp_path: Path, runs) -> None:
    with pytest.raises(FileNotFoundError, match=r"no progress\.csv"):
        make_figure(tmp_path, task="keep-curvy")
    with pytest.raises(FileNotFoundError, match="runs_dir"):
        make_figure(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="smooth"):
        make_figure(tmp_path, smooth=0)


def test_plot_command_reports_bad_input_in_one_line_with_exit_2(tmp_path, capsys):
    import argparse

    missing = argparse.Namespace(
        runs=str(tmp_path / "none"), output=str(tmp_path / "f.png"), task=None, smooth=None
    )
    assert plot_cmd.command(missing) == 2
    assert "adrctl plot:" in capsys.readouterr().err
    wrong_suffix = argparse.Namespace(
        runs=str(tmp_path), output=str(tmp_path / "f.txt"), task=None, smooth=None
    )
    assert plot_cmd.command(wrong_suffix) == 2
    err = capsys.readouterr().err
    assert "f.txt" in err and ".pdf" in err and len(err.strip().splitlines()) == 1


def _write_spec_run(root: Path, method: str, seed: int, actor_lr: float, returns) -> Path:
    """A run with a config.json like run_spec writes, so that its setup is known."""
    import json

    from adrctl.rl.experiment import RunSpec
    from adrctl.rl.runs import run_dir as rd

    spec = RunSpec(env="keep-straight", method=method, seeds=[seed], episodes=len(returns))
    spec = spec.replace(**{"ddpg.actor_lr": actor_lr})
    _write_run(root, "keep-straight", method, seed, returns, np.zeros(len(returns)))
    d = rd(root, "keep-straight", method, seed)
    meta = {"task": "keep-straight", "method": method, "seed": seed, "spec": spec.to_dict()}
    (d / "config.json").write_text(json.dumps(meta))
    return d


def test_two_configs_of_one_method_are_two_lines_named_by_what_differs(tmp_path: Path) -> None:
    """The bug of issue 12: two learning rates pooled into one line of "6 seeds"."""
    for seed in range(3):
        _write_spec_run(tmp_path / "lr1", "ddpg", seed, 1e-2, np.full(10, -1.0 - seed))
        _write_spec_run(tmp_path / "lr2", "ddpg", seed, 1e-3, np.full(10, -5.0 - seed))
    reward_ax = make_figure(tmp_path, smooth=1).axes[0]
    lines = _method_lines(reward_ax)
    assert sorted(lines) == [
        "DDPG [ddpg.actor_lr=0.001] (3 seeds)",
        "DDPG [ddpg.actor_lr=0.01] (3 seeds)",
    ]
    np.testing.assert_array_equal(lines["DDPG [ddpg.actor_lr=0.01] (3 seeds)"].get_ydata(), -2.0)
    np.testing.assert_array_equal(lines["DDPG [ddpg.actor_lr=0.001] (3 seeds)"].get_ydata(), -6.0)


def test_a_seed_twice_in_one_setup_is_refused_naming_both_folders(tmp_path: Path) -> None:
    a = _write_spec_run(tmp_path / "first", "ddpg", 0, 1e-2, np.ones(5))
    b = _write_spec_run(tmp_path / "again", "ddpg", 0, 1e-2, np.ones(5))
    with pytest.raises(ValueError, match="seed 0 appears twice") as info:
        make_figure(tmp_path)
    assert str(a) in str(info.value) and str(b) in str(info.value)


def test_one_seed_gets_no_band_and_a_title_that_says_so(tmp_path: Path) -> None:
    _write_run(tmp_path, "keep-straight", "ddpg", 0, np.arange(10.0), np.ones(10))
    _write_run(tmp_path, "keep-straight", "ddpg+adr", 0, np.arange(10.0), np.zeros(10))
    fig = make_figure(tmp_path, smooth=1)
    assert all(len(ax.collections) == 0 for ax in fig.axes)
    assert "no band" in fig.get_suptitle() and "25-75" not in fig.get_suptitle()
    assert sorted(_method_lines(fig.axes[0])) == ["DDPG (1 seed)", "DDPG+ADR (1 seed)"]


def test_mixed_seed_counts_band_only_the_lines_with_two_or_more(tmp_path: Path) -> None:
    for seed in range(2):
        _write_run(tmp_path, "keep-straight", "ddpg", seed, np.arange(10.0) + seed, np.ones(10))
    _write_run(tmp_path, "keep-straight", "ddpg+adr", 0, np.arange(10.0), np.zeros(10))
    fig = make_figure(tmp_path, smooth=1)
    assert [len(ax.collections) for ax in fig.axes] == [1, 1]
    assert "2 seeds or more" in fig.get_suptitle()


@pytest.mark.parametrize(("suffix", "magic"), [(".pdf", b"%PDF"), (".svg", b"<?xml")])
def test_pdf_and_svg_are_written(tmp_path: Path, runs, suffix: str, magic: bytes) -> None:
    out = plot_runs(tmp_path, tmp_path / f"fig{suffix}")
    assert out.read_bytes()[: len(magic)] == magic


def test_symlog_reward_axis_when_one_scale_would_hide_the_other(tmp_path: Path) -> None:
    ep = np.arange(30.0)
    _write_run(tmp_path, "keep-straight", "ddpg", 0, -1e5 + 3e3 * ep, np.ones(30))
    _write_run(tmp_path, "keep-straight", "ddpg+adr", 0, -60 + ep, np.zeros(30))
    assert make_figure(tmp_path, smooth=1).axes[0].get_yscale() == "symlog"
    assert make_figure(tmp_path, smooth=1, reward_scale="linear").axes[0].get_yscale() == "linear"


def test_titles_fit_inside_the_figure(tmp_path: Path, runs) -> None:
    fig = make_figure(tmp_path)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    box = fig.bbox
    texts = [*fig.texts, *(ax.title for ax in fig.axes)]
    assert any(t.get_text() == fig.get_suptitle() for t in fig.texts)
    for text in texts:
        extent = text.get_window_extent(renderer)
        assert box.x0 <= extent.x0 and extent.x1 <= box.x1 and extent.y1 <= box.y1, text


def test_a_run_killed_before_its_first_episode_is_left_out_with_a_warning(
    tmp_path: Path, runs
) -> None:
    # header only (killed during episode 0): plotting failed for the whole folder before
    _write_run(tmp_path, "keep-straight", "ddpg", 7, [], [])
    with pytest.warns(UserWarning, match=r"no episode logged yet in .*ddpg/seed7; left out"):
        fig = make_figure(tmp_path, smooth=1)
    assert sorted(_method_lines(fig.axes[0])) == ["DDPG (3 seeds)", "DDPG+ADR (3 seeds)"]


def test_an_incomplete_run_is_drawn_with_a_warning_naming_it_and_its_episode_counts(
    tmp_path: Path, runs
) -> None:
    # a run whose config.json asks for more episodes than its progress.csv holds (killed)
    _write_run(tmp_path, "keep-straight", "ddpg", 7, [-5.0, -4.0, -3.0], [0.1, 0.2, 0.3])
    d = run_dir(tmp_path, "keep-straight", "ddpg", 7)
    config = {"task": "keep-straight", "method": "ddpg", "seed": 7, "spec": {"episodes": 40}}
    (d / "config.json").write_text(json.dumps(config))
    done = run_dir(tmp_path, "keep-straight", "ddpg+adr", 0)  # complete: not named
    done_config = {**config, "method": "ddpg+adr", "seed": 0, "spec": {"episodes": EPISODES}}
    (done / "config.json").write_text(json.dumps(done_config))
    with pytest.warns(UserWarning, match=r"incomplete runs .*ddpg/seed7 \(3 of 40\); ") as rec:
        fig = make_figure(tmp_path, smooth=1)
    assert not any("seed0" in str(w.message) for w in rec)
    # drawn as far as it goes: a line of 3 episodes (its own setup: it has a config.json)
    lengths = sorted(len(line.get_xdata()) for line in _method_lines(fig.axes[0]).values())
    assert lengths[0] == 3 and lengths[-1] == EPISODES


def test_an_output_that_is_a_folder_or_below_a_file_is_refused_naming_out(
    tmp_path: Path, runs
) -> None:
    from adrctl.errors import ConfigError

    (tmp_path / "dir.png").mkdir()
    with pytest.raises(ConfigError, match="out: expected a file to write, got the folder"):
        plot_runs(tmp_path, tmp_path / "dir.png")
    (tmp_path / "afile").write_text("x")
    with pytest.raises(ConfigError, match=r"out: cannot make the folder .*afile is a file"):
        plot_runs(tmp_path, tmp_path / "afile" / "sub" / "x.png")


def test_special_files_and_bad_seeds_in_a_runs_folder_are_named(tmp_path: Path, runs) -> None:
    # /dev/zero as a progress.csv filled the memory, a FIFO hung the plot; a "seed": null in
    # config.json was a TypeError traceback, "one" dropped the run silently
    import os

    from adrctl.errors import CheckpointError, ConfigError

    d = run_dir(tmp_path, "keep-straight", "ddpg", 0)
    (d / "progress.csv").unlink()
    os.mkfifo(d / "progress.csv")
    with pytest.raises(
        CheckpointError, match=r"seed0/progress\.csv: expected a progress log \(a regular"
    ):
        make_figure(tmp_path)
    (d / "progress.csv").unlink()
    _write_run(tmp_path / "b", "keep-straight", "ddpg", 0, [1.0], [0.0])
    d = run_dir(tmp_path / "b", "keep-straight", "ddpg", 0)
    for seed in (None, [0], "one", 1.7, True, -1):
        (d / "config.json").write_text(json.dumps({"seed": seed}))
        with pytest.raises(
            ConfigError, match=r"seed0/config\.json: seed: expected an integer >= 0"
        ):
            make_figure(tmp_path / "b")
    (d / "config.json").unlink()
    (d / "config.json").symlink_to("/dev/zero")
    with pytest.raises(
        ConfigError, match=r"config\.json: expected the run's config \(a regular file\)"
    ):
        make_figure(tmp_path / "b")


@pytest.mark.parametrize("text", ["", "episode,return,viol"])
def test_a_progress_log_empty_or_with_its_header_being_written_is_left_out(
    tmp_path: Path, runs, text: str
) -> None:
    # both were "expected a CSV header, found an empty file", and the whole plot failed
    from adrctl.errors import CheckpointError

    d = run_dir(tmp_path, "keep-straight", "ddpg", 1)
    (d / "progress.csv").write_text(text)
    with pytest.warns(
        UserWarning, match=r"no episode logged yet in .*seed 1|no episode logged yet"
    ):
        fig = make_figure(tmp_path)
    assert fig.axes
    (d / "progress.csv").write_text("not,a,header")
    with pytest.raises(CheckpointError, match=r"expected a CSV header, found no complete line"):
        make_figure(tmp_path)


def test_a_failed_write_keeps_the_earlier_figure_whole(tmp_path: Path, runs) -> None:
    out = tmp_path / "fig.svg"
    plot_runs(tmp_path, out)
    before = out.read_bytes()
    (tmp_path / ".fig.tmp.svg").mkdir()  # the temporary file cannot be written
    with pytest.raises(OSError):
        plot_runs(tmp_path, out, smooth=1)
    assert out.read_bytes() == before


def test_a_symlinked_figure_is_written_through_its_link(tmp_path: Path, runs) -> None:
    target = tmp_path / "target"
    target.mkdir()
    (target / "fig.png").write_bytes(b"old")
    link = tmp_path / "fig.png"
    link.symlink_to(target / "fig.png")
    plot_runs(tmp_path, link)
    assert link.is_symlink() and (target / "fig.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
