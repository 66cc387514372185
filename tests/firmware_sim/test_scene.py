"""The station scene: what turns with the table, what stays, what the lights do, and that
the box stays under the seed paper's black-background threshold."""

import cv2
import numpy as np
import pytest

from firmware_sim.motion import MotionPlan
from firmware_sim.world.chessboard import Chessboard, rigid
from firmware_sim.world.mesh import (LABEL_BACKGROUND, LABEL_BLOCK, LABEL_BOARD, LABEL_PLATTER,
                                     LABEL_STEM, MeshPart)
from firmware_sim.world.scene import BlockSpec, StationWorld, demo_cameras
from station.camera_model import CameraModel, Intrinsics, Pose, rotation_y
from station.clock import VirtualClock

THRESHOLD = np.array([40, 45, 50])  # seed paper: background where R<=40, G<=45, B<=50


def _dark(img):
    return np.all(img <= THRESHOLD, axis=-1)


def _centroid(mask):
    v, u = np.nonzero(mask)
    return np.array([u.mean(), v.mean()])


def _small(name="oblique"):
    return demo_cameras(320, 229)[name]


def test_block_turns_with_the_table():
    clock = VirtualClock()
    motion = MotionPlan()
    w = StationWorld(motion=motion, clock=clock)
    cam = _small("oblique")
    c0 = _centroid(w.render_result(cam).labels == LABEL_BLOCK)
    motion.plan(clock.now(), 90.0, 60.0, 200.0)
    clock.sleep(3.0)
    assert w.angle_at(clock.now()) == pytest.approx(90.0)
    c1 = _centroid(w.render_result(cam).labels == LABEL_BLOCK)
    # the block's centre (rest frame) turned by +90 deg about +y, projected
    spec = w.block
    centre = np.array([spec.center_xz[0], spec.size_mm[1] / 2, spec.center_xz[1]])
    for c, ang in ((c0, 0.0), (c1, 90.0)):
        expect = cam.project((rotation_y(ang) @ centre)[None])[0]
        assert np.linalg.norm(c - expect) < 4.0
    assert np.linalg.norm(c1 - c0) > 20.0


def test_board_on_the_platter_turns_a_held_board_does_not():
    clock = VirtualClock()
    motion = MotionPlan()
    w = StationWorld(motion=motion, clock=clock, block=None)
    cam = _small("oblique")
    board = Chessboard()
    lying = np.eye(4)
    lying[:3, :3] = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # face up (board z -> -y)
    lying[:3, 3] = (-50.0, 0.5, -40.0)
    w.set_board(board, lying, on_platter=True)
    motion.plan(clock.now(), 30.0, 60.0, 200.0)
    clock.sleep(2.0)
    turned = w.render_result(cam).labels == LABEL_BOARD
    # the same board placed world-fixed at the turned pose gives the same pixels
    R, t = rigid(lying)
    Ry = rotation_y(30.0)
    fixed = np.eye(4)
    fixed[:3, :3], fixed[:3, 3] = Ry @ R, Ry @ t
    expect_corners = w.board_corners_world()
    w.set_board(board, fixed, on_platter=False)
    held = w.render_result(cam).labels == LABEL_BOARD
    assert turned.sum() > 300
    assert (turned & held).sum() / (turned | held).sum() > 0.98
    assert np.allclose(expect_corners, w.board_corners_world(), atol=1e-9)
    motion.plan(clock.now(), 40.0, 60.0, 200.0)
    clock.sleep(2.0)
    still = w.render_result(cam).labels == LABEL_BOARD
    assert np.array_equal(still, held)


def test_upright_board_corners_come_in_opencv_order():
    w = StationWorld(block=None)
    w.show_platter = False
    cam = CameraModel(Intrinsics.from_lens(480, 360, 8.0, 6.0), Pose.look_at((0, 170, 450), (0, 170, 0)))
    board = Chessboard(squares_x=6, squares_y=5, square_mm=15.0)
    M = np.eye(4)
    M[:3, :3] = np.diag([1.0, -1.0, -1.0])  # board x -> image right, board y -> image down
    M[:3, 3] = (-45.0, 207.5, 0.0)
    w.set_board(board, M)
    gray = cv2.cvtColor(w.render(cam), cv2.COLOR_RGB2GRAY)
    ok, c = cv2.findChessboardCorners(gray, board.pattern_size)
    assert ok and len(c) == len(board.inner_corners_board()) == 20
    true = cam.project(w.board_corners_world())
    assert np.linalg.norm(c.reshape(-1, 2) - true, axis=1).max() < 1.0


