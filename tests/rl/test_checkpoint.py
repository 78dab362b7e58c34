"""Checkpoints and logs are verified: damaged ones are refused or repaired, never loaded."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import adrctl.rl  # noqa: F401  (registers the environments)
from adrctl.errors import AdrctlError, CheckpointError
from adrctl.rl.checkpoint import CHECKPOINT_FORMAT, read_checkpoint, write_checkpoint
from adrctl.rl.ddpg import DDPGConfig
from adrctl.rl.experiment import run_experiment
from adrctl.rl.runs import CSV_COLUMNS, ProgressRepairedWarning, read_progress, run_dir

FAST = DDPGConfig(batch_size=32, learning_starts=52, update_every=5, buffer_size=5000)
TASK, METHOD, SEED = "keep-straight", "ddpg", 4

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _run(out: Path, episodes: int, *, resume: bool = False) -> Path:
    return run_experiment(
        TASK,
        METHOD,
        SEED,
        episodes,
        out,
        resume=resume,
        checkpoint_every=4,
        config=FAST,
        progress=False,
    )


def _results(directory: Path) -> list[tuple[str, ...]]:
    """Every column but wall_time, as written."""
    with open(directory / "progress.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return [tuple(r[c] for c in CSV_COLUMNS if c != "wall_time") for r in rows]


def _parameters(directory: Path) -> dict[str, torch.Tensor]:
    agent = read_checkpoint(directory / "checkpoint.pt").learner["agent"]
    return {
        f"{net}.{k}": v
        for net in ("actor", "critic", "actor_target", "critic_target")
        for k, v in agent[net].items()
    }


@pytest.fixture(scope="module")
def whole(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 episodes in one go: the reference of every repaired resume."""
    torch.set_num_threads(1)
    return _run(tmp_path_factory.mktemp("whole"), 12)


@pytest.fixture
def eight(tmp_path: Path) -> Path:
    """A run of 8 episodes (checkpoint at 8 = all its rows), to be damaged and resumed to 12."""
    return _run(tmp_path / "part", 8)


def _resume(directory: Path) -> None:
    _run(directory.parents[2], 12, resume=True)


def _assert_same(directory: Path, whole: Path) -> None:
    assert _results(directory) == _results(whole)
    a, b = _parameters(directory), _parameters(whole)
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


# ----------------------------------------------------------------- damaged checkpoints


def _payload_start(path: Path) -> int:
    return path.read_bytes().index(b"\n", len(b"adrctl-checkpoint\n")) + 1


def _flip_bytes(path: Path, count: int, start: int) -> None:
    data = bytearray(path.read_bytes())
    rng = np.random.default_rng(0)
    for i in rng.choice(np.arange(start, len(data)), size=count, replace=False):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def _damage(kind: str, path: Path) -> None:
    data = path.read_bytes()
    header_end = _payload_start(path)
    if kind == "64 flipped payload bytes":
        _flip_bytes(path, 64, header_end)
    elif kind == "flipped header byte":
        # a digit of the episode count: still valid JSON, but not the checksummed header
        text = data[:header_end].replace(b'"episodes": 8', b'"episodes": 9')
        assert text != data[:header_end]
        path.write_bytes(text + data[header_end:])
    elif kind == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif kind == "zero-length":
        path.write_bytes(b"")
    elif kind == "junk":
        path.write_bytes(np.random.default_rng(1).bytes(4096))
    elif kind == "foreign torch file":  # 0.1's KeyError 'config' case: a torch dict without it
        torch.save({"agent": {"steps": 3}, "episodes": 8}, path)
    elif kind == "other format version":
        header = json.loads(data[len(b"adrctl-checkpoint\n") : header_end])
        header["format"] = CHECKPOINT_FORMAT + 1
        path.write_bytes(
            b"adrctl-checkpoint\n" + json.dumps(header).encode() + b"\n" + data[header_end:]
        )
    else:
        raise AssertionError(kind)


