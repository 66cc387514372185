"""One scan = one plain folder that loses nothing (see docs/scan-format.md).

The folder is assembled under a hidden staging name and renamed into
`scans/<YYYYMMDD>_<plant-id>_<n>/`, so a visible scan folder always has its scan.json.
Every file goes through temporary name + fsync + rename; images are renamed into place
before their manifest line is appended, so every listed image exists in full. A small
reserve file is kept so that, when the disk fills up, the final status can still be
written after the reserve is released.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import yaml

from station.atomic import read_jsonl, write_bytes_atomic, write_json_atomic
from station.scan.manifest import (ManifestError, append_record, check_name,
                                   image_relpath, json_default, latest, read_manifest, sha256_bytes,
                                   sha256_file)

FORMAT = 1
STATUSES = ("scanning", "complete", "incomplete", "failed")
Status = Literal["scanning", "complete", "incomplete", "failed"]
RESERVE_NAME = ".reserve"
RESERVE_BYTES = 256 * 1024
CALIBRATION_DIR = "calibration"  # copies of the calibration versions a scan uses
_SCAN_KEYS = ("format", "scan_id", "plant_id", "status", "profile", "station", "calibration",
              "started_at", "views", "cameras", "step_deg")


class ScanFolderError(ValueError):
    """A folder that is not a readable scan (names the file and what is wrong)."""


class ScanWriteError(OSError):
    """A scan file could not be written (disk full, I/O error); what was there is intact."""

    def __init__(self, err: int, message: str, filename: str):
        super().__init__(err, message, filename)
        self.message = message

    def __str__(self) -> str:
        return self.message


def sanitize_plant_id(plant_id: str) -> str:
    """Trim spaces, turn inner runs of spaces into '-', then refuse anything that is not a
    safe name. Only the ASCII space is tidied: a newline, tab or other control or
    Unicode space character is refused like any other unsafe character, never hidden."""
    if not isinstance(plant_id, str) or not plant_id.strip(" "):
        raise ValueError("plant id is empty: enter the plant's label before starting a scan")
    return check_name("plant id", "-".join(w for w in plant_id.split(" ") if w))


def _calibration_summary(calibration: dict) -> dict:
    cams = calibration.get("cameras") if isinstance(calibration, dict) else None
    summary: dict[str, Any] = {"file": "calibration.json"}
    if isinstance(cams, dict):
        summary["ids"] = {name: (c.get("id") if isinstance(c, dict) else c) for name, c in cams.items()}
    elif isinstance(calibration, dict) and isinstance(calibration.get("ids"), dict):
        summary["ids"] = dict(calibration["ids"])
    if isinstance(calibration, dict) and calibration.get("warnings"):
        summary["warnings"] = list(calibration["warnings"])
    return summary


def calibration_copy(data_dir, calibration_id: str) -> tuple[str, bytes]:
    """(path in the scan folder, exact bytes) of one stored calibration version, read from the
    data dir's store and checked, so the scan carries the numbers it was made with."""
    from station.calibration.store import CalibrationFileError, validate

    camera, sep, stem = str(calibration_id).partition("/")
    check_name("camera name", camera)
    if not sep or not stem or "/" in stem or stem.startswith("."):
        raise CalibrationFileError(f"calibration id {calibration_id!r}: expected <camera>/<timestamp>")
    src = Path(data_dir) / CALIBRATION_DIR / camera / f"{stem}.json"
    try:
        blob = src.read_bytes()
        data = json.loads(blob.decode("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CalibrationFileError(f"{src}: cannot read: {e}") from e
    validate(data, src)
    if data["id"] != calibration_id:
        raise CalibrationFileError(f"{src}: id: expected {calibration_id!r}, got {data['id']!r}")
    return f"{CALIBRATION_DIR}/{camera}/{stem}.json", blob


def calibration_record(data_dir, cameras: list[str], max_age_days: float,
                       now: float) -> tuple[dict, dict[str, bytes]]:
    """What a new scan records about its calibrations (calibration.json) and the byte-for-byte
    copies it carries ({path in the scan: bytes}), so the scan processes the same elsewhere."""
    from station.calibration.store import CalibrationFileError, calibration_status

    warnings, ids = calibration_status(data_dir, cameras, max_age_days, now)
    entries: dict[str, dict] = {}
    files: dict[str, bytes] = {}
    for n in cameras:
        entries[n] = {"id": ids.get(n)}
        if ids.get(n) is None:
            continue
        try:
            rel, blob = calibration_copy(data_dir, ids[n])
        except (CalibrationFileError, ValueError) as e:  # vanished or changed since the check
            warnings.append(f"camera {n}: calibration {ids[n]} cannot be copied into the scan ({e}); "
                            f"nominal lens and pose used")
            entries[n] = {"id": None}
            continue
        entries[n].update(file=rel, sha256=sha256_bytes(blob))
        files[rel] = blob
    return ({"cameras": entries, "warnings": list(warnings), "max_age_days": max_age_days,
             "checked_at": now}, files)


def _check_extra_path(rel: str) -> str:
    """A file a creator adds to a new scan: a relative path of safe names, not a core file."""
    parts = str(rel).split("/")
    if not parts or any(not p or p.startswith(".") or p == ".." for p in parts) or str(rel).startswith("/"):
        raise ValueError(f"scan file {rel!r}: expected a relative path of plain names")
    for p in parts:
        check_name("scan file name part", p)
    if rel in ("scan.json", "manifest.jsonl", "profile.yaml", "profile.scanned.yaml", "station.yaml",
               "calibration.json", "events.jsonl") or parts[0] in ("images", "stages"):
        raise ValueError(f"scan file {rel!r}: that name belongs to the scan folder itself")
    return rel


def _plain_yaml(root_key: str, obj: Any) -> bytes:
    """The config as loaded, under its root key, so `station config check` reads the copy back."""
    from station.schema import to_plain

    return yaml.safe_dump({root_key: to_plain(obj)}, sort_keys=False, allow_unicode=True).encode("utf-8")


def _reserve(path: Path) -> None:
    """Best effort: keep RESERVE_BYTES allocated so the final status fits on a full disk."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o644)
    except OSError:
        return
    try:
        try:
            os.posix_fallocate(fd, 0, RESERVE_BYTES)
        except OSError:
            os.ftruncate(fd, 0)
    finally:
        os.close(fd)


class ScanFolder:
    """A scan folder on disk; all state lives in its files (no cache to go stale)."""

    def __init__(self, path: Path):
        self.path = Path(path)

    # ---- creating and opening -------------------------------------------------------
    @classmethod
    def create(cls, data_dir: Path, plant_id: str, profile, station, calibration: dict,
               started_at: float, views: int, cameras: list[str],
               files: dict[str, bytes] | None = None) -> "ScanFolder":
        """`files` {relative path: bytes}: more files that must be there from the start (the
        calibration copies, a simulator's ground_truth.json), written inside the staging folder
        so that they appear together with scan.json."""
        plant = sanitize_plant_id(plant_id)
        files = {_check_extra_path(rel): bytes(blob) for rel, blob in (files or {}).items()}
        cameras = [check_name("camera name", c) for c in cameras]
        if not cameras:
            raise ValueError("a scan needs at least one camera")
        if int(views) < 1:
            raise ValueError(f"views must be >= 1, got {views}")
        scans = Path(data_dir) / "scans"
        scans.mkdir(parents=True, exist_ok=True)
        day = time.strftime("%Y%m%d", time.gmtime(started_at))
        staging = scans / f".creating-{plant}-{os.getpid()}-{time.monotonic_ns()}"
        try:
            staging.mkdir()
            step = float(profile.scan.step_deg)
            doc = {"format": FORMAT, "scan_id": None, "plant_id": plant, "status": "scanning",
                   "profile": profile.name, "station": station.name,
                   "calibration": _calibration_summary(calibration),
                   "started_at": float(started_at), "ended_at": None, "views": int(views),
                   "cameras": cameras, "step_deg": step, "resumes": 0}
            write_bytes_atomic(staging / "profile.yaml", _plain_yaml("profile", profile))
            write_bytes_atomic(staging / "station.yaml", _plain_yaml("station", station))
            write_bytes_atomic(staging / "calibration.json", (json.dumps(
                calibration, indent=2, sort_keys=True, default=json_default) + "\n").encode("utf-8"))
            write_bytes_atomic(staging / "manifest.jsonl", b"")
            for rel, blob in sorted(files.items()):
                (staging / rel).parent.mkdir(parents=True, exist_ok=True)
                write_bytes_atomic(staging / rel, blob)
            for cam in cameras:
                (staging / "images" / cam).mkdir(parents=True)
            for n in range(1, 100000):
                name = f"{day}_{plant}_{n}"
                if (scans / name).exists():
                    continue
                doc["scan_id"] = name
                write_json_atomic(staging / "scan.json", doc)
                try:
                    os.rename(staging, scans / name)  # fails if a (non-empty) scan took the name
                except OSError as e:
                    if e.errno in (errno.EEXIST, errno.ENOTEMPTY):
                        continue
                    raise
                break
            else:
                raise ValueError(f"no free scan number for {day}_{plant} in {scans}")
        except OSError as e:
            shutil.rmtree(staging, ignore_errors=True)
            raise ScanWriteError(e.errno or errno.EIO,
                                 f"cannot create a scan folder in {scans}: {e.strerror or e}",
                                 str(scans)) from e
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        folder = cls(scans / name)
        _reserve(folder.path / RESERVE_NAME)
        fd = os.open(scans, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        return folder

    @classmethod
    def open(cls, path) -> "ScanFolder":
        folder = cls(Path(path))
        folder.status()  # validates scan.json
        return folder

    @property
    def scan_id(self) -> str:
        return self.status()["scan_id"]

    # ---- scan.json --------------------------------------------------------------------
    def status(self) -> dict:
        f = self.path / "scan.json"
        try:
            text = f.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ScanFolderError(f"{f}: missing: {self.path} is not a scan folder") from None
        except (OSError, UnicodeDecodeError) as e:
            raise ScanFolderError(f"{f}: cannot read: {e}") from None
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as e:
            raise ScanFolderError(f"{f}: line {e.lineno} column {e.colno}: not valid JSON ({e.msg})") from None
        except RecursionError:
            raise ScanFolderError(f"{f}: not valid JSON (nested too deeply)") from None
        if not isinstance(doc, dict):
            raise ScanFolderError(f"{f}: expected a JSON object, got {type(doc).__name__}")
        missing = [k for k in _SCAN_KEYS if k not in doc]
        if missing:
            raise ScanFolderError(f"{f}: missing field(s): {', '.join(missing)}")
        if type(doc["format"]) is not int or doc["format"] != FORMAT:  # true and 1.0 equal 1
            raise ScanFolderError(f"{f}: format {doc['format']!r} is not supported (expected {FORMAT})")
        if doc["status"] not in STATUSES:
            raise ScanFolderError(f"{f}: status {doc['status']!r} is not one of {', '.join(STATUSES)}")
        if not (isinstance(doc["cameras"], list) and all(isinstance(c, str) for c in doc["cameras"])):
            raise ScanFolderError(f"{f}: 'cameras' must be a list of camera names, got {doc['cameras']!r}")
        for key, types in (("views", int), ("started_at", (int, float)), ("scan_id", str), ("plant_id", str),
                           ("step_deg", (int, float))):
            if not isinstance(doc[key], types) or isinstance(doc[key], bool):
                raise ScanFolderError(f"{f}: '{key}' has the wrong type ({type(doc[key]).__name__})")
        return doc

    def set_status(self, status: Status, **fields) -> None:
        if status not in STATUSES:
            raise ValueError(f"scan status must be one of {', '.join(STATUSES)}, got {status!r}")
        protected = set(_SCAN_KEYS) - {"status"}
        bad = sorted(protected & set(fields))
        if bad:
            raise ValueError(f"set_status cannot change {', '.join(bad)}")
        doc = self.status()
        doc.update(fields)
        doc["status"] = status
        doc["updated_at"] = time.time()
        if status == "scanning":
            doc["ended_at"] = None
        else:
            doc["ended_at"] = fields.get("ended_at", time.time())
            try:
                doc["captured"] = len(self.captured(verify_hash=False))
            except ManifestError as e:  # the status must still be written; verify reports the rest
                doc["captured"], doc["manifest_error"] = None, str(e)
            self._release_reserve()
        self._write(self.path / "scan.json", lambda p: write_json_atomic(p, doc))
        if status == "scanning":
            _reserve(self.path / RESERVE_NAME)

    def append_event(self, event: dict) -> None:
        rec = {"time": time.time(), **event}
        self._write(self.path / "events.jsonl", lambda p: append_record(p, rec))

    def events(self) -> list[dict]:
        return read_jsonl(self.path / "events.jsonl")

    # ---- views ------------------------------------------------------------------------
    def write_view(self, camera: str, view: int, angle_deg: float, image: np.ndarray,
                   meta: dict | None = None) -> Path:
        meta = dict(meta or {})
        doc = self.status()
        if camera not in doc["cameras"]:
            raise ValueError(f"camera {camera!r} is not one of this scan's cameras {doc['cameras']}")
        if not 0 <= int(view) < doc["views"]:
            raise ValueError(f"view {view} is out of range 0..{doc['views'] - 1}")
        if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3
                and image.shape[2] == 3):
            raise ValueError(f"expected an HxWx3 uint8 RGB image, got "
                             f"{getattr(image, 'dtype', type(image))} {getattr(image, 'shape', '')}")
        try:
            json.dumps(meta, default=json_default)
        except (TypeError, ValueError) as e:
            raise ValueError(f"view metadata for {camera} view {view} is not JSON-serialisable: {e}") from None
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[:, :, ::-1]))
        if not ok:
            raise ValueError(f"PNG encoding failed for {camera} view {view}")
        data = buf.tobytes()
        rel = image_relpath(camera, view)
        core = {"camera": camera, "view": int(view), "angle_deg": float(angle_deg), "image": rel,
                "sha256": sha256_bytes(data), "width": int(image.shape[1]), "height": int(image.shape[0])}
        # metadata may repeat a core field (a camera's frame meta carries width/height) only
        # with the same value: the manifest must not contradict the image
        clash = sorted(k for k in set(meta) & set(core) if meta.pop(k) != core[k])
        if clash:
            raise ValueError(f"view metadata contradicts the image record: {', '.join(clash)}")
        target = self.path / rel
        self._write(target, lambda p: write_bytes_atomic(p, data))
        record = {**core, "time": time.time(), **meta}
        try:
            self._write(self.path / "manifest.jsonl", lambda p: append_record(p, record))
        except ScanWriteError:
            # the caller is told this view was not captured: do not leave it half-listed
            target.unlink(missing_ok=True)
            raise
        return target

    def manifest(self) -> list[dict]:
        return read_manifest(self.path / "manifest.jsonl")

    def captured(self, verify_hash: bool = True) -> set[tuple[str, int]]:
        """(camera, view) pairs whose latest manifest record points at an existing image
        (and, with verify_hash, one whose sha256 matches)."""
        out = set()
        for key, rec in latest(self.manifest()).items():
            f = self.path / rec["image"]
            if not f.is_file():
                continue
            if verify_hash and sha256_file(f) != rec["sha256"]:
                continue
            out.add(key)
        return out

    def missing(self, verify_hash: bool = True) -> list[tuple[str, int]]:
        doc = self.status()
        have = self.captured(verify_hash)
        return [(c, v) for v in range(doc["views"]) for c in doc["cameras"] if (c, v) not in have]

    def first_missing_view(self, verify_hash: bool = True) -> int | None:
        miss = self.missing(verify_hash)
        return min(v for _, v in miss) if miss else None

    # ---- processing with another profile ----------------------------------------------
    def reprofile(self, profile) -> bool:
        """Process this scan from now on with `profile`'s processing sections (`reconstruct`,
        `traits`; name and description with them); the capture sections (`scan`, `settle`,
        `capture`, `calibration_max_age_days`) stay as scanned, since they describe how the
        images were made. The copy made at capture is kept once as profile.scanned.yaml,
        never overwritten. Why: a profile's processing is improved after scans were made,
        and the scans should be measurable by it; profile.yaml stays the record of what the
        stages used. Returns whether profile.yaml changed. Raises ScanFolderError for a
        profile of another species (its traits would not be this plant's)."""
        import dataclasses

        from station.config import load_profile

        used = self.path / "profile.yaml"
        before = used.read_bytes()
        current = load_profile(used)
        if profile.species != current.species:
            raise ScanFolderError(f"{used}: species: the scan is of {current.species}, "
                                  f"the profile {profile.name!r} is for {profile.species}")
        merged = dataclasses.replace(profile, scan=current.scan, settle=current.settle, capture=current.capture,
                                     calibration_max_age_days=current.calibration_max_age_days)
        data = _plain_yaml("profile", merged)
        if data == before:
            return False
        kept = self.path / "profile.scanned.yaml"
        if not kept.exists():
            self._write(kept, lambda f: write_bytes_atomic(f, before))
        self._write(used, lambda f: write_bytes_atomic(f, data))
        return True

    # ---- internals --------------------------------------------------------------------
    def _release_reserve(self) -> None:
        (self.path / RESERVE_NAME).unlink(missing_ok=True)

    def _write(self, path: Path, do) -> None:
        """Run one write; turn an OSError into ScanWriteError, freeing the reserve on ENOSPC."""
        try:
            do(path)
        except OSError as e:
            full = e.errno in (errno.ENOSPC, errno.EDQUOT)
            if full:
                self._release_reserve()
            what = "disk full" if full else "write failed"
            rel = path.relative_to(self.path) if path.is_relative_to(self.path) else path
            raise ScanWriteError(e.errno or errno.EIO,
                                 f"scan {self.path.name}: cannot write {rel}: {what} "
                                 f"({e.strerror or e}); files written before are intact",
                                 str(path)) from e

    def __repr__(self) -> str:
        return f"ScanFolder({str(self.path)!r})"


def find_interrupted(data_dir: Path) -> list[ScanFolder]:
    """Scans whose scan.json still says "scanning" (left by a crash or power loss), oldest
    first. Unreadable folders are skipped here (`station.scan.resume.survey` lists them)."""
    out = []
    scans = Path(data_dir) / "scans"
    if not scans.is_dir():
        return out
    for d in sorted(scans.iterdir()):
        if d.name.startswith(".") or not d.is_dir():
            continue
        try:
            doc = ScanFolder(d).status()
        except ScanFolderError:
            continue
        if doc["status"] == "scanning":
            out.append((doc["started_at"], d.name, ScanFolder(d)))
    return [f for _, _, f in sorted(out, key=lambda t: (t[0], t[1]))]


__all__ = ["ScanFolder", "ScanFolderError", "ScanWriteError", "ManifestError", "find_interrupted",
           "sanitize_plant_id", "calibration_copy", "calibration_record", "CALIBRATION_DIR", "STATUSES"]
