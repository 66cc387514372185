"""Every image's camera, from the scan folder alone.

Why from the folder: a scan carries copies of the calibration versions it was made with
(`calibration/<camera>/<timestamp>.json`, listed in `calibration.json`), so a stage never
opens the data dir's calibration store and a scan copied to another machine, or processed
again years later, gets the same cameras. A camera with no calibration (or a scan made
before the copies existed) gets the station file's nominal lens and pose, with a warning.
See docs/scan-format.md ("Cameras of a scan").
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from station.camera_model import CameraModel, Intrinsics, Pose, rotation_y
from station.scan.folder import ScanFolder, ScanFolderError
from station.scan.manifest import ManifestError, latest, sha256_file

SOURCES = ("calibrated", "nominal", "sfm")


class ScanCamerasError(ScanFolderError):
    """A calibration copy or record that cannot give a camera (names the file and field)."""


@dataclass(frozen=True)
class ViewCamera:
    """One image and the camera that took it, in the plant frame at its encoder angle."""

    camera: str  # station camera name, e.g. "front", "oblique"
    view: int  # view index of the manifest
    image_path: Path  # absolute path of the image file
    encoder_deg: float  # the manifest's encoder reading for this capture
    model: CameraModel  # intrinsics scaled to the image's size; pose world (plant frame) -> camera
    calibration_id: str | None
    source: str  # "calibrated" | "nominal" ("sfm" is set later by the SfM stage)
    warnings: tuple[str, ...]


@dataclass(frozen=True)
class _CameraBase:
    """A camera before the turntable turns: intrinsics at their own size, pose at encoder 0."""

    intrinsics: Intrinsics
    pose_at_zero: Pose
    calibration_id: str | None
    source: str
    warnings: tuple[str, ...]
    angle_sign: float = 1.0  # -1 for a clockwise table (the calibration's turntable.direction)


def _read_calibration_record(folder: ScanFolder) -> dict:
    f = folder.path / "calibration.json"
    try:
        doc = json.loads(f.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScanCamerasError(f"{f}: missing: the scan has no calibration record") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ScanCamerasError(f"{f}: cannot read: {e}") from None
    except json.JSONDecodeError as e:
        raise ScanCamerasError(f"{f}: line {e.lineno}: not valid JSON ({e.msg})") from None
    if not isinstance(doc, dict):
        raise ScanCamerasError(f"{f}: expected a JSON object, got {type(doc).__name__}")
    return doc


def _load_copy(folder: ScanFolder, camera: str, entry: dict):
    """The calibration copy an entry of calibration.json names, checked against the entry."""
    from station.calibration.store import CalibrationFileError, load_calibration

    rec = folder.path / "calibration.json"
    rel = entry["file"]
    if not isinstance(rel, str) or rel.startswith("/") or ".." in rel.split("/"):
        raise ScanCamerasError(f"{rec}: cameras.{camera}.file: expected a path inside the scan folder, got {rel!r}")
    path = folder.path / rel
    if not path.is_file():
        raise ScanCamerasError(f"{path}: missing: calibration.json (cameras.{camera}.file) lists this copy of "
                               f"calibration {entry.get('id')!r}; restore it from the data dir's calibration store")
    want = entry.get("sha256")
    if want is not None and sha256_file(path) != want:
        raise ScanCamerasError(f"{path}: sha256: does not match calibration.json (cameras.{camera}.sha256): "
                               f"the copy was changed or is corrupt")
    try:
        cal = load_calibration(path)
    except CalibrationFileError as e:
        raise ScanCamerasError(str(e)) from None
    if cal.id != entry.get("id"):
        raise ScanCamerasError(f"{path}: id: expected {entry.get('id')!r} (calibration.json cameras.{camera}.id), "
                               f"got {cal.id!r}")
    if cal.data.get("camera") != camera:
        raise ScanCamerasError(f"{path}: camera: expected {camera!r}, got {cal.data.get('camera')!r}")
    return cal


def _camera_base(folder: ScanFolder, camera: str, record: dict, station) -> _CameraBase:
    """The camera's calibrated (or nominal) intrinsics and pose at encoder 0, with warnings."""
    rec = folder.path / "calibration.json"
    try:
        cfg = station.camera(camera)
    except KeyError:
        raise ScanCamerasError(f"{folder.path / 'station.yaml'}: cameras: no camera {camera!r} "
                               f"(the scan lists it in scan.json)") from None
    nominal_intr, nominal_pose = cfg.nominal_intrinsics(), cfg.nominal_pose()
    cams = record.get("cameras")
    entry = cams.get(camera) if isinstance(cams, dict) else None
    if entry is None and not isinstance(cams, dict) and isinstance(record.get("ids"), dict) \
            and camera in record["ids"]:
        entry = {"id": record["ids"][camera]}  # the older {"ids": {...}} record: ids, no copies
    if entry is not None and not isinstance(entry, dict):
        raise ScanCamerasError(f"{rec}: cameras.{camera}: expected an object, got {type(entry).__name__}")
    cid = entry.get("id") if entry else None
    if cid is not None and not isinstance(cid, str):
        raise ScanCamerasError(f"{rec}: cameras.{camera}.id: expected a string or null, got {cid!r}")
    nominal_note = "nominal lens and pose from station.yaml (accuracy unknown)"
    if entry is None:
        return _CameraBase(nominal_intr, nominal_pose, None, "nominal",
                           (f"camera {camera}: calibration.json has no entry for this camera: {nominal_note}",))
    if cid is None:
        return _CameraBase(nominal_intr, nominal_pose, None, "nominal",
                           (f"camera {camera}: no calibration when the scan was made: {nominal_note}",))
    if "file" not in entry:
        return _CameraBase(nominal_intr, nominal_pose, cid, "nominal",
                           (f"camera {camera}: calibration {cid} is not copied into this scan (made before scans "
                            f"carried their calibrations): {nominal_note}",))
    cal = _load_copy(folder, camera, entry)
    warnings = []
    intr, pose = cal.intrinsics, cal.pose_at_zero
    if intr is None:
        warnings.append(f"camera {camera}: calibration {cid} has no intrinsics: nominal lens used")
    if pose is None:
        warnings.append(f"camera {camera}: calibration {cid} has no turntable axis: nominal pose used")
    source = "calibrated" if intr is not None and pose is not None else "nominal"
    sign = cal.angle_sign if pose is not None else 1.0
    return _CameraBase(intr or nominal_intr, pose or nominal_pose, cid, source, tuple(warnings), sign)