def test_dark_box_stays_under_the_seed_threshold_and_the_block_does_not():
    w = StationWorld()
    cam = _small("front")
    res = w.render_result(cam)
    img = w.render(cam, noise_sigma_dn=1.5, seed=1)
    # background away from object edges (edge pixels mix in the object's colour)
    bg = cv2.erode((res.labels == LABEL_BACKGROUND).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert bg.mean() > 0.5
    assert _dark(img[bg]).all()
    assert _dark(img[res.labels == LABEL_PLATTER]).mean() > 0.95
    assert (~_dark(img[res.labels == LABEL_BLOCK])).mean() > 0.9


def test_lights_switch_brightness_and_off_is_dark():
    w = StationWorld()
    cam = _small("front")
    block = w.render_result(cam).labels == LABEL_BLOCK
    full = w.render(cam)[block].mean()
    w.lights_on([0])
    one = w.render(cam)[block].mean()
    w.lights_on([])
    dark = w.render(cam, noise_sigma_dn=1.0, seed=2)
    w.set_lights({1: True, 2: True})
    two = w.render(cam)[block].mean()
    assert 5.0 < one < full and one < two < full
    assert _dark(dark).all() and dark.mean() < 1.0


class _Stick:
    """A stand-in seedling: one vertical rod whose top bends by a fixed sway vector while
    the table is accelerating (the real one is firmware_sim.world.seedling's)."""

    def __init__(self):
        a = np.linspace(0, 2 * np.pi, 16, endpoint=False)
        ring = np.stack([4 * np.cos(a), np.zeros(16), 4 * np.sin(a)], 1)
        ys = np.linspace(0.0, 250.0, 11)
        v = np.concatenate([ring + [0, y, 0] for y in ys])
        tris = []
        for k in range(10):
            for i in range(16):
                j = (i + 1) % 16
                tris += [(16 * k + i, 16 * k + j, 16 * (k + 1) + j), (16 * k + i, 16 * (k + 1) + j, 16 * (k + 1) + i)]
        self.parts = [MeshPart("stem", LABEL_STEM, v, np.array(tris), lambda p, t: np.full((len(p), 3), 0.5),
                               sway_weight=(v[:, 1] / 250.0) ** 2)]
        self.sway_model = self

    def displacement_mm(self, t, segments):
        accelerating = any(a <= t < b for a, b, _ in segments)
        return np.array([12.0, 0.0, 0.0]) if accelerating else np.zeros(3)


def test_sway_bends_the_seedling_then_it_stands_straight():
    clock = VirtualClock()
    motion = MotionPlan()
    w = StationWorld(seedling=_Stick(), motion=motion, clock=clock, block=None)
    cam = _small("front")
    top = slice(0, 120)

    def top_u():
        lab = w.render_result(cam).labels
        return _centroid(lab[top] == LABEL_STEM)[0]

    u_rest = top_u()
    motion.plan(clock.now(), 10.0, 60.0, 200.0)  # the rod is on the axis: only sway shows
    clock.sleep(0.05)
    u_bent = top_u()
    clock.sleep(3.0)
    u_after = top_u()
    # 12 mm at ~1 m with f ~ 484 px bends the top by several pixels (quadratic weight)
    assert u_bent - u_rest > 1.5
    assert abs(u_after - u_rest) < 0.05
    assert np.allclose(w.sway_at(clock.now()), 0.0)


def test_bad_specs_are_errors():
    with pytest.raises(ValueError, match="overhangs"):
        BlockSpec(center_xz=(140.0, 0.0))
    with pytest.raises(ValueError, match="positive"):
        BlockSpec(size_mm=(40.0, 0.0, 30.0))
    with pytest.raises(ValueError, match="2 x 2"):
        Chessboard(squares_x=1)
    with pytest.raises(ValueError, match="4 x 4"):
        Chessboard().mesh_part(np.eye(3))
    with pytest.raises(ValueError, match="rotation"):
        Chessboard().mesh_part(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="set_board"):
        StationWorld().board_corners_world()


def test_the_real_seedling_sways_after_a_move_and_settles():
    from firmware_sim.camera import SimCamera
    from firmware_sim.world.population import draw_spec
    from firmware_sim.world.seedling import build_seedling
    from station.hardware.protocols import CameraSettings

    clock = VirtualClock()
    motion = MotionPlan()
    w = StationWorld(seedling=build_seedling(draw_spec(0)), motion=motion, clock=clock)
    native = demo_cameras(3840, 2748)["front"]
    cam = SimCamera("front", w, native.intrinsics, native.pose, clock, noise_sigma=0.0)
    cam.open()
    cam.configure(CameraSettings(width=320, height=229))
    end = motion.plan(clock.now(), 5.0, 60.0, 300.0).t_end
    clock.sleep(end - clock.now() + 0.1)
    swaying = cam.grab(1.0)
    assert np.linalg.norm(swaying.meta["sim_sway_mm"]) > 1.0 and swaying.meta["sim_sub_instants"] == 3
    clock.sleep(60.0)
    settled = cam.grab(1.0)
    assert settled.meta["sim_sub_instants"] == 1
    assert settled.meta["sim_turntable_deg"] == pytest.approx(swaying.meta["sim_turntable_deg"])
    # same table angle: the bent crown differs, the block does not
    lab = cam.sim_last_result.labels
    crown = np.isin(lab, [LABEL_STEM, 2])  # stem, needles
    diff = np.abs(swaying.image.astype(int) - settled.image.astype(int)).max(axis=-1) > 20
    assert diff[crown].sum() > 20
    still_parts = cv2.erode((lab == LABEL_BLOCK).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert still_parts.sum() > 100
    assert diff[still_parts].sum() == 0
