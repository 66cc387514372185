"""Scan folders on shared storage: where a farm worker finds a scan and writes back.

A scan folder is self-contained (images, manifest, station file, profile, calibration
copies), so a worker anywhere can process it. Two kinds of root:

- a path every machine mounts: the worker works in place; stage outputs are written
  with the same temporary-name + fsync + rename rules as on the station;
- an object store (s3:// through fsspec + s3fs): the worker copies the scan to a
  private temporary folder, runs the stages there and puts each stage's files back as
  it finishes, outputs first and `<stage>.json` last (one PUT is atomic: a reader sees
  the old object or the whole new one), so the JSON marks a stage as finished.

A location is refused unless it lies inside a configured root, and any '..' (or '.')
segment is refused before anything is resolved: a task must not steer a worker
outside the storage.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from station.atomic import write_bytes_atomic
from station.processing.urls import StorageURL, parse_storage_url


class LocationRefused(ValueError):
    """A task named a scan outside the storage roots, or a path with '..'."""


def _segments(loc: str) -> list[str]:
    body = loc.split("://", 1)[1] if "://" in loc else loc
    return body.split("/")


def check_location(location: str, roots: list[StorageURL]) -> StorageURL:
    """The root that holds `location`; LocationRefused if none does (or it has '..')."""
    if not isinstance(location, str) or not location:
        raise LocationRefused(f"scan location must be a non-empty string, got {location!r}")
    if any(p in ("..", ".") for p in _segments(location)) or "\x00" in location:
        raise LocationRefused(f"scan location {location!r}: '.' and '..' are not allowed")
    if not roots:
        raise LocationRefused(f"scan location {location!r}: this worker has no storage roots configured")
    for root in roots:
        if root.kind == "path" and location.startswith("/"):
            real, base = Path(location).resolve(), Path(root.root).resolve()
            if real != base and real.is_relative_to(base):  # symlinks out of the root are refused too
                return root
        elif root.kind == "s3" and location.startswith(root.root + "/") and len(location) > len(root.root) + 1:
            return root
    raise LocationRefused(f"scan location {location!r} is outside the storage roots "
                          f"({', '.join(r.root for r in roots)})")


def _fs(root: StorageURL):
    import fsspec

    # no cached instance or listings: the station must see what a worker has just put
    return fsspec.filesystem("s3", skip_instance_cache=True, use_listings_cache=False, **root.fs_options())


def _bare(loc: str) -> str:
    return loc[len("s3://"):] if loc.startswith("s3://") else loc


def _files(d: Path) -> list[Path]:
    return sorted(p for p in d.rglob("*") if p.is_file() and ".tmp-" not in p.name)


def publish(scan_dir: Path, root: StorageURL, station: str) -> str:
    """Put a station's scan folder on the storage; returns its location. A scan already
    under a path root is used where it is; otherwise it is copied to
    <root>/<station>/<scan_id> (idempotent: a second publish replaces the same files)."""
    scan_dir = Path(scan_dir).resolve()
    if root.kind == "path":
        base = Path(root.root).resolve()
        if scan_dir.is_relative_to(base) and scan_dir != base:
            return str(scan_dir)
        dest = base / station / scan_dir.name
        tmp = dest.with_name(f".{dest.name}.tmp-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(scan_dir, tmp, ignore=shutil.ignore_patterns(".*.tmp-*"))
        if dest.exists():
            shutil.rmtree(dest)
        os.rename(tmp, dest)
        return str(dest)
    fs = _fs(root)
    dest = f"{root.root}/{station}/{scan_dir.name}"
    rels = [p.relative_to(scan_dir).as_posix() for p in _files(scan_dir)]
    # scan.json last: a reader that finds it finds every image it names
    rels.sort(key=lambda r: r == "scan.json")
    for rel in rels:
        fs.put_file(str(scan_dir / rel), _bare(f"{dest}/{rel}"))
    return dest


def fetch_stages(location: str, root: StorageURL, scan_dir: Path) -> list[str]:
    """Bring a processed scan's stages/ back into the station's own folder (atomically,
    each stage's JSON after its outputs); returns the files copied."""
    scan_dir = Path(scan_dir)
    if root.kind == "path":
        src = Path(location) / "stages"
        if src.resolve() == (scan_dir / "stages").resolve() or not src.is_dir():
            return []
        rels = [p.relative_to(src).as_posix() for p in _files(src)]
        rels.sort(key=lambda r: r.endswith(".json"))
        for rel in rels:
            write_bytes_atomic(scan_dir / "stages" / rel, (src / rel).read_bytes())
        return rels
    fs = _fs(root)
    prefix = _bare(f"{location}/stages")
    found = fs.find(prefix) if fs.exists(prefix) else []
    rels = sorted(f[len(prefix) + 1:] for f in found)
    rels.sort(key=lambda r: r.endswith(".json"))
    for rel in rels:
        write_bytes_atomic(scan_dir / "stages" / rel, fs.cat_file(f"{prefix}/{rel}"))
    return rels


class WorkCopy:
    """The folder a worker runs the stages in, and how a finished stage goes back."""

    def __init__(self, location: str, root: StorageURL, path: Path):
        self.location, self.root, self.path = location, root, path
        self._seen = self._snapshot()

    def _snapshot(self) -> dict[str, tuple[int, int]]:
        d = self.path / "stages"
        return {p.relative_to(d).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns)
                for p in _files(d)} if d.is_dir() else {}

    def push_stage(self, stage: str) -> list[str]:
        """Put the files the stage wrote back on the storage (outputs, then its JSON)."""
        now = self._snapshot()
        changed = sorted(r for r, sig in now.items() if self._seen.get(r) != sig)
        self._seen = now
        if self.root.kind == "path":
            return changed  # written in place, atomically, by the stage itself
        changed.sort(key=lambda r: r == f"{stage}.json")
        fs = _fs(self.root)
        for rel in changed:
            fs.put_file(str(self.path / "stages" / rel), _bare(f"{self.location}/stages/{rel}"))
        return changed


@contextmanager
def work_copy(location: str, roots: list[StorageURL]) -> Iterator[WorkCopy]:
    """Check the location, then give the folder to work in (in place, or a private copy)."""
    root = check_location(location, roots)
    if root.kind == "path":
        yield WorkCopy(location, root, Path(location).resolve())
        return
    fs = _fs(root)
    tmp = Path(tempfile.mkdtemp(prefix="station-farm-"))
    try:
        local = tmp / location.rstrip("/").rsplit("/", 1)[1]
        src = _bare(location)
        if not fs.exists(f"{src}/scan.json"):
            raise FileNotFoundError(f"{location}/scan.json: missing: not a scan folder on the storage")
        for f in fs.find(src):
            rel = f[len(src) + 1:]
            (local / rel).parent.mkdir(parents=True, exist_ok=True)
            fs.get_file(f, str(local / rel))
        yield WorkCopy(location, root, local)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def roots_from(urls: list[str]) -> list[StorageURL]:
    return [parse_storage_url(u) for u in urls]
