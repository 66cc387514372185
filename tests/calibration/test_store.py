"""Versioned calibration files: never overwritten, latest, status warnings, garbage."""

from __future__ import annotations

import json
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest

from station.calibration.store import (CalibrationFileError, calibration_status, latest_calibration,
                                       list_calibrations, load_calibration, save_calibration)
from station.camera_model import Intrinsics, Pose

T0 = datetime(2026, 3, 1, 12, 0, 0, tzinfo=timezone.utc)
INTR = Intrinsics.from_lens(640, 458, 16.0, 10.02, (-0.2, 0.05, 0, 0, 0))


def _tt(angle: float = 0.0) -> dict:
    pose = Pose.look_at((0.0, 170.0, -1150.0), (0.0, 170.0, 0.0))
    return {"pose_at_zero": pose.to_dict(), "azimuth_deg": 180.0, "rms_px": 0.1}


def test_versions_are_never_overwritten_and_carry_forward(tmp_path):
    a = save_calibration(tmp_path, "front", "camera", {"intrinsics": INTR.to_dict()}, now=T0,
                         extra_files={"residuals.png": b"\x89PNG fake"})
    b = save_calibration(tmp_path, "front", "turntable", {"turntable": _tt()}, now=T0)  # same instant
    assert a.path != b.path and a.path.exists() and b.path.exists()
    assert (a.path.parent / (a.path.stem + ".residuals.png")).read_bytes() == b"\x89PNG fake"
    assert b.data["parent"] == a.id and b.data["intrinsics"] == INTR.to_dict()  # carried forward
    latest = latest_calibration(tmp_path, "front")
    assert latest.id == b.id and latest.intrinsics == INTR
    p = latest.pose_at(90.0)
    assert np.allclose(p.R, latest.pose_at_zero.compose_turntable(90.0).R)
    assert json.loads(a.path.read_text())["kind"] == "camera"  # the first version is untouched


def test_status_warns_missing_old_and_incomplete(tmp_path):
    save_calibration(tmp_path, "front", "camera", {"intrinsics": INTR.to_dict()}, now=T0)
    warnings, ids = calibration_status(tmp_path, ["front", "oblique"], 90, now=T0 + timedelta(days=10))
    assert ids["oblique"] is None and ids["front"].startswith("front/")
    assert any("oblique: no calibration" in w for w in warnings)
    assert any("front" in w and "no turntable axis" in w for w in warnings)
    assert not any("days old" in w for w in warnings)
    save_calibration(tmp_path, "front", "turntable", {"turntable": _tt()}, now=T0)
    warnings, ids = calibration_status(tmp_path, ["front"], 90, now=T0 + timedelta(days=120))
    assert warnings == [f"camera front: calibration {ids['front']} is 120 days old, the profile allows 90: "
                        f"calibrate again"]
    assert calibration_status(tmp_path, ["front"], 90, now=(T0 + timedelta(days=5)).timestamp())[0] == []


@pytest.mark.parametrize("content, field", [
    (b"{not json", "not valid JSON"),
    (b"[1, 2]", "expected a JSON object"),
    (b'{"format": "other"}', "format"),
    (json.dumps({"format": "station.calibration", "version": 1, "camera": "front", "id": "front/x",
                 "created_utc": "2026-03-01T12:00:00.000000Z",
                 "intrinsics": {"width": 640, "height": 458, "fx": -1, "fy": 1, "cx": 1, "cy": 1,
                                "dist": [0, 0, 0, 0, 0]}}).encode(), "intrinsics.fx"),
    (json.dumps({"format": "station.calibration", "version": 1, "camera": "front", "id": "front/x",
                 "created_utc": "yesterday"}).encode(), "created_utc"),
    (json.dumps({"format": "station.calibration", "version": 99, "camera": "front", "id": "front/x",
                 "created_utc": "2026-03-01T12:00:00.000000Z"}).encode(), "version"),
    (b"\xff\xfe\x00garbage", "cannot read"),
])
def test_garbage_files_get_a_typed_error_and_are_skipped(tmp_path, content, field):
    good = save_calibration(tmp_path, "front", "camera", {"intrinsics": INTR.to_dict()}, now=T0)
    bad = tmp_path / "calibration" / "front" / "20990101T000000.000000Z.json"
    bad.write_bytes(content)
    with pytest.raises(CalibrationFileError, match=field) as e:
        load_calibration(bad)
    assert str(bad) in str(e.value)
    assert latest_calibration(tmp_path, "front").id == good.id  # the reader does not crash
    warnings, ids = calibration_status(tmp_path, ["front"], 999, now=T0)
    assert ids["front"] == good.id and any("unreadable calibration file" in w for w in warnings)
    assert len(list_calibrations(tmp_path, "front")[1]) == 1
