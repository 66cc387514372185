"""Picking up a scan that a crash or power loss interrupted.

At start-up the daemon calls `find_interrupted`, then for each scan either
`begin_resume` (after re-homing, continue from `first_missing_view`) or
`close_incomplete`. Both first `recover` the folder: temporary files from a write that
never finished are removed, a torn manifest line is cut off, and an image that was
renamed into place but whose manifest line was lost is listed again (so no written
image is ever lost). An image whose bytes no longer match its manifest line, or an
unlisted file that is not a readable PNG, is moved aside under `rejected/` (evidence is
never deleted) and recorded, so the view counts as missing and is captured again.
"""

from __future__ import annotations

import errno
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import cv2

from station.scan.folder import ScanFolder, ScanFolderError, ScanWriteError, find_interrupted
from station.scan.manifest import (append_record, image_relpath, latest, repair_tail,
                                   sha256_file)

__all__ = ["Recovery", "recover", "begin_resume", "close_incomplete", "cleanup_staging",
           "find_interrupted"]


@dataclass
class Recovery:
    """What `recover` found and fixed in one folder."""

    scan_id: str
    removed_temp: list[str] = field(default_factory=list)
    torn_manifest_line: bool = False
    relisted: list[str] = field(default_factory=list)
    # images set aside: {"image", "moved_to", "problem"}; each view is captured again
    rejected: list[dict] = field(default_factory=list)
    lost: list[str] = field(default_factory=list)  # listed images whose file is gone
    first_missing_view: int | None = None
    captured: int = 0

    def as_dict(self) -> dict:
        return {"scan_id": self.scan_id, "removed_temp": self.removed_temp,
                "torn_manifest_line": self.torn_manifest_line, "relisted": self.relisted,
                "rejected": self.rejected, "lost": self.lost,
                "first_missing_view": self.first_missing_view, "captured": self.captured}


def _is_temp(p: Path) -> bool:
    return p.name.startswith(".") and ".tmp-" in p.name


def _set_aside(folder: ScanFolder, rel: str, problem: str) -> dict:
    """Move a bad image to rejected/<rel> (numbered if one is there already): it is
    evidence, and out of images/ it can neither be read as the view nor overwritten."""
    src = folder.path / rel
    dest = folder.path / "rejected" / rel
    n = 1
    while dest.exists():
        n += 1
        dest = folder.path / "rejected" / Path(rel).with_name(f"{Path(rel).stem}.{n}{Path(rel).suffix}")
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.rename(src, dest)
        for d in {src.parent, dest.parent}:
            fd = os.open(d, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
    except OSError as e:  # never re-capture over evidence that could not be kept
        raise ScanWriteError(e.errno or errno.EIO, f"scan {folder.path.name}: cannot move the bad image "
                             f"{rel} to rejected/: {e.strerror or e}", str(src)) from e
    return {"image": rel, "moved_to": dest.relative_to(folder.path).as_posix(), "problem": problem}


def recover(folder: ScanFolder) -> Recovery:
    doc = folder.status()
    rep = Recovery(scan_id=doc["scan_id"])
    for p in sorted(folder.path.rglob(".*")):
        if p.is_file() and _is_temp(p):
            p.unlink()
            rep.removed_temp.append(str(p.relative_to(folder.path)))
    rep.torn_manifest_line = repair_tail(folder.path / "manifest.jsonl")
    listed = latest(folder.manifest())
    # a listed image counts only if its bytes are the ones listed (docs/scan-format.md)
    for (cam, view), rec in sorted(listed.items()):
        f = folder.path / rec["image"]
        if not f.is_file():
            rep.lost.append(rec["image"])
            continue
        digest = sha256_file(f)
        if digest != rec["sha256"]:
            rep.rejected.append(_set_aside(folder, rec["image"], f"sha256 {digest[:12]}... does not match "
                                           f"the manifest's {str(rec['sha256'])[:12]}..."))
    step = float(doc.get("step_deg") or 0.0)
    for cam in doc["cameras"]:
        for view in range(doc["views"]):
            rel = image_relpath(cam, view)
            f = folder.path / rel
            rec = listed.get((cam, view))
            if not f.is_file() or (rec is not None and rec["image"] == rel):
                continue
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            if img is None:  # unlisted and not a readable PNG: set aside, captured again
                rep.rejected.append(_set_aside(folder, rel, "not listed and not a readable PNG"))
                continue
            append_record(folder.path / "manifest.jsonl", {
                "camera": cam, "view": view, "angle_deg": view * step, "image": rel,
                "sha256": sha256_file(f), "width": int(img.shape[1]), "height": int(img.shape[0]),
                "time": f.stat().st_mtime, "recovered": True})
            rep.relisted.append(rel)
    rep.first_missing_view = folder.first_missing_view()
    rep.captured = len(folder.captured(verify_hash=False))
    return rep


def begin_resume(folder: ScanFolder, reason: str = "restart after interruption") -> Recovery:
    """Recover, mark the scan as scanning again and journal the resume; the caller re-homes
    and continues from `.first_missing_view` (None: every view is there, just close it)."""
    rep = recover(folder)
    doc = folder.status()
    folder.set_status("scanning", resumes=int(doc.get("resumes", 0)) + 1, message=None)
    folder.append_event({"event": "resume", "reason": reason, **rep.as_dict()})
    return rep


def close_incomplete(folder: ScanFolder, reason: str) -> Recovery:
    """Recover and close the scan: "complete" if every view turned out to be there,
    else "incomplete" with the reason."""
    rep = recover(folder)
    status = "complete" if rep.first_missing_view is None else "incomplete"
    folder.append_event({"event": "closed", "status": status, "reason": reason, **rep.as_dict()})
    folder.set_status(status, message=reason)
    return rep


def cleanup_staging(data_dir: Path) -> list[str]:
    """Remove half-created scan folders (`scans/.creating-*`): they never held images."""
    scans = Path(data_dir) / "scans"
    removed = []
    if scans.is_dir():
        for d in scans.glob(".creating-*"):
            shutil.rmtree(d, ignore_errors=True)
            removed.append(d.name)
    return removed


def survey(data_dir: Path) -> list[tuple[Path, str]]:
    """Folders under scans/ that are not readable scans, with the reason (for `station status`)."""
    scans = Path(data_dir) / "scans"
    bad = []
    if scans.is_dir():
        for d in sorted(scans.iterdir()):
            if d.name.startswith(".") or not d.is_dir():
                continue
            try:
                ScanFolder(d).status()
            except ScanFolderError as e:
                bad.append((d, str(e)))
    return bad
