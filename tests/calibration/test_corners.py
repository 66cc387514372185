"""Corner detection: a real cabin's chessboard view, and blur/duplicate/coverage rules.

The real image and detections come from openalea/phenomenal test/data (PhenoArch
cabin, CeCILL-C); see tests/data/phenoarch/README.md.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from station.calibration.corners import (CoverageTracker, board_object_points, detect_corners, find_board,
                                         inner_pattern)
from station.camera_model import Intrinsics, Pose

DATA = Path(__file__).resolve().parents[1] / "data" / "phenoarch" / "plant_1" / "chessboard"


def _cabin_points() -> np.ndarray:
    d = json.loads((DATA / "points" / "chessboard_1.json").read_text())
    assert d["shape"] == [8, 6] and d["square_size"] == 47.0
    return np.asarray(d["image_points"]["side"]["42.0"], float).reshape(-1, 2)


def test_real_cabin_board_matches_cabin_detections():
    img = cv2.cvtColor(cv2.imread(str(DATA / "side" / "42.jpg")), cv2.COLOR_BGR2RGB)
    det = detect_corners(img, (8, 6), source="42.jpg")
    assert det is not None, "the station's detector did not find the cabin's 8x6 board"
    ref = _cabin_points()
    assert det.corners.shape == ref.shape == (48, 2)
    # Match point to point (not by index): orderings may start from either end.
    cost = np.linalg.norm(det.corners[:, None, :] - ref[None, :, :], axis=2)
    rows, cols = linear_sum_assignment(cost)
    err = cost[rows, cols]
    assert err.max() < 0.5, f"max corner disagreement {err.max():.3f} px"
    # The matching is a pure reversal or the identity: same grid, same row structure.
    assert np.array_equal(cols, np.arange(48)) or np.array_equal(cols, np.arange(48)[::-1])
    assert det.edge_width_px < 3.0  # a sharp real image is not rejected as blurred


def test_wrong_board_size_is_no_board():
    img = cv2.cvtColor(cv2.imread(str(DATA / "side" / "42.jpg")), cv2.COLOR_BGR2RGB)
    det, why = find_board(img, (4, 3))  # the config's 5x4-square board is not there
    assert det is None and "4 x 3" in why
    det, why = find_board(img, (9, 6))
    assert det is None and "9 x 6" in why
    assert detect_corners(np.zeros((200, 300, 3), np.uint8), (8, 6)) is None


def _render_board(intr: Intrinsics, pose: Pose, squares=(5, 4), sq=20.0, ss=3) -> np.ndarray:
    """A tiny supersampled planar-board renderer (test scaffolding only): pinhole rays
    through the distortion hit the board plane z=0 in board coordinates."""
    w, h = intr.width, intr.height
    u, v = np.meshgrid((np.arange(w * ss) + 0.5) / ss - 0.5, (np.arange(h * ss) + 0.5) / ss - 0.5)
    xy = intr.undistort_pixels(np.stack([u.ravel(), v.ravel()], 1), iterations=8)
    d = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ pose.R  # board-frame ray directions
    o = pose.center
    s = -o[2] / d[:, 2]
    p = o[None, :] + s[:, None] * d
    bx, by = p[:, 0] / sq + 2, p[:, 1] / sq + 2  # in squares: margin [0,1), squares [1, n+1)
    inside = (bx >= 0) & (bx < squares[0] + 2) & (by >= 0) & (by < squares[1] + 2) & (s > 0)
    black = ((np.floor(bx) + np.floor(by)) % 2 == 0) & (bx >= 1) & (by >= 1) & (bx < squares[0] + 1) & (by < squares[1] + 1)
    val = np.where(inside, np.where(black, 0.1, 0.9), 0.3)
    img = val.reshape(h * ss, w * ss).reshape(h, ss, w, ss).mean(axis=(1, 3))
    return (np.dstack([img] * 3) * 255).astype(np.uint8)


def test_blur_duplicate_and_coverage_rules():
    intr = Intrinsics.from_lens(320, 240, 4.0, 5.0)  # f = 800 px
    pattern = inner_pattern((5, 4))
    obj = board_object_points(pattern, 20.0)
    tracker = CoverageTracker((320, 240), obj, intr, min_images=3, grid=(2, 2), min_per_tilt=0)
    board_centre = np.array([40.0, 30.0, 0.0])
    pose = Pose.look_at(board_centre + [0, 0, -400.0], board_centre, up=(0, -1, 0))
    img = _render_board(intr, pose)
    det = detect_corners(img, pattern)
    assert det is not None
    truth = intr.project_camera_points(pose.to_camera(obj))
    # the detector's order follows the board's grid (or its reverse)
    e = min(np.abs(det.corners - truth).max(), np.abs(det.corners[::-1] - truth).max())
    assert e < 0.1, e
    assert tracker.offer(det).accepted
    again = detect_corners(img, pattern)
    v = tracker.offer(again)
    assert not v.accepted and "duplicate" in v.reason
    blurred = detect_corners(cv2.GaussianBlur(img, (0, 0), 2.5), pattern)
    assert blurred is not None and blurred.edge_width_px > 3.0 > det.edge_width_px
    v = tracker.offer(blurred)
    assert not v.accepted and "blurred" in v.reason
    assert not tracker.sufficient()
    assert any("more poses" in m for m in tracker.missing())
    assert tracker.panel_lines(20, 4)[0].startswith("CAL 1/3")


def test_rendered_asymmetric_board_keeps_its_own_corner_order():
    """A 5 x 4-square board (the seed's) turned upside down in the image still gives its
    corners in `inner_corners_board()` order: the turntable fit needs one order."""
    from firmware_sim.world.chessboard import Chessboard
    from firmware_sim.world.scene import StationWorld
    from firmware_sim.technician import board_pose_in_world
    from station.camera_model import rotation
    from station.camera_model import CameraModel

    board = Chessboard(5, 4, 20.0, 10.0)
    world = StationWorld(None, None, None, block=None)
    world.show_platter = False
    intr = Intrinsics.from_lens(320, 240, 4.0, 5.0)
    cam = Pose.look_at((0.0, 0.0, -500.0), (0.0, 0.0, 0.0))
    centre = np.array([50.0, 40.0, 0.0])
    for roll in (0.0, 100.0, 180.0, 260.0):
        R = rotation("z", roll) @ rotation("y", 20.0)
        held = Pose(R, np.array([0.0, 0.0, 450.0]) - R @ centre)
        world.set_board(board, board_pose_in_world(cam, held))
        img = world.render(CameraModel(intr, cam), gain=3.0)
        det = detect_corners(img, board.pattern_size)
        assert det is not None, roll
        truth = CameraModel(intr, cam).project(world.board_corners_world())
        assert np.abs(det.corners - truth).max() < 0.3, roll