@pytest.mark.parametrize(
    ("kind", "message"),
    [
        ("64 flipped payload bytes", "SHA-256 checksum mismatch"),
        ("flipped header byte", "SHA-256 checksum mismatch"),
        ("truncated", "truncated or padded"),
        ("zero-length", r"empty file \(0 bytes\)"),
        ("junk", "not an adrctl checkpoint"),
        ("foreign torch file", r"not an adrctl checkpoint \(found a bare torch file"),
        ("other format version", f"format version {CHECKPOINT_FORMAT + 1}, expected"),
    ],
)
def test_a_damaged_checkpoint_is_refused_and_nothing_is_touched(
    eight: Path, kind: str, message: str
) -> None:
    ckpt = eight / "checkpoint.pt"
    _damage(kind, ckpt)
    before = {p.name: p.read_bytes() for p in eight.iterdir() if p.is_file()}
    with pytest.raises(CheckpointError, match=message) as info:
        _resume(eight)
    assert isinstance(info.value, AdrctlError) and isinstance(info.value, ValueError)
    assert str(ckpt) in str(info.value) and "\n" not in str(info.value)
    after = {p.name: p.read_bytes() for p in eight.iterdir() if p.is_file()}
    assert after == before  # refused before anything was loaded or rewritten


def test_the_cli_refuses_a_damaged_checkpoint_in_one_line_with_exit_2(tmp_path: Path) -> None:
    argv = [
        "--env",
        TASK,
        "--method",
        METHOD,
        "--seeds",
        "0-1",
        "--episodes",
        "3",
        "--out",
        str(tmp_path),
        "--no-progress",
    ]
    cli = [sys.executable, "-m", "adrctl.cli", "train", *argv]
    assert subprocess.run(cli, capture_output=True, check=False).returncode == 0
    ckpt = run_dir(tmp_path, TASK, METHOD, 1) / "checkpoint.pt"
    _flip_bytes(ckpt, 64, _payload_start(ckpt))
    out = subprocess.run([*cli, "--resume"], capture_output=True, text=True, check=False)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert "checksum mismatch" in lines[0] and "seed1/checkpoint.pt" in lines[0]


def test_a_changed_side_file_is_refused(tmp_path: Path) -> None:
    (tmp_path / "model.zip").write_bytes(b"weights")
    path = tmp_path / "checkpoint.pt"
    write_checkpoint(
        path,
        episodes=1,
        wall_time=0.5,
        meta={"seed": 0},
        learner={"model_file": "model.zip", "x": torch.arange(3)},
        progress="0,1.0,0.0,0.0,0.5,1.0\r\n",
        side_files=["model.zip"],
    )
    ckpt = read_checkpoint(path)
    assert torch.equal(ckpt.learner["x"], torch.arange(3))
    assert (ckpt.episodes, ckpt.wall_time, ckpt.meta) == (1, 0.5, {"seed": 0})
    (tmp_path / "model.zip").write_bytes(b"weightz")
    with pytest.raises(CheckpointError, match=r"checksum mismatch of its side file model\.zip"):
        read_checkpoint(path)
    (tmp_path / "model.zip").unlink()
    with pytest.raises(CheckpointError, match=r"side file model\.zip is missing"):
        read_checkpoint(path)


# ------------------------------------------------------------------ damaged logs


def _lines(directory: Path) -> list[bytes]:
    return (directory / "progress.csv").read_bytes().splitlines(keepends=True)


def _write_lines(directory: Path, lines: list[bytes]) -> None:
    (directory / "progress.csv").write_bytes(b"".join(lines))


