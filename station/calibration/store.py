"""Versioned calibration files: `<data_dir>/calibration/<camera>/<timestamp>.json`.

A calibration is never overwritten: each routine writes a new version that carries
forward what the camera's latest version knew (intrinsics, axis, scale) plus its own
section, and names its parent. Scans record the id (`<camera>/<timestamp>`) they used, so
any result traces back to the exact numbers. See docs/calibration-format.md.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from station.atomic import write_bytes_new
from station.camera_model import Intrinsics, Pose

log = logging.getLogger(__name__)

FORMAT = "station.calibration"
VERSION = 1
TS_FORMAT = "%Y%m%dT%H%M%S.%fZ"


class CalibrationFileError(ValueError):
    """A stored calibration file that cannot be used; the message names file and field."""


def _utc(now: datetime | float | None) -> datetime:
    if now is None:
        return datetime.now(timezone.utc)
    if isinstance(now, (int, float)):
        return datetime.fromtimestamp(float(now), timezone.utc)
    return now if now.tzinfo else now.replace(tzinfo=timezone.utc)


def camera_dir(data_dir: str | os.PathLike, camera: str) -> Path:
    if not camera or "/" in camera or camera.startswith("."):
        raise ValueError(f"camera name {camera!r} cannot be a folder name")
    return Path(data_dir) / "calibration" / camera


@dataclass
class StoredCalibration:
    """One version of one camera's calibration, as read back."""

    id: str
    path: Path
    data: dict

    @property
    def created(self) -> datetime:
        return datetime.strptime(self.data["created_utc"], "%Y-%m-%dT%H:%M:%S.%fZ").replace(tzinfo=timezone.utc)

    @property
    def intrinsics(self) -> Intrinsics | None:
        d = self.data.get("intrinsics")
        return Intrinsics.from_dict(d) if d else None

    @property
    def pose_at_zero(self) -> Pose | None:
        """World (plant frame at encoder 0) -> camera, if the turntable was calibrated."""
        tt = self.data.get("turntable")
        return Pose.from_dict(tt["pose_at_zero"]) if tt else None

    @property
    def angle_sign(self) -> float:
        """+1 when the plant turns by +a about +y as the encoder reads a (`turntable.direction`
        "ccw", the default of files without it), -1 for a clockwise table."""
        tt = self.data.get("turntable") or {}
        return -1.0 if tt.get("direction") == "cw" else 1.0

    def pose_at(self, encoder_deg: float) -> Pose:
        """The camera's pose in the plant's frame with the table at `encoder_deg`."""
        p = self.pose_at_zero
        if p is None:
            raise CalibrationFileError(f"{self.path}: turntable: camera {self.data.get('camera')} has no "
                                       f"turntable calibration; run `station calibrate turntable`")
        return p.compose_turntable(self.angle_sign * encoder_deg)


def _require(d: dict, key: str, typ, path: Path, prefix: str = ""):
    if key not in d:
        raise CalibrationFileError(f"{path}: {prefix}{key}: missing")
    if not isinstance(d[key], typ):
        raise CalibrationFileError(f"{path}: {prefix}{key}: expected {getattr(typ, '__name__', typ)}, "
                                   f"got {type(d[key]).__name__}")
    return d[key]


def validate(data, path: Path) -> dict:
    """Check the fields a reader relies on; raise CalibrationFileError naming the field."""
    if not isinstance(data, dict):
        raise CalibrationFileError(f"{path}: expected a JSON object, got {type(data).__name__}")
    if data.get("format") != FORMAT:
        raise CalibrationFileError(f"{path}: format: expected {FORMAT!r}, got {data.get('format')!r}")
    v = _require(data, "version", int, path)
    if v > VERSION:
        raise CalibrationFileError(f"{path}: version: {v} is newer than this software reads ({VERSION})")
    _require(data, "camera", str, path)
    _require(data, "id", str, path)
    created = _require(data, "created_utc", str, path)
    try:
        datetime.strptime(created, "%Y-%m-%dT%H:%M:%S.%fZ")
    except ValueError as e:
        raise CalibrationFileError(f"{path}: created_utc: expected YYYY-MM-DDTHH:MM:SS.ffffffZ, got {created!r}") from e
    intr = data.get("intrinsics")
    if intr is not None:
        if not isinstance(intr, dict):
            raise CalibrationFileError(f"{path}: intrinsics: expected an object")
        for k in ("width", "height", "fx", "fy", "cx", "cy"):
            x = _require(intr, k, (int, float), path, "intrinsics.")
            if k in ("fx", "fy", "width", "height") and not x > 0:
                raise CalibrationFileError(f"{path}: intrinsics.{k}: expected > 0, got {x}")
        dist = _require(intr, "dist", list, path, "intrinsics.")
        if len(dist) != 5 or not all(isinstance(x, (int, float)) for x in dist):
            raise CalibrationFileError(f"{path}: intrinsics.dist: expected 5 numbers [k1,k2,p1,p2,k3]")
    tt = data.get("turntable")
    if tt is not None:
        pz = _require(tt, "pose_at_zero", dict, path, "turntable.")
        R, t = pz.get("R"), pz.get("t")
        if not (isinstance(R, list) and len(R) == 3 and all(isinstance(r, list) and len(r) == 3 for r in R)):
            raise CalibrationFileError(f"{path}: turntable.pose_at_zero.R: expected 3 x 3 numbers")
        if not (isinstance(t, list) and len(t) == 3):
            raise CalibrationFileError(f"{path}: turntable.pose_at_zero.t: expected 3 numbers")
        if tt.get("direction", "ccw") not in ("ccw", "cw"):
            raise CalibrationFileError(f"{path}: turntable.direction: expected 'ccw' or 'cw', "
                                       f"got {tt.get('direction')!r}")
    return data


