"""Loader for the PhenoArch cabin's silhouettes and calibration (test data, not station code).

Source: openalea/phenomenal `test/data/plant_1` (CeCILL-C, tests/data/phenoarch/LICENSE.txt;
what each file holds: tests/data/phenoarch/README.md). The projection is Phenomenal's:
mirror x, turn about z by the view's angle, into the camera by R = A Rx Ry Rz, pinhole
without distortion. Phenomenal's pixels span [i, i+1); the station's carve module puts
pixel centres at integers, so the projection here subtracts half a pixel.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from station.reconstruct.carve import Silhouette

DATA = Path(__file__).resolve().parents[1] / "data" / "phenoarch" / "plant_1"
STRICT_16MM_VOXELS = 4311  # Phenomenal's own strict all-views carving at 16 mm (the figure)


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def projection(calib: dict, angle_deg: float):
    """The view's 3x4 pinhole matrix (world mm -> pixels with centres at integers)."""
    A = np.asarray(calib["cam_origin_axis"], float).reshape(4, 4)[:3, :3]
    R = A @ _rx(calib["cam_rot_x"]) @ _ry(calib["cam_rot_y"]) @ _rz(calib["cam_rot_z"])
    pos = np.array([calib["cam_pos_x"], calib["cam_pos_y"], calib["cam_pos_z"]], float)
    a = np.deg2rad(angle_deg * calib["angle_factor"])
    T = _rz(a) @ np.diag([-1.0, 1.0, 1.0])  # mirror x, then turn with the table
    M = R.T @ T  # world -> camera, applied to row vectors as p @ M.T
    off = R.T @ pos
    fx, fy = calib["cam_focal_length_x"], calib["cam_focal_length_y"]
    cx, cy = calib["cam_width_image"] / 2.0 - 0.5, calib["cam_height_image"] / 2.0 - 0.5

    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    # visible points have z < 0 in this model: negate so that the third row is positive in front
    return -K @ np.hstack([M, -off[:, None]])


def load_silhouettes(root: Path = DATA) -> list[Silhouette]:
    """The 12 side views and the top view as Silhouettes (outside the image: carved)."""
    out = []
    for cam, folder in (("side", root / "bin" / "side"), ("top", root / "bin" / "top")):
        calib = json.loads((root / "calibration" / f"calibration_camera_{cam}.json").read_text())
        for png in sorted(folder.glob("*.png"), key=lambda p: int(p.stem)):
            mask = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
            if mask is None:
                raise FileNotFoundError(f"{png}: cannot read")
            out.append(Silhouette.from_matrix(projection(calib, float(png.stem)), mask > 0, f"{cam}/{png.stem}"))
    return out
