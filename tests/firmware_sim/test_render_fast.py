"""The fast renderer against the previous one (`render_reference.ReferenceRenderer`): the same
images on seedling and chessboard views, parts kept between frames only while nothing
about them changed, and a settle that sees the same frames and decides the same."""

import numpy as np
import pytest

from firmware_sim.camera import SimCamera
from firmware_sim.motion import MotionPlan
from firmware_sim.render import Renderer, RenderSettings
from firmware_sim.render_reference import ReferenceRenderer
from firmware_sim.world.chessboard import Chessboard
from firmware_sim.world.mesh import LABEL_BACKGROUND
from firmware_sim.world.population import draw_spec
from firmware_sim.world.scene import StationWorld, demo_cameras
from firmware_sim.world.seedling import build_seedling
from station.camera_model import CameraModel, Intrinsics, Pose, rotation_y
from station.clock import VirtualClock
from station.settle import wait_settled

MAX_MEAN_ABS_DN = 0.05  # mean |fast - reference| in 8-bit DN of the noise-free image (measured: 0)
MIN_MASK_IOU = 0.999  # foreground (not background) masks (measured: 1.0)


def _compare(fast, ref):
    """Mean absolute difference (DN) and mask IoU of two RenderResults."""
    mad = float(np.abs(fast.radiance.astype(np.float64) - ref.radiance).mean() * 255.0)
    a, b = fast.labels != LABEL_BACKGROUND, ref.labels != LABEL_BACKGROUND
    iou = (a & b).sum() / max((a | b).sum(), 1)
    return mad, iou


def _swaying_world(seed=0, species="massoniana"):
    mp = MotionPlan()
    move = mp.plan(0.0, 5.0, 45.0, 180.0)
    return StationWorld(seedling=build_seedling(draw_spec(seed, species)), motion=mp), move.t_end


MIN_SAME_PIXELS = 0.9999  # share of pixels bit-identical (measured: all, on these views)


def _assert_same(fast, ref):
    mad, iou = _compare(fast, ref)
    assert mad <= MAX_MEAN_ABS_DN and iou >= MIN_MASK_IOU
    # in fact bit for bit: every ray meets the same triangles with the same floats; only
    # a ray hitting two triangles at exactly the same distance (an edge shared by two
    # faces) may be resolved either way by the two BVHs (0-2 pixels per 1280 x 916 capture)
    same = np.all(fast.radiance == ref.radiance, axis=2) & (fast.part == ref.part) & (fast.depth == ref.depth)
    assert same.mean() >= MIN_SAME_PIXELS
    assert np.array_equal(fast.labels, ref.labels)
    assert abs(fast.edge_fraction - ref.edge_fraction) <= 1e-4


@pytest.mark.parametrize("seed,species,camera,size", [(0, "massoniana", "front", (320, 229)),
                                                      (1, "massoniana", "oblique", (256, 183)),
                                                      (2, "millet", "front", (200, 143))])
def test_fast_render_equals_the_reference_while_swaying(seed, species, camera, size):
    world, t_end = _swaying_world(seed, species)
    cam = demo_cameras(*size)[camera]
    ref = ReferenceRenderer(world.renderer.settings)
    reused = []
    for t in (t_end - 0.2, t_end + 0.1, t_end + 0.15):  # turning, then still and swaying
        posed = world.posed(t)
        fast = world.renderer.render(posed, cam, world.lights, world.light_on)
        _assert_same(fast, ref.render(posed, cam, world.lights, world.light_on))
        reused.append(fast.reused)
    # the table stood still for the last frame: only the swaying parts were cast again
    assert reused == [(), (), ("rigid",)]


def test_chessboard_through_a_strong_lens_equals_the_reference():
    w = StationWorld(block=None)
    w.show_platter = False
    M = np.eye(4)
    M[:3, :3] = rotation_y(28.0) @ np.diag([1.0, -1.0, -1.0])
    M[:3, 3] = (-50.0, 210.0, 0.0)
    w.set_board(Chessboard(), M)
    intr = Intrinsics.from_lens(320, 240, 4.0, 9.6, dist=(-0.25, 0.08, 0.001, -0.0005, 0.0))
    cam = CameraModel(intr, Pose.look_at((30.0, 200.0, 400.0), (60.0, 130.0, 0.0)))
    ref = ReferenceRenderer(w.renderer.settings).render(w.posed(0.0), cam, w.lights, w.light_on)
    _assert_same(w.render_result(cam, 0.0), ref)
    # nothing moved: everything kept, still the same image; switching a light is a new image
    again = w.render_result(cam, 0.0)
    assert again.reused == ("rigid",)
    _assert_same(again, ref)
    w.lights_on([0])
    dim = w.render_result(cam, 0.0)
    assert dim.reused == () and dim.radiance.mean() < ref.radiance.mean()