def load_calibration(path: str | os.PathLike) -> StoredCalibration:
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationFileError(f"{path}: cannot read: {e}") from e
    except json.JSONDecodeError as e:
        raise CalibrationFileError(f"{path}:{e.lineno}: not valid JSON: {e.msg}") from e
    validate(data, path)
    return StoredCalibration(data["id"], path, data)


def _serial(stem: str) -> int:
    """`<timestamp>-<n>`: the n-th version written within the same microsecond."""
    tail = stem.rsplit("-", 1)
    return int(tail[1]) if len(tail) == 2 and tail[1].isdigit() else 0


def list_calibrations(data_dir, camera: str) -> tuple[list[StoredCalibration], list[str]]:
    """(valid versions oldest first, problems with the files that were skipped)."""
    d = camera_dir(data_dir, camera)
    good, bad = [], []
    if not d.is_dir():
        return good, bad
    for p in sorted(d.glob("*.json")):
        try:
            good.append(load_calibration(p))
        except CalibrationFileError as e:
            log.warning("skipping calibration file: %s", e)
            bad.append(str(e))
    good.sort(key=lambda c: (c.data["created_utc"], _serial(c.path.stem)))
    return good, bad


def latest_calibration(data_dir, camera: str) -> StoredCalibration | None:
    """The newest readable version for `camera`, or None (unreadable files are skipped)."""
    good, _ = list_calibrations(data_dir, camera)
    return good[-1] if good else None


def calibration_status(data_dir, cameras, max_age_days: float,
                       now: datetime | float | None = None) -> tuple[list[str], dict[str, str | None]]:
    """What the scan daemon asks before a scan: (warnings, {camera: calibration id or None}).

    Warns when a camera has no calibration, no turntable calibration, one older than
    `max_age_days` (the profile's limit), or unreadable files in its folder."""
    now_dt = _utc(now)
    warnings: list[str] = []
    ids: dict[str, str | None] = {}
    for cam in cameras:
        name = getattr(cam, "name", cam)
        good, bad = list_calibrations(data_dir, name)
        for b in bad:
            warnings.append(f"camera {name}: unreadable calibration file skipped ({b})")
        if not good:
            ids[name] = None
            warnings.append(f"camera {name}: no calibration: run `station calibrate camera --camera {name}` "
                            f"and `station calibrate turntable`")
            continue
        c = good[-1]
        ids[name] = c.id
        age = (now_dt - c.created).total_seconds() / 86400.0
        if age > max_age_days:
            warnings.append(f"camera {name}: calibration {c.id} is {age:.0f} days old, the profile allows "
                            f"{max_age_days:g}: calibrate again")
        if c.data.get("intrinsics") is None:
            warnings.append(f"camera {name}: calibration {c.id} has no intrinsics: run `station calibrate camera`")
        if c.data.get("turntable") is None:
            warnings.append(f"camera {name}: calibration {c.id} has no turntable axis: run "
                            f"`station calibrate turntable`")
    return warnings, ids


def save_calibration(data_dir, camera: str, kind: str, sections: dict, station: str = "",
                     now: datetime | float | None = None, carry_forward: bool = True,
                     extra_files: dict[str, bytes] | None = None) -> StoredCalibration:
    """Write a new version for `camera` with `sections` (e.g. {"intrinsics": ..., "camera_calibration":
    ...}) on top of the latest version's sections; `extra_files` {suffix: bytes} (PNG, report)
    go next to it as `<timestamp>.<suffix>`. Returns what was stored."""
    d = camera_dir(data_dir, camera)
    d.mkdir(parents=True, exist_ok=True)
    parent = latest_calibration(data_dir, camera) if carry_forward else None
    body: dict = {}
    if parent is not None:
        for k in ("intrinsics", "camera_calibration", "turntable", "scale", "sim"):
            if k in parent.data:
                body[k] = parent.data[k]
    body.update(sections)
    t = _utc(now)
    for n in range(1000):
        stem = t.strftime(TS_FORMAT) + (f"-{n}" if n else "")
        path = d / f"{stem}.json"
        if not path.exists():
            break
    cid = f"{camera}/{stem}"
    files = {f"{stem}.{suffix}": blob for suffix, blob in (extra_files or {}).items()}
    data = {"format": FORMAT, "version": VERSION, "id": cid, "camera": camera, "station": station,
            "kind": kind, "created_utc": t.strftime("%Y-%m-%dT%H:%M:%S.%fZ"),
            "parent": parent.id if parent else None, "files": sorted(files), **body}
    validate(data, path)
    for name, blob in files.items():
        write_bytes_new(d / name, blob)
    write_bytes_new(path, (json.dumps(data, indent=2, sort_keys=True) + "\n").encode("utf-8"))
    return StoredCalibration(cid, path, data)
