"""Calibration on a real rig: the PhenoArch side camera's stored detections (85 views of two
boards at about 5.4 m) through `station calibrate camera|turntable --corners`, compared with
the cabin software's own calibration of the same views (tests/data/phenoarch/, CeCILL-C,
from openalea/phenomenal `test/data/plant_1`; the cabin's format is read by
tests/calibration/phenoarch.py only: the station does not need it)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from station.calibration.intrinsics import IntrinsicsLimits, solve_intrinsics
from station.calibration.store import save_calibration
from station.camera_model import Intrinsics
from station.cli import main

from phenoarch import axis_difference, board_views, cabin_camera, detections

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def cabin(tmp_path_factory):
    """A station file for the cabin's side camera, and corners files of both boards."""
    d = tmp_path_factory.mktemp("cabin")
    doc = yaml.safe_load((ROOT / "profiles" / "station-sim.yaml").read_text())
    st = doc["station"]
    st["name"] = "phenoarch-cabin"
    st["turntable"].update(direction="cw", axis_tolerance_mm=100.0)
    st.pop("panel", None)
    st.pop("sim", None)  # the simulator's true lenses are for its front and oblique cameras
    st["cameras"] = [{"name": "side", "driver": "sim", "width": 2056, "height": 2454, "focal_mm": 16.0,
                      "pixel_um": 3.45, "position_mm": [0.0, 600.0, -5446.0], "look_at_mm": [0.0, 600.0, 0.0]}]
    st["calibration"].update(board_squares=[9, 7], board_square_mm=47.0, min_images=15)
    (d / "station.yaml").write_text(yaml.safe_dump(doc))
    files = {}
    for boards in ((1, 2), (1,), (2,)):
        views, angles = {}, {}
        for b in boards:
            v, pattern, sq = board_views(b)
            for a, uv in v.items():
                views[f"board{b}@{a:g}"] = uv.tolist()
                angles[f"board{b}@{a:g}"] = a
        f = d / f"corners_{'_'.join(map(str, boards))}.json"
        f.write_text(json.dumps({"pattern": list(pattern), "square_mm": sq, "image_size": [2056, 2454],
                                 "views": views, "angles_deg": angles}))
        files[boards] = f
    return {"dir": d, "station": d / "station.yaml", "corners": files}


@pytest.fixture(scope="module")
def side_camera(cabin):
    """`station calibrate camera --corners` on all 85 views (run once for the module)."""
    out = cabin["dir"] / "side-camera.json"
    rc = main(["calibrate", "camera", "--corners", str(cabin["corners"][(1, 2)]), "--camera", "side",
               "--station", str(cabin["station"]), "--data-dir", str(cabin["dir"] / "data"), "--out", str(out)])
    assert rc == 0
    return json.loads(out.read_text())


def test_side_camera_from_all_85_views_matches_the_cabin(side_camera, cabin):
    cab = cabin_camera().intrinsics
    I = side_camera["intrinsics"]
    assert abs(I["fx"] / cab.fx - 1) < 0.005 and abs(I["fy"] / cab.fy - 1) < 0.005, I
    cc = side_camera["camera_calibration"]
    assert cc["model"]["name"] == "focal" and not cc["model"]["forced"]
    assert "not determined" in cc["model"]["why"]  # the free solve's k1 / centre, named as such
    assert cc["rms_px"] < 0.2 and len(cc["images"]) + len(cc["outliers_rms_px"]) == 85
    assert len(cc["outliers_rms_px"]) <= 2  # a bad view may be dropped, and is reported
    assert side_camera["intrinsics"]["width"] == 2056 and side_camera["kind"] == "camera"
    stem = side_camera["id"].split("/")[1]
    folder = cabin["dir"] / "data" / "calibration" / "side"
    report = (folder / f"{stem}.report.txt").read_text()
    assert "model focal" in report and "candidate focal+k1: not taken" in report
    assert (folder / f"{stem}.views.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("board, dropped", [(1, ["3"]), (2, [])])
def test_turntable_axis_from_each_board_matches_the_cabin(cabin, tmp_path, board, dropped):
    """With the cabin's intrinsics (isolating the axis fit): its axis within 0.05 deg and 1 mm."""
    cam = cabin_camera()
    cal = save_calibration(tmp_path / "given", "side", "camera", {"intrinsics": cam.intrinsics.to_dict()})
    out = tmp_path / "tt.json"
    rc = main(["calibrate", "turntable", "--corners", str(cabin["corners"][(board,)]), "--camera", "side",
               "--intrinsics", str(cal.path), "--station", str(cabin["station"]),
               "--data-dir", str(tmp_path / "data"), "--out", str(out)])
    assert rc == 0
    tt = json.loads(out.read_text())["turntable"]
    assert sorted(tt["dropped_views"]) == dropped and tt["direction"] == "cw"
    ang, dist = axis_difference(np.array(tt["axis_direction_cam"]), np.array(tt["axis_point_cam"]), cam)
    assert ang < 0.05 and dist < 1.0, (ang, dist)
    if dropped:
        assert "not on one circle" in tt["dropped_views"]["3"]


def test_turntable_end_to_end_with_the_stations_own_intrinsics(cabin, side_camera):
    """The camera calibrated above, then the axis from board 2: direction and the axis's place
    across the view agree with the cabin; its depth (5.4 m away) is as uncertain as the focal
    length (0.4 % = 20 mm), so only the sideways distance is held to 1 mm."""
    cam = cabin_camera()
    out = cabin["dir"] / "tt-e2e.json"
    rc = main(["calibrate", "turntable", "--corners", str(cabin["corners"][(2,)]), "--camera", "side",
               "--station", str(cabin["station"]), "--data-dir", str(cabin["dir"] / "data"), "--out", str(out)])
    assert rc == 0
    c = json.loads(out.read_text())
    assert c["intrinsics"] == side_camera["intrinsics"] and c["parent"] == side_camera["id"]
    tt = c["turntable"]
    ang, _ = axis_difference(np.array(tt["axis_direction_cam"]), np.array(tt["axis_point_cam"]), cam)
    d = np.array(tt["axis_point_cam"]) - cam.axis_point_cam
    sideways = abs(d[0])  # camera x: across the view, perpendicular to the (nearly vertical) axis
    assert ang < 0.1 and sideways < 1.0, (ang, sideways)


def test_same_views_in_any_order_give_the_same_camera():
    dets, obj = detections(boards=(2,))
    dets = dets[::2]  # 21 views keep the test short; the order is what is under test
    nominal = Intrinsics(2056, 2454, 4637.7, 4637.7, 1027.5, 1226.5)  # 16 mm, 3.45 um
    lim = IntrinsicsLimits(min_images=15)
    a = solve_intrinsics(list(dets), obj, nominal, lim, camera="side")
    shuffled = [dets[i] for i in np.random.default_rng(3).permutation(len(dets))]
    b = solve_intrinsics(shuffled, obj, nominal, lim, camera="side")
    assert a.intrinsics == b.intrinsics and a.model["name"] == b.model["name"]
    assert a.outliers == b.outliers and a.rms_px == b.rms_px
