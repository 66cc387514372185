"""station.scan.cameras: every image's camera from the scan folder alone (issue 8 item 1)."""

from __future__ import annotations

import json
import shutil
import time

import numpy as np
import pytest

from station.calibration.store import latest_calibration, save_calibration
from station.camera_model import CameraModel, Intrinsics, Pose, rotation_y
from station.scan.cameras import ScanCamerasError, scan_cameras
from station.scan.folder import ScanFolder, calibration_record
from station.stages import StageContext

W, H = 64, 46  # the 1280 x 916 sensor binned 20 x (46 rows: the aspect within 0.4 %)


def _calibrate_front(data):
    """A stored front calibration with intrinsics at 1280 x 916 and a turntable pose."""
    intr = Intrinsics(1280, 916, 3190.0, 3191.0, 643.0, 455.0, (-0.27, 0.1, 0.0004, -0.0003, 0.0))
    pose = Pose.look_at((3.0, 171.0, -1149.0), (0.0, 169.0, 0.0))
    save_calibration(data, "front", "camera", {"intrinsics": intr.to_dict()}, station="s")
    return save_calibration(data, "front", "turntable", {"turntable": {"pose_at_zero": pose.to_dict()}},
                            station="s")


def _scan(data, station_cfg, profile_cfg, view_image, views=3, encoder=True):
    doc, files = calibration_record(data, ["front", "oblique"], 180.0, time.time())
    f = ScanFolder.create(data, "P-1", profile_cfg, station_cfg, doc, time.time(), views, ["front", "oblique"],
                          files=files)
    for v in range(views):
        for cam in ("oblique", "front"):
            meta = {"encoder_deg": v * 5.0 + 0.013} if encoder else {}
            f.write_view(cam, v, v * 5.0, view_image(cam, v, H, W), meta)
    return f


def test_calibrated_and_nominal_cameras_come_from_the_folder(tmp_path, station_cfg, profile_cfg, view_image):
    data = tmp_path / "data"
    stored = _calibrate_front(data)
    f = _scan(data, station_cfg, profile_cfg, view_image)
    # the version is copied byte for byte and listed with its hash
    rec = json.loads((f.path / "calibration.json").read_text())
    entry = rec["cameras"]["front"]
    assert entry["id"] == stored.id and entry["file"] == f"calibration/{stored.id}.json"
    assert (f.path / entry["file"]).read_bytes() == stored.path.read_bytes()
    assert rec["cameras"]["oblique"] == {"id": None}

    cams = scan_cameras(f.path)
    assert [(c.camera, c.view) for c in cams] == [("front", 0), ("front", 1), ("front", 2),
                                                  ("oblique", 0), ("oblique", 1), ("oblique", 2)]
    front = cams[2]
    assert front.source == "calibrated" and front.calibration_id == stored.id and front.warnings == ()
    assert front.image_path == (f.path / "images/front/view_002.png").resolve() and front.image_path.is_file()
    assert front.encoder_deg == pytest.approx(10.013)
    assert (front.model.intrinsics.width, front.model.intrinsics.height) == (W, H)
    assert front.model.intrinsics.fx == pytest.approx(3190.0 * W / 1280)
    # the plant turned by +encoder about +y: a plant point is where the encoder-0 camera sees it turned
    pts = np.array([[10.0, 50.0, 5.0], [-20.0, 150.0, 12.0], [0.0, 250.0, -8.0]])
    zero = CameraModel(stored.intrinsics.scaled(W, H), stored.pose_at_zero)
    np.testing.assert_allclose(front.model.project(pts), zero.project(pts @ rotation_y(10.013).T), atol=1e-9)
    obl = cams[3]
    assert obl.source == "nominal" and obl.calibration_id is None
    assert any("no calibration" in w and "nominal" in w for w in obl.warnings)
    nom = station_cfg.camera("oblique")
    assert obl.model.intrinsics.fx == pytest.approx(nom.nominal_intrinsics().fx * W / nom.width)
    np.testing.assert_allclose(obl.model.pose.center, rotation_y(obl.encoder_deg).T @ nom.nominal_pose().center,
                               atol=1e-9)
    # what a stage sees is the same
    assert [(c.camera, c.view, c.source) for c in StageContext(f).cameras()] == \
        [(c.camera, c.view, c.source) for c in cams]

    # a copy of the scan elsewhere, with the station's calibration store gone, gives the same cameras
    moved = tmp_path / "elsewhere" / f.path.name
    shutil.copytree(f.path, moved)
    shutil.rmtree(data / "calibration")
    again = scan_cameras(ScanFolder.open(moved))
    assert [c.image_path for c in again] == [(moved / c.image_path.relative_to(f.path.resolve())).resolve()
                                             for c in cams]
    for a, b in zip(cams, again):
        np.testing.assert_allclose(a.model.pose.R, b.model.pose.R)
        np.testing.assert_allclose(a.model.pose.t, b.model.pose.t)
        assert a.model.intrinsics == b.model.intrinsics and a.calibration_id == b.calibration_id


