"""The scan manifest: an append-only journal with one JSON line per captured view.

The manifest is the index of a scan: an image counts as captured once its line is here
(the image itself is renamed into place *before* its line is appended, so a listed
image always exists in full). A crash mid-append can leave a torn last line; readers
skip it and writers cut it off before appending, so a torn tail never glues onto the
next record. A write that fails (disk full) is rolled back to the previous length.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path

CORE_KEYS = ("camera", "view", "angle_deg", "image", "sha256", "width", "height", "time")
REQUIRED_KEYS = ("camera", "view", "image", "sha256")
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


class ManifestError(ValueError):
    """A manifest line that is not a valid record (names the file and the line)."""


def check_name(kind: str, name: str) -> str:
    """A plant id or camera name that is safe as one path component, or a ValueError."""
    if not isinstance(name, str) or not _SAFE_NAME.fullmatch(name):  # `$` would allow a final \n
        raise ValueError(f"{kind} {name!r} is not usable in a folder name: use 1-64 letters, digits, "
                         f"'.', '_' or '-', starting with a letter or digit")
    return name


def image_relpath(camera: str, view: int) -> str:
    return f"images/{check_name('camera name', camera)}/view_{int(view):03d}.png"


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _check_record(path: Path, lineno: int, rec: object) -> dict:
    if not isinstance(rec, dict):
        raise ManifestError(f"{path}: line {lineno}: expected a JSON object, got {type(rec).__name__}")
    missing = [k for k in REQUIRED_KEYS if k not in rec]
    if missing:
        raise ManifestError(f"{path}: line {lineno}: missing field(s) {', '.join(missing)}")
    if not isinstance(rec["camera"], str) or not isinstance(rec["image"], str):
        raise ManifestError(f"{path}: line {lineno}: 'camera' and 'image' must be strings")
    if not isinstance(rec["view"], int) or isinstance(rec["view"], bool) or rec["view"] < 0:
        raise ManifestError(f"{path}: line {lineno}: 'view' must be a non-negative integer, got {rec['view']!r}")
    image = rec["image"]
    if image.startswith("/") or ".." in Path(image).parts:
        raise ManifestError(f"{path}: line {lineno}: 'image' must be a path inside the scan folder, got {image!r}")
    return rec


def read_manifest(path: str | os.PathLike) -> list[dict]:
    """Every complete record, in order. A torn last line (no newline, not JSON) is skipped;
    garbage anywhere else raises ManifestError naming the line."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return []
    lines = raw.split(b"\n")
    out = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        last = i == len(lines) - 1  # no newline after it: the append may have been cut short
        try:
            rec = json.loads(line.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
            if last:
                break
            raise ManifestError(f"{path}: line {i + 1} is not JSON") from None
        out.append(_check_record(path, i + 1, rec))
    return out


def repair_tail(path: str | os.PathLike) -> bool:
    """Cut a torn last line (one not ended by a newline) off the journal; True if cut."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDWR)
    except FileNotFoundError:
        return False
    try:
        size = os.fstat(fd).st_size
        if size == 0:
            return False
        os.lseek(fd, size - 1, os.SEEK_SET)
        if os.read(fd, 1) == b"\n":
            return False
        # find the last newline: everything after it is the torn record
        pos, keep = size, 0
        while pos > 0:
            step = min(65536, pos)
            pos -= step
            os.lseek(fd, pos, os.SEEK_SET)
            chunk = os.read(fd, step)
            j = chunk.rfind(b"\n")
            if j >= 0:
                keep = pos + j + 1
                break
        os.ftruncate(fd, keep)
        os.fsync(fd)
        return True
    finally:
        os.close(fd)


def json_default(obj):
    """numpy scalars and arrays, paths: what per-view metadata carries besides plain JSON."""
    if hasattr(obj, "tolist"):  # numpy scalar or array
        return obj.tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")


def append_record(path: str | os.PathLike, record: dict) -> None:
    """Append one line and fsync; on failure (ENOSPC...) truncate back, then re-raise."""
    path = Path(path)
    repair_tail(path)
    line = (json.dumps(record, sort_keys=True, default=json_default) + "\n").encode("utf-8")
    new = not path.exists()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        before = os.fstat(fd).st_size
        try:
            view = memoryview(line)
            while view:
                n = os.write(fd, view)
                view = view[n:]
            os.fsync(fd)
        except OSError:
            try:
                os.ftruncate(fd, before)
            except OSError:
                pass  # the reader still skips a torn tail
            raise
    finally:
        os.close(fd)
    if new:  # a journal's first line: make its directory entry durable too
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def latest(records: list[dict]) -> dict[tuple[str, int], dict]:
    """The last record for each (camera, view): a view re-captured on resume wins."""
    out: dict[tuple[str, int], dict] = {}
    for rec in records:
        out[(rec["camera"], rec["view"])] = rec
    return out