def test_threads_do_not_change_the_image():
    world, t_end = _swaying_world()
    cam = demo_cameras(320, 229)["front"]
    posed = world.posed(t_end + 0.1)
    one = Renderer(RenderSettings(threads=1, tile_rays=4096)).render(posed, cam, world.lights)
    three = Renderer(RenderSettings(threads=3, tile_rays=4096)).render(posed, cam, world.lights)
    for f in ("radiance", "labels", "depth", "part"):  # the same scenes: exactly the same rays
        assert np.array_equal(getattr(one, f), getattr(three, f)), f


def test_settle_sees_the_same_frames_and_decides_the_same():
    """wait_settled over two simulated cameras (the daemon's settle) with the fast renderer and
    with the reference: byte-identical frames, the same motions, the same settle time."""
    def settle(renderer_cls):
        clock = VirtualClock()
        mp = MotionPlan()
        world = StationWorld(seedling=build_seedling(draw_spec(14)), motion=mp, clock=clock)
        world.renderer = renderer_cls(RenderSettings())
        move = mp.plan(clock.now(), 5.0, 45.0, 180.0)
        cams = []
        for name, model in demo_cameras(160, 115).items():
            c = SimCamera(name, world, model.intrinsics, model.pose, clock, frame_interval_s=0.05, seed=14)
            c.open()
            cams.append(c)
        frames = []
        for c in cams:
            grab = c.grab
            c.grab = lambda timeout_s, grab=grab: frames.append(grab(timeout_s)) or frames[-1]
        clock.sleep(move.t_end - 0.15 - clock.now())  # from the end of the move: blurred frames first
        res = wait_settled(cams, clock, threshold_px=0.3, consecutive=3, frame_interval_s=0.05, max_wait_s=3.0,
                           full_width=[640, 640])
        return res, [f.image for f in frames], [f.meta["sim_sub_instants"] for f in frames]

    fast, fast_frames, fast_sub = settle(Renderer)
    ref, ref_frames, ref_sub = settle(ReferenceRenderer)
    assert fast.frames >= 8 and max(fast_sub) == 3 and max(fast.motions_px) > 1.0  # it watched a real sway
    assert (fast.settle_time_s, fast.frames, fast.settled) == (ref.settle_time_s, ref.frames, ref.settled)
    assert np.allclose(fast.motions_px, ref.motions_px, rtol=0, atol=1e-3)
    # the meter's inputs: byte-identical frames (measured), at worst a tie pixel apart
    assert len(fast_frames) == len(ref_frames)
    diff = [int((fa != fb).any(axis=2).sum()) for fa, fb in zip(fast_frames, ref_frames)]
    assert max(diff) <= 3, diff


def test_renders_on_several_threads_share_a_kept_group_and_match_serial_ones():
    """Cameras may render from their own threads: a render that finds a group another thread
    is still casting waits for it and draws the same image. (Side-by-side sub-instants once
    read a half-built group; this test does not force that interleaving, it checks that
    sharing kept groups across threads changes no pixel.)"""
    from concurrent.futures import ThreadPoolExecutor

    world, t_end = _swaying_world(4)
    cam = demo_cameras(200, 143)["front"]
    times = [t_end + 0.1 + 0.02 * k for k in range(4)]  # the table still: one rigid group for all
    one = Renderer(world.renderer.settings)
    serial = [one.render(world.posed(t), cam, world.lights) for t in times]
    shared = Renderer(world.renderer.settings)
    with ThreadPoolExecutor(max_workers=4) as ex:
        threaded = list(ex.map(lambda t: shared.render(world.posed(t), cam, world.lights), times))
    for a, b in zip(serial, threaded):
        for f in ("radiance", "labels", "depth", "part"):
            assert np.array_equal(getattr(a, f), getattr(b, f)), f


@pytest.mark.parametrize("view", ["empty", "behind", "aside"])
def test_a_frame_with_nothing_in_view_is_background_as_the_reference_has_it(view):
    """The frame's arrays are filled by slices outside the scene's box: with no parts, with
    the parts behind the camera, and with them beside the field of view, it must still
    read background, infinite depth and no part, exactly as the reference."""
    world, t_end = _swaying_world()
    posed = [] if view == "empty" else world.posed(t_end + 1.0)
    cam = demo_cameras(160, 115)["front"]
    if view != "empty":
        turn = {"behind": 180.0, "aside": 60.0}[view]
        turned = rotation_y(turn)  # about the camera's own centre: it looks elsewhere
        cam = CameraModel(cam.intrinsics, Pose(turned @ cam.pose.R, turned @ cam.pose.t))
    fast = world.renderer.render(posed, cam, world.lights, world.light_on)
    ref = ReferenceRenderer(world.renderer.settings).render(posed, cam, world.lights, world.light_on)
    assert np.array_equal(fast.radiance, ref.radiance) and np.array_equal(fast.labels, ref.labels)
    assert np.array_equal(fast.depth, ref.depth) and np.array_equal(fast.part, ref.part)
    if view == "empty":
        assert np.isinf(fast.depth).all() and (fast.labels == LABEL_BACKGROUND).all() and (fast.part == -1).all()
