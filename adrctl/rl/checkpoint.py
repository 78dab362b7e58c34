r"""Verified checkpoints: a format version and a SHA-256 checksum beside a torch payload.

A checkpoint file is three parts:

1. the magic line ``adrctl-checkpoint\n``;
2. one JSON header line: ``format`` (`CHECKPOINT_FORMAT`), ``sha256``, ``payload_bytes``,
   ``episodes``, ``wall_time``, ``meta`` (the run's config) and ``side_files`` (the
   SHA-256 of each file in the run directory the payload names, e.g. SB3's model zip);
3. the payload: `torch.save` of ``{"learner": ..., "progress": ...}``, where
   ``progress`` is the zlib-compressed text of the progress.csv rows of the finished
   episodes, exactly as written (so a damaged log can be repaired from it).

``sha256`` covers the header's other fields (canonical JSON) and the payload, so a
flipped byte anywhere, a truncated file or a foreign file is refused with
`CheckpointError` before anything is unpickled; `torch.load` itself runs with
``weights_only=True``. Checkpoints of adrctl 0.1 (a bare torch file without checksum)
are refused too: they cannot be verified.

The file is built in memory and written through a temporary file and `os.replace`, so
a kill at any moment leaves either the old or the new checkpoint, and a full disk is an
`OSError` (``ENOSPC``) rather than a torch-internal message.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from adrctl.errors import CheckpointError
from adrctl.rl.runs import check_regular_file

CHECKPOINT_FORMAT = 3
"""Format version written and read (2 was adrctl 0.1's unverified torch file)."""

_MAGIC = b"adrctl-checkpoint\n"
_HEADER_KEYS = ("format", "payload_bytes", "episodes", "wall_time", "meta", "side_files")


@dataclass(frozen=True)
class Checkpoint:
    """A verified checkpoint: where the run stood after `episodes` finished episodes."""

    episodes: int
    """Finished episodes."""
    wall_time: float
    """Run time [s] up to the checkpoint, over all resumed segments."""
    meta: dict[str, Any]
    """The run's config (as in config.json)."""
    learner: dict[str, Any]
    """The learner's payload (`adrctl.rl.methods.Learner.checkpoint`)."""
    progress: str
    """The progress.csv data rows of the finished episodes, exactly as written."""


def _digest(header: Mapping[str, Any], payload: bytes) -> str:
    fields = {k: header[k] for k in _HEADER_KEYS}
    text = json.dumps(fields, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(text + b"\n" + payload).hexdigest()


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_checkpoint(
    path: str | os.PathLike[str],
    *,
    episodes: int,
    wall_time: float,
    meta: Mapping[str, Any],
    learner: Mapping[str, Any],
    progress: str,
    side_files: Sequence[str] = (),
) -> None:
    """Write a verified checkpoint atomically (temporary file, fsync, `os.replace`).

    Args:
        path: the checkpoint file.
        episodes: finished episodes.
        wall_time: run time [s] so far.
        meta: the run's config (JSON-compatible).
        learner: the learner's payload (tensors, numbers, strings, dicts, lists).
        progress: the progress.csv data rows of the finished episodes, as written.
        side_files: names of files next to `path` that the payload refers to; their
            SHA-256 is recorded and checked on reading.
    """
    path = Path(path)
    buffer = io.BytesIO()
    torch.save({"learner": dict(learner), "progress": zlib.compress(progress.encode())}, buffer)
    payload = buffer.getvalue()
    header: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT,
        "payload_bytes": len(payload),
        "episodes": int(episodes),
        "wall_time": float(wall_time),
        "meta": json.loads(json.dumps(meta)),
        "side_files": {name: _file_digest(path.parent / name) for name in side_files},
    }
    header["sha256"] = _digest(header, payload)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(_MAGIC)
            f.write(json.dumps(header, sort_keys=True).encode() + b"\n")
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:  # a full disk, a signal: leave no half-written file behind
        tmp.unlink(missing_ok=True)
        raise


def _refuse(path: Path, why: str) -> CheckpointError:
    return CheckpointError(
        f"{path}: {why}; refusing to resume from it (delete it to restart that run from "
        "episode 0, or move its folder away)"
    )


def read_header(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The verified header of a checkpoint (format, checksum and side files checked).

    Checks everything but the unpickling of the payload: cheap enough for a parent
    process to vet every run before its workers start.

    Raises:
        CheckpointError: empty, foreign, truncated, damaged or another format version.
    """
    header, _payload = _verified(Path(path))
    return header


def _check_header_types(header: dict[str, Any]) -> None:
    """Raise `ValueError` for header fields of the wrong type (a forged, checksummed file).

    Side files must be plain names in the run folder (no path separators, not `..`).
    """
    count = header["episodes"]
    if type(count) is not int or count < 0:
        raise ValueError(f"episodes: expected an integer >= 0, got {count!r}")
    if type(header["payload_bytes"]) is not int:
        raise ValueError(f"payload_bytes: expected an integer, got {header['payload_bytes']!r}")
    if not isinstance(header["wall_time"], (int, float)) or isinstance(header["wall_time"], bool):
        raise ValueError(f"wall_time: expected a number, got {header['wall_time']!r}")
    if not isinstance(header["meta"], dict):
        raise ValueError(f"meta: expected an object, got {type(header['meta']).__name__}")
    if not isinstance(header["sha256"], str):
        raise ValueError("sha256: expected a text")
    sides = header["side_files"]
    if not isinstance(sides, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in sides.items()
    ):
        raise ValueError("side_files: expected an object of file names to SHA-256 texts")
    bad = [k for k in sides if k in ("", ".", "..") or "/" in k or os.sep in k]
    if bad:
        raise ValueError(f"side_files: expected names in the run folder, got {bad[0]!r}")


def _verified(path: Path) -> tuple[dict[str, Any], bytes]:
    check_regular_file(path, CheckpointError, "a checkpoint")
    raw = path.read_bytes()
    if not raw:
        raise _refuse(path, "empty file (0 bytes), not a checkpoint")
    if not raw.startswith(_MAGIC):
        kind = "a bare torch file (adrctl 0.1, no checksum)" if raw[:2] == b"PK" else "unknown"
        raise _refuse(path, f"not an adrctl checkpoint (found {kind} content)")
    end = raw.find(b"\n", len(_MAGIC))
    try:
        if end < 0:
            raise ValueError("no end of line")
        header = json.loads(raw[len(_MAGIC) : end])
        if not isinstance(header, dict):
            raise ValueError("not a JSON object")
        missing = [k for k in (*_HEADER_KEYS, "sha256") if k not in header]
        if missing:
            raise ValueError(f"missing {', '.join(missing)}")
        _check_header_types(header)
    except ValueError as exc:  # also UnicodeDecodeError and json.JSONDecodeError
        raise _refuse(path, f"damaged header ({exc})") from exc
    if header["format"] != CHECKPOINT_FORMAT:
        raise _refuse(path, f"format version {header['format']!r}, expected {CHECKPOINT_FORMAT}")
    payload = raw[end + 1 :]
    if len(payload) != header["payload_bytes"]:
        raise _refuse(
            path,
            f"truncated or padded: payload of {len(payload)} bytes, expected "
            f"{header['payload_bytes']}",
        )
    if _digest(header, payload) != header["sha256"]:
        raise _refuse(path, "SHA-256 checksum mismatch (the file is damaged)")
    for name, digest in header["side_files"].items():
        side = path.parent / str(name)
        if not side.is_file():
            raise _refuse(path, f"its side file {name} is missing")
        if _file_digest(side) != digest:
            raise _refuse(path, f"SHA-256 checksum mismatch of its side file {name}")
    return header, payload


def read_checkpoint(path: str | os.PathLike[str]) -> Checkpoint:
    """Read and verify a checkpoint written by `write_checkpoint`.

    Raises:
        CheckpointError: empty, foreign, truncated, damaged, another format version, or
            a payload without the expected entries; nothing of it is loaded.
        OSError: the file cannot be read (e.g. it does not exist).
    """
    path = Path(path)
    header, payload = _verified(path)
    try:
        body = torch.load(io.BytesIO(payload), weights_only=True)
        learner, progress = body["learner"], zlib.decompress(body["progress"]).decode()
    except Exception as exc:  # the checksum matched, so this is a writer's bug or a forgery
        raise _refuse(path, f"unreadable payload ({type(exc).__name__}: {exc})") from exc
    if not isinstance(learner, dict) or not isinstance(header["meta"], dict):
        raise _refuse(path, "payload without a learner state or config")
    return Checkpoint(
        episodes=int(header["episodes"]),
        wall_time=float(header["wall_time"]),
        meta=header["meta"],
        learner=learner,
        progress=progress,
    )


__all__ = ["CHECKPOINT_FORMAT", "Checkpoint", "read_checkpoint", "read_header", "write_checkpoint"]
