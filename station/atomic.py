"""Writes that survive a crash or power loss: temporary name, fsync, rename, fsync dir.

Every file that matters (scan images, metadata, calibrations, results) goes through
here, so a reader sees either the old file or the complete new one, never half.
"""

from __future__ import annotations

import json
import os
from pathlib import Path


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_durably(path: str | os.PathLike, data: bytes, replace: bool) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if replace:
            os.replace(tmp, path)
        else:
            os.link(tmp, path)  # FileExistsError rather than replacing
    finally:
        tmp.unlink(missing_ok=True)  # after a rename there is nothing left to remove
    _fsync_dir(path.parent)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    _write_durably(path, data, replace=True)


def write_bytes_new(path: str | os.PathLike, data: bytes) -> None:
    """Like write_bytes_atomic, but never replaces an existing file (FileExistsError):
    the temporary file is hard-linked to its name instead of renamed over it. For
    versioned records (calibrations) that must never be overwritten."""
    _write_durably(path, data, replace=False)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | os.PathLike, data) -> None:
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def append_jsonl(path: str | os.PathLike, record: dict) -> None:
    """Append one JSON line and fsync: an append-only journal.

    A crash can at worst leave a torn last line; readers skip a last line that does
    not parse (see `read_jsonl`).
    """
    path = Path(path)
    line = json.dumps(record, sort_keys=True) + "\n"
    with open(path, "a", encoding="utf-8") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """All complete records of a journal; a torn final line is ignored."""
    path = Path(path)
    if not path.exists():
        return []
    out = []
    lines = path.read_text(encoding="utf-8").splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break  # torn by a crash mid-append
            raise ValueError(f"{path}: line {i + 1} is not JSON") from None
    return out