def _cut_mid_row(directory: Path) -> None:
    """Row 3 loses its second half and its line end: it runs into row 4 (a glued row)."""
    lines = _lines(directory)
    lines[4] = lines[4][: len(lines[4]) // 2]
    _write_lines(directory, lines)


def _garbage_rows(directory: Path) -> None:
    lines = _lines(directory)
    _write_lines(directory, [*lines[:3], b"garbage,row\r\n", b"\x00\xff\xfe junk\r\n", *lines[3:]])


def _truncated(directory: Path) -> None:
    data = (directory / "progress.csv").read_bytes()
    (directory / "progress.csv").write_bytes(data[: len(data) * 2 // 3])


def _changed_value(directory: Path) -> None:
    lines = _lines(directory)
    fields = lines[6].split(b",")
    fields[1] = b"-1.0"
    lines[6] = b",".join(fields)
    _write_lines(directory, lines)


@pytest.mark.parametrize(
    ("damage", "where"),
    [
        (_cut_mid_row, "episode 3"),
        (_garbage_rows, "episode 2"),
        (_truncated, "episode"),
        (_changed_value, "episode 5"),
        (lambda d: (d / "progress.csv").unlink(), "missing"),
    ],
)
def test_damaged_rows_in_the_checkpointed_range_are_rewritten_from_the_checkpoint(
    eight: Path, whole: Path, damage, where: str
) -> None:
    damage(eight)
    with pytest.warns(ProgressRepairedWarning, match=where) as record:
        _resume(eight)
    assert len(record) == 1 and "rewrote the 8 checkpointed rows" in str(record[0].message)
    _assert_same(eight, whole)


def test_intact_rows_resume_without_a_repair(eight: Path, whole: Path) -> None:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", ProgressRepairedWarning)
        _resume(eight)
    _assert_same(eight, whole)


def test_reading_a_log_refuses_garbage_and_leaves_out_a_torn_last_row(tmp_path: Path) -> None:
    path = tmp_path / "progress.csv"
    header = ",".join(CSV_COLUMNS) + "\r\n"
    path.write_text(header + "0,1.5,0.0,0.0,0.1,1.5\r\n1,2.5,0.0,0.0,0.2,2")
    cols = read_progress(path)
    assert cols["episode"].tolist() == [0.0] and cols["return"].tolist() == [1.5]
    path.write_text(header + "0,1.5,0.0,0.0,0.1,1.5\r\ngarbage,row\r\n1,2.5,0.0,0.0,0.2,2\r\n")
    with pytest.raises(CheckpointError, match=r"progress.csv, line 3: malformed row 'garbage,row'"):
        read_progress(path)
    path.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
    with pytest.raises(CheckpointError, match="not a progress log"):
        read_progress(path)
    path.write_text("a,b\r\n1,2\r\n")
    with pytest.raises(CheckpointError, match="lacks episode, return"):
        read_progress(path)


def _forged(path: Path, **fields: object) -> None:
    """Rewrite the header of checkpoint `path` with `fields`, checksum recomputed (a forgery)."""
    from adrctl.rl import checkpoint as ck

    raw = path.read_bytes()
    end = raw.find(b"\n", len(ck._MAGIC))
    header = {**json.loads(raw[len(ck._MAGIC) : end]), **fields}
    payload = raw[end + 1 :]
    header["sha256"] = ck._digest(header, payload)
    path.write_bytes(ck._MAGIC + json.dumps(header).encode() + b"\n" + payload)


def test_forged_header_fields_and_special_files_are_refused_naming_the_file(
    tmp_path: Path,
) -> None:
    # a checksummed header with meta as a list gave an AttributeError traceback, side files
    # as a text a message naming no file; /dev/zero as the checkpoint filled the memory
    path = tmp_path / "checkpoint.pt"
    args = dict(episodes=1, wall_time=0.5, meta={"seed": 0}, learner={"x": torch.arange(3)})
    for fields, want in (
        ({"meta": [1]}, "meta: expected an object"),
        ({"side_files": "abc"}, "side_files: expected an object"),
        ({"side_files": {"../other/model.zip": "0" * 64}}, "side_files: expected names in the run"),
        ({"episodes": -1}, "episodes: expected an integer >= 0"),
        ({"wall_time": "late"}, "wall_time: expected a number"),
    ):
        write_checkpoint(path, progress="", **args)  # type: ignore[arg-type]
        _forged(path, **fields)
        with pytest.raises(CheckpointError, match=rf"checkpoint\.pt.*damaged header \({want}"):
            read_checkpoint(path)
    path.unlink()
    path.symlink_to("/dev/zero")
    with pytest.raises(
        CheckpointError, match=r"expected a checkpoint \(a regular file\), found a device"
    ):
        read_checkpoint(path)
