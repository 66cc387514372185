"""The renderer: geometry lands on the pixels the camera model says, edges keep their
sub-pixel width, same seed gives the same bytes, bad parts give clear errors."""

import cv2
import numpy as np
import pytest

from firmware_sim.render import Light, Posed, Renderer, RenderError, RenderSettings, sensor_image
from firmware_sim.world.chessboard import Chessboard
from firmware_sim.world.mesh import LABEL_BACKGROUND, LABEL_BOARD, LABEL_STEM, MeshPart
from firmware_sim.world.scene import StationWorld
from station.camera_model import CameraModel, Intrinsics, Pose, rotation_y


def _flat_lights():
    """Constant irradiance 1: no light reaches the scene but the ambient term (power 1)."""
    return [Light((0.0, 1e7, 0.0), (0.0, 1e7, 1.0), channel=0, power=1.0, samples=1)]


def _cylinder(radius, x0, z0, y0=100.0, y1=300.0, sides=96, albedo=1.0):
    a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ring = np.stack([x0 + radius * np.cos(a), np.zeros(sides), z0 + radius * np.sin(a)], 1)
    lo, hi = ring + [0, y0, 0], ring + [0, y1, 0]
    v = np.concatenate([lo, hi])
    i = np.arange(sides)
    j = (i + 1) % sides
    tris = np.concatenate([np.stack([i, j, sides + j], 1), np.stack([i, sides + j, sides + i], 1)])
    return MeshPart("stem", LABEL_STEM, v, tris, lambda p, t: np.full((len(p), 3), albedo))


def _silhouette_width(cam, radius, x0, z0, y):
    """Exact projected width of a vertical cylinder: project the two tangent points."""
    c = cam.pose.center
    d = np.array([x0 - c[0], z0 - c[2]])
    dist = np.linalg.norm(d)
    alpha = np.arcsin(radius / dist)
    base = np.arctan2(d[1], d[0])
    pts = []
    for s in (-1, 1):
        ang = base + s * alpha
        r = np.sqrt(dist**2 - radius**2)
        pts.append([c[0] + r * np.cos(ang), y, c[2] + r * np.sin(ang)])
    uv = cam.project(np.array(pts))
    return abs(uv[1, 0] - uv[0, 0])


@pytest.mark.parametrize("radius,x0", [(1.0, 0.0), (1.5, 0.77), (2.5, -1.31)])
def test_antialiasing_keeps_thin_stem_width(radius, x0):
    intr = Intrinsics(320, 240, 800.0, 800.0, 159.5, 119.5, (-0.05, 0.0, 0.0, 0.0, 0.0))
    cam = CameraModel(intr, Pose.look_at((0.0, 200.0, 600.0), (0.0, 200.0, 0.0)))
    part = _cylinder(radius, x0, 0.0)
    st = RenderSettings(ambient=1.0, background=(0, 0, 0))  # default 3 x 3 supersampling
    res = Renderer(st).render([Posed(part, part.vertices)], cam, _flat_lights())
    rows = range(60, 180, 3)
    measured = np.array([res.radiance[v, :, 1].sum() for v in rows])
    expected = np.array([_silhouette_width(cam, radius, x0, 0.0, 200.0 - (v - 119.5) * 600.0 / 800.0)
                         for v in rows])
    assert 2.0 < expected.mean() < 7.0
    assert abs(measured.mean() - expected.mean()) < 0.03  # measured 0.0002 .. 0.023 px
    # coverage is fractional on the edge pixels, i.e. they were supersampled
    assert res.edge_fraction > 0
    frac = res.radiance[60:180, :, 1]
    assert np.any((frac > 0.1) & (frac < 0.9))


def test_without_antialiasing_width_is_whole_pixels():
    intr = Intrinsics(320, 240, 800.0, 800.0, 159.5, 119.5)
    cam = CameraModel(intr, Pose.look_at((0.0, 200.0, 600.0), (0.0, 200.0, 0.0)))
    part = _cylinder(1.3, 0.4, 0.0)
    st = RenderSettings(supersample=1, ambient=1.0, background=(0, 0, 0))
    res = Renderer(st).render([Posed(part, part.vertices)], cam, _flat_lights())
    widths = res.radiance[60:180, :, 1].sum(axis=1)
    assert np.allclose(widths, np.round(widths), atol=1e-4)


def _board_world(yaw, tilt=0.0):
    w = StationWorld(block=None)
    w.show_platter = False
    M = np.eye(4)
    tilt_R = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
    M[:3, :3] = rotation_y(yaw) @ tilt_R @ np.diag([1.0, -1.0, -1.0])
    M[:3, 3] = (-50.0, 210.0, 0.0)
    board = Chessboard()
    w.set_board(board, M)
    return w, board


@pytest.mark.parametrize("yaw,tilt", [(0.0, 0.0), (28.0, 0.3), (-35.0, -0.2)])
def test_chessboard_corners_land_where_the_distortion_model_projects_them(yaw, tilt):
    intr = Intrinsics.from_lens(640, 480, 4.0, 4.8, dist=(-0.25, 0.08, 0.001, -0.0005, 0.0))
    cam = CameraModel(intr, Pose.look_at((30.0, 200.0, 400.0), (60.0, 130.0, 0.0)))  # board off-centre
    w, board = _board_world(yaw, tilt)
    img = w.render(cam, noise_sigma_dn=1.0, seed=3)
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    ok, c = cv2.findChessboardCorners(gray, board.pattern_size)
    assert ok
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    c = cv2.cornerSubPix(gray, c, (5, 5), (-1, -1), crit).reshape(-1, 2)
    true = cam.project(w.board_corners_world())
    err = min(np.linalg.norm(c - true, axis=1).max(), np.linalg.norm(c[::-1] - true, axis=1).max())
    assert err < 0.3
    # the same board without distortion in the model would be visibly off near the edges
    flat = CameraModel(Intrinsics(640, 480, intr.fx, intr.fy, intr.cx, intr.cy), cam.pose)
    off = np.linalg.norm(flat.project(w.board_corners_world()) - true, axis=1).max()
    assert off > 2.0