def test_a_missing_or_corrupt_copy_names_the_file_and_field(tmp_path, station_cfg, profile_cfg, view_image):
    data = tmp_path / "data"
    stored = _calibrate_front(data)
    f = _scan(data, station_cfg, profile_cfg, view_image, views=1)
    copy = f.path / "calibration" / f"{stored.id}.json"
    good = copy.read_bytes()
    copy.write_bytes(good.replace(b'"fx": 3190.0', b'"fx": 3290.0'))
    with pytest.raises(ScanCamerasError, match=r"calibration/front/.*\.json: sha256: does not match"):
        scan_cameras(f)
    # a copy whose hash is recorded as matching but whose field is broken
    bad = json.loads(good)
    del bad["intrinsics"]["fx"]
    copy.write_text(json.dumps(bad))
    rec = json.loads((f.path / "calibration.json").read_text())
    del rec["cameras"]["front"]["sha256"]
    (f.path / "calibration.json").write_text(json.dumps(rec))
    with pytest.raises(ScanCamerasError, match=r"\.json: intrinsics\.fx: missing"):
        scan_cameras(f)
    copy.unlink()
    with pytest.raises(ScanCamerasError, match=r"\.json: missing: calibration.json \(cameras.front.file\)"):
        scan_cameras(f)
    (f.path / "calibration.json").write_text("{not json")
    with pytest.raises(ScanCamerasError, match=r"calibration.json: line 1: not valid JSON"):
        scan_cameras(f)


def test_a_scan_made_before_the_copies_still_loads_nominal_with_warnings(make_scan, view_image, station_cfg):
    f = make_scan(views=2)  # calibration.json lists ids only, no copies
    for v in range(2):
        f.write_view("front", v, v * 5.0, view_image("front", v), {})  # no encoder reading either
    cams = scan_cameras(f)
    assert [(c.camera, c.view) for c in cams] == [("front", 0), ("front", 1)]
    c = cams[1]
    assert c.source == "nominal" and c.calibration_id == "front-cal-1" and c.encoder_deg == 5.0
    assert any("not copied into this scan" in w for w in c.warnings)
    assert any("no encoder reading" in w for w in c.warnings)
    np.testing.assert_allclose(c.model.pose.center,
                               rotation_y(5.0).T @ station_cfg.camera("front").nominal_pose().center, atol=1e-9)


def test_the_daemon_copies_only_what_it_can_read(tmp_path, station_cfg, profile_cfg):
    data = tmp_path / "data"
    stored = _calibrate_front(data)
    stored.path.write_text("{}")  # corrupt after the fact: latest falls back to the camera version
    doc, files = calibration_record(data, ["front", "oblique"], 180.0, time.time())
    prev = latest_calibration(data, "front")
    assert doc["cameras"]["front"]["id"] == prev.id != stored.id
    assert files == {f"calibration/{prev.id}.json": prev.path.read_bytes()}
    with pytest.raises(ValueError, match="plain names"):
        ScanFolder.create(data, "P-2", profile_cfg, station_cfg, doc, time.time(), 1, ["front"],
                          files={"../escape.json": b"{}"})
    with pytest.raises(ValueError, match="belongs to the scan folder"):
        ScanFolder.create(data, "P-2", profile_cfg, station_cfg, doc, time.time(), 1, ["front"],
                          files={"scan.json": b"{}"})
    assert not (data / "scans").exists() or not any((data / "scans").iterdir())


def test_the_older_ids_record_loads_nominal(tmp_path, station_cfg, profile_cfg, view_image):
    f = ScanFolder.create(tmp_path, "P-3", profile_cfg, station_cfg, {"ids": {"front": "front/20250101T000000.000000Z"}},
                          time.time(), 1, ["front", "oblique"])
    f.write_view("front", 0, 0.0, view_image("front", 0), {"encoder_deg": 0.0})
    f.write_view("oblique", 0, 0.0, view_image("oblique", 0), {"encoder_deg": 0.0})
    front, obl = scan_cameras(f)
    assert front.calibration_id == "front/20250101T000000.000000Z" and front.source == "nominal"
    assert "not copied into this scan" in front.warnings[0]
    assert obl.calibration_id is None and "no entry for this camera" in obl.warnings[0]
