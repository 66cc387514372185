"""The camera model agrees with OpenCV and with the station's frame conventions."""

import cv2
import numpy as np
import pytest

from station.camera_model import CameraModel, Intrinsics, Pose, rotation_y


@pytest.fixture
def cam():
    K = Intrinsics.from_lens(1280, 916, 16.0, 5.01, dist=(-0.28, 0.12, 0.0004, -0.0003, 0.01),
                             principal_offset_px=(4.0, -3.0))
    return CameraModel(K, Pose.look_at([0, 170, -1150], [0, 170, 0]))


def test_projection_matches_opencv(cam):
    rng = np.random.default_rng(1)
    pts = rng.uniform([-100, 0, -100], [100, 300, 100], size=(200, 3))
    rvec, _ = cv2.Rodrigues(cam.pose.R)
    ref, _ = cv2.projectPoints(pts, rvec, cam.pose.t, cam.intrinsics.K, np.array(cam.intrinsics.dist))
    assert np.abs(cam.project(pts) - ref[:, 0]).max() < 1e-9


def test_rays_pass_through_the_points_they_came_from(cam):
    rng = np.random.default_rng(2)
    pts = rng.uniform([-100, 0, -100], [100, 300, 100], size=(100, 3))
    origin, direction = cam.rays(cam.project(pts))
    miss = np.linalg.norm(np.cross(pts - origin, direction), axis=1)
    assert miss.max() < 1e-6  # mm


def test_look_at_keeps_world_up_as_image_up(cam):
    low, high = cam.project(np.array([[0, 100.0, 0], [0, 240.0, 0]]))
    assert high[1] < low[1]  # higher in the world = smaller row
    left, right = cam.project(np.array([[-50.0, 170, 0], [50.0, 170, 0]]))
    assert left[0] != pytest.approx(right[0])


def test_turntable_rotation_moves_plant_points_like_the_plant():
    pose = Pose.look_at([0, 170, -1150], [0, 170, 0])
    p_plant = np.array([[40.0, 100.0, 0.0]])
    theta = 30.0
    # the plant turned by theta, seen by the fixed camera ...
    seen_fixed = pose.to_camera(p_plant @ rotation_y(theta).T)
    # ... equals the plant fixed, seen by the camera composed with the table angle
    seen_composed = pose.compose_turntable(theta).to_camera(p_plant)
    assert np.allclose(seen_fixed, seen_composed)


def test_scaled_intrinsics_are_the_same_lens():
    K = Intrinsics.from_lens(3840, 2748, 16.0, 1.67)
    small = K.scaled(1280, 916)
    assert small.fx == pytest.approx(K.fx / 3)
    assert small.cx == pytest.approx((K.cx + 0.5) / 3 - 0.5)


def test_dict_round_trip(cam):
    again = CameraModel(Intrinsics.from_dict(cam.intrinsics.to_dict()), Pose.from_dict(cam.pose.to_dict()))
    pts = np.array([[1.0, 2.0, 3.0]])
    assert np.allclose(again.project(pts), cam.project(pts))