def test_label_and_depth_maps():
    intr = Intrinsics(160, 120, 200.0, 200.0, 79.5, 59.5)
    cam = CameraModel(intr, Pose.look_at((0.0, 170.0, 400.0), (0.0, 170.0, 0.0)))
    w = StationWorld(block=None)
    w.show_platter = False
    M = np.eye(4)
    M[:3, :3] = np.diag([1.0, -1.0, -1.0])
    M[:3, 3] = (-50.0, 210.0, 0.0)  # board face in the plane z = 0
    w.set_board(Chessboard(), M)
    res = w.render_result(cam)
    assert res.labels[59, 79] == LABEL_BOARD
    assert abs(res.depth[59, 79] - 400.0) < 0.05
    assert res.labels[2, 2] == LABEL_BACKGROUND and np.isinf(res.depth[2, 2])
    # the board spans 120 x 100 mm at 400 mm with f = 200 px: about 60 x 50 px
    rows, cols = np.nonzero(res.labels == LABEL_BOARD)
    assert abs((cols.max() - cols.min() + 1) - 60) <= 2
    assert abs((rows.max() - rows.min() + 1) - 50) <= 2


def test_same_seed_same_bytes_other_seed_other_bytes():
    intr = Intrinsics(160, 120, 200.0, 200.0, 79.5, 59.5)
    cam = CameraModel(intr, Pose.look_at((0.0, 170.0, 400.0), (0.0, 170.0, 0.0)))
    w, _ = _board_world(20.0)
    a = w.render(cam, noise_sigma_dn=2.0, seed=7)
    b = w.render(cam, noise_sigma_dn=2.0, seed=7)
    c = w.render(cam, noise_sigma_dn=2.0, seed=8)
    assert a.tobytes() == b.tobytes()
    assert a.tobytes() != c.tobytes()
    clean = w.render(cam)
    noise = a.astype(float) - clean
    assert 1.0 < noise[clean > 10].std() < 3.0


def test_albedo_of_wrong_shape_is_a_clear_error():
    part = _cylinder(2.0, 0.0, 0.0)
    part.albedo = lambda p, t: np.ones((len(p), 4))
    cam = CameraModel(Intrinsics(64, 48, 100.0, 100.0, 31.5, 23.5),
                      Pose.look_at((0.0, 200.0, 300.0), (0.0, 200.0, 0.0)))
    with pytest.raises(RenderError, match="'stem'.*albedo"):
        Renderer().render([Posed(part, part.vertices)], cam, _flat_lights())


def test_bad_posed_vertices_and_resolution_are_errors():
    part = _cylinder(2.0, 0.0, 0.0)
    cam = CameraModel(Intrinsics(64, 48, 100.0, 100.0, 31.5, 23.5),
                      Pose.look_at((0.0, 200.0, 300.0), (0.0, 200.0, 0.0)))
    bad = part.vertices.copy()
    bad[3, 1] = np.nan
    with pytest.raises(RenderError, match="NaN"):
        Renderer().render([Posed(part, bad)], cam, _flat_lights())
    with pytest.raises(RenderError, match="do not match"):
        Renderer().render([Posed(part, part.vertices[:-1])], cam, _flat_lights())
    huge = CameraModel(Intrinsics(5000, 48, 100.0, 100.0, 31.5, 23.5), cam.pose)
    with pytest.raises(RenderError, match="5000x48"):
        Renderer().render([Posed(part, part.vertices)], huge, _flat_lights())


def test_sensor_image_gain_clips_and_noise_needs_a_generator():
    rad = np.full((4, 4, 3), 0.5, np.float32)
    assert sensor_image(rad, 1.0).max() == 128
    assert sensor_image(rad, 4.0).min() == 255
    with pytest.raises(RenderError, match="Generator"):
        sensor_image(rad, 1.0, 1.0, None)


def test_tiling_gives_the_same_image():
    intr = Intrinsics(160, 120, 200.0, 200.0, 79.5, 59.5, (-0.1, 0.0, 0.0, 0.0, 0.0))
    cam = CameraModel(intr, Pose.look_at((0.0, 170.0, 400.0), (0.0, 170.0, 0.0)))
    w, _ = _board_world(15.0)
    whole = w.render_result(cam).radiance
    w.renderer.settings.tile_rays = 1000  # 6 rows per tile, 111 edge pixels per batch
    tiled = w.render_result(cam).radiance
    assert np.array_equal(whole, tiled)


def test_cached_rays_invert_the_projection():
    """The per-pixel ray cache (coarse exact undistortion + refinement) reprojects onto the
    pixel centres it stands for, through a strong lens with tangential terms."""
    from firmware_sim.render import _RayCache

    intr = Intrinsics(203, 157, 150.0, 152.0, 97.3, 81.1, (-0.32, 0.11, 0.002, -0.001, 0.01))
    grid = _RayCache().grid(intr)
    assert grid.shape == (159, 205, 2)
    uu, vv = np.meshgrid(np.arange(-1.0, 204.0), np.arange(-1.0, 158.0))
    xy = grid.reshape(-1, 2).astype(np.float64)
    uv = intr.project_camera_points(np.concatenate([xy, np.ones((len(xy), 1))], axis=1))
    err = np.abs(uv - np.stack([uu.ravel(), vv.ravel()], axis=1))
    assert err.max() < 2e-3
