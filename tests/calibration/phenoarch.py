"""The PhenoArch cabin's stored chessboard detections and its own calibration (test helper).

The data (tests/data/phenoarch/, CeCILL-C, from openalea/phenomenal `test/data/plant_1`)
are the side camera's detections of two boards on the turning table and the cabin
software's calibration of that camera (`calibration_cameras.json`). The station does not
read the cabin's format; this loader exists only to compare the station's results with it.

The cabin's model (openalea.phenomenal.calibration.Calibration, as that software projects):
world z up along the axis, origin on the axis at the reference camera's height; the
table turns clockwise (seen from above) as the rotation consign grows; a camera with
`_pos_*` C and `_rot_*` (rx, ry, rz) sees a world point p at M (p - C) with M = (Rz(rz) Ry(ry) Rx(rx))^T (that software's frames take points as
rows; OpenCV camera axes), and the pixel is u = fx x / z + width / 2, v = fy y / z +
height / 2 (no distortion). Checked: the station's axis fit with the cabin's intrinsics
lands 0.007 deg and 0.2 mm from the cabin's axis in this camera frame, while every other
reading of the rotation convention is off by 0.1 deg or more.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from station.calibration.corners import Detection, board_object_points
from station.camera_model import Intrinsics

DATA = Path(__file__).resolve().parents[1] / "data" / "phenoarch" / "plant_1"


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@dataclass
class CabinCamera:
    intrinsics: Intrinsics  # the cabin's pinhole (centre at width / 2, height / 2)
    M: np.ndarray  # world -> camera rotation
    C: np.ndarray  # camera centre in the world (mm)
    clockwise: bool
    angle_factor: float

    @property
    def axis_dir_cam(self) -> np.ndarray:
        """The turntable axis (up) in the camera frame."""
        return self.M @ np.array([0.0, 0.0, 1.0])

    @property
    def axis_point_cam(self) -> np.ndarray:
        return self.M @ (-self.C)


def cabin_camera(name: str = "side") -> CabinCamera:
    d = json.loads((DATA / "calibration" / "calibration_cameras.json").read_text())
    c = d["cameras_parameters"][name]
    w, h = int(c["_width_image"]), int(c["_height_image"])
    intr = Intrinsics(w, h, float(c["_focal_length_x"]), float(c["_focal_length_y"]), w / 2.0, h / 2.0)
    M = (_rz(c["_rot_z"]) @ _ry(c["_rot_y"]) @ _rx(c["_rot_x"])).T
    return CabinCamera(intr, M, np.array([c["_pos_x"], c["_pos_y"], c["_pos_z"]], float), bool(d["clockwise"]),
                       float(d["angle_factor"]))


def board_views(board: int, camera: str = "side") -> tuple[dict[float, np.ndarray], tuple[int, int], float]:
    """({rotation consign deg: (48, 2) corners}, inner pattern (cols, rows), square mm)."""
    d = json.loads((DATA / "chessboard" / "points" / f"chessboard_{board}.json").read_text())
    views = {float(k): np.asarray(v, float).reshape(-1, 2) for k, v in d["image_points"][camera].items()}
    return views, (int(d["shape"][0]), int(d["shape"][1])), float(d["square_size"])


def detections(boards=(1, 2)) -> tuple[list[Detection], np.ndarray]:
    """Every side view of the boards as Detections, and the board's object points."""
    out = []
    for b in boards:
        views, pattern, sq = board_views(b)
        for a, uv in sorted(views.items()):
            out.append(Detection(uv, pattern, (2056, 2454), 1.0, f"board{b}@{a:g}"))
    return out, board_object_points(pattern, sq)


def axis_difference(axis_dir: np.ndarray, axis_point: np.ndarray, cam: CabinCamera) -> tuple[float, float]:
    """(angle deg between the two axes, distance mm of our axis point from the cabin's axis line)."""
    a = cam.axis_dir_cam
    ang = float(np.degrees(np.arccos(np.clip(abs(np.dot(a, axis_dir)), -1.0, 1.0))))
    d = np.asarray(axis_point, float) - cam.axis_point_cam
    return ang, float(np.linalg.norm(d - np.dot(d, a) * a))
