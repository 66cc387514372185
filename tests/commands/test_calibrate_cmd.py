"""`station calibrate` as the technician runs it without the simulator: from image files,
from a corners file, and with a camera that cannot be opened. Every error is one line."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from firmware_sim.technician import technician_poses
from station.calibration.turntable_axis import board_corners_object
from station.calibration.store import latest_calibration, load_calibration
from station.cli import main
from station.config import load_station

ROOT = Path(__file__).resolve().parents[2]
STATION = ROOT / "profiles" / "station-sim.yaml"  # board 12 x 9 squares of 9 mm
W, H = 640, 458


def _board_texture(px_mm: float = 6.0, margin_mm: float = 9.0) -> tuple[np.ndarray, np.ndarray]:
    """The printed 12 x 9 board (square (0, 0) black at the board origin) and the
    board-mm -> texture-px matrix."""
    sq = 9.0
    w, h = int((12 * sq + 2 * margin_mm) * px_mm), int((9 * sq + 2 * margin_mm) * px_mm)
    tex = np.full((h, w), 235, np.uint8)
    for i in range(12):
        for j in range(9):
            if (i + j) % 2 == 0:
                x0, y0 = (margin_mm + i * sq) * px_mm, (margin_mm + j * sq) * px_mm
                cv2.rectangle(tex, (int(round(x0)), int(round(y0))),
                              (int(round(x0 + sq * px_mm)) - 1, int(round(y0 + sq * px_mm)) - 1), 20, -1)
    A = np.array([[px_mm, 0, margin_mm * px_mm], [0, px_mm, margin_mm * px_mm], [0, 0, 1.0]])
    return tex, A


def _write_views(folder: Path, n: int, seed: int) -> None:
    """`n` pinhole views of the board (no distortion) as PNG files."""
    st = load_station(STATION)
    intr = st.camera("front").nominal_intrinsics().scaled(W, H)
    obj = board_corners_object((12, 9), 9.0)
    tex, A = _board_texture()
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    for k, hp in enumerate(technician_poses(intr, obj, n, rng, board_outline_mm=(126.0, 99.0))):
        R, t = hp.pose.R, hp.pose.t
        Hm = intr.K @ np.column_stack([R[:, 0], R[:, 1], t]) @ np.linalg.inv(A)
        img = cv2.warpPerspective(tex, Hm, (W, H), flags=cv2.INTER_AREA, borderValue=110)
        img = np.clip(img + rng.normal(0, 1.5, img.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(folder / f"view_{k:02d}.png"), img)
    (folder / "notes.txt").write_text("not an image: skipped")


def test_camera_from_image_files(tmp_path):
    _write_views(tmp_path / "imgs", 18, seed=31)
    out = tmp_path / "front.json"
    rc = main(["calibrate", "camera", "--images", str(tmp_path / "imgs"), "--camera", "front",
               "--station", str(STATION), "--data-dir", str(tmp_path / "data"), "--out", str(out)])
    assert rc == 0
    c = json.loads(out.read_text())
    stored = latest_calibration(tmp_path / "data", "front")
    assert c == stored.data  # --out is the calibration file itself
    nominal = load_station(STATION).camera("front").nominal_intrinsics().scaled(W, H)
    assert abs(c["intrinsics"]["fx"] / nominal.fx - 1) < 0.01  # the views were made with the nominal lens
    cc = c["camera_calibration"]
    assert cc["source"] == "images in imgs" and cc["rms_px"] < 0.3 and cc["model"]["name"].startswith("focal")
    assert len(cc["images"]) + len(cc["outliers_rms_px"]) == 18
    for suffix in ("residuals.png", "views.png", "corners.png", "report.txt"):
        assert stored.path.with_name(f"{stored.path.stem}.{suffix}").stat().st_size > 100


def test_a_missing_gentl_producer_is_one_line_and_stores_nothing(tmp_path, capsys):
    doc = yaml.safe_load(STATION.read_text())
    for cam in doc["station"]["cameras"]:
        cam.update(driver="genicam", cti=str(tmp_path / "no-such-producer.cti"))
    bad = tmp_path / "station.yaml"
    bad.write_text(yaml.safe_dump(doc))
    rc = main(["calibrate", "camera", "--station", str(bad), "--camera", "front", "--data-dir", str(tmp_path / "d")])
    err = capsys.readouterr().err.strip()
    assert rc == 3 and "\n" not in err and "Traceback" not in err
    assert "no-such-producer.cti" in err and "does not exist" in err and "cti" in err
    assert not (tmp_path / "d" / "calibration").exists()


@pytest.mark.parametrize("doc, words", [
    ("{not json", "not a JSON corners file"),
    (json.dumps({"pattern": [11, 8], "square_mm": 9.0, "image_size": [640, 458], "views": {"a": [[1, 2]]}}),
     "views.a: expected 88 corners"),
    (json.dumps({"pattern": [11], "square_mm": 9.0, "image_size": [640, 458], "views": {}}), "pattern"),
    (json.dumps({"pattern": [11, 8], "square_mm": -1, "image_size": [640, 458], "views": {}}), "square_mm"),
])
def test_a_bad_corners_file_is_one_line_naming_the_field(tmp_path, capsys, doc, words):
    f = tmp_path / "corners.json"
    f.write_text(doc)
    rc = main(["calibrate", "camera", "--corners", str(f), "--camera", "front", "--station", str(STATION),
               "--data-dir", str(tmp_path / "d")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and str(f) in err and words in err


def test_turntable_corners_need_angles_and_a_camera(tmp_path, capsys):
    f = tmp_path / "corners.json"
    f.write_text(json.dumps({"pattern": [11, 8], "square_mm": 9.0, "image_size": [640, 458],
                             "views": {"a": np.zeros((88, 2)).tolist()}}))
    assert main(["calibrate", "turntable", "--corners", str(f), "--station", str(STATION)]) == 2
    assert "--camera NAME" in capsys.readouterr().err
    assert main(["calibrate", "turntable", "--corners", str(f), "--camera", "front", "--station",
                 str(STATION), "--data-dir", str(tmp_path / "d")]) == 2
    assert "angles_deg" in capsys.readouterr().err


@pytest.mark.parametrize("name, angle", [("side_042.png", 42.0), ("side_-15.5.jpg", -15.5), ("img-003.png", 3.0),
                                         ("cam1_042.tif", 42.0), ("a@-7.png", -7.0), ("board.png", None)])
def test_encoder_angle_from_the_file_name(name, angle):
    from station.calibration.corners import angle_from_name

    assert angle_from_name(name) == angle


def test_turntable_from_image_files_named_by_angle(tmp_path):
    """A board standing on the platter, 40 mm in front of the axis, seen by the station's
    front camera at its nominal pose while the table turns: the axis lands where it is."""
    from station.calibration.store import save_calibration
    from station.camera_model import rotation_y

    st = load_station(STATION)
    cam = st.camera("front")
    intr = cam.nominal_intrinsics().scaled(W, H)
    pose = cam.nominal_pose()
    tex, A = _board_texture()
    Rb, tb = np.eye(3), np.array([-(12 * 9.0) / 2, 9.0, -40.0])  # board -> plant, lower edge on the platter
    rng = np.random.default_rng(41)
    (tmp_path / "tt").mkdir()
    for a in range(-60, 61, 15):
        M = pose.R @ rotation_y(a) @ Rb
        t = pose.R @ rotation_y(a) @ tb + pose.t
        Hm = intr.K @ np.column_stack([M[:, 0], M[:, 1], t]) @ np.linalg.inv(A)
        img = cv2.warpPerspective(tex, Hm, (W, H), flags=cv2.INTER_AREA, borderValue=110)
        img = np.clip(img + rng.normal(0, 1.5, img.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(tmp_path / "tt" / f"tt_{a}.png"), img)
    given = save_calibration(tmp_path / "given", "front", "camera", {"intrinsics": intr.to_dict()})
    out = tmp_path / "tt.json"
    rc = main(["calibrate", "turntable", "--images", str(tmp_path / "tt"), "--camera", "front", "--intrinsics",
               str(given.path), "--stand-mm", "0", "--station", str(STATION), "--data-dir", str(tmp_path / "data"),
               "--out", str(out)])
    assert rc == 0
    c = load_calibration(out)
    tt = c.data["turntable"]
    assert sorted(tt["angles_deg"]) == list(range(-60, 61, 15)) and tt["direction"] == "ccw"
    up = pose.R @ np.array([0.0, 1.0, 0.0])
    assert np.degrees(np.arccos(np.dot(up, tt["axis_direction_cam"]))) < 0.2
    d = np.array(tt["axis_point_cam"]) - pose.t  # the plant origin (platter centre) seen from the camera
    assert np.linalg.norm(d - np.dot(d, up) * up) < 1.0
    assert c.pose_at(30.0).R.tolist() == (c.pose_at_zero.R @ rotation_y(30.0)).tolist()