def _at_size(intr: Intrinsics, width: int, height: int, camera: str, warnings: list[str]) -> Intrinsics:
    """Intrinsics for an image of this size: the calibrated sensor binned / scaled."""
    if (intr.width, intr.height) == (width, height):
        return intr
    sx, sy = width / intr.width, height / intr.height
    if abs(sx / sy - 1.0) > 0.01:
        warnings.append(f"camera {camera}: image {width}x{height} is not a scaled {intr.width}x{intr.height} "
                        f"sensor (aspect differs by {abs(sx / sy - 1) * 100:.1f} %): intrinsics scaled anyway")
    return intr.scaled(width, height)


def _number(rec: dict, key: str, manifest: Path, camera: str, view: int) -> float | None:
    x = rec.get(key)
    if x is None:
        return None
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise ScanCamerasError(f"{manifest}: {camera} view {view}: {key}: expected a number, got {x!r}")
    return float(x)


def scan_cameras(folder) -> list[ViewCamera]:
    """Every listed image's camera, sorted by (camera, view). `folder`: ScanFolder or path.

    Raises ScanCamerasError (a ScanFolderError) naming the file and field when a
    calibration copy is missing or corrupt; a camera without calibration is nominal, with
    warnings. Images are not opened (the latest manifest record of each view is used)."""
    from station.config import ConfigError, load_station

    folder = folder if isinstance(folder, ScanFolder) else ScanFolder.open(Path(folder))
    doc = folder.status()
    try:
        station = load_station(folder.path / "station.yaml")
    except (ConfigError, OSError, ValueError) as e:
        raise ScanCamerasError(f"{folder.path / 'station.yaml'}: {e}") from None
    record = _read_calibration_record(folder)
    manifest = folder.path / "manifest.jsonl"
    try:
        records = latest(folder.manifest())
    except ManifestError as e:
        raise ScanCamerasError(str(e)) from None
    bases: dict[str, _CameraBase] = {}
    out = []
    for (camera, view), rec in sorted(records.items()):
        if camera not in doc["cameras"]:
            raise ScanCamerasError(f"{manifest}: camera {camera!r} (view {view}) is not one of scan.json's "
                                   f"cameras {doc['cameras']}")
        if camera not in bases:
            bases[camera] = _camera_base(folder, camera, record, station)
        base = bases[camera]
        warnings = list(base.warnings)
        w, h = rec.get("width"), rec.get("height")
        if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0):
            raise ScanCamerasError(f"{manifest}: {camera} view {view}: width/height: expected positive "
                                   f"integers, got {w!r} x {h!r}")
        enc = _number(rec, "encoder_deg", manifest, camera, view)
        if enc is None:
            enc = _number(rec, "angle_deg", manifest, camera, view)
            if enc is None:
                enc = view * float(doc["step_deg"])
            warnings.append(f"camera {camera} view {view}: no encoder reading: commanded angle {enc:g} deg used")
        intr = _at_size(base.intrinsics, w, h, camera, warnings)
        p0 = base.pose_at_zero
        model = CameraModel(intr, Pose(p0.R @ rotation_y(base.angle_sign * enc), p0.t.copy()))
        out.append(ViewCamera(camera, int(view), (folder.path / rec["image"]).resolve(), float(enc), model,
                              base.calibration_id, base.source, tuple(warnings)))
    return out


__all__ = ["ViewCamera", "ScanCamerasError", "scan_cameras", "SOURCES"]
